"""Tetrahedral meshing of a finger design (gmsh, OCC kernel), with an in-process cache.

`mesh_finger(design)` is the one entry point everything downstream uses: for a profile design it meshes the
body with gmsh, for a `FingerDesign.from_mesh` design it returns the user's mesh. Both go through the same
validation (`validate_mesh`) and the same check that every tendon and sensor point lies inside the mesh.
"""

from __future__ import annotations

import math
import signal
import threading
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
from scipy.spatial import cKDTree

from .design import FingerDesign
from .profile import FingerProfile
from .tetmesh import P2_EDGES, FingerMesh, MeshError, add_midedge_nodes, straighten_folded

# Default element size for the body, m. 3.7 mm gives 1601 vertices for MOE (target 1.5-2.5k: enough for
# bending, small enough that a Newton step stays cheap: one warm-started trajectory sample costs ~81 ms of
# one core here against ~100 ms at 3.5 mm / 1824 vertices, which is what reaches 20 samples/s on 2 cores).
# The fully clamped flange has no free DOFs, so it is
# meshed coarser (FLANGE_SIZE_FACTOR x) to spend the vertex budget on the body.
DEFAULT_ELEMENT_SIZE = 3.7e-3
# Default for a hollow body (the published MOE shell, 4.25 mm wall), m, from the convergence study
# (scripts/convergence_hollow.py, docs/convergence.md): the coarsest size with two tets through the wall.
# Coarser meshes (2.5 mm and up) have about one, lock, and read the tip 5-9 % short; at 2.3 mm (~5.3k
# vertices) the 1 N tendon tip is 2.6 % short of its extrapolated limit and the tendon-side strains 1 %, but
# a side push's tip ~5 % and the small convex-side strains ~20 %: linear tets converge only at first order
# here. Dataset generation costs ~3.5x the solid default per sample (docs/convergence.md). Quadratic tets
# (mesh_finger(..., order=2)) do not lock: at 6 mm every quantity is within 3.2 % of the finest quadratic
# mesh, at about this mesh's cost per sample (docs/convergence.md, "Quadratic tets"). This default is for
# linear tets.
HOLLOW_DEFAULT_ELEMENT_SIZE = 2.3e-3
FLANGE_SIZE_FACTOR = 1.75
# Refuse sizes that would take minutes or mean a unit mistake (a regular tet of edge h has volume h^3/8.5).
MAX_TETS = 2_000_000
# A tendon point closer than this to a boundary entity is embedded in that curve/surface, not the volume
# (gmsh cannot embed a point into a volume on its own boundary).
_ON_BOUNDARY_TOL = 1e-9
# gmsh puts boundary nodes on the CAD surface to ~1e-12 m; the cavity wall is >= 4 mm from the outer skin.
_ON_CAVITY_TOL = 1e-7
# Tendon/sensor points may sit this far outside the faceted mesh surface (e.g. path ends on the base face).
LOCATE_TOLERANCE = 1e-6

_CACHE_SIZE = 32
_cache: OrderedDict[tuple[str, float | None, int], FingerMesh] = OrderedDict()
_cache_lock = threading.Lock()
_gmsh_lock = threading.Lock()  # gmsh is a process-global state machine: one model at a time


def mesh_finger(design: FingerDesign, element_size: float | None = None, order: int = 1) -> FingerMesh:
    """The tetrahedral mesh of a finger design (cached per geometry, element size and order).

    Args:
        design: a FingerDesign. For a user-mesh design (`FingerDesign.from_mesh`) its mesh is returned.
        element_size: target tet edge length in the body, m (None: `default_element_size(design)`:
            DEFAULT_ELEMENT_SIZE, ~1.6k vertices for the solid MOE finger, HOLLOW_DEFAULT_ELEMENT_SIZE for a
            hollow one; the clamped flange is meshed FLANGE_SIZE_FACTOR x coarser). Must be None for a user mesh.
        order: 1 for linear tets (the default), 2 for quadratic (10-node) ones: gmsh's second-order mesh of
            the same linear mesh, its boundary mid-edge nodes on the curved CAD surface (a user mesh gets
            its mid-edge nodes at the straight edges' midpoints). Its vertices include the mid-edge nodes,
            `tets` are the corner tets and `tets10` the 10-node connectivity (see FingerMesh).

    Returns:
        FingerMesh with vertices [N, 3] m, tets [M, 4] (positive), surface_faces [K, 3] (outward), fixed [N]
        bool, quality. A solid body's tendon guide points are mesh nodes; a hollow body's guides sit a fraction
        of a millimetre inside its wall and are embedded barycentrically instead (forcing nodes there would
        force sub-millimetre tets). Arrays are read-only (the object is shared).

    Raises:
        ValueError naming the problem: bad element size, a tendon/sensor point outside the body, an empty
        clamped region, or a degenerate user mesh.
    """
    if not isinstance(design, FingerDesign):
        raise TypeError(f"mesh_finger needs a FingerDesign, got {type(design).__name__}")
    if order not in (1, 2):
        raise ValueError(f"order must be 1 (linear tets) or 2 (quadratic), got {order!r}")
    if design.user_mesh is not None:
        if element_size is not None:
            raise ValueError("element_size does not apply to a user-supplied mesh (FingerDesign.from_mesh)")
        h = None
    else:
        h = default_element_size(design) if element_size is None else float(element_size)
        _check_element_size(design.profile, h)
    key = (design.geometry_hash, h, int(order))
    with _cache_lock:
        if key in _cache:
            _cache.move_to_end(key)
            return _cache[key]
    mesh = _build(design, h, int(order))
    with _cache_lock:
        _cache[key] = mesh
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return mesh


def default_element_size(design: FingerDesign) -> float | None:
    """The element size (m) `mesh_finger(design)` uses: HOLLOW_DEFAULT_ELEMENT_SIZE for a hollow profile,
    DEFAULT_ELEMENT_SIZE for a solid one, None for a user mesh."""
    if design.profile is None:
        return None
    return HOLLOW_DEFAULT_ELEMENT_SIZE if design.profile.is_hollow else DEFAULT_ELEMENT_SIZE


def outer_surface_faces(design: FingerDesign, mesh: FingerMesh) -> np.ndarray:
    """The boundary faces a camera can see and a hand can press, [K', 3] int64 (outward): all of
    `mesh.surface_faces` except those on a hollow profile's cavity wall (the bore included), whose three
    vertices (a quadratic mesh: the three corners of their 6-node face) lie on the cavity surface. For a
    solid or user-mesh design, `mesh.surface_faces` itself."""
    faces = np.asarray(mesh.surface_faces)
    if design.profile is None or design.profile.cavity is None:
        return faces
    d = design.profile.cavity.signed_distance(mesh.vertices, design.profile.flange_height)
    on_cavity = np.abs(d) < _ON_CAVITY_TOL
    if getattr(mesh, "order", 1) == 2:
        # Judge each 6-node face by its 3 corners (always on the CAD surface; a mid-edge node may have been
        # straightened off it) and keep or drop its 4 sub-triangles together (quadratic_boundary_faces order).
        groups = faces.reshape(-1, 4, 3)
        corners = np.stack([groups[:, 0, 0], groups[:, 1, 1], groups[:, 2, 2]], axis=1)
        return groups[~on_cavity[corners].all(axis=1)].reshape(-1, 3)
    return faces[~on_cavity[faces].all(axis=1)]


def clear_mesh_cache() -> None:
    """Forget all cached meshes (e.g. to time meshing)."""
    with _cache_lock:
        _cache.clear()


def _check_element_size(profile: FingerProfile, h: float) -> None:
    if not (math.isfinite(h) and h > 0):
        raise ValueError(f"element_size must be a finite length > 0 m, got {h!r}")
    if h > 1.5 * profile.tip_radius:
        # Coarser elements cannot follow the fingertip (gmsh then drops embedded tendon points); a value of
        # a few units usually means millimetres were passed.
        raise ValueError(
            f"element_size {h} m is too coarse for this finger (at most 1.5 x tip radius = "
            f"{1.5 * profile.tip_radius:.4g} m); element_size is in metres"
        )
    estimate = profile.volume / (h**3 / (6.0 * math.sqrt(2.0)))
    if estimate > MAX_TETS:
        raise ValueError(
            f"element_size {h} m would give ~{estimate:.2g} tets (limit {MAX_TETS:.0e}); use a larger one"
        )


def _build(design: FingerDesign, h: float | None, order: int = 1) -> FingerMesh:
    if design.user_mesh is not None:
        raw_vertices, raw_tets = design.user_mesh.vertices, design.user_mesh.tets
        fixed = design.fixed_mask(raw_vertices)
        if order == 2:
            raw_vertices, raw_tets = add_midedge_nodes(raw_vertices, raw_tets)
            n0 = len(fixed)  # a mid-edge node is clamped when both its corners are
            ends = raw_tets[:, :4][:, P2_EDGES]  # [M, 6, 2]
            mid_fixed = np.zeros(len(raw_vertices), dtype=bool)
            mid_fixed[raw_tets[:, 4:]] = fixed[ends].all(axis=2)
            fixed = np.concatenate([fixed, mid_fixed[n0:]])
    else:
        guide_points = np.concatenate(design.tendons, axis=0)
        _check_points_in_profile(design, guide_points)
        embed = guide_points if not design.profile.is_hollow else np.zeros((0, 3))
        raw_vertices, raw_tets = _gmsh_mesh(design.profile, embed, h, FLANGE_SIZE_FACTOR * h, order)
        _check_guide_points_are_nodes(raw_vertices[np.unique(raw_tets[:, :4])], embed, h)
        if order == 2:
            raw_vertices, _ = straighten_folded(raw_vertices, raw_tets)
        fixed = design.fixed_mask(raw_vertices)
    # from_arrays / from_quadratic validate (both paths alike) and drop gmsh's unused geometry points. The
    # y-threshold mask can be evaluated on the raw vertices; index masks refer to a user mesh, which is
    # already clean.
    if order == 2:
        mesh = FingerMesh.from_quadratic(raw_vertices, raw_tets, fixed, name="finger mesh")
    else:
        mesh = FingerMesh.from_arrays(raw_vertices, raw_tets, fixed, name="finger mesh")
    if not mesh.fixed.any():
        v = mesh.vertices
        raise ValueError(
            f"the clamped region selects no vertex (fixed_y_max={design.fixed_y_max} m, "
            f"mesh y range {v[:, 1].min():.4g}..{v[:, 1].max():.4g} m)"
        )
    for kind, paths in (("tendon", design.tendons), ("sensor", design.sensors)):
        for i, path in enumerate(paths):
            try:
                mesh.locate(path, tol=LOCATE_TOLERANCE)
            except ValueError as err:
                raise ValueError(f"{kind} {i} is not inside the finger mesh: {err}") from None
    return mesh


def _check_points_in_profile(design: FingerDesign, points: np.ndarray) -> None:
    # Fail before meshing, with the offending point named, rather than with an obscure gmsh error.
    d = design.profile.signed_distance(points)
    if (d > _ON_BOUNDARY_TOL).any():
        i = int(np.argmax(d))
        raise ValueError(
            f"tendon guide point {points[i].tolist()} m lies {d[i]:.3g} m outside the finger body"
        )


def _check_guide_points_are_nodes(vertices: np.ndarray, guide_points: np.ndarray, h: float) -> None:
    # gmsh silently skips an embedded point it cannot insert (seen at element sizes near the tip radius).
    if len(guide_points) == 0:
        return
    dist, _ = cKDTree(vertices).query(guide_points)
    if dist.max() > _ON_BOUNDARY_TOL:
        i = int(np.argmax(dist))
        raise MeshError(
            f"gmsh did not make tendon guide point {guide_points[i].tolist()} m a mesh node at element_size "
            f"{h} m (nearest node {dist[i]:.3g} m away); use a smaller element_size"
        )


def _restore_sigpipe(previous: object) -> None:
    """Put back the SIGPIPE disposition gmsh.initialize resets to the default (terminate the process).

    Python ignores SIGPIPE, so a write to a closed socket raises BrokenPipeError; after gmsh had run, the same write
    killed the whole process instead: a browser tab closing on `kinesoft view`'s viser server, or a test suite
    whose websocket client hung up (make reported "Broken pipe"). Off the main thread signal.signal refuses, and
    the disposition is per process, so libc's signal() sets it there."""
    if not hasattr(signal, "SIGPIPE") or previous is None:
        return
    try:
        signal.signal(signal.SIGPIPE, previous)
    except ValueError:  # not the main thread
        if previous is signal.SIG_IGN:
            import ctypes

            libc = ctypes.CDLL(None)
            libc.signal.restype = ctypes.c_void_p
            libc.signal(int(signal.SIGPIPE), ctypes.c_void_p(1))  # SIG_IGN


@contextmanager
def _gmsh_session() -> Iterator[None]:
    """A private gmsh model; initialises (and finalises) gmsh unless someone else already did, in which case
    the options we touch and their current model are restored afterwards."""
    import gmsh  # imported lazily: importing kinesoft.hand should not load the gmsh shared library

    with _gmsh_lock:
        owner = not gmsh.isInitialized()
        if owner:
            # interruptible=False: gmsh would otherwise install a SIGINT handler, which fails off the main
            # thread. gmsh then resets SIGPIPE to terminate the process: restore Python's (ignore).
            pipe = signal.getsignal(signal.SIGPIPE) if hasattr(signal, "SIGPIPE") else None
            gmsh.initialize(readConfigFiles=False, interruptible=False)
            _restore_sigpipe(pipe)
        saved: dict[str, float] = {}
        previous_model = None if owner else gmsh.model.getCurrent()
        options = {
            "General.Terminal": 0,  # quiet
            "General.Verbosity": 0,
            "General.NumThreads": 1,  # deterministic: multithreaded meshing may reorder nodes
            "Mesh.Algorithm": 6,  # Frontal-Delaunay surfaces
            "Mesh.Algorithm3D": 1,  # Delaunay volumes
            "Mesh.Optimize": 1,
            "Mesh.MeshSizeExtendFromBoundary": 0,  # the size field alone decides sizes
            "Mesh.MeshSizeFromPoints": 0,
            "Mesh.MeshSizeFromCurvature": 0,
        }
        try:
            for name, value in options.items():
                saved[name] = gmsh.option.getNumber(name)
                gmsh.option.setNumber(name, value)
            gmsh.model.add("kinesoft_finger")
            yield
        finally:
            if owner:
                gmsh.finalize()
            else:
                gmsh.model.remove()
                for name, value in saved.items():
                    gmsh.option.setNumber(name, value)
                if previous_model:
                    gmsh.model.setCurrent(previous_model)


# gmsh's 10-node tet (element type 11) lists its mid-edge nodes on edges 0-1, 1-2, 2-0, 3-0, 3-2, 3-1
# (gmsh reference manual, node ordering); these are the columns of our P2_EDGES order (01, 02, 03, 12, 13, 23).
_GMSH_TET10_TO_P2 = np.array([0, 1, 2, 3, 4, 6, 7, 5, 9, 8])


def _gmsh_mesh(
    profile: FingerProfile, guide_points: np.ndarray, h: float, h_flange: float, order: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Mesh the body; returns raw (vertices [N, 3] m, tets [M, 4], or [M, 10] for order 2) incl. unused
    geometry points."""
    import gmsh

    with _gmsh_session():
        occ = gmsh.model.occ
        rf, hf, r0, rt, yc = (
            profile.flange_radius,
            profile.flange_height,
            profile.base_radius,
            profile.tip_radius,
            profile.tip_center_y,
        )
        flange = occ.addCylinder(0, 0, 0, 0, hf, 0, rf)
        cone = occ.addCone(0, hf, 0, 0, yc - hf, 0, r0, rt)
        # OCC spheres are built about z: keep the z >= 0 half, turn +z onto +y, move it to the tip centre.
        tip = occ.addSphere(0, 0, 0, rt, angle1=0.0)
        occ.rotate([(3, tip)], 0, 0, 0, 1, 0, 0, -math.pi / 2)
        occ.translate([(3, tip)], 0, yc, 0)
        fused, _ = occ.fuse([(3, flange)], [(3, cone), (3, tip)])
        if len(fused) != 1:
            raise MeshError(f"gmsh: fusing flange, cone and tip gave {len(fused)} volumes, expected 1")
        volume = fused[0][1]
        if profile.cavity is not None:
            volume = _cut_cavity(volume, profile)
        unique_points = np.unique(guide_points, axis=0)
        point_tags = [occ.addPoint(*map(float, p)) for p in unique_points]
        occ.synchronize()
        if len(unique_points):
            on_boundary = np.abs(profile.signed_distance(unique_points)) <= _ON_BOUNDARY_TOL
            _embed_points(volume, point_tags, unique_points, on_boundary)

        # Body size h above the flange top, growing linearly to h_flange at the base of the clamped flange.
        fields = gmsh.model.mesh.field
        box = fields.add("Box")
        big = 10.0 * profile.apex_y
        for name, value in (
            ("VIn", h),
            ("VOut", h_flange),
            ("XMin", -big),
            ("XMax", big),
            ("ZMin", -big),
            ("ZMax", big),
            ("YMin", hf),
            ("YMax", big),
            ("Thickness", hf),
        ):
            fields.setNumber(box, name, value)
        fields.setAsBackgroundMesh(box)
        gmsh.option.setNumber("Mesh.MeshSizeMax", max(h, h_flange))
        gmsh.model.mesh.generate(3)
        # One more optimisation pass: the first occasionally leaves a sliver near an embedded point
        # (radius ratio ~0.03 at some sizes); the second costs ~20 ms and brings the minimum to ~0.3.
        gmsh.model.mesh.optimize("", niter=3)
        if order == 2:
            # Mid-edge nodes; those on the boundary are placed on the CAD surface (gmsh's default). The
            # linear mesh is the same as for order 1. Curving a thin boundary tet onto the surface can fold
            # it; _build straightens those few (straighten_folded). (gmsh's own high-order optimiser would
            # also move corner nodes, up to 0.27 mm at 8 mm, tendon guide nodes included.)
            gmsh.model.mesh.setOrder(2)

        node_tags, coords, _ = gmsh.model.mesh.getNodes()
        # 4 = 4-node tetrahedron, 11 = 10-node tetrahedron
        _, tet_nodes = gmsh.model.mesh.getElementsByType(4 if order == 1 else 11)
    lookup = np.full(int(node_tags.max()) + 1, -1, dtype=np.int64)
    lookup[node_tags.astype(np.int64)] = np.arange(len(node_tags))
    if order == 1:
        return coords.reshape(-1, 3), lookup[tet_nodes.astype(np.int64)].reshape(-1, 4)
    return coords.reshape(-1, 3), lookup[tet_nodes.astype(np.int64)].reshape(-1, 10)[:, _GMSH_TET10_TO_P2]


def _cut_cavity(volume: int, profile: FingerProfile) -> int:
    """Subtract the profile's cavity (its (r, y) outline revolved about y) from OCC volume `volume`; returns
    the tag of the hollow body."""
    import gmsh

    occ = gmsh.model.occ
    outline = profile.cavity.outline(profile.flange_height)
    # Close the outline along the axis: from the apex down to below the base (the bore opens there).
    closed = [*outline, (0.0, outline[0][1])]
    pts = [occ.addPoint(r, y, 0.0) for r, y in closed]
    lines = [occ.addLine(a, b) for a, b in zip(pts, pts[1:] + pts[:1], strict=True)]
    face = occ.addPlaneSurface([occ.addCurveLoop(lines)])
    revolved = occ.revolve([(2, face)], 0, 0, 0, 0, 1, 0, 2 * math.pi)
    tool = [dt for dt in revolved if dt[0] == 3]
    cut, _ = occ.cut([(3, volume)], tool)
    if len(cut) != 1 or cut[0][0] != 3:
        raise MeshError(f"gmsh: cutting the cavity out of the body gave {cut}, expected one volume")
    return cut[0][1]


def _embed_points(volume: int, point_tags: list[int], points: np.ndarray, on_boundary: np.ndarray) -> None:
    """Make each geometry point a mesh node: embed it in the boundary curve or surface it lies on
    (on_boundary [P] bool, from the analytic profile), else in the volume."""
    import gmsh

    boundary_surfaces = [tag for _, tag in gmsh.model.getBoundary([(3, volume)], oriented=False)]
    boundary_curves = sorted(
        {tag for _, tag in gmsh.model.getBoundary([(2, s) for s in boundary_surfaces], oriented=False)}
    )
    in_volume = [tag for tag, on in zip(point_tags, on_boundary, strict=True) if not on]
    for tag, p in zip(point_tags, points, strict=True):
        if tag in in_volume:
            continue
        host = _boundary_host(p, boundary_curves, boundary_surfaces)
        if host is None:
            raise MeshError(f"gmsh: tendon guide point {p.tolist()} m is on the body surface but on no face")
        gmsh.model.mesh.embed(0, [tag], *host)
    if in_volume:
        gmsh.model.mesh.embed(0, in_volume, 3, volume)


def _boundary_host(p: np.ndarray, curves: list[int], surfaces: list[int]) -> tuple[int, int] | None:
    """(dim, tag) of the first boundary curve, else surface, that contains point p [3] m."""
    import gmsh

    for dim, entities in ((1, curves), (2, surfaces)):
        for entity in entities:
            # getClosestPoint projects onto the untrimmed curve/surface (e.g. an infinite plane), so also
            # ask whether the point is inside the trimmed entity.
            try:
                closest, _ = gmsh.model.getClosestPoint(dim, entity, p.tolist())
            except Exception:  # gmsh raises bare Exception, e.g. for degenerate (zero-length) seam curves
                continue
            if np.linalg.norm(np.asarray(closest) - p) < _ON_BOUNDARY_TOL and gmsh.model.isInside(
                dim, entity, p.tolist()
            ):
                return dim, entity
    return None
