"""Pinhole depth-camera model: intrinsics of common RealSense modes, poses, a z-buffer rasteriser of triangle
meshes and RealSense-like depth noise. Pure functions over explicit meshes; no simulator, no hidden state.

Camera frame (OpenCV / librealsense): x right, y down, z forward (depth). Extrinsics are camera -> hand
[4, 4] transforms: p_hand = R @ p_cam + t (m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the depth stream.

    width, height: pixels. fx, fy, cx, cy: pixels (principal point at pixel coordinates, pixel centres at
    integer + 0.5). min_depth, max_depth: m, valid range. baseline: m between the stereo imagers and
    subpixel: RMS disparity error in pixels; together they give the depth noise sigma(z) = z^2 subpixel /
    (fx baseline) of an active stereo camera (the RealSense depth-RMS model).
    """

    width: int = 848
    height: int = 480
    fx: float = 447.0
    fy: float = 447.0
    cx: float = 424.0
    cy: float = 240.0
    min_depth: float = 0.07
    max_depth: float = 0.5
    baseline: float = 0.018
    subpixel: float = 0.08

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, **kwargs) -> CameraIntrinsics:
        """Square pixels with horizontal field of view hfov_deg, principal point at the image centre."""
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        return cls(width=width, height=height, fx=f, fy=f, cx=width / 2, cy=height / 2, **kwargs)

    @classmethod
    def realsense_d405(cls, width: int = 848, height: int = 480) -> CameraIntrinsics:
        """Intel RealSense D405 (close range): 87 x 58 deg depth FOV, 18 mm baseline, 7-50 cm optimal range."""
        return cls.from_fov(width, height, 87.0, min_depth=0.07, max_depth=0.5, baseline=0.018, subpixel=0.08)

    @classmethod
    def realsense_d435(cls, width: int = 848, height: int = 480) -> CameraIntrinsics:
        """Intel RealSense D435: 87 x 58 deg depth FOV, 50 mm baseline, min depth ~0.28 m at 848 x 480."""
        return cls.from_fov(width, height, 87.0, min_depth=0.28, max_depth=3.0, baseline=0.050, subpixel=0.08)

    def depth_sigma(self, z: np.ndarray) -> np.ndarray:
        """RMS depth noise [m] at depth z [...] m."""
        return np.asarray(z) ** 2 * self.subpixel / (self.fx * self.baseline)

    def matrix(self) -> np.ndarray:
        """K [3, 3]."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera -> hand extrinsics [4, 4] of a camera at `eye` [3] m looking at `target` [3] m, image "up" as
    close to `up` [3] as possible (OpenCV axes: z forward, y down)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to `up`; pick another up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # points "down" in the image
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z], axis=1)
    m[:3, 3] = eye
    return m


@numba.njit(cache=True)
def _rasterise(uv: np.ndarray, inv_z: np.ndarray, faces: np.ndarray, width: int, height: int,
               zbuf: np.ndarray, tri: np.ndarray) -> None:  # pragma: no cover - compiled
    # Edge-function rasteriser, pixel centres at (i + 0.5, j + 0.5); depth interpolated perspective-correctly
    # (1/z is affine in screen space). zbuf holds 1/z (larger = closer), tri the winning triangle (-1: none).
    for k in range(faces.shape[0]):
        a, b, c = faces[k, 0], faces[k, 1], faces[k, 2]
        if inv_z[a] <= 0.0 or inv_z[b] <= 0.0 or inv_z[c] <= 0.0:
            continue  # behind (or on) the camera plane
        ax, ay = uv[a, 0], uv[a, 1]
        bx, by = uv[b, 0], uv[b, 1]
        cx, cy = uv[c, 0], uv[c, 1]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if abs(area) < 1e-12:
            continue
        x0 = max(int(math.floor(min(ax, bx, cx) - 0.5)), 0)
        x1 = min(int(math.ceil(max(ax, bx, cx) - 0.5)), width - 1)
        y0 = max(int(math.floor(min(ay, by, cy) - 0.5)), 0)
        y1 = min(int(math.ceil(max(ay, by, cy) - 0.5)), height - 1)
        for j in range(y0, y1 + 1):
            py = j + 0.5
            for i in range(x0, x1 + 1):
                px = i + 0.5
                w0 = ((bx - px) * (cy - py) - (by - py) * (cx - px)) / area
                w1 = ((cx - px) * (ay - py) - (cy - py) * (ax - px)) / area
                w2 = 1.0 - w0 - w1
                if w0 < 0.0 or w1 < 0.0 or w2 < 0.0:
                    continue
                iz = w0 * inv_z[a] + w1 * inv_z[b] + w2 * inv_z[c]
                if iz > zbuf[j, i]:
                    zbuf[j, i] = iz
                    tri[j, i] = k


@dataclass(frozen=True)
class DepthImage:
    """A rendered depth image: depth [H, W] m (0 where nothing was hit) and the index of the triangle seen in
    each pixel, face [H, W] int64 (-1: background)."""

    depth: np.ndarray
    face: np.ndarray


def render_depth(vertices: np.ndarray, faces: np.ndarray, intrinsics: CameraIntrinsics,
                 extrinsics: np.ndarray) -> DepthImage:
    """Z-buffer render of a triangle mesh: vertices [V, 3] m in the hand frame, faces [K, 3] int, seen from a
    camera with `intrinsics` and camera -> hand `extrinsics` [4, 4]. Occlusion between all triangles given
    (e.g. all fingers of a hand concatenated) is resolved per pixel."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(np.asarray(faces, dtype=np.int64))
    ext = np.asarray(extrinsics, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or ext.shape != (4, 4):
        raise ValueError(f"render_depth needs vertices [V, 3] and extrinsics [4, 4], got {v.shape}, {ext.shape}")
    p = (v - ext[:3, 3]) @ ext[:3, :3]  # hand -> camera: R^T (p - t)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_z = np.where(z > 1e-6, 1.0 / z, -1.0)
        uv = np.stack([intrinsics.fx * p[:, 0] * inv_z + intrinsics.cx,
                       intrinsics.fy * p[:, 1] * inv_z + intrinsics.cy], axis=1)
    uv = np.ascontiguousarray(np.where(np.isfinite(uv), uv, 0.0))
    zbuf = np.zeros((intrinsics.height, intrinsics.width))
    tri = np.full((intrinsics.height, intrinsics.width), -1, dtype=np.int64)
    _rasterise(uv, inv_z, f, intrinsics.width, intrinsics.height, zbuf, tri)
    depth = np.where(zbuf > 0, 1.0 / np.where(zbuf > 0, zbuf, 1.0), 0.0)
    return DepthImage(depth=depth, face=tri)


def depth_to_points(depth: np.ndarray, intrinsics: CameraIntrinsics, extrinsics: np.ndarray,
                    mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Back-project valid pixels (min_depth <= depth <= max_depth, and `mask` [H, W] if given) at their
    centres: returns (points [P, 3] m in the hand frame, flat pixel indices [P] into the image)."""
    d = np.asarray(depth, dtype=np.float64)
    valid = (d >= intrinsics.min_depth) & (d <= intrinsics.max_depth)
    if mask is not None:
        valid &= mask
    idx = np.flatnonzero(valid)
    j, i = np.divmod(idx, d.shape[1])
    z = d.reshape(-1)[idx]
    x = (i + 0.5 - intrinsics.cx) * z / intrinsics.fx
    y = (j + 0.5 - intrinsics.cy) * z / intrinsics.fy
    p_cam = np.stack([x, y, z], axis=1)
    ext = np.asarray(extrinsics, dtype=np.float64)
    return p_cam @ ext[:3, :3].T + ext[:3, 3], idx


@dataclass(frozen=True)
class DepthNoise:
    """RealSense-like corruption of a rendered depth image.

    enabled: False gives the exact rendered surface. sigma_scale: multiplies the stereo RMS model
    (CameraIntrinsics.depth_sigma). grazing_cos: pixels whose surface normal is within acos(grazing_cos) of
    perpendicular to the viewing ray return no depth (stereo matching fails on grazing surfaces). dropout:
    fraction of other valid pixels lost at random (specular spots, texture-less patches).
    """

    enabled: bool = True
    sigma_scale: float = 1.0
    grazing_cos: float = 0.12
    dropout: float = 0.02


def noisy_depth(image: DepthImage, vertices: np.ndarray, faces: np.ndarray, intrinsics: CameraIntrinsics,
                extrinsics: np.ndarray, noise: DepthNoise, rng: np.random.Generator) -> np.ndarray:
    """Depth [H, W] m of `image` with RealSense-like noise and dropouts (0 = no reading).

    vertices [V, 3] m (hand frame) and faces [K, 3] are the mesh the image was rendered from (for normals).
    """
    depth = image.depth.copy()
    if not noise.enabled:
        return depth
    hit = image.face >= 0
    if noise.grazing_cos > 0 and hit.any():
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64)
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-18)
        jj, ii = np.nonzero(hit)
        ray = np.stack([(ii + 0.5 - intrinsics.cx) / intrinsics.fx, (jj + 0.5 - intrinsics.cy) / intrinsics.fy,
                        np.ones(len(ii))], axis=1) @ np.asarray(extrinsics)[:3, :3].T
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        cos = np.abs(np.sum(ray * n[image.face[jj, ii]], axis=1))
        depth[jj[cos < noise.grazing_cos], ii[cos < noise.grazing_cos]] = 0.0
    hit = depth > 0
    if noise.dropout > 0:
        depth[hit & (rng.random(depth.shape) < noise.dropout)] = 0.0
        hit = depth > 0
    sigma = noise.sigma_scale * intrinsics.depth_sigma(depth[hit])
    depth[hit] += sigma * rng.standard_normal(int(hit.sum()))
    return depth
