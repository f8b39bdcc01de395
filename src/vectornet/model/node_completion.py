"""Auxiliary graph completion (paper §3.4): mask polyline features, recover them from the global graph.

During training a random subset of polyline nodes (agent and map polylines alike, never a target) has its
feature zeroed before the global graph while keeping its identifier embedding; ``φ_node`` recovers the feature
from the node's global-graph output, and ``L_node`` is the Huber loss against the (L2-normalised) original.

The target feature is **not detached**: the paper optimises the node features "jointly ... in an end-to-end
framework" (unlike BERT-style methods with pre-computed features) and L2-normalises them precisely because the
loss also flows into the target side (so shrinking the features would otherwise be a trivial solution). The
collapse of all features to one direction, the remaining trivial solution, is countered by ``L_traj``, which
needs informative features. ``tests/model/test_node_completion.py`` checks that the subgraph receives gradient
through the target.
"""

from __future__ import annotations

import torch
from torch import nn


def sample_node_mask(
    polyline_scene: torch.Tensor,
    polyline_offsets: torch.Tensor,
    target_polyline: torch.Tensor,
    ratio: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """Pick ``round(ratio * (P_b - 1))`` non-target polylines uniformly at random in every scene ``b``.

    Args:
        polyline_scene: [sum P] scene of each polyline (polylines of a scene are contiguous).
        polyline_offsets: [B + 1] first polyline of each scene.
        target_polyline: [B] global index of each scene's target polyline.
        ratio: fraction of a scene's non-target polylines to mask, in ``[0, 1]``.
        generator: the source of randomness (same seed, same mask); may live on another device.

    Returns:
        ``[sum P]`` bool mask, never True on a target.
    """
    if not 0.0 <= ratio <= 1.0:
        raise ValueError(f"mask ratio must be in [0, 1], got {ratio}")
    device = polyline_scene.device
    num_polylines = polyline_scene.shape[0]
    keys = torch.rand(num_polylines, generator=generator, device=generator.device, dtype=torch.float64).to(device)
    keys[target_polyline] = 2.0  # sorts after every candidate of its scene
    # Scenes are contiguous blocks, so sorting by (scene, key) keeps each scene's polylines in its own block.
    order = torch.argsort(polyline_scene.to(torch.float64) * 4.0 + keys)
    rank = torch.arange(num_polylines, device=device) - polyline_offsets.index_select(0, polyline_scene)
    candidates = polyline_offsets[1:] - polyline_offsets[:-1] - 1
    quota = torch.floor(candidates.to(torch.float64) * ratio + 0.5).to(torch.int64)
    mask = torch.zeros(num_polylines, dtype=torch.bool, device=device)
    mask[order[rank < quota.index_select(0, polyline_scene)]] = True
    return mask


class NodeCompletionHead(nn.Module):
    """``φ_node``: ``Linear -> LayerNorm -> ReLU -> Linear`` from a global-graph output to a polyline feature."""

    def __init__(self, in_features: int, hidden: int, out_features: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(in_features, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out_features)
        )

    def forward(self, node_features: torch.Tensor) -> torch.Tensor:
        """``[M, in_features]`` global-graph outputs of masked nodes -> ``[M, out_features]`` predicted features."""
        out: torch.Tensor = self.mlp(node_features)
        return out
