from __future__ import annotations

from pathlib import Path

import pytest
import torch

from vectornet.errors import CheckpointError
from vectornet.model.vectornet import ModelConfig, VectorNet
from vectornet.train.checkpoint import (
    CHECKPOINT_FORMAT,
    check_model_config,
    load_checkpoint,
    load_model,
    load_model_state,
    save_checkpoint,
)


def _model(hidden: int = 16) -> VectorNet:
    torch.manual_seed(0)
    return VectorNet(ModelConfig(hidden=hidden, global_width=hidden, decoder_hidden=hidden, subgraph_layers=2))


def _save(path: Path, model: VectorNet) -> Path:
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=5, gamma=0.3)
    return save_checkpoint(path, {
        "model_config": model.config.to_dict(),
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "epoch": 3,
        "best_metric": 1.5,
        "rng": {"torch": torch.get_rng_state()},
    })


def test_round_trip_with_weights_only(tmp_path: Path) -> None:
    model = _model()
    path = _save(tmp_path / "ckpt" / "last.pt", model)
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == CHECKPOINT_FORMAT and raw["epoch"] == 3
    loaded, state = load_model(path)
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value)
    assert not loaded.training
    assert state["best_metric"] == 1.5
    assert [p.name for p in path.parent.iterdir()] == ["last.pt"]  # no temporary file left behind


def test_truncated_checkpoint(tmp_path: Path) -> None:
    path = _save(tmp_path / "last.pt", _model())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"last\.pt.*cannot be read"):
        load_checkpoint(path)


def test_garbage_and_missing_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match=r"bad\.pt"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "absent.pt")


def test_missing_keys(tmp_path: Path) -> None:
    path = tmp_path / "plain.pt"
    torch.save({"model": {}}, path)
    with pytest.raises(CheckpointError, match=r"plain\.pt: missing key"):
        load_checkpoint(path)


def test_shape_mismatch_names_the_parameter(tmp_path: Path) -> None:
    path = _save(tmp_path / "small.pt", _model(hidden=16))
    state = load_checkpoint(path)
    with pytest.raises(CheckpointError, match=r"small\.pt: does not match the model: .*shape mismatch"):
        load_model_state(path, _model(hidden=32), state["model"])
    with pytest.raises(CheckpointError, match=r"hidden: checkpoint 16 vs run 32"):
        check_model_config(path, state, _model(hidden=32).config.to_dict())


def test_missing_and_unexpected_parameters(tmp_path: Path) -> None:
    model = _model()
    weights = dict(model.state_dict())
    first = next(iter(weights))
    weights["extra.weight"] = weights.pop(first)
    with pytest.raises(CheckpointError, match=rf"missing keys {first}.*unexpected keys extra\.weight"):
        load_model_state(tmp_path / "x.pt", model, weights)
