"""FLOPs and parameters of the ConvNet baselines (paper Table 4).

FLOPs are counted by :class:`torch.utils.flop_counter.FlopCounterMode`, which counts the matrix
products and convolutions and counts **one multiply-add as 2 FLOPs**; element-wise operations
(batch norm, ReLU, additions, pooling) are not counted. That is the convention under which the
paper's numbers come out (see docs/flops.md): its 10.56 GFLOPs for R18-k3-c1-r400 are twice the
multiply-adds of the backbone. As in the paper, the prediction decoder (the final linear layer)
is counted neither in FLOPs nor in parameters: :func:`resnet_table` measures the backbone only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from vectornet.baselines.raster import CHANNELS_PER_FRAME
from vectornet.baselines.raster_model import RasterConfig
from vectornet.baselines.resnet import ResNet18


@dataclass(frozen=True)
class PaperVariant:
    """One ResNet-18 row of the paper's Table 4."""

    name: str
    kernel: int
    resolution: int
    gflops: float
    params_k: float


# The crop variants (c3, c5, traj) share their backbone with R18-k3-c1-r400.
PAPER_TABLE4: Final[tuple[PaperVariant, ...]] = (
    PaperVariant("R18-k3-c1-r100", 3, 100, 0.66, 246.0),
    PaperVariant("R18-k3-c1-r200", 3, 200, 2.64, 246.0),
    PaperVariant("R18-k3-c1-r400", 3, 400, 10.56, 246.0),
    PaperVariant("R18-k5-c1-r400", 5, 400, 15.81, 509.0),
    PaperVariant("R18-k7-c1-r400", 7, 400, 23.67, 902.0),
)


def count_flops(module: nn.Module, *args: Any, **kwargs: Any) -> int:
    """FLOPs of one ``module(*args, **kwargs)`` call (a multiply-add counts as 2), run under ``torch.no_grad``."""
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        module(*args, **kwargs)
    return int(counter.get_total_flops())


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def backbone_cost(config: RasterConfig) -> tuple[int, int]:
    """``(FLOPs, parameters)`` of the ResNet-18 backbone of ``config`` on one image (decoder excluded).

    Runs on the meta device: shapes only, no arithmetic, so even 400 px costs nothing.
    """
    with torch.device("meta"):
        backbone = ResNet18(config.backbone).eval()
        image = torch.zeros(1, CHANNELS_PER_FRAME * config.history_steps, config.resolution, config.resolution)
    return count_flops(backbone, image), count_parameters(backbone)


def resnet_table(base: RasterConfig | None = None) -> list[dict[str, Any]]:
    """Our backbone's FLOPs and parameters next to the paper's, one row per Table 4 ResNet variant."""
    base = base or RasterConfig()
    rows = []
    for v in PAPER_TABLE4:
        cfg = RasterConfig(**{**base.to_dict(), "kernel": v.kernel, "resolution": v.resolution})
        flops, params = backbone_cost(cfg)
        rows.append({
            "name": v.name,
            "gflops": flops / 1e9,
            "paper_gflops": v.gflops,
            "params_k": params / 1e3,
            "paper_params_k": v.params_k,
        })
    return rows


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """:func:`resnet_table` rows as a markdown table with relative differences."""
    lines = [
        "| Variant | GFLOPs (ours) | GFLOPs (paper) | diff | Params (ours) | Params (paper) | diff |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        df = r["gflops"] / r["paper_gflops"] - 1.0
        dp = r["params_k"] / r["paper_params_k"] - 1.0
        lines.append(
            f"| {r['name']} | {r['gflops']:.2f} | {r['paper_gflops']:.2f} | {df:+.1%} | "
            f"{r['params_k']:.1f}K | {r['paper_params_k']:.0f}K | {dp:+.1%} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown_table(resnet_table()))
