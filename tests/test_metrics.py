from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch

from vectornet.metrics import MetricAccumulator


def random_inputs(seed: int, n: int = 20, k: int = 6, t: int = 30) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    gt = np.cumsum(rng.normal(size=(n, t, 2)), axis=1)
    traj = gt[:, None] + rng.normal(scale=2.0, size=(n, k, t, 2))
    probs = rng.dirichlet(np.ones(k), size=n)
    return traj, gt, probs


def test_matches_official_devkit_on_random_inputs() -> None:
    av2 = pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics")
    traj, gt, probs = random_inputs(0)
    acc = MetricAccumulator()
    half = 10
    for part in (slice(0, half), slice(half, None)):
        n = len(gt[part])
        acc.update(torch.from_numpy(traj[part]), gt[part], np.ones((n, 30), bool), probs[part], ["s"] * n, ["t"] * n)
    out = acc.compute()
    expected: dict[str, list[float]] = {}
    for i in range(len(gt)):
        ranked = traj[i][np.argsort(-probs[i], kind="stable")]
        ade, fde = av2.compute_ade(ranked, gt[i]), av2.compute_fde(ranked, gt[i])
        missed = av2.compute_is_missed_prediction(ranked, gt[i], miss_threshold_m=2.0)
        errors = np.linalg.norm(ranked[0] - gt[i], axis=-1)
        for name, value in {
            "ADE": ade[0], "DE@1s": errors[9], "DE@2s": errors[19], "DE@3s": errors[29],
            "minADE@1": ade[0], "minFDE@1": fde[0], "MR@1": missed[0],
            "minADE@6": ade[np.argmin(fde)], "minFDE@6": fde.min(), "MR@6": missed[np.argmin(fde)],
            "brier-minFDE@6": av2.compute_brier_fde(ranked, gt[i], np.sort(probs[i])[::-1])[np.argmin(fde)],
        }.items():
            expected.setdefault(name, []).append(float(value))
    assert set(out) == {*expected, "samples"}
    assert out["samples"] == len(gt)
    for name, values in expected.items():
        assert out[name] == pytest.approx(np.mean(values), rel=1e-12), name


def test_min_ade_is_the_ade_of_the_min_fde_mode() -> None:
    gt = np.zeros((1, 30, 2))
    good_end = np.zeros((30, 2))
    good_end[:-1, 0] = 5.0  # large ADE, exact endpoint
    close_overall = np.full((30, 2), 0.5)  # small ADE, endpoint 0.707 off
    traj = np.stack([good_end, close_overall] + [np.full((30, 2), 9.0)] * 4)[None]
    acc = MetricAccumulator()
    acc.update(traj, gt, np.ones((1, 30), bool), None, ["s"], ["t"])
    out = acc.compute()
    assert out["minFDE@6"] == 0.0
    assert out["minADE@6"] == pytest.approx(5.0 * 29 / 30)
    assert out["minADE@1"] == out["ADE"] == pytest.approx(5.0 * 29 / 30)


def test_top1_is_the_most_probable_mode_and_de_steps() -> None:
    t = 30
    gt = np.zeros((1, t, 2))
    traj = np.zeros((1, 6, t, 2))
    traj[0, 3, :, 0] = np.arange(1, t + 1)  # displacement at step i is i + 1
    probs = np.array([[0.1, 0.1, 0.1, 0.5, 0.1, 0.1]])
    acc = MetricAccumulator(hz=10.0, miss_threshold_m=2.0)
    acc.update(traj, gt, np.ones((1, t), bool), probs, ["s"], ["t"])
    out = acc.compute()
    assert (out["DE@1s"], out["DE@2s"], out["DE@3s"]) == (10.0, 20.0, 30.0)
    assert out["ADE"] == pytest.approx(15.5)
    assert out["MR@1"] == 1.0 and out["MR@6"] == 0.0
    rows = acc.rows()
    assert rows[0]["scenario_id"] == "s" and rows[0]["minFDE@1"] == 30.0


def test_fewer_than_six_modes_reports_k1_only_and_threshold() -> None:
    gt = np.zeros((2, 30, 2))
    traj = np.zeros((2, 1, 30, 2))
    traj[0, 0, -1] = [2.0, 0.0]  # exactly at the threshold: not a miss (strictly greater misses)
    traj[1, 0, -1] = [2.0, 0.1]
    acc = MetricAccumulator()
    acc.update(traj, gt, np.ones((2, 30), bool), None, ["a", "b"], ["1", "2"])
    out = acc.compute()
    assert "minADE@6" not in out and out["MR@1"] == 0.5


def test_invalid_steps_are_excluded() -> None:
    gt = np.zeros((2, 30, 2))
    traj = np.ones((2, 1, 30, 2))
    valid = np.ones((2, 30), bool)
    valid[0, 20:] = False  # final displacement at step 19; DE@3s undefined for sample 0
    valid[1] = False  # skipped everywhere
    traj[0, 0, 19] = [3.0, 4.0]
    acc = MetricAccumulator()
    acc.update(traj, gt, valid, None, ["a", "b"], ["1", "2"])
    out = acc.compute()
    assert out["minFDE@1"] == 5.0 and math.isnan(out["DE@3s"]) and out["samples"] == 2.0
    assert out["ADE"] == pytest.approx((19 * math.sqrt(2) + 5.0) / 20)


def test_rejects_mismatched_shapes() -> None:
    acc = MetricAccumulator()
    with pytest.raises(ValueError, match="trajectories"):
        acc.update(np.zeros((2, 30, 2)), np.zeros((2, 30, 2)), np.ones((2, 30), bool), None, ["a"] * 2, ["t"] * 2)
    with pytest.raises(ValueError, match="do not match"):
        acc.update(np.zeros((2, 1, 30, 2)), np.zeros((2, 29, 2)), np.ones((2, 30), bool), None, ["a"] * 2, ["t"] * 2)
    with pytest.raises(ValueError, match="mode_probs"):
        acc.update(np.zeros((2, 1, 30, 2)), np.zeros((2, 30, 2)), np.ones((2, 30), bool), np.ones((2, 3)),
                   ["a"] * 2, ["t"] * 2)


def _devkit_k6(av2: Any, traj: np.ndarray, gt: np.ndarray, probs: np.ndarray, normalize: bool) -> dict[str, float]:
    """The devkit's K=6 numbers of one sample, modes ranked by probability as a submission ranks them."""
    order = np.argsort(-probs, kind="stable")
    ranked, ranked_probs = traj[order], probs[order]
    fde = av2.compute_fde(ranked, gt)
    best = int(np.argmin(fde))
    return {
        "minADE@6": float(av2.compute_ade(ranked, gt)[best]),
        "minFDE@6": float(fde[best]),
        "MR@6": float(av2.compute_is_missed_prediction(ranked, gt)[best]),
        "brier-minFDE@6": float(av2.compute_brier_fde(ranked, gt, ranked_probs, normalize=normalize)[best]),
    }


def _ours(traj: np.ndarray, gt: np.ndarray, probs: np.ndarray) -> dict[str, float]:
    acc = MetricAccumulator()
    acc.update(traj[None], gt[None], np.ones((1, gt.shape[0]), bool), probs[None], ["s"], ["t"])
    return acc.compute()


def test_brier_matches_the_devkit_on_ties_and_edges() -> None:
    av2 = pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics")
    t = 60  # Argoverse 2's horizon
    gt = np.cumsum(np.full((t, 2), 0.5), axis=0)
    base = gt[None] + np.arange(6)[:, None, None] * np.array([0.0, 0.7])
    cases = {
        # Two modes end exactly as close: the more probable one is chosen, as in a ranked submission.
        "tied endpoints": (base.copy(), np.array([0.05, 0.3, 0.3, 0.15, 0.1, 0.1])),
        "tied probabilities": (base[::-1].copy(), np.full(6, 1 / 6)),
        "one-hot probability on a far mode": (base.copy(), np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])),
        "exact prediction": (np.repeat(gt[None], 6, axis=0), np.array([0.5, 0.1, 0.1, 0.1, 0.1, 0.1])),
        "exactly at the miss threshold": (gt[None] + np.array([0.0, 2.0]) * np.ones((6, 1, 1)), np.full(6, 1 / 6)),
    }
    cases["tied endpoints"][0][2, -1] = cases["tied endpoints"][0][1, -1] + np.array([0.7, 0.0])
    for name, (traj, probs) in cases.items():
        ours = _ours(traj, gt, probs)
        for normalize in (False, True):
            expected = _devkit_k6(av2, traj, gt, probs, normalize)
            for key, value in expected.items():
                assert ours[key] == pytest.approx(value, abs=1e-12), (name, key, normalize)
    far_traj, one_hot = cases["one-hot probability on a far mode"]
    # Mode 0 is exact but given probability 0: the full Brier penalty of 1.
    assert _ours(far_traj, gt, one_hot)["brier-minFDE@6"] == pytest.approx(1.0)


def test_brier_normalises_the_six_evaluated_probabilities() -> None:
    """With more than 6 modes, the 6 most probable are renormalised, as a 6-mode submission must be."""
    av2 = pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics")
    rng = np.random.default_rng(3)
    gt = np.cumsum(rng.normal(size=(30, 2)), axis=0)
    traj = gt[None] + rng.normal(scale=3.0, size=(8, 30, 2))
    probs = rng.dirichlet(np.ones(8))
    top6 = np.argsort(-probs, kind="stable")[:6]
    expected = _devkit_k6(av2, traj[top6], gt, probs[top6], normalize=True)
    ours = _ours(traj, gt, probs)
    for key, value in expected.items():
        assert ours[key] == pytest.approx(value, abs=1e-12), key


def test_brier_needs_probabilities_and_rejects_bad_ones() -> None:
    gt = np.zeros((1, 30, 2))
    acc = MetricAccumulator()
    acc.update(np.zeros((1, 6, 30, 2)), gt, np.ones((1, 30), bool), None, ["s"], ["t"])
    assert "brier-minFDE@6" not in acc.compute() and "minFDE@6" in acc.compute()
    with pytest.raises(ValueError, match="non-negative"):
        acc.update(np.zeros((1, 6, 30, 2)), gt, np.ones((1, 30), bool), -np.ones((1, 6)), ["s"], ["t"])


def test_brier_uses_the_last_valid_step() -> None:
    gt = np.zeros((1, 30, 2))
    valid = np.ones((1, 30), bool)
    valid[0, 25:] = False
    traj = np.full((1, 6, 30, 2), 10.0)
    traj[0, 4, 24] = [0.0, 1.0]  # the only mode near the last valid step; garbage after it
    probs = np.array([[0.5, 0.1, 0.1, 0.1, 0.2, 0.0]])
    acc = MetricAccumulator()
    acc.update(traj, gt, valid, probs, ["s"], ["t"])
    out = acc.compute()
    assert out["minFDE@6"] == 1.0 and out["brier-minFDE@6"] == pytest.approx(1.0 + 0.8**2)
