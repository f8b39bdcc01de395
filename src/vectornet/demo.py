"""``vectornet demo``: the whole pipeline on synthetic scenes, on a CPU, in a few minutes.

Generates synthetic scenes, vectorizes them in memory (every moving vehicle a target), trains a
VectorNet under a time budget, evaluates it against constant velocity on held-out scenes and writes
``metrics.json``, ``results.md``, the per-sample CSVs, the run (checkpoints, ``metrics.csv``) and
Figure-4-style pictures into one folder.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import platform
import time
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch

from vectornet.train.config import DataConfig, RunConfig, TrainConfig
from vectornet.train.data import epoch_permutation, rank_steps, source_store
from vectornet.train.evaluate import (
    CONSTANT_VELOCITY,
    evaluate_constant_velocity,
    evaluate_model,
    format_table,
    headline_metrics,
    write_metrics,
)
from vectornet.vectorize.config import VectorizeConfig

DEFAULT_SCENES: Final = 3000
DEFAULT_TEST_SCENES: Final = 500
DEFAULT_MINUTES: Final = 6.5
DEFAULT_EPOCHS: Final = 25
VAL_FRACTION: Final = 0.1
PICTURES: Final = 6
# Crops smaller than the 65 m default and a coarser map keep ~2,000 vectors per target down to a few
# hundred, so thousands of targets train for several epochs in minutes on two CPU cores; 3 s of
# driving at the synthetic speed cap (15 m/s) stays within the map crop.
DEMO_VECTORIZE: Final = VectorizeConfig(
    targets="all", map_radius_m=40.0, agent_radius_m=30.0, map_resample_m=4.0
)
CALIBRATION_STEPS: Final = 3
MIN_EPOCHS: Final = 3
MIN_SCENES: Final = 50
MAX_VAL_SCENES: Final = 100
logger = logging.getLogger(__name__)


def _vectorized(source: Any, keys: list[str]) -> Any:
    return source_store(source, DEMO_VECTORIZE, f"{len(keys)} synthetic scenes", keys)


def _interesting(store: Any, count: int) -> np.ndarray:
    """Test targets where constant velocity errs most (turns, stops), one per scenario: the informative pictures."""
    from vectornet.baselines.constant_velocity import constant_velocity

    batch = store.batch(np.arange(len(store), dtype=np.int64))
    cv = constant_velocity(batch.history, batch.history_valid, int(batch.future.shape[1]))
    error = torch.linalg.norm(cv[:, -1] - batch.future[:, -1], dim=-1).numpy()
    order = np.argsort(-error, kind="stable")
    _, first = np.unique(np.asarray(store.scenario_ids)[order], return_index=True)
    return order[np.sort(first)][:count]


def _step_seconds(store: Any, config: RunConfig) -> float:
    """Seconds per training step, timed on a few batches of ``store`` with a throwaway model."""
    from vectornet.losses import vectornet_loss
    from vectornet.model.vectornet import VectorNet
    from vectornet.train.distributed import DistContext, resolve_device

    device = resolve_device(config.train.device, DistContext())
    model = VectorNet(config.model_config()).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.train.lr)
    steps = rank_steps(epoch_permutation(len(store), config.train.seed, 0), config.train.batch_size, 0, 1)
    steps = [steps[i % len(steps)] for i in range(CALIBRATION_STEPS + 1)]
    gen = torch.Generator().manual_seed(0)
    started = 0.0
    for i, idx in enumerate(steps):
        if i == 1:  # the first step pays one-off allocation costs
            started = time.perf_counter()
        batch = store.batch(idx)
        mask = model.sample_node_mask(batch, gen).to(device)
        batch = batch.to(device)
        loss = vectornet_loss(model(batch, mask), batch, alpha=config.train.alpha)
        optimizer.zero_grad(set_to_none=True)
        torch.autograd.backward(loss.total)
        optimizer.step()
    return (time.perf_counter() - started) / CALIBRATION_STEPS


def plan_training(
    step_s: float, targets_per_scene: float, scenes: int, val_targets: int, minutes: float, batch_size: int
) -> tuple[int, int]:
    """How many training scenes and epochs fit ``minutes``.

    All ``scenes`` when at least MIN_EPOCHS epochs over them fit (up to 25 epochs); otherwise MIN_EPOCHS
    epochs over as many scenes as fit, so the learning rate still decays.

    Returns:
        (scenes, epochs).
    """
    budget_steps = minutes * 60.0 / step_s
    val_steps = val_targets / batch_size / 3.0  # forward only: about a third of a training step per sample
    full_steps = scenes * targets_per_scene / batch_size
    epochs = int(budget_steps // (full_steps + val_steps))
    if epochs >= MIN_EPOCHS:
        return scenes, min(DEFAULT_EPOCHS, epochs)
    per_epoch = max(budget_steps / MIN_EPOCHS - val_steps, 1.0)
    return max(MIN_SCENES, min(scenes, int(per_epoch * batch_size / targets_per_scene))), MIN_EPOCHS


def run_demo(
    output: str | Path = "demo_output",
    *,
    scenes: int = DEFAULT_SCENES,
    test_scenes: int = DEFAULT_TEST_SCENES,
    epochs: int | None = None,
    seed: int = 0,
    minutes: float | None = DEFAULT_MINUTES,
    device: str = "auto",
    progress: bool = True,
    pictures: int = PICTURES,
    model_overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Generate, train, evaluate against constant velocity, draw; everything lands in ``output``.

    Args:
        output: the demo folder.
        scenes: synthetic training scenes at most (a further 10%, at most 100, are generated for
            validation); with ``epochs`` None, only as many as ``minutes`` can train for 3 epochs.
        test_scenes: held-out synthetic test scenes.
        epochs: epochs to train over all ``scenes``; None plans scenes and epochs (up to 25) from the
            measured speed of a few training steps so that training fits ``minutes``.
        seed: seed of the scenes, the model and the data order.
        minutes: training time budget (the run stops after the epoch that would overrun it).
        device: "auto", "cpu" or "cuda".
        progress: show progress bars.
        pictures: number of pictures to draw.
        model_overrides: :class:`ModelConfig` fields to change (tests use a small model).

    Returns:
        A summary: ``metrics`` per method, ``table`` (markdown), ``beats_constant_velocity``, timings.
    """
    from vectornet.data.synthetic import SyntheticSource
    from vectornet.train.checkpoint import load_model
    from vectornet.train.trainer import BEST, LAST, train
    from vectornet.viz.plot import plot_store_predictions

    out = Path(output)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    data = DataConfig(synthetic_seed=seed, targets="all")
    val_scenes = max(1, min(MAX_VAL_SCENES, round(scenes * VAL_FRACTION)))
    # Test and validation scenes come first, so the training scenes can be cut to what the budget trains.
    source = SyntheticSource(test_scenes + val_scenes + scenes, seed=seed)
    keys = source.keys()
    test_store = _vectorized(source, keys[:test_scenes])
    val_store = _vectorized(source, keys[test_scenes : test_scenes + val_scenes])
    config = RunConfig(data=data, model=dict(model_overrides or {}),
                       train=TrainConfig(seed=seed, device=device, progress=progress))  # type: ignore[arg-type]
    n_scenes, n_epochs = scenes, epochs if epochs is not None else DEFAULT_EPOCHS
    if epochs is None and minutes is not None:
        step_s = _step_seconds(val_store, config)
        n_scenes, n_epochs = plan_training(step_s, len(val_store) / val_scenes, scenes, len(val_store), minutes,
                                           config.train.batch_size)
        logger.info("%.2f s per training step: %d epochs over %d training scenes fit %.1f min", step_s, n_epochs,
                    n_scenes, minutes)
    train_keys = keys[test_scenes + val_scenes : test_scenes + val_scenes + n_scenes]
    train_store = _vectorized(source, train_keys)
    timings["generate_s"] = time.perf_counter() - t0
    logger.info("synthetic scenes: %d train (%d targets), %d val (%d), %d test (%d) in %.0f s", len(train_keys),
                len(train_store), val_scenes, len(val_store), test_scenes, len(test_store), timings["generate_s"])
    # The paper decays every 5 of 25 epochs; a shorter run decays in its last third only, because the
    # Gaussian NLL spends its first few hundred steps growing sigma before the positions move.
    config = dataclasses.replace(config, train=dataclasses.replace(
        config.train, epochs=n_epochs, lr_decay_every=min(5, max(2, math.ceil(n_epochs / 3))),
        max_minutes=minutes if epochs is None else None))
    logger.info("training %d epochs (lr x%.1f every %d)", n_epochs, config.train.lr_decay,
                config.train.lr_decay_every)
    t1 = time.perf_counter()
    result = train(config, out / "run", train_store=train_store, val_store=val_store)
    timings["train_s"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    checkpoint = out / "run" / (BEST if (out / "run" / BEST).is_file() else LAST)
    model, _ = load_model(checkpoint, "cpu" if device == "cpu" else ("cuda" if torch.cuda.is_available() else "cpu"))
    model_device = next(model.parameters()).device
    acc_model = evaluate_model(model, test_store, device=model_device, hz=data.hz)
    acc_cv = evaluate_constant_velocity(test_store, hz=data.hz)
    metrics = {"vectornet": headline_metrics(acc_model.compute()),
               CONSTANT_VELOCITY: headline_metrics(acc_cv.compute())}
    write_metrics(out, metrics["vectornet"], acc_model.rows(), name="vectornet")
    write_metrics(out, metrics[CONSTANT_VELOCITY], acc_cv.rows(), name=CONSTANT_VELOCITY)
    timings["evaluate_s"] = time.perf_counter() - t2

    t3 = time.perf_counter()
    picture_paths = plot_store_predictions(model, test_store, _interesting(test_store, pictures), out / "pictures",
                                           device=model_device) if pictures > 0 else []
    timings["pictures_s"] = time.perf_counter() - t3
    timings["total_s"] = time.perf_counter() - t0

    table = format_table(metrics)
    de3_model, de3_cv = metrics["vectornet"]["DE@3s"], metrics[CONSTANT_VELOCITY]["DE@3s"]
    beats = bool(de3_model < de3_cv and metrics["vectornet"]["ADE"] < metrics[CONSTANT_VELOCITY]["ADE"])
    summary: dict[str, Any] = {
        "metrics": metrics,
        "beats_constant_velocity": beats,
        "DE@3s_reduction": 1.0 - de3_model / de3_cv if de3_cv > 0 else None,
        "checkpoint": str(checkpoint),
        "epochs": result.epochs_completed,
        "scenes": {"train": len(train_keys), "val": val_scenes, "test": test_scenes},
        "samples": {"train": len(train_store), "val": len(val_store), "test": len(test_store)},
        "seed": seed,
        "timings": timings,
        "machine": {"platform": platform.platform(), "torch": torch.__version__, "threads": torch.get_num_threads()},
    }
    (out / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
    _write_results(out / "results.md", summary, table, picture_paths)
    logger.info("demo finished in %.0f s; results in %s", timings["total_s"], out)
    return {**summary, "table": table, "pictures": [str(p) for p in picture_paths]}


def _write_results(path: Path, summary: dict[str, Any], table: str, pictures: list[Path]) -> None:
    reduction = summary["DE@3s_reduction"]
    verdict = (f"VectorNet beats constant velocity: DE@3s {100 * reduction:.0f}% lower."
               if summary["beats_constant_velocity"] else
               "VectorNet does NOT beat constant velocity in this run (train longer or on more scenes).")
    t = summary["timings"]
    lines = [
        "# VectorNet demo (synthetic scenes)",
        "",
        f"{summary['scenes']['train']} training scenes ({summary['samples']['train']} targets), "
        f"{summary['scenes']['val']} validation, {summary['scenes']['test']} held-out test scenes "
        f"({summary['samples']['test']} targets); seed {summary['seed']}; {summary['epochs']} epochs; "
        f"checkpoint `{Path(summary['checkpoint']).name}`.",
        "",
        "Displacement errors in metres on the held-out test targets (K = 1, 3 s horizon at 10 Hz):",
        "",
        table,
        "",
        verdict,
        "",
        f"Time: generate + vectorize {t['generate_s']:.0f} s, train {t['train_s']:.0f} s, "
        f"evaluate {t['evaluate_s']:.0f} s, pictures {t['pictures_s']:.0f} s; total {t['total_s']:.0f} s.",
        "",
        "Pictures (test targets where constant velocity errs most; left: lanes grey, other agents green, history "
        "black, ground truth pink, prediction blue with its Gaussian scale; right: the target's global attention, "
        "brighter red = more attention):",
        "",
        *(f"![{p.stem}](pictures/{p.name})" for p in pictures),
        "",
    ]
    path.write_text("\n".join(lines))
