"""Shape-estimation metrics. Inputs in m; the *_mm summaries report mm.

* Per-vertex error (needs correspondence): |pred_i - true_i|, summarised as mean and p95 over all vertices of
  all frames (pooled).
* Tip error: distance between predicted and true tip, the tip being the mean of the `k` rest vertices with the
  largest rest y (k = 1: the apex vertex).
* UCD (paper eq. chamfer_distance, one-way Chamfer from observed points to the predicted surface): for every
  observed point the distance to its nearest predicted point. The paper sums squared distances; we report the
  mean distance in mm (comparable across point counts, same unit as the other errors), or with squared=True
  the mean squared distance. The predicted "surface" is either the predicted surface vertices or, densified,
  those plus `level**2` points per surface triangle at the centroids of its level-subdivision (barycentric,
  so they move with the predicted mesh). Densifying removes the vertex-spacing floor that a
  vertices-only target puts under the UCD of observations that lie between vertices.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def vertex_errors(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """pred, true: [..., N, 3] m -> per-vertex Euclidean error [..., N] m."""
    pred, true = np.asarray(pred, np.float64), np.asarray(true, np.float64)
    if pred.shape != true.shape:
        raise ValueError(f"shape mismatch: pred {pred.shape} vs true {true.shape}")
    return np.linalg.norm(pred - true, axis=-1)


def error_summary_mm(err: np.ndarray) -> dict[str, float]:
    """Pooled mean / p95 / max of per-vertex errors [..., N] m, in mm."""
    e = np.asarray(err, np.float64).reshape(-1) * 1e3
    if e.size == 0:
        return {"mean_mm": float("nan"), "p95_mm": float("nan"), "max_mm": float("nan")}
    return {"mean_mm": float(e.mean()), "p95_mm": float(np.percentile(e, 95)), "max_mm": float(e.max())}


def tip_indices(rest_vertices: np.ndarray, k: int = 1) -> np.ndarray:
    """Indices [k] of the rest vertices with the largest y (y runs base -> tip in the finger frame)."""
    y = np.asarray(rest_vertices)[:, 1]
    return np.argsort(-y, kind="stable")[:k]


def tip_error(pred: np.ndarray, true: np.ndarray, rest_vertices: np.ndarray, k: int = 1) -> np.ndarray:
    """pred, true: [..., N, 3] m -> tip position error [...] m (tip = mean of the k highest rest vertices)."""
    idx = tip_indices(rest_vertices, k)
    p = np.asarray(pred, np.float64)[..., idx, :].mean(axis=-2)
    t = np.asarray(true, np.float64)[..., idx, :].mean(axis=-2)
    return np.linalg.norm(p - t, axis=-1)


def surface_vertex_index(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Sorted indices of vertices used by the surface faces [K, 3] (all N when there are no faces)."""
    faces = np.asarray(faces)
    return np.unique(faces.reshape(-1)) if faces.size else np.arange(n_vertices)


def subdivision_barycentric(level: int) -> np.ndarray:
    """[level^2, 3] barycentric centroids of the sub-triangles of a triangle split `level` times per edge."""
    if level < 1:
        return np.zeros((0, 3))
    pts = []
    for i in range(level):
        for j in range(level - i):
            pts.append(((i + 1 / 3) / level, (j + 1 / 3) / level))  # upward sub-triangle
            if i + j < level - 1:
                pts.append(((i + 2 / 3) / level, (j + 2 / 3) / level))  # downward one
    ab = np.asarray(pts)
    return np.concatenate([ab, 1.0 - ab.sum(axis=1, keepdims=True)], axis=1)


def surface_points(vertices: np.ndarray, faces: np.ndarray, level: int = 0) -> np.ndarray:
    """Points of the surface of meshes with vertices [..., N, 3] m and faces [K, 3].

    level 0: the surface vertices [..., N_s, 3]; level L >= 1: those plus K * L^2 in-triangle points
    [..., N_s + K L^2, 3]. The sampling is fixed (no randomness), identical for every frame.
    """
    v = np.asarray(vertices)
    faces = np.asarray(faces)
    sv = v[..., surface_vertex_index(faces, v.shape[-2]), :]
    if level < 1 or faces.size == 0:
        return sv
    bary = subdivision_barycentric(level)  # [L^2, 3]
    tri = v[..., faces, :]  # [..., K, 3, 3]
    inner = np.einsum("lc,...kcd->...kld", bary, tri).reshape(*v.shape[:-2], -1, 3)
    return np.concatenate([sv, inner], axis=-2)


def one_way_chamfer(obs: np.ndarray, pred: np.ndarray, squared: bool = False) -> np.ndarray:
    """UCD per frame: obs [B, P, 3] m (or [P, 3]), pred [B, Q, 3] m -> [B] mean over obs of min distance (m,
    or m^2 with squared=True). One cKDTree per predicted frame."""
    obs, pred = np.asarray(obs, np.float64), np.asarray(pred, np.float64)
    single = obs.ndim == 2
    if single:
        obs, pred = obs[None], pred[None]
    if obs.shape[0] != pred.shape[0]:
        raise ValueError(f"frame count mismatch: obs {obs.shape} vs pred {pred.shape}")
    out = np.empty(obs.shape[0])
    for b in range(obs.shape[0]):
        d, _ = cKDTree(pred[b]).query(obs[b], k=1)
        out[b] = np.mean(d**2) if squared else np.mean(d)
    return out[0:1] if single else out


def ucd_mm(
    true_vertices: np.ndarray,
    pred: np.ndarray,
    faces: np.ndarray,
    pred_is_mesh: bool = True,
    obs_level: int = 0,
    pred_level: int = 0,
) -> np.ndarray:
    """UCD per frame [B] in mm. Observed = the true surface [B, N, 3] m (its vertices, densified at obs_level);
    predicted = the predicted mesh's surface (densified at pred_level) when pred_is_mesh, else the predicted
    point cloud [B, P, 3] m as is."""
    obs = surface_points(true_vertices, faces, obs_level)
    target = surface_points(pred, faces, pred_level) if pred_is_mesh else np.asarray(pred)
    return one_way_chamfer(obs, target) * 1e3
