"""kinesoft.data.lerobot (`kinesoft export lerobot`): a kinesoft-demos store as a LeRobot v3.0 dataset, checked
against the format's documented schema (meta/info.json keys and features, the episodes, tasks and stats tables,
the data files and their indexing) on a small synthetic store; each check able to fail."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from kinesoft.data.demos import ALL_KEYS, DemoSpec, DemoWriter  # noqa: E402
from kinesoft.data.lerobot import STAT_KEYS, ExportLeRobotConfig, export_lerobot, state_rows  # noqa: E402

INFO_KEYS = {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
             "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path",
             "features"}
EPISODE_COLUMNS = {"episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                   "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index"}
FRAME_COLUMNS = {"index", "episode_index", "frame_index", "timestamp", "task_index", "observation.state", "action"}
DTYPES = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}


def _rigid(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    t = np.eye(4)
    t[:3, :3] = q * np.sign(np.linalg.det(q))
    t[:3, 3] = rng.normal(0, 0.05, 3)
    return t


def _store(path: Path, lengths=(5, 7, 4), success=(True, False, True)) -> Path:
    """Episodes with the given lengths and success flags (seeds 10, 11, ...), random frames, the lid task."""
    spec = DemoSpec(n_vertices=6, n_bodies=2, points_per_frame=8, frame_rate_hz=10.0, daq_rate_hz=40.0,
                    design_hash="abc", keys=ALL_KEYS, task={"name": "lid_flick"})
    rng = np.random.default_rng(0)
    with DemoWriter(path, spec=spec) as w:
        for i, (n, ok) in enumerate(zip(lengths, success, strict=True)):
            frames = {k: rng.normal(size=(n, *spec.frame_shape(k))) for k in spec.keys}
            frames["timestamp"] = 3.0 + 0.1 * np.arange(n)  # a hand clock that did not start at 0
            frames["wrist_pose"] = np.stack([_rigid(rng) for _ in range(n)])
            frames["truth/object_pose"] = np.stack([[_rigid(rng), _rigid(rng)] for _ in range(n)])
            w.write_episode(frames, seed=10 + i, success=ok)
    return path


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("lr")
    store = _store(root / "demos.zarr")
    rep = export_lerobot(ExportLeRobotConfig(data=store, out=root / "lerobot"))
    return store, rep


def _info(rep) -> dict:
    return json.loads((rep.out / "meta" / "info.json").read_text())


def test_info_json_has_the_v3_keys_and_well_formed_features(exported):
    _, rep = exported
    info = _info(rep)
    assert INFO_KEYS <= set(info) and info["codebase_version"] == "v3.0"
    assert info["total_episodes"] == 2 and info["total_frames"] == 9 and info["total_tasks"] == 1  # failed: left out
    assert info["fps"] == 10 and info["splits"] == {"train": "0:2"} and info["chunks_size"] == 1000
    assert info["data_path"].format(chunk_index=0, file_index=0) == "data/chunk-000/file-000.parquet"
    assert "{video_key}" in info["video_path"] and "{chunk_index:03d}" in info["video_path"]
    feats = info["features"]
    assert FRAME_COLUMNS <= set(feats)
    for name, ft in feats.items():
        assert ft["dtype"] in DTYPES, name
        assert isinstance(ft["shape"], list) and all(isinstance(d, int) and d >= 1 for d in ft["shape"]), name
        names = ft["names"]
        if names is not None:  # 1-D: one name per element; more dimensions: one name per axis
            assert len(names) == (ft["shape"][0] if len(ft["shape"]) == 1 else len(ft["shape"])), name
    assert feats["observation.vertices"]["shape"] == [3, 6, 3]
    assert feats["observation.resistance_daq"]["shape"] == [4, 3, 4]
    assert feats["observation.state"]["shape"] == [3 * 4 + 9] == feats["action"]["shape"]
    assert not any(k.startswith("truth.") for k in feats)  # evaluation-only truth only on request


def test_data_files_match_the_features_and_the_indexing_is_consistent(exported):
    _, rep = exported
    info = _info(rep)
    feats = info["features"]
    data = pq.read_table(rep.out / info["data_path"].format(chunk_index=0, file_index=0))
    assert set(data.column_names) == set(feats) and data.num_rows == info["total_frames"]
    for name, ft in feats.items():  # arrow types: nested fixed-size lists of the feature's shape
        t = data.schema.field(name).type
        dims = []
        while pa.types.is_fixed_size_list(t):
            dims.append(t.list_size)
            t = t.value_type
        assert t == DTYPES[ft["dtype"]], name
        assert (dims or [1]) == ft["shape"], name
    col = {k: data.column(k).to_numpy() for k in INFO_INDEX}
    assert np.array_equal(col["index"], np.arange(info["total_frames"]))
    eps = pq.read_table(rep.out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert EPISODE_COLUMNS <= set(eps[0]) and len(eps) == info["total_episodes"]
    assert [e["episode_index"] for e in eps] == [0, 1] and [e["kinesoft/seed"] for e in eps] == [10, 12]
    assert sum(e["length"] for e in eps) == info["total_frames"]
    for e in eps:
        lo, hi = e["dataset_from_index"], e["dataset_to_index"]
        assert hi - lo == e["length"]
        assert (col["episode_index"][lo:hi] == e["episode_index"]).all()
        assert np.array_equal(col["frame_index"][lo:hi], np.arange(e["length"]))
        assert np.allclose(col["timestamp"][lo:hi], np.arange(e["length"]) / info["fps"], atol=1e-5)
        assert (rep.out / info["data_path"].format(chunk_index=e["data/chunk_index"],
                                                    file_index=e["data/file_index"])).is_file()
        for k in ("observation.state", "action"):
            assert all(f"stats/{k}/{s}" in e for s in STAT_KEYS)
    tasks = pq.read_table(rep.out / "meta" / "tasks.parquet")
    assert tasks.column("task_index").to_pylist() == [0] and set(col["task_index"]) == {0}
    task = tasks.column("task").to_pylist()[0]
    assert task.startswith("lid_flick") and eps[0]["tasks"] == [task]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # LeRobot's pandas index


INFO_INDEX = ("index", "episode_index", "frame_index", "timestamp", "task_index")


def test_values_are_the_stores_and_stats_cover_every_feature(exported):
    from kinesoft.data.demos import open_demos

    store, rep = exported
    info = _info(rep)
    ds = open_demos(store)
    data = pq.read_table(rep.out / "data" / "chunk-000" / "file-000.parquet")
    v = np.asarray(data.column("observation.vertices").to_pylist(), np.float32)
    ep2 = ds.episode(2)
    assert np.allclose(v[5:], ep2["vertices"])  # the second exported episode is store episode 2 (1 failed)
    state = np.asarray(data.column("observation.state").to_pylist(), np.float32)
    action = np.asarray(data.column("action").to_pylist(), np.float32)
    assert np.allclose(state[5:], state_rows(ep2["strain"], ep2["wrist_pose"]), atol=1e-6)
    assert np.allclose(action[5:8], state[6:9]) and np.allclose(action[8], state[8])  # next state; last holds
    stats = json.loads((rep.out / "meta" / "stats.json").read_text())
    assert set(stats) == set(info["features"])
    for name, st in stats.items():
        assert set(st) == set(STAT_KEYS), name
        assert st["count"] == [info["total_frames"]], name
        shape = info["features"][name]["shape"]
        lo, mid, hi = (np.asarray(st[k]) for k in ("min", "mean", "max"))
        assert lo.shape == (tuple(shape) if shape != [1] else ()) or lo.size == int(np.prod(shape)), name
        assert (lo <= mid + 1e-9).all() and (mid <= hi + 1e-9).all() and (np.asarray(st["std"]) >= 0).all(), name
    assert np.allclose(stats["observation.vertices"]["mean"], v.mean(axis=0), atol=1e-5)


def test_small_data_files_split_by_episode_and_truth_on_request(tmp_path):
    store = _store(tmp_path / "demos.zarr", lengths=(5, 6, 4), success=(True, True, True))
    rep = export_lerobot(ExportLeRobotConfig(data=store, out=tmp_path / "lr", truth=True,
                                             data_files_size_in_mb=1e-6))
    info = _info(rep)
    assert len(rep.data_files) == 3 and {"truth.vertices", "truth.object_pose"} <= set(info["features"])
    eps = pq.read_table(rep.out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    for e in eps:  # each episode whole in the file its row names, global indices kept
        t = pq.read_table(rep.out / info["data_path"].format(chunk_index=e["data/chunk_index"],
                                                                file_index=e["data/file_index"]))
        assert t.num_rows == e["length"]
        assert t.column("index").to_pylist() == list(range(e["dataset_from_index"], e["dataset_to_index"]))
    assert [e["data/file_index"] for e in eps] == [0, 1, 2]


def test_refuses_an_existing_folder_and_a_store_without_successes(tmp_path, exported):
    _, rep = exported
    with pytest.raises(ValueError, match="exists"):
        export_lerobot(ExportLeRobotConfig(data=exported[0], out=rep.out))
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a LeRobot dataset"):
        export_lerobot(ExportLeRobotConfig(data=exported[0], out=other, overwrite=True))
    assert (other / "keep.txt").is_file()
    again = export_lerobot(ExportLeRobotConfig(data=exported[0], out=tmp_path / "copy"))
    again = export_lerobot(ExportLeRobotConfig(data=exported[0], out=again.out, overwrite=True))
    assert again.frames == rep.frames
    store = _store(tmp_path / "fail.zarr", lengths=(3,), success=(False,))
    with pytest.raises(ValueError, match="no complete, successful episode"):
        export_lerobot(ExportLeRobotConfig(data=store, out=tmp_path / "none"))
    assert not (tmp_path / "none").exists()
