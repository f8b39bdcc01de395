"""The `vectornet experiment` subcommands parse, show examples, and reject bad input clearly."""

from __future__ import annotations

import argparse

import pytest

from vectornet.experiments.cli import add_experiment_parser, main


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vectornet")
    add_experiment_parser(parser.add_subparsers(dest="command", required=True))
    return parser


@pytest.mark.parametrize("name", ["baselines", "ablations", "flops", "report"])
def test_help_has_examples_and_common_options(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        _parser().parse_args(["experiment", name, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "examples:" in out and f"vectornet experiment {name}" in out
    for option in ("--data-root", "--epochs", "--output", "--max-train-samples", "--seed"):
        assert option in out


def test_defaults() -> None:
    args = _parser().parse_args(["experiment", "report"])
    assert str(args.data_root) == "../shared/data" and args.datasets == ["argoverse1", "waymo"]
    assert args.epochs == 2 and args.max_train_samples == 600
    args = _parser().parse_args(["experiment", "baselines", "--convnet-grid", "paper", "--epochs", "25"])
    assert args.epochs == 25 and args.max_train_samples is None and args.dataset == "argoverse1"


def test_missing_data_is_a_clear_error(tmp_path: object, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["baselines", "--dataset", "waymo", "--data-root", f"{tmp_path}/nowhere", "--work-dir",
                 f"{tmp_path}/work", "--output", f"{tmp_path}/out"])
    assert code == 2
    assert "does not exist" in capsys.readouterr().err
