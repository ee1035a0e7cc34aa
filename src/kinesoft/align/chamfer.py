"""One-way Chamfer distance (UCD) from observed points to predicted finger surfaces, in the hand frame.

Two evaluators:

* `ucd_per_frame`: exact distance from every observed point to the predicted surface (triangles when the
  estimator's output is a mesh, its points otherwise); for reporting.
* `CandidateChamfer`: the CMA-ES inner loop. For each observed point it keeps the K surface primitives
  (triangles or points) nearest to it under a reference prediction (the search distribution's mean, refreshed
  every few generations) and scores every candidate by the distance to the nearest of those K. That is an upper
  bound of the exact one-way distance and equals it whenever the candidate's nearest primitive is among the K,
  which holds once the search has narrowed; it makes a generation's cost independent of the mesh size.

Placement: p_hand = R_mount @ R_y(phi) @ p_finger + t_mount (phi about each finger's own y axis).
"""

from __future__ import annotations

from collections.abc import Sequence

import numba
import numpy as np
from scipy.spatial import cKDTree

from kinesoft.hand import MountPose, distance_to_triangles


def rotation_y(phi: np.ndarray) -> np.ndarray:
    """Rotations about y: phi [...] rad -> [..., 3, 3]."""
    phi = np.asarray(phi, dtype=np.float64)
    c, s = np.cos(phi), np.sin(phi)
    z, o = np.zeros_like(phi), np.ones_like(phi)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def mount_transforms(mounts: Sequence[MountPose], phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Calibrated finger placements: mounts (F nominal MountPose), phi [..., F] rad -> (rotation [..., F, 3, 3],
    translation [F, 3] m)."""
    rot = np.stack([np.asarray(m.rotation) for m in mounts])  # [F, 3, 3]
    trans = np.stack([np.asarray(m.translation) for m in mounts])
    return rot @ rotation_y(phi), trans


def place_fingers(vertices: np.ndarray, mounts: Sequence[MountPose], phi: np.ndarray) -> np.ndarray:
    """Finger-frame vertices [..., F, N, 3] m -> hand frame [..., F, N, 3] m with mounts turned by phi [F] rad
    (or [..., F] broadcasting against the leading axes)."""
    rot, trans = mount_transforms(mounts, phi)
    v = np.asarray(vertices)
    return np.einsum("...fij,...fnj->...fni", rot.astype(v.dtype), v) + trans[:, None, :].astype(v.dtype)


def surface_primitives(n_fingers: int, n_points: int, faces: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Primitives of the predicted hand surface over the flattened [F * N] point axis.

    faces [K, 3] (one finger's surface triangles) -> triangles [F * K, 3] global indices; None (point-cloud
    output) -> degenerate triangles (i, i, i) for every point. Returns (triangles [Q, 3] int64, used [U] sorted
    global indices of the points they touch)."""
    if faces is None or len(faces) == 0:
        tri = np.repeat(np.arange(n_fingers * n_points)[:, None], 3, axis=1)
    else:
        f = np.asarray(faces, dtype=np.int64)
        tri = np.concatenate([f + k * n_points for k in range(n_fingers)])
    return tri, np.unique(tri)


def point_distances(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Exact distance [P] m from points [P, 3] m to the surface: vertices [V, 3] m, triangles [Q, 3] (degenerate
    (i, i, i) rows mean points)."""
    tri = np.asarray(triangles)
    if np.all(tri[:, 0] == tri[:, 1]):  # a point cloud
        d, _ = cKDTree(np.asarray(vertices, np.float64)[tri[:, 0]]).query(np.asarray(points, np.float64), k=1)
        return d
    return distance_to_triangles(points, vertices, tri)


def approx_distances(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray, k: int = 4) -> np.ndarray:
    """Distance [P] m from points [P, 3] to the nearest of the k triangles (rows of triangles [Q, 3] into vertices
    [V, 3]) whose centroids are nearest: an upper bound of the exact distance, equal to it almost always."""
    from kinesoft.hand.tetmesh import point_triangle_distance

    v = np.asarray(vertices, dtype=np.float64)
    tri = np.asarray(triangles)
    k = min(k, len(tri))
    _, idx = cKDTree(v[tri].mean(axis=1)).query(np.asarray(points, np.float64), k=k)
    idx = np.asarray(idx).reshape(len(points), k)
    corners = v[tri[idx.ravel()]]  # [P k, 3, 3]
    d = point_triangle_distance(np.repeat(np.asarray(points, np.float64), k, axis=0), corners[:, 0], corners[:, 1],
                                corners[:, 2])
    return d.reshape(len(points), k).min(axis=1)


def ucd_per_frame(points: Sequence[np.ndarray], vertices: np.ndarray, triangles: np.ndarray,
                  max_points: int | None = None, seed: int = 0) -> np.ndarray:
    """UCD per frame [T] m: mean over frame t's observed points [P_t, 3] m of the exact distance to the predicted
    surface, vertices [T, V, 3] m (hand frame, fingers flattened), triangles [Q, 3]. max_points: score a random
    subset of at most this many points per frame (the mean's sampling error is ~std / sqrt(max_points))."""
    rng = np.random.default_rng(seed)
    out = np.full(len(points), np.nan)
    for t, (p, v) in enumerate(zip(points, vertices, strict=True)):
        if len(p) == 0:
            continue
        if max_points is not None and len(p) > max_points:
            p = p[rng.choice(len(p), max_points, replace=False)]
        out[t] = point_distances(p, v, triangles).mean()
    return out


@numba.njit(cache=True)
def _seg_sq_dist(px, py, pz, ax, ay, az, bx, by, bz):  # pragma: no cover - compiled
    ex, ey, ez = bx - ax, by - ay, bz - az
    ee = ex * ex + ey * ey + ez * ez
    t = 0.0 if ee <= 0.0 else min(max(((px - ax) * ex + (py - ay) * ey + (pz - az) * ez) / ee, 0.0), 1.0)
    qx, qy, qz = ax + t * ex - px, ay + t * ey - py, az + t * ez - pz
    return qx * qx + qy * qy + qz * qz


@numba.njit(cache=True, error_model="numpy")
def _tri_sq_dist(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz):  # pragma: no cover - compiled
    # Squared distance from p to triangle abc (Ericson, Real-Time Collision Detection 5.1.5), scalar form.
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return apx * apx + apy * apy + apz * apz
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return bpx * bpx + bpy * bpy + bpz * bpz
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0 and d1 - d3 > 0.0:
        v = d1 / (d1 - d3)
        qx, qy, qz = ax + v * abx - px, ay + v * aby - py, az + v * abz - pz
        return qx * qx + qy * qy + qz * qz
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return cpx * cpx + cpy * cpy + cpz * cpz
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0 and d2 - d6 > 0.0:
        w = d2 / (d2 - d6)
        qx, qy, qz = ax + w * acx - px, ay + w * acy - py, az + w * acz - pz
        return qx * qx + qy * qy + qz * qz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0 and (d4 - d3) + (d5 - d6) > 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        qx, qy, qz = bx + w * (cx - bx) - px, by + w * (cy - by) - py, bz + w * (cz - bz) - pz
        return qx * qx + qy * qy + qz * qz
    denom = va + vb + vc
    if denom <= 0.0:
        # Degenerate (zero-area) triangle: the nearest point lies on one of its edges.
        return min(_seg_sq_dist(px, py, pz, ax, ay, az, bx, by, bz), _seg_sq_dist(px, py, pz, bx, by, bz, cx, cy, cz),
                   _seg_sq_dist(px, py, pz, ax, ay, az, cx, cy, cz))
    v = vb / denom
    w = vc / denom
    qx, qy, qz = ax + abx * v + acx * w - px, ay + aby * v + acy * w - py, az + abz * v + acz * w - pz
    return qx * qx + qy * qy + qz * qz


@numba.njit(cache=True)
def _candidate_loss(v, index, rot, trans, owner, obs, obs_finger, frame_pts, frame_n, cand, squared,
                    out):  # pragma: no cover - compiled
    # v [L, T, M, 3] finger-frame points (float32 or float64); index [U] row of v holding scored point u;
    # rot [L, F, 3, 3], trans [F, 3]: placement per candidate; owner [U] finger of each scored point; obs [T, P, 3];
    # obs_finger [T, P] finger each observed point is assigned to; frame_pts [T, C] the scored points frame t's
    # candidates use (frame_n [T] of them); cand [T, P, K, 3] indices into frame_pts[t];
    # out [L, F] sum of (squared) distances of the points assigned to each finger.
    n_l, n_t = v.shape[0], v.shape[1]
    n_p, n_k = cand.shape[1], cand.shape[2]
    h = np.empty((frame_pts.shape[1], 3))
    out[:] = 0.0
    for l in range(n_l):
        for t in range(n_t):
            # Place each point the frame's candidates use once per (candidate, frame): P K 3 uses >> points.
            for j in range(frame_n[t]):
                g = frame_pts[t, j]
                f = owner[g]
                row = index[g]
                x, y, z = np.float64(v[l, t, row, 0]), np.float64(v[l, t, row, 1]), np.float64(v[l, t, row, 2])
                for r in range(3):
                    h[j, r] = rot[l, f, r, 0] * x + rot[l, f, r, 1] * y + rot[l, f, r, 2] * z + trans[f, r]
            for p in range(n_p):
                px, py, pz = obs[t, p, 0], obs[t, p, 1], obs[t, p, 2]
                best = np.inf
                for k in range(n_k):
                    a, b, c = cand[t, p, k, 0], cand[t, p, k, 1], cand[t, p, k, 2]
                    d2 = _tri_sq_dist(px, py, pz, h[a, 0], h[a, 1], h[a, 2], h[b, 0], h[b, 1], h[b, 2],
                                      h[c, 0], h[c, 1], h[c, 2])
                    if d2 < best:
                        best = d2
                out[l, obs_finger[t, p]] += best if squared else np.sqrt(best)


class CandidateChamfer:
    """Fast Chamfer scoring of many predictions of the same T frames (see the module doc).

    obs: [T, P, 3] m observed points (hand frame, P per frame). triangles: [Q, 3] primitives over the U scored
    points (degenerate (i, i, i) rows: points). owner: [U] finger index of each point. k: candidates per
    observed point.

    At each refresh every observed point is assigned to the finger whose reference surface is nearest, and its
    candidates are drawn from that finger only. The loss then splits into one term per finger that depends on
    that finger's parameters alone (a finger's predicted shape depends only on its own strains and mount), which
    lets the calibration run one small search per finger.
    """

    def __init__(self, obs: np.ndarray, triangles: np.ndarray, owner: np.ndarray, k: int = 8):
        self.obs = np.ascontiguousarray(obs, dtype=np.float64)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.owner = np.ascontiguousarray(owner, dtype=np.int64)
        self.n_fingers = int(self.owner.max()) + 1
        self.tri_owner = self.owner[self.triangles[:, 0]]
        self.k = int(k)
        self.cand: np.ndarray | None = None  # [T, P, K, 3] point indices of each candidate primitive
        self.obs_finger: np.ndarray | None = None  # [T, P]
        # The loss kernel's form of cand (set by refresh): per frame the points its candidates use (frame_pts
        # [T, C], frame_n [T] of them) and cand as indices into that list, so a candidate places only those.
        self._frame_pts: np.ndarray | None = None
        self._frame_n: np.ndarray | None = None
        self._cand_local: np.ndarray | None = None

    def refresh(self, vertices: np.ndarray) -> None:
        """Assign observed points to fingers and pick their candidates from a reference prediction vertices
        [T, U, 3] m, hand frame (nearest primitive centroids)."""
        v = np.asarray(vertices, dtype=np.float64)
        t_count, p_count = self.obs.shape[:2]
        k = int(min(self.k, np.bincount(self.tri_owner).min()))
        cand = np.empty((t_count, p_count, k, 3), dtype=np.int64)
        finger = np.empty((t_count, p_count), dtype=np.int64)
        per_finger = [np.flatnonzero(self.tri_owner == f) for f in range(self.n_fingers)]
        # The loss kernel's form: per frame the points its candidates use, and cand as indices into them.
        frame_pts = np.zeros((t_count, min(p_count * k * 3, len(self.owner))), dtype=np.int64)
        frame_n = np.empty(t_count, dtype=np.int64)
        local = np.empty_like(cand)
        a, b, c = self.triangles.T
        for t in range(t_count):
            centroid = (v[t, a] + v[t, b] + v[t, c]) / 3.0
            # One tree per finger: a point's finger is the one with the nearest centroid (as one tree over all
            # would say), and its candidates come from that finger's tree.
            trees = [cKDTree(centroid[prim], balanced_tree=False, compact_nodes=False) for prim in per_finger]
            nearest = np.stack([tree.query(self.obs[t], k=1)[0] for tree in trees])  # [F, P] m
            finger[t] = np.argmin(nearest, axis=0)
            for f, (prim, tree) in enumerate(zip(per_finger, trees, strict=True)):
                sel = np.flatnonzero(finger[t] == f)
                if len(sel) == 0:
                    continue
                _, idx = tree.query(self.obs[t][sel], k=k)
                cand[t, sel] = self.triangles[prim[np.asarray(idx).reshape(len(sel), k)]]
            u, inv = np.unique(cand[t], return_inverse=True)
            frame_n[t], frame_pts[t, : len(u)] = len(u), u
            local[t] = inv.reshape(cand[t].shape)
        self.cand, self.obs_finger = cand, finger
        self._frame_pts, self._frame_n, self._cand_local = frame_pts[:, : frame_n.max()], frame_n, local

    def needed_points(self) -> np.ndarray:
        """Sorted indices [C] of the scored points that the current candidates use (the only ones the loss
        reads until the next refresh)."""
        if self._frame_pts is None:
            raise RuntimeError("CandidateChamfer.refresh must be called before needed_points")
        return np.unique(np.concatenate([fp[:n] for fp, n in zip(self._frame_pts, self._frame_n, strict=True)]))

    def loss_per_finger(self, vertices: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
                        squared: bool = True, index: np.ndarray | None = None) -> np.ndarray:
        """Per-finger share of the mean (squared) distance to the nearest candidate primitive: [L, F] (m^2, or m
        with squared=False); summing over F gives the mean over all frames and points.

        vertices: [L, T, U, 3] m finger-frame predictions of L candidates (float32 or float64), or [L, T, M, 3]
        with index [U]: the row of vertices that holds scored point u (an estimator's whole output, read in
        place); rotation [L, F, 3, 3] and translation [F, 3] m place finger f in the hand frame.
        """
        if self.cand is None:
            raise RuntimeError("CandidateChamfer.refresh must be called before loss")
        v = np.asarray(vertices)
        if v.dtype not in (np.float32, np.float64):
            v = v.astype(np.float64)
        if index is None:
            index = np.arange(len(self.owner), dtype=np.int64)
        index = np.ascontiguousarray(index, dtype=np.int64)
        if index.shape != self.owner.shape or (len(index) and not 0 <= index.min() <= index.max() < v.shape[2]):
            raise ValueError(f"index must be [{len(self.owner)}] rows of vertices' {v.shape[2]} points")
        out = np.empty((len(v), self.n_fingers))
        _candidate_loss(np.ascontiguousarray(v), index, np.ascontiguousarray(rotation, np.float64),
                        np.ascontiguousarray(translation, np.float64), self.owner, self.obs, self.obs_finger,
                        self._frame_pts, self._frame_n, self._cand_local, bool(squared), out)
        return out / (self.obs.shape[0] * self.obs.shape[1])

    def loss(self, vertices: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
             squared: bool = True, index: np.ndarray | None = None) -> np.ndarray:
        """Mean over frames and points: [L] (m^2, or m with squared=False). Arguments as `loss_per_finger`."""
        return self.loss_per_finger(vertices, rotation, translation, squared, index).sum(axis=1)
