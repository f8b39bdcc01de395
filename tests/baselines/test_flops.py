from __future__ import annotations

import pytest
import torch
from torch import nn

from vectornet.baselines.flops import (
    PAPER_TABLE4,
    backbone_cost,
    count_flops,
    count_parameters,
    markdown_table,
)
from vectornet.baselines.raster_model import RasterConfig


def test_linear_counts_two_flops_per_multiply_add() -> None:
    assert count_flops(nn.Linear(7, 5), torch.zeros(3, 7)) == 2 * 7 * 5 * 3


def test_conv_counts_two_flops_per_multiply_add() -> None:
    conv = nn.Conv2d(4, 6, 3, padding=1, bias=False)
    assert count_flops(conv, torch.zeros(2, 4, 8, 8)) == 2 * (4 * 6 * 9) * (8 * 8) * 2


@pytest.mark.parametrize("kernel,paper_k", [(3, 246.0), (5, 509.0), (7, 902.0)])
def test_parameters_match_the_paper(kernel: int, paper_k: float) -> None:
    _, params = backbone_cost(RasterConfig(kernel=kernel, resolution=8))
    assert abs(params / (paper_k * 1e3) - 1.0) < 0.15
    assert abs(params / (paper_k * 1e3) - 1.0) < 0.02  # what the chosen configuration actually achieves


@pytest.mark.parametrize("variant", PAPER_TABLE4, ids=lambda v: v.name)
def test_flops_match_the_paper(variant) -> None:  # type: ignore[no-untyped-def]
    flops, params = backbone_cost(RasterConfig(kernel=variant.kernel, resolution=variant.resolution))
    assert abs(flops / (variant.gflops * 1e9) - 1.0) < 0.15
    assert abs(flops / (variant.gflops * 1e9) - 1.0) < 0.02
    assert abs(params / (variant.params_k * 1e3) - 1.0) < 0.15


def test_markdown_table_and_param_count() -> None:
    assert count_parameters(nn.Linear(3, 2)) == 8
    row = {"name": "x", "gflops": 1.1, "paper_gflops": 1.0, "params_k": 90.0, "paper_params_k": 100.0}
    text = markdown_table([row])
    assert "+10.0%" in text and "-10.0%" in text
