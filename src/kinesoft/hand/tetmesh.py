"""Linear and quadratic (10-node) tetrahedral meshes: validation, surface extraction, quality, point location.

This module knows nothing about fingers or gmsh, so both the gmsh path and user-supplied meshes
(`FingerDesign.from_mesh`) go through exactly the same checks (`validate_mesh`).

Conventions: vertices [N, 3] float64 m; tets [M, 4] int64 with positive orientation, i.e.
det[v1 - v0, v2 - v0, v3 - v0] > 0; surface faces [K, 3] int64 ordered counter-clockwise seen from outside
(right-hand normal points out of the body).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

# The four faces of a positively oriented tet (v0, v1, v2, v3), opposite v3, v2, v1, v0 respectively, each
# ordered so its right-hand normal points away from the opposite vertex, i.e. out of the tet.
_TET_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)

# A tet whose volume is below this fraction of a regular tet with the same RMS edge length is "flat":
# its stiffness matrix would be singular to working precision. Well-shaped meshes are > 1e-2.
MIN_RELATIVE_VOLUME = 1e-6


# Quadratic (10-node) tets: corners 0..3, then the mid-edge nodes of these edges, in this order.
P2_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)


def p2_shape(bary: np.ndarray) -> np.ndarray:
    """Quadratic shape functions [..., 10] at barycentric coordinates bary [..., 4] (corners, then P2_EDGES).

    They sum to 1 and reproduce every quadratic (so every linear) field exactly."""
    lam = np.asarray(bary, float)
    corners = lam * (2.0 * lam - 1.0)
    edges = 4.0 * lam[..., P2_EDGES[:, 0]] * lam[..., P2_EDGES[:, 1]]
    return np.concatenate([corners, edges], axis=-1)


def p2_shape_derivatives(bary: np.ndarray) -> np.ndarray:
    """d N_a / d xi_k [..., 10, 3] at bary [..., 4], xi = (l_1, l_2, l_3) the reference coordinates."""
    lam = np.asarray(bary, float)
    dl = np.zeros(lam.shape[:-1] + (10, 4))  # d N_a / d l_i, treating the four l as independent
    for i in range(4):
        dl[..., i, i] = 4.0 * lam[..., i] - 1.0
    for e, (i, j) in enumerate(P2_EDGES):
        dl[..., 4 + e, i] = 4.0 * lam[..., j]
        dl[..., 4 + e, j] = 4.0 * lam[..., i]
    return dl[..., 1:] - dl[..., :1]  # chain rule through l_0 = 1 - sum xi


# Local corner pair -> column of its mid-edge node in a 10-node tet.
_EDGE_COLUMN = np.full((4, 4), -1, dtype=np.int64)
for _e, (_i, _j) in enumerate(P2_EDGES):
    _EDGE_COLUMN[_i, _j] = _EDGE_COLUMN[_j, _i] = 4 + _e


class MeshError(ValueError):
    """A tetrahedral mesh that cannot be simulated; the message names the offending vertex/tet."""


def tet_signed_volumes(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volume of each tet, [M] m^3 (positive for the orientation convention above).

    vertices: [N, 3] m; tets: [M, 4] int.
    """
    a, b, c, d = (vertices[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def tet_radius_ratio(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Normalised radius ratio 3 * r_inscribed / r_circumscribed of each tet, [M] in [0, 1].

    1 for a regular tet, 0 for a flat one. vertices: [N, 3] m; tets: [M, 4] int.
    """
    a, b, c, d = (vertices[tets[:, i]] for i in range(4))
    u, v, w = b - a, c - a, d - a
    six_vol = np.einsum("ij,ij->i", u, np.cross(v, w))
    # Circumcentre relative to a (standard closed form); undefined for flat tets, hence the guard.
    numer = (
        (u * u).sum(1)[:, None] * np.cross(v, w)
        + (v * v).sum(1)[:, None] * np.cross(w, u)
        + (w * w).sum(1)[:, None] * np.cross(u, v)
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        r_circ = np.linalg.norm(numer, axis=1) / np.abs(2.0 * six_vol)
        area_sum = 0.5 * (
            np.linalg.norm(np.cross(u, v), axis=1)
            + np.linalg.norm(np.cross(u, w), axis=1)
            + np.linalg.norm(np.cross(v, w), axis=1)
            + np.linalg.norm(np.cross(c - b, d - b), axis=1)
        )
        r_in = 3.0 * (np.abs(six_vol) / 6.0) / area_sum
        q = 3.0 * r_in / r_circ
    return np.nan_to_num(q, nan=0.0, posinf=0.0, neginf=0.0)


def _face_keys(tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All 4M oriented faces [4M, 3] (outward for positive tets) and their sorted copies [4M, 3]."""
    faces = tets[:, _TET_FACES].reshape(-1, 3)
    return faces, np.sort(faces, axis=1)


def _unique_rows(rows: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """np.unique(rows, axis=0, return_index, return_inverse, return_counts) for int rows [R, k] with values
    in [0, n). Packs each row into one int64 when it fits, which is ~10x faster than unique over axis 0."""
    k = rows.shape[1]
    if float(n) ** k < 2.0**62:
        packed = np.zeros(len(rows), dtype=np.int64)
        for j in range(k):
            packed = packed * n + rows[:, j]
        _, index, inverse, counts = np.unique(
            packed, return_index=True, return_inverse=True, return_counts=True
        )
    else:
        _, index, inverse, counts = np.unique(
            rows, axis=0, return_index=True, return_inverse=True, return_counts=True
        )
    return index, inverse.ravel(), counts


def _permutation_parity(faces: np.ndarray) -> np.ndarray:
    """Parity (0 even, 1 odd) of the permutation that sorts each row of faces [F, 3]."""
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    inversions = (a > b).astype(np.int64) + (a > c) + (b > c)
    return inversions % 2


def validate_mesh(
    vertices: np.ndarray, tets: np.ndarray, *, name: str = "mesh"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check a tetrahedral mesh for simulation and return a cleaned copy.

    Args:
        vertices: [N, 3] coordinates, m.
        tets: [M, 4] integer vertex indices.
        name: what to call the mesh in error messages.

    Returns:
        (vertices [N', 3] float64 m, tets [M, 4] int64 positively oriented, kept [N'] int64) where `kept[i]`
        is the input index of output vertex i. Unreferenced vertices are dropped (N' <= N); tets with negative
        orientation are reordered (v1 <-> v2) when that makes the mesh consistent.

    Raises:
        MeshError (a ValueError) naming the problem: no tets, bad shapes, non-finite coordinates,
        out-of-range or repeated indices, flat (near-zero volume) tets, duplicate tets, faces shared by more
        than two tets, inverted tets that overlap their neighbours (cannot be fixed by reordering), or a mesh
        in several disconnected pieces.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(f"{name}: vertices must have shape [N, 3], got {v.shape}")
    bad_v = np.flatnonzero(~np.isfinite(v).all(axis=1))
    if bad_v.size:
        i = int(bad_v[0])
        raise MeshError(
            f"{name}: vertex {i} has non-finite coordinates {v[i].tolist()} ({bad_v.size} such vertices)"
        )

    t = np.asarray(tets)
    if t.ndim != 2 or t.shape[1] != 4:
        raise MeshError(f"{name}: tets must have shape [M, 4], got {t.shape}")
    if t.shape[0] == 0:
        raise MeshError(f"{name}: mesh has no tetrahedra")
    if not np.issubdtype(t.dtype, np.integer):
        # Some readers give float index arrays; accept them only if they hold whole numbers.
        if not (np.isfinite(t).all() and np.all(t == np.round(t))):
            raise MeshError(f"{name}: tet indices must be integers, got dtype {t.dtype}")
    t = t.astype(np.int64)
    n = v.shape[0]
    bad_t = np.flatnonzero(((t < 0) | (t >= n)).any(axis=1))
    if bad_t.size:
        j = int(bad_t[0])
        raise MeshError(
            f"{name}: tet {j} {t[j].tolist()} references a vertex index outside [0, {n}) "
            f"({bad_t.size} such tets)"
        )
    ts = np.sort(t, axis=1)
    rep = np.flatnonzero((ts[:, 1:] == ts[:, :-1]).any(axis=1))
    if rep.size:
        j = int(rep[0])
        raise MeshError(f"{name}: tet {j} {t[j].tolist()} repeats a vertex ({rep.size} such tets)")
    first, _, counts = _unique_rows(ts, n)
    if (counts > 1).any():
        j = int(first[np.argmax(counts > 1)])
        raise MeshError(f"{name}: tet {j} {t[j].tolist()} appears more than once")

    # Drop vertices no tet uses (gmsh keeps geometry points; files may carry stray nodes).
    kept, t = np.unique(t, return_inverse=True)
    t = t.reshape(-1, 4).astype(np.int64)
    v = v[kept]

    vol = tet_signed_volumes(v, t)
    edges = v[t[:, [1, 2, 3, 2, 3, 3]]] - v[t[:, [0, 0, 0, 1, 1, 2]]]
    l_rms = np.sqrt((edges**2).sum(axis=2).mean(axis=1))
    regular_vol = l_rms**3 / (6.0 * np.sqrt(2.0))
    flat = np.flatnonzero(np.abs(vol) <= MIN_RELATIVE_VOLUME * regular_vol)
    if flat.size:
        j = int(flat[0])
        raise MeshError(
            f"{name}: tet {j} (vertices {kept[t[j]].tolist()}) is flat or nearly flat: "
            f"volume {vol[j]:.3g} m^3 "
            f"for edge length ~{l_rms[j]:.3g} m ({flat.size} such tets)"
        )

    # Orientation: reorder negative tets. That is only a fix if they were merely listed in the other order;
    # a truly inverted (folded) tet then overlaps a neighbour, which the face check below catches.
    negative = vol < 0
    if negative.any():
        t = t.copy()
        t[negative, 1], t[negative, 2] = t[negative, 2].copy(), t[negative, 1].copy()

    faces, keys = _face_keys(t)
    _, face_id, face_count = _unique_rows(keys, len(v))
    if (face_count > 2).any():
        f = int(np.argmax(face_count[face_id] > 2))
        raise MeshError(
            f"{name}: face {kept[keys[f]].tolist()} is shared by {face_count[face_id[f]]} tets "
            f"(non-manifold or overlapping mesh)"
        )
    # Two consistently oriented neighbours see their shared face with opposite orientation (their outward
    # normals point at each other). Same orientation means they lie on the same side: the mesh folds over.
    order = np.argsort(face_id, kind="stable")
    shared = face_count[face_id[order]] == 2
    pairs = order[shared].reshape(-1, 2)  # rows: the two (tet*4 + local face) entries of an interior face
    parity = _permutation_parity(faces)
    folded = np.flatnonzero(parity[pairs[:, 0]] == parity[pairs[:, 1]])
    if folded.size:
        j0, j1 = (int(x) // 4 for x in pairs[folded[0]])
        culprit = j0 if negative[j0] else j1
        raise MeshError(
            f"{name}: tet {culprit} (vertices {kept[t[culprit]].tolist()}) is inverted: it overlaps its "
            f"neighbour across a shared face, so reordering its vertices cannot fix it "
            f"({folded.size} such faces)"
        )

    # Connectivity through shared faces: a piece touching the rest at a vertex or edge only is not usable.
    tet_a, tet_b = pairs[:, 0] // 4, pairs[:, 1] // 4
    m = t.shape[0]
    graph = coo_matrix((np.ones(tet_a.size), (tet_a, tet_b)), shape=(m, m))
    n_pieces, labels = connected_components(graph, directed=False)
    if n_pieces > 1:
        sizes = np.bincount(labels)
        raise MeshError(
            f"{name}: mesh has {n_pieces} disconnected pieces "
            f"(tets per piece: {sorted(sizes.tolist())[::-1]}); "
            f"a finger must be one connected body"
        )
    return v, t, kept.astype(np.int64)


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Boundary triangles of a positively oriented tet mesh, [K, 3] int64, outward (right-hand) order.

    tets: [M, 4] int, positively oriented.
    """
    t = np.asarray(tets, dtype=np.int64)
    faces, keys = _face_keys(t)
    _, face_id, face_count = _unique_rows(keys, int(t.max()) + 1)
    return faces[face_count[face_id] == 1]


def add_midedge_nodes(vertices: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The quadratic version of a linear tet mesh with straight edges: one new node at the midpoint of each
    edge, shared by the tets around it.

    vertices: [N, 3] m; tets: [M, 4] int. Returns (vertices [N + E, 3] m: the input, then the E mid-edge
    nodes; tets10 [M, 10] int64: corners, then the mid-edge nodes of P2_EDGES).
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(tets, dtype=np.int64)
    edges = np.sort(t[:, P2_EDGES], axis=2).reshape(-1, 2)  # [6M, 2]
    first, inverse, _ = _unique_rows(edges, len(v))
    mids = 0.5 * (v[edges[first, 0]] + v[edges[first, 1]])
    tets10 = np.concatenate([t, len(v) + inverse.reshape(-1, 6)], axis=1)
    return np.concatenate([v, mids]), tets10


def quadratic_jacobians(vertices: np.ndarray, tets10: np.ndarray) -> np.ndarray:
    """det(dX/dxi) of 10-node tets at 14 points each: the corners, the edge midpoints and the 4-point rule's
    points, [M, 14] m^3 (6 x the volume of the straight tet where the tet is straight).

    vertices: [N, 3] m; tets10: [M, 10] int."""
    from kinesoft.sim.energy import P2_QUADRATURE_POINTS  # the rule the FEM integrates with

    eye = np.eye(4)
    pts = np.concatenate([eye, 0.5 * (eye[P2_EDGES[:, 0]] + eye[P2_EDGES[:, 1]]), P2_QUADRATURE_POINTS])
    x = np.asarray(vertices, dtype=np.float64)[np.asarray(tets10, dtype=np.int64)]  # [M, 10, 3]
    return np.linalg.det(np.einsum("mad,qak->mqdk", x, p2_shape_derivatives(pts), optimize=True))


def straighten_folded(
    vertices: np.ndarray, tets10: np.ndarray, min_ratio: float = 0.05
) -> tuple[np.ndarray, int]:
    """Move the mid-edge nodes of badly curved 10-node tets back onto their straight edges.

    Projecting a thin boundary tet's mid-edge nodes onto a curved surface can fold it (det J <= 0
    somewhere). Each tet whose smallest det J (quadratic_jacobians) is below min_ratio x its straight
    tet's gets its mid-edge nodes put at the edge midpoints (so locally the surface is faceted, as in a
    linear mesh); since the neighbours that share those nodes change too, this repeats until none is left.
    A straight tet of positive volume is always valid, so it ends.

    vertices: [N, 3] m; tets10: [M, 10] int, corners positively oriented. Returns (vertices [N, 3] m, a
    copy with the moved nodes, and how many mid-edge nodes were moved).
    """
    v = np.array(vertices, dtype=np.float64)
    t = np.asarray(tets10, dtype=np.int64)
    straight = 6.0 * tet_signed_volumes(v, t[:, :4])
    moved: set[int] = set()
    for _ in range(len(t) + 1):
        bad = np.flatnonzero(quadratic_jacobians(v, t).min(axis=1) < min_ratio * straight)
        if not bad.size:
            return v, len(moved)
        mids = t[bad, 4:].reshape(-1)
        ends = t[bad][:, P2_EDGES].reshape(-1, 2)
        v[mids] = 0.5 * (v[ends[:, 0]] + v[ends[:, 1]])
        moved.update(mids.tolist())
    raise MeshError("straightening folded quadratic tets did not finish")  # not expected: straight = valid


def quadratic_boundary_faces(tets10: np.ndarray) -> np.ndarray:
    """Boundary of a 10-node tet mesh as linear triangles, [4K, 3] int64, outward: each 6-node boundary face
    split into its 4 sub-triangles (corner, edge, edge nodes and the middle one), all oriented like the face.

    tets10: [M, 10] int, corners positively oriented, edge nodes in P2_EDGES order.
    """
    t = np.asarray(tets10, dtype=np.int64)
    faces, keys = _face_keys(t[:, :4])
    _, face_id, face_count = _unique_rows(keys, int(t.max()) + 1)
    on = np.flatnonzero(face_count[face_id] == 1)
    tet, local = on // 4, _TET_FACES[on % 4]  # [K], [K, 3] local corners (i, j, k)
    c = t[tet[:, None], local]  # [K, 3] corner nodes
    i, j, k = local[:, 0], local[:, 1], local[:, 2]
    m_ij, m_jk, m_ki = (t[tet, _EDGE_COLUMN[a, b]] for a, b in ((i, j), (j, k), (k, i)))
    sub = np.stack([
        np.stack([c[:, 0], m_ij, m_ki], axis=1), np.stack([m_ij, c[:, 1], m_jk], axis=1),
        np.stack([m_ki, m_jk, c[:, 2]], axis=1), np.stack([m_ij, m_jk, m_ki], axis=1),
    ], axis=1)
    return sub.reshape(-1, 3)


def point_triangle_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Euclidean distance from each point to its triangle, [Q] m. points, a, b, c: [Q, 3] m (row-paired)."""
    ab, ac, ap = b - a, c - a, points - a
    d00 = (ab * ab).sum(1)
    d01 = (ab * ac).sum(1)
    d11 = (ac * ac).sum(1)
    d20 = (ap * ab).sum(1)
    d21 = (ap * ac).sum(1)
    denom = d00 * d11 - d01 * d01
    ok = denom > 1e-30 * np.maximum(d00 * d11, 1e-300)  # non-degenerate triangle
    safe = np.where(ok, denom, 1.0)
    bv = (d11 * d20 - d01 * d21) / safe
    bw = (d00 * d21 - d01 * d20) / safe
    inside = ok & (bv >= 0) & (bw >= 0) & (bv + bw <= 1)
    # Projection inside the triangle: the plane distance is the answer; otherwise the closest point is on an
    # edge, so the minimum over the three segments is exact.
    n = np.cross(ab, ac)
    plane = np.abs((ap * n).sum(1)) / np.sqrt(np.where(ok, (n * n).sum(1), 1.0))

    def seg(p: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
        e = s1 - s0
        ee = np.maximum((e * e).sum(1), 1e-300)
        tpar = np.clip(((p - s0) * e).sum(1) / ee, 0.0, 1.0)
        return np.linalg.norm(p - (s0 + tpar[:, None] * e), axis=1)

    edge = np.minimum(np.minimum(seg(points, a, b), seg(points, b, c)), seg(points, c, a))
    return np.where(inside, plane, edge)


def distance_to_triangles(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact unsigned distance from each point to a triangle soup, [P] m.

    points: [P, 3] m; vertices: [V, 3] m; faces: [F, 3] int. Uses a k-d tree over triangle centroids to prune
    candidates; the pruning is conservative, so the result equals the brute-force minimum.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]  # [F, 3, 3]
    centroid = tri.mean(axis=1)
    rho_max = float(np.linalg.norm(tri - centroid[:, None, :], axis=2).max())
    tree = cKDTree(centroid)
    _, nearest = tree.query(pts, k=1)
    upper = point_triangle_distance(pts, *(tri[nearest, i] for i in range(3)))
    # The closest triangle's centroid is within (true distance + its radius) <= upper + rho_max.
    out = np.empty(len(pts))
    for start in range(0, len(pts), 2000):  # chunks bound memory when candidates are many (coarse meshes)
        sl = slice(start, start + 2000)
        cand = tree.query_ball_point(pts[sl], upper[sl] + rho_max + 1e-12)
        counts = np.fromiter((len(cs) for cs in cand), dtype=np.int64, count=len(cand))
        tri_idx = np.fromiter(itertools.chain.from_iterable(cand), dtype=np.int64, count=int(counts.sum()))
        pt_idx = np.repeat(np.arange(len(cand)), counts)
        d = point_triangle_distance(pts[sl][pt_idx], *(tri[tri_idx, i] for i in range(3)))
        out[sl] = np.minimum.reduceat(d, np.concatenate([[0], np.cumsum(counts)[:-1]]))
    return out


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class FingerMesh:
    """A validated tetrahedral mesh of one finger, finger frame (y along the finger, base at y = 0): linear
    (4-node) tets, or quadratic (10-node) ones (`order` 2, `FingerMesh.from_quadratic`).

    Arrays are read-only because meshes are cached and shared; copy before modifying.

    Attributes:
        vertices: [N, 3] float64, m. For a quadratic mesh the corner nodes come first (the linear mesh of
            the same tets), then the mid-edge nodes.
        tets: [M, 4] int64, positively oriented (det[v1 - v0, v2 - v0, v3 - v0] > 0); for a quadratic mesh
            the corner tets (validation, point location).
        surface_faces: [K, 3] int64 boundary triangles, outward normals (right-hand rule); for a quadratic
            mesh the 4 sub-triangles of each 6-node boundary face.
        fixed: [N] bool, vertices clamped to the mount.
        quality: {"metric": "radius_ratio", "min": float, "mean": float}; radius ratio 3 r_in / r_circ,
            1 for a regular tet (of the corner tets).
        tets10: None (linear), or [M, 10] int64: the corners (= tets), then the mid-edge nodes of the edges
            P2_EDGES. A mid-edge node may sit off its straight edge (gmsh puts boundary ones on the curved
            surface): the element is isoparametric.
    """

    vertices: np.ndarray
    tets: np.ndarray
    surface_faces: np.ndarray
    fixed: np.ndarray
    quality: dict = field(default_factory=dict)
    tets10: np.ndarray | None = None

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        t = np.asarray(self.tets, dtype=np.int64)
        f = np.asarray(self.surface_faces, dtype=np.int64)
        fx = np.asarray(self.fixed, dtype=bool)
        if v.ndim != 2 or v.shape[1] != 3:
            raise MeshError(f"FingerMesh.vertices must be [N, 3], got {v.shape}")
        if t.ndim != 2 or t.shape[1] != 4:
            raise MeshError(f"FingerMesh.tets must be [M, 4], got {t.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise MeshError(f"FingerMesh.surface_faces must be [K, 3], got {f.shape}")
        if fx.shape != (v.shape[0],):
            raise MeshError(f"FingerMesh.fixed must be [N] = [{v.shape[0]}] bool, got {fx.shape}")
        for name, arr in (("vertices", v), ("tets", t), ("surface_faces", f), ("fixed", fx)):
            object.__setattr__(self, name, _readonly(arr))
        if self.tets10 is not None:
            t10 = np.asarray(self.tets10, dtype=np.int64)
            if t10.shape != (t.shape[0], 10) or not np.array_equal(t10[:, :4], t):
                raise MeshError(f"FingerMesh.tets10 must be [M, 10] = [{t.shape[0]}, 10] with tets as its "
                                f"first 4 columns, got {t10.shape}")
            object.__setattr__(self, "tets10", _readonly(t10))

    @property
    def order(self) -> int:
        """1 for linear tets, 2 for quadratic (10-node) ones."""
        return 1 if self.tets10 is None else 2

    @property
    def elements(self) -> np.ndarray:
        """The FEM connectivity: tets [M, 4] (linear) or tets10 [M, 10] (quadratic)."""
        return self.tets if self.tets10 is None else self.tets10

    @classmethod
    def from_quadratic(
        cls, vertices: np.ndarray, tets10: np.ndarray, fixed: np.ndarray | None = None, *, name: str = "mesh"
    ) -> FingerMesh:
        """Validate and build a quadratic FingerMesh.

        vertices: [N, 3] m; tets10: [M, 10] int (corners, then the mid-edge nodes in P2_EDGES order; tets of
        either orientation); fixed: [N] bool over the INPUT vertices (None: nothing fixed). The corner tets
        go through `validate_mesh`; every element must have a positive Jacobian at its quadrature points.
        Unreferenced vertices are dropped and the rest renumbered, corners first.
        """
        from kinesoft.sim.energy import precompute_quadratic  # the quadrature lives with the FEM kernels

        v_in = np.asarray(vertices, dtype=np.float64)
        t10 = np.asarray(tets10)
        if t10.ndim != 2 or t10.shape[1] != 10:
            raise MeshError(f"{name}: quadratic tets must have shape [M, 10], got {t10.shape}")
        t10 = t10.astype(np.int64)
        if t10.size and (t10.min() < 0 or t10.max() >= len(v_in)):
            raise MeshError(f"{name}: a quadratic tet references a vertex index outside [0, {len(v_in)})")
        # Orient first (swap corners 1 and 2 with their edges) so that validate_mesh reorders nothing.
        negative = tet_signed_volumes(v_in, t10[:, :4]) < 0
        if negative.any():
            t10 = t10.copy()
            t10[negative] = t10[negative][:, [0, 2, 1, 3, 5, 4, 6, 7, 9, 8]]
        _, t4, kept = validate_mesh(v_in, t10[:, :4], name=name)
        mids = np.unique(t10[:, 4:])
        if np.isin(mids, kept).any():
            raise MeshError(f"{name}: a node is both a corner and a mid-edge node of quadratic tets")
        order = np.concatenate([kept, mids])
        new = np.full(len(v_in), -1, dtype=np.int64)
        new[order] = np.arange(len(order))
        t10 = new[t10]
        if not np.array_equal(t10[:, :4], t4):
            raise MeshError(f"{name}: corner renumbering disagrees with validate_mesh")  # not expected
        # Two tets sharing an edge must share its mid-edge node.
        edges = np.sort(t10[:, P2_EDGES], axis=2).reshape(-1, 2)
        first, inverse, _ = _unique_rows(edges, len(order))
        mid_of = t10[:, 4:].reshape(-1)
        if not np.array_equal(mid_of, mid_of[first][inverse]):
            raise MeshError(f"{name}: tets sharing an edge have different mid-edge nodes")
        v = v_in[order]
        try:
            precompute_quadratic(v, t10)
        except ValueError as err:
            raise MeshError(f"{name}: {err}") from None
        if fixed is None:
            fx = np.zeros(len(v), dtype=bool)
        else:
            fixed = np.asarray(fixed, dtype=bool)
            if fixed.shape != (len(v_in),):
                raise MeshError(f"{name}: fixed mask must have one entry per input vertex, got {fixed.shape}")
            fx = fixed[order]
        q = tet_radius_ratio(v, t4)
        quality = {"metric": "radius_ratio", "min": float(q.min()), "mean": float(q.mean())}
        return cls(vertices=v, tets=t4, surface_faces=quadratic_boundary_faces(t10), fixed=fx,
                   quality=quality, tets10=t10)

    @classmethod
    def from_arrays(
        cls, vertices: np.ndarray, tets: np.ndarray, fixed: np.ndarray | None = None, *, name: str = "mesh"
    ) -> FingerMesh:
        """Validate (see `validate_mesh`) and build a FingerMesh.

        vertices: [N, 3] m; tets: [M, 4] int; fixed: [N] bool over the INPUT vertices (None: nothing fixed).
        Unreferenced vertices are dropped, so the result may have fewer vertices than the input.
        """
        v, t, kept = validate_mesh(vertices, tets, name=name)
        if fixed is None:
            fx = np.zeros(len(v), dtype=bool)
        else:
            fixed = np.asarray(fixed, dtype=bool)
            if fixed.shape != (np.asarray(vertices).shape[0],):
                raise MeshError(f"{name}: fixed mask must have one entry per input vertex, got {fixed.shape}")
            fx = fixed[kept]
        q = tet_radius_ratio(v, t)
        quality = {"metric": "radius_ratio", "min": float(q.min()), "mean": float(q.mean())}
        return cls(vertices=v, tets=t, surface_faces=boundary_faces(t), fixed=fx, quality=quality)

    @property
    def n_vertices(self) -> int:
        """N, number of vertices."""
        return int(self.vertices.shape[0])

    @property
    def n_tets(self) -> int:
        """M, number of tetrahedra."""
        return int(self.tets.shape[0])

    @cached_property
    def surface_vertices(self) -> np.ndarray:
        """Sorted indices of the vertices on the boundary surface, [K'] int64."""
        return _readonly(np.unique(self.surface_faces))

    @cached_property
    def tet_volumes(self) -> np.ndarray:
        """Volume of each tet, [M] m^3 (all > 0)."""
        return _readonly(tet_signed_volumes(self.vertices, self.tets))

    @property
    def volume(self) -> float:
        """Total volume, m^3."""
        return float(self.tet_volumes.sum())

    @cached_property
    def _locator(self) -> tuple[cKDTree, np.ndarray, np.ndarray, np.ndarray]:
        # Per tet: k-d tree over centroids, base vertex v0 [M, 3], inverse edge matrix [M, 3, 3] mapping
        # (p - v0) to barycentrics (l1, l2, l3), and the 4 heights [M, 4] that turn a negative barycentric
        # into a distance outside the corresponding face.
        p = self.vertices[self.tets]  # [M, 4, 3]
        edges = np.transpose(p[:, 1:] - p[:, :1], (0, 2, 1))  # columns v1-v0, v2-v0, v3-v0
        inv = np.linalg.inv(edges)
        vol = self.tet_volumes
        face_area = np.empty((len(p), 4))
        for i in range(4):
            others = [k for k in range(4) if k != i]
            a, b, c = (p[:, k] for k in others)
            face_area[:, i] = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        heights = 3.0 * vol[:, None] / face_area
        return cKDTree(p.mean(axis=1)), p[:, 0], inv, heights

    def _bary(self, pts: np.ndarray, cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Barycentrics [..., 4] of pts [..., 3] in tets cand [...], and the distance outside each tet
        [...] m. For a quadratic mesh the barycentrics are the reference coordinates of the curved
        (isoparametric) tet, sum_a p2_shape(bary)_a x_a = pts, found by Newton from the straight tet's."""
        _, v0, inv, heights = self._locator
        l123 = np.einsum("...ij,...j->...i", inv[cand], pts - v0[cand])
        if self.tets10 is not None:
            l123 = self._p2_reference(pts, cand, l123)
        bary = np.concatenate([1.0 - l123.sum(-1, keepdims=True), l123], axis=-1)
        outside = np.max(-bary * heights[cand], axis=-1)  # <= 0 inside; else distance past the worst face
        return bary, np.where(np.isfinite(outside), outside, np.inf)

    def _p2_reference(self, pts: np.ndarray, cand: np.ndarray, xi: np.ndarray) -> np.ndarray:
        """Newton on x(xi) = pts in the curved tets cand [...], from xi [..., 3]; returns xi [..., 3] (NaN
        where it fails). A few steps suffice: the map is a mild quadratic perturbation of the straight one."""
        nodes = self.vertices[self.tets10[cand]]  # [..., 10, 3]
        with np.errstate(all="ignore"):
            for _ in range(8):
                lam = np.concatenate([1.0 - xi.sum(-1, keepdims=True), xi], axis=-1)
                r = np.einsum("...a,...ad->...d", p2_shape(lam), nodes) - pts
                jac = np.einsum("...ad,...ak->...dk", nodes, p2_shape_derivatives(lam))
                det = np.linalg.det(jac)
                ok = np.abs(det) > 1e-30
                jac = np.where(ok[..., None, None], jac, np.eye(3))
                step = np.linalg.solve(jac, r[..., None])[..., 0]
                xi = np.where(ok[..., None], xi - np.clip(step, -1.0, 1.0), np.nan)
        return xi

    def locate(self, points: np.ndarray, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
        """Barycentric embedding of points in the mesh.

        Args:
            points: [P, 3] m, finger frame.
            tol: m; points at most this far outside the mesh are accepted and snapped onto it (barycentrics
                clamped to >= 0 and renormalised).

        Returns:
            (tet [P] int64, bary [P, 4] float64) with points ~= sum_i bary[:, i] * vertices[tets[tet, i]]
            (linear mesh), or points ~= sum_a p2_shape(bary)[:, a] * vertices[tets10[tet, a]] (quadratic mesh:
            bary are then the reference coordinates in the curved tet; see `embed`).

        Raises:
            ValueError naming the first point that lies outside the mesh.
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"locate: points must have shape [P, 3], got {pts.shape}")
        if not np.isfinite(pts).all():
            i = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
            raise ValueError(f"locate: point {i} has non-finite coordinates {pts[i].tolist()}")
        if len(pts) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros((0, 4))
        tree = self._locator[0]
        k = min(8, self.n_tets)
        _, cand = tree.query(pts, k=k)
        cand = cand.reshape(len(pts), k)
        bary, outside = self._bary(pts[:, None, :], cand)
        best = np.argmin(outside, axis=1)
        rows = np.arange(len(pts))
        tet, bary, outside = cand[rows, best], bary[rows, best], outside[rows, best]
        # Nearest centroids usually contain the point; for the rest (big neighbouring tets) check every tet.
        for i in np.flatnonzero(outside > tol):
            all_tets = np.arange(self.n_tets)
            if self.tets10 is not None:
                # The curved tets' Newton only on the 64 tets whose straight versions are nearest the point
                # (a curved tet is within its edge nodes' offsets of its straight one).
                _, v0, inv, heights = self._locator
                l123 = np.einsum("mij,mj->mi", inv, pts[i] - v0)
                lin = np.concatenate([1.0 - l123.sum(-1, keepdims=True), l123], axis=-1)
                near = np.max(-lin * heights, axis=-1)
                all_tets = np.argsort(near, kind="stable")[: min(64, self.n_tets)]
            b_all, o_all = self._bary(np.broadcast_to(pts[i], (len(all_tets), 3)), all_tets)
            j = int(np.argmin(o_all))
            tet[i], bary[i], outside[i] = all_tets[j], b_all[j], o_all[j]
        if (outside > tol).any():
            i = int(np.flatnonzero(outside > tol)[0])
            raise ValueError(
                f"locate: point {i} at {pts[i].tolist()} m lies outside the mesh (about {outside[i]:.3g} m "
                f"beyond the nearest tet face; tolerance {tol:g} m)"
            )
        bary = np.clip(bary, 0.0, None)
        bary /= bary.sum(axis=1, keepdims=True)
        return tet.astype(np.int64), bary

    def embed(self, points: np.ndarray, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
        """Points as fixed combinations of mesh vertices: points ~= sum_j weight[:, j] * vertices[nodes[:, j]].

        points: [P, 3] m; tol: m, as in `locate`. Returns (nodes [P, D] int64, weight [P, D] float64): D = 4
        barycentric weights of the containing tet (linear mesh), or D = 10 quadratic shape-function values
        p2_shape (quadratic mesh; some weights negative). Raises ValueError as `locate` does.
        """
        tet, bary = self.locate(points, tol=tol)
        if self.tets10 is None:
            return self.tets[tet], bary
        return np.asarray(self.tets10[tet]), p2_shape(bary)

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance from each point to the boundary surface, [P] m. points: [P, 3] m."""
        return distance_to_triangles(points, self.vertices, self.surface_faces)
