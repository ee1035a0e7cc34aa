"""Quadratic (10-node) tetrahedra: shape functions, the element kernels, locking in bending, finger meshes."""

from __future__ import annotations

import os

for _k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_k, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from kinesoft.hand import FingerDesign, Material, mesh_finger  # noqa: E402
from kinesoft.hand.tetmesh import (  # noqa: E402
    P2_EDGES,
    FingerMesh,
    add_midedge_nodes,
    p2_shape,
    p2_shape_derivatives,
    quadratic_jacobians,
)
from kinesoft.sim import FingerSim, SimConfig  # noqa: E402
from kinesoft.sim import energy as ke  # noqa: E402
from kinesoft.sim.fem import ElasticBody, NewtonOptions, newton_minimize  # noqa: E402
from kinesoft.sim.linsolve import SPDSolver  # noqa: E402
from kinesoft.sim.terms import DeadLoad  # noqa: E402
from meshes import box_mesh  # noqa: E402

E, NU = 0.17e6, 0.45


def _box_mesh(nx: int, ny: int, nz: int, size=(1.0, 1.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """A structured box [0, Lx] x [0, Ly] x [0, Lz] m of nx * ny * nz cubes, 6 positive tets each (the shared
    Kuhn-split bar of tests/meshes.py). Returns (vertices [N, 3], tets [M, 4])."""
    return box_mesh(size=tuple(size), cells=(nx, ny, nz))


def _random_bary(rng, n):
    b = rng.random((n, 4))
    return b / b.sum(axis=1, keepdims=True)


def test_p2_shape_functions_partition_unity_and_reproduce_polynomials():
    rng = np.random.default_rng(0)
    lam = _random_bary(rng, 50)
    n = p2_shape(lam)
    assert np.allclose(n.sum(axis=1), 1.0, atol=1e-14)
    # Kronecker property at the nodes.
    nodes_bary = np.concatenate([np.eye(4), 0.5 * (np.eye(4)[P2_EDGES[:, 0]] + np.eye(4)[P2_EDGES[:, 1]])])
    assert np.allclose(p2_shape(nodes_bary), np.eye(10), atol=1e-14)
    # Nodal values of a linear and a quadratic field interpolate them exactly (straight tet).
    corners = rng.normal(size=(4, 3))
    nodes = nodes_bary @ corners
    x = lam @ corners
    a, b = rng.normal(size=3), rng.normal(size=(3, 3))
    for f in (lambda p: p @ a + 0.3, lambda p: np.einsum("pi,ij,pj->p", p, b, p) + p @ a):
        assert np.allclose(n @ f(nodes), f(x), atol=1e-12)
    # Derivatives against central differences in the reference coordinates.
    d = p2_shape_derivatives(lam)
    h = 1e-6
    for k in range(3):
        e = np.zeros(4)
        e[k + 1], e[0] = h, -h
        assert np.allclose((p2_shape(lam + e) - p2_shape(lam - e)) / (2 * h), d[..., k], atol=1e-8)


def _quadratic_box(nx=2, ny=2, nz=2, wiggle=0.0, seed=1):
    v, t = _box_mesh(nx, ny, nz)
    v10, t10 = add_midedge_nodes(v, t)
    if wiggle:  # move interior mid-edge nodes off their edges: curved (isoparametric) tets
        rng = np.random.default_rng(seed)
        mids = np.arange(len(v), len(v10))
        inner = mids[np.all((v10[mids] > 1e-9) & (v10[mids] < 1 - 1e-9), axis=1)]
        v10 = v10.copy()
        v10[inner] += wiggle * rng.uniform(-1, 1, size=(len(inner), 3))
    return v10, t10


@pytest.mark.parametrize("wiggle", [0.0, 0.03])
def test_patch_test_affine_deformation(wiggle):
    """x = A X + b gives F = A at every quadrature point (straight or curved tets: isoparametric elements
    reproduce linear fields) and, for straight tets, whose stiffness the 4-point rule integrates exactly,
    no net force on interior nodes. (On curved tets cof(J) grad_xi N is cubic, so the rule leaves a small
    interior residual: the patch test holds in the limit.)"""
    v, t10 = _quadratic_box(wiggle=wiggle)
    grad_n, w = ke.precompute_quadratic(v, t10)
    assert np.isclose(w.sum(), 1.0, rtol=1e-12 if wiggle == 0 else 1e-4)  # the unit cube's volume
    a = np.array([[1.05, 0.02, -0.03], [0.01, 0.97, 0.04], [-0.02, 0.03, 1.02]])
    x = v @ a.T + np.array([0.1, -0.2, 0.05])
    f = np.einsum("mad,mqaj->mqdj", x[t10], grad_n)
    assert np.allclose(f, a, atol=1e-12)
    mu, lam = ke.material_parameters(E, NU)
    m = len(t10)
    g = np.zeros_like(x)
    ke.qp_elastic_gradient(x, t10, grad_n, w, np.full(m, mu), np.full(m, lam), g)
    interior = np.all((v > 1e-9) & (v < 1 - 1e-9), axis=1)
    assert interior.sum() > 0
    scale = np.abs(g).max()
    assert scale > 0
    assert np.abs(g[interior]).max() < (1e-10 if wiggle == 0 else 2e-2) * scale
    assert np.allclose(g.sum(axis=0), 0.0, atol=1e-10 * scale)  # boundary forces balance


def test_generic_kernels_match_linear_ones():
    """The quadrature-point kernels with D = 4 nodes and one point reproduce the linear-tet kernels."""
    v, t = _box_mesh(2, 1, 1)
    rng = np.random.default_rng(2)
    x = v + 0.05 * rng.normal(size=v.shape)
    gn, vol = ke.precompute_elements(v, t)
    mu, lam = np.full(len(t), 3e4), np.full(len(t), 2e5)
    e1 = ke.elastic_energy(x, t, gn, vol, mu, lam)
    e2 = ke.qp_elastic_energy(x, t, gn[:, None], vol[:, None], mu, lam)
    assert np.isclose(e1, e2, rtol=1e-13)
    g1, g2 = np.zeros_like(x), np.zeros_like(x)
    ke.elastic_gradient(x, t, gn, vol, mu, lam, g1)
    ke.qp_elastic_gradient(x, t, gn[:, None], vol[:, None], mu, lam, g2)
    assert np.allclose(g1, g2, rtol=1e-12, atol=1e-12 * np.abs(g1).max())
    index = np.arange(len(t) * 144)
    for project in (False, True):
        h1, h2 = np.zeros(len(index)), np.zeros(len(index))
        ke.elastic_hessian_assemble(x, t, gn, vol, mu, lam, project, index, h1)
        ke.qp_elastic_hessian_assemble(x, t, gn[:, None], vol[:, None], mu, lam, project, index, h2)
        assert np.allclose(h1, h2, rtol=1e-11, atol=1e-11 * np.abs(h1).max())


def _body(v, t10, fixed_x0=True):
    fixed = np.zeros((len(v), 3), bool)
    if fixed_x0:
        fixed[v[:, 0] < 1e-9] = True
    body = ElasticBody(v, t10, fixed)
    body.set_material(*ke.material_parameters(E, NU), 1070.0)
    return body


def test_quadratic_energy_gradient_hessian_match_finite_differences():
    v, t10 = _quadratic_box(2, 1, 1, wiggle=0.03)
    body = _body(v, t10)
    assert body.order == 2 and body.grad_n.shape == (len(t10), 4, 10, 3)
    rng = np.random.default_rng(3)
    x = v + 0.04 * rng.normal(size=v.shape)
    x[body.fixed_dofs] = v[body.fixed_dofs]
    g = np.zeros_like(x)
    body.add_gradient(x, g)
    h = 1e-7
    fd = np.zeros(x.size)
    for k in range(x.size):
        xp, xm = x.copy().reshape(-1), x.copy().reshape(-1)
        xp[k] += h
        xm[k] -= h
        fd[k] = (body.energy(xp.reshape(x.shape)) - body.energy(xm.reshape(x.shape))) / (2 * h)
    assert np.allclose(g.reshape(-1), fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())

    data = np.zeros(body.nnz)
    body.add_hessian(x, data, project=False)
    hm = body.matrix(data).toarray()
    free = body.free
    fd_h = np.zeros((len(free), len(free)))
    for c, k in enumerate(free):
        xp, xm = x.copy().reshape(-1), x.copy().reshape(-1)
        xp[k] += h
        xm[k] -= h
        gp, gm = np.zeros_like(x), np.zeros_like(x)
        body.add_gradient(xp.reshape(x.shape), gp)
        body.add_gradient(xm.reshape(x.shape), gm)
        fd_h[:, c] = (gp.reshape(-1)[free] - gm.reshape(-1)[free]) / (2 * h)
    assert np.allclose(hm, hm.T, atol=1e-9 * np.abs(hm).max())
    assert np.allclose(hm, fd_h, rtol=1e-4, atol=1e-6 * np.abs(hm).max())

    # The per-quadrature-point PSD projection gives a PSD matrix, and changes nothing at rest (where each
    # point's dP/dF is the PSD small-strain elasticity tensor).
    data_p = np.zeros(body.nnz)
    body.add_hessian(x, data_p, project=True)
    hp = body.matrix(data_p).toarray()
    assert np.linalg.eigvalsh(hp).min() > -1e-9 * np.abs(hp).max()
    y = v.copy()
    d0, d1 = np.zeros(body.nnz), np.zeros(body.nnz)
    body.add_hessian(y, d0, project=False)
    body.add_hessian(y, d1, project=True)
    assert np.allclose(d0, d1, rtol=1e-9, atol=1e-9 * np.abs(d0).max())
    assert np.isclose(body.mass.sum(), 1070.0 * body.volume.sum(), rtol=1e-12) and (body.mass > 0).all()
    assert body.min_jacobian(v) == pytest.approx(1.0)


def _cantilever_tip(order: int, n_along: int, length: float, side: float, load: float) -> float:
    """Tip deflection [m] of a clamped square beam (length x side x side m, n_along x 1 x 1 cubes) under a
    transverse tip load `load` N spread evenly over the tip face's nodes."""
    v, t = _box_mesh(n_along, 1, 1, size=(length, side, side))
    if order == 2:
        v, t = add_midedge_nodes(v, t)
    body = _body(v, t)
    tip = v[:, 0] > length - 1e-9
    f = np.zeros_like(v)
    f[tip, 2] = -load / tip.sum()
    res = newton_minimize(body, [DeadLoad(f)], v.copy(), SPDSolver("auto"),
                          NewtonOptions(tol_step=1e-10, tol_residual=1e-6 * load))
    assert res.converged, res.message
    return float(-(res.x[tip, 2] - v[tip, 2]).mean())


def test_quadratic_tets_do_not_lock_in_bending():
    """A slender cantilever (L/h = 20) with one element through its thickness (40 along): quadratic tets are
    within a few % of Euler-Bernoulli (measured -2.0 %; the clamped face's Poisson constraint stiffens), linear
    tets on the same mesh lock (measured 12 % of it)."""
    length, side, load = 0.2, 0.01, 1e-4  # m, m, N (tip deflection ~0.3 % of the length: linear regime)
    inertia = side**4 / 12
    euler_bernoulli = load * length**3 / (3 * E * inertia)
    p2 = _cantilever_tip(2, 40, length, side, load)
    p1 = _cantilever_tip(1, 40, length, side, load)
    assert euler_bernoulli / length < 0.01
    assert abs(p2 / euler_bernoulli - 1.0) < 0.03, (p2, euler_bernoulli)
    assert p1 / euler_bernoulli < 0.5, (p1, euler_bernoulli)


def test_quadratic_mesh_of_hollow_finger_validates_and_embeds():
    design = FingerDesign.moe("hollow")
    lin = mesh_finger(design, 8e-3)
    mesh = mesh_finger(design, 8e-3, order=2)
    assert mesh.order == 2 and lin.order == 1 and mesh is not lin
    assert mesh_finger(design, 8e-3, order=2) is mesh  # cached per order
    nc = lin.n_vertices
    assert np.array_equal(mesh.tets, lin.tets) and np.allclose(mesh.vertices[:nc], lin.vertices)
    assert mesh.tets10.shape == (lin.n_tets, 10) and np.array_equal(mesh.tets10[:, :4], mesh.tets)
    assert mesh.surface_faces.shape == (4 * len(lin.surface_faces), 3)
    # gmsh puts boundary mid-edge nodes on the CAD surface, not on the straight edges: the outer skin's
    # nodes lie on the profile's surface (signed distance ~0), corners and mid-edge nodes alike, except the
    # few that straighten_folded put back on their chords (folded tets near the bore's end at this size).
    skin = np.unique(mesh.surface_faces)
    d = np.abs(design.profile.signed_distance(mesh.vertices[skin]))
    assert np.abs(d[skin < nc]).max() < 1e-9
    mids = skin[skin >= nc]
    assert len(mids) > 0 and np.mean(d[skin >= nc] < 1e-9) > 0.95
    v, t10 = mesh.vertices, mesh.tets10
    straight = 0.5 * (v[t10[:, P2_EDGES[:, 0]]] + v[t10[:, P2_EDGES[:, 1]]])
    assert np.linalg.norm(v[t10[:, 4:]] - straight, axis=2).max() > 1e-4  # some edges are curved
    assert (quadratic_jacobians(v, t10).min(axis=1) > 0).all()
    # Guides and sensors embed with quadratic weights that reproduce the points at rest.
    for path in [*design.tendons, *design.sensors]:
        p = np.asarray(path, float)
        nodes, w = mesh.embed(p)
        assert nodes.shape == (len(p), 10) and np.allclose(w.sum(axis=1), 1.0)
        assert np.abs(np.einsum("pj,pjd->pd", w, v[nodes]) - p).max() < 1e-9
    # The outer skin leaves out the whole cavity wall, sub-triangles of straightened faces included.
    from kinesoft.hand import outer_surface_faces

    outer = outer_surface_faces(design, mesh)
    lin_outer = outer_surface_faces(design, lin)
    assert len(outer) == 4 * len(lin_outer)
    d_cav = np.abs(design.profile.cavity.signed_distance(v[np.unique(outer)], design.profile.flange_height))
    assert np.mean(d_cav < 1e-7) < 0.2  # a few nodes on the rim where skin meets bore
    # A user mesh gets straight mid-edge nodes.
    user = FingerMesh.from_quadratic(*add_midedge_nodes(lin.vertices, lin.tets))
    assert user.n_vertices == mesh.n_vertices and user.order == 2


def test_finger_sim_quadratic_tendon_solve():
    """FingerSim runs on quadratic tets: the tendon bends the finger, sensors read it, and the coarse quadratic
    mesh is much softer than the linear one (the linear mesh locks in the thin wall)."""
    design = FingerDesign.moe("hollow")
    out = {}
    for order in (1, 2):
        sim = FingerSim(design, material=Material(), config=SimConfig(element_size=8e-3, element_order=order))
        assert sim.order == order and sim.elements.shape[1] == (4 if order == 1 else 10)
        st = sim.solve(tendon_tension=[1.0, 0.0, 0.0, 0.0])
        assert st.converged, st.message
        tip = int(np.argmax(sim.rest_vertices[:, 1]))
        out[order] = (np.linalg.norm(st.vertices[tip] - sim.rest_vertices[tip]), st.sensor_strain,
                      st.tendon_length[0] - sim.tendon_rest_length[0])
    (t1, _, _), (t2, s2, dl2) = out[1], out[2]
    assert 0.012 < t2 < 0.020  # the converged 1 N tip is ~16.7 mm (docs/convergence.md)
    assert t2 > 1.05 * t1
    assert s2[0] < -0.02 and s2[3] < -0.02  # beside the pulled tendon: compressed
    assert dl2 < 0  # the pulled tendon shortens inside the finger
