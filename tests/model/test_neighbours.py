from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vectornet.data.sample import Batch, Sample, collate
from vectornet.model import ModelConfig, VectorNet
from vectornet.model.global_graph import SceneLayout
from vectornet.model.neighbours import (
    DISTANCE_SCALE_M,
    EXTRA_PER_NEIGHBOUR,
    map_polylines,
    nearest_features,
    nearest_polylines,
    other_agents,
    polyline_squared_distances,
)
from vectornet.vectorize.features import NUM_FEATURES, NUM_OBJECT_TYPES, X_START, Y_END

MAP = NUM_OBJECT_TYPES  # the first map category


def _scene(segments: list[list[tuple[float, float, float, float]]], categories: list[int], name: str) -> Sample:
    """A scene whose polyline ``i`` is the list of segments ``segments[i]`` ``(x0, y0, x1, y1)``; target 0."""
    flat = [seg for line in segments for seg in line]
    vectors = np.zeros((len(flat), NUM_FEATURES), dtype=np.float32)
    vectors[:, X_START : Y_END + 1] = np.asarray(flat, dtype=np.float32)
    return Sample(
        scenario_id=name, track_id="t", vectors=vectors,
        vector_polyline=np.repeat(np.arange(len(segments)), [len(line) for line in segments]),
        polyline_category=np.asarray(categories, dtype=np.int64),
        polyline_id_xy=np.zeros((len(segments), 2), dtype=np.float32), target_polyline=0,
        history=np.linspace([-2.0, 0.0], [0.0, 0.0], 10).astype(np.float32), history_valid=np.ones(10, dtype=np.bool_),
        future=np.zeros((30, 2), dtype=np.float32), future_valid=np.ones(30, dtype=np.bool_),
        origin=np.zeros(2), heading=0.0,
    )


def _batch() -> Batch:
    first = _scene(
        [[(-2.0, 0.0, 0.0, 0.0)], [(5.0, -1.0, 5.0, 1.0)], [(1.0, 1.0, 2.0, 2.0), (2.0, 2.0, 9.0, 9.0)],
         [(0.0, 9.0, 0.0, 9.0)]],
        [0, MAP, MAP, MAP + 1], name="a",
    )
    second = _scene([[(-3.0, 0.0, 0.0, 0.0)], [(0.0, 4.0, 1.0, 4.0)], [(0.0, 1.0, 1.0, 1.0)]], [0, MAP, 0], name="b")
    return collate([first, second])


def test_distances_are_to_the_closest_point_of_any_segment() -> None:
    squared = polyline_squared_distances(_batch())
    expected = torch.tensor([0.0, 5.0, math.sqrt(2.0), 9.0, 0.0, 4.0, 1.0]) ** 2
    torch.testing.assert_close(squared, expected)


def _layout(batch: Batch) -> SceneLayout:
    return SceneLayout.build(batch.polyline_scene, batch.polyline_offsets)


def _nearest(batch: Batch, k: int, candidates: Callable[[Batch], torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    return nearest_polylines(polyline_squared_distances(batch), batch.polyline_offsets, _layout(batch), k,
                             candidates(batch))


@settings(max_examples=40, deadline=None)
@given(angle=st.floats(-math.pi, math.pi), seed=st.integers(0, 2**16))
def test_selection_is_invariant_to_rotating_the_scene_about_the_target(angle: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    segments = [[tuple(rng.uniform(-30.0, 30.0, size=4)) for _ in range(int(rng.integers(1, 4)))] for _ in range(6)]
    batch = collate([_scene(segments, [0, MAP, MAP, MAP, 0, 0], name="r")])
    c, s = math.cos(angle), math.sin(angle)
    rotation = torch.tensor([[c, -s], [s, c]])
    vectors = batch.vectors.clone()
    for column in (X_START, X_START + 2):
        vectors[:, column : column + 2] = vectors[:, column : column + 2] @ rotation.T
    rotated = dataclasses.replace(batch, vectors=vectors)
    torch.testing.assert_close(polyline_squared_distances(rotated), polyline_squared_distances(batch), atol=1e-3,
                               rtol=1e-5)
    for candidates in (map_polylines, other_agents):
        a, _ = _nearest(batch, 2, candidates)
        b, _ = _nearest(rotated, 2, candidates)
        assert sorted(a.tolist()[0]) == sorted(b.tolist()[0])


def test_candidates_are_the_map_or_the_agents_other_than_the_target() -> None:
    batch = _batch()
    assert map_polylines(batch).tolist() == [False, True, True, True, False, True, False]
    assert other_agents(batch).tolist() == [False, False, False, False, False, False, True]


def test_nearest_polylines_stay_in_their_scene_sort_by_distance_and_pad() -> None:
    batch = _batch()
    index, distance = _nearest(batch, 3, map_polylines)
    assert index.tolist() == [[2, 1, 3], [5, -1, -1]]
    torch.testing.assert_close(distance[0], torch.tensor([math.sqrt(2.0), 5.0, 9.0]))
    assert distance[1, 0].item() == pytest.approx(4.0)
    assert torch.isinf(distance[1, 1:]).all()
    agents, _ = _nearest(batch, 1, other_agents)
    assert agents.tolist() == [[-1], [6]]


def test_more_slots_than_polylines_pad_to_k() -> None:
    batch = _batch()
    index, _ = _nearest(batch, 6, map_polylines)
    assert index.shape == (2, 6)
    assert index[1].tolist() == [5, -1, -1, -1, -1, -1]


def test_features_carry_the_polyline_its_distance_and_a_flag() -> None:
    batch = _batch()
    polylines = torch.arange(batch.num_polylines, dtype=torch.float32).unsqueeze(1).repeat(1, 3) + 1.0
    out = nearest_features(polylines, polyline_squared_distances(batch), batch.polyline_offsets, _layout(batch), 2,
                           map_polylines(batch))
    out = out.view(2, 2, 3 + EXTRA_PER_NEIGHBOUR)
    torch.testing.assert_close(out[0, 0], torch.tensor([3.0, 3.0, 3.0, math.sqrt(2.0) / DISTANCE_SCALE_M, 1.0]))
    torch.testing.assert_close(out[1, 0], torch.tensor([6.0, 6.0, 6.0, 4.0 / DISTANCE_SCALE_M, 1.0]))
    assert torch.equal(out[1, 1], torch.zeros(5))


def test_skips_widen_the_decoder_and_read_the_nearest_polylines() -> None:
    batch = _batch()
    config = ModelConfig(hidden=16, global_width=16, decoder_hidden=16, lane_skip=2, agent_skip=1, cv_residual=False,
                         node_completion=True)
    torch.manual_seed(0)
    model = VectorNet(config).eval()
    assert model.decoder.mlp[0].in_features == 32 + 3 * (16 + EXTRA_PER_NEIGHBOUR)
    vectors = batch.vectors.clone()
    vectors[6, X_START + 1] = vectors[6, Y_END] = 6.0  # the second scene's only lane moves away
    with torch.no_grad():
        before = model(batch).trajectories
        after = model(dataclasses.replace(batch, vectors=vectors)).trajectories
    torch.testing.assert_close(before[0], after[0])
    assert not torch.allclose(before[1], after[1])
    with torch.no_grad():
        model.decoder.mlp[0].weight[:, 32:] = 0.0  # the neighbour columns
        assert not torch.allclose(model(batch).trajectories, before)
    generator = torch.Generator().manual_seed(0)
    model.train()
    prediction = model(batch, node_mask=model.sample_node_mask(batch, generator))
    assert prediction.trajectories.shape == (2, 1, 30, 2)


@pytest.mark.parametrize("name", ["lane_skip", "agent_skip"])
def test_skips_are_off_in_the_paper_model_and_validated(name: str) -> None:
    assert getattr(ModelConfig.paper(), name) == 0
    assert getattr(ModelConfig(), name) == 0
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match=name):
            ModelConfig(**{name: bad})


def _equidistant_scene(name: str) -> Sample:
    """A target and 12 map points, all exactly 5 m from it."""
    points = [(5, 0), (0, 5), (-5, 0), (0, -5), (3, 4), (4, 3), (-3, 4), (-4, 3), (3, -4), (4, -3), (-3, -4), (-4, -3)]
    return _scene([[(-2.0, 0.0, 0.0, 0.0)], *[[(x, y, x, y)] for x, y in points]], [0] + [MAP] * len(points), name)


def _wide_scene(polylines: int) -> Sample:
    return _scene([[(-2.0, 0.0, 0.0, 0.0)], *[[(40.0 + i, 1.0, 41.0 + i, 1.0)] for i in range(polylines)]],
                  [0] + [MAP] * polylines, "wide")


@pytest.mark.parametrize("width", [0, 20, 200, 1000])
def test_equidistant_polylines_are_taken_in_polyline_order_in_any_batch(width: int) -> None:
    """topk ordered these differently with the batch's widest scene (e.g. [9, 7, 8, 6, 10, 11] alone)."""
    scenes = [_equidistant_scene("ties")] + ([_wide_scene(width)] if width else [])
    index, distance = _nearest(collate(scenes), 6, map_polylines)
    assert index[0].tolist() == [1, 2, 3, 4, 5, 6]
    torch.testing.assert_close(distance[0], torch.full((6,), 5.0))


def test_a_skip_model_forecasts_a_scene_the_same_in_any_batch() -> None:
    torch.manual_seed(0)
    model = VectorNet(ModelConfig(hidden=16, global_width=16, decoder_hidden=16, lane_skip=6)).eval()
    with torch.no_grad():
        alone = model(collate([_equidistant_scene("ties")])).trajectories
        batched = model(collate([_equidistant_scene("ties"), _wide_scene(300)])).trajectories
    # A different choice among the tied polylines moves the forecast by centimetres or more; what remains is the
    # float32 rounding of GEMMs of another size (a few ulps of ~9 m on some CPUs).
    torch.testing.assert_close(batched[0], alone[0], rtol=0.0, atol=1e-5)
