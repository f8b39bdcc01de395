"""Tiny synthetic stores and a small model configuration shared by the training tests."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any

import pytest
import torch

from vectornet.train.config import DataConfig, RunConfig, TrainConfig
from vectornet.train.data import synthetic_store
from vectornet.vectorize.config import VectorizeConfig

TINY_VECTORIZE = VectorizeConfig(targets="all", map_radius_m=15.0, agent_radius_m=15.0, map_resample_m=5.0)
SMALL_MODEL = {"hidden": 16, "global_width": 16, "decoder_hidden": 16, "subgraph_layers": 2}


@pytest.fixture(scope="session")
def tiny_stores() -> tuple[Any, Any]:
    """A few dozen training and a dozen validation targets from small crops of synthetic scenes."""
    config = TINY_VECTORIZE
    return synthetic_store(6, 0, config), synthetic_store(2, 1, config)


def tiny_config(model: dict[str, Any] | None = None, **train: Any) -> RunConfig:
    """A fast CPU run of the small model; keyword arguments override TrainConfig fields."""
    base = TrainConfig(epochs=2, batch_size=16, eval_batch_size=64, device="cpu", tensorboard=False,
                       progress=False, seed=0, lr_decay_every=1)
    return RunConfig(data=DataConfig(), model={**SMALL_MODEL, **(model or {})}, train=replace(base, **train))


@pytest.fixture
def make_config() -> Callable[..., RunConfig]:
    return tiny_config


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """Tiny models run fastest on one thread, and a shared CI machine does not oversubscribe."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
