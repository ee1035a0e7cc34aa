"""Workspace feedback: how far an estimated finger shape is from the shapes the tendons can reach.

    reach = ReachableSet.pretrained("moe")                # the grid shipped for the pretrained MOE estimator
    r = reach.assess(vertices)                            # vertices [F, N, 3] m (finger frames, estimator output)
    r.distance [F] m, r.level [F] (0 green, 1 amber, 2 red, -1 unknown), r.servo [F, J] rad

The reachable set is a dense servo grid of simulated shapes precomputed offline (`kinesoft reachable`, module
`kinesoft.data.reachable`); this module only reads its arrays, so it runs on a real hand without the simulator.
Distance = mean vertex distance (m) to the nearest grid shape, refined by bilinear interpolation between the
neighbouring grid shapes (the grid steps 0.15 rad; interpolation takes the residual of an off-grid tendon shape
from ~0.5 mm down to a few hundredths of a mm on the solid MOE finger, see tests/test_reachability.py).

Thresholds (ReachThresholds, defaults with reasons), on the estimated distance. Green below 1 mm: about the
calibrated estimator's own error, so such a shape is indistinguishable from a reachable one. Red from 2 mm: the
distance is a floor under any tendon replay of that shape, and 2 mm is already ~2/3 of the shape controller's
whole tracking error (KineSoft paper: 3.29 mm; `kinesoft bench control`), so a policy taught this shape asks for
one the hand cannot produce. Amber between. The estimate is close to the truth where it matters: on the virtual
solid MOE hand (uncalibrated, firm fingertip pushes, mid-gesture frames) the estimated distance averaged 1.79 mm where
the true floor (the control bench's search on the hidden simulator) averaged 2.05 mm. At 2 mm / 4 mm the warning
never fired in 60 frames of that teaching; at 1 mm / 2 mm it does (see kinesoft.view.teach).
"""

from __future__ import annotations

import importlib.resources
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REACH_FORMAT = "kinesoft-reachable"
REACH_VERSION = 2  # v2 may store the displacements as a principal-component basis; v1 files (dense) still load
READ_VERSIONS = (1, 2)
JSON_NAME = "reachable.json"
WEIGHTS_NAME = "reachable.safetensors"
LEVELS = ("green", "amber", "red")
#: Display colours per level (RGB 0-255); index -1 (unknown: a faulty finger) is grey.
LEVEL_RGB = {0: (46, 170, 80), 1: (240, 170, 30), 2: (215, 50, 40), -1: (150, 150, 150)}


class ReachableError(ValueError):
    """A reachable-set file is missing, corrupt, or belongs to another finger design/mesh."""


@dataclass(frozen=True)
class ReachThresholds:
    """Distance thresholds of the feedback colours, m (see the module docstring for the reasons)."""

    green_m: float = 1.0e-3
    red_m: float = 2.0e-3

    def __post_init__(self) -> None:
        if not (0 < self.green_m < self.red_m):
            raise ValueError(f"need 0 < green_m < red_m, got green_m={self.green_m!r}, red_m={self.red_m!r}")

    def level(self, distance: np.ndarray) -> np.ndarray:
        """[F] int: 0 green, 1 amber, 2 red, -1 for NaN distances."""
        d = np.asarray(distance, dtype=np.float64)
        lv = np.where(d < self.green_m, 0, np.where(d < self.red_m, 1, 2))
        return np.where(np.isfinite(d), lv, -1).astype(np.int64)


@dataclass
class ReachResult:
    """Per finger: distance [F] m to the reachable set, level [F] (0/1/2, -1 unknown), servo [F, J] rad of the
    nearest (interpolated) grid shape."""

    distance: np.ndarray
    level: np.ndarray
    servo: np.ndarray

    @property
    def worst(self) -> int:
        return int(self.level.max()) if len(self.level) else -1

    def labels(self) -> list[str]:
        return [LEVELS[int(v)] if v >= 0 else "unknown" for v in self.level]


class ReachableSet:
    """A finger's tendon-reachable shapes on an n x n servo grid (arrays only).

    rest_vertices [N, 3] m; vertices [G, N, 3] m (G = n * n, row-major over (servo 0, servo 1)); servo_grid
    [G, 2] rad; design_hash of the finger design (the estimator's); thresholds for the levels.
    """

    def __init__(self, rest_vertices: np.ndarray, vertices: np.ndarray, servo_grid: np.ndarray, *,
                 design_hash: str = "", thresholds: ReachThresholds = ReachThresholds(), meta: dict | None = None):
        self.rest_vertices = np.asarray(rest_vertices, dtype=np.float32)
        self.vertices = np.asarray(vertices, dtype=np.float32)
        self.servo_grid = np.asarray(servo_grid, dtype=np.float64)
        g = len(self.vertices)
        n = int(round(np.sqrt(g)))
        if self.vertices.ndim != 3 or self.vertices.shape[1:] != self.rest_vertices.shape or n * n != g:
            raise ReachableError(f"reachable set needs vertices [n*n, N, 3] matching rest [N, 3]; got "
                                 f"{self.vertices.shape} and {self.rest_vertices.shape}")
        if self.servo_grid.shape != (g, 2):
            raise ReachableError(f"servo_grid must be [G, 2] = ({g}, 2) rad, got {self.servo_grid.shape}")
        self.n = n
        self.design_hash = design_hash
        self.thresholds = thresholds
        self.meta = dict(meta or {})
        # ~100 vertices pick the candidates; exact distances only for a few (the mean over 100 spread vertices
        # ranks the grid shapes like the mean over all 1601 does, to within the grid's own spacing).
        self._sub = np.arange(0, self.rest_vertices.shape[0], max(1, self.rest_vertices.shape[0] // 100))
        self._grid_sub = self.vertices[:, self._sub]  # [G, n_sub, 3]

    @property
    def n_vertices(self) -> int:
        return int(self.rest_vertices.shape[0])

    # -- loading ----------------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path, thresholds: ReachThresholds = ReachThresholds()) -> ReachableSet:
        """Read a folder written by `kinesoft reachable` (reachable.json + reachable.safetensors)."""
        from safetensors.numpy import load

        path = Path(path)
        jp, wp = path / JSON_NAME, path / WEIGHTS_NAME
        if not jp.is_file() or not wp.is_file():
            raise ReachableError(f"{path}: no reachable set there (need {JSON_NAME} and {WEIGHTS_NAME}; build one "
                                 f"with `kinesoft reachable --out {path}`)")
        from kinesoft.io import read_versioned_json

        meta = read_versioned_json(jp.read_text(), REACH_FORMAT, READ_VERSIONS, ReachableError, f"{jp}")
        try:
            t = load(wp.read_bytes())
            rest = t["rest_vertices"].astype(np.float32)
            if "basis" in t:  # displacement [G, N*3] = coefficients [G, K] @ basis [K, N*3]
                disp = (t["coefficients"].astype(np.float32) @ t["basis"].astype(np.float32)).reshape(-1, *rest.shape)
            else:
                disp = t["displacement"].astype(np.float32)
            verts = rest[None] + disp
            grid = t["servo_grid"]
        except Exception as e:
            raise ReachableError(f"{wp}: corrupt reachable set ({type(e).__name__}: {e})") from e
        return cls(rest, verts, grid, design_hash=str(meta.get("design_hash", "")), thresholds=thresholds, meta=meta)

    @classmethod
    def pretrained(cls, name: str = "moe", thresholds: ReachThresholds = ReachThresholds()) -> ReachableSet:
        """The set shipped for the pretrained estimator `name` (kinesoft/assets/reach/<name>/)."""
        return cls.load(pretrained_reach_dir(name), thresholds)

    def check_estimator(self, estimator) -> None:
        """ReachableError unless this set was solved for `estimator`'s design and mesh."""
        h = getattr(estimator, "design_hash", None)
        if h and self.design_hash and h != self.design_hash:
            raise ReachableError(f"reachable set is for finger design {self.design_hash[:12]}..., the estimator's is "
                                 f"{h[:12]}...; build one for it with `kinesoft reachable --estimator ...`")
        n = getattr(estimator, "n_vertices", None)
        if n is not None and int(n) != self.n_vertices:
            raise ReachableError(f"reachable set has {self.n_vertices} vertices per shape, the estimator "
                                 f"{int(n)}: a different mesh")

    # -- queries ----------------------------------------------------------------------------------------------
    @staticmethod
    def _mean_dist(shapes: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Mean vertex distance of each shape [K, N', 3] to v [N', 3] -> [K]. (einsum: ~3x faster than
        np.linalg.norm over a length-3 axis, and this runs every frame.)"""
        d = shapes - v[None]
        return np.sqrt(np.einsum("knd,knd->kn", d, d)).mean(axis=-1)

    def _refine(self, v: np.ndarray, g: int) -> tuple[float, np.ndarray]:
        """Bilinear interpolation between the grid shapes around node g: the best point of a 9 x 9 lattice over
        the 2 x 2 grid cells of the 3 x 3 nodes around it (a quarter cell apart). Interpolated shapes are linear
        in those 9 node shapes, so all 81 come from one [81, 9] weight matrix. Returns (distance m, servo [2])."""
        n = self.n
        i0, j0 = divmod(g, n)
        a, b = min(max(i0 - 1, 0), n - 3), min(max(j0 - 1, 0), n - 3)  # the 3 x 3 block inside the grid
        idx = ((a + np.arange(3))[:, None] * n + (b + np.arange(3))[None, :]).ravel()
        shapes = (_LATTICE @ self.vertices[idx].reshape(9, -1)).reshape(len(_LATTICE), -1, 3)
        d = self._mean_dist(shapes, v)
        k = int(np.argmin(d))
        return float(d[k]), _LATTICE[k] @ self.servo_grid[idx]

    def distance(self, vertices: np.ndarray, refine: bool = True, candidates: int = 4) -> tuple[np.ndarray, np.ndarray]:
        """Distance of shapes to the set: vertices [N, 3] or [F, N, 3] m -> (distance [F] m, servo [F, 2] rad).
        A finger with any NaN vertex (a faulty reading) gets NaN."""
        v = np.asarray(vertices, dtype=np.float32)
        if v.ndim == 2:
            v = v[None]
        if v.ndim != 3 or v.shape[1:] != self.rest_vertices.shape:
            raise ValueError(f"vertices must be [F, N, 3] with N = {self.n_vertices}, got shape {v.shape}")
        dist = np.full(len(v), np.nan)
        servo = np.full((len(v), 2), np.nan)
        for f, vf in enumerate(v):
            if not np.isfinite(vf).all():
                continue
            rough = self._mean_dist(self._grid_sub, vf[self._sub])
            cand = np.argsort(rough)[:candidates]
            exact = self._mean_dist(self.vertices[cand], vf)
            g = int(cand[np.argmin(exact)])
            if refine:
                dist[f], servo[f] = self._refine(vf, g)
                dist[f] = min(dist[f], float(exact.min()))
            else:
                dist[f], servo[f] = float(exact.min()), self.servo_grid[g]
        return dist, servo

    def assess(self, vertices: np.ndarray, refine: bool = True) -> ReachResult:
        """Distances, levels and nearest servo angles of shapes [F, N, 3] m."""
        d, s = self.distance(vertices, refine=refine)
        return ReachResult(distance=d, level=self.thresholds.level(d), servo=s)


def _lattice(steps: int = 9) -> np.ndarray:
    """[steps^2, 9] bilinear weights of a steps x steps lattice over a 3 x 3 block of grid nodes (2 x 2 cells)."""
    s = np.linspace(0.0, 2.0, steps)
    cell = np.minimum(np.floor(s), 1).astype(int)
    w1 = np.zeros((steps, 3))
    w1[np.arange(steps), cell] = 1.0 - (s - cell)
    w1[np.arange(steps), cell + 1] += s - cell
    return np.einsum("ia,jb->ijab", w1, w1).reshape(steps * steps, 9).astype(np.float32)


_LATTICE = _lattice()


def pretrained_reach_dir(name: str = "moe") -> Path:
    """kinesoft/assets/reach/<name>/ (may not exist)."""
    return Path(str(importlib.resources.files("kinesoft") / "assets" / "reach" / name))


def describe(result: ReachResult) -> str:
    """One line for a terminal or the view: per finger distance (mm) and level."""
    parts = []
    for f, (d, lab) in enumerate(zip(result.distance, result.labels(), strict=True)):
        parts.append(f"finger {f}: {'--' if not np.isfinite(d) else f'{1e3 * d:.1f} mm'} {lab}")
    return "; ".join(parts)


def read_meta(path: str | Path) -> dict:
    """The JSON of a reachable-set folder (no arrays)."""
    return json.loads((Path(path) / JSON_NAME).read_text())
