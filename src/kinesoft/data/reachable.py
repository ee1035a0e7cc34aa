"""Tendon-reachable shapes of a finger (`kinesoft reachable`): a dense servo grid solved on the simulator.

The KineSoft paper's limitation: a demonstrator must know which shapes the tendons can reach. Offline, for the
shape estimator's own mesh and design, every finger shape the two servos produce on a G = n x n grid over the
servo limits is solved on `kinesoft.sim.FingerSim` (nominal material, no push), sweeping the grid in a
serpentine so each solve is warm-started from its neighbour. The result is stored beside the estimator as
safetensors + JSON (format "kinesoft-reachable" v2) and read, without the simulator, by
`kinesoft.control.reachability.ReachableSet`.

Storage: rest vertices [N, 3] f32 m, servo grid [G, J] f32 rad, converged [G] bool (u8), and the displacements
from rest, either as a basis (the default, `basis` K = 32): their first K principal directions, basis [K, 3N]
f32, and coefficients [G, K] f32 m (the shapes of a two-servo grid span few directions: on the hollow MOE finger
K = 32 reproduces them to 0.002 mm at worst, in 2 MB where the dense float16 grid takes 14 MB and errs by 0.015 mm);
or dense (basis 0), displacement [G, N, 3] in `dtype` (float16: ~1e-3 of the largest displacement). The JSON
states the storage error as `quantisation_error_m` (the largest vertex coordinate error). The pretrained MOE
estimator's grid ships as a package asset (`kinesoft/assets/reach/moe/`).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.control.reachability import JSON_NAME, REACH_FORMAT, REACH_VERSION, WEIGHTS_NAME
from kinesoft.io import write_atomic


@dataclass
class ReachableConfig:
    """Precompute the tendon-reachable shapes of a shape estimator's finger (a servo grid on the simulator)."""

    out: Path = Path("runs/reachable/moe")
    """Output folder (reachable.json + reachable.safetensors)."""
    estimator: str = "pretrained"
    """Shape estimator: "pretrained" (the shipped "moe" model) or a checkpoint directory."""
    grid: int = 21
    """Grid points per servo (G = grid^J shapes)."""
    fraction: float = 1.0
    """Span of the grid as a fraction of each servo's limit."""
    basis: int = 32
    """Store the displacements as this many principal components (float32; see the module doc); 0: dense."""
    dtype: str = "float16"
    """Dense storage (basis 0) dtype: float16 (half the size) or float32."""
    progress: bool = True


def serpentine(n: int) -> list[tuple[int, int]]:
    """Grid indices (i, j) of an n x n grid in boustrophedon order: consecutive entries are neighbours."""
    return [(i, j if i % 2 == 0 else n - 1 - j) for i in range(n) for j in range(n)]


def solve_grid(sim: Any, angles: np.ndarray, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Shapes of `sim` (a FingerSim) for every servo pair on the grid `angles` [n] rad (both servos alike).

    Returns (vertices [n*n, N, 3] m, converged [n*n] bool), row-major in (servo 0, servo 1). Warm-started
    along a serpentine; a solve that fails from its neighbour is retried from rest."""
    from tqdm import tqdm

    n = len(angles)
    out = np.zeros((n * n, sim.n_vertices, 3))
    conv = np.zeros(n * n, dtype=bool)
    x0 = None
    for i, j in tqdm(serpentine(n), desc="reachable grid", unit="solve", disable=not progress, leave=False):
        u = np.array([angles[i], angles[j]])
        st = sim.solve(servo_angles=u, x0=x0)
        if not st.converged:
            st = sim.solve(servo_angles=u)
        out[i * n + j] = st.vertices
        conv[i * n + j] = st.converged
        x0 = st.vertices
    return out, conv


def build_reachable(design: Any, rest_vertices: np.ndarray, *, grid: int = 21, fraction: float = 1.0,
                    element_size: float | None = None, progress: bool = False) -> dict[str, Any]:
    """Solve the grid for `design` (a FingerDesign) on the mesh at `element_size` m, which must be the mesh of
    `rest_vertices` [N, 3] m (the estimator's): ValueError otherwise. Returns a dict of numpy arrays
    (rest_vertices, vertices [G, N, 3] m, servo_grid [G, 2] rad, converged [G]) plus `axes` [n] rad."""
    from kinesoft.sim import FingerSim, SimConfig

    if grid < 2:
        raise ValueError(f"grid must be >= 2 points per servo, got {grid}")
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    if design.n_servos != 2:
        raise ValueError(f"the servo grid is built for 2 servos per finger, this design has {design.n_servos}")
    sim = FingerSim(design, config=SimConfig(element_size=element_size))
    rest = np.asarray(rest_vertices, dtype=np.float64)
    if sim.rest_vertices.shape != rest.shape or not np.allclose(sim.rest_vertices, rest, atol=1e-7):
        raise ValueError(f"the simulator's mesh ({sim.n_vertices} vertices at element_size={element_size}) is not "
                         f"the estimator's ({len(rest)} vertices); the grid must be solved on the estimator's mesh")
    axes = np.linspace(-fraction * design.servo_limit, fraction * design.servo_limit, grid)
    verts, conv = solve_grid(sim, axes, progress=progress)
    uu, vv = np.meshgrid(axes, axes, indexing="ij")
    return {"rest_vertices": sim.rest_vertices.copy(), "vertices": verts, "converged": conv, "axes": axes,
            "servo_grid": np.stack([uu.ravel(), vv.ravel()], axis=1)}


def save_reachable(path: str | Path, arrays: dict[str, Any], *, design_hash: str, estimator: dict[str, Any] | None,
                   basis: int = 32, dtype: str = "float16", extra: dict[str, Any] | None = None) -> Path:
    """Write reachable.safetensors + reachable.json into folder `path` (JSON last: its presence means complete).
    basis: K principal components of the displacements (capped at the grid size), 0: dense in `dtype`."""
    from safetensors.numpy import save

    if dtype not in ("float16", "float32"):
        raise ValueError(f"dtype must be float16 or float32, got {dtype!r}")
    if basis < 0:
        raise ValueError(f"basis must be >= 0 components (0: dense), got {basis}")
    path = Path(path)
    rest = np.asarray(arrays["rest_vertices"], dtype=np.float32)
    disp = np.asarray(arrays["vertices"], dtype=np.float64) - rest.astype(np.float64)
    tensors = {"rest_vertices": rest, "servo_grid": np.asarray(arrays["servo_grid"], dtype=np.float32),
               "converged": np.asarray(arrays["converged"], dtype=np.uint8)}
    if basis:
        flat = disp.reshape(len(disp), -1)
        u, s, vt = np.linalg.svd(flat, full_matrices=False)
        k = min(basis, len(s))
        tensors["basis"] = vt[:k].astype(np.float32)
        tensors["coefficients"] = (u[:, :k] * s[:k]).astype(np.float32)
        stored = (tensors["coefficients"].astype(np.float64) @ tensors["basis"].astype(np.float64)).reshape(disp.shape)
        storage = {"storage": "basis", "basis": int(k), "dtype": "float32"}
    else:
        tensors["displacement"] = disp.astype(dtype)
        stored = tensors["displacement"].astype(np.float64)
        storage = {"storage": "dense", "dtype": dtype}
    q_err = float(np.max(np.abs(stored - disp))) if disp.size else 0.0
    blob = save(tensors)
    write_atomic(path / WEIGHTS_NAME, blob)
    import hashlib

    meta = {"format": REACH_FORMAT, "format_version": REACH_VERSION, "design_hash": design_hash,
            "estimator": estimator, "grid_shape": [len(arrays["axes"])] * 2,
            "axes_rad": np.asarray(arrays["axes"]).tolist(), "n_vertices": int(rest.shape[0]),
            **storage, "quantisation_error_m": q_err, "unconverged": int((~arrays["converged"]).sum()),
            "max_displacement_m": float(np.linalg.norm(disp, axis=-1).max()) if disp.size else 0.0,
            "weights_sha256": hashlib.sha256(blob).hexdigest(),
            "units": {"rest_vertices": "m", "displacement": "m", "coefficients": "m", "basis": "1",
                      "servo_grid": "rad"}, **(extra or {})}
    write_atomic(path / JSON_NAME, json.dumps(meta, indent=1) + "\n")
    return path


def run_reachable(cfg: ReachableConfig) -> dict[str, Any]:
    """`kinesoft reachable`: build and save the grid for cfg.estimator; returns the JSON written."""
    from kinesoft.align.calibration import estimator_ref
    from kinesoft.control.track import single_thread
    from kinesoft.hand import FingerDesign
    from kinesoft.shape import load_estimator, load_pretrained

    est = load_pretrained("moe") if cfg.estimator == "pretrained" else load_estimator(cfg.estimator)
    if not est.design:
        raise ValueError(f"estimator {cfg.estimator!r} carries no finger design; cannot simulate its finger")
    design = FingerDesign.from_dict(est.design)
    if design.design_hash() != est.design_hash:
        raise ValueError(f"estimator {cfg.estimator!r}: its design dict hashes to {design.design_hash()[:12]}..., "
                         f"not its design_hash {est.design_hash[:12]}...")
    t0 = time.perf_counter()
    with single_thread():
        arrays = build_reachable(design, est.rest_vertices.cpu().numpy(), grid=cfg.grid, fraction=cfg.fraction,
                                 element_size=_element_size_of(est), progress=cfg.progress)
    wall = time.perf_counter() - t0
    save_reachable(cfg.out, arrays, design_hash=est.design_hash, estimator=estimator_ref(est, None if
                   cfg.estimator == "pretrained" else cfg.estimator), basis=cfg.basis, dtype=cfg.dtype,
                   extra={"build_wall_s": round(wall, 1), "fraction": cfg.fraction})
    return json.loads((Path(cfg.out) / JSON_NAME).read_text())


def _element_size_of(estimator: Any) -> float | None:
    """The mesh size an estimator was trained at (its training data's element_size; None: the default)."""
    summary = getattr(estimator, "training_summary", {}) or {}
    for key in ("element_size", "data_element_size"):
        if summary.get(key) is not None:
            return float(summary[key])
    return None
