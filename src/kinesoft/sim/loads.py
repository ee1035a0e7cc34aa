"""External loads: embedded points, tendon cables, surface pushes, rigid obstacles.

Every load is an energy term E(x) on the vertex positions x: [N, 3] m, with its gradient (minus the
nodal force, N) and Hessian (N/m), so the quasi-static solve is one energy minimisation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Embedding:
    """Points that move with the mesh: p_k = sum_j weight[k, j] x[vertex[k, j]].

    vertex: [P, D] vertex indices of the containing tet, weight: [P, D] its shape functions at the point:
    D = 4 barycentric coordinates in a linear tet, or D = 10 quadratic shape functions (energy.p2_shape:
    corners l_i (2 l_i - 1), edges 4 l_i l_j, which can be negative) in a 10-node tet.
    """

    vertex: np.ndarray
    weight: np.ndarray

    @classmethod
    def from_located(cls, tets: np.ndarray, tet_index: np.ndarray, bary: np.ndarray) -> Embedding:
        return cls(np.asarray(tets)[np.asarray(tet_index)].astype(np.int64), np.asarray(bary, dtype=float))

    def positions(self, x: np.ndarray) -> np.ndarray:
        """[P, 3] m."""
        return np.einsum("pj,pjd->pd", self.weight, x[self.vertex])


def polyline_length(p: np.ndarray) -> float:
    """Length [m] of a polyline p: [K, 3] m."""
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


class Cable:
    """A frictionless cable sliding through guide points embedded in the body.

    Anchored at the last guide point; the first one is where it leaves the finger towards the servo.
    With uniform tension T the cable's energy is T * L(x) (L: length through the guide points), whose
    gradient gives the bending forces at every guide point and the pull at the anchor.

    The vertex set it touches is compressed to the vertices with non-zero weight, so a guide point
    that is itself a mesh vertex couples one vertex, not four.
    """

    def __init__(self, embedding: Embedding):
        verts = np.unique(embedding.vertex[embedding.weight != 0.0])
        self.vertices = verts  # [V] global vertex ids this cable touches
        local = {int(v): i for i, v in enumerate(verts)}
        k = embedding.vertex.shape[0]
        # W: [K, V] point-from-vertex weights (dense; V is tiny).
        w = np.zeros((k, len(verts)))
        for p in range(k):
            for j in range(embedding.vertex.shape[1]):
                if embedding.weight[p, j] != 0.0:
                    w[p, local[int(embedding.vertex[p, j])]] += embedding.weight[p, j]
        self.w = w
        self.w3 = np.kron(w, np.eye(3))  # [3K, 3V]: the same weights per coordinate
        self.embedding = embedding

    def points(self, x: np.ndarray) -> np.ndarray:
        return self.w @ x[self.vertices]  # [K, 3]

    def segment_cliques(self) -> list[np.ndarray]:
        """Local vertex indices coupled by each segment (its two guide points' vertices)."""
        nz = self.w != 0
        return [np.flatnonzero(nz[k] | nz[k + 1]) for k in range(len(self.w) - 1)]

    def length(self, x: np.ndarray) -> float:
        return polyline_length(self.points(x))

    def _segments(self, x: np.ndarray):
        d = np.diff(self.points(x), axis=0)  # [K-1, 3]
        ln = np.linalg.norm(d, axis=1)
        if np.any(ln <= 1e-12):
            raise FloatingPointError("two guide points of a cable coincide")
        return d / ln[:, None], ln

    def length_gradient(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """L [m] and dL/dx over the cable's vertices: [V, 3]."""
        u, ln = self._segments(x)
        gp = np.zeros((len(u) + 1, 3))
        gp[:-1] -= u  # dL/dp_k = u_{k-1} - u_k
        gp[1:] += u
        return float(ln.sum()), self.w.T @ gp

    def length_hessian(self, x: np.ndarray) -> np.ndarray:
        """d2L/dx^2 over the cable's vertices: [3V, 3V] 1/m (PSD)."""
        u, ln = self._segments(x)
        k = len(u) + 1
        b = (np.eye(3)[None] - u[:, :, None] * u[:, None, :]) / ln[:, None, None]  # [K-1, 3, 3]
        hp = np.zeros((k, 3, k, 3))
        s = np.arange(k - 1)
        hp[s, :, s, :] += b
        hp[s + 1, :, s + 1, :] += b
        hp[s, :, s + 1, :] -= b
        hp[s + 1, :, s, :] -= b
        hp = hp.reshape(3 * k, 3 * k)
        return self.w3.T @ hp @ self.w3


@dataclass(frozen=True)
class Push:
    """A force spread over the finger surface, as a hand or a contact would press.

    center: [3] m, in the rest (material) frame: the patch of surface within `radius` of it is loaded
    and moves with the material. force: [3] N, total. radius: m. The force is shared among the
    surface vertices of the patch with weights  area_i * (1 - (d_i / radius)^2)^2  (smooth, so the
    deformation has no kink at the patch edge).
    """

    center: tuple[float, float, float] | np.ndarray
    force: tuple[float, float, float] | np.ndarray
    radius: float = 0.015

    def __post_init__(self):
        c, f = np.asarray(self.center, float), np.asarray(self.force, float)
        if c.shape != (3,) or f.shape != (3,):
            raise ValueError(f"Push center and force must be 3-vectors, got {c.shape} and {f.shape}")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(f))):
            raise ValueError("Push center/force contain NaN or inf")
        if not (self.radius > 0 and np.isfinite(self.radius)):
            raise ValueError(f"Push radius must be positive, got {self.radius} m")


def push_nodal_forces(push: Push, surf_vertices: np.ndarray, surf_points: np.ndarray,
                      surf_area: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices [P] and nodal forces [P, 3] N of a push on the surface (rest positions surf_points [Ns, 3])."""
    d = np.linalg.norm(surf_points - np.asarray(push.center, float), axis=1)
    sel = d < push.radius
    if not np.any(sel):
        raise ValueError(
            f"Push at {np.asarray(push.center)} m with radius {push.radius} m touches no surface vertex; "
            "the centre must lie within one radius of the finger surface"
        )
    w = surf_area[sel] * (1.0 - (d[sel] / push.radius) ** 2) ** 2
    w /= w.sum()
    return surf_vertices[sel], w[:, None] * np.asarray(push.force, float)[None, :]


# ---- rigid obstacles -------------------------------------------------------------------------


@dataclass(frozen=True)
class Sphere:
    """center: [3] m, radius: m (finger frame)."""

    center: tuple[float, float, float]
    radius: float

    def signed_distance(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """phi: [P] m (negative inside), unit normal dphi/dx: [P, 3]."""
        d = x - np.asarray(self.center, float)
        r = np.linalg.norm(d, axis=1)
        n = d / np.maximum(r, 1e-12)[:, None]
        return r - self.radius, n


@dataclass(frozen=True)
class Capsule:
    """Segment a-b ([3] m each) swept by a sphere of `radius` m."""

    a: tuple[float, float, float]
    b: tuple[float, float, float]
    radius: float

    def signed_distance(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a, b = np.asarray(self.a, float), np.asarray(self.b, float)
        ab = b - a
        t = np.clip(((x - a) @ ab) / max(ab @ ab, 1e-18), 0.0, 1.0)
        d = x - (a + t[:, None] * ab)
        r = np.linalg.norm(d, axis=1)
        return r - self.radius, d / np.maximum(r, 1e-12)[:, None]


@dataclass(frozen=True)
class Box:
    """Oriented box: center [3] m, half_extents [3] m, rotation [3, 3] (box axes as columns)."""

    center: tuple[float, float, float]
    half_extents: tuple[float, float, float]
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def signed_distance(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = np.asarray(self.rotation, float)
        h = np.asarray(self.half_extents, float)
        q = (x - np.asarray(self.center, float)) @ r  # box frame
        out = np.abs(q) - h
        outside = np.maximum(out, 0.0)
        dist_out = np.linalg.norm(outside, axis=1)
        inside = np.minimum(out.max(axis=1), 0.0)
        phi = dist_out + inside
        n_local = np.where(dist_out[:, None] > 0, outside * np.sign(q) / np.maximum(dist_out, 1e-12)[:, None], 0)
        # inside: normal of the nearest face
        face = np.argmax(out, axis=1)
        idx = np.nonzero(dist_out <= 0)[0]
        n_local[idx, face[idx]] = np.sign(q[idx, face[idx]])
        return phi, n_local @ r.T


Obstacle = Sphere | Capsule | Box
