"""Heading of prediction targets at the current step, which fixes the rotation of their target frame."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
B8 = npt.NDArray[np.bool_]


def estimate_heading(
    history: F64,
    valid: B8,
    source_heading: F64,
    *,
    min_displacement_m: float,
    use_source_heading: bool = True,
) -> F64:
    """Headings (radians, map frame) of many targets at their current step, never NaN.

    In order of preference: the dataset's heading at the current step (when ``use_source_heading`` and
    it is finite); the direction of the latest displacement ending at the current step that is at least
    ``min_displacement_m`` long (so that a stopped car's position jitter does not decide it); the
    dataset's heading even when ``use_source_heading`` is off; 0.

    Args:
        history: ``[M, H, 2]`` history positions, the current step last.
        valid: ``[M, H]`` which history steps are observed; the current step must be.
        source_heading: ``[M]`` the dataset's heading at the current step, NaN where unknown.
        min_displacement_m: shortest displacement trusted for a direction.
        use_source_heading: prefer the dataset's heading where it has one.

    Returns:
        ``[M]`` headings.
    """
    history = np.asarray(history, dtype=np.float64)
    valid = np.asarray(valid, dtype=np.bool_)
    source = np.asarray(source_heading, dtype=np.float64).reshape(-1)
    if history.ndim != 3 or history.shape[2] != 2 or valid.shape != history.shape[:2]:
        raise ValueError(f"history must be [M, H, 2] with valid [M, H], got {history.shape} and {valid.shape}")
    if history.shape[1] == 0:
        raise ValueError("history needs at least the current step")
    if not valid[:, -1].all():
        raise ValueError("every target must be observed at its current (last history) step")

    disp = history[:, -1:, :] - history  # [M, H, 2]: from each past step to the current one
    length = np.hypot(disp[..., 0], disp[..., 1])
    long_enough = valid & (length >= min_displacement_m) & (length > 0)
    long_enough[:, -1] = False
    has_motion = long_enough.any(axis=1)
    # The latest qualifying step: the last True along H.
    latest = history.shape[1] - 1 - np.argmax(long_enough[:, ::-1], axis=1)
    rows = np.arange(history.shape[0])
    chosen = disp[rows, latest]
    from_motion = np.arctan2(chosen[:, 1], chosen[:, 0])

    source_ok = np.isfinite(source)
    fallback = np.where(source_ok, source, 0.0)
    heading = np.where(has_motion, from_motion, fallback)
    if use_source_heading:
        heading = np.where(source_ok, source, heading)
    return heading.astype(np.float64)
