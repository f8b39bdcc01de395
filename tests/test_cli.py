from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
import yaml

from vectornet.cli import build_parser, main
from vectornet.data.scenario import MapPolylines, Scenario, Tracks
from vectornet.data.tables import write_tables

SUBCOMMANDS = ["preprocess", "train", "evaluate", "predict", "visualize", "demo"]
EXPERIMENTS = ["baselines", "ablations", "flops", "report"]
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


@pytest.mark.parametrize("command", [[c] for c in SUBCOMMANDS] + [["experiment", e] for e in EXPERIMENTS])
def test_help_shows_each_default_once(command: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main([*command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: None)" not in text and "(default: [])" not in text and "(default: False)" not in text
    assert not re.search(r"\(default[^()]*\) \(default", text)


def test_preprocess_help_has_readable_metavars(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["preprocess", "--help"])
    out = capsys.readouterr().out
    assert "VZ_" not in out and "--targets {focal,focal_and_scored,all}" in out
    assert "--map-radius M" in out and "--history-steps N" in out and "--shard I/N" in out
    assert "(default: 65.0)" in out and "(default: 0/1)" in out


def test_options_a_subcommand_ignores_are_not_listed(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["visualize", "--help"])
    assert "--batch-size" not in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["visualize", "--checkpoint", "x.pt", "--batch-size", "4"])
    assert "unrecognized arguments: --batch-size" in capsys.readouterr().err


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


def _scene(sid: str) -> Scenario:
    steps = np.arange(50)
    xy = np.stack([steps * 1.0, np.zeros(50)], 1)
    tracks = Tracks.from_arrays(["t", "o"], [0, 0], [2, 0], [steps, steps], [xy, xy + 3])
    return Scenario(sid, tracks, MapPolylines.from_arrays([0], [0], [xy[:5]]))


@pytest.fixture(scope="module")
def tables(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tables")
    write_tables([_scene("a"), _scene("b")], out)
    return out


def _one_line_error(capsys: pytest.CaptureFixture[str], *needles: str) -> None:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error:" in err, err
    for needle in needles:
        assert needle in err, (needle, err)


@pytest.mark.parametrize("fmt", ["tables", "argoverse1", "argoverse2"])
def test_preprocess_of_a_missing_or_empty_folder_fails(fmt: str, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    missing, empty, other = tmp_path / "missing", tmp_path / "empty", tmp_path / "other"
    empty.mkdir()
    other.mkdir()
    (other / "notes.txt").write_text("not a dataset")
    for folder, what in ((missing, "does not exist"), (empty, "is empty"), (other, "")):
        out = tmp_path / f"out-{folder.name}"
        assert main(["-q", "preprocess", "--format", fmt, "--input", str(folder), "--output", str(out)]) == 2
        _one_line_error(capsys, str(folder), what)
        assert not out.exists()


def test_preprocess_of_tables_without_map_needs_no_map(tables: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "tracks-only"
    folder.mkdir()
    (folder / "tracks.parquet").write_bytes((tables / "tracks.parquet").read_bytes())
    argv = ["preprocess", "--format", "tables", "--input", str(folder), "--no-progress"]
    assert main([*argv, "--output", str(tmp_path / "a")]) == 2
    _one_line_error(capsys, str(folder), "map.parquet", "--no-map")
    assert main([*argv, "--output", str(tmp_path / "b"), "--no-map"]) == 0
    assert "2 samples from 2 scenarios" in capsys.readouterr().out


@pytest.mark.parametrize(("file", "column"), [("tracks.parquet", "timestep"), ("map.parquet", "kind")])
def test_preprocess_names_a_missing_column(file: str, column: str, tables: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "tables"
    folder.mkdir()
    for name in ("tracks.parquet", "map.parquet"):
        table = pq.read_table(tables / name)
        pq.write_table(table.drop_columns([column]) if name == file else table, folder / name)
    argv = ["preprocess", "--format", "tables", "--input", str(folder), "--output", str(tmp_path / "out")]
    assert main([*argv, "--no-progress"]) == 2
    _one_line_error(capsys, str(folder / file), column)


def test_preprocess_without_a_single_sample_fails(tables: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["preprocess", "--format", "tables", "--input", str(tables), "--output", str(tmp_path / "out")]
    assert main([*argv, "--no-progress", "--min-history-steps", "99"]) == 2
    _one_line_error(capsys, "0 samples from 2 scenarios", str(tables), "short_history")


def test_unknown_targets_value_is_a_one_line_error(tables: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["preprocess", "--format", "tables", "--input", str(tables), "--output", str(tmp_path / "out")]
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--targets", "everything"])
    assert exc.value.code == 2
    _one_line_error(capsys, "--targets", "'everything'", "focal_and_scored")


def test_resume_without_last_checkpoint_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--run-dir", str(tmp_path / "run"), "--resume"]) == 2
    _one_line_error(capsys, str(tmp_path / "run" / "last.pt"))
