"""A ResNet-18 backbone with a configurable kernel size (paper §4.1.3 and Table 4).

The layout is ResNet-18's: a stem convolution, then four stages of two basic blocks (two
convolutions each, 16 in all) with identity shortcuts, a 1x1 projection where a block changes
stride or width. The paper's ResNet-18 is much narrower than the ImageNet one: its parameter counts
(246K / 509K / 902K for kernels 3 / 5 / 7) are exactly ``a + 16 * 32 * 32 * k^2`` with
``a ~ 98K ~ 7 * 7 * 60 * 32``, i.e. sixteen k x k convolutions 32 -> 32 and a fixed 7x7 stem
60 -> 32; its FLOPs (0.66G at 100 px, x4 per doubling, 10.56 / 15.81 / 23.67G for k = 3 / 5 / 7 at
400 px, counting a multiply-add as 2 FLOPs) then put all sixteen block convolutions at 1/4 of the
input resolution. :class:`ResNetConfig`'s defaults are that network (see docs/flops.md for the
search and the per-variant comparison): stem 7x7/2, no max-pool, width 32 in every stage, stage
strides (2, 1, 1, 1), so the output stride is 4.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import torch
from torch import nn

NUM_STAGES: Final = 4
BLOCKS_PER_STAGE: Final = 2  # ResNet-18


@dataclass(frozen=True)
class ResNetConfig:
    """Shape of the ResNet-18 backbone.

    Attributes:
        in_channels: input channels (3 per rendered frame: 60 for 20 frames).
        kernel: kernel size of the sixteen block convolutions (odd).
        widths: channels of the four stages.
        stage_strides: stride of the first block of each stage.
        stem_width: channels of the stem convolution.
        stem_kernel: kernel of the stem convolution (fixed, not ``kernel``: the parameter counts show it).
        stem_stride: stride of the stem convolution.
        max_pool: a 3x3/2 max-pool after the stem, as in the ImageNet ResNet.
    """

    in_channels: int = 60
    kernel: int = 3
    widths: tuple[int, int, int, int] = (32, 32, 32, 32)
    stage_strides: tuple[int, int, int, int] = (2, 1, 1, 1)
    stem_width: int = 32
    stem_kernel: int = 7
    stem_stride: int = 2
    max_pool: bool = False

    def __post_init__(self) -> None:
        if self.kernel < 1 or self.kernel % 2 == 0 or self.stem_kernel < 1 or self.stem_kernel % 2 == 0:
            raise ValueError(f"ResNetConfig: kernels must be odd and positive, got kernel={self.kernel} "
                             f"stem_kernel={self.stem_kernel}")
        if len(self.widths) != NUM_STAGES or len(self.stage_strides) != NUM_STAGES:
            raise ValueError(f"ResNetConfig: need {NUM_STAGES} widths and strides, got {self.widths}, "
                             f"{self.stage_strides}")
        if min(self.in_channels, self.stem_width, self.stem_stride, *self.widths, *self.stage_strides) < 1:
            raise ValueError(f"ResNetConfig: channels and strides must be positive: {self}")

    @property
    def output_stride(self) -> int:
        """Input pixels per output feature cell."""
        stride = self.stem_stride * (2 if self.max_pool else 1)
        for s in self.stage_strides:
            stride *= s
        return stride


class BasicBlock(nn.Module):
    """Two k x k convolutions with batch norm and a residual connection."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int) -> None:
        super().__init__()
        pad = kernel // 2
        self.conv1 = nn.Conv2d(in_channels, out_channels, kernel, stride=stride, padding=pad, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, kernel, padding=pad, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), nn.BatchNorm2d(out_channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, C_in, H, W] -> [B, C_out, H / stride, W / stride]``."""
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + self.shortcut(x))


class ResNet18(nn.Module):
    """ResNet-18 feature extractor: ``[B, C_in, S, S] -> [B, widths[-1], S / stride, S / stride]``."""

    def __init__(self, config: ResNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or ResNetConfig()
        cfg = self.config
        stem: list[nn.Module] = [
            nn.Conv2d(cfg.in_channels, cfg.stem_width, cfg.stem_kernel, stride=cfg.stem_stride,
                      padding=cfg.stem_kernel // 2, bias=False),
            nn.BatchNorm2d(cfg.stem_width),
            nn.ReLU(inplace=True),
        ]
        if cfg.max_pool:
            stem.append(nn.MaxPool2d(3, stride=2, padding=1))
        self.stem = nn.Sequential(*stem)
        blocks: list[nn.Module] = []
        channels = cfg.stem_width
        for width, stride in zip(cfg.widths, cfg.stage_strides, strict=True):
            for i in range(BLOCKS_PER_STAGE):
                blocks.append(BasicBlock(channels, width, cfg.kernel, stride if i == 0 else 1))
                channels = width
        self.blocks = nn.Sequential(*blocks)
        self.out_channels = channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Feature map of the stacked rasters."""
        out: torch.Tensor = self.blocks(self.stem(x))
        return out
