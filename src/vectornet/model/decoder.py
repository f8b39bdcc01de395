"""Trajectory decoder ``φ_traj`` (paper §3.3, §3.5): an MLP on the target's global feature.

It predicts, per mode, the future as per-step ``(dx, dy)`` offsets from the last observed position (the target
frame's origin, so the cumulative sum gives positions) and a per-step log-scale of an isotropic Gaussian. With
``modes > 1`` it also predicts mode logits (beyond the paper, see :mod:`vectornet.losses` for how they are trained).
"""

from __future__ import annotations

import math
from typing import Final

import torch
from torch import nn

# Floor of the predicted log sigma (1 cm): keeps the NLL bounded when a step is fitted exactly.
LOG_SCALE_MIN: Final = math.log(0.01)
_PER_STEP: Final = 3  # dx, dy, log sigma


class TrajectoryDecoder(nn.Module):
    """``Linear -> LayerNorm -> ReLU -> Linear`` from the target feature to ``modes`` trajectories.

    Args:
        in_features: width of the target's global-graph feature.
        hidden: hidden width of the MLP.
        future_steps: number of predicted steps ``T``.
        modes: number of predicted trajectories ``K``.
    """

    def __init__(self, in_features: int, hidden: int = 64, future_steps: int = 30, modes: int = 1) -> None:
        super().__init__()
        self.future_steps, self.modes = future_steps, modes
        outputs = modes * future_steps * _PER_STEP + (modes if modes > 1 else 0)
        self.mlp = nn.Sequential(
            nn.Linear(in_features, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True), nn.Linear(hidden, outputs)
        )

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Decode ``[B, in_features]``.

        Returns:
            ``(positions [B, K, T, 2], log_scale [B, K, T], mode_logits [B, K])``; with one mode the logit is 0.
        """
        b, k, t = features.shape[0], self.modes, self.future_steps
        # Under bfloat16 autocast the linear layer's output is bfloat16; summed in it, a position 30 m out would be
        # a multiple of 0.125 m. The positions, scales and logits are therefore formed in float32.
        out = self.mlp(features).float()
        steps = out[:, : k * t * _PER_STEP].view(b, k, t, _PER_STEP)
        positions = torch.cumsum(steps[..., :2], dim=2)
        log_scale = steps[..., 2].clamp(min=LOG_SCALE_MIN)
        logits = out[:, k * t * _PER_STEP :] if k > 1 else out.new_zeros(b, 1)
        return positions, log_scale, logits
