"""Tests for kinesoft.hand: materials, finger/hand designs, meshing, mesh validation, reference geometry."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import meshio
import numpy as np
import pytest
from scipy.spatial import cKDTree

from kinesoft.hand import (
    DEFAULT_ELEMENT_SIZE,
    HOLLOW_DEFAULT_ELEMENT_SIZE,
    MOE_DEFAULT_VARIANT,
    MOE_VARIANTS,
    FingerCavity,
    FingerDesign,
    FingerMesh,
    FingerProfile,
    HandDesign,
    Material,
    MaterialRange,
    MeshError,
    MountPose,
    clear_mesh_cache,
    default_element_size,
    distance_to_triangles,
    mesh_finger,
    moe_tendons,
    outer_surface_faces,
    validate_mesh,
)
from kinesoft.hand.profile import MOE_HOLLOW_GUIDE_OFFSET
from kinesoft.hand.tetmesh import point_triangle_distance

MM = 1e-3
REFERENCE = Path(__file__).parents[2] / "shared/reference/moe"
REFERENCE_STL = REFERENCE / "Finger_with_Tip.stl"


@pytest.fixture(scope="module")
def moe() -> FingerDesign:
    """The solid MOE finger (`FingerDesign()`), whose layout most tests below pin; the default is hollow."""
    return FingerDesign.moe("solid")


@pytest.fixture(scope="module")
def mesh(moe: FingerDesign) -> FingerMesh:
    return mesh_finger(moe)


def densify(polyline: np.ndarray, step: float = 0.05 * MM) -> np.ndarray:
    """Points every <= step along a polyline [K, 3] -> [Q, 3]."""
    pieces = []
    for a, b in zip(polyline[:-1], polyline[1:], strict=True):
        n = max(2, math.ceil(np.linalg.norm(b - a) / step) + 1)
        pieces.append(a + (b - a) * np.linspace(0.0, 1.0, n)[:, None])
    return np.concatenate(pieces)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int) -> np.ndarray:
    """n area-uniform random points on a triangle surface plus all its vertices, [n + V', 3]."""
    rng = np.random.default_rng(seed)
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(faces), size=n, p=area / area.sum())
    u = rng.random((n, 2))
    u[u.sum(1) > 1] = 1 - u[u.sum(1) > 1]
    t = tri[pick]
    pts = t[:, 0] + u[:, :1] * (t[:, 1] - t[:, 0]) + u[:, 1:] * (t[:, 2] - t[:, 0])
    return np.vstack([pts, vertices[np.unique(faces)]])


def read_reference_stl() -> tuple[np.ndarray, np.ndarray]:
    if not REFERENCE_STL.is_file():
        pytest.skip(f"reference geometry not present: {REFERENCE_STL}")
    with warnings.catch_warnings():  # meshio's binary-STL size probe overflows harmlessly on ASCII files
        warnings.simplefilter("ignore", RuntimeWarning)
        ref = meshio.read(REFERENCE_STL)
    return ref.points * MM, ref.cells_dict["triangle"]


# --- materials ------------------------------------------------------------------------------------------
def test_material_defaults_and_lame() -> None:
    m = Material()
    assert (m.youngs_modulus, m.poisson_ratio, m.density) == (0.17e6, 0.45, 1070.0)
    mu, lam = m.lame()
    assert mu == pytest.approx(0.17e6 / 2.9)
    assert lam == pytest.approx(0.17e6 * 0.45 / (1.45 * 0.1))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"youngs_modulus": 0.0}, "youngs_modulus"),
        ({"youngs_modulus": float("nan")}, "youngs_modulus"),
        ({"poisson_ratio": 0.5}, "poisson_ratio"),
        ({"poisson_ratio": -0.1}, "poisson_ratio"),
        ({"density": -1.0}, "density"),
    ],
)
def test_material_rejects_bad_values(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Material(**kwargs)


def test_material_presets() -> None:
    assert Material.preset("dragon_skin_10").youngs_modulus == pytest.approx(3 * 56e3)
    assert Material.preset("Dragon Skin 30").youngs_modulus == pytest.approx(3 * 223e3)
    assert Material.preset("Ecoflex 00-30").youngs_modulus == pytest.approx(3 * 16e3)
    assert Material.preset("ecoflex-00-50").youngs_modulus == pytest.approx(3 * 22e3)
    assert Material.preset("dragon_skin_20").youngs_modulus == pytest.approx(3 * 160e3)
    with pytest.raises(ValueError, match="known presets: dragon_skin_10"):
        Material.preset("sorta_soft")


def test_material_range_sampling_is_seeded_and_in_range() -> None:
    r = MaterialRange()
    a = [r.sample(np.random.default_rng(7)) for _ in range(2)]
    assert a[0] == a[1]
    for m in (r.sample(np.random.default_rng(s)) for s in range(50)):
        assert 0.12e6 <= m.youngs_modulus <= 0.25e6
        assert 0.42 <= m.poisson_ratio <= 0.47
        assert 1050 <= m.density <= 1100
    assert MaterialRange.from_dict(r.to_dict()) == r
    with pytest.raises(ValueError, match="low <= high"):
        MaterialRange(youngs_modulus=(2e5, 1e5))
    with pytest.raises(ValueError, match="poisson_ratio"):
        MaterialRange(poisson_ratio=(0.4, 0.5))
    with pytest.raises(TypeError, match="Generator"):
        r.sample(7)


# --- finger design --------------------------------------------------------------------------------------
def test_moe_design_layout(moe: FingerDesign) -> None:
    assert FingerDesign() == moe
    assert (moe.n_tendons, moe.n_sensors, moe.n_servos) == (4, 4, 2)
    assert moe.servo_pairs == ((0, 2), (1, 3))
    assert moe.pulley_radius == 0.008 and moe.servo_limit == 1.5
    assert moe.profile.apex_y == pytest.approx(122.75 * MM)
    # Tendon 0 along +z, tendon 1 along +x (azimuth a -> (r sin a, y, r cos a)).
    np.testing.assert_allclose(moe.tendons[0][0], [0, 0, 12 * MM])
    np.testing.assert_allclose(moe.tendons[1][-1], [5.75 * MM, 95 * MM, 0], atol=1e-15)
    for t in moe.tendons:
        assert t.shape == (21, 3)
        np.testing.assert_allclose(np.diff(t[:, 1]), 4.75 * MM)
    with pytest.raises(ValueError, match="read-only"):
        moe.tendons[0][0, 0] = 1.0


def test_profile_signed_distance() -> None:
    p = FingerProfile()
    pts = np.array([[0, 50 * MM, 0], [0, -1 * MM, 0], [0, 122.75 * MM, 0], [29.46 * MM, 3 * MM, 0]])
    d = p.signed_distance(pts)
    assert d[0] == pytest.approx(-float(p.cone_radius(50 * MM)) / math.sqrt(1 + p.taper**2))
    np.testing.assert_allclose(d[1:], [1 * MM, 0, 0], atol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"servo_pairs": ((0, 4),)}, "names tendon 4"),
        ({"servo_pairs": ((0, 2), (2, 3))}, "more than one servo"),
        ({"servo_pairs": ((1, 1),)}, "two different"),
        ({"pulley_radius": -0.008}, "pulley_radius"),
        ({"servo_limit": 0.0}, "servo_limit"),
        ({"tendons": (np.zeros((1, 3)),)}, r"tendons\[0\]"),
        ({"sensors": (np.full((3, 3), np.nan),)}, "non-finite"),
        ({"profile": None}, "exactly one"),
    ],
)
def test_finger_design_rejects_bad_input(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        FingerDesign(**kwargs)


def test_design_hash_stable_and_sensitive(moe: FingerDesign) -> None:
    h = moe.design_hash()
    # Golden value: datasets are keyed by this hash, so a change here invalidates them; change deliberately.
    assert h == "804ac65d9c7a4babc896020b97c74512c62d00aa80e50132b0c13ba7cd36cace"
    d = json.loads(json.dumps(moe.to_dict()))  # really JSON-serialisable
    again = FingerDesign.from_dict(d)
    assert again.design_hash() == h and again == moe
    assert FingerDesign(name="renamed").design_hash() == h  # the name is only a label
    assert FingerDesign(material=Material(youngs_modulus=0.2e6)).design_hash() != h
    moved = [t.copy() for t in moe.tendons]
    moved[2][5, 0] += 0.1 * MM
    assert FingerDesign(tendons=moved).design_hash() != h
    assert FingerDesign(pulley_radius=0.009).design_hash() != h
    with pytest.raises(ValueError, match="version"):
        FingerDesign.from_dict({**d, "version": 99})


# --- default mesh ---------------------------------------------------------------------------------------
def test_default_mesh_size_quality_and_orientation(mesh: FingerMesh) -> None:
    assert 1500 <= mesh.n_vertices <= 2500
    assert mesh.vertices.dtype == np.float64 and mesh.tets.dtype == np.int64
    assert mesh.surface_faces.dtype == np.int64 and mesh.fixed.dtype == bool
    assert mesh.quality["metric"] == "radius_ratio"
    assert mesh.quality["min"] > 0.2 and mesh.quality["mean"] > 0.7
    a, b, c, d = (mesh.vertices[mesh.tets[:, i]] for i in range(4))
    det = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)
    assert (det > 0).all()
    assert np.array_equal(np.unique(mesh.tets), np.arange(mesh.n_vertices))  # no unused vertices
    print(f"default MOE mesh: {mesh.n_vertices} vertices, {mesh.n_tets} tets, quality {mesh.quality}")


def test_mesh_volume_matches_profile(moe: FingerDesign, mesh: FingerMesh) -> None:
    # Faceting loses a little volume (chords inside the curved surface): measured -0.9 %.
    assert mesh.volume == pytest.approx(moe.profile.volume, rel=0.02)


def test_surface_is_closed_and_outward(mesh: FingerMesh) -> None:
    f = mesh.surface_faces
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    undirected, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert (counts == 2).all()  # closed, manifold
    # Consistent orientation: every directed edge appears exactly once (its twin runs the other way).
    assert len(np.unique(directed, axis=0)) == len(directed)
    # Outward: the divergence-theorem volume of the surface equals the (positive) tet volume.
    tri = mesh.vertices[f]
    surface_volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    assert surface_volume == pytest.approx(mesh.volume, rel=1e-9)
    assert set(mesh.surface_vertices.tolist()) == set(np.unique(f).tolist())


def test_tendon_guide_points_are_mesh_nodes(moe: FingerDesign, mesh: FingerMesh) -> None:
    dist, _ = cKDTree(mesh.vertices).query(np.concatenate(moe.tendons))
    assert dist.max() < 1e-12


def test_sensor_clearance(moe: FingerDesign, mesh: FingerMesh) -> None:
    tendons = cKDTree(np.concatenate([densify(t) for t in moe.tendons]))
    for i, sensor in enumerate(moe.sensors):
        pts = densify(sensor)
        to_tendon = tendons.query(pts)[0].min()
        to_mesh_surface = mesh.surface_distance(pts).min()
        to_true_surface = -moe.profile.signed_distance(pts).max()
        print(
            f"sensor {i}: {to_tendon / MM:.2f} mm to tendons, {to_mesh_surface / MM:.2f} mm to mesh "
            f"surface, {to_true_surface / MM:.2f} mm to the exact surface"
        )
        assert to_tendon >= 2 * MM
        assert to_mesh_surface >= 2 * MM
        assert to_true_surface >= 2 * MM


def test_fixed_mask_is_the_flange(moe: FingerDesign, mesh: FingerMesh) -> None:
    y = mesh.vertices[:, 1]
    np.testing.assert_array_equal(mesh.fixed, y <= 6 * MM + 1e-6)
    np.testing.assert_array_equal(moe.fixed_mask(mesh.vertices), mesh.fixed)
    assert mesh.fixed[np.isclose(y, 6 * MM, atol=1e-9)].all()  # the flange top plane is clamped too
    assert 0 < mesh.fixed.sum() < mesh.n_vertices


def test_mesh_is_cached_deterministic_and_read_only(moe: FingerDesign, mesh: FingerMesh) -> None:
    assert mesh_finger(FingerDesign.moe("solid")) is mesh
    assert mesh_finger(FingerDesign(material=Material(youngs_modulus=0.2e6))) is mesh  # geometry only
    clear_mesh_cache()
    fresh = mesh_finger(moe)
    assert fresh is not mesh
    np.testing.assert_array_equal(fresh.vertices, mesh.vertices)
    np.testing.assert_array_equal(fresh.tets, mesh.tets)
    with pytest.raises(ValueError, match="read-only"):
        fresh.vertices[0, 0] = 1.0


def test_element_size_is_checked(moe: FingerDesign) -> None:
    with pytest.raises(ValueError, match="metres"):
        mesh_finger(moe, element_size=3.5)  # mm by mistake
    with pytest.raises(ValueError, match="too coarse"):
        mesh_finger(moe, element_size=0.015)  # gmsh would drop embedded tendon points
    with pytest.raises(ValueError, match="tets"):
        mesh_finger(moe, element_size=1e-5)
    with pytest.raises(ValueError, match="> 0"):
        mesh_finger(moe, element_size=-1.0)


def test_tendon_outside_body_is_refused() -> None:
    outside = np.array([[0, 0.01, 0.02], [0, 0.05, 0.02]])  # 20 mm off axis at y = 50 mm: outside the cone
    with pytest.raises(ValueError, match="outside the finger body"):
        mesh_finger(FingerDesign(tendons=(outside,), servo_pairs=()))


# --- locate ---------------------------------------------------------------------------------------------
def test_locate_reconstructs_points_and_names_outside_ones(moe: FingerDesign, mesh: FingerMesh) -> None:
    rng = np.random.default_rng(0)
    tet = rng.integers(0, mesh.n_tets, 200)
    w = rng.dirichlet(np.ones(4), 200)
    pts = np.einsum("pi,pij->pj", w, mesh.vertices[mesh.tets[tet]])
    found, bary = mesh.locate(pts)
    assert found.dtype == np.int64 and bary.shape == (200, 4)
    assert (bary >= 0).all()
    np.testing.assert_allclose(bary.sum(1), 1.0)
    np.testing.assert_allclose(
        np.einsum("pi,pij->pj", bary, mesh.vertices[mesh.tets[found]]), pts, atol=1e-12
    )
    # Just outside the base face (within tolerance): accepted and snapped onto the mesh.
    base = moe.tendons[0][:1] - [0, 1e-7, 0]
    _, b = mesh.locate(base)
    assert (b >= 0).all()
    with pytest.raises(ValueError, match=r"point 1 at \[0.0, 0.05, 0.02\]"):
        mesh.locate(np.array([[0, 0.05, 0], [0, 0.05, 0.02]]))


def test_distance_to_triangles_equals_brute_force(mesh: FingerMesh) -> None:
    rng = np.random.default_rng(1)
    pts = rng.uniform([-0.03, -0.01, -0.03], [0.03, 0.13, 0.03], (60, 3))
    fast = distance_to_triangles(pts, mesh.vertices, mesh.surface_faces)
    tri = mesh.vertices[mesh.surface_faces]
    brute = np.array(
        [
            point_triangle_distance(np.broadcast_to(p, (len(tri), 3)), tri[:, 0], tri[:, 1], tri[:, 2]).min()
            for p in pts
        ]
    )
    np.testing.assert_allclose(fast, brute, rtol=0, atol=1e-15)


# --- bring-your-own mesh --------------------------------------------------------------------------------
def test_from_mesh_arrays_round_trip(moe: FingerDesign, mesh: FingerMesh) -> None:
    v, t = np.array(mesh.vertices), np.array(mesh.tets)
    by_threshold = FingerDesign.from_mesh((v, t), moe.tendons, moe.sensors, fixed=6 * MM)
    got = mesh_finger(by_threshold)
    np.testing.assert_array_equal(got.vertices, mesh.vertices)
    np.testing.assert_array_equal(got.tets, mesh.tets)
    np.testing.assert_array_equal(got.fixed, mesh.fixed)
    by_mask = FingerDesign.from_mesh((v, t), moe.tendons, moe.sensors, fixed=mesh.fixed)
    by_index = FingerDesign.from_mesh((v, t), moe.tendons, moe.sensors, fixed=np.flatnonzero(mesh.fixed))
    np.testing.assert_array_equal(mesh_finger(by_mask).fixed, mesh.fixed)
    np.testing.assert_array_equal(mesh_finger(by_index).fixed, mesh.fixed)
    # JSON round trip keeps the mesh; the hash covers the mesh arrays.
    again = FingerDesign.from_dict(json.loads(json.dumps(by_index.to_dict())))
    assert again.design_hash() == by_index.design_hash()
    np.testing.assert_array_equal(mesh_finger(again).vertices, mesh.vertices)
    v2 = v.copy()
    v2[np.flatnonzero(~mesh.fixed)[0]] += 1e-5
    assert FingerDesign.from_mesh((v2, t), moe.tendons, moe.sensors, 6 * MM).design_hash() != (
        by_threshold.design_hash()
    )
    with pytest.raises(ValueError, match="does not apply"):
        mesh_finger(by_threshold, element_size=0.004)


def test_from_mesh_meshio_file_in_mm(tmp_path: Path, moe: FingerDesign, mesh: FingerMesh) -> None:
    # Extra unused node, as files often have: it must be dropped.
    points = np.vstack([mesh.vertices, [[1.0, 1.0, 1.0]]]) / MM
    meshio.write(tmp_path / "finger.vtu", meshio.Mesh(points, [("tetra", np.array(mesh.tets))]))
    tendon_files = []
    for i, t in enumerate(moe.tendons):  # one JSON list of [x, y, z] per tendon, like cable1copy.json
        tendon_files.append(tmp_path / f"cable{i}.json")
        tendon_files[-1].write_text(json.dumps((t / MM).tolist()))
    (tmp_path / "sensors.json").write_text(json.dumps([(s / MM).tolist() for s in moe.sensors]))
    design = FingerDesign.from_mesh(
        tmp_path / "finger.vtu", tendon_files, tmp_path / "sensors.json", fixed=6.0, unit="mm"
    )
    got = mesh_finger(design)
    assert got.n_vertices == mesh.n_vertices
    np.testing.assert_allclose(got.vertices, mesh.vertices, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(got.fixed, mesh.fixed)
    for a, b in zip(design.tendons, moe.tendons, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
    assert design.n_sensors == 4


def test_from_mesh_refuses_paths_outside_and_empty_clamp(moe: FingerDesign, mesh: FingerMesh) -> None:
    v, t = np.array(mesh.vertices), np.array(mesh.tets)
    shifted = [p + [0, 0, 0.02] for p in moe.tendons]
    with pytest.raises(ValueError, match="tendon 0 is not inside the finger mesh"):
        FingerDesign.from_mesh((v, t), shifted, moe.sensors, 6 * MM)
    with pytest.raises(ValueError, match="selects no vertex"):
        FingerDesign.from_mesh((v, t), moe.tendons, moe.sensors, fixed=-1.0)


def _two_tets(apex_b: list[float]) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], apex_b], dtype=float)
    return v, np.array([[0, 1, 2, 3], [0, 2, 1, 4]])


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("nan", "vertex 1 has non-finite"),
        ("index", r"tet 1 \[0, 2, 1, 7\] references a vertex index outside \[0, 5\)"),
        ("repeat", "tet 1 .* repeats a vertex"),
        ("flat", "tet 1 .* is flat"),
        ("folded", "tet 1 .* is inverted"),
        ("empty", "no tetrahedra"),
        ("pieces", "2 disconnected pieces"),
        ("shape", r"tets must have shape \[M, 4\]"),
    ],
)
def test_validate_mesh_refuses_degenerate_meshes(case: str, message: str) -> None:
    v, t = _two_tets([0.2, 0.2, -1.0])  # a valid pair sharing face (0, 1, 2)
    validate_mesh(v, t)
    if case == "nan":
        v[1, 0] = np.nan
    elif case == "index":
        t[1, 3] = 7
    elif case == "repeat":
        t[1, 3] = 0
    elif case == "flat":
        v[4] = [0.3, 0.3, 0.0]  # in the plane of the shared face
    elif case == "folded":
        v[4] = [0.2, 0.2, 0.5]  # on the same side as tet 0: the second tet folds over the first
    elif case == "empty":
        t = t[:0]
    elif case == "pieces":
        v = np.vstack([v, v[:4] + 5.0])
        t = np.array([[0, 1, 2, 3], [5, 6, 7, 8]])
    elif case == "shape":
        t = t[:, :3]
    with pytest.raises(MeshError, match=message):
        validate_mesh(v, t)


def test_validate_mesh_fixes_order_and_drops_unused_vertices() -> None:
    v, t = _two_tets([0.2, 0.2, -1.0])
    v = np.vstack([v, [[9.0, 9.0, 9.0]]])  # unused
    t_reversed = t[:, [0, 2, 1, 3]]  # both listed with negative orientation: a fixable convention issue
    clean_v, clean_t, kept = validate_mesh(v, t_reversed)
    assert len(clean_v) == 5 and kept.tolist() == [0, 1, 2, 3, 4]
    a, b, c, d = (clean_v[clean_t[:, i]] for i in range(4))
    assert (np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) > 0).all()


# --- hand layout ----------------------------------------------------------------------------------------
def test_moe_hand_mounts() -> None:
    hand = HandDesign.moe()
    assert hand.n_fingers == 3
    for k, (finger, mount) in enumerate(zip(hand.fingers, hand.mounts, strict=True)):
        assert finger == FingerDesign.moe()
        angle = math.radians(-60 + 120 * k)
        np.testing.assert_allclose(
            mount.translation, [0.05 * math.cos(angle), 0.05 * math.sin(angle), 0], atol=1e-15
        )
        r = mount.rotation
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, 1], atol=1e-15)  # fingers extend along hand +z
        inward = -mount.translation / np.linalg.norm(mount.translation)
        np.testing.assert_allclose(r @ [0, 0, 1], inward, atol=1e-12)  # tendon-0 side faces the hand axis
        np.testing.assert_allclose(mount.apply(np.zeros((1, 3)))[0], mount.translation)
    again = HandDesign.from_dict(json.loads(json.dumps(hand.to_dict())))
    assert again.design_hash() == hand.design_hash()


def test_other_hand_layouts_and_bad_poses() -> None:
    ring = HandDesign.ring(FingerDesign.moe(), n=4, radius=0.04)
    radii = [np.linalg.norm(m.translation) for m in ring.mounts]
    np.testing.assert_allclose(radii, 0.04)
    two_facing_one = HandDesign.at_angles(
        FingerDesign.moe(), angles=(math.pi - 0.3, math.pi + 0.3, 0.0), radius=0.05
    )
    assert two_facing_one.n_fingers == 3
    with pytest.raises(ValueError, match="proper rotation"):
        MountPose(rotation=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="2 fingers but 1 mounts"):
        HandDesign(fingers=(FingerDesign.moe(),) * 2, mounts=(MountPose(),))


# --- published reference geometry -----------------------------------------------------------------------
def test_tendons_match_published_cables(moe: FingerDesign) -> None:
    # Published: cable1 (+z), cable2 (-z), cable3 (+x), cable4 (-x); ours: azimuth order 0, 90, 180, 270.
    ours_for_cable = {1: 0, 2: 2, 3: 1, 4: 3}
    for cable, tendon in ours_for_cable.items():
        path = REFERENCE / f"cable{cable}copy.json"
        if not path.is_file():
            pytest.skip(f"reference cable not present: {path}")
        published = np.asarray(json.loads(path.read_text()), dtype=float) * MM
        assert published.shape == moe.tendons[tendon].shape
        np.testing.assert_allclose(moe.tendons[tendon], published, rtol=0, atol=1e-9)


def test_published_mesh_loads_but_its_cables_run_in_the_hollow_core() -> None:
    vtk = REFERENCE / "Finger_with_Tip.vtk"
    cables = [REFERENCE / f"cable{i}copy.json" for i in (1, 3, 2, 4)]  # azimuth order, like ours
    if not vtk.is_file() or not all(c.is_file() for c in cables):
        pytest.skip(f"reference files not present in {REFERENCE}")
    with pytest.raises(ValueError, match=r"tendon 0 is not inside the finger mesh: locate: point 2 "):
        FingerDesign.from_mesh(vtk, cables, [], fixed=6.0, unit="mm")  # y = 9.5 mm is already in the cavity
    # Moved 2 mm outwards, into the ~4.3 mm wall, the same paths are accepted.
    in_wall = [
        p + 2.0 * p * [1, 0, 1] / np.linalg.norm(p * [1, 0, 1], axis=1, keepdims=True)
        for p in (np.asarray(json.loads(c.read_text())) for c in cables)
    ]
    design = FingerDesign.from_mesh(vtk, in_wall, [], fixed=6.0, unit="mm")
    m = mesh_finger(design)
    assert m.n_vertices == 548 and m.n_tets == 1594
    assert m.volume == pytest.approx(41.46e-6, rel=1e-3)
    np.testing.assert_array_equal(m.fixed, m.vertices[:, 1] <= 6 * MM + 1e-6)


def _outward_body_faces(vertices: np.ndarray, faces: np.ndarray, profile: FingerProfile) -> np.ndarray:
    """Mask of faces above the flange whose normal points away from the finger's core line (the outer skin;
    excludes the reference's internal cavity, whose faces face the axis)."""
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centre = tri.mean(axis=1)
    core = np.zeros_like(centre)
    core[:, 1] = np.minimum(centre[:, 1], profile.tip_center_y)
    return (centre[:, 1] > profile.flange_height + 0.1 * MM) & (
        np.einsum("ij,ij->i", normal, centre - core) > 0
    )


def test_reference_stl_outer_skin_lies_on_the_design(moe: FingerDesign, mesh: FingerMesh) -> None:
    """The reference's outer skin above the flange (cone + tip) is the described profile: its vertices sit on
    the exact surface (measured 0.002 mm) and within 1 mm of our mesh surface (measured 0.29 mm)."""
    ref_v, ref_f = read_reference_stl()
    skin = np.unique(ref_f[_outward_body_faces(ref_v, ref_f, moe.profile)])
    assert len(skin) > 100
    assert np.abs(moe.profile.signed_distance(ref_v[skin])).max() < 0.01 * MM
    assert mesh.surface_distance(ref_v[skin]).max() < 1.0 * MM


# Why the published STL is not within 1 mm of the specified finger (investigated; numbers measured):
HOLLOW_REFERENCE = (
    "the published Finger_with_Tip.stl is a hollow shell, which the specified solid omits: inner cavity "
    "r 12.04 -> 5 mm over y 6-106.7 mm, then a 3 mm-radius bore to y 110.7 with a conical end at y 114; an "
    "8 mm-radius bore through the base; four 4 mm-diameter mounting holes at r 25.46 mm; flange flats 22 mm "
    "from the axis at 45/135/225/315 deg. Measured symmetric Hausdorff ~8.4 mm"
)
COARSE_REFERENCE = (
    "the reference STL is coarse: its facets cut up to ~1.25 mm inside the surface its own vertices lie on "
    "(tip hemisphere; 1.0 mm on the cone), so no accurate mesh is within 1 mm of it. Measured symmetric "
    "Hausdorff of the outer skin ~1.3 mm; our mesh is within 0.33 mm of the exact surface"
)


# The solid variant's documented expectation: the published finger is hollow, so the solid one is not within
# 1 mm of it (the hollow variant is: test_hollow_finger_matches_the_reference_stl below).
@pytest.mark.parametrize(
    "region",
    [
        pytest.param("whole", marks=pytest.mark.xfail(strict=True, reason=HOLLOW_REFERENCE)),
        pytest.param("outer_skin", marks=pytest.mark.xfail(strict=True, reason=COARSE_REFERENCE)),
    ],
)
def test_reference_stl_hausdorff_within_1mm(region: str, moe: FingerDesign, mesh: FingerMesh) -> None:
    ref_v, ref_all = read_reference_stl()
    ref_f, ours_f = ref_all, mesh.surface_faces
    if region == "outer_skin":
        ref_f = ref_f[_outward_body_faces(ref_v, ref_f, moe.profile)]
        ours_f = ours_f[_outward_body_faces(mesh.vertices, ours_f, moe.profile)]
    ours = sample_surface(mesh.vertices, ours_f, 20_000, seed=0)
    ref = sample_surface(ref_v, ref_f, 20_000, seed=1)
    hausdorff = max(
        distance_to_triangles(ours, ref_v, ref_all).max(),
        distance_to_triangles(ref, mesh.vertices, mesh.surface_faces).max(),
    )
    print(f"symmetric Hausdorff ({region}) to the reference STL: {hausdorff / MM:.2f} mm")
    assert hausdorff <= 1.0 * MM


# --- the hollow (published) MOE finger ------------------------------------------------------------------
@pytest.fixture(scope="module")
def hollow() -> FingerDesign:
    return FingerDesign.moe("hollow")


@pytest.fixture(scope="module")
def hollow_mesh(hollow: FingerDesign) -> FingerMesh:
    return mesh_finger(hollow)


def test_moe_variants_and_the_hollow_default(hollow: FingerDesign) -> None:
    assert MOE_VARIANTS == ("solid", "hollow")
    assert MOE_DEFAULT_VARIANT == "hollow"  # the published finger; the shipped assets are keyed to it
    assert FingerDesign.moe() == FingerDesign.moe("hollow") == hollow
    assert FingerDesign.moe("solid") == FingerDesign() and FingerDesign().name == "moe"
    assert FingerDesign.moe_hollow() == hollow and hollow.name == "moe_hollow"
    assert HandDesign.moe().fingers[0] == hollow and HandDesign.moe("solid").fingers[0] == FingerDesign()
    assert hollow.design_hash() != FingerDesign.moe("solid").design_hash()
    assert "cavity" not in FingerDesign().to_dict()["profile"]  # keeps the solid design's hash
    again = FingerDesign.from_dict(json.loads(json.dumps(hollow.to_dict())))
    assert again == hollow and again.profile.cavity == FingerCavity()
    with pytest.raises(ValueError, match="unknown MOE finger variant 'hollw'"):
        FingerDesign.moe("hollw")
    assert (hollow.n_tendons, hollow.n_sensors, hollow.servo_pairs) == (4, 4, ((0, 2), (1, 3)))
    assert default_element_size(hollow) == HOLLOW_DEFAULT_ELEMENT_SIZE
    assert default_element_size(FingerDesign.moe("solid")) == DEFAULT_ELEMENT_SIZE


def test_cavity_geometry_and_validation() -> None:
    p = FingerProfile.moe_hollow()
    c = p.cavity
    y = np.array([0.0, 6.0, 56.35, 106.7, 108.0, 112.35, 114.0, 120.0]) * MM
    np.testing.assert_allclose(
        c.radius_at(y, p.flange_height) / MM, [8.0, 12.04, 8.52, 5.0, 3.0, 1.5, 0.0, 0.0], atol=1e-9
    )
    # The cavity tapers like the outer cone: a wall of constant thickness (4.26 mm radially).
    wall = p.cone_radius(y[1:4]) - c.radius_at(y[1:4], p.flange_height)
    np.testing.assert_allclose(wall / MM, 4.26, atol=1e-3)
    # Points in the cavity are outside the body; the wall's mid-surface is 2.12 mm deep (normal).
    pts = np.array([[0, 50 * MM, 0], [0, 3 * MM, 7.9 * MM], [0, 50 * MM, 11.09 * MM]])
    d = p.signed_distance(pts)
    assert d[0] > 0 and d[1] > 0
    assert d[2] == pytest.approx(-2.125 * MM, abs=0.01 * MM)
    assert p.volume == pytest.approx(FingerProfile().volume - c.volume(p.flange_height))
    with pytest.raises(ValueError, match="reaches the outer surface"):
        FingerProfile(cavity=FingerCavity(base_radius=17e-3))
    with pytest.raises(ValueError, match="end_y < tip_bore_end_y < apex_y"):
        FingerCavity(apex_y=100e-3)
    with pytest.raises(ValueError, match="did you pass mm"):
        FingerCavity(bore_radius=8.0, base_radius=12.04, end_radius=5.0, end_y=106.7, tip_bore_radius=3.0,
                     tip_bore_end_y=110.7, apex_y=114.0)


def test_hollow_tendon_guides_sit_in_the_wall_next_to_the_cavity(hollow: FingerDesign, hollow_mesh) -> None:
    """Guides above the flange are 0.2 mm inside the wall (normal to the cavity), at the published heights and
    azimuths, at most 0.65 mm outward of the published path; the flange guides are the published ones."""
    published = moe_tendons()
    cav = hollow.profile.cavity
    for ours, pub in zip(hollow.tendons, published, strict=True):
        np.testing.assert_allclose(ours[:, 1], pub[:, 1], atol=1e-15)  # same heights
        r_ours, r_pub = np.hypot(ours[:, 0], ours[:, 2]), np.hypot(pub[:, 0], pub[:, 2])
        np.testing.assert_allclose(ours[:, [0, 2]] / r_ours[:, None], pub[:, [0, 2]] / r_pub[:, None], atol=1e-12)
        above = ours[:, 1] > hollow.profile.flange_height
        np.testing.assert_allclose(ours[~above], pub[~above], atol=1e-15)
        assert (r_ours - r_pub).min() >= 0 and (r_ours - r_pub).max() < 0.65 * MM
        depth = cav.signed_distance(ours[above], hollow.profile.flange_height)
        np.testing.assert_allclose(depth, MOE_HOLLOW_GUIDE_OFFSET, atol=1e-9)
        assert (hollow.profile.signed_distance(ours) <= 1e-12).all()  # all in silicone
    hollow_mesh.locate(np.concatenate(hollow.tendons))  # inside the faceted mesh too


def test_hollow_sensors_are_in_the_wall_between_the_tendons(hollow: FingerDesign, hollow_mesh) -> None:
    tendons = cKDTree(np.concatenate([densify(t) for t in hollow.tendons]))
    cav = hollow.profile.cavity
    for i, sensor in enumerate(hollow.sensors):
        pts = densify(sensor)
        azimuth = np.degrees(np.arctan2(pts[:, 0], pts[:, 2])) % 360
        np.testing.assert_allclose(azimuth, 45 + 90 * i, atol=1e-9)
        to_outer = -hollow.profile._outer_signed_distance(pts).max()
        to_cavity = cav.signed_distance(pts, hollow.profile.flange_height).min()
        to_mesh = hollow_mesh.surface_distance(pts).min()
        print(f"hollow sensor {i}: {to_outer / MM:.2f} mm to the skin, {to_cavity / MM:.2f} mm to the cavity, "
              f"{to_mesh / MM:.2f} mm to the mesh surface, {tendons.query(pts)[0].min() / MM:.2f} mm to tendons")
        assert to_outer >= 2.1 * MM and to_cavity >= 2.1 * MM and to_mesh >= 1.9 * MM
        assert tendons.query(pts)[0].min() >= 3 * MM
        assert sensor[0, 1] == pytest.approx(10 * MM) and sensor[-1, 1] == pytest.approx(90 * MM)


def test_hollow_mesh_volume_clamp_and_skin(hollow: FingerDesign, hollow_mesh) -> None:
    assert hollow_mesh.volume == pytest.approx(hollow.profile.volume, rel=0.01)
    assert hollow_mesh.quality["min"] > 0.02
    np.testing.assert_array_equal(hollow_mesh.fixed, hollow_mesh.vertices[:, 1] <= 6 * MM + 1e-6)
    # No vertex inside the cavity: the body really is hollow.
    inside = hollow.profile.cavity.signed_distance(hollow_mesh.vertices, hollow.profile.flange_height)
    assert inside.min() > -1e-9
    # The skin (what pushes, contacts and cameras see) leaves the cavity wall out; the solid's is everything.
    skin = outer_surface_faces(hollow, hollow_mesh)
    assert 0 < len(skin) < len(hollow_mesh.surface_faces)
    v = hollow_mesh.vertices[np.unique(skin)]
    on_cavity = np.abs(hollow.profile.cavity.signed_distance(v, hollow.profile.flange_height)) < 1e-7
    np.testing.assert_allclose(v[on_cavity, 1], 0.0, atol=1e-12)  # only the bore's rim on the base face
    solid = mesh_finger(FingerDesign.moe("solid"))
    assert len(outer_surface_faces(FingerDesign.moe("solid"), solid)) == len(solid.surface_faces)


def _reference_left_out(points: np.ndarray) -> np.ndarray:
    """Mask of reference-STL points on what the hollow variant leaves out (allowed by the spec, the flange is
    clamped): the four 4 mm mounting holes at radius 25.46 mm (azimuths 0/90/180/270 deg) and the four flange
    flats 22 mm from the axis (45/135/225/315 deg)."""
    x, y, z = points.T
    diagonal = (np.abs(x) + np.abs(z)) / math.sqrt(2.0)
    holes = 25.46 * MM * np.array([[0, 1], [1, 0], [0, -1], [-1, 0]])
    to_hole = np.min(np.hypot(x[:, None] - holes[:, 0], z[:, None] - holes[:, 1]), axis=1)
    return (y <= 6 * MM + 1e-6) & ((diagonal > 21.95 * MM) | (to_hole < 2.05 * MM))


def test_hollow_finger_matches_the_reference_stl(hollow: FingerDesign, hollow_mesh) -> None:
    """Both directions within 1 mm. Reference -> ours: every STL vertex except those on the holes and flats we
    leave out (measured 0.26 mm). Ours -> reference: where the STL's facets are accurate, the outer cone and
    the flange inside the flats (r <= 21 mm); its tip facets cut 1.25 mm inside their vertices, and its coarse
    cavity facets (vertices on our cavity within 0.02 mm) cut up to 1.9 mm inside theirs (measured here).
    Measured 0.98 mm at the default mesh: the margin is the STL's, whose cone facets lie up to 0.999 mm from
    the exact cone its vertices sit on."""
    ref_v, ref_f = read_reference_stl()
    left_out = _reference_left_out(ref_v)
    assert 100 < left_out.sum() < 0.3 * len(ref_v)
    to_ours = distance_to_triangles(ref_v[~left_out], hollow_mesh.vertices, hollow_mesh.surface_faces)
    print(f"reference STL vertices -> hollow surface: max {to_ours.max() / MM:.2f} mm")
    assert to_ours.max() <= 1.0 * MM

    ours = sample_surface(hollow_mesh.vertices, hollow_mesh.surface_faces, 20_000, seed=0)
    r, y = np.hypot(ours[:, 0], ours[:, 2]), ours[:, 1]
    h = hollow.profile.flange_height
    cone = (np.abs(hollow.profile._outer_signed_distance(ours)) < 0.5 * MM) & (y > h + 1e-6)
    cone &= y <= hollow.profile.tip_center_y
    flange = (y <= h + 1e-6) & (r <= 21 * MM)
    assert cone.sum() > 5000 and flange.sum() > 500
    to_ref = distance_to_triangles(ours[cone | flange], ref_v, ref_f)
    print(f"hollow surface (cone + flange) -> reference STL: max {to_ref.max() / MM:.2f} mm")
    assert to_ref.max() <= 1.0 * MM

    # Why the cavity is left out of that direction: the STL's own cavity facets sag far from its vertices.
    cav = hollow.profile.cavity
    on_cavity = np.abs(cav.signed_distance(ref_v, h)) < 0.1 * MM
    assert np.abs(cav.signed_distance(ref_v[on_cavity], h)).max() < 0.05 * MM
    faces = ref_f[on_cavity[ref_f].all(axis=1)]
    sag = np.abs(cav.signed_distance(ref_v[faces].mean(axis=1), h)).max()
    print(f"reference cavity facets: centroids up to {sag / MM:.2f} mm from the surface through their vertices")
    assert sag > 1.0 * MM


@pytest.mark.parametrize("where", ["main", "thread"])
def test_meshing_leaves_a_closed_pipe_an_exception_not_a_kill(where: str) -> None:
    """gmsh's initialize resets SIGPIPE to terminate the process; mesh_finger puts Python's disposition back, so a
    write to a closed socket after meshing raises BrokenPipeError (a browser closing on `kinesoft view`'s server)
    instead of killing the process, from the main thread or another."""
    import subprocess
    import sys

    code = f"""
import os, threading
from kinesoft.hand import FingerDesign, mesh_finger
run = lambda: mesh_finger(FingerDesign.moe(), element_size=0.0095)
if {where!r} == "thread":
    t = threading.Thread(target=run); t.start(); t.join()
else:
    run()
r, w = os.pipe()
os.close(r)
try:
    os.write(w, b"x")
except BrokenPipeError:
    print("BrokenPipeError")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, (out.returncode, out.stderr[-500:])  # -13: killed by SIGPIPE
    assert out.stdout.strip() == "BrokenPipeError"
