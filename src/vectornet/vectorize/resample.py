"""Uniform arc-length resampling of many polylines at once (paper §3.1: key points at the same spatial distance).

All polylines of a scene are resampled together on one flattened arc-length parameterisation, so the
cost is a handful of numpy calls per scene whatever the number of polylines.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B8 = npt.NDArray[np.bool_]

# Polylines shorter than this fraction of the spacing count as a single point; it also keeps the last
# interior sample from landing on (a rounding error away from) the end point.
_LENGTH_EPS: Final = 1e-6


def offsets_from_counts(counts: I64) -> I64:
    """Exclusive prefix sum with a leading 0: ``counts`` -> ``offsets`` of length ``len(counts) + 1``."""
    out = np.zeros(counts.size + 1, dtype=np.int64)
    np.cumsum(counts, out=out[1:])
    return out


def ragged_arange(counts: I64) -> tuple[I64, I64]:
    """For groups of sizes ``counts``: the group of every element and its index within its group."""
    group = np.repeat(np.arange(counts.size, dtype=np.int64), counts)
    within = np.arange(group.size, dtype=np.int64) - np.repeat(offsets_from_counts(counts)[:-1], counts)
    return group, within


def close_polygons(xy: F64, offsets: I64, closed: B8) -> tuple[F64, I64]:
    """Append each closed polyline's first point to its end (unless it already ends there).

    Args:
        xy: ``[N, 2]`` points of all polylines, grouped by polyline.
        offsets: ``[P + 1]`` point offsets.
        closed: ``[P]`` which polylines are polygons.

    Returns:
        The new points and offsets.
    """
    counts = np.diff(offsets)
    first = offsets[:-1]
    last = offsets[1:] - 1
    need = closed & (counts >= 2)
    need[need] = np.any(xy[first[need]] != xy[last[need]], axis=1)
    if not need.any():
        return xy, offsets
    new_xy = np.insert(xy, offsets[1:][need], xy[first[need]], axis=0)
    return new_xy, offsets_from_counts(counts + need)


def resample_polylines(xy: F64, offsets: I64, spacing: float, closed: B8 | None = None) -> tuple[F64, I64]:
    """Resample polylines at a uniform arc-length spacing, keeping each start and end point.

    Points lie at arc lengths ``0, spacing, 2 * spacing, ...`` along each polyline, followed by its
    original end point (so only the last piece may be shorter). A polyline of zero length becomes a
    single point; an empty polyline stays empty. Closed polylines (polygons) are closed first, so their
    resampled end point is their start point.

    Args:
        xy: ``[N, 2]`` points of all polylines, grouped by polyline.
        offsets: ``[P + 1]`` point offsets (polyline ``k`` is ``xy[offsets[k]:offsets[k + 1]]``).
        spacing: distance between consecutive key points, > 0.
        closed: ``[P]`` which polylines are polygons; None means none.

    Returns:
        ``(points [M, 2], offsets [P + 1])`` of the resampled polylines, in the same polyline order.
    """
    if not spacing > 0:
        raise ValueError(f"resample spacing must be > 0, got {spacing}")
    xy = np.asarray(xy, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.int64)
    if closed is not None:
        xy, offsets = close_polygons(xy, offsets, np.asarray(closed, dtype=np.bool_))
    counts = np.diff(offsets)
    num_poly = counts.size
    if xy.shape[0] == 0:
        return np.zeros((0, 2), np.float64), np.zeros(num_poly + 1, np.int64)

    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    # A unit gap between polylines keeps the flattened parameter strictly increasing across them, so one
    # searchsorted never lands a query of one polyline on a segment of another.
    boundary = offsets[1:-1] - 1
    boundary = boundary[(boundary >= 0) & (boundary < seg.size)]
    seg_param = seg.copy()
    seg_param[boundary] = 1.0
    seg[boundary] = 0.0
    cum = np.concatenate([[0.0], np.cumsum(seg_param)])

    nonempty = counts > 0
    first = np.minimum(offsets[:-1], xy.shape[0] - 1)
    last = np.maximum(offsets[1:] - 1, 0)
    start_param = cum[first]
    length = np.where(nonempty, cum[last] - start_param, 0.0)
    eps = _LENGTH_EPS * spacing
    has_length = length > eps
    # Interior samples at j * spacing < length - eps; the end point is appended separately.
    interior = np.where(has_length, np.ceil((length - eps) / spacing), 1.0).astype(np.int64)
    interior = np.where(nonempty, interior, 0)
    out_counts = interior + has_length
    out_offsets = offsets_from_counts(out_counts)

    poly, j = ragged_arange(interior)
    query = start_param[poly] + j * spacing
    idx = np.searchsorted(cum, query, side="right") - 1
    # Queries sit inside their polyline, so idx is its last point only for single-point polylines.
    idx = np.clip(idx, first[poly], last[poly])
    nxt = np.minimum(idx + 1, last[poly])
    seg_len = np.where(nxt > idx, np.append(seg, 0.0)[idx], 0.0)
    frac = np.divide(query - cum[idx], seg_len, out=np.zeros_like(query), where=seg_len > 0)
    samples = xy[idx] + frac[:, None] * (xy[nxt] - xy[idx])

    out = np.empty((int(out_offsets[-1]), 2), dtype=np.float64)
    out[out_offsets[poly] + j] = samples
    ends = np.flatnonzero(has_length)
    out[out_offsets[ends] + interior[ends]] = xy[last[ends]]
    return out, out_offsets
