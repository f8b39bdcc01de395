"""Shared fixtures: where the real data lives, skipping cleanly when it is absent, and one torch thread."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """``$VECTORNET_SHARED_DATA`` or ``../shared/data`` beside the project root."""
    env = os.environ.get("VECTORNET_SHARED_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real data folder; skips the test with a clear message when it is absent."""
    path = shared_data_dir()
    if not path.is_dir():
        pytest.skip(f"real data not found at {path} (set VECTORNET_SHARED_DATA); see ../shared/data/README.md")
    return path


@pytest.fixture
def one_thread() -> Iterator[None]:
    """Tiny models run fastest on one thread, and a shared CI machine does not oversubscribe."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
