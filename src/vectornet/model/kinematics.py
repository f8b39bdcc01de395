"""The target's recent velocities as a fixed-width decoder input (``ModelConfig.history_skip``, beyond the paper).

Most of the K=1 error at 3 s on Argoverse 1 is longitudinal (how fast the target will go), and the speed trend is
what the max-pooled history polyline encodes least directly: its vectors carry displacements and timestamps, but
recovering "the velocity 0.3 s ago" from a max-pool needs the subgraph to learn the pairing. This gives the
decoder the last :data:`KINEMATIC_STEPS` step velocities of the target's history in the target frame, so an
acceleration or a braking trend is one linear layer away. The width does not depend on the dataset's history
length: shorter histories are zero-padded on the old side, and a step with an unobserved end is zero.
"""

from __future__ import annotations

from typing import Final

import torch
import torch.nn.functional as F

KINEMATIC_STEPS: Final = 10
KINEMATIC_FEATURES: Final = 2 * KINEMATIC_STEPS
# Velocities are divided by this (m/s) to keep the inputs O(1) beside the unit-norm polyline features.
SPEED_SCALE_MPS: Final = 10.0


def recent_velocities(history: torch.Tensor, history_valid: torch.Tensor, hz: float) -> torch.Tensor:
    """``[B, KINEMATIC_FEATURES]``: the last step velocities (oldest first, ``(vx, vy)`` pairs), scaled."""
    velocity = (history[:, 1:] - history[:, :-1]) * (hz / SPEED_SCALE_MPS)
    both = history_valid[:, 1:] & history_valid[:, :-1]
    velocity = velocity * both.unsqueeze(-1).to(velocity.dtype)
    # Pad then keep the last steps, whatever the history length: no branch on it, so an exported graph (ONNX)
    # takes any history length, as this function does.
    velocity = F.pad(velocity, (0, 0, KINEMATIC_STEPS, 0))[:, -KINEMATIC_STEPS:]
    return velocity.reshape(velocity.shape[0], KINEMATIC_FEATURES)
