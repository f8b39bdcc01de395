from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from vectornet.cli import build_parser, main

SUBCOMMANDS = ["preprocess", "train", "evaluate", "predict", "visualize", "demo"]
TINY_MODEL = ["--set", "model.hidden=16", "--set", "model.global_width=16", "--set", "model.decoder_hidden=16"]


@pytest.fixture(autouse=True)
def one_thread() -> object:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_help_has_examples(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert f"vectornet {command}" in out and "examples:" in out


def test_top_level_help_lists_every_subcommand() -> None:
    help_text = build_parser().format_help()
    assert all(c in help_text for c in SUBCOMMANDS)


def test_python_dash_m() -> None:
    proc = subprocess.run([sys.executable, "-m", "vectornet", "--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "demo" in proc.stdout


def test_train_with_overrides_then_visualize(tmp_path: Path) -> None:
    run = tmp_path / "run"
    config = tmp_path / "c.yaml"
    config.write_text("train:\n  epochs: 1\n  batch_size: 8\n")
    rc = main(["-q", "train", "--config", str(config), "--run-dir", str(run), "--device", "cpu", *TINY_MODEL,
               "--set", "train.tensorboard=false", "--set", "train.progress=false", "--set", "train.lr=2e-3",
               "--set", "data.synthetic_train=3", "--set", "data.synthetic_val=1", "--set", "data.targets=focal"])
    assert rc == 0
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["train"]["lr"] == 2e-3 and saved["train"]["epochs"] == 1 and saved["train"]["batch_size"] == 8
    assert saved["model"]["hidden"] == 16 and saved["data"]["synthetic_train"] == 3
    assert json.loads((run / "config.json").read_text()) == saved
    assert (run / "best.pt").is_file()
    # Resume with one more epoch reads the run's own config.
    assert main(["-q", "train", "--run-dir", str(run), "--resume", "--set", "train.epochs=2"]) == 0
    assert torch.load(run / "last.pt", weights_only=True)["epoch"] == 2
    pictures = tmp_path / "pictures"
    assert main(["-q", "visualize", "--checkpoint", str(run / "best.pt"), "--synthetic", "2", "--targets", "focal",
                 "--count", "2", "--output", str(pictures)]) == 0
    assert len(list(pictures.glob("*.png"))) == 2


def test_bad_override_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--run-dir", str(tmp_path), "--set", "train.learning_rate=1"]) == 2
    assert "learning_rate" in capsys.readouterr().err


def test_demo_end_to_end_tiny(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    assert main(["-q", "demo", "--output", str(out), "--scenes", "4", "--test-scenes", "2", "--epochs", "1",
                 "--no-progress", "--device", "cpu"]) == 0
    summary = json.loads((out / "metrics.json").read_text())
    assert set(summary["metrics"]) == {"vectornet", "constant_velocity"}
    assert {"ADE", "DE@1s", "DE@2s", "DE@3s", "samples"} == set(summary["metrics"]["vectornet"])
    assert summary["epochs"] == 1
    results = (out / "results.md").read_text()
    assert "| vectornet |" in results and "| constant_velocity |" in results
    assert list((out / "pictures").glob("*.png"))
    assert (out / "run" / "last.pt").is_file()
    assert "| vectornet |" in capsys.readouterr().out


def test_demo_plans_to_the_budget() -> None:
    from vectornet.demo import plan_training

    # Fast machine: every scene, as many epochs as fit (at most 25).
    assert plan_training(0.01, 10.0, 100, 100, 5.0, 64) == (100, 25)
    scenes, epochs = plan_training(0.5, 10.0, 3000, 1000, 5.0, 64)
    # Slow machine: 3 epochs over the scenes that fit in the budget.
    assert epochs == 3 and 50 <= scenes < 3000
    steps = epochs * (scenes * 10.0 / 64 + 1000 / 64 / 3)
    assert steps * 0.5 <= 5.0 * 60 * 1.05


def test_train_on_several_caches(tmp_path: Path) -> None:
    from vectornet.train.data import synthetic_store
    from vectornet.vectorize.config import VectorizeConfig

    caches = []
    for seed in (0, 1):
        cache = tmp_path / f"cache{seed}"
        cache.mkdir()
        synthetic_store(1, seed, VectorizeConfig(targets="all")).save(cache / "part-00000.npz")
        caches.append(str(cache))
    run = tmp_path / "run"
    rc = main(["-q", "train", "--train", *caches, "--run-dir", str(run), "--device", "cpu", *TINY_MODEL,
               "--set", "train.epochs=1", "--set", "train.tensorboard=false", "--set", "train.progress=false"])
    assert rc == 0
    assert yaml.safe_load((run / "config.yaml").read_text())["data"]["train"] == caches
    weighted = tmp_path / "weighted"
    rc = main(["-q", "train", "--train", *caches, "--train-weights", "1", "0.5", "--run-dir", str(weighted),
               "--device", "cpu", *TINY_MODEL, "--set", "train.epochs=1", "--set", "train.tensorboard=false",
               "--set", "train.progress=false"])
    assert rc == 0
    assert yaml.safe_load((weighted / "config.yaml").read_text())["data"]["train_weights"] == [1.0, 0.5]
