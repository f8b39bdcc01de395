from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vectornet.vectorize.heading import estimate_heading


def _one(history: list[list[float]], valid: list[bool] | None = None, source: float = np.nan, **kw: object) -> float:
    h = np.asarray(history, dtype=np.float64)[None]
    v = np.ones(h.shape[:2], bool) if valid is None else np.asarray(valid, bool)[None]
    kwargs = {"min_displacement_m": 0.5, **kw}
    return float(estimate_heading(h, v, np.array([source]), **kwargs)[0])  # type: ignore[arg-type]


def test_from_motion() -> None:
    assert _one([[0, 0], [0, 1], [0, 2]]) == pytest.approx(np.pi / 2)


def test_source_heading_preferred_or_ignored() -> None:
    hist = [[0, 0], [1, 0], [2, 0]]
    assert _one(hist, source=1.0) == pytest.approx(1.0)
    assert _one(hist, source=1.0, use_source_heading=False) == pytest.approx(0.0)


def test_latest_long_enough_displacement_wins() -> None:
    # The last step jitters by 0.1 m backwards; the latest displacement of >= 0.5 m is from step 1.
    hist = [[-5, -5], [0, -1], [0, 0.0], [0.1, 0.0]]
    assert _one(hist) == pytest.approx(np.arctan2(1.0, 0.1))


def test_unobserved_steps_are_ignored() -> None:
    hist = [[0, -3], [100, 100], [0, 0]]
    assert _one(hist, valid=[True, False, True]) == pytest.approx(np.pi / 2)


def test_stopped_car_falls_back_to_source_or_zero() -> None:
    still = [[3, 3], [3.1, 3], [3, 3]]
    assert _one(still) == 0.0
    assert _one(still, source=2.0, use_source_heading=False) == pytest.approx(2.0)
    assert _one([[3, 3]]) == 0.0


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="current"):
        _one([[0, 0], [1, 0]], valid=[True, False])
    with pytest.raises(ValueError, match="history must be"):
        estimate_heading(np.zeros((2, 3)), np.ones((2, 3), bool), np.zeros(2), min_displacement_m=0.5)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(
        st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)), min_size=4, max_size=4), min_size=1, max_size=5
    ),
    st.lists(st.sampled_from([np.nan, np.inf, 0.3, -2.0]), min_size=5, max_size=5),
    st.floats(0.0, 5.0),
)
def test_never_nan_and_batched_equals_single(
    tracks: list[list[tuple[float, float]]], sources: list[float], min_disp: float
) -> None:
    hist = np.array(tracks, dtype=np.float64)
    valid = np.ones(hist.shape[:2], bool)
    source = np.array(sources[: hist.shape[0]])
    out = estimate_heading(hist, valid, source, min_displacement_m=min_disp)
    assert np.isfinite(out).all()
    for k in range(hist.shape[0]):
        one = estimate_heading(hist[k : k + 1], valid[k : k + 1], source[k : k + 1], min_displacement_m=min_disp)
        assert out[k] == one[0]
        if np.isfinite(source[k]):
            assert out[k] == source[k]
