"""Per-vertex weights for the shape-conditioned controller (paper, "Limitations": all vertices weigh equally,
which implicitly favours the fingertip; a task may need other regions).

All return [N] or [F, N] arrays >= 0; the controller normalises them to a weighted mean per finger.
"""

from __future__ import annotations

import numpy as np

from kinesoft.control.directions import ActuationDirections

WEIGHTINGS = ("uniform", "sensitivity", "tip")


def tip_weights(rest_vertices: np.ndarray, power: float = 2.0) -> np.ndarray:
    """[N] weights (y / y_max)^power from rest vertices [N, 3] m (finger frame, y along the finger): 0 at the
    base, 1 at the tip."""
    v = np.asarray(rest_vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"rest_vertices must be [N, 3] m, got shape {v.shape}")
    y = np.clip(v[:, 1], 0.0, None)
    if y.max() <= 0:
        raise ValueError("rest_vertices have no extent along the finger axis y")
    return (y / y.max()) ** power


def region_weights(rest_vertices: np.ndarray, y_range: tuple[float, float], inside: float = 1.0,
                   outside: float = 0.1) -> np.ndarray:
    """[N] weights `inside` for rest vertices with y in y_range m (a contact region), `outside` elsewhere."""
    v = np.asarray(rest_vertices, dtype=np.float64)
    lo, hi = y_range
    if not lo < hi:
        raise ValueError(f"y_range must be (low, high) m with low < high, got {y_range}")
    return np.where((v[:, 1] >= lo) & (v[:, 1] <= hi), inside, outside)


def sensitivity_weights(directions: ActuationDirections) -> np.ndarray:
    """[F, N] weights |dv_n/du| (Frobenius norm of each vertex's bending-plane Jacobian, m/rad). The weighted-mean
    error then approximates the least-squares (Jacobian-transpose) condition sum_n G_n^T e_n = 0: vertices the
    servos cannot move do not pull the fit."""
    if directions.vertex_jacobian is None:
        raise ValueError("sensitivity weights need the vertex Jacobian (fit with store_vertex_jacobian=True)")
    vj = directions.vertex_jacobian
    return np.sqrt(np.sum(vj.reshape(vj.shape[0], vj.shape[1], -1) ** 2, axis=-1))


def vertex_weights(kind: str, directions: ActuationDirections, rest_vertices: np.ndarray) -> np.ndarray | None:
    """Weights by name: "uniform" -> None (the paper's equal weighting), "sensitivity", "tip"."""
    if kind == "uniform":
        return None
    if kind == "sensitivity":
        return sensitivity_weights(directions)
    if kind == "tip":
        return tip_weights(rest_vertices)
    raise ValueError(f"unknown weighting {kind!r}; choose from {WEIGHTINGS}")
