"""A principal-component basis of finger shapes, fitted on the demonstrations' estimated vertices.

All fingers share the design, and their vertices are in their own finger frames, so one basis serves every finger:

    c = (V - mean) @ components^T        V: [..., N, 3] m flattened to [..., 3N]; c: [..., K] m
    V ~ mean + c @ components            components: [K, 3N] orthonormal rows

A shape change dV = V' - V is then dc @ components, so the policy's vertex actions (changes of shape) and its
shape observations live in one K-dimensional space per finger (K << 3N: the fingers bend in a few modes).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn


class ShapeBasis(nn.Module):
    """K principal components of one finger's vertices [N, 3] m. Buffers: mean [3N] m, components [K, 3N]."""

    def __init__(self, n_vertices: int, n_components: int):
        super().__init__()
        if n_vertices < 1 or not 1 <= n_components <= 3 * n_vertices:
            raise ValueError(f"basis needs N >= 1 and 1 <= K <= 3N, got N={n_vertices}, K={n_components}")
        self.register_buffer("mean", torch.zeros(3 * n_vertices))
        self.register_buffer("components", torch.eye(n_components, 3 * n_vertices))

    @property
    def n_vertices(self) -> int:
        return int(self.mean.shape[0]) // 3

    @property
    def n_components(self) -> int:
        return int(self.components.shape[0])

    @staticmethod
    def fit(vertices: np.ndarray, n_components: int | None = None, tolerance: float = 3e-5,
            max_components: int = 32, max_shapes: int = 3000) -> ShapeBasis:
        """Fit on vertices [M, N, 3] m (M finger shapes, any fingers). n_components: K, or None for the smallest K
        whose RMS vertex reconstruction error on these shapes is <= tolerance m (capped at max_components).
        max_shapes: fit on an evenly strided subset of at most this many shapes (consecutive frames are nearly
        identical, and the SVD of 50 demonstrations x 3 fingers at 1601 vertices would take minutes)."""
        v = np.asarray(vertices, dtype=np.float64)
        if v.ndim != 3 or v.shape[2] != 3:
            raise ValueError(f"vertices must be [M, N, 3] m, got shape {v.shape}")
        v = v[np.isfinite(v).all(axis=(1, 2))]
        if len(v) > max_shapes:
            v = v[np.linspace(0, len(v) - 1, max_shapes).round().astype(np.int64)]
        if len(v) < 2:
            raise ValueError(f"a shape basis needs at least 2 finite shapes, got {len(v)}")
        m, n = v.shape[0], v.shape[1]
        x = v.reshape(m, 3 * n)
        mean = x.mean(axis=0)
        sv, vt = principal_directions(x - mean)
        kmax = int(min(max_components, vt.shape[0], 3 * n))
        if n_components is None:
            # RMS vertex distance of the rank-k reconstruction from the discarded singular values (an upper bound
            # of the mean distance, so the chosen K is on the safe side), without reconstructing anything.
            tail = np.concatenate([np.cumsum((sv**2)[::-1])[::-1], [0.0]])
            rms = np.sqrt(tail / (m * n))
            fits = np.flatnonzero(rms[1:kmax + 1] <= tolerance)
            k = int(fits[0]) + 1 if len(fits) else kmax
        else:
            k = int(n_components)
            if not 1 <= k <= vt.shape[0]:
                raise ValueError(f"n_components={k} but the data spans at most {vt.shape[0]} components")
        b = ShapeBasis(n, k)
        b.mean.copy_(torch.as_tensor(mean))
        b.components.copy_(torch.as_tensor(np.ascontiguousarray(vt[:k])))
        return b

    # numpy side (data preparation, the runner) -------------------------------------------------------------------
    def encode_np(self, vertices: np.ndarray) -> np.ndarray:
        """vertices [..., N, 3] m -> coefficients [..., K] m."""
        v = np.asarray(vertices)
        if v.shape[-2:] != (self.n_vertices, 3):
            raise ValueError(f"vertices must be [..., {self.n_vertices}, 3] m for this basis, got {v.shape}")
        # In the input's precision (float32 for a whole store: half the memory), accumulated by BLAS.
        dt = np.float32 if v.dtype == np.float32 else np.float64
        x = v.reshape(*v.shape[:-2], -1).astype(dt, copy=False)
        comps = self.components.numpy().astype(dt)
        return (x @ comps.T - self.mean.numpy().astype(dt) @ comps.T).astype(np.float64)

    def encode_change_np(self, change: np.ndarray) -> np.ndarray:
        """A shape change dV [..., N, 3] m -> its coefficients [..., K] (no mean: changes are differences)."""
        d = np.asarray(change, dtype=np.float64)
        return d.reshape(*d.shape[:-2], -1) @ self.components.double().numpy().T

    def decode_np(self, coeffs: np.ndarray, *, change: bool = False) -> np.ndarray:
        """coefficients [..., K] -> vertices [..., N, 3] m (change=True: a shape change dV, without the mean)."""
        c = np.asarray(coeffs, dtype=np.float64)
        x = c @ self.components.double().numpy()
        if not change:
            x = x + self.mean.double().numpy()
        return x.reshape(*c.shape[:-1], self.n_vertices, 3)

    def encode(self, vertices: Tensor) -> Tensor:
        """torch version of encode_np: [..., N, 3] -> [..., K]."""
        x = vertices.reshape(*vertices.shape[:-2], -1) - self.mean
        return x @ self.components.T

    def error(self, vertices: np.ndarray) -> float:
        """Mean vertex distance m between vertices [M, N, 3] and their reconstruction in this basis."""
        v = np.asarray(vertices, dtype=np.float64)
        return float(np.linalg.norm(self.decode_np(self.encode_np(v)) - v, axis=-1).mean())


def principal_directions(xc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Singular values [r] and right singular vectors [r, D] (rows, descending) of centred data xc [M, D], through
    the eigen-decomposition of the smaller Gram matrix: ~6x faster than an SVD of 3000 x 4803 on one core, and
    accurate far below the micrometre errors that matter here (its squared condition number only costs
    precision in components 1e8 times weaker than the first)."""
    m, d = xc.shape
    if m <= d:
        w, u = np.linalg.eigh(xc @ xc.T)
        w, u = w[::-1], u[:, ::-1]
        s = np.sqrt(np.clip(w, 0.0, None))
        keep = s > max(s[0], 1e-300) * 1e-8
        return s[keep], (u[:, keep].T @ xc) / s[keep][:, None]
    w, v = np.linalg.eigh(xc.T @ xc)
    return np.sqrt(np.clip(w[::-1], 0.0, None)), v[:, ::-1].T
