"""Many vectorized samples in flat numpy arrays, saved as pickle-free ``.npz`` and gathered into batches.

A store keeps every field of every sample concatenated (vectors, polylines, per-sample arrays) with
per-sample offsets, so :meth:`SampleStore.batch` is a handful of vectorized gathers rather than a
Python loop over samples: it is the training input pipeline's hot path.

A store carries the :class:`~vectornet.data.protocol.DataProtocol` its samples were made under (saved in
every part file as JSON text, never pickled); a cache from before protocols were recorded takes its
protocol from the cache's ``manifest.json``.
"""

from __future__ import annotations

import json
import logging
import os
import re
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
import torch

from vectornet.data.protocol import LEGACY_HZ, DataProtocol, ProtocolError, check_compatible
from vectornet.data.sample import Batch, Sample
from vectornet.vectorize.config import VectorizeConfig
from vectornet.vectorize.features import NUM_FEATURES
from vectornet.vectorize.resample import offsets_from_counts, ragged_arange

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B8 = npt.NDArray[np.bool_]
Str = npt.NDArray[np.str_]

PART_GLOB: Final = "part-*.npz"
_PART_RE: Final = re.compile(r"part-(\d+)\.npz$")
FORMAT_VERSION: Final = 1
MANIFEST: Final = "manifest.json"
_PROTOCOL_KEY: Final = "data_protocol"
logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Arrays:
    """The flat columns of a store; field names are the ``.npz`` keys."""

    vectors: F32  # [sum V, F]
    vector_polyline: I64  # [sum V], polyline index within its own sample
    vector_offsets: I64  # [N + 1]
    polyline_category: I64  # [sum P]
    polyline_id_xy: F32  # [sum P, 2]
    polyline_offsets: I64  # [N + 1]
    target_polyline: I64  # [N], within its own sample
    history: F32  # [N, H, 2]
    history_valid: B8  # [N, H]
    future: F32  # [N, T, 2]
    future_valid: B8  # [N, T]
    origin: F64  # [N, 2]
    heading: F64  # [N]
    scenario_ids: Str  # [N]
    track_ids: Str  # [N]


_FIELDS: Final = tuple(_Arrays.__dataclass_fields__)

_PER_SAMPLE: Final = (
    "target_polyline",
    "history",
    "history_valid",
    "future",
    "future_valid",
    "origin",
    "heading",
    "scenario_ids",
    "track_ids",
)


def _empty_arrays(history_steps: int = 0, future_steps: int = 0) -> _Arrays:
    return _Arrays(
        vectors=np.zeros((0, NUM_FEATURES), np.float32),
        vector_polyline=np.zeros(0, np.int64),
        vector_offsets=np.zeros(1, np.int64),
        polyline_category=np.zeros(0, np.int64),
        polyline_id_xy=np.zeros((0, 2), np.float32),
        polyline_offsets=np.zeros(1, np.int64),
        target_polyline=np.zeros(0, np.int64),
        history=np.zeros((0, history_steps, 2), np.float32),
        history_valid=np.zeros((0, history_steps), np.bool_),
        future=np.zeros((0, future_steps, 2), np.float32),
        future_valid=np.zeros((0, future_steps), np.bool_),
        origin=np.zeros((0, 2), np.float64),
        heading=np.zeros(0, np.float64),
        scenario_ids=np.zeros(0, np.str_),
        track_ids=np.zeros(0, np.str_),
    )


def _ragged_rows(offsets: I64, indices: I64) -> tuple[I64, I64]:
    """Rows of the chosen groups, concatenated in the chosen order, and the groups' sizes."""
    starts = offsets[indices]
    counts = offsets[indices + 1] - starts
    group, within = ragged_arange(counts)
    return starts[group] + within, counts


def _check_consistent(a: _Arrays, where: str) -> None:
    n = a.target_polyline.shape[0]
    ok = (
        a.vector_offsets.shape == (n + 1,)
        and a.polyline_offsets.shape == (n + 1,)
        and int(a.vector_offsets[-1]) == a.vectors.shape[0] == a.vector_polyline.shape[0]
        and int(a.polyline_offsets[-1]) == a.polyline_category.shape[0] == a.polyline_id_xy.shape[0]
        and a.vectors.ndim == 2
        and a.vectors.shape[1] == NUM_FEATURES
        and all(getattr(a, f).shape[0] == n for f in ("history", "future", "origin", "heading", "scenario_ids"))
        and a.track_ids.shape[0] == n
    )
    if not ok:
        raise ValueError(f"{where}: inconsistent sample store arrays (offsets or lengths do not match)")


def _check_protocol(a: _Arrays, protocol: DataProtocol | None, where: str) -> None:
    """A protocol must describe the arrays it labels (an empty store has no lengths to contradict it)."""
    if protocol is None or a.target_polyline.shape[0] == 0:
        return
    shape = (a.history.shape[1], a.future.shape[1], a.vectors.shape[1])
    claimed = (protocol.history_steps, protocol.future_steps, protocol.num_features)
    if shape != claimed:
        raise ProtocolError(f"{where}: samples have (history, future, features) {shape} but the data protocol "
                            f"says {claimed}")


def _legacy_protocol(cache_dir: Path, store: SampleStore) -> DataProtocol | None:
    """The protocol of a cache whose parts record none, from its manifest's vectorize config."""
    manifest = cache_dir / MANIFEST
    try:
        config = VectorizeConfig.from_dict(dict(json.loads(manifest.read_text(encoding="utf-8"))["config"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    logger.warning("cache %s records no data protocol (made by an older vectornet): taking it from %s at %g Hz; "
                   "re-run vectornet preprocess to record it", cache_dir, MANIFEST, LEGACY_HZ)
    return DataProtocol.from_vectorize(config, hz=LEGACY_HZ, history_steps=store.history_steps,
                                       future_steps=store.future_steps)


class SampleStore:
    """Flat storage of many :class:`~vectornet.data.sample.Sample` objects.

    Args:
        arrays: the flat columns.
        protocol: the data protocol the samples were made under; None when unknown.
    """

    def __init__(self, arrays: _Arrays, protocol: DataProtocol | None = None) -> None:
        _check_consistent(arrays, "sample store")
        _check_protocol(arrays, protocol, "sample store")
        self._a = arrays
        self._protocol = protocol

    # Construction and persistence.

    @staticmethod
    def from_samples(samples: Sequence[Sample], protocol: DataProtocol | None = None) -> SampleStore:
        """Concatenate samples (all with the same history and future lengths, made under ``protocol``) into a store."""
        if not samples:
            return SampleStore(_empty_arrays())
        lengths = {(s.history.shape[0], s.future.shape[0]) for s in samples}
        if len(lengths) > 1:
            raise ValueError(f"samples have different (history, future) lengths: {sorted(lengths)}")
        num_vec = np.fromiter((s.num_vectors for s in samples), np.int64, len(samples))
        num_poly = np.fromiter((s.num_polylines for s in samples), np.int64, len(samples))
        return SampleStore(
            _Arrays(
                vectors=np.concatenate([s.vectors for s in samples]).astype(np.float32, copy=False),
                vector_polyline=np.concatenate([s.vector_polyline for s in samples]).astype(np.int64, copy=False),
                vector_offsets=offsets_from_counts(num_vec),
                polyline_category=np.concatenate([s.polyline_category for s in samples]).astype(np.int64),
                polyline_id_xy=np.concatenate([s.polyline_id_xy for s in samples]).astype(np.float32),
                polyline_offsets=offsets_from_counts(num_poly),
                target_polyline=np.fromiter((s.target_polyline for s in samples), np.int64, len(samples)),
                history=np.stack([s.history for s in samples]).astype(np.float32),
                history_valid=np.stack([s.history_valid for s in samples]).astype(np.bool_),
                future=np.stack([s.future for s in samples]).astype(np.float32),
                future_valid=np.stack([s.future_valid for s in samples]).astype(np.bool_),
                origin=np.stack([s.origin for s in samples]).astype(np.float64),
                heading=np.fromiter((s.heading for s in samples), np.float64, len(samples)),
                scenario_ids=np.array([s.scenario_id for s in samples], dtype=np.str_),
                track_ids=np.array([s.track_id for s in samples], dtype=np.str_),
            ),
            protocol,
        )

    @staticmethod
    def concatenate(stores: Sequence[SampleStore]) -> SampleStore:
        """One store holding the samples of ``stores`` in order (empty stores are ignored).

        The result records the stores' protocol when every one records it.

        Raises:
            ProtocolError: when two stores record different protocols.
        """
        full = [s for s in stores if len(s)]
        protocols = [s.protocol for s in full]
        known = [p for p in protocols if p is not None]
        for i, p in enumerate(known[1:], start=2):
            check_compatible(known[0], p, what=f"sample store {i} of {len(known)} against the first")
        protocol = known[0] if known and len(known) == len(full) else None
        parts = [s._a for s in full]
        if not parts:
            return SampleStore(_empty_arrays())
        if len(parts) == 1:
            return SampleStore(parts[0], protocol)
        lengths = {(p.history.shape[1], p.future.shape[1]) for p in parts}
        if len(lengths) > 1:
            raise ValueError(f"stores have different (history, future) lengths: {sorted(lengths)}")

        def cat_offsets(name: str) -> I64:
            offs = [getattr(p, name) for p in parts]
            shift = np.cumsum([0] + [int(o[-1]) for o in offs[:-1]])
            return np.concatenate([offs[0][:1]] + [o[1:] + s for o, s in zip(offs, shift, strict=True)])

        merged = {
            f: np.concatenate([getattr(p, f) for p in parts])
            for f in _FIELDS
            if f not in ("vector_offsets", "polyline_offsets")
        }
        return SampleStore(
            _Arrays(
                vector_offsets=cat_offsets("vector_offsets"),
                polyline_offsets=cat_offsets("polyline_offsets"),
                **merged,
            ),
            protocol,
        )

    def save(self, path: str | Path) -> None:
        """Write the store to one uncompressed ``.npz`` atomically (temp file in the same folder + rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {f: getattr(self._a, f) for f in _FIELDS}
        arrays["format_version"] = np.array(FORMAT_VERSION, dtype=np.int64)
        if self._protocol is not None:
            arrays[_PROTOCOL_KEY] = np.array(self._protocol.to_json(), dtype=np.str_)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @staticmethod
    def load_file(path: str | Path) -> SampleStore:
        """Read one ``.npz`` written by :meth:`save` (never unpickles)."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                contents = {name: z[name] for name in z.files}
        except (OSError, EOFError, ValueError) as e:
            raise ValueError(f"{path}: unreadable sample store file ({e})") from e
        missing = [f for f in _FIELDS if f not in contents]
        if missing:
            raise ValueError(f"{path}: not a sample store file, missing arrays {missing}")
        version = int(contents.get("format_version", -1))
        if version != FORMAT_VERSION:
            raise ValueError(f"{path}: sample store format version {version}, expected {FORMAT_VERSION}")
        arrays = _Arrays(**{f: contents[f] for f in _FIELDS})
        _check_consistent(arrays, str(path))
        protocol = None
        if _PROTOCOL_KEY in contents:
            try:
                protocol = DataProtocol.from_json(str(contents[_PROTOCOL_KEY]))
            except ProtocolError as exc:
                raise ValueError(f"{path}: {exc}") from None
            _check_protocol(arrays, protocol, str(path))
        return SampleStore(arrays, protocol)

    @staticmethod
    def part_files(cache_dir: str | Path) -> list[Path]:
        """The ``part-<chunk>.npz`` files of a preprocessed cache folder, in chunk order."""
        found = [(int(m.group(1)), p) for p in Path(cache_dir).glob(PART_GLOB) if (m := _PART_RE.search(p.name))]
        return [p for _, p in sorted(found)]

    @staticmethod
    def load(cache_dir: str | Path) -> SampleStore:
        """All parts present in a preprocessed cache folder, concatenated in chunk order, with their protocol.

        Raises:
            FileNotFoundError: no such folder, or no part in it.
            ValueError: an unreadable part, or parts made under different protocols (the message names the folder).
        """
        cache_dir = Path(cache_dir)
        if not cache_dir.is_dir():
            raise FileNotFoundError(f"sample cache folder {cache_dir} does not exist")
        files = SampleStore.part_files(cache_dir)
        if not files:
            raise FileNotFoundError(f"sample cache folder {cache_dir} holds no {PART_GLOB} files")
        try:
            store = SampleStore.concatenate([SampleStore.load_file(p) for p in files])
        except ProtocolError as exc:
            raise ProtocolError(f"cache {cache_dir}: {exc}") from None
        if store.protocol is None and len(store):
            store = store.with_protocol(_legacy_protocol(cache_dir, store))
        return store

    # Access.

    def __len__(self) -> int:
        return int(self._a.target_polyline.shape[0])

    @property
    def protocol(self) -> DataProtocol | None:
        """The data protocol the samples were made under; None when unknown."""
        return self._protocol

    def with_protocol(self, protocol: DataProtocol | None) -> SampleStore:
        """The same samples (arrays shared) labelled with ``protocol``."""
        return SampleStore(self._a, protocol)

    @property
    def history_steps(self) -> int:
        """History length H of every sample."""
        return int(self._a.history.shape[1])

    @property
    def future_steps(self) -> int:
        """Future length T of every sample."""
        return int(self._a.future.shape[1])

    @property
    def scenario_ids(self) -> Str:
        """Scenario id of every sample."""
        return self._a.scenario_ids

    @property
    def track_ids(self) -> Str:
        """Target track id of every sample."""
        return self._a.track_ids

    @property
    def num_vectors(self) -> I64:
        """Vectors per sample."""
        return np.diff(self._a.vector_offsets)

    @property
    def num_polylines(self) -> I64:
        """Polylines per sample."""
        return np.diff(self._a.polyline_offsets)

    def _index(self, indices: npt.ArrayLike) -> I64:
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        n = len(self)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"sample index out of range for a store of {n} samples")
        return np.where(idx < 0, idx + n, idx)

    def __getitem__(self, i: int) -> Sample:
        k = int(self._index([i])[0])
        a = self._a
        v0, v1 = int(a.vector_offsets[k]), int(a.vector_offsets[k + 1])
        p0, p1 = int(a.polyline_offsets[k]), int(a.polyline_offsets[k + 1])
        return Sample(
            scenario_id=str(a.scenario_ids[k]),
            track_id=str(a.track_ids[k]),
            vectors=a.vectors[v0:v1],
            vector_polyline=a.vector_polyline[v0:v1],
            polyline_category=a.polyline_category[p0:p1],
            polyline_id_xy=a.polyline_id_xy[p0:p1],
            target_polyline=int(a.target_polyline[k]),
            history=a.history[k],
            history_valid=a.history_valid[k],
            future=a.future[k],
            future_valid=a.future_valid[k],
            origin=a.origin[k],
            heading=float(a.heading[k]),
        )

    def subset(self, indices: npt.ArrayLike) -> SampleStore:
        """A new store of the chosen samples, in the given order (arrays are copied)."""
        idx = self._index(indices)
        a = self._a
        vec_rows, num_vec = _ragged_rows(a.vector_offsets, idx)
        poly_rows, num_poly = _ragged_rows(a.polyline_offsets, idx)
        return SampleStore(
            _Arrays(
                vectors=a.vectors[vec_rows],
                vector_polyline=a.vector_polyline[vec_rows],
                vector_offsets=offsets_from_counts(num_vec),
                polyline_category=a.polyline_category[poly_rows],
                polyline_id_xy=a.polyline_id_xy[poly_rows],
                polyline_offsets=offsets_from_counts(num_poly),
                **{f: getattr(a, f)[idx] for f in _PER_SAMPLE},
            ),
            self._protocol,
        )

    def batch(self, indices: npt.ArrayLike) -> Batch:
        """The :class:`Batch` of the chosen samples; equal to ``collate([store[i] for i in indices])``."""
        idx = self._index(indices)
        if idx.size == 0:
            raise ValueError("cannot batch an empty list of samples")
        a = self._a
        vec_rows, num_vec = _ragged_rows(a.vector_offsets, idx)
        poly_rows, num_poly = _ragged_rows(a.polyline_offsets, idx)
        poly_start = offsets_from_counts(num_poly)[:-1]
        vector_polyline = a.vector_polyline[vec_rows] + np.repeat(poly_start, num_vec)
        return Batch(
            vectors=torch.from_numpy(np.take(a.vectors, vec_rows, axis=0)),
            vector_polyline=torch.from_numpy(vector_polyline),
            polyline_scene=torch.from_numpy(np.repeat(np.arange(idx.size, dtype=np.int64), num_poly)),
            polyline_category=torch.from_numpy(a.polyline_category[poly_rows]),
            polyline_id_xy=torch.from_numpy(a.polyline_id_xy[poly_rows]),
            polyline_offsets=torch.from_numpy(offsets_from_counts(num_poly)),
            target_polyline=torch.from_numpy(a.target_polyline[idx] + poly_start),
            history=torch.from_numpy(a.history[idx]),
            history_valid=torch.from_numpy(a.history_valid[idx]),
            future=torch.from_numpy(a.future[idx]),
            future_valid=torch.from_numpy(a.future_valid[idx]),
            origin=torch.from_numpy(a.origin[idx]),
            heading=torch.from_numpy(a.heading[idx]),
            scenario_ids=a.scenario_ids[idx].tolist(),
            track_ids=a.track_ids[idx].tolist(),
        )
