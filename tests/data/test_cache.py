from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from vectornet.data.cache import SampleStore
from vectornet.data.sample import Batch, Sample, collate
from vectornet.vectorize.features import NUM_FEATURES


def _sample(rng: np.random.Generator, k: int, h: int = 20, t: int = 30) -> Sample:
    num_poly = int(rng.integers(1, 6))
    per_poly = rng.integers(1, 5, size=num_poly)
    vec_poly = np.repeat(np.arange(num_poly), per_poly)
    return Sample(
        scenario_id=f"scene-{k // 2}",
        track_id=f"track-{k}-é",
        vectors=rng.normal(size=(vec_poly.size, NUM_FEATURES)).astype(np.float32),
        vector_polyline=vec_poly.astype(np.int64),
        polyline_category=rng.integers(0, 14, size=num_poly).astype(np.int64),
        polyline_id_xy=rng.normal(size=(num_poly, 2)).astype(np.float32),
        target_polyline=0,
        history=rng.normal(size=(h, 2)).astype(np.float32),
        history_valid=rng.random(h) < 0.9,
        future=rng.normal(size=(t, 2)).astype(np.float32),
        future_valid=rng.random(t) < 0.9,
        origin=rng.normal(size=2) * 1e3,
        heading=float(rng.uniform(-np.pi, np.pi)),
    )


@pytest.fixture
def samples() -> list[Sample]:
    rng = np.random.default_rng(0)
    return [_sample(rng, k) for k in range(9)]


def _assert_sample_equal(a: Sample, b: Sample) -> None:
    for f in dataclasses.fields(Sample):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert x == y, f.name


def _assert_batch_equal(a: Batch, b: Batch) -> None:
    for f in dataclasses.fields(Batch):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, torch.Tensor):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            assert torch.equal(x, y), f.name
        else:
            assert x == y, f.name


def test_round_trip(tmp_path: Path, samples: list[Sample]) -> None:
    store = SampleStore.from_samples(samples)
    assert len(store) == 9 and store.history_steps == 20 and store.future_steps == 30
    path = tmp_path / "part-000000.npz"
    store.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["part-000000.npz"]  # no temp file left behind
    loaded = SampleStore.load(tmp_path)
    for i, s in enumerate(samples):
        _assert_sample_equal(loaded[i], s)
    _assert_sample_equal(loaded[-1], samples[-1])
    assert loaded.scenario_ids.tolist() == [s.scenario_id for s in samples]
    assert loaded.track_ids.tolist() == [s.track_id for s in samples]


def test_file_needs_no_pickle(tmp_path: Path, samples: list[Sample]) -> None:
    path = tmp_path / "part-000003.npz"
    SampleStore.from_samples(samples).save(path)
    with np.load(path, allow_pickle=False) as z:
        assert all(z[name].dtype != object for name in z.files)
        assert z["track_ids"].dtype.kind == "U"


@pytest.mark.parametrize("order", [[0, 1, 2], [8, 3, 3, 0, 5], [4], list(range(9))[::-1]])
def test_batch_equals_collate(samples: list[Sample], order: list[int]) -> None:
    store = SampleStore.from_samples(samples)
    _assert_batch_equal(store.batch(np.array(order)), collate([samples[i] for i in order]))
    _assert_batch_equal(store.batch(np.array(order)), collate([store[i] for i in order]))


def test_subset_concatenate_and_parts_in_chunk_order(tmp_path: Path, samples: list[Sample]) -> None:
    store = SampleStore.from_samples(samples)
    sub = store.subset([5, 1])
    _assert_sample_equal(sub[0], samples[5])
    _assert_sample_equal(sub[1], samples[1])
    store.subset([0, 1, 2]).save(tmp_path / "part-000010.npz")
    store.subset([3, 4]).save(tmp_path / "part-000002.npz")
    SampleStore.from_samples([]).save(tmp_path / "part-000005.npz")  # a chunk whose scenes were all skipped
    loaded = SampleStore.load(tmp_path)
    assert loaded.track_ids.tolist() == [samples[i].track_id for i in (3, 4, 0, 1, 2)]
    _assert_batch_equal(loaded.batch(np.arange(5)), collate([samples[i] for i in (3, 4, 0, 1, 2)]))


def test_errors(tmp_path: Path, samples: list[Sample]) -> None:
    store = SampleStore.from_samples(samples)
    with pytest.raises(IndexError):
        store[9]
    with pytest.raises(ValueError, match="empty"):
        store.batch(np.array([], dtype=np.int64))
    short = dataclasses.replace(samples[0], history=np.zeros((10, 2), np.float32), history_valid=np.ones(10, bool))
    with pytest.raises(ValueError, match="lengths"):
        SampleStore.from_samples([samples[1], short])
    with pytest.raises(FileNotFoundError, match="no part"):
        SampleStore.load(tmp_path)
    bad = tmp_path / "part-000000.npz"
    np.savez(bad, vectors=np.zeros((1, 3)))
    with pytest.raises(ValueError, match="missing arrays"):
        SampleStore.load(tmp_path)
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"part-000000\.npz"):
        SampleStore.load(tmp_path)
