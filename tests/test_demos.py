"""kinesoft.data.demos: the demonstration store (format "kinesoft-demos" v1)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinesoft.data.demos import (
    DATA_KEYS,
    FORMAT,
    DemoSpec,
    DemoWriter,
    open_demos,
)
from kinesoft.data.store import DatasetError


def _spec(**kw) -> DemoSpec:
    base = dict(n_vertices=5, points_per_frame=8, frame_rate_hz=10.0, daq_rate_hz=40.0, design_hash="abc",
                keys=(*DATA_KEYS, "truth/vertices"))
    base.update(kw)
    return DemoSpec(**base)


def _frame(spec: DemoSpec, rng: np.random.Generator, t: float) -> dict[str, np.ndarray]:
    f = {k: rng.normal(size=spec.frame_shape(k)) for k in spec.keys}
    f["timestamp"] = np.float64(t)
    if "servo_released" in spec.keys:
        f["servo_released"] = np.bool_(rng.random() < 0.5)
    return f


def _record(w: DemoWriter, spec: DemoSpec, rng, n: int, seed: int = -1, success: bool = True):
    frames = [_frame(spec, rng, 0.1 * i) for i in range(n)]
    w.begin_episode(seed=seed)
    for f in frames:
        w.append(f)
    w.end_episode(success)
    return frames


def test_round_trip_and_episode_slicing(tmp_path):
    spec = _spec()
    rng = np.random.default_rng(0)
    path = tmp_path / "d.zarr"
    with DemoWriter(path, spec=spec) as w:
        a = _record(w, spec, rng, 3, seed=7, success=True)
        b = _record(w, spec, rng, 5, seed=8, success=False)
    ds = open_demos(path)
    assert ds.attrs["format"] == FORMAT and ds.attrs["daq_samples_per_frame"] == 4
    assert ds.n_episodes == 2 and ds.n_frames == 8
    assert ds.episode_ends.tolist() == [3, 8]
    assert ds.episode_slice(1) == slice(3, 8) and ds.episode_slice(-2) == slice(0, 3)
    assert ds.episode_seed.tolist() == [7, 8] and ds.episode_success.tolist() == [True, False]
    assert ds.incomplete_episodes() == [] and ds.complete_seeds() == {7, 8}
    ep = ds.episode(1)
    assert set(ep) == set(spec.keys)
    for k in spec.keys:
        want = np.stack([f[k] for f in b]).astype(spec.dtype(k))
        np.testing.assert_array_equal(ep[k], want)
    assert ep["truth/vertices"].shape == (5, 3, 5, 3) and ep["resistance_daq"].shape == (5, 4, 3, 4)
    np.testing.assert_array_equal(ds.array("data/strain")[:3], np.stack([f["strain"] for f in a]).astype("f4"))
    assert ds.attrs["units"]["vertices"] == "m" and ds.attrs["units"]["resistance"] == "ohm"
    with pytest.raises(IndexError, match="episode 2 out of range"):
        ds.episode_slice(2)
    with pytest.raises(KeyError, match="points_x"):
        ds.array("points_x")
    assert DemoSpec.from_attrs(ds.attrs).frame_shape("vertices") == (3, 5, 3)


def test_store_without_camera_or_truth_is_valid(tmp_path):
    spec = _spec(keys=("timestamp", "resistance", "vertices"))
    with DemoWriter(tmp_path / "d.zarr", spec=spec) as w:
        _record(w, spec, np.random.default_rng(1), 2)
    ds = open_demos(tmp_path / "d.zarr")
    assert set(ds.episode(0)) == {"timestamp", "resistance", "vertices"}
    assert not (tmp_path / "d.zarr" / "truth").exists()


def test_bad_spec_and_bad_frames_are_named(tmp_path):
    with pytest.raises(ValueError, match="timestamp"):
        _spec(keys=("resistance",))
    with pytest.raises(ValueError, match="unknown key"):
        _spec(keys=("timestamp", "colour"))
    with pytest.raises(ValueError, match="n_vertices"):
        _spec(n_vertices=0)
    spec = _spec()
    with DemoWriter(tmp_path / "d.zarr", spec=spec) as w:
        w.begin_episode()
        f = _frame(spec, np.random.default_rng(0), 0.0)
        with pytest.raises(ValueError, match=r"frame\['vertices'\] has shape \(3, 6, 3\)"):
            w.append({**f, "vertices": np.zeros((3, 6, 3))})
        with pytest.raises(ValueError, match="missing \\['points'\\]"):
            w.append({k: v for k, v in f.items() if k != "points"})
        w.append(f)
        assert w.episode_frames == 1
        w.end_episode(True)
    assert open_demos(tmp_path / "d.zarr").n_frames == 1


def _write_two(tmp_path) -> Path:
    spec = _spec()
    path = tmp_path / "d.zarr"
    with DemoWriter(path, spec=spec) as w:
        rng = np.random.default_rng(2)
        _record(w, spec, rng, 3)
        _record(w, spec, rng, 2)
    return path


def _edit_attrs(path: Path, **kv) -> None:
    meta = json.loads((path / "zarr.json").read_text())
    meta["attributes"].update(kv)
    (path / "zarr.json").write_text(json.dumps(meta))


def test_validation_errors(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        open_demos(tmp_path / "nope.zarr")
    p = _write_two(tmp_path)
    q = tmp_path / "q.zarr"

    shutil.copytree(p, q)
    _edit_attrs(q, format="kinesoft-sim")
    with pytest.raises(DatasetError, match="foreign store.*kinesoft-sim"):
        open_demos(q)
    _edit_attrs(q, format=FORMAT, format_version=2)
    with pytest.raises(DatasetError, match="format_version 2"):
        open_demos(q)
    shutil.rmtree(q)

    shutil.copytree(p, q)
    shutil.rmtree(q / "data" / "points")
    with pytest.raises(DatasetError, match="missing array data/points"):
        open_demos(q)
    shutil.rmtree(q)

    shutil.copytree(p, q)
    import zarr

    zarr.open_group(str(q), mode="r+")["meta/episode_ends"][:] = np.array([3, 2])
    with pytest.raises(DatasetError, match="ragged meta/episode_ends \\[3, 2\\]"):
        open_demos(q)
    zarr.open_group(str(q), mode="r+")["meta/episode_ends"][:] = np.array([3, 9])
    with pytest.raises(DatasetError, match="ends at frame 9 but data/"):
        open_demos(q)
    shutil.rmtree(q)


def test_corrupt_store_raises_named_error(tmp_path):
    p = _write_two(tmp_path)
    (p / "zarr.json").write_text("{not json")
    with pytest.raises(DatasetError, match="corrupt store metadata"):
        open_demos(p)
    p2 = _write_two(tmp_path / "b")
    for chunk in (p2 / "data" / "strain" / "c").rglob("*"):
        if chunk.is_file():
            chunk.write_bytes(b"garbage")
    ds = open_demos(p2)
    with pytest.raises(DatasetError, match="cannot read 'data/strain'|cannot read data/strain"):
        ds.episode(0)


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_interrupted_episode_is_on_disk_and_flagged(tmp_path, exc):
    spec = _spec()
    path = tmp_path / "d.zarr"
    rng = np.random.default_rng(3)
    with pytest.raises(exc):
        with DemoWriter(path, spec=spec) as w:
            _record(w, spec, rng, 2, seed=1)
            w.begin_episode(seed=2)
            for i in range(4):
                w.append(_frame(spec, rng, 0.1 * i))
            raise exc("stop")
    ds = open_demos(path)
    assert ds.n_episodes == 2 and ds.episode_ends.tolist() == [2, 6]
    assert ds.incomplete_episodes() == [1]
    assert ds.episode_complete.tolist() == [True, False] and ds.episode_seed.tolist() == [1, 2]
    assert ds.complete_seeds() == {1}
    assert np.isfinite(ds.episode(1)["strain"]).all()


def test_killed_process_leaves_flushed_frames_flagged(tmp_path):
    """A hard kill (no exception handler runs): what was flushed is on disk, flagged incomplete."""
    path = tmp_path / "d.zarr"
    code = f"""
import os, numpy as np
from kinesoft.data.demos import DemoSpec, DemoWriter
spec = DemoSpec(n_vertices=5, points_per_frame=8, daq_rate_hz=40.0)
w = DemoWriter({str(path)!r}, spec=spec, flush_seconds=0.0)
w.begin_episode(seed=5)
for i in range(3):
    w.append({{k: np.zeros(spec.frame_shape(k)) for k in spec.keys}})
os._exit(3)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stderr
    ds = open_demos(path)
    assert ds.n_frames == 3 and ds.incomplete_episodes() == [0] and ds.episode_seed.tolist() == [5]


def test_reopen_appends_and_keeps_incomplete_tail(tmp_path):
    spec = _spec()
    path = tmp_path / "d.zarr"
    rng = np.random.default_rng(4)
    with DemoWriter(path, spec=spec) as w:
        _record(w, spec, rng, 2, seed=0)
        w.begin_episode(seed=1)
        w.append(_frame(spec, rng, 0.0))
    # reopening keeps the incomplete episode (flagged) and appends after it
    with DemoWriter(path, spec=spec) as w:
        assert w.reopened_incomplete == [1]
        c = _record(w, spec, rng, 3, seed=2)
    ds = open_demos(path)
    assert ds.episode_ends.tolist() == [2, 3, 6] and ds.incomplete_episodes() == [1]
    np.testing.assert_array_equal(ds.episode(2)["resistance"], np.stack([f["resistance"] for f in c]).astype("f4"))
    # asked to, a writer drops an incomplete tail before appending
    with DemoWriter(path, spec=spec) as w:
        w.begin_episode(seed=3)
        w.append(_frame(spec, rng, 0.0))
        w.abort_episode()
    with DemoWriter(path, spec=spec, drop_incomplete_tail=True) as w:
        assert w.n_episodes == 3
        _record(w, spec, rng, 1, seed=4)
    ds = open_demos(path)
    assert ds.episode_ends.tolist() == [2, 3, 6, 7] and ds.episode_seed.tolist() == [0, 1, 2, 4]
    # a different layout cannot be appended
    with pytest.raises(DatasetError, match="n_vertices=5.*6"):
        DemoWriter(path, spec=_spec(n_vertices=6))
    # overwrite starts afresh, but refuses a directory that is not a store
    with DemoWriter(path, spec=spec, overwrite=True) as w:
        assert w.n_episodes == 0
    other = tmp_path / "notastore"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(DatasetError, match="refusing to overwrite"):
        DemoWriter(other, spec=spec, overwrite=True)


def test_discard_and_write_episode(tmp_path):
    spec = _spec()
    path = tmp_path / "d.zarr"
    rng = np.random.default_rng(5)
    with DemoWriter(path, spec=spec, flush_seconds=0.0) as w:  # flush every frame: discard must undo writes
        _record(w, spec, rng, 2, seed=0)
        w.begin_episode(seed=9)
        for i in range(3):
            w.append(_frame(spec, rng, i))
        assert open_demos(path).n_episodes == 2  # the open episode is listed once flushed
        w.discard_episode()
        frames = [_frame(spec, rng, i) for i in range(4)]
        e = w.write_episode({k: np.stack([f[k] for f in frames]) for k in spec.keys}, seed=3, success=True)
        assert e == 1
    ds = open_demos(path)
    assert ds.episode_ends.tolist() == [2, 6] and ds.episode_seed.tolist() == [0, 3]
    assert ds.group["data/timestamp"].shape[0] == 6
    np.testing.assert_array_equal(ds.episode(1)["timestamp"], [0, 1, 2, 3])
