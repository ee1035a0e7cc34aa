"""The simulated-dataset store: one zarr v3 group per dataset (format "kinesoft-sim", version 1).

Layout (see docs/CONTRACTS.md). Axis 0 is the trajectory r (R of them), axis 1 the step t (T per
trajectory). Every per-sample array is chunked one trajectory per chunk, so worker processes write
disjoint chunks and never the same file. The small per-trajectory arrays (material, `done`) are written
by the orchestrating process only.

A trajectory r is part of the dataset once `done[r]` is True; everything else is scratch that a resumed
run recomputes. Samples whose solve did not converge are kept with `converged = False` and dropped by
`load_samples`.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.io import json_hash, to_jsonable

FORMAT = "kinesoft-sim"
FORMAT_VERSION = 1

#: Units of every array in the store (also written to the store's `units` attribute).
UNITS: dict[str, str] = {
    "rest_vertices": "m",
    "tets": "-",
    "surface_faces": "-",
    "vertices": "m",
    "sensor_strain": "-",
    "tendon_tension": "N",
    "tendon_length": "m",
    "servo_angles": "rad",
    "push_center": "m",
    "push_force": "N",
    "push_radius": "m",
    "converged": "-",
    "youngs_modulus": "Pa",
    "poisson_ratio": "-",
    "density": "kg/m^3",
    "done": "-",
}

#: Per-sample arrays: name -> (trailing shape key, dtype). Shapes are [R, T, *trailing].
_SAMPLE_ARRAYS: dict[str, tuple[str, str]] = {
    "vertices": ("N3", "float32"),
    "sensor_strain": ("S", "float32"),
    "tendon_tension": ("C", "float32"),
    "tendon_length": ("C", "float32"),
    "servo_angles": ("2", "float32"),
    "push_center": ("3", "float32"),
    "push_force": ("3", "float32"),
    "push_radius": ("", "float32"),
    "converged": ("", "bool"),
}
#: Per-trajectory arrays, shape [R].
_TRAJ_ARRAYS: dict[str, str] = {
    "youngs_modulus": "float64",
    "poisson_ratio": "float64",
    "density": "float64",
    "done": "bool",
}
_REQUIRED_ATTRS = (
    "format", "format_version", "units", "design", "design_hash", "sim_config", "seed",
    "steps_per_trajectory", "n_trajectories", "dropped",
)
SAMPLE_ARRAYS = tuple(_SAMPLE_ARRAYS)
TRAJECTORY_ARRAYS = tuple(_TRAJ_ARRAYS)

# Per-trajectory arrays are tiny; chunk them in blocks so a large store does not become 10^5 files.
_TRAJ_CHUNK = 4096


class DatasetError(Exception):
    """A store is missing, corrupt, foreign (not kinesoft-sim) or of an unsupported version.

    The message names the path and the problem.
    """


def _trailing(key: str, n_vertices: int, n_sensors: int, n_tendons: int) -> tuple[int, ...]:
    return {
        "N3": (n_vertices, 3),
        "S": (n_sensors,),
        "C": (n_tendons,),
        "2": (2,),
        "3": (3,),
        "": (),
    }[key]


def _fill(dtype: str) -> Any:
    return False if dtype == "bool" else math.nan



def dict_hash(d: Mapping[str, Any]) -> str:
    """Stable short hash of a JSON-able mapping (sorted keys)."""
    return json_hash(d)


@dataclass
class SimDataset:
    """An opened, validated kinesoft-sim store.

    Arrays are reachable as `ds["vertices"]` (zarr arrays, lazily read); `ds.attrs` is a plain dict copy
    of the store attributes taken when it was opened.
    """

    path: Path
    group: Any  # zarr.Group
    attrs: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str):
        return self.group[name]

    @property
    def n_trajectories(self) -> int:
        """R."""
        return int(self.attrs["n_trajectories"])

    @property
    def steps_per_trajectory(self) -> int:
        """T."""
        return int(self.attrs["steps_per_trajectory"])

    @property
    def n_vertices(self) -> int:
        return int(self.group["rest_vertices"].shape[0])

    @property
    def design(self) -> dict[str, Any]:
        return dict(self.attrs["design"])

    def done(self) -> np.ndarray:
        """[R] bool: trajectories completely written."""
        return np.asarray(self.group["done"][:], dtype=bool)

    def mark_done(self, r: int, material: tuple[float, float, float]) -> None:
        """Write trajectory r's material (E Pa, nu, rho kg/m^3) and then set done[r] (orchestrator only)."""
        e, nu, rho = material
        self.group["youngs_modulus"][r] = e
        self.group["poisson_ratio"][r] = nu
        self.group["density"][r] = rho
        self.group["done"][r] = True

    def update_attrs(self, **kv: Any) -> None:
        kv = to_jsonable(kv)
        self.group.attrs.update(kv)
        self.attrs.update(kv)

    def count_dropped(self) -> int:
        """Unconverged samples among done trajectories."""
        done = np.nonzero(self.done())[0]
        if len(done) == 0:
            return 0
        conv = self.group["converged"].get_orthogonal_selection((done, slice(None)))
        return int((~np.asarray(conv, dtype=bool)).sum())


def create_sim_dataset(
    path: str | Path,
    *,
    design: Mapping[str, Any],
    design_hash: str,
    rest_vertices: np.ndarray,
    tets: np.ndarray,
    surface_faces: np.ndarray,
    n_trajectories: int,
    steps_per_trajectory: int,
    n_sensors: int,
    n_tendons: int,
    sim_config: Mapping[str, Any] | None = None,
    seed: int = 0,
    extra_attrs: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> SimDataset:
    """Create an empty kinesoft-sim store at `path` (a directory, conventionally `*.zarr`).

    rest_vertices: [N, 3] m (float64), tets: [M, 4], surface_faces: [K, 3] (int64 indices into the
    vertices). Per-sample arrays are allocated with shape [R, T, ...] (R = n_trajectories,
    T = steps_per_trajectory) filled with NaN / False, and `done` is all False.
    design: FingerDesign.to_dict(); design_hash: FingerDesign.design_hash(). sim_config: JSON-able dict
    of the simulator settings. extra_attrs: more JSON-able attributes (e.g. the generator settings).
    Raises FileExistsError if `path` exists and overwrite is False, ValueError on bad shapes.
    """
    import zarr

    path = Path(path)
    rest_vertices = np.asarray(rest_vertices, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    surface_faces = np.asarray(surface_faces, dtype=np.int64)
    if rest_vertices.ndim != 2 or rest_vertices.shape[1] != 3 or len(rest_vertices) == 0:
        raise ValueError(f"rest_vertices must be [N, 3], got {rest_vertices.shape}")
    if tets.ndim != 2 or tets.shape[1] != 4:
        raise ValueError(f"tets must be [M, 4], got {tets.shape}")
    if surface_faces.ndim != 2 or surface_faces.shape[1] != 3:
        raise ValueError(f"surface_faces must be [K, 3], got {surface_faces.shape}")
    for name, idx in (("tets", tets), ("surface_faces", surface_faces)):
        if idx.size and (idx.min() < 0 or idx.max() >= len(rest_vertices)):
            raise ValueError(f"{name} index out of range for {len(rest_vertices)} vertices")
    for name, v in (("n_trajectories", n_trajectories), ("steps_per_trajectory", steps_per_trajectory)):
        if int(v) < 1:
            raise ValueError(f"{name} must be >= 1, got {v}")
    if n_sensors < 1 or n_tendons < 1:
        raise ValueError(f"need at least one sensor and one tendon, got S={n_sensors}, C={n_tendons}")
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"{path} already exists (pass overwrite=True to replace it)")
        remove_store(path)

    r, t, n = int(n_trajectories), int(steps_per_trajectory), len(rest_vertices)
    g = zarr.open_group(str(path), mode="w")
    g.create_array("rest_vertices", data=rest_vertices)
    g.create_array("tets", data=tets)
    g.create_array("surface_faces", data=surface_faces)
    for name, (key, dtype) in _SAMPLE_ARRAYS.items():
        trailing = _trailing(key, n, n_sensors, n_tendons)
        g.create_array(name, shape=(r, t, *trailing), chunks=(1, t, *trailing), dtype=dtype,
                       fill_value=_fill(dtype))
    for name, dtype in _TRAJ_ARRAYS.items():
        g.create_array(name, shape=(r,), chunks=(min(r, _TRAJ_CHUNK),), dtype=dtype, fill_value=_fill(dtype))
    attrs = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "units": UNITS,
        "design": dict(design),
        "design_hash": str(design_hash),
        "sim_config": dict(sim_config or {}),
        "seed": int(seed),
        "steps_per_trajectory": t,
        "n_trajectories": r,
        "dropped": 0,
    }
    attrs.update(dict(extra_attrs or {}))
    attrs = to_jsonable(attrs)
    g.attrs.update(attrs)
    return SimDataset(path=path, group=g, attrs=dict(attrs))


def remove_store(path: Path) -> None:
    """Delete an existing store, refusing to delete something that is not one."""
    if path.is_dir():
        if not (path / "zarr.json").exists() and any(path.iterdir()):
            raise DatasetError(f"{path}: refusing to overwrite a non-empty directory that is not a zarr store")
        shutil.rmtree(path)
    else:
        raise DatasetError(f"{path}: exists and is not a directory; refusing to overwrite it")



def open_versioned_group(path: Path, mode: str, fmt: str, version: int, required_attrs: Sequence[str],
                         what: str, expected: str) -> tuple[Any, dict[str, Any]]:
    """Open a kinesoft zarr v3 store and check what every kinesoft store carries: it exists, its metadata
    reads, its `format` and `format_version` attributes are (fmt, version), and required_attrs are present.
    Returns (group, attrs). Raises DatasetError naming the path and the problem (`what` names the kind of
    store in "no <what> there"; `expected` what a zarr.json-less directory should have been)."""
    import zarr

    if mode not in ("r", "r+"):
        raise ValueError(f"mode must be 'r' or 'r+', got {mode!r}")
    if not path.exists():
        raise DatasetError(f"{path}: no {what} there (path does not exist)")
    if not path.is_dir() or not (path / "zarr.json").is_file():
        raise DatasetError(f"{path}: not a zarr v3 store (no zarr.json); expected {expected}")
    try:
        g = zarr.open_group(str(path), mode=mode, zarr_format=3)
        attrs = dict(g.attrs)
    except Exception as e:  # corrupt metadata: JSON errors, wrong node type, ...
        raise DatasetError(f"{path}: corrupt store metadata ({type(e).__name__}: {e})") from e
    got = attrs.get("format")
    if got != fmt:
        raise DatasetError(f"{path}: foreign store: attribute format={got!r}, expected {fmt!r}")
    ver = attrs.get("format_version")
    if ver != version:
        raise DatasetError(f"{path}: unsupported {fmt} format_version {ver!r}; this kinesoft reads version {version}")
    missing = [a for a in required_attrs if a not in attrs]
    if missing:
        raise DatasetError(f"{path}: corrupt store: missing attribute(s) {', '.join(missing)}")
    return g, attrs

def open_sim_dataset(path: str | Path, mode: str = "r") -> SimDataset:
    """Open and validate a kinesoft-sim store. mode: "r" (read-only) or "r+" (resume/append).

    Raises DatasetError naming the problem when the path is missing, is not a zarr group, carries a
    different format or format version, or lacks/has malformed arrays or attributes.
    """
    path = Path(path)
    g, attrs = open_versioned_group(path, mode, FORMAT, FORMAT_VERSION, _REQUIRED_ATTRS, "dataset",
                                    f"a {FORMAT} dataset directory")
    try:
        r, t = int(attrs["n_trajectories"]), int(attrs["steps_per_trajectory"])
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{path}: corrupt store: n_trajectories/steps_per_trajectory not integers") from e

    try:
        names = set(g.array_keys())
    except Exception as e:
        raise DatasetError(f"{path}: corrupt store: cannot list arrays ({type(e).__name__}: {e})") from e
    expected = ["rest_vertices", "tets", "surface_faces", *_SAMPLE_ARRAYS, *_TRAJ_ARRAYS]
    missing = [a for a in expected if a not in names]
    if missing:
        raise DatasetError(f"{path}: corrupt store: missing array(s) {', '.join(missing)}")
    try:
        arrays = {a: g[a] for a in expected}
    except Exception as e:
        raise DatasetError(f"{path}: corrupt array metadata ({type(e).__name__}: {e})") from e

    rv = arrays["rest_vertices"]
    if rv.ndim != 2 or rv.shape[1] != 3:
        raise DatasetError(f"{path}: array 'rest_vertices' has shape {rv.shape}, expected [N, 3]")
    n = rv.shape[0]
    s = arrays["sensor_strain"].shape[-1] if arrays["sensor_strain"].ndim == 3 else -1
    c = arrays["tendon_tension"].shape[-1] if arrays["tendon_tension"].ndim == 3 else -1
    for name, (key, dtype) in _SAMPLE_ARRAYS.items():
        want = (r, t, *_trailing(key, n, s, c))
        a = arrays[name]
        if tuple(a.shape) != want:
            raise DatasetError(f"{path}: array {name!r} has shape {tuple(a.shape)}, expected {want}")
        if str(a.dtype) != dtype:
            raise DatasetError(f"{path}: array {name!r} has dtype {a.dtype}, expected {dtype}")
    for name, dtype in _TRAJ_ARRAYS.items():
        a = arrays[name]
        if tuple(a.shape) != (r,):
            raise DatasetError(f"{path}: array {name!r} has shape {tuple(a.shape)}, expected ({r},)")
        if str(a.dtype) != dtype:
            raise DatasetError(f"{path}: array {name!r} has dtype {a.dtype}, expected {dtype}")
    for name, k in (("tets", 4), ("surface_faces", 3)):
        a = arrays[name]
        if a.ndim != 2 or a.shape[1] != k or not np.issubdtype(a.dtype, np.integer):
            raise DatasetError(f"{path}: array {name!r} has shape {a.shape} / dtype {a.dtype}, expected [*, {k}] int")
    if not isinstance(attrs["design"], dict):
        raise DatasetError(f"{path}: corrupt store: attribute 'design' is not a mapping")
    return SimDataset(path=path, group=g, attrs=attrs)


@dataclass
class SimSamples:
    """Converged samples of the done trajectories of a store, flattened over (trajectory, step).

    K samples; N vertices, S sensors, C tendons per finger. All arrays numpy.

    rest_vertices: [N, 3] f8 m; tets: [M, 4] i8; surface_faces: [F, 3] i8;
    vertices: [K, N, 3] f4 m (deformed, finger frame); sensor_strain: [K, S] f4 (-);
    tendon_tension: [K, C] f4 N; tendon_length: [K, C] f4 m; servo_angles: [K, 2] f4 rad (NaN: servos
    released, a kinesthetic sample; `kinesoft.shape.samples.is_released` tells them);
    push_center: [K, 3] f4 m (rest frame; 0 when no push); push_force: [K, 3] f4 N (0 when no push);
    push_radius: [K] f4 m (0 when no push); trajectory: [K] i8; step: [K] i8;
    youngs_modulus: [K] f8 Pa; poisson_ratio: [K] f8; density: [K] f8 kg/m^3;
    design: FingerDesign.to_dict(); design_hash: str; units: {array: unit}; attrs: all store attributes.
    """

    rest_vertices: np.ndarray
    tets: np.ndarray
    surface_faces: np.ndarray
    vertices: np.ndarray
    sensor_strain: np.ndarray
    tendon_tension: np.ndarray
    tendon_length: np.ndarray
    servo_angles: np.ndarray
    push_center: np.ndarray
    push_force: np.ndarray
    push_radius: np.ndarray
    trajectory: np.ndarray
    step: np.ndarray
    youngs_modulus: np.ndarray
    poisson_ratio: np.ndarray
    density: np.ndarray
    design: dict[str, Any]
    design_hash: str
    units: dict[str, str]
    attrs: dict[str, Any]

    def __len__(self) -> int:
        return int(self.vertices.shape[0])


def load_samples(path: str | Path | SimDataset, trajectories: Iterable[int] | None = None) -> SimSamples:
    """Load the converged samples of done trajectories into memory.

    trajectories: indices to load (None: all). Indices of trajectories not yet done are skipped, so the
    result only ever holds complete trajectories; an index outside [0, R) raises IndexError.
    Raises DatasetError if the store is invalid or a chunk cannot be decoded.
    """
    ds = path if isinstance(path, SimDataset) else open_sim_dataset(path)
    r = ds.n_trajectories
    done = ds.done()
    if trajectories is None:
        sel = np.nonzero(done)[0]
    else:
        req = np.unique(np.asarray(list(trajectories), dtype=np.int64))
        bad = req[(req < 0) | (req >= r)]
        if len(bad):
            raise IndexError(f"trajectory index {int(bad[0])} out of range for a store of {r} trajectories")
        sel = req[done[req]]
    t = ds.steps_per_trajectory
    try:
        def read(name: str) -> np.ndarray:
            a = ds[name]
            if len(sel) == 0:
                return np.zeros((0, *a.shape[1:]), dtype=a.dtype)
            return np.asarray(a.get_orthogonal_selection((sel,) + (slice(None),) * (a.ndim - 1)))

        conv = read("converged").astype(bool)  # [R', T]
        mask = conv.reshape(-1)
        per_sample = {}
        for name in _SAMPLE_ARRAYS:
            if name == "converged":
                continue
            a = read(name)
            per_sample[name] = a.reshape(len(sel) * t, *a.shape[2:])[mask]
        per_traj = {name: read(name) for name in ("youngs_modulus", "poisson_ratio", "density")}
        rest = np.asarray(ds["rest_vertices"][:])
        tets = np.asarray(ds["tets"][:])
        faces = np.asarray(ds["surface_faces"][:])
    except DatasetError:
        raise
    except Exception as e:
        raise DatasetError(f"{ds.path}: cannot read data ({type(e).__name__}: {e})") from e

    traj = np.repeat(sel.astype(np.int64), t)[mask]
    step = np.tile(np.arange(t, dtype=np.int64), len(sel))[mask]
    traj_pos = np.repeat(np.arange(len(sel)), t)[mask]
    return SimSamples(
        rest_vertices=rest,
        tets=tets,
        surface_faces=faces,
        trajectory=traj,
        step=step,
        youngs_modulus=per_traj["youngs_modulus"][traj_pos],
        poisson_ratio=per_traj["poisson_ratio"][traj_pos],
        density=per_traj["density"][traj_pos],
        design=ds.design,
        design_hash=str(ds.attrs["design_hash"]),
        units=dict(ds.attrs["units"]),
        attrs=dict(ds.attrs),
        **per_sample,
    )


def write_trajectory(ds: SimDataset | Any, r: int, arrays: Mapping[str, np.ndarray]) -> None:
    """Write one whole trajectory r: arrays maps every per-sample name to [T, ...] values.

    Each write covers exactly one chunk, so concurrent writers of different r never collide.
    Does not mark the trajectory done (the orchestrator does that after this returns).
    """
    g = ds.group if isinstance(ds, SimDataset) else ds
    missing = [k for k in _SAMPLE_ARRAYS if k not in arrays]
    if missing:
        raise ValueError(f"write_trajectory: missing {', '.join(missing)}")
    for name in _SAMPLE_ARRAYS:
        a = g[name]
        v = np.asarray(arrays[name], dtype=a.dtype)
        if v.shape != tuple(a.shape[1:]):
            raise ValueError(f"write_trajectory: {name} has shape {v.shape}, expected {tuple(a.shape[1:])}")
        a[r] = v
