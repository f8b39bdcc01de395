from __future__ import annotations

import math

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
