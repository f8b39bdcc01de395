"""The polylines nearest the target as decoder inputs (``ModelConfig.lane_skip`` / ``agent_skip``, beyond the paper).

The paper's decoder sees the scene only through the global graph's attention, and on Argoverse 1 that attention
stays close to uniform (docs/model.md): the target's output is then nearly the scene's mean value vector, in
which the lane the target drives on weighs as much as a lane 80 m away, and the car just ahead as much as one
parked across the junction. These give the decoder, beside its global feature, the subgraph features of the
``k`` map polylines (``lane_skip``) and of the ``k`` other agents (``agent_skip``) that come closest to the
target's current position (the frame's origin), nearest first, each with its distance and a presence flag, so
"the lane under me bends left" or "the car ahead is braking" is one linear layer away. Selection is by geometry
only, so it needs no lane topology (which the Argoverse 1 tables lack).
"""

from __future__ import annotations

from typing import Final

import torch

from vectornet.data.sample import Batch
from vectornet.model.global_graph import SceneLayout
from vectornet.vectorize.features import NUM_OBJECT_TYPES, X_END, X_START, Y_END, Y_START

# Distances are divided by this (metres) to keep them O(1) beside the unit-norm polyline features.
DISTANCE_SCALE_M: Final = 10.0
# Per selected polyline the decoder reads its feature plus (scaled distance, present).
EXTRA_PER_NEIGHBOUR: Final = 2


def polyline_squared_distances(batch: Batch) -> torch.Tensor:
    """``[sum P]``: each polyline's squared distance from its scene's origin (closest point of any of its segments).

    Squared, because the polylines are sorted on it: these elementary ops round the same in every runtime, while
    torch's CPU ``sqrt`` and ``norm`` differ from ONNX Runtime's in the last bit for about 1 % of the values, enough
    to swap two polylines that are equidistant to within it. :func:`nearest_polylines` takes the root of the few
    it selects.
    """
    start = batch.vectors[:, X_START : Y_START + 1]
    delta = batch.vectors[:, X_END : Y_END + 1] - start
    length2 = (delta * delta).sum(dim=1)
    # Projection of the origin on the segment, clamped to it; a zero-length segment is its start point.
    t = (-(start * delta).sum(dim=1) / length2.clamp(min=1e-12)).clamp(0.0, 1.0)
    closest = start + t.unsqueeze(1) * delta
    squared = (closest * closest).sum(dim=1)
    out: torch.Tensor = squared.new_full((batch.num_polylines,), float("inf")).scatter_reduce(
        0, batch.vector_polyline, squared, reduce="amin", include_self=True
    )
    return out


def map_polylines(batch: Batch) -> torch.Tensor:
    """``[sum P]`` bool: the map polylines."""
    return batch.polyline_category >= NUM_OBJECT_TYPES


def other_agents(batch: Batch) -> torch.Tensor:
    """``[sum P]`` bool: the agent polylines other than each scene's target."""
    agents = batch.polyline_category < NUM_OBJECT_TYPES
    return agents.index_fill(0, batch.target_polyline, False)


def nearest_polylines(
    squared_distance: torch.Tensor, offsets: torch.Tensor, layout: SceneLayout, k: int, candidates: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each scene's ``k`` candidate polylines nearest its origin; equidistant ones in polyline order.

    Args:
        squared_distance: ``[sum P]`` :func:`polyline_squared_distances`.
        offsets: the batch's ``polyline_offsets``.
        layout: the batch's scene layout.
        k: polylines per scene.
        candidates: ``[sum P]`` bool, the polylines that may be chosen.

    Returns:
        ``(index [B, k], distance [B, k])``: global polyline indices, nearest first, and their distances; a scene
        with fewer than ``k`` candidates has ``-1`` and ``inf`` in its missing slots.
    """
    squared_distance = squared_distance.masked_fill(~candidates, float("inf"))
    dense = squared_distance.new_full((layout.num_scenes * layout.max_polylines,), float("inf"))
    dense = dense.index_copy(0, layout.flat, squared_distance).view(layout.num_scenes, layout.max_polylines)
    # sym_min and an unconditional (possibly empty) pad instead of min() and an if: under torch.export the largest
    # scene is a data-dependent size, which neither a Python min nor a branch can read.
    take: int = torch.sym_min(k, layout.max_polylines)  # type: ignore[no-untyped-call]
    # A stable sort, not topk: topk orders equidistant polylines as its kernel happens to, which changed a scene's
    # forecast with the batch it was in (its width) and differs in ONNX Runtime; and about one Argoverse 1 scene in
    # six has two map polylines at exactly the same distance (lane pieces sharing the closest point). Ties go in
    # polyline order, in any batch and runtime.
    ordered = torch.sort(dense, dim=1, stable=True)
    nearest, position = ordered.values[:, :take].sqrt(), ordered.indices[:, :take]
    index = (position + offsets[:-1].unsqueeze(1)).masked_fill(torch.isinf(nearest), -1)
    pad = k - take
    index = torch.cat([index, index.new_full((layout.num_scenes, pad), -1)], dim=1)
    nearest = torch.cat([nearest, nearest.new_full((layout.num_scenes, pad), float("inf"))], dim=1)
    return index, nearest


def nearest_features(
    polylines: torch.Tensor, squared_distance: torch.Tensor, offsets: torch.Tensor, layout: SceneLayout, k: int,
    candidates: torch.Tensor,
) -> torch.Tensor:
    """``[B, k * (D + EXTRA_PER_NEIGHBOUR)]``: the nearest candidates' features ``[B, k, D]``, distance and flag."""
    index, distance = nearest_polylines(squared_distance, offsets, layout, k, candidates)
    present = index >= 0
    features = polylines.index_select(0, index.clamp(min=0).reshape(-1)).view(*index.shape, -1)
    features = features * present.unsqueeze(-1).to(features.dtype)
    scaled = torch.where(present, distance / DISTANCE_SCALE_M, torch.zeros_like(distance))
    extra = torch.stack([scaled, present.to(distance.dtype)], dim=-1).to(features.dtype)
    return torch.cat([features, extra], dim=-1).reshape(index.shape[0], -1)
