from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch

from vectornet.data.sample import Batch
from vectornet.model import ModelConfig, VectorNet
from vectornet.model.kinematics import KINEMATIC_FEATURES, KINEMATIC_STEPS, SPEED_SCALE_MPS, recent_velocities


def _line(steps: int, speed: float) -> torch.Tensor:
    """A [1, steps, 2] history along +x at ``speed`` m/s (10 Hz), ending at the origin."""
    t = torch.arange(steps, dtype=torch.float32) - (steps - 1)
    return torch.stack([0.1 * speed * t, torch.zeros(steps)], dim=1).unsqueeze(0)


def test_constant_speed_gives_constant_scaled_velocities() -> None:
    out = recent_velocities(_line(20, 12.0), torch.ones(1, 20, dtype=torch.bool), hz=10.0)
    assert out.shape == (1, KINEMATIC_FEATURES)
    expected = torch.full((KINEMATIC_STEPS,), 12.0 / SPEED_SCALE_MPS)
    torch.testing.assert_close(out.view(KINEMATIC_STEPS, 2)[:, 0], expected)
    assert torch.equal(out.view(KINEMATIC_STEPS, 2)[:, 1], torch.zeros(KINEMATIC_STEPS))


def test_short_histories_are_padded_on_the_old_side_and_gaps_are_zero() -> None:
    valid = torch.ones(1, 6, dtype=torch.bool)
    valid[0, 3] = False  # breaks the velocities of steps 2->3 and 3->4
    out = recent_velocities(_line(6, 5.0), valid, hz=10.0).view(KINEMATIC_STEPS, 2)[:, 0]
    expected = torch.tensor([0.0] * 5 + [0.5, 0.5, 0.0, 0.0, 0.5])
    torch.testing.assert_close(out, expected)


def test_history_skip_makes_the_decoder_read_the_history(make_batch: Callable[..., Batch]) -> None:
    batch = make_batch(1)
    small = ModelConfig(hidden=16, global_width=16, decoder_hidden=16)
    torch.manual_seed(0)
    model = VectorNet(dataclasses.replace(small, history_skip=True, cv_residual=False)).eval()
    assert model.decoder.mlp[0].in_features == 32 + KINEMATIC_FEATURES
    faster = dataclasses.replace(batch, history=batch.history * 2.0)
    with torch.no_grad():
        a, b = model(batch).trajectories, model(faster).trajectories
    assert not torch.allclose(a, b)
    assert not ModelConfig.paper().history_skip
