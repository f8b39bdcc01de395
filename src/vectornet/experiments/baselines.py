"""Baselines on the same samples and metrics as VectorNet (paper Tables 1, 4 and 5).

Constant velocity (last step and mean over the last second), nearest neighbour (K=1 and K=6), the LSTM
encoder-decoder and the rasterized ResNet-18 ConvNet, all evaluated by
:class:`~vectornet.metrics.MetricAccumulator` on the validation store; the trained ones follow the shared
:class:`~vectornet.experiments.schedule.Schedule`. When the ConvNet trains on a smaller subset than the
ablations (its cost on a CPU), ``vectornet`` trains the paper's full VectorNet on that same subset, so that
Table 5 compares the two on the same data.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch

from vectornet.experiments.ablations import AblationCell, train_cell
from vectornet.experiments.context import FilteredStore
from vectornet.experiments.flops import convnet_cost
from vectornet.experiments.paper import TABLE1, convnet_name
from vectornet.experiments.schedule import Schedule, curve, evaluate_predictions, train_regressor

logger = logging.getLogger(__name__)

# The baseline families, in the order they run; `vectornet experiment baselines --methods` picks a subset.
METHODS: Final = ("constant_velocity", "nearest_neighbor", "lstm", "convnet", "vectornet")
# The results key of the VectorNet trained on the ConvNet's subset: the paper's full model (map + agents, node
# completion, 3x64 subgraph, 1x64 global graph).
SUBSET_VECTORNET: Final = "VectorNet on the ConvNet's subset"
SUBSET_VECTORNET_CELL: Final = AblationCell("map+agents", True)


@dataclass(frozen=True)
class ConvNetCell:
    """One rasterized-ConvNet variant of Table 1: image resolution, kernel size, feature crop."""

    resolution: int
    kernel: int
    crop: str

    @property
    def name(self) -> str:
        """Table 4's name, e.g. ``R18-k3-c1-r100``."""
        return convnet_name(self.resolution, self.kernel, self.crop)


PAPER_GRID: Final = tuple(ConvNetCell(r, k, c) for r, k, c in TABLE1)
CROPS: Final = ("1x1", "3x3", "5x5", "traj")


def convnet_grid(grid: str, resolutions: Sequence[int] = (100,), kernels: Sequence[int] = (3,),
                 crops: Sequence[str] = ("1x1",)) -> tuple[ConvNetCell, ...]:
    """The ConvNet cells to run.

    Args:
        grid: "paper" (Table 1's eight cells), "full" (every resolution 100/200/400 x kernel 3/5/7 x crop),
            "custom" (the product of ``resolutions``, ``kernels`` and ``crops``) or "none".
        resolutions: image sizes of the "custom" grid.
        kernels: kernel sizes of the "custom" grid.
        crops: feature crops of the "custom" grid ("1x1", "3x3", "5x5", "traj").
    """
    if grid == "paper":
        return PAPER_GRID
    if grid == "full":
        return tuple(ConvNetCell(r, k, c) for r, k, c in itertools.product((100, 200, 400), (3, 5, 7), CROPS))
    if grid == "custom":
        bad = [c for c in crops if c not in CROPS]
        if bad:
            raise ValueError(f"unknown crop(s) {bad}; expected {list(CROPS)}")
        return tuple(ConvNetCell(r, k, c) for r, k, c in itertools.product(resolutions, kernels, crops))
    if grid == "none":
        return ()
    raise ValueError(f"unknown ConvNet grid {grid!r}; expected paper, full, custom or none")


def region_m(dataset: str) -> float:
    """Side of the rendered square (§4.1.3): 130 m for Argoverse, 100 m for the in-house protocol."""
    return 100.0 if dataset == "waymo" else 130.0


def trajectory_arrays(store: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(history, history_valid, future, future_valid)`` of every sample, without gathering any vectors.

    Polyline filters do not change trajectories, so :class:`FilteredStore` wrappers are looked through.
    """
    base = store
    while isinstance(base, FilteredStore):
        base = base.store
    samples = [base[i] for i in range(len(base))]
    return (torch.from_numpy(np.stack([s.history for s in samples])),
            torch.from_numpy(np.stack([s.history_valid for s in samples])),
            torch.from_numpy(np.stack([s.future for s in samples])),
            torch.from_numpy(np.stack([s.future_valid for s in samples])))


def _nearest_neighbour(train: Any, val: Any, schedule: Schedule, hz: float) -> dict[str, dict[str, float]]:
    from vectornet.baselines.nearest_neighbor import NearestNeighbor

    history, history_valid, future, future_valid = trajectory_arrays(train)
    nn_model = NearestNeighbor().fit(history, future, history_valid, future_valid)
    cpu = torch.device("cpu")
    out = {}
    for k in (1, 6):
        k_eff = min(k, nn_model.num_samples)
        out[f"Nearest Neighbor K={k}"] = evaluate_predictions(
            lambda b, k_eff=k_eff: nn_model.predict_batch(b, k_eff), val,
            batch_size=schedule.eval_batch_size, device=cpu, hz=hz)
    return out


def run_baselines(
    train: Any,
    val: Any,
    schedule: Schedule,
    run_root: Path,
    *,
    dataset: str,
    cells: Sequence[ConvNetCell] = (ConvNetCell(100, 3, "1x1"),),
    hz: float = 10.0,
    methods: Sequence[str] = METHODS,
) -> dict[str, Any]:
    """Run the baselines in ``methods`` (default: all of :data:`METHODS`).

    The trained ones write ``run_root/<name>/metrics.csv``.

    Returns:
        ``{"methods": {name: metrics}, "convnet": [cell rows], "runs": {name: run_dir}, "histories": {name:
        epoch rows}, "train_samples": {...}}``.
    """
    from vectornet.baselines.constant_velocity import constant_velocity_batch
    from vectornet.baselines.lstm import LSTMEncoderDecoder
    from vectornet.baselines.raster_model import RasterConfig, RasterConvNet

    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ValueError(f"unknown baseline method(s) {unknown}; expected some of {list(METHODS)}")
    cpu = torch.device("cpu")
    results: dict[str, dict[str, float]] = {}
    runs: dict[str, str] = {}
    histories: dict[str, list[dict[str, float]]] = {}
    sizes: dict[str, int] = {}
    if "constant_velocity" in methods:
        for mode, label in (("last", "last step"), ("mean", "mean over the last 1 s")):
            results[f"Constant Velocity ({label})"] = evaluate_predictions(
                lambda b, mode=mode: constant_velocity_batch(b, hz=hz, mode=mode), val,
                batch_size=schedule.eval_batch_size, device=cpu, hz=hz)
        logger.info("constant velocity done")
    if "nearest_neighbor" in methods:
        results.update(_nearest_neighbour(train, val, schedule, hz))
        sizes.update({"Nearest Neighbor K=1": len(train), "Nearest Neighbor K=6": len(train)})
        logger.info("nearest neighbour done")
    if "lstm" in methods:
        torch.manual_seed(schedule.seed)
        lstm = train_regressor(LSTMEncoderDecoder(future_steps=val.future_steps), train, val, schedule,
                               run_root / "lstm_ed", hz=hz, max_train_samples=schedule.max_train_samples)
        results["LSTM ED"] = lstm["metrics"]
        runs["LSTM ED"], sizes["LSTM ED"] = str(run_root / "lstm_ed"), lstm["train_samples"]
        histories["LSTM ED"] = curve(lstm["history"])
        logger.info("LSTM ED done in %.0f s", lstm["seconds"])
    conv_limit = schedule.convnet_max_train_samples or schedule.max_train_samples
    rows = []
    for cell in cells if "convnet" in methods else ():
        cfg = RasterConfig(resolution=cell.resolution, kernel=cell.kernel, crop=cell.crop,  # type: ignore[arg-type]
                           region_m=region_m(dataset), history_steps=val.history_steps,
                           future_steps=val.future_steps, hz=hz)
        torch.manual_seed(schedule.seed)
        result = train_regressor(RasterConvNet(cfg), train, val, schedule, run_root / cell.name, hz=hz,
                                 max_train_samples=conv_limit)
        flops, params = convnet_cost(cfg)
        rows.append({"name": cell.name, "resolution": cell.resolution, "kernel": cell.kernel, "crop": cell.crop,
                     "metrics": result["metrics"], "train_samples": result["train_samples"],
                     "seconds": result["seconds"], "gflops": flops / 1e9, "params": params})
        results[cell.name] = result["metrics"]
        runs[cell.name], sizes[cell.name] = str(run_root / cell.name), result["train_samples"]
        histories[cell.name] = curve(result["history"])
        logger.info("%s done in %.0f s", cell.name, result["seconds"])
    if "vectornet" in methods:
        vn = train_cell(SUBSET_VECTORNET_CELL, train, val, replace(schedule, max_train_samples=conv_limit),
                        run_root / "vectornet", hz=hz)
        results[SUBSET_VECTORNET] = vn["metrics"]
        runs[SUBSET_VECTORNET], sizes[SUBSET_VECTORNET] = vn["run_dir"], vn["train_samples"]
        histories[SUBSET_VECTORNET] = vn["history"]
        logger.info("%s (%d samples) done in %.0f s", SUBSET_VECTORNET, vn["train_samples"], vn["seconds"])
    return {"methods": results, "convnet": rows, "runs": runs, "histories": histories, "train_samples": sizes,
            "val_samples": len(val), "schedule": schedule.to_dict()}
