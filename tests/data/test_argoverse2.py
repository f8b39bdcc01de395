import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from vectornet.data.argoverse2 import Argoverse2Source, read_map, resample_polylines
from vectornet.data.scenario import ObjectType, PolylineKind, Scenario, TrackRole
from vectornet.errors import INVALID, UNREADABLE, ScenarioError


def test_val_scenarios(shared_data: Path) -> None:
    src = Argoverse2Source(shared_data / "argoverse2" / "val")
    keys = src.keys()
    assert len(keys) == 4
    for s in src.load(keys):
        assert isinstance(s, Scenario), s
        assert (s.hz, s.history_steps, s.future_steps) == (10.0, 50, 60)
        (focal,) = s.focal_track_ids
        k = s.tracks.index_of(focal)
        np.testing.assert_array_equal(s.tracks.timestep[s.tracks.rows(k)], np.arange(110))
        assert s.tracks.object_type[k] in (ObjectType.VEHICLE, ObjectType.CYCLIST, ObjectType.BUS)
        assert np.isfinite(s.tracks.heading[s.tracks.rows(k)]).all()
        kinds = set(s.map.kind.tolist())
        assert {PolylineKind.LANE_CENTERLINE, PolylineKind.LANE_BOUNDARY, PolylineKind.CROSSWALK} <= kinds
        bounds = s.map.kind == PolylineKind.LANE_BOUNDARY
        assert all(m for m, b in zip(s.map.mark_type, bounds, strict=True) if b)
        assert len(set(s.map.ids.tolist())) == s.map.num_polylines
        assert s.city
    roles = np.concatenate([s.tracks.role for s in src.load(keys) if isinstance(s, Scenario)])
    assert (roles == TrackRole.SCORED).any()


def test_test_split_has_history_only(shared_data: Path) -> None:
    src = Argoverse2Source(shared_data / "argoverse2" / "test")
    (s,) = list(src.load(src.keys()))
    assert isinstance(s, Scenario) and (s.history_steps, s.future_steps) == (50, 0)
    assert s.tracks.timestep.max() == 49


def test_centerline_from_boundaries_matches_map(shared_data: Path, tmp_path: Path) -> None:
    source = next(p for p in sorted((shared_data / "argoverse2" / "val").iterdir()))
    map_path = next(source.glob("log_map_archive_*.json"))
    doc = json.loads(map_path.read_text())
    for lane in doc["lane_segments"].values():
        del lane["centerline"]
    stripped = tmp_path / map_path.name
    stripped.write_text(json.dumps(doc))
    given, computed = read_map(map_path), read_map(stripped)
    np.testing.assert_array_equal(given.ids, computed.ids)
    lanes = np.flatnonzero(given.kind == PolylineKind.LANE_CENTERLINE)
    assert (np.diff(computed.offsets)[lanes] == 10).all()
    mine = computed.xy[: 10 * lanes.size].reshape(-1, 10, 2)
    theirs = resample_polylines(given.xy, given.offsets, 10).reshape(-1, 10, 2)[lanes]
    # The published centerlines are midpoint lines too, but densified on curves and rounded to the
    # centimetre, so they agree closely on average and within a lane's tolerance everywhere.
    err = np.linalg.norm(mine - theirs, axis=-1)
    assert err.mean() < 0.03 and err.max() < 0.3


def test_resample_matches_devkit() -> None:
    interpolate = pytest.importorskip("av2.geometry.interpolate")
    rng = np.random.default_rng(1)
    lines = [rng.normal(size=(k, 2)).cumsum(axis=0) for k in (2, 3, 8, 31)]
    xy = np.concatenate(lines)
    offsets = np.r_[0, np.cumsum([len(p) for p in lines])]
    out = resample_polylines(xy, offsets, 10).reshape(-1, 10, 2)
    for line, mine in zip(lines, out, strict=True):
        np.testing.assert_allclose(mine, interpolate.interp_arc(10, line), atol=1e-9)
    dup = resample_polylines(np.array([[0, 0], [0, 0], [2, 0], [2, 0.0]]), np.array([0, 4]), 3)
    np.testing.assert_allclose(dup, [[0, 0], [1, 0], [2, 0]])
    np.testing.assert_allclose(resample_polylines(np.array([[5.0, 5.0]]), np.array([0, 1]), 2), [[5, 5], [5, 5]])


def copy_scenario(shared_data: Path, tmp_path: Path) -> tuple[Path, str]:
    src = next(p for p in sorted((shared_data / "argoverse2" / "val").iterdir()))
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    for p in dst.iterdir():
        p.chmod(0o644)
    return dst, src.name


def test_broken_json_and_parquet(shared_data: Path, tmp_path: Path) -> None:
    folder, key = copy_scenario(shared_data, tmp_path)
    map_path = folder / f"log_map_archive_{key}.json"
    map_path.write_text(map_path.read_text()[:500])
    (err,) = list(Argoverse2Source(tmp_path).load([key]))
    assert isinstance(err, ScenarioError) and err.reason == UNREADABLE
    assert str(map_path) in str(err) and key in str(err)
    map_path.write_text(json.dumps({"lane_segments": {"1": {"id": 1}}}))
    (err,) = list(Argoverse2Source(tmp_path).load([key]))
    assert isinstance(err, ScenarioError) and err.reason == INVALID and str(map_path) in str(err)
    track_path = folder / f"scenario_{key}.parquet"
    pq.write_table(pq.read_table(track_path).drop_columns(["heading"]), track_path)
    (err,) = list(Argoverse2Source(tmp_path).load([key]))
    assert isinstance(err, ScenarioError) and err.reason == INVALID and "heading" in str(err)
    track_path.write_bytes(b"not parquet")
    (err,) = list(Argoverse2Source(tmp_path).load([key]))
    assert isinstance(err, ScenarioError) and err.reason == UNREADABLE and str(track_path) in str(err)
