"""Training/evaluation samples for shape models, and how to get them from a path or from memory.

The shape package reads only the fields below from `kinesoft.data.load_samples` (see docs/CONTRACTS.md), so any
object with these attributes works (the real `SimSamples`, or `ShapeSamples` built in memory for tests):

    rest_vertices [N, 3] m, surface_faces [K, 3] int, vertices [R, N, 3] m, sensor_strain [R, S] -,
    trajectory [R] int, push_force [R, 3] N, design (dict), design_hash (str, optional).

R samples of one finger design; N vertices, S sensors per finger.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from kinesoft.io import json_hash


class SamplesLike(Protocol):
    rest_vertices: np.ndarray
    surface_faces: np.ndarray
    vertices: np.ndarray
    sensor_strain: np.ndarray
    trajectory: np.ndarray
    push_force: np.ndarray
    design: dict[str, Any]


@dataclass
class ShapeSamples:
    """In-memory samples with the fields of `kinesoft.data.SimSamples` that the shape package uses.

    rest_vertices: [N, 3] m; surface_faces: [K, 3] int64 (outward); vertices: [R, N, 3] m (deformed, finger
    frame); sensor_strain: [R, S] -; trajectory: [R] int64; push_force: [R, 3] N (0 when no push);
    tendon_tension: [R, C] N; youngs_modulus: [R] Pa; servo_angles: [R, J] rad (NaN: servos released, a
    kinesthetic sample) or None; design: FingerDesign.to_dict()-like mapping (for the
    constant-curvature baseline it must hold "sensors": S polylines [P_s, 3] m); design_hash: str.
    """

    rest_vertices: np.ndarray
    surface_faces: np.ndarray
    vertices: np.ndarray
    sensor_strain: np.ndarray
    trajectory: np.ndarray
    push_force: np.ndarray
    tendon_tension: np.ndarray | None = None
    youngs_modulus: np.ndarray | None = None
    servo_angles: np.ndarray | None = None
    design: dict[str, Any] = field(default_factory=dict)
    design_hash: str = ""

    def __len__(self) -> int:
        return int(self.vertices.shape[0])


def as_samples(data: str | Path | SamplesLike) -> SamplesLike:
    """A samples object from a dataset path (via `kinesoft.data.load_samples`) or pass an object through."""
    if isinstance(data, (str, Path)):
        from kinesoft.data import load_samples  # lazy: the store is optional for in-memory use

        return load_samples(data)
    missing = [k for k in ("rest_vertices", "vertices", "sensor_strain", "trajectory") if not hasattr(data, k)]
    if missing:
        raise TypeError(f"samples object {type(data).__name__} lacks fields {missing}")
    return data


def subset(s: SamplesLike, mask_or_index: np.ndarray) -> ShapeSamples:
    """Samples selected by a boolean mask [R] or an index array (mesh and design are shared)."""
    sel = np.asarray(mask_or_index)

    def take(name: str) -> np.ndarray | None:
        a = getattr(s, name, None)
        return None if a is None else np.asarray(a)[sel]

    n = len(np.asarray(s.trajectory))
    push = getattr(s, "push_force", None)
    return ShapeSamples(
        rest_vertices=np.asarray(s.rest_vertices),
        surface_faces=np.asarray(getattr(s, "surface_faces", np.zeros((0, 3), np.int64))),
        vertices=take("vertices"),
        sensor_strain=take("sensor_strain"),
        trajectory=take("trajectory"),
        push_force=(np.zeros((n, 3), np.float32) if push is None else np.asarray(push))[sel],
        tendon_tension=take("tendon_tension"),
        youngs_modulus=take("youngs_modulus"),
        servo_angles=take("servo_angles"),
        design=dict(getattr(s, "design", {}) or {}),
        design_hash=design_hash_of(s),
    )


def split_by_trajectory(
    s: SamplesLike, fraction: float, seed: int, min_holdout: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Boolean masks (keep [R], holdout [R]) holding out about `fraction` of the trajectories.

    Whole trajectories go to one side, so consecutive, near-identical steps never straddle the split.
    """
    traj = np.asarray(s.trajectory)
    ids = np.unique(traj)
    if len(ids) < 2:
        raise ValueError(f"need at least 2 trajectories to split by trajectory, got {len(ids)}")
    n_hold = min(len(ids) - 1, max(min_holdout, int(round(fraction * len(ids)))))
    rng = np.random.default_rng(seed)
    hold_ids = rng.permutation(ids)[:n_hold]
    hold = np.isin(traj, hold_ids)
    return ~hold, hold


def samples_fingerprint(s: SamplesLike) -> str:
    """Content hash of a samples object (trajectory ids + strains): tells "the same dataset" apart."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(s.trajectory, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(s.sensor_strain, dtype=np.float32).tobytes())
    return h.hexdigest()[:16]


def canonical_hash(d: Any) -> str:
    """Stable short hash of a JSON-able object (sorted keys), same recipe as `kinesoft.data.dict_hash`."""
    return json_hash(d)



def design_hash_of(obj: Any) -> str:
    """Finger-design hash of a samples object, a FingerDesign, a design dict or a hash string.

    Order of preference: an explicit `design_hash` (datasets store FingerDesign.design_hash()), the design
    object's own `design_hash()`, `FingerDesign.from_dict(d).design_hash()`, and only when kinesoft.hand is
    unavailable a canonical hash of the dict (so in-memory test data still gets a stable identity).
    """
    if isinstance(obj, str):
        return obj
    h = getattr(obj, "design_hash", None)
    if isinstance(h, str) and h:
        return h
    if callable(h):
        return str(h())
    d = obj if isinstance(obj, dict) else getattr(obj, "design", None)
    if not d:
        return ""
    try:
        from kinesoft.hand import FingerDesign
    except ImportError:
        return canonical_hash(d)
    try:
        return str(FingerDesign.from_dict(d).design_hash())
    except (KeyError, TypeError, ValueError):
        # Hand-made dicts (synthetic data) are not FingerDesigns; their identity is their content.
        return canonical_hash(d)


def sensor_polylines(design: Any) -> list[np.ndarray]:
    """Sensor centre lines of a design: S arrays [P_s, 3] m in the finger frame.

    Accepts a FingerDesign (has `.sensors`) or its dict form (key "sensors"); raises ValueError otherwise.
    """
    sensors = getattr(design, "sensors", None)
    if sensors is None and isinstance(design, dict):
        sensors = design.get("sensors")
    if sensors is None:
        raise ValueError("design has no sensor polylines ('sensors'); the constant-curvature model needs them")
    out = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in sensors]
    if any(len(p) < 2 for p in out):
        raise ValueError("every sensor polyline needs at least 2 points")
    return out


def is_released(s: SamplesLike) -> np.ndarray:
    """[R] bool: a kinesthetic sample (servos released, tendons slack: servo_angles NaN)."""
    a = getattr(s, "servo_angles", None)
    if a is None:
        return np.zeros(len(np.asarray(s.trajectory)), dtype=bool)
    a = np.asarray(a, dtype=np.float64)
    return np.isnan(a.reshape(len(a), -1)).any(axis=1)


def servos_held(s: SamplesLike) -> np.ndarray:
    """[R] float32 servo mode of each sample, the `held` input of mode-input models: 1.0 while the servos hold
    (tendon-only and tendon-held push samples), 0.0 when released (kinesthetic samples).

    The sim store records the servo state as `servo_angles` (NaN: released; see `is_released`); samples
    without that field (older stores, synthetic data) were all generated with the servos holding.
    """
    return (~is_released(s)).astype(np.float32)


def is_pushed(s: SamplesLike, tol: float = 1e-9) -> np.ndarray:
    """[R] bool: a push (external force) acts on the sample."""
    f = getattr(s, "push_force", None)
    if f is None:
        return np.zeros(len(np.asarray(s.trajectory)), dtype=bool)
    return np.linalg.norm(np.asarray(f, dtype=np.float64).reshape(len(f), 3), axis=1) > tol
