"""Point clouds and wrist poses as the policy sees them: workspace crop, farthest-point sampling (DP3's input), the
6-D rotation feature, and wrist motion relative to the current pose.

All in m and rad. Poses are homogeneous [4, 4] transforms (hand frame -> arm base frame for the wrist).
The recorder of demonstrations and the policy runner call the same `prepare_cloud`, so a policy sees at run time
exactly the kind of cloud it was trained on.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

WRIST_FEATURES = 9  # position [3] m + 6-D rotation (Zhou et al. 2019: the first two columns of R)
WRIST_MOTION = 6  # translation [3] m + rotation vector [3] rad, in the frame of the current wrist pose


def crop_to_box(points: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The points [P, 3] m inside the axis-aligned box low..high [3] m (bounds included), finite ones only."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be [P, 3] m, got shape {p.shape}")
    lo, hi = np.asarray(low, np.float64), np.asarray(high, np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ValueError(f"workspace box must have low < high, both [3] m; got low={lo.tolist()} high={hi.tolist()}")
    keep = np.all((p >= lo) & (p <= hi), axis=1)  # False for NaN rows too
    return p[keep]


def farthest_point_sample(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Indices [k] of a farthest-point sample of points [M, 3] m (DP3's downsampling), in selection order: the
    first j indices are themselves a farthest-point sample of j points. Starts at `start` (DP3: index 0, no random
    start, so the sample is deterministic). With M < k every point is taken and the indices repeat cyclically
    (max-pooling encoders see duplicates as nothing new). M must be >= 1."""
    p = np.asarray(points, dtype=np.float64)
    m = len(p)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if m == 0:
        raise ValueError("farthest-point sampling needs at least one point, got none")
    if m <= k:
        return np.arange(k) % m
    # Coordinates in separate contiguous arrays and in-place arithmetic: no [M, 3] temporary per selected point
    # (10-20x faster on camera-sized clouds than np.sum((p - p[j]) ** 2, axis=1), the same sums in the same order).
    x, y, z = (np.ascontiguousarray(p[:, i]) for i in range(3))
    idx = np.empty(k, dtype=np.int64)
    j = int(start) % m
    idx[0] = j
    d = (x - x[j]) ** 2 + (y - y[j]) ** 2 + (z - z[j]) ** 2
    t, u = np.empty_like(d), np.empty_like(d)
    for i in range(1, k):
        j = int(np.argmax(d))
        idx[i] = j
        np.subtract(x, x[j], out=t)
        np.multiply(t, t, out=t)
        np.subtract(y, y[j], out=u)
        np.multiply(u, u, out=u)
        t += u
        np.subtract(z, z[j], out=u)
        np.multiply(u, u, out=u)
        t += u
        np.minimum(d, t, out=d)
    return idx


def farthest_point_sample_batch(points: np.ndarray, k: int) -> np.ndarray:
    """farthest_point_sample (start 0) of every cloud in points [B, M, 3] at once: indices [B, k]. The clouds must
    be finite; M < k repeats indices cyclically as farthest_point_sample does."""
    p = np.asarray(points, dtype=np.float64)
    b, m = p.shape[0], p.shape[1]
    if m == 0:
        raise ValueError("farthest-point sampling needs at least one point, got none")
    if m <= k:
        return np.tile(np.arange(k) % m, (b, 1))
    idx = np.zeros((b, k), dtype=np.int64)
    rows = np.arange(b)
    d = np.sum((p - p[:, :1]) ** 2, axis=2)
    for i in range(1, k):
        j = np.argmax(d, axis=1)
        idx[:, i] = j
        np.minimum(d, np.sum((p - p[rows, j][:, None]) ** 2, axis=2), out=d)
    return idx


def prepare_cloud(points: np.ndarray, low: np.ndarray, high: np.ndarray, n: int) -> tuple[np.ndarray, int]:
    """A camera cloud [M, 3] m (hand frame) -> exactly n points [n, 3] float32 m: cropped to the workspace box,
    then farthest-point sampled. Returns (points, how many were inside the box). An empty crop (nothing in the
    workspace) gives n copies of the box centre rather than an error, so a rollout survives an empty view."""
    inside = crop_to_box(points, low, high)
    if len(inside) == 0:
        centre = 0.5 * (np.asarray(low, np.float64) + np.asarray(high, np.float64))
        return np.tile(centre.astype(np.float32), (n, 1)), 0
    return inside[farthest_point_sample(inside, n)].astype(np.float32), len(inside)


def check_poses(poses: np.ndarray, what: str = "pose") -> np.ndarray:
    """poses [..., 4, 4] as float64, or ValueError naming the first non-rigid one."""
    t = np.asarray(poses, dtype=np.float64)
    if t.shape[-2:] != (4, 4):
        raise ValueError(f"{what} must be [..., 4, 4] homogeneous transforms, got shape {t.shape}")
    r = t[..., :3, :3]
    err = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max(axis=(-1, -2))
    bad = ~np.isfinite(t).all(axis=(-1, -2)) | (err > 1e-4) | (np.linalg.det(r) <= 0)
    if np.any(bad):
        i = tuple(int(x) for x in np.argwhere(np.atleast_1d(bad))[0])
        raise ValueError(f"{what} {i if t.ndim > 2 else ''} is not a finite rigid transform (|R^T R - I| = "
                         f"{float(np.atleast_1d(err)[i]):.3g})")
    return t


def wrist_features(poses: np.ndarray) -> np.ndarray:
    """poses [..., 4, 4] -> [..., 9]: position m and the 6-D rotation (columns 0 and 1 of R), continuous in the
    rotation unlike Euler angles or quaternions' sign."""
    t = np.asarray(poses, dtype=np.float64)
    r = t[..., :3, :3]
    return np.concatenate([t[..., :3, 3], r[..., :, 0], r[..., :, 1]], axis=-1)


def relative_motion(current: np.ndarray, future: np.ndarray) -> np.ndarray:
    """Wrist motion from pose `current` [4, 4] to poses `future` [..., 4, 4]: [..., 6] = (translation m, rotation
    vector rad) of current^-1 @ future, i.e. expressed in the current wrist (hand) frame."""
    c = np.asarray(current, dtype=np.float64)
    f = np.asarray(future, dtype=np.float64)
    rel = np.linalg.inv(c) @ f
    lead = rel.shape[:-2]
    rv = Rotation.from_matrix(rel[..., :3, :3].reshape(-1, 3, 3)).as_rotvec().reshape(*lead, 3)
    return np.concatenate([rel[..., :3, 3], rv], axis=-1)


def interpolate_pose(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """The rigid transform [4, 4] a fraction s in [0, 1] of the way from pose a to pose b [4, 4] (translation
    linear in m, rotation along the geodesic): the pose of a wrist moving from a to b at constant speed."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    out = np.eye(4)
    rel = Rotation.from_matrix(b[:3, :3] @ a[:3, :3].T).as_rotvec()
    out[:3, :3] = Rotation.from_rotvec(float(s) * rel).as_matrix() @ a[:3, :3]
    out[:3, 3] = (1.0 - s) * a[:3, 3] + s * b[:3, 3]
    return out


def apply_motion(current: np.ndarray, motion: np.ndarray) -> np.ndarray:
    """Inverse of relative_motion: current [4, 4] and motion [..., 6] (m, rad) -> poses [..., 4, 4]."""
    m = np.asarray(motion, dtype=np.float64)
    lead = m.shape[:-1]
    rel = np.tile(np.eye(4), (*lead, 1, 1))
    rel[..., :3, :3] = Rotation.from_rotvec(m[..., 3:].reshape(-1, 3)).as_matrix().reshape(*lead, 3, 3)
    rel[..., :3, 3] = m[..., :3]
    return np.asarray(current, dtype=np.float64) @ rel
