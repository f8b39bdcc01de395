"""Motion of synthetic agents: vehicles drive along routes with car following (IDM), stop signs and yielding.

Vehicles move along the arc length ``s`` of their route; every time step updates all of them at
once with numpy (one sorted search for who is ahead on each lane segment, then the Intelligent
Driver Model). Positions come from interpolating the route polylines at ``s`` plus a lateral
lane-change offset.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from vectornet.data.synthetic.roads import ROUTE_KEY_STRIDE, Routes

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B8 = npt.NDArray[np.bool_]

HARD_DECEL: Final = 5.0  # a driver who would need more than this to stop for a line or crosswalk goes on
MAX_DECEL: Final = 7.0
YIELD_DECEL: Final = 2.5  # drivers yield to a pedestrian only if they can stop comfortably
STOPPED_SPEED: Final = 0.3
AT_LINE_M: Final = 3.0
CROSSWALK_STANDOFF_M: Final = 1.0
IDM_EXPONENT: Final = 4
# Positions on lane segments stay far below this, so (segment, position) can be searched as one sorted key.
SEGMENT_KEY_STRIDE: Final = 1.0e4


@dataclass(frozen=True)
class Drivers:
    """Initial state and IDM parameters of the simulated vehicles, one entry per vehicle."""

    route: I64
    s0: F64
    v0: F64  # initial speed
    desired_speed: F64  # 0 for vehicles that stand still all scene
    headway: F64
    accel: F64
    decel: F64
    min_gap: F64
    length: F64
    stop_dwell: I64  # steps a driver waits at a stop line


def locate(routes: Routes, route: I64, s: F64) -> tuple[I64, F64]:
    """Flat point index ``i`` (into ``routes.cum.ravel()``) and fraction so that ``s`` lies on segment ``i, i+1``."""
    points = routes.cum.shape[1]
    per_point = np.broadcast_to(route.reshape(route.shape + (1,) * (s.ndim - route.ndim)), s.shape)
    idx = np.searchsorted(routes.search_keys, s + per_point * ROUTE_KEY_STRIDE, side="right") - 1
    idx = np.clip(idx, per_point * points, per_point * points + points - 2)
    cum = routes.cum.ravel()
    frac = (s - cum[idx]) / (cum[idx + 1] - cum[idx])
    return idx, np.asarray(frac, dtype=np.float64)


def speed_envelope(routes: Routes, route: I64, s: F64) -> F64:
    """Highest speed at arc length ``s`` from which the curves ahead can be taken with comfortable braking."""
    idx, frac = locate(routes, route, s)
    v2 = routes.v2_ahead.ravel()
    return np.sqrt(np.maximum(v2[idx] + frac * (v2[idx + 1] - v2[idx]), 0.0))


def route_positions(routes: Routes, route: I64, s: F64, lateral: F64) -> tuple[F64, F64]:
    """Positions ``[..., 2]`` at arc length ``s`` shifted ``lateral`` metres to the left, and the route tangent."""
    idx, frac = locate(routes, route, s)
    pts = routes.xy.reshape(-1, 2)
    seg = pts[idx + 1] - pts[idx]
    tangent = seg / np.linalg.norm(seg, axis=-1, keepdims=True)
    normal = np.stack([-tangent[..., 1], tangent[..., 0]], axis=-1)
    xy = pts[idx] + frac[..., None] * seg + lateral[..., None] * normal
    return np.asarray(xy, dtype=np.float64), np.asarray(tangent, dtype=np.float64)


def leaders(routes: Routes, route: I64, s: F64, merging: B8) -> tuple[I64, F64]:
    """Each vehicle's nearest vehicle ahead on its own remaining route, and the centre-to-centre gap (inf: none).

    A vehicle not yet on its exit lane also counts as being on it, short of the lane's start by its
    remaining distance to the junction exit, so that vehicles heading into one lane from different
    approaches follow whoever is nearer the merge, long before they meet; ``merging`` says which
    vehicles take part (not those standing still all scene). Needs at least one vehicle.
    """
    return _leaders(routes.seg[route], routes.seg_start[route], s, merging)


def _leaders(seg: I64, seg_start: F64, s: F64, merging: B8) -> tuple[I64, F64]:
    n = s.size
    rows = np.arange(n)
    j = (s >= seg_start[:, 1]).astype(np.int64) + (s >= seg_start[:, 2])
    # Occupancies (segment, position on it) as one sorted key; each follower looks up the first one
    # ahead of it on each remaining segment of its route. Its own occupancies compare equal and are
    # skipped by searching to the right.
    occ_seg = np.concatenate([seg[rows, j], seg[:, 2]])
    occ_local = np.concatenate([s - seg_start[rows, j], s - seg_start[:, 2]])
    occ_valid = np.concatenate([np.ones(n, dtype=bool), (j < 2) & merging])
    occ_vehicle = np.concatenate([rows, rows])[occ_valid]
    keys = occ_seg[occ_valid] * SEGMENT_KEY_STRIDE + occ_local[occ_valid]
    order = np.argsort(keys)
    keys, occ_vehicle = keys[order], occ_vehicle[order]
    own_local = s[:, None] - seg_start
    pos = np.searchsorted(keys, seg * SEGMENT_KEY_STRIDE + own_local, side="right")
    hit = np.minimum(pos, keys.size - 1)
    ahead = keys[hit] - seg * SEGMENT_KEY_STRIDE
    found = (pos < keys.size) & (ahead < SEGMENT_KEY_STRIDE / 2) & (np.arange(3)[None, :] >= j[:, None])
    gap = np.where(found, ahead - own_local, np.inf)
    best = gap.argmin(axis=1)
    return occ_vehicle[hit[rows, best]].astype(np.int64), gap[rows, best]


def _interaction(v: F64, v_other: F64 | float, gap: F64, drivers: Drivers) -> F64:
    """IDM braking term for an obstacle ``gap`` metres ahead moving at ``v_other``."""
    dynamic = v * drivers.headway + v * (v - v_other) / (2 * np.sqrt(drivers.accel * drivers.decel))
    desired = drivers.min_gap + np.maximum(dynamic, 0.0)
    return np.asarray(-drivers.accel * (desired / np.maximum(gap, 0.2)) ** 2, dtype=np.float64)


def simulate(routes: Routes, drivers: Drivers, crosswalk_busy: B8, steps: int, dt: float) -> tuple[F64, F64]:
    """Arc length and speed ``[vehicles, steps]`` of all vehicles.

    Args:
        routes: the scene's routes.
        drivers: the vehicles' routes, initial states and driving parameters.
        crosswalk_busy: ``[arm slot, step]``, whether a pedestrian is on that arm's crosswalk.
        steps: number of steps to simulate, the initial state included.
        dt: step length, seconds.
    """
    r = drivers.route
    s, v = drivers.s0.astype(np.float64), drivers.v0.astype(np.float64)
    out_s = np.empty((r.size, steps))
    out_v = np.empty((r.size, steps))
    seg, seg_start = routes.seg[r], routes.seg_start[r]
    half = drivers.length / 2
    stop_s = routes.stop_s[r]
    released = ~np.isfinite(stop_s) | (s + half > stop_s)
    dwell = np.zeros(r.size, dtype=np.int64)
    moving = drivers.desired_speed > 0
    edge_s = np.stack([routes.crosswalk_in_s[r], routes.crosswalk_out_s[r]], axis=1)
    slots = np.stack([routes.crosswalk_in[r], routes.crosswalk_out[r]], axis=1)
    busy = (slots >= 0)[:, :, None] & crosswalk_busy[np.maximum(slots, 0)]  # [vehicle, in/out, step]
    for t in range(steps):
        out_s[:, t], out_v[:, t] = s, v
        if t == steps - 1:
            break
        front = s + half
        lead, centre_gap = _leaders(seg, seg_start, s, moving)
        brake = _interaction(v, v[lead], centre_gap - half - half[lead], drivers)

        # Standing obstacles: the stop line until the driver has waited there, and busy crosswalks.
        to_line = np.where(released, np.inf, stop_s - front)
        released |= (v**2 / (2 * np.maximum(to_line, 0.1)) > HARD_DECEL) | (to_line < -0.5)
        dwell += ~released & (v < STOPPED_SPEED) & (to_line < AT_LINE_M)
        released |= dwell >= drivers.stop_dwell
        to_edge = edge_s - front[:, None]
        blocked = busy[:, :, t] & (to_edge > 0) & (v[:, None] ** 2 / (2 * np.maximum(to_edge, 0.1)) < YIELD_DECEL)
        to_edge = np.where(blocked, to_edge - CROSSWALK_STANDOFF_M, np.inf).min(axis=1)
        standing = np.minimum(np.where(released, np.inf, to_line), to_edge) + drivers.min_gap
        brake = np.minimum(np.minimum(brake, 0.0), _interaction(v, 0.0, standing, drivers))

        v_free = np.minimum(drivers.desired_speed, speed_envelope(routes, r, s))
        free = drivers.accel * (1 - (v / np.maximum(v_free, 0.1)) ** IDM_EXPONENT)
        a = np.clip(free + brake, -MAX_DECEL, drivers.accel)
        v_next = np.where(moving, np.maximum(v + a * dt, 0.0), 0.0)
        s = s + 0.5 * (v + v_next) * dt
        v = v_next
    return out_s, out_v
