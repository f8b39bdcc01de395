"""Scenes to target-centric vector sets (paper §3.1).

Map polylines are resampled at a uniform spatial distance and trajectories are taken at the data's
temporal step; consecutive key points become vectors ``[d_start, d_end, attributes]`` (layout in
:mod:`vectornet.vectorize.features`), long polylines are split into pieces, and every coordinate is
expressed in the frame of one prediction target. The work is numpy over all polylines of a scene at
once; the only Python loop is over the (few) targets of a scene.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vectornet.data.sample import Sample, to_local_frame
from vectornet.data.scenario import ObjectType, PolylineKind, Scenario, TrackRole, TurnDirection
from vectornet.errors import EMPTY_MAP, INVALID, NO_TARGET, SHORT_HISTORY, ScenarioError
from vectornet.vectorize.config import VectorizeConfig
from vectornet.vectorize.features import (
    CATEGORY_ONE_HOT,
    INTERSECTION,
    NUM_FEATURES,
    NUM_OBJECT_TYPES,
    SPEED_LIMIT,
    SPEED_LIMIT_SCALE,
    TIMESTAMP,
    TRAFFIC_CONTROL,
    TURN_LEFT,
    TURN_RIGHT,
    X_END,
    X_START,
    Y_END,
    Y_START,
)
from vectornet.vectorize.heading import estimate_heading
from vectornet.vectorize.resample import offsets_from_counts, ragged_arange, resample_polylines

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B8 = npt.NDArray[np.bool_]

_POLYGON_KINDS = np.array([k for k in PolylineKind if k.is_polygon], dtype=np.int8)
_NUM_ATTRIBUTES = 5  # turn_left, turn_right, traffic_control, intersection, speed_limit


@dataclass(frozen=True)
class _Window:
    """The time window of a scene: ``history`` steps ending at ``current``, then ``future`` steps."""

    history: int
    future: int
    current: int

    @property
    def first(self) -> int:
        return self.current - self.history + 1

    @property
    def length(self) -> int:
        return self.history + self.future


@dataclass(frozen=True)
class _Polylines:
    """Points of many polylines (grouped, in a fixed order) with per-point times and per-polyline attributes."""

    xy: F64  # [N, 2], map frame (target frame once taken for one target)
    offsets: I64  # [P + 1]
    time: F64  # [N], seconds relative to the current step (0 for map points)
    category: I64  # [P]
    attributes: F32  # [P, _NUM_ATTRIBUTES]

    @property
    def num_polylines(self) -> int:
        return int(self.offsets.size - 1)

    @property
    def polyline_of_point(self) -> I64:
        return np.repeat(np.arange(self.num_polylines, dtype=np.int64), np.diff(self.offsets))

    @staticmethod
    def concatenate(parts: list[_Polylines]) -> _Polylines:
        return _Polylines(
            xy=np.concatenate([p.xy for p in parts]),
            offsets=offsets_from_counts(np.concatenate([np.diff(p.offsets) for p in parts])),
            time=np.concatenate([p.time for p in parts]),
            category=np.concatenate([p.category for p in parts]),
            attributes=np.concatenate([p.attributes for p in parts]),
        )


def _window_of(scenario: Scenario, config: VectorizeConfig) -> _Window:
    history = config.history_steps if config.history_steps is not None else scenario.history_steps
    future = config.future_steps if config.future_steps is not None else scenario.future_steps
    current = config.current_step if config.current_step is not None else history - 1
    if history < 1 or future < 0 or current < 0:
        raise ScenarioError(
            INVALID,
            f"bad window: history_steps={history}, future_steps={future}, current_step={current}",
            scenario_id=scenario.scenario_id,
        )
    return _Window(history=history, future=future, current=current)


def _dense_tracks(scenario: Scenario, window: _Window) -> tuple[F64, B8, F64]:
    """Positions ``[K, W, 2]``, validity ``[K, W]`` and source headings ``[K, W]`` over the window."""
    tracks = scenario.tracks
    step = tracks.timestep.astype(np.int64) - window.first
    inside = (step >= 0) & (step < window.length)
    rows = tracks.track_index[inside]
    cols = step[inside]
    xy = np.zeros((tracks.num_tracks, window.length, 2), dtype=np.float64)
    valid = np.zeros((tracks.num_tracks, window.length), dtype=np.bool_)
    heading = np.full((tracks.num_tracks, window.length), np.nan, dtype=np.float64)
    xy[rows, cols] = tracks.xy[inside]
    valid[rows, cols] = True
    heading[rows, cols] = tracks.heading[inside]
    return xy, valid, heading


def _select_targets(scenario: Scenario, config: VectorizeConfig, window: _Window, xy: F64, valid: B8) -> I64:
    """Track indices of the eligible targets; raises ScenarioError when there is none."""
    tracks = scenario.tracks
    h = window.history
    if config.targets == "focal":
        candidate = tracks.role == TrackRole.FOCAL
    elif config.targets == "focal_and_scored":
        candidate = np.isin(tracks.role, [TrackRole.FOCAL, TrackRole.SCORED])
    elif config.targets == "all":
        types = [int(ObjectType.parse(name)) for name in config.target_object_types]
        candidate = np.isin(tracks.object_type, types)
        if config.target_full_window:
            candidate &= valid.all(axis=1)
    else:
        raise ValueError(f"unknown target mode {config.targets!r}")

    current_ok = valid[:, h - 1]
    history_count = valid[:, :h].sum(axis=1)
    history_ok = history_count >= config.min_history_steps
    future_ok = np.logical_or(valid[:, h:].all(axis=1), not config.require_full_future)
    eligible = candidate & current_ok & history_ok & future_ok
    if config.targets == "all" and config.target_min_motion_m > 0:
        first = xy[np.arange(len(xy)), np.argmax(valid, axis=1)]
        motion = np.where(valid, np.linalg.norm(xy - first[:, None], axis=2), 0.0).max(axis=1, initial=0.0)
        eligible &= motion >= config.target_min_motion_m
    if eligible.any():
        return np.flatnonzero(eligible)

    sid = scenario.scenario_id
    if not candidate.any():
        what = (
            "focal track"
            if config.targets == "focal"
            else "focal or scored track"
            if config.targets == "focal_and_scored"
            else f"track of types {list(config.target_object_types)}"
            + (f" observed at all {window.length} window steps" if config.target_full_window else "")
        )
        raise ScenarioError(NO_TARGET, f"no {what}", scenario_id=sid)
    k = int(np.flatnonzero(candidate)[0])
    name = tracks.ids[k]
    if not current_ok[k]:
        raise ScenarioError(
            SHORT_HISTORY, f"target track {name} is not observed at the current step {window.current}", scenario_id=sid
        )
    if not history_ok[k]:
        raise ScenarioError(
            SHORT_HISTORY,
            f"target track {name} has {int(history_count[k])} observed history steps, "
            f"fewer than min_history_steps={config.min_history_steps}",
            scenario_id=sid,
        )
    if not future_ok[k]:
        raise ScenarioError(
            NO_TARGET,
            f"target track {name} is not observed at every one of the {window.future} future steps",
            scenario_id=sid,
        )
    raise ScenarioError(
        NO_TARGET,
        f"no candidate target moves at least target_min_motion_m={config.target_min_motion_m}",
        scenario_id=sid,
    )


def _agent_polylines(scenario: Scenario, window: _Window, xy: F64, valid: B8) -> _Polylines:
    """Every track's observed history (never the future) as one polyline per track, track order."""
    h = window.history
    hist_valid = valid[:, :h]
    track, step = np.nonzero(hist_valid)
    num = scenario.tracks.num_tracks
    return _Polylines(
        xy=xy[track, step],
        offsets=offsets_from_counts(hist_valid.sum(axis=1).astype(np.int64)),
        time=(step - (h - 1)).astype(np.float64) / scenario.hz,
        category=scenario.tracks.object_type.astype(np.int64),
        attributes=np.zeros((num, _NUM_ATTRIBUTES), dtype=np.float32),
    )


def _in_reach(scenario: Scenario, origins: F64, radius: float) -> I64:
    """Map polylines whose bounding box comes within ``radius`` of some origin (a superset of those in range).

    Resampled points lie on the original segments, so no polyline outside this set can have one in range:
    filtering first saves resampling the far side of a large map tile.
    """
    m = scenario.map
    nonempty = np.flatnonzero(np.diff(m.offsets) > 0)
    starts = m.offsets[nonempty]
    lo = np.minimum.reduceat(m.xy, starts, axis=0) if starts.size else np.zeros((0, 2))
    hi = np.maximum.reduceat(m.xy, starts, axis=0) if starts.size else np.zeros((0, 2))
    # reduceat runs each group to the next start, so a group followed by empty polylines still ends right.
    gap = np.maximum(lo[None] - origins[:, None], 0.0) + np.maximum(origins[:, None] - hi[None], 0.0)
    reach: B8 = (np.einsum("mpk,mpk->mp", gap, gap) <= radius * radius).any(axis=0)
    return nonempty[reach].astype(np.int64)


def _map_polylines(scenario: Scenario, config: VectorizeConfig, chosen: I64) -> _Polylines:
    """The chosen map polylines resampled at ``config.map_resample_m``, polygons closed."""
    m = scenario.map
    rows, counts = _gather(m.offsets, chosen)
    kind = m.kind[chosen]
    xy, offsets = resample_polylines(
        m.xy[rows], offsets_from_counts(counts), config.map_resample_m, closed=np.isin(kind, _POLYGON_KINDS)
    )
    speed = m.speed_limit[chosen]
    attributes = np.stack(
        [
            m.turn_direction[chosen] == TurnDirection.LEFT,
            m.turn_direction[chosen] == TurnDirection.RIGHT,
            m.has_traffic_control[chosen],
            m.is_intersection[chosen],
            np.where(np.isfinite(speed), speed / SPEED_LIMIT_SCALE, 0.0),
        ],
        axis=1,
    ).astype(np.float32)
    return _Polylines(
        xy=xy,
        offsets=offsets,
        time=np.zeros(xy.shape[0], dtype=np.float64),
        category=NUM_OBJECT_TYPES + kind.astype(np.int64),
        attributes=attributes.reshape(chosen.size, _NUM_ATTRIBUTES),
    )


def _near(local: F64, polyline_of_point: I64, num_polylines: int, radius: float) -> B8:
    """Polylines with any point within ``radius`` of the origin."""
    close = np.einsum("ij,ij->i", local, local) <= radius * radius
    return np.bincount(polyline_of_point[close], minlength=num_polylines) > 0


def _gather(offsets: I64, chosen: I64) -> tuple[I64, I64]:
    """Point rows of the chosen polylines, in the chosen order, and their point counts."""
    counts = offsets[chosen + 1] - offsets[chosen]
    group, within = ragged_arange(counts)
    return offsets[chosen][group] + within, counts


def _take(lines: _Polylines, points: F64, chosen: I64) -> _Polylines:
    """The chosen polylines of ``lines``, in the chosen order, with ``points`` (``lines.xy`` transformed)."""
    rows, counts = _gather(lines.offsets, chosen)
    return _Polylines(
        xy=points[rows],
        offsets=offsets_from_counts(counts),
        time=lines.time[rows],
        category=lines.category[chosen],
        attributes=lines.attributes[chosen],
    )


def chain_and_split(counts: I64, reverse: B8, max_vectors: int) -> tuple[I64, I64, I64, I64]:
    """Vectors between consecutive points of polylines, split into pieces of at most ``max_vectors``.

    A polyline of a single point becomes one zero-length vector. Pieces of ``reverse`` polylines are
    counted from the end, so that a trajectory's first piece holds its latest vectors (the target's
    polyline 0 then always ends at the current step); vectors stay in point order within a piece.

    Args:
        counts: ``[P]`` points per polyline (each >= 1), polylines stored consecutively.
        reverse: ``[P]`` which polylines are split from their end.
        max_vectors: largest number of vectors in one piece, >= 1.

    Returns:
        ``(start, end, piece, source)``: start and end point rows of every vector ``[V]``, the piece
        of every vector ``[V]`` (non-decreasing) and the input polyline of every piece ``[Q]``.
    """
    if max_vectors < 1:
        raise ValueError(f"max_vectors_per_polyline must be >= 1, got {max_vectors}")
    vec_counts = np.maximum(counts - 1, 1)
    point_offsets = offsets_from_counts(counts)
    poly, j = ragged_arange(vec_counts)
    start = point_offsets[poly] + j
    end = np.minimum(start + 1, point_offsets[poly + 1] - 1)
    pieces = (vec_counts + max_vectors - 1) // max_vectors
    local = np.where(reverse[poly], (vec_counts[poly] - 1 - j) // max_vectors, j // max_vectors)
    piece = offsets_from_counts(pieces)[poly] + local
    if reverse.any():
        order = np.argsort(piece, kind="stable")
        start, end, piece = start[order], end[order], piece[order]
    source = np.repeat(np.arange(counts.size, dtype=np.int64), pieces)
    return start, end, piece, source


def _vectors(lines: _Polylines, num_agents: int, max_vectors: int) -> tuple[F32, I64, I64, F32]:
    """Feature rows, polyline of every vector, category and id coordinates of every polyline.

    ``lines`` holds target-frame points; its first ``num_agents`` polylines are trajectories.
    """
    counts = np.diff(lines.offsets)
    reverse = np.arange(counts.size) < num_agents
    start, end, piece, source = chain_and_split(counts, reverse, max_vectors)
    num_vec = start.size
    vectors = np.zeros((num_vec, NUM_FEATURES), dtype=np.float32)
    vectors[:, X_START : Y_START + 1] = lines.xy[start]
    vectors[:, X_END : Y_END + 1] = lines.xy[end]
    vec_source = source[piece]
    vectors[np.arange(num_vec), CATEGORY_ONE_HOT + lines.category[vec_source]] = 1.0
    vectors[:, TIMESTAMP] = lines.time[end]
    vectors[:, [TURN_LEFT, TURN_RIGHT, TRAFFIC_CONTROL, INTERSECTION, SPEED_LIMIT]] = lines.attributes[vec_source]
    piece_offsets = offsets_from_counts(np.bincount(piece, minlength=source.size))
    id_xy = np.minimum.reduceat(vectors[:, X_START : Y_START + 1], piece_offsets[:-1], axis=0)
    return vectors, piece, lines.category[source], id_xy.astype(np.float32)


def vectorize_scenario(scenario: Scenario, config: VectorizeConfig) -> list[Sample]:
    """One target-centric :class:`Sample` per eligible target of a scene.

    Args:
        scenario: the scene.
        config: the vectorization settings.

    Returns:
        The samples, in track order of their targets.

    Raises:
        ScenarioError: ``non_finite_coordinates`` / ``invalid`` for a broken scene, ``no_target`` when no
            track is an eligible target, ``short_history`` when the target is not observed at the current
            step or at fewer than ``min_history_steps`` history steps, ``empty_map`` when the map is
            required and the scene has no map polyline at all.
    """
    scenario.validate()
    window = _window_of(scenario, config)
    xy, valid, source_heading = _dense_tracks(scenario, window)
    targets = _select_targets(scenario, config, window, xy, valid)
    if config.include_map and scenario.map.num_polylines == 0:
        raise ScenarioError(EMPTY_MAP, "the scene has no map polylines", scenario_id=scenario.scenario_id)

    h = window.history
    headings = estimate_heading(
        xy[targets, :h],
        valid[targets, :h],
        source_heading[targets, h - 1],
        min_displacement_m=config.heading_min_displacement_m,
        use_source_heading=config.use_source_heading,
    )
    agents = _agent_polylines(scenario, window, xy, valid)
    agent_of_point = agents.polyline_of_point
    map_lines = (
        _map_polylines(scenario, config, _in_reach(scenario, xy[targets, h - 1], config.map_radius_m))
        if config.include_map
        else None
    )
    map_of_point = map_lines.polyline_of_point if map_lines is not None else np.zeros(0, np.int64)

    samples = []
    for target, heading in zip(targets.tolist(), headings.tolist(), strict=True):
        origin = xy[target, h - 1].copy()
        agent_local = to_local_frame(agents.xy, origin, heading)
        others = np.zeros(0, dtype=np.int64)
        if config.include_agents:
            near = _near(agent_local, agent_of_point, scenario.tracks.num_tracks, config.agent_radius_m)
            near[target] = False
            others = np.flatnonzero(near)
        chosen_agents = np.concatenate([[target], others]).astype(np.int64)
        parts = [_take(agents, agent_local, chosen_agents)]
        if map_lines is not None:
            map_local = to_local_frame(map_lines.xy, origin, heading)
            near_map = _near(map_local, map_of_point, map_lines.num_polylines, config.map_radius_m)
            parts.append(_take(map_lines, map_local, np.flatnonzero(near_map)))
        vectors, vector_polyline, polyline_category, id_xy = _vectors(
            _Polylines.concatenate(parts), chosen_agents.size, config.max_vectors_per_polyline
        )
        track_local = to_local_frame(xy[target], origin, heading)
        track_local[~valid[target]] = 0.0
        samples.append(
            Sample(
                scenario_id=scenario.scenario_id,
                track_id=scenario.tracks.ids[target],
                vectors=vectors,
                vector_polyline=vector_polyline,
                polyline_category=polyline_category,
                polyline_id_xy=id_xy,
                target_polyline=0,
                history=track_local[:h].astype(np.float32),
                history_valid=valid[target, :h].copy(),
                future=track_local[h:].astype(np.float32),
                future_valid=valid[target, h:].copy(),
                origin=origin,
                heading=float(heading),
            )
        )
    return samples
