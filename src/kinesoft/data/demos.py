"""The demonstration store: zarr v3, format "kinesoft-demos", version 1 (layout: docs/CONTRACTS.md).

The Diffusion Policy replay-buffer layout: every array under `data/` (and `truth/`) has axis 0 = frame, one
frame per policy step at `frame_rate_hz`, concatenated over all episodes; `meta/episode_ends` [E] int64 holds
the cumulative end of each episode, so episode e spans frames ends[e-1]:ends[e] (ends[-1] = 0).

    spec = DemoSpec.for_estimator(estimator, hand=HandDesign.moe())
    with DemoWriter("data/T.zarr", spec=spec) as w:
        w.begin_episode(seed=3)
        for ...: w.append({"timestamp": t, "resistance": r, ...})    # one frame, keys = spec.keys
        w.end_episode(success=True)
    ds = open_demos("data/T.zarr"); ds.episode(0)["vertices"]       # [T_e, F, N, 3] m

Nothing recorded is lost: frames are buffered in memory and written every `flush_seconds`, and on
end_episode, close, an exception or Ctrl-C. The episode being recorded is listed in `meta/` from its first
write on with episode_complete = False, so even a killed process leaves it on disk, flagged incomplete, up to
its last flush. Write order makes every interruption readable: data arrays first, then the episode's meta
entry (episode_ends last), so the store's length T = ends[-1] never points past written data; frames beyond
it (a flush cut short) are ignored and overwritten by the next writer.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.data.store import DatasetError, open_versioned_group, remove_store
from kinesoft.io import to_jsonable

FORMAT = "kinesoft-demos"
FORMAT_VERSION = 1

#: Per-frame keys a recording through the device protocols holds (stored under data/).
DATA_KEYS: tuple[str, ...] = ("timestamp", "resistance", "resistance_daq", "strain", "vertices", "servo_angles",
                              "servo_released", "wrist_pose", "points")
#: Evaluation-only keys a simulation adds (stored under truth/; absent on a real hand).
TRUTH_KEYS: tuple[str, ...] = ("truth/vertices", "truth/object_pose", "truth/contact_force")
ALL_KEYS = DATA_KEYS + TRUTH_KEYS
META_ARRAYS: dict[str, str] = {"episode_ends": "int64", "episode_seed": "int64", "episode_success": "bool",
                               "episode_complete": "bool"}

UNITS: dict[str, str] = {
    "timestamp": "s", "resistance": "ohm", "resistance_daq": "ohm", "strain": "-", "vertices": "m",
    "servo_angles": "rad", "servo_released": "-", "wrist_pose": "m", "points": "m", "truth/vertices": "m",
    "truth/object_pose": "m", "truth/contact_force": "N", "episode_ends": "frame index", "episode_seed": "-",
    "episode_success": "-", "episode_complete": "-",
}

_REQUIRED_ATTRS = ("format", "format_version", "frame_rate_hz", "daq_rate_hz", "daq_samples_per_frame",
                   "points_per_frame", "n_fingers", "n_sensors", "n_servos", "n_vertices", "n_truth_vertices",
                   "n_bodies", "design_hash", "mounts", "keys", "units")


def store_path(key: str) -> str:
    """Array path inside the store of a frame key: "vertices" -> "data/vertices"; "truth/x" stays."""
    return key if key.startswith("truth/") else f"data/{key}"


def frame_key(name: str) -> str:
    """Frame key of a name given either way ("data/vertices" or "vertices")."""
    return name[len("data/"):] if name.startswith("data/") else name


@dataclass
class DemoSpec:
    """What a demonstration store holds: the hand's layout, rates and the keys recorded (MOE defaults).

    n_fingers F, n_sensors S per finger, n_servos J per finger, n_vertices N of the estimator's mesh,
    n_truth_vertices N_t of the simulator's mesh behind truth/vertices (None: N, the same mesh), n_bodies B
    rigid bodies in truth/object_pose, points_per_frame P, frame_rate_hz (policy step rate), daq_rate_hz (the
    strain DAQ's; resistance_daq holds K = round(daq_rate_hz / frame_rate_hz) samples per frame),
    design_hash of the finger design the vertices belong to, mounts [F, 4, 4] finger frame -> hand frame
    (m), keys: the frame keys recorded (a subset of ALL_KEYS, "timestamp" always), task / estimator:
    JSON-able descriptions (or None), created_by: free text.
    Build it from the estimator and hand with `DemoSpec.for_estimator` so no dimension is typed twice.
    """

    n_vertices: int = 0
    n_fingers: int = 3
    n_sensors: int = 4
    n_servos: int = 2
    n_truth_vertices: int | None = None
    n_bodies: int = 0
    points_per_frame: int = 1024
    frame_rate_hz: float = 10.0
    daq_rate_hz: float = 400.0
    design_hash: str = ""
    mounts: np.ndarray | None = None
    keys: tuple[str, ...] = DATA_KEYS
    task: dict[str, Any] | None = None
    estimator: dict[str, Any] | None = None
    created_by: str = "kinesoft"

    def __post_init__(self) -> None:
        self.keys = tuple(frame_key(k) for k in self.keys)
        unknown = [k for k in self.keys if k not in ALL_KEYS]
        if unknown:
            raise ValueError(f"DemoSpec.keys: unknown key(s) {unknown}; known: {list(ALL_KEYS)}")
        if "timestamp" not in self.keys:
            raise ValueError("DemoSpec.keys must include 'timestamp' (every frame has a time)")
        if len(set(self.keys)) != len(self.keys):
            raise ValueError(f"DemoSpec.keys has duplicates: {list(self.keys)}")
        for name in ("n_fingers", "n_sensors", "n_servos"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"DemoSpec.{name} must be >= 1, got {getattr(self, name)!r}")
        if any(k in self.keys for k in ("vertices", "truth/vertices")) and int(self.n_vertices) < 1:
            raise ValueError(f"DemoSpec.n_vertices must be >= 1 when vertices are recorded, got {self.n_vertices!r}")
        if "points" in self.keys and int(self.points_per_frame) < 1:
            raise ValueError(f"DemoSpec.points_per_frame must be >= 1, got {self.points_per_frame!r}")
        if "truth/object_pose" in self.keys and int(self.n_bodies) < 1:
            raise ValueError(f"DemoSpec.n_bodies must be >= 1 with truth/object_pose, got {self.n_bodies!r}")
        if not (math.isfinite(self.frame_rate_hz) and self.frame_rate_hz > 0):
            raise ValueError(f"DemoSpec.frame_rate_hz must be > 0 Hz, got {self.frame_rate_hz!r}")
        if not (math.isfinite(self.daq_rate_hz) and self.daq_rate_hz >= self.frame_rate_hz):
            raise ValueError(f"DemoSpec.daq_rate_hz must be >= frame_rate_hz ({self.frame_rate_hz} Hz), "
                             f"got {self.daq_rate_hz!r}")
        if self.mounts is None:
            self.mounts = np.tile(np.eye(4), (self.n_fingers, 1, 1))
        self.mounts = np.asarray(self.mounts, dtype=np.float64)
        if self.mounts.shape != (self.n_fingers, 4, 4):
            raise ValueError(f"DemoSpec.mounts must be [F, 4, 4] = ({self.n_fingers}, 4, 4), got {self.mounts.shape}")

    @property
    def daq_samples_per_frame(self) -> int:
        """K, DAQ samples per frame in resistance_daq."""
        return max(1, int(round(self.daq_rate_hz / self.frame_rate_hz)))

    @property
    def truth_vertices(self) -> int:
        """N_t: vertices per finger of truth/vertices."""
        return int(self.n_truth_vertices if self.n_truth_vertices is not None else self.n_vertices)

    def frame_shape(self, key: str) -> tuple[int, ...]:
        """Trailing shape (one frame) of `key`."""
        f, s, j = self.n_fingers, self.n_sensors, self.n_servos
        return {
            "timestamp": (), "resistance": (f, s), "resistance_daq": (self.daq_samples_per_frame, f, s),
            "strain": (f, s), "vertices": (f, self.n_vertices, 3), "servo_angles": (f, j), "servo_released": (),
            "wrist_pose": (4, 4), "points": (self.points_per_frame, 3),
            "truth/vertices": (f, self.truth_vertices, 3), "truth/object_pose": (self.n_bodies, 4, 4),
            "truth/contact_force": (),
        }[frame_key(key)]

    @staticmethod
    def dtype(key: str) -> str:
        k = frame_key(key)
        return {"timestamp": "float64", "servo_released": "bool"}.get(k, "float32")

    def attrs(self) -> dict[str, Any]:
        """The store attributes this spec writes (JSON-able)."""
        return to_jsonable({
            "format": FORMAT, "format_version": FORMAT_VERSION, "frame_rate_hz": float(self.frame_rate_hz),
            "daq_rate_hz": float(self.daq_rate_hz), "daq_samples_per_frame": self.daq_samples_per_frame,
            "points_per_frame": int(self.points_per_frame), "n_fingers": int(self.n_fingers),
            "n_sensors": int(self.n_sensors), "n_servos": int(self.n_servos), "n_vertices": int(self.n_vertices),
            "n_truth_vertices": self.truth_vertices, "n_bodies": int(self.n_bodies),
            "design_hash": str(self.design_hash), "mounts": self.mounts, "keys": list(self.keys),
            "units": {k: UNITS[k] for k in (*self.keys, *META_ARRAYS)}, "task": self.task,
            "estimator": self.estimator, "created_by": self.created_by,
        })

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any]) -> DemoSpec:
        """The spec a store was written with."""
        return cls(n_vertices=int(attrs["n_vertices"]), n_fingers=int(attrs["n_fingers"]),
                   n_sensors=int(attrs["n_sensors"]), n_servos=int(attrs["n_servos"]),
                   n_truth_vertices=int(attrs["n_truth_vertices"]), n_bodies=int(attrs["n_bodies"]),
                   points_per_frame=int(attrs["points_per_frame"]), frame_rate_hz=float(attrs["frame_rate_hz"]),
                   daq_rate_hz=float(attrs["daq_rate_hz"]), design_hash=str(attrs["design_hash"]),
                   mounts=np.asarray(attrs["mounts"], dtype=np.float64), keys=tuple(attrs["keys"]),
                   task=attrs.get("task"), estimator=attrs.get("estimator"),
                   created_by=str(attrs.get("created_by", "")))

    @classmethod
    def for_estimator(cls, estimator: Any, hand: Any = None, **kw: Any) -> DemoSpec:
        """Dimensions from a shape estimator (N, S, design hash) and a HandDesign (F, J, mounts; default MOE);
        `kw` sets the rest (keys, rates, points_per_frame, task, ...)."""
        from kinesoft.align.calibration import estimator_ref
        from kinesoft.hand import HandDesign

        hand = hand if hand is not None else HandDesign.moe()
        mounts = np.stack([mount_matrix(m) for m in hand.mounts])
        kw.setdefault("estimator", estimator_ref(estimator))
        return cls(n_vertices=int(estimator.n_vertices), n_fingers=len(hand.fingers),
                   n_sensors=int(hand.fingers[0].n_sensors), n_servos=int(hand.fingers[0].n_servos),
                   design_hash=str(getattr(estimator, "design_hash", "") or hand.fingers[0].design_hash()),
                   mounts=mounts, **kw)


def mount_matrix(mount: Any) -> np.ndarray:
    """[4, 4] finger -> hand transform of a MountPose (rotation [3, 3], translation [3] m)."""
    m = np.eye(4)
    m[:3, :3] = np.asarray(mount.rotation, dtype=np.float64)
    m[:3, 3] = np.asarray(mount.translation, dtype=np.float64)
    return m


def _chunk_frames(spec: DemoSpec, key: str) -> int:
    """Frames per chunk: about 1 MiB per chunk file, never more than 1000 frames."""
    nbytes = int(np.prod(spec.frame_shape(key), dtype=np.int64)) * np.dtype(spec.dtype(key)).itemsize
    return int(max(1, min(1000, (1 << 20) // max(1, nbytes))))


# ---------------------------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class DemoDataset:
    """An opened, validated kinesoft-demos store (read-only view; E episodes, T frames).

    `attrs` is a copy of the store attributes; `spec` the DemoSpec they describe; `keys` the frame keys held.
    """

    path: Path
    group: Any  # zarr.Group
    attrs: dict[str, Any] = field(default_factory=dict)
    episode_ends: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    episode_seed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    episode_success: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    episode_complete: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    @property
    def spec(self) -> DemoSpec:
        return DemoSpec.from_attrs(self.attrs)

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self.attrs["keys"])

    @property
    def n_episodes(self) -> int:
        """E."""
        return int(len(self.episode_ends))

    @property
    def n_frames(self) -> int:
        """T, frames over all episodes."""
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    def episode_slice(self, e: int) -> slice:
        """Frames of episode e (negative e counts from the end); IndexError outside [-E, E)."""
        n = self.n_episodes
        if not -n <= e < n:
            raise IndexError(f"episode {e} out of range for a store of {n} episodes")
        e %= n
        return slice(int(self.episode_ends[e - 1]) if e > 0 else 0, int(self.episode_ends[e]))

    def _read(self, key: str, sl: slice) -> np.ndarray:
        k = frame_key(key)
        if k not in self.keys:
            raise KeyError(f"{self.path}: no key {key!r} in this store (it holds {list(self.keys)})")
        try:
            return np.asarray(self.group[store_path(k)][sl])
        except Exception as e:  # an unreadable chunk: name it instead of a codec traceback
            raise DatasetError(f"{self.path}: cannot read {store_path(k)!r} frames {sl.start}:{sl.stop} "
                               f"({type(e).__name__}: {e})") from e

    def episode(self, e: int, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Episode e's frames: {key: [T_e, ...]} for every key held (or `keys`); truth keys keep "truth/"."""
        sl = self.episode_slice(e)
        return {frame_key(k): self._read(k, sl) for k in (keys if keys is not None else self.keys)}

    def array(self, key: str) -> np.ndarray:
        """All T frames of `key` ([T, ...], numpy)."""
        return self._read(key, slice(0, self.n_frames))

    def incomplete_episodes(self) -> list[int]:
        """Episodes stopped mid-recording (Ctrl-C, crash): kept, flagged, never silently dropped."""
        return [int(i) for i in np.flatnonzero(~self.episode_complete)]

    def complete_seeds(self) -> set[int]:
        """Task seeds of the complete episodes (to resume a recording by episode)."""
        return {int(s) for s, c in zip(self.episode_seed, self.episode_complete, strict=True) if c}


def open_demos(path: str | Path, mode: str = "r") -> DemoDataset:
    """Open and validate a kinesoft-demos store. mode "r" or "r+" (the writer's).

    Raises DatasetError naming the problem: no store there, corrupt metadata, a foreign format or an
    unsupported version, a missing attribute/array, an array of the wrong shape or dtype, or ragged episode
    ends (not strictly increasing, or past the end of the data).
    """
    path = Path(path)
    g, attrs = open_versioned_group(path, mode, FORMAT, FORMAT_VERSION, _REQUIRED_ATTRS, "demonstration store",
                                    f"a {FORMAT} directory")
    try:
        spec = DemoSpec.from_attrs(attrs)
    except (TypeError, ValueError, KeyError) as e:
        raise DatasetError(f"{path}: corrupt store attributes ({e})") from e

    def node(p: str) -> Any:
        try:
            return g[p]
        except KeyError:
            return None
        except Exception as e:
            raise DatasetError(f"{path}: corrupt array metadata at {p!r} ({type(e).__name__}: {e})") from e

    meta = {}
    for name, dtype in META_ARRAYS.items():
        a = node(f"meta/{name}")
        if a is None:
            raise DatasetError(f"{path}: corrupt store: missing array meta/{name}")
        if a.ndim != 1 or str(a.dtype) != dtype:
            raise DatasetError(f"{path}: array meta/{name} has shape {a.shape} / dtype {a.dtype}, expected "
                               f"[E] {dtype}")
        meta[name] = a
    try:
        ends = np.asarray(meta["episode_ends"][:], dtype=np.int64)
        n_ep = len(ends)
        # A crash between the meta writes can leave the other meta arrays one entry longer than episode_ends.
        rest = {k: np.asarray(meta[k][:n_ep]) for k in META_ARRAYS if k != "episode_ends"}
    except Exception as e:
        raise DatasetError(f"{path}: cannot read meta/ ({type(e).__name__}: {e})") from e
    short = [k for k, v in rest.items() if len(v) < n_ep]
    if short:
        raise DatasetError(f"{path}: corrupt store: meta/{short[0]} has {len(rest[short[0]])} entries for "
                           f"{n_ep} episodes")
    if n_ep and (ends[0] <= 0 or np.any(np.diff(ends) <= 0)):
        raise DatasetError(f"{path}: ragged meta/episode_ends {ends.tolist()}: must be strictly increasing and "
                           "> 0 (cumulative episode ends)")
    t = int(ends[-1]) if n_ep else 0
    for k in spec.keys:
        a = node(store_path(k))
        if a is None:
            raise DatasetError(f"{path}: corrupt store: missing array {store_path(k)} (listed in attribute keys)")
        want = spec.frame_shape(k)
        if tuple(a.shape[1:]) != want or str(a.dtype) != spec.dtype(k):
            raise DatasetError(f"{path}: array {store_path(k)} has shape {tuple(a.shape)} / dtype {a.dtype}, "
                               f"expected [T, {', '.join(map(str, want))}] {spec.dtype(k)}".replace("[T, ]", "[T]"))
        if a.shape[0] < t:
            raise DatasetError(f"{path}: ragged store: meta/episode_ends ends at frame {t} but {store_path(k)} "
                               f"holds {a.shape[0]} frames")
    return DemoDataset(path=path, group=g, attrs=attrs, episode_ends=ends, episode_seed=rest["episode_seed"],
                       episode_success=rest["episode_success"].astype(bool),
                       episode_complete=rest["episode_complete"].astype(bool))


# ---------------------------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _defer_sigint() -> Iterator[None]:
    """Hold Ctrl-C back while a flush writes data + meta, then deliver it: a flush is never cut in half by it.
    (Only the main thread can install a handler; elsewhere this is a no-op.)"""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got: list[Any] = []
    try:
        old = signal.signal(signal.SIGINT, lambda s, f: got.append((s, f)))
    except (ValueError, OSError):  # not the main interpreter
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        if got and callable(old):
            old(*got[0])
        elif got:
            raise KeyboardInterrupt


class DemoWriter:
    """Append episodes to a kinesoft-demos store (creates it, or reopens it to append).

    path: the store directory (conventionally *.zarr). spec: what each frame holds. overwrite: replace an
    existing store. drop_incomplete_tail: on reopening, delete trailing incomplete episodes instead of keeping
    them (flagged) before the new ones. flush_seconds: buffered frames reach the disk at least this often.

    Reopening checks that the store's layout (dimensions, keys, design hash, rates) equals `spec`'s and raises
    DatasetError naming the first difference. Use it as a context manager: leaving the block by an exception
    or Ctrl-C writes the open episode, flagged incomplete, before the exception goes on.
    """

    def __init__(self, path: str | Path, *, spec: DemoSpec, overwrite: bool = False,
                 drop_incomplete_tail: bool = False, flush_seconds: float = 2.0):
        import zarr

        if not isinstance(spec, DemoSpec):
            raise TypeError(f"spec must be a DemoSpec, got {type(spec).__name__}")
        self.path = Path(path)
        self.spec = spec
        self.flush_seconds = float(flush_seconds)
        if self.path.exists() and overwrite:
            remove_store(self.path)
        if self.path.exists():
            ds = open_demos(self.path, mode="r+")
            self._check_compatible(DemoSpec.from_attrs(ds.attrs))
            g = ds.group
            ends = ds.episode_ends
            keep = len(ends)
            if drop_incomplete_tail:
                while keep and not ds.episode_complete[keep - 1]:
                    keep -= 1
            self._ends = [int(x) for x in ends[:keep]]
            self._seed = [int(x) for x in ds.episode_seed[:keep]]
            self._success = [bool(x) for x in ds.episode_success[:keep]]
            self._complete = [bool(x) for x in ds.episode_complete[:keep]]
            self._group = g
            self.reopened_incomplete = [i for i in range(keep) if not self._complete[i]]
            """Incomplete episodes found on reopening (reported, kept)."""
            with _defer_sigint():
                self._truncate(self._ends[-1] if self._ends else 0)
                self._write_meta()
        else:
            g = zarr.open_group(str(self.path), mode="w")
            data, truth, meta = g.create_group("data"), None, g.create_group("meta")
            for k in spec.keys:
                parent = data
                if k.startswith("truth/"):
                    truth = truth if truth is not None else g.create_group("truth")
                    parent = truth
                shape = spec.frame_shape(k)
                dtype = spec.dtype(k)
                parent.create_array(k.split("/")[-1], shape=(0, *shape), chunks=(_chunk_frames(spec, k), *shape),
                                    dtype=dtype, fill_value=False if dtype == "bool" else math.nan)
            for name, dtype in META_ARRAYS.items():
                meta.create_array(name, shape=(0,), chunks=(4096,), dtype=dtype,
                                  fill_value=False if dtype == "bool" else 0)
            g.attrs.update(spec.attrs())
            self._group = g
            self._ends, self._seed, self._success, self._complete = [], [], [], []
            self.reopened_incomplete = []
        self._buffer: dict[str, list[np.ndarray]] = {k: [] for k in spec.keys}
        self._episode_open = False
        self._episode_listed = False
        self._episode_seed = -1
        self._episode_start = self.n_frames
        self._written = self.n_frames  # frames of data on disk (including the open episode's flushed ones)
        self._last_flush = time.monotonic()
        self._closed = False

    # -- state ------------------------------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        """Frames of the stored episodes, not counting the open episode's."""
        if self._episode_open:
            return self._episode_start
        return self._ends[-1] if self._ends else 0

    @property
    def n_episodes(self) -> int:
        """Episodes on disk (the open one counts once its first frames are flushed)."""
        return len(self._ends)

    @property
    def episode_open(self) -> bool:
        return self._episode_open

    @property
    def episode_frames(self) -> int:
        """Frames of the open episode so far (flushed + buffered)."""
        if not self._episode_open:
            return 0
        return self._written - self._episode_start + len(self._buffer["timestamp"])

    # -- API --------------------------------------------------------------------------------------------------
    def begin_episode(self, seed: int = -1) -> None:
        """Start an episode (task seed, -1 for a real/taught one)."""
        self._check_open()
        if self._episode_open:
            raise RuntimeError("begin_episode: an episode is already open (end_episode or discard_episode first)")
        self._episode_open = True
        self._episode_listed = False
        self._episode_seed = int(seed)
        self._episode_start = self._written
        self._last_flush = time.monotonic()

    def append(self, frame: Mapping[str, Any]) -> None:
        """Buffer one frame: {key: value of spec.frame_shape(key)} for exactly spec.keys ("data/" prefix
        optional). Raises ValueError naming a missing, unknown or mis-shaped key; nothing is buffered then."""
        self._check_open()
        if not self._episode_open:
            raise RuntimeError("append: no episode open (call begin_episode first)")
        given = {frame_key(k): v for k, v in frame.items()}
        missing = [k for k in self.spec.keys if k not in given]
        extra = [k for k in given if k not in self.spec.keys]
        if missing or extra:
            raise ValueError(f"frame keys do not match the store: missing {missing}, unexpected {extra}")
        row = {}
        for k in self.spec.keys:
            v = np.asarray(given[k], dtype=self.spec.dtype(k))
            if v.shape != self.spec.frame_shape(k):
                raise ValueError(f"frame[{k!r}] has shape {v.shape}, expected {self.spec.frame_shape(k)}")
            row[k] = v
        for k, v in row.items():
            self._buffer[k].append(v)
        if time.monotonic() - self._last_flush >= self.flush_seconds:
            self.flush()

    def flush(self) -> None:
        """Write the buffered frames and the open episode's meta entry (flagged incomplete until it ends)."""
        self._check_open()
        n = len(self._buffer["timestamp"])
        self._last_flush = time.monotonic()
        if n == 0:
            return
        with _defer_sigint():
            t0, t1 = self._written, self._written + n
            for k in self.spec.keys:
                a = self._group[store_path(k)]
                if a.shape[0] < t1:
                    a.resize((t1, *a.shape[1:]))
                a[t0:t1] = np.stack(self._buffer[k])
                self._buffer[k].clear()
            self._written = t1
            if not self._episode_listed:
                self._ends.append(t1)
                self._seed.append(self._episode_seed)
                self._success.append(False)
                self._complete.append(False)
                self._episode_listed = True
            else:
                self._ends[-1] = t1
            self._write_meta()

    def end_episode(self, success: bool) -> int:
        """Close the open episode (complete) with its success flag; returns its index. An episode without
        frames is not stored (returns -1)."""
        self._check_open()
        if not self._episode_open:
            raise RuntimeError("end_episode: no episode open")
        self.flush()
        self._episode_open = False
        if not self._episode_listed:
            return -1
        self._success[-1] = bool(success)
        self._complete[-1] = True
        with _defer_sigint():
            self._write_meta()
        return len(self._ends) - 1

    def discard_episode(self) -> None:
        """Throw the open episode away (the GUI's "discard"): its flushed frames and meta entry are removed."""
        self._check_open()
        if not self._episode_open:
            raise RuntimeError("discard_episode: no episode open")
        for b in self._buffer.values():
            b.clear()
        with _defer_sigint():
            if self._episode_listed:
                for lst in (self._ends, self._seed, self._success, self._complete):
                    lst.pop()
                self._write_meta()
            self._truncate(self._episode_start)
        self._written = self._episode_start
        self._episode_open = False

    def abort_episode(self) -> int:
        """Write the open episode as it is, flagged incomplete (what an exception or Ctrl-C does); returns its
        index (-1 if it had no frames)."""
        self._check_open()
        if not self._episode_open:
            return -1
        self.flush()
        self._episode_open = False
        return len(self._ends) - 1 if self._episode_listed else -1

    def write_episode(self, frames: Mapping[str, Any], *, seed: int = -1, success: bool) -> int:
        """A whole episode at once: {key: [T_e, ...]} (e.g. collected by a worker process); returns its index."""
        given = {frame_key(k): np.asarray(v) for k, v in frames.items()}
        if "timestamp" not in given:
            raise ValueError("write_episode: frames need 'timestamp'")
        n = len(given["timestamp"])
        bad = {k: len(v) for k, v in given.items() if len(v) != n}
        if bad:
            raise ValueError(f"write_episode: arrays have different frame counts: timestamp {n}, {bad}")
        self.begin_episode(seed)
        try:
            for i in range(n):
                self.append({k: v[i] for k, v in given.items()})
        except ValueError:
            self.discard_episode()
            raise
        return self.end_episode(success)

    def close(self) -> None:
        """Flush; an episode still open is written flagged incomplete."""
        if self._closed:
            return
        if self._episode_open:
            self.abort_episode()
        self._closed = True

    def __enter__(self) -> DemoWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"DemoWriter for {self.path} is closed")

    def _check_compatible(self, have: DemoSpec) -> None:
        want = self.spec
        for name in ("n_fingers", "n_sensors", "n_servos", "n_vertices", "truth_vertices", "n_bodies",
                     "points_per_frame", "frame_rate_hz", "daq_rate_hz", "design_hash", "keys"):
            a, b = getattr(have, name), getattr(want, name)
            if a != b:
                raise DatasetError(f"{self.path}: cannot append: the store has {name}={a!r}, this recording "
                                   f"{b!r} (write to a new store)")
        if not np.allclose(have.mounts, want.mounts, atol=1e-9):
            raise DatasetError(f"{self.path}: cannot append: the store's finger mounts differ from this hand's")

    def _truncate(self, t: int) -> None:
        for k in self.spec.keys:
            a = self._group[store_path(k)]
            if a.shape[0] != t:
                a.resize((t, *a.shape[1:]))

    def _write_meta(self) -> None:
        """Growing: seed/success/complete first, episode_ends last; shrinking: the reverse. Either way a reader,
        who trusts the first len(episode_ends) entries, never sees an episode without its meta."""
        e = len(self._ends)
        vals = {"episode_seed": self._seed, "episode_success": self._success, "episode_complete": self._complete,
                "episode_ends": self._ends}
        order = list(vals)
        if self._group["meta/episode_ends"].shape[0] > e:  # shrinking (discard): episode_ends first
            order = order[::-1]
        for name in order:
            v = vals[name]
            a = self._group[f"meta/{name}"]
            if a.shape[0] != e:
                a.resize((e,))
            if e:
                a[:] = np.asarray(v, dtype=META_ARRAYS[name])
