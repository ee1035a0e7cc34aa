"""`kinesoft export lerobot`: a kinesoft-demos store as a LeRobot v3.0 dataset (parquet through pyarrow).

    kinesoft export lerobot --data data/lid_flick.zarr --out data/lid_flick_lerobot [--truth]

The layout (LeRobotDataset v3.0; the lerobot package is not needed to write it):

    meta/info.json                               codebase_version "v3.0", fps, totals, splits, chunking, the
                                                 data_path / video_path templates, features {dtype, shape, names}
    meta/stats.json                              per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
    meta/tasks.parquet                           task_index and the task's text (pandas index "task")
    meta/episodes/chunk-000/file-000.parquet     one row per episode: episode_index, tasks, length,
                                                 dataset_from_index / dataset_to_index (global frame range, end
                                                 excluded), data/chunk_index, data/file_index, meta/episodes/...,
                                                 stats/<feature>/<stat>, kinesoft/seed, kinesoft/store_episode
    data/chunk-000/file-000.parquet              one row per frame: index, episode_index, frame_index, timestamp,
                                                 task_index, observation.state, action, observation.*

Only complete, successful episodes are exported, in store order. Columns (F fingers, S sensors, N vertices,
P points, K DAQ samples per frame; SI units, frames as in `kinesoft.data.demos`):

    observation.state        [F*S + 9]     strain, then the wrist pose's position (m) and the first two columns
                                           of its rotation (the policy's wrist features)
    action                   [F*S + 9]     observation.state of the next frame (a kinesthetic demonstration
                                           has no commands: what the demonstration reached one frame later;
                                           the last frame repeats its own state)
    observation.strain       [F, S]        observation.resistance [F, S] ohm, observation.resistance_daq [K, F, S]
    observation.vertices     [F, N, 3] m   the estimated finger vertices (finger frames)
    observation.wrist_pose   [4, 4]        hand -> world, m
    observation.points       [P, 3] m      wrist camera cloud (hand frame), when the store has it
    truth.*                                with --truth: truth.vertices, truth.object_pose, truth.contact_force

Multi-dimensional features are nested fixed-size lists in the parquet and their `names` label the axes (as
LeRobot does for images); 1-D features name every element. Episodes go to one data file until it exceeds
data_files_size_in_mb, then to the next (chunks of chunks_size files).
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
STAT_KEYS = ("min", "max", "mean", "std", "count", *(f"q{int(round(q * 100)):02d}" for q in QUANTILES))
INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")


@dataclass
class ExportLeRobotConfig:
    """Export a kinesoft-demos store (kinesoft record-demos) as a LeRobot v3.0 dataset."""

    data: Path = Path("data/lid_flick.zarr")
    """The demonstration store."""
    out: Path = Path("data/lid_flick_lerobot")
    """The LeRobot dataset folder to write (must not exist unless --overwrite)."""
    truth: bool = False
    """Also export the simulator's evaluation-only truth (truth.vertices, truth.object_pose, truth.contact_force)."""
    data_files_size_in_mb: float = 100.0
    """Start a new data file once one exceeds this size (LeRobot's default)."""
    overwrite: bool = False
    """Replace an existing dataset folder."""


@dataclass
class ExportReport:
    """What export_lerobot wrote: the folder, episodes, frames, data files, the info.json it wrote."""

    out: Path
    episodes: int
    frames: int
    data_files: list[Path]
    info: dict[str, Any]


def require_pyarrow():
    """pyarrow, or ImportError with the install command."""
    try:
        import pyarrow
        import pyarrow.parquet  # noqa: F401
    except ImportError as e:  # pragma: no cover - an optional dependency
        raise ImportError("kinesoft export lerobot needs pyarrow: pip install 'kinesoft[lerobot]'") from e
    return pyarrow


def _element_names(prefix: str, shape: tuple[int, ...], labels: list[list[str]] | None = None) -> list[str]:
    """Names of every element of a feature of `shape`: prefix_i_j... (or the labels per axis)."""
    axes = labels or [[str(i) for i in range(n)] for n in shape]
    names = [""]
    for ax in axes:
        names = [f"{n}_{a}" if n else a for n in names for a in ax]
    return [f"{prefix}_{n}" for n in names]


def state_names(n_fingers: int, n_sensors: int) -> list[str]:
    """Element names of observation.state / action: strain_f<f>_s<s>, then the wrist features."""
    strain = [f"strain_f{f}_s{s}" for f in range(n_fingers) for s in range(n_sensors)]
    wrist = ["wrist_x", "wrist_y", "wrist_z", "wrist_r00", "wrist_r10", "wrist_r20", "wrist_r01", "wrist_r11",
             "wrist_r21"]
    return strain + wrist


def state_rows(strain: np.ndarray, wrist: np.ndarray) -> np.ndarray:
    """observation.state rows [T, F*S + 9] float32 from strain [T, F, S] and wrist poses [T, 4, 4] m."""
    from kinesoft.policy.geometry import wrist_features

    s = np.asarray(strain, np.float32).reshape(len(strain), -1)
    return np.concatenate([s, np.asarray(wrist_features(np.asarray(wrist, np.float64)), np.float32)], axis=1)


def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot statistics of one feature over frames, values [T, ...]: min, max, mean, std, q01..q99 per element
    (the feature's shape) and count [1] = T. NaN elements are left out of each element's statistics."""
    x = np.asarray(values, dtype=np.float64)
    with np.errstate(all="ignore"), _quiet_nan():
        out = {"min": np.nanmin(x, axis=0), "max": np.nanmax(x, axis=0), "mean": np.nanmean(x, axis=0),
               "std": np.nanstd(x, axis=0), "count": np.array([len(x)], dtype=np.int64)}
        qs = np.nanquantile(x, QUANTILES, axis=0)
    for q, v in zip(STAT_KEYS[5:], qs, strict=True):
        out[q] = v
    return out


class _quiet_nan:
    """Silence 'All-NaN slice' warnings (an all-NaN element gets NaN statistics, as it should)."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        self._w.__exit__(*exc)


def _arrow_column(values: np.ndarray, dtype: str):
    """A pyarrow column of values [T, *shape]: scalars for shape (1,) or (), nested fixed-size lists otherwise."""
    pa = require_pyarrow()
    v = np.ascontiguousarray(values)
    inner = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}[dtype]
    if v.ndim == 1:
        return pa.array(v, type=inner)
    arr = pa.array(v.reshape(-1), type=inner)
    for n in reversed(v.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, int(n))
    return arr


def _stats_json(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    return {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in stats.items()}


def task_text(name: str) -> str:
    """The task's one-line description for meta/tasks.parquet ("lid_flick: <first sentence of its doc>")."""
    from kinesoft.tasks import TASKS

    cls = TASKS.get(name)
    doc = " ".join((cls.__doc__ or "").split()).split(". ")[0].rstrip(".") if cls is not None else ""
    return f"{name}: {doc}" if doc else str(name)


def export_lerobot(cfg: ExportLeRobotConfig) -> ExportReport:
    """Write cfg.data's complete, successful episodes as a LeRobot v3.0 dataset at cfg.out (see the module doc).
    DatasetError for an unreadable store, ValueError when it holds nothing to export or cfg.out exists."""
    pa = require_pyarrow()
    import pyarrow.parquet as pq

    from kinesoft.data.demos import open_demos

    ds = open_demos(cfg.data)
    out = Path(cfg.out)
    if out.exists():
        if not cfg.overwrite:
            raise ValueError(f"{out} exists; use --overwrite to replace it or choose another --out")
        if not out.is_dir() or not ((out / "meta" / "info.json").is_file() or not any(out.iterdir())):
            raise ValueError(f"{out} exists and is not a LeRobot dataset folder; not deleting it")
        shutil.rmtree(out)
    episodes = [e for e in range(ds.n_episodes) if ds.episode_complete[e] and ds.episode_success[e]]
    if not episodes:
        raise ValueError(f"{cfg.data}: no complete, successful episode to export (of {ds.n_episodes})")
    spec = ds.spec
    keys = ds.keys
    need = [k for k in ("strain", "wrist_pose", "timestamp") if k not in keys]
    if need:
        raise ValueError(f"{cfg.data}: the store lacks {need}, which observation.state needs")
    f, s = spec.n_fingers, spec.n_sensors
    task_name = str((ds.attrs.get("task") or {}).get("name") or "kinesoft")
    fps = float(spec.frame_rate_hz)

    # feature name -> (store key or None, dtype, shape, names, unit)
    sn = state_names(f, s)
    features: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": [len(sn)], "names": sn},
        "action": {"dtype": "float32", "shape": [len(sn)], "names": sn},
    }
    columns = {"observation.strain": ("strain", ["finger", "sensor"]),
               "observation.resistance": ("resistance", ["finger", "sensor"]),
               "observation.resistance_daq": ("resistance_daq", ["daq_sample", "finger", "sensor"]),
               "observation.vertices": ("vertices", ["finger", "vertex", "xyz"]),
               "observation.wrist_pose": ("wrist_pose", ["row", "column"]),
               "observation.points": ("points", ["point", "xyz"])}
    if cfg.truth:
        columns.update({"truth.vertices": ("truth/vertices", ["finger", "vertex", "xyz"]),
                        "truth.object_pose": ("truth/object_pose", ["body", "row", "column"]),
                        "truth.contact_force": ("truth/contact_force", None)})
    columns = {c: v for c, v in columns.items() if v[0] in keys}
    for col, (key, axes) in columns.items():
        shape = list(spec.frame_shape(key)) or [1]
        names = axes if axes is not None else [col.split(".")[-1]]
        features[col] = {"dtype": "float32", "shape": shape, "names": names}
    for name, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                        ("index", "int64"), ("task_index", "int64")):
        features[name] = {"dtype": dtype, "shape": [1], "names": None}
    from kinesoft.data.demos import UNITS

    units = {"observation.state": "strain: -, wrist position: m, rotation: -", "action": "as observation.state",
             **{c: UNITS[k] for c, (k, _) in columns.items()}, "timestamp": "s"}

    out.mkdir(parents=True)
    (out / "meta").mkdir()
    max_bytes = cfg.data_files_size_in_mb * 1024 * 1024
    writer = None
    file_index, file_bytes, data_files = -1, math.inf, []
    ep_rows: list[dict[str, Any]] = []
    all_values: dict[str, list[np.ndarray]] = {k: [] for k in features}
    start = 0
    try:
        for new_e, e in enumerate(episodes):
            ep = ds.episode(e, [k for k in keys if k == "timestamp" or k in {v[0] for v in columns.values()}
                                or k in ("strain", "wrist_pose")])
            n = len(ep["timestamp"])
            state = state_rows(ep["strain"], ep["wrist_pose"])
            vals: dict[str, np.ndarray] = {
                "observation.state": state,
                "action": np.concatenate([state[1:], state[-1:]]),
                **{c: np.asarray(ep[k], np.float32).reshape(n, *features[c]["shape"]) if features[c]["shape"] != [1]
                   else np.asarray(ep[k], np.float32) for c, (k, _) in columns.items()},
                "timestamp": (np.asarray(ep["timestamp"], np.float64) - float(ep["timestamp"][0])).astype(np.float32),
                "frame_index": np.arange(n, dtype=np.int64), "episode_index": np.full(n, new_e, np.int64),
                "index": np.arange(start, start + n, dtype=np.int64), "task_index": np.zeros(n, np.int64)}
            table = pa.table({k: _arrow_column(v, features[k]["dtype"]) for k, v in vals.items()})
            if file_bytes > max_bytes:  # a new data file (episodes never span two)
                if writer is not None:
                    writer.close()
                file_index += 1
                path = out / DATA_PATH.format(chunk_index=file_index // CHUNKS_SIZE,
                                              file_index=file_index % CHUNKS_SIZE)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(str(path), table.schema)
                data_files.append(path)
                file_bytes = 0
            writer.write_table(table)
            file_bytes += table.nbytes
            row: dict[str, Any] = {
                "episode_index": new_e, "tasks": [task_text(task_name)], "length": n,
                "data/chunk_index": file_index // CHUNKS_SIZE, "data/file_index": file_index % CHUNKS_SIZE,
                "dataset_from_index": start, "dataset_to_index": start + n,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                "kinesoft/seed": int(ds.episode_seed[e]), "kinesoft/store_episode": int(e)}
            for k, v in vals.items():
                for stat, x in feature_stats(v).items():
                    row[f"stats/{k}/{stat}"] = np.asarray(x).reshape(-1).tolist()
                all_values[k].append(v)
            ep_rows.append(row)
            start += n
    finally:
        if writer is not None:
            writer.close()

    ep_path = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), str(ep_path))
    _write_tasks(out / "meta" / "tasks.parquet", [task_text(task_name)])
    stats = {k: feature_stats(np.concatenate(v)) for k, v in all_values.items()}
    (out / "meta" / "stats.json").write_text(json.dumps(_stats_json(stats), indent=1, allow_nan=True) + "\n")
    info = {"codebase_version": CODEBASE_VERSION, "robot_type": "kinesoft_moe_hand",
            "total_episodes": len(episodes), "total_frames": start, "total_tasks": 1, "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": _number(cfg.data_files_size_in_mb), "video_files_size_in_mb": 200,
            "fps": _number(fps), "splits": {"train": f"0:{len(episodes)}"},
            "data_path": DATA_PATH, "video_path": VIDEO_PATH, "features": features,
            "kinesoft": {"source": str(cfg.data), "format": ds.attrs.get("format"),
                         "format_version": ds.attrs.get("format_version"), "task": task_name, "units": units,
                         "design_hash": spec.design_hash, "daq_rate_hz": spec.daq_rate_hz,
                         "mounts": np.asarray(spec.mounts).tolist(), "truth": bool(cfg.truth)}}
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=1) + "\n")
    print(f"export lerobot: {len(episodes)} episodes, {start} frames of {cfg.data} -> {out} "
          f"(LeRobot {CODEBASE_VERSION}, {len(data_files)} data file(s))", flush=True)
    return ExportReport(out=out, episodes=len(episodes), frames=start, data_files=data_files, info=info)


def _number(x: float) -> int | float:
    """An integral float as int (LeRobot writes fps and file sizes as integers)."""
    return int(x) if float(x).is_integer() else float(x)


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet: task_index per task, the task text as the pandas index "task" (what LeRobot writes
    with pandas; pandas is not needed here, its metadata is written by hand so pandas reads the index back)."""
    pa = require_pyarrow()
    import pyarrow.parquet as pq

    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(meta)}), str(path))
