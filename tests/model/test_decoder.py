from __future__ import annotations

import pytest
import torch

from vectornet.model.decoder import LOG_SCALE_MIN, TrajectoryDecoder


@pytest.mark.parametrize("modes", [1, 6])
def test_shapes(modes: int) -> None:
    torch.manual_seed(0)
    decoder = TrajectoryDecoder(16, hidden=32, future_steps=30, modes=modes)
    positions, log_scale, logits = decoder(torch.randn(5, 16))
    assert positions.shape == (5, modes, 30, 2)
    assert log_scale.shape == (5, modes, 30)
    assert logits.shape == (5, modes)
    assert (log_scale >= LOG_SCALE_MIN).all()


def test_positions_are_cumulative_offsets_from_origin() -> None:
    torch.manual_seed(0)
    decoder = TrajectoryDecoder(8, hidden=8, future_steps=4, modes=2)
    features = torch.randn(3, 8)
    raw = decoder.mlp(features)[:, : 2 * 4 * 3].view(3, 2, 4, 3)
    positions, log_scale, _ = decoder(features)
    torch.testing.assert_close(positions[:, :, 0], raw[:, :, 0, :2])
    torch.testing.assert_close(positions[:, :, 1:] - positions[:, :, :-1], raw[:, :, 1:, :2])
    torch.testing.assert_close(log_scale, raw[..., 2].clamp(min=LOG_SCALE_MIN))


def test_single_mode_logit_is_zero() -> None:
    _, _, logits = TrajectoryDecoder(8, future_steps=3)(torch.randn(2, 8))
    assert torch.equal(logits, torch.zeros(2, 1))


def test_under_bf16_autocast_the_steps_are_summed_in_float32() -> None:
    torch.manual_seed(0)
    decoder = TrajectoryDecoder(8, hidden=8, future_steps=30, modes=2)
    features = torch.randn(3, 8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        raw = decoder.mlp(features)
        positions, log_scale, logits = decoder(features)
    assert raw.dtype == torch.bfloat16
    assert positions.dtype == log_scale.dtype == logits.dtype == torch.float32
    steps = raw.float()[:, : 2 * 30 * 3].view(3, 2, 30, 3)
    assert torch.equal(positions, torch.cumsum(steps[..., :2], dim=2))
