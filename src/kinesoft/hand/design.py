"""Finger and hand designs: body geometry, tendon and sensor paths, actuation layout, mounting. No physics.

Finger frame: y along the finger (base at y = 0), body revolved about the y axis; azimuth a is the direction
(sin a, 0, cos a), so azimuth 0 is +z and azimuth 90 deg is +x. All lengths in m, angles in rad unless a
name ends in `_deg`.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from .material import Material
from .profile import FingerProfile, moe_hollow_tendons, moe_sensors, moe_tendons, moe_wall_sensors
from .tetmesh import MeshError, validate_mesh

FINGER_FORMAT = "kinesoft-finger"
HAND_FORMAT = "kinesoft-hand"
FORMAT_VERSION = 1

_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}

# The MOE finger variants `FingerDesign.moe(variant)` knows, and the one `FingerDesign.moe()` and
# `HandDesign.moe()` return: "hollow", the published finger (issue 10). The shipped assets (the pretrained
# estimator, its reachable set, the berry_pick policy) are keyed to the default design's hash and vertex count,
# so changing this line means rebuilding them (README, "The pretrained MOE estimator").
MOE_VARIANTS = ("solid", "hollow")
MOE_DEFAULT_VARIANT = "hollow"


def _readonly_array(a: Any, dtype: type) -> np.ndarray:
    arr = np.array(a, dtype=dtype)  # a private copy, so callers cannot mutate a design behind its back
    arr.setflags(write=False)
    return arr


def _as_polylines(value: Any, what: str) -> tuple[np.ndarray, ...]:
    """Normalise a sequence of polylines to a tuple of read-only [K, 3] float64 arrays (K >= 2)."""
    if isinstance(value, np.ndarray) and value.ndim == 2:
        raise ValueError(f"{what}: pass a sequence of [K, 3] polylines, got a single {value.shape} array")
    out = []
    for i, line in enumerate(value):
        arr = np.asarray(line, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 2:
            raise ValueError(
                f"{what}[{i}] must be a [K, 3] polyline with K >= 2 points, got shape {arr.shape}"
            )
        if not np.isfinite(arr).all():
            raise ValueError(f"{what}[{i}] has non-finite coordinates")
        out.append(_readonly_array(arr, np.float64))
    return tuple(out)


def _canonical(obj: Any) -> Any:
    """JSON-ready copy with floats rounded to 12 significant digits (and -0.0 -> 0.0), so a hash does not
    depend on last-ulp differences between platforms (e.g. libm sin/cos)."""
    if isinstance(obj, dict):
        return {k: _canonical(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_canonical(v) for v in obj]
    if isinstance(obj, float):
        return float(f"{obj:.12g}") + 0.0
    return obj


def _sha256_json(obj: Any) -> str:
    text = json.dumps(_canonical(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@dataclass(frozen=True, eq=False)
class UserMesh:
    """A user-supplied tetrahedral finger mesh, already validated (see `validate_mesh`).

    Attributes:
        vertices: [N, 3] float64, m, finger frame.
        tets: [M, 4] int64, positively oriented, every vertex used.
    """

    vertices: np.ndarray
    tets: np.ndarray

    def __post_init__(self) -> None:
        v, t, kept = validate_mesh(self.vertices, self.tets, name="user mesh")
        if len(kept) != len(np.asarray(self.vertices)):
            # Vertex indices (fixed_indices) refer to this array, so it must already be clean.
            raise MeshError("user mesh: has vertices no tet uses; build it with FingerDesign.from_mesh")
        object.__setattr__(self, "vertices", _readonly_array(v, np.float64))
        object.__setattr__(self, "tets", _readonly_array(t, np.int64))

    @property
    def n_vertices(self) -> int:
        """N."""
        return int(self.vertices.shape[0])


@dataclass(frozen=True, eq=False)
class FingerDesign:
    """One finger: body, tendon and sensor paths, default material, actuation layout, clamped region.

    `FingerDesign()` is the solid MOE finger (`FingerDesign.moe("solid")`); the published, hollow one (the
    MOE default) is `FingerDesign.moe()`. Paths are in the finger frame.

    Attributes:
        name: label; not part of `design_hash`.
        profile: body of revolution meshed with gmsh, or None when `user_mesh` is given.
        tendons: tuple of C polylines [K_c, 3] m, base end first. None: the MOE tendons.
        sensors: tuple of S polylines [P_s, 3] m (strain measured along each). None: MOE sensors for
            `profile`.
        material: default Material of the body.
        servo_pairs: servo j pulls tendon servo_pairs[j][0] by +pulley_radius * theta_j and releases tendon
            servo_pairs[j][1] by the same amount (antagonistic pair).
        pulley_radius: servo pulley radius, m.
        servo_limit: |theta_j| <= servo_limit, rad.
        fixed_y_max: vertices with y <= fixed_y_max + fixed_tolerance are clamped, m. None: the profile's
            flange height (the MOE flange, y <= 6 mm, is clamped in the hand's mount).
        fixed_tolerance: slack for the y test, m (vertices on the flange top plane must count as clamped).
        fixed_indices: [F] int64 clamped vertex indices into `user_mesh` (instead of fixed_y_max).
        user_mesh: a bring-your-own mesh (see `from_mesh`); `mesh_finger` then returns it instead of meshing.
    """

    name: str = "moe"
    profile: FingerProfile | None = FingerProfile()
    tendons: tuple[np.ndarray, ...] | None = None
    sensors: tuple[np.ndarray, ...] | None = None
    material: Material = Material()
    servo_pairs: tuple[tuple[int, int], ...] = ((0, 2), (1, 3))
    pulley_radius: float = 0.008
    servo_limit: float = 1.5
    fixed_y_max: float | None = None
    fixed_tolerance: float = 1e-6
    fixed_indices: np.ndarray | None = None
    user_mesh: UserMesh | None = None

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        if not isinstance(self.name, str):
            raise TypeError(f"FingerDesign.name must be a str, got {type(self.name).__name__}")
        if (self.profile is None) == (self.user_mesh is None):
            raise ValueError("FingerDesign needs exactly one of `profile` (gmsh body) or `user_mesh`")
        if not isinstance(self.material, Material):
            raise TypeError(f"FingerDesign.material must be a Material, got {type(self.material).__name__}")

        # Paths: defaults are derived from the profile; a user mesh has no defaults.
        # A hollow profile gets the hollow MOE layout (guides in the wall, sensors on its mid-surface).
        if self.tendons is None:
            if self.profile is None:
                raise ValueError("FingerDesign with a user mesh needs explicit tendons")
            put("tendons", moe_hollow_tendons(self.profile) if self.profile.is_hollow else moe_tendons())
        if self.sensors is None:
            if self.profile is None:
                raise ValueError("FingerDesign with a user mesh needs explicit sensors (may be empty)")
            put("sensors", moe_wall_sensors(self.profile) if self.profile.is_hollow else moe_sensors(self.profile))
        put("tendons", _as_polylines(self.tendons, "tendons"))
        put("sensors", _as_polylines(self.sensors, "sensors"))
        if not self.tendons:
            raise ValueError("FingerDesign needs at least one tendon")

        # Actuation.
        pairs = tuple(tuple(int(i) for i in p) for p in self.servo_pairs)
        used: set[int] = set()
        for j, p in enumerate(pairs):
            if len(p) != 2 or p[0] == p[1]:
                raise ValueError(f"servo_pairs[{j}] must be two different tendon indices, got {p}")
            for i in p:
                if not 0 <= i < self.n_tendons:
                    raise ValueError(
                        f"servo_pairs[{j}] = {p} names tendon {i}, but there are {self.n_tendons}"
                    )
                if i in used:
                    raise ValueError(f"tendon {i} is driven by more than one servo in servo_pairs={pairs}")
                used.add(i)
        put("servo_pairs", pairs)
        for name in ("pulley_radius", "servo_limit"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"FingerDesign.{name} must be finite and > 0, got {value!r}")
            put(name, value)

        # Clamped region: either a y threshold or explicit vertex indices into the user mesh.
        if self.fixed_indices is not None:
            if self.fixed_y_max is not None:
                raise ValueError("give either fixed_y_max or fixed_indices, not both")
            if self.user_mesh is None:
                raise ValueError("fixed_indices refer to a user mesh; a profile design uses fixed_y_max")
            idx = np.unique(np.asarray(self.fixed_indices).astype(np.int64))
            if idx.size == 0:
                raise ValueError("fixed_indices is empty: at least one vertex must be clamped")
            if idx[0] < 0 or idx[-1] >= self.user_mesh.n_vertices:
                raise ValueError(
                    f"fixed_indices must lie in [0, {self.user_mesh.n_vertices}), got {idx[0]}..{idx[-1]}"
                )
            put("fixed_indices", _readonly_array(idx, np.int64))
        else:
            if self.fixed_y_max is None:
                if self.profile is None:
                    raise ValueError("a user mesh needs a clamped region: fixed_y_max or fixed_indices")
                put("fixed_y_max", self.profile.flange_height)
            if not math.isfinite(float(self.fixed_y_max)):
                raise ValueError(f"fixed_y_max must be finite, got {self.fixed_y_max!r}")
            put("fixed_y_max", float(self.fixed_y_max))
        if not (math.isfinite(self.fixed_tolerance) and self.fixed_tolerance >= 0):
            raise ValueError(f"fixed_tolerance must be >= 0 m, got {self.fixed_tolerance!r}")

    # --- constructors -------------------------------------------------------------------------------
    @classmethod
    def moe(cls, variant: str | None = None) -> FingerDesign:
        """The published MOE finger (mm here, stored in m; y along the finger, base at y = 0).

        variant: "hollow" (the published shell, see `moe_hollow`), "solid" (below) or None for
        MOE_DEFAULT_VARIANT ("hollow"). The name of the design is "moe_hollow" or "moe" (the solid one, whose
        name and hash predate the hollow variant).

        Solid variant. Body (FingerProfile defaults): flange radius 29.46 over y = 0..6; body radius 16.3 at
        y = 6 tapering linearly to 8.75 at y = 114; hemispherical tip of radius 8.75 centred at y = 114, apex
        y = 122.75.
        Tendons: four straight paths from radius 12 at y = 0 to radius 5.75 at y = 95, 21 points 4.75 apart,
        at azimuths 0, 90, 180, 270 deg (tendon 0 = published cable1 along +z, 1 = cable3 along +x,
        2 = cable2 along -z, 3 = cable4 along -x); servo pairs (0, 2) and (1, 3) are antagonistic.
        Sensors: four straight paths at azimuths 45, 135, 225, 315 deg (between the tendons), a constant
        2.5 mm (normal to the surface) inside the tapering body from y = 10 to y = 90, 20 points each. That
        depth leaves >= 2 mm of silicone even on the faceted mesh surface; the closest tendon is ~5.6 mm away
        (at y = 90) and the flange top ~4.9 mm (at y = 10). Clamped region: the flange, y <= 6 (+1 um).
        Material: Dragon Skin 10 class (Material defaults). Pulley radius 8 mm, servo limit 1.5 rad.

        Known differences from the published CAD (Finger_with_Tip.stl), whose outer skin this matches exactly:
        the CAD finger is a hollow shell (~4.3 mm wall; cavity radius 12.04 -> 5 mm over y = 6..106.7, then a
        3 mm-radius bore ending at y = 114) open at the base through an 8 mm-radius bore, and its flange has
        four 4 mm mounting holes at radius 25.46 and flats 22 mm from the axis. We model a solid body so the
        tendons (which in the CAD run inside the cavity, hugging its wall) are embedded in silicone.
        """
        variant = MOE_DEFAULT_VARIANT if variant is None else variant
        if variant not in MOE_VARIANTS:
            raise ValueError(f"unknown MOE finger variant {variant!r}; use one of {MOE_VARIANTS}")
        if variant == "hollow":
            return cls(name="moe_hollow", profile=FingerProfile.moe_hollow())
        return cls()

    @classmethod
    def moe_hollow(cls) -> FingerDesign:
        """The published, hollow MOE finger (`moe("hollow")`); lengths in mm here, m in the design.

        Body: the solid variant's outer skin (flange r 29.46 over y = 0..6, cone r 16.3 -> 8.75 over y = 6..114,
        hemispherical tip, apex y = 122.75) minus the published cavity (FingerCavity defaults): an 8 mm-radius
        bore through the flange, a cone r 12.04 -> 5 over y = 6..106.7, a 3 mm-radius bore to y = 110.7 with a
        conical end at y = 114. Wall 4.25 mm (normal) over the cone. Mounting holes and flange flats are left
        out: the flange is clamped (y <= 6).
        Tendons (guides): the published paths (r 12 at y = 0 -> 5.75 at y = 95, azimuths 0/90/180/270, same
        order and servo pairs as the solid variant); the guides above the flange, which the published paths put
        0.07-0.43 mm inside the cavity, sit 0.2 mm inside the wall (normal to the cavity surface): radius 12.00
        at y = 9.5 tapering to 6.02 at y = 95, at most 0.62 mm outward of the published radius. They are
        embedded barycentrically (not mesh nodes), as the published SOFA scene maps its cable points, and the
        cable slides through them frictionlessly.
        Sensors: azimuths 45/135/225/315 on the wall's mid-surface, 2.12 mm from both wall surfaces, y = 10..90,
        radius 13.9 -> 8.3; 20 points each.
        """
        return cls.moe("hollow")

    @classmethod
    def from_mesh(
        cls,
        mesh: str | os.PathLike | tuple[np.ndarray, np.ndarray],
        tendons: Any,
        sensors: Any,
        fixed: float | np.ndarray | Sequence[int] | Sequence[bool],
        material: Material | None = None,
        *,
        unit: str | float = "m",
        name: str = "custom",
        servo_pairs: tuple[tuple[int, int], ...] = ((0, 2), (1, 3)),
        pulley_radius: float = 0.008,
        servo_limit: float = 1.5,
        fixed_tolerance: float = 1e-6,
    ) -> FingerDesign:
        """A bring-your-own finger from any tetrahedral mesh; `mesh_finger` then returns that mesh.

        Args:
            mesh: path to a meshio-readable file with linear "tetra" cells, or a (vertices [N, 3],
                tets [M, 4]) pair.
            tendons, sensors: polylines, each [K, 3]. Either a path to a JSON file holding one polyline
                (a list of [x, y, z], like the published cable1copy.json) or a list of polylines, a sequence
                of such paths, or a sequence of [K, 3] arrays (a [C, K, 3] array works too). sensors may be
                empty. Note that the order matters for servo_pairs: the published files sorted by name are
                cable1 (+z), cable2 (-z), cable3 (+x), cable4 (-x), so their antagonistic pairs are
                ((0, 1), (2, 3)), not the default.
            fixed: the clamped vertices: a float y threshold (vertices with y <= fixed are clamped), a [N]
                bool mask, or an integer index array, over the vertices as given in `mesh`.
            material: default Material (Material() if None).
            unit: length unit of ALL inputs (mesh, paths, the y threshold): "m", "cm", "mm" or metres per
                unit as a float. The published MOE files are in mm.
            name, servo_pairs, pulley_radius (m), servo_limit (rad), fixed_tolerance (m): see the class.

        Raises:
            ValueError (MeshError) naming the problem when the mesh is degenerate, the clamped set is empty,
            or a tendon / sensor point lies outside the mesh.
        """
        scale = _unit_scale(unit)
        raw_v, raw_t = _read_tet_mesh(mesh)
        v, t, kept = validate_mesh(
            np.asarray(raw_v, dtype=np.float64) * scale, raw_t, name=f"mesh {_label(mesh)}"
        )
        fixed_y_max, fixed_indices = _parse_fixed(fixed, scale, kept, n_input=len(raw_v))
        design = cls(
            name=name,
            profile=None,
            user_mesh=UserMesh(v, t),
            tendons=_read_polylines(tendons, scale, "tendons"),
            sensors=_read_polylines(sensors, scale, "sensors"),
            material=Material() if material is None else material,
            servo_pairs=servo_pairs,
            pulley_radius=pulley_radius,
            servo_limit=servo_limit,
            fixed_y_max=fixed_y_max,
            fixed_indices=fixed_indices,
            fixed_tolerance=fixed_tolerance,
        )
        # Build (and cache) the mesh now so that bad paths or an empty clamp fail here, not in the simulator.
        from .mesh import mesh_finger  # local import: mesh.py imports this module

        mesh_finger(design)
        return design

    # --- derived quantities -------------------------------------------------------------------------
    @property
    def n_tendons(self) -> int:
        """C, number of tendons."""
        return len(self.tendons)

    @property
    def n_sensors(self) -> int:
        """S, number of strain sensors."""
        return len(self.sensors)

    @property
    def n_servos(self) -> int:
        """Number of servos (= len(servo_pairs))."""
        return len(self.servo_pairs)

    def fixed_mask(self, vertices: np.ndarray) -> np.ndarray:
        """Which vertices are clamped to the mount, [N] bool. vertices: [N, 3] m, finger frame.

        With fixed_indices the vertices must be the user mesh's own (same N).
        """
        v = np.asarray(vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"fixed_mask: vertices must have shape [N, 3], got {v.shape}")
        if self.fixed_indices is not None:
            if len(v) != self.user_mesh.n_vertices:
                raise ValueError(
                    f"fixed_mask: this design clamps vertex indices of its "
                    f"{self.user_mesh.n_vertices}-vertex user mesh, got {len(v)} vertices"
                )
            mask = np.zeros(len(v), dtype=bool)
            mask[self.fixed_indices] = True
            return mask
        return v[:, 1] <= self.fixed_y_max + self.fixed_tolerance

    # --- serialisation ------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable description (lengths m, angles rad); `from_dict` inverts it exactly."""
        if self.fixed_indices is not None:
            fixed: dict[str, Any] = {"indices": self.fixed_indices.tolist()}
        else:
            fixed = {"y_max": self.fixed_y_max, "tolerance": self.fixed_tolerance}
        user_mesh = None
        if self.user_mesh is not None:
            user_mesh = {"vertices": self.user_mesh.vertices.tolist(), "tets": self.user_mesh.tets.tolist()}
        return {
            "format": FINGER_FORMAT,
            "version": FORMAT_VERSION,
            "name": self.name,
            "profile": None if self.profile is None else self.profile.to_dict(),
            "user_mesh": user_mesh,
            "tendons": [p.tolist() for p in self.tendons],
            "sensors": [p.tolist() for p in self.sensors],
            "material": self.material.to_dict(),
            "servo_pairs": [list(p) for p in self.servo_pairs],
            "pulley_radius": self.pulley_radius,
            "servo_limit": self.servo_limit,
            "fixed": fixed,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FingerDesign:
        """Inverse of `to_dict`. Raises ValueError on a wrong format or version."""
        _check_format(d, FINGER_FORMAT)
        fixed = d["fixed"]
        um = d.get("user_mesh")
        return cls(
            name=d.get("name", "custom"),
            profile=None if d["profile"] is None else FingerProfile.from_dict(d["profile"]),
            user_mesh=None if um is None else UserMesh(np.asarray(um["vertices"]), np.asarray(um["tets"])),
            tendons=tuple(np.asarray(p) for p in d["tendons"]),
            sensors=tuple(np.asarray(p) for p in d["sensors"]),
            material=Material.from_dict(d["material"]),
            servo_pairs=tuple(tuple(p) for p in d["servo_pairs"]),
            pulley_radius=d["pulley_radius"],
            servo_limit=d["servo_limit"],
            fixed_y_max=fixed.get("y_max"),
            fixed_tolerance=fixed.get("tolerance", 1e-6),
            fixed_indices=None if "indices" not in fixed else np.asarray(fixed["indices"], dtype=np.int64),
        )

    @cached_property
    def _hash(self) -> str:
        d = self.to_dict()
        del d["name"]  # a label: renaming a design must not invalidate datasets built from it
        return _sha256_json(d)

    def design_hash(self) -> str:
        """sha256 hex digest of the canonical JSON of `to_dict()` (minus the name; a user mesh's arrays are
        included). Stable across runs and platforms; changes whenever geometry, paths, material, actuation or
        the clamp change."""
        return self._hash

    @cached_property
    def geometry_hash(self) -> str:
        """Like `design_hash` but only over what the mesh depends on (body, paths, clamp), not material or
        actuation; the mesh cache key."""
        d = self.to_dict()
        return _sha256_json({k: d[k] for k in ("profile", "user_mesh", "tendons", "sensors", "fixed")})

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FingerDesign):
            return NotImplemented
        return self.name == other.name and self.design_hash() == other.design_hash()

    def __hash__(self) -> int:
        return hash(self.design_hash())


# --- from_mesh input readers --------------------------------------------------------------------------
def _label(x: Any) -> str:
    return repr(str(x)) if isinstance(x, str | os.PathLike) else "(arrays)"


def _unit_scale(unit: str | float) -> float:
    if isinstance(unit, str):
        if unit not in _UNITS:
            raise ValueError(
                f"unknown unit {unit!r}; use one of {sorted(_UNITS)} or metres per unit as a float"
            )
        return _UNITS[unit]
    scale = float(unit)
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"unit scale must be a finite number > 0 (metres per unit), got {unit!r}")
    return scale


def _read_tet_mesh(mesh: Any) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [N, 3], tets [M, 4]) from a meshio-readable path or a (vertices, tets) pair."""
    if isinstance(mesh, str | os.PathLike):
        import meshio  # imported lazily: only bring-your-own meshes need it

        path = Path(mesh)
        if not path.is_file():
            raise FileNotFoundError(f"mesh file not found: {path}")
        m = meshio.read(path)
        blocks = [c.data for c in m.cells if c.type == "tetra"]
        if not blocks:
            kinds = sorted({c.type for c in m.cells})
            raise MeshError(
                f"mesh {str(path)!r} has no linear 'tetra' cells (found: {kinds}); need a tet mesh"
            )
        return np.asarray(m.points)[:, :3], np.concatenate(blocks, axis=0)
    if isinstance(mesh, tuple | list) and len(mesh) == 2:
        return np.asarray(mesh[0]), np.asarray(mesh[1])
    raise TypeError(f"mesh must be a file path or a (vertices, tets) pair, got {type(mesh).__name__}")


def _polylines_from_json(data: Any, source: str) -> list[np.ndarray]:
    # One polyline is a list of [x, y, z]; anything deeper is a list of polylines.
    try:
        arr = np.asarray(data, dtype=np.float64)
    except ValueError:  # ragged: polylines of different lengths
        return [np.asarray(p, dtype=np.float64) for p in data]
    if arr.ndim == 2:
        return [arr]
    if arr.ndim == 3:
        return list(arr)
    raise ValueError(
        f"{source}: expected a polyline [[x, y, z], ...] or a list of them, got shape {arr.shape}"
    )


def _read_polylines(spec: Any, scale: float, what: str) -> tuple[np.ndarray, ...]:
    def load(path: str | os.PathLike) -> list[np.ndarray]:
        with open(path, encoding="utf-8") as f:
            return _polylines_from_json(json.load(f), f"{what} file {str(path)!r}")

    if isinstance(spec, str | os.PathLike):
        lines = load(spec)
    elif isinstance(spec, Sequence) and spec and all(isinstance(s, str | os.PathLike) for s in spec):
        lines = [p for path in spec for p in load(path)]  # one file per polyline (or per list of them)
    elif isinstance(spec, Sequence | np.ndarray) and len(spec) == 0:
        lines = []
    else:
        lines = _polylines_from_json(spec, what)  # arrays / nested lists, same rules as a JSON file
    return _as_polylines([np.asarray(p, dtype=np.float64) * scale for p in lines], what)


def _parse_fixed(
    fixed: Any, scale: float, kept: np.ndarray, n_input: int
) -> tuple[float | None, np.ndarray | None]:
    """(fixed_y_max m, None) for a threshold, or (None, indices into the cleaned mesh) for a mask or
    indices."""
    if isinstance(fixed, numbers.Real) and not isinstance(fixed, bool | np.bool_):
        return float(fixed) * scale, None
    arr = np.asarray(fixed)
    if arr.dtype == bool:
        if arr.shape != (n_input,):
            raise ValueError(
                f"fixed mask must have one entry per mesh vertex ({n_input}), got shape {arr.shape}"
            )
        return None, np.flatnonzero(arr[kept])
    if arr.ndim == 1 and np.issubdtype(arr.dtype, np.integer):
        if arr.size and (arr.min() < 0 or arr.max() >= n_input):
            raise ValueError(f"fixed indices must lie in [0, {n_input}), got {arr.min()}..{arr.max()}")
        # Renumber into the cleaned mesh; clamped vertices no tet uses were dropped with the others.
        pos = np.searchsorted(kept, arr)
        hit = (pos < len(kept)) & (kept[np.minimum(pos, len(kept) - 1)] == arr)
        return None, pos[hit]
    raise TypeError(f"fixed must be a y threshold, a bool mask or an index array, got {type(fixed).__name__}")


def _check_format(d: dict[str, Any], expected: str) -> None:
    if not isinstance(d, dict):
        raise TypeError(f"expected a dict from to_dict(), got {type(d).__name__}")
    if d.get("format") != expected:
        raise ValueError(f"not a {expected} description: format is {d.get('format')!r}")
    if d.get("version") != FORMAT_VERSION:
        raise ValueError(
            f"{expected} version {d.get('version')!r} is not supported (expected {FORMAT_VERSION})"
        )


# --- hand layout ------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class MountPose:
    """Rigid placement of a finger: p_hand = rotation @ p_finger + translation.

    Attributes:
        rotation: [3, 3] proper rotation (orthonormal, det +1); columns are the finger's x, y, z axes in the
            hand frame.
        translation: [3] m, position of the finger-frame origin (centre of the finger base) in the hand frame.
    """

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64)
        if r.shape != (3, 3) or not np.isfinite(r).all():
            raise ValueError(f"MountPose.rotation must be a finite [3, 3] matrix, got shape {r.shape}")
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-9) or np.linalg.det(r) < 0:
            raise ValueError(
                f"MountPose.rotation must be a proper rotation (R^T R = I, det +1), got {r.tolist()}"
            )
        if t.shape != (3,) or not np.isfinite(t).all():
            raise ValueError(f"MountPose.translation must be a finite [3] vector in m, got shape {t.shape}")
        object.__setattr__(self, "rotation", _readonly_array(r, np.float64))
        object.__setattr__(self, "translation", _readonly_array(t, np.float64))

    @classmethod
    def facing_axis(cls, angle: float, radius: float, height: float = 0.0) -> MountPose:
        """A finger standing on the circle of `radius` (m) at polar `angle` (rad, from hand +x towards +y),
        base at z = `height` (m), pointing along hand +z, its +z side (tendon 0, MOE) facing the hand axis.

        Finger axes in the hand frame: y -> +z, z -> -(cos a, sin a, 0) (inward), x = y cross z.
        """
        c, s = math.cos(angle), math.sin(angle)
        x_axis, y_axis, z_axis = (s, -c, 0.0), (0.0, 0.0, 1.0), (-c, -s, 0.0)
        rotation = np.array([x_axis, y_axis, z_axis]).T  # columns = finger axes
        return cls(rotation=rotation, translation=np.array([radius * c, radius * s, height]))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Finger-frame points [P, 3] m -> hand-frame points [P, 3] m."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    def matrix(self) -> np.ndarray:
        """Homogeneous transform [4, 4] (finger frame -> hand frame), translation in m."""
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.rotation, self.translation
        return m

    def to_dict(self) -> dict[str, list]:
        """{"rotation": 3x3 nested list, "translation": [3] m}."""
        return {"rotation": self.rotation.tolist(), "translation": self.translation.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, list]) -> MountPose:
        """Inverse of `to_dict`."""
        return cls(rotation=np.asarray(d["rotation"]), translation=np.asarray(d["translation"]))


@dataclass(frozen=True, eq=False)
class HandDesign:
    """Several fingers placed on a palm.

    Hand frame (our choice): origin at the palm centre on the mounting plane; +z is the approach direction,
    along which the fingers extend (finger +y maps to hand +z); finger bases lie in the z = 0 plane. With
    `MountPose.facing_axis` each finger's +z side (MOE tendon 0 / servo 0 positive) faces the hand axis, so
    positive servo-0 angles close the hand.

    Attributes:
        fingers: tuple of F FingerDesign.
        mounts: tuple of F MountPose, finger frame -> hand frame.

    Other layouts are one line, e.g. two fingers facing one (a parallel-jaw-like grasp, 30 mm apart):
        HandDesign.at_angles(FingerDesign.moe(), angles=(math.pi - 0.3, math.pi + 0.3, 0.0), radius=0.05)
    """

    fingers: tuple[FingerDesign, ...]
    mounts: tuple[MountPose, ...]

    def __post_init__(self) -> None:
        fingers, mounts = tuple(self.fingers), tuple(self.mounts)
        if not fingers:
            raise ValueError("HandDesign needs at least one finger")
        if len(fingers) != len(mounts):
            raise ValueError(f"HandDesign has {len(fingers)} fingers but {len(mounts)} mounts")
        for i, (f, m) in enumerate(zip(fingers, mounts, strict=True)):
            if not isinstance(f, FingerDesign) or not isinstance(m, MountPose):
                raise TypeError(
                    f"HandDesign finger {i}: expected (FingerDesign, MountPose), got "
                    f"({type(f).__name__}, {type(m).__name__})"
                )
        object.__setattr__(self, "fingers", fingers)
        object.__setattr__(self, "mounts", mounts)

    @property
    def n_fingers(self) -> int:
        """F."""
        return len(self.fingers)

    @classmethod
    def at_angles(
        cls, finger: FingerDesign | Sequence[FingerDesign], angles: Sequence[float], radius: float
    ) -> HandDesign:
        """Fingers on a circle of `radius` (m) at polar `angles` (rad), each facing the hand axis (see
        `MountPose.facing_axis`). `finger` is one design for all or one per angle."""
        angles = tuple(float(a) for a in angles)
        fingers = (finger,) * len(angles) if isinstance(finger, FingerDesign) else tuple(finger)
        return cls(fingers=fingers, mounts=tuple(MountPose.facing_axis(a, radius) for a in angles))

    @classmethod
    def ring(cls, finger: FingerDesign, n: int, radius: float, phase: float = 0.0) -> HandDesign:
        """n identical fingers evenly spaced on a circle of `radius` (m); finger k at phase + 2 pi k / n
        rad."""
        if n < 1:
            raise ValueError(f"a ring needs n >= 1 fingers, got {n}")
        return cls.at_angles(finger, [phase + 2.0 * math.pi * k / n for k in range(n)], radius)

    @classmethod
    def moe(cls, variant: str | None = None) -> HandDesign:
        """The MOE hand: three MOE fingers (`FingerDesign.moe(variant)`) on a 50 mm radius circle, finger k at
        -60 + 120 k degrees."""
        return cls.ring(FingerDesign.moe(variant), n=3, radius=0.050, phase=math.radians(-60.0))

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable description; `from_dict` inverts it."""
        return {
            "format": HAND_FORMAT,
            "version": FORMAT_VERSION,
            "fingers": [f.to_dict() for f in self.fingers],
            "mounts": [m.to_dict() for m in self.mounts],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HandDesign:
        """Inverse of `to_dict`. Raises ValueError on a wrong format or version."""
        _check_format(d, HAND_FORMAT)
        return cls(
            fingers=tuple(FingerDesign.from_dict(f) for f in d["fingers"]),
            mounts=tuple(MountPose.from_dict(m) for m in d["mounts"]),
        )

    def design_hash(self) -> str:
        """sha256 hex digest over the fingers' design hashes and the mount poses."""
        return _sha256_json(
            {"fingers": [f.design_hash() for f in self.fingers], "mounts": [m.to_dict() for m in self.mounts]}
        )
