"""The FEM core checked against physics: derivatives, patch test, analytic uniaxial and bending solutions."""

import numpy as np
import pytest

from kinesoft.sim import energy as ke
from kinesoft.sim.fem import ElasticBody, NewtonOptions, newton_minimize
from kinesoft.sim.linsolve import SPDSolver, available_backends
from kinesoft.sim.loads import Box, Cable, Capsule, Embedding, Sphere
from kinesoft.sim.terms import CableTerm, ContactTerm, DeadLoad
from meshes import box_mesh

E, NU = 0.17e6, 0.45


def _fd_gradient(f, x, h=1e-7):
    g = np.zeros(x.size)
    for i in range(x.size):
        xp, xm = x.copy().ravel(), x.copy().ravel()
        xp[i] += h
        xm[i] -= h
        g[i] = (f(xp.reshape(x.shape)) - f(xm.reshape(x.shape))) / (2 * h)
    return g.reshape(x.shape)


@pytest.fixture(scope="module")
def small():
    v, t = box_mesh((0.02, 0.01, 0.01), (2, 1, 1))
    rng = np.random.default_rng(0)
    x = v + 0.002 * rng.standard_normal(v.shape)  # a large, non-affine deformation
    mu, lam = ke.material_parameters(E, NU)
    return v, t, x, np.full(len(t), mu), np.full(len(t), lam)


def test_energy_is_zero_and_stationary_at_rest(small):
    v, t, _, mu, lam = small
    gn, vol = ke.precompute_elements(v, t)
    assert abs(ke.elastic_energy(v, t, gn, vol, mu, lam)) < 1e-15
    g = np.zeros_like(v)
    ke.elastic_gradient(v, t, gn, vol, mu, lam, g)
    assert np.abs(g).max() < 1e-12


def test_gradient_matches_finite_differences(small):
    v, t, x, mu, lam = small
    gn, vol = ke.precompute_elements(v, t)
    g = np.zeros_like(x)
    ke.elastic_gradient(x, t, gn, vol, mu, lam, g)
    gfd = _fd_gradient(lambda y: ke.elastic_energy(y, t, gn, vol, mu, lam), x)
    assert np.abs(g - gfd).max() < 1e-7 * np.abs(g).max()


def _dense_hessian(v, t, x, mu, lam, project=False):
    gn, vol = ke.precompute_elements(v, t)
    blocks = np.zeros((len(t), 12, 12))
    ke.elastic_hessian_assemble(x, t, gn, vol, mu, lam, project, np.arange(len(t) * 144), blocks.reshape(-1))
    h = np.zeros((x.size, x.size))
    for m in range(len(t)):
        d = (3 * t[m][:, None] + np.arange(3)).ravel()
        h[np.ix_(d, d)] += blocks[m]
    return h, blocks


def test_hessian_matches_finite_differences_and_projection_is_psd(small):
    v, t, x, mu, lam = small
    gn, vol = ke.precompute_elements(v, t)
    h, blocks = _dense_hessian(v, t, x, mu, lam)

    def grad(y):
        g = np.zeros_like(y)
        ke.elastic_gradient(y, t, gn, vol, mu, lam, g)
        return g.ravel()

    hfd = np.stack([_fd_gradient(lambda y, i=i: grad(y)[i], x).ravel() for i in range(x.size)])
    assert np.abs(h - hfd).max() < 1e-6 * np.abs(h).max()
    assert np.abs(h - h.T).max() < 1e-9 * np.abs(h).max()
    assert min(np.linalg.eigvalsh(b).min() for b in blocks) < 0  # this state is indefinite...
    _, pblocks = _dense_hessian(v, t, x, mu, lam, project=True)
    assert min(np.linalg.eigvalsh(b).min() for b in pblocks) > -1e-9 * np.abs(pblocks).max()  # ...projected not


def test_small_strain_limit_is_linear_elasticity():
    """Stress of a tiny strain equals Hooke's law with the requested E and nu."""
    mu, lam = ke.material_parameters(E, NU)
    v, t = box_mesh((0.01, 0.01, 0.01), (1, 1, 1))
    eps = 1e-6
    x = v * np.array([1 + eps, 1.0, 1.0])  # uniaxial strain (laterally constrained)
    gn, vol = ke.precompute_elements(v, t)
    g = np.zeros_like(x)
    ke.elastic_gradient(x, t, gn, vol, np.full(len(t), mu), np.full(len(t), lam), g)
    face = np.isclose(v[:, 0], 0.01)
    sigma = g[face, 0].sum() / 1e-4
    m_modulus = E * (1 - NU) / ((1 + NU) * (1 - 2 * NU))  # P-wave modulus
    assert sigma == pytest.approx(m_modulus * eps, rel=1e-4)


def test_patch_test_affine_boundary_gives_affine_interior():
    v, t = box_mesh((0.02, 0.02, 0.02), (3, 3, 3))
    a = np.array([[1.2, 0.1, 0.0], [0.05, 0.9, 0.1], [0.0, -0.1, 1.1]])
    target = v @ a.T + np.array([0.001, 0.0, -0.002])
    boundary = np.any(np.isclose(v, 0) | np.isclose(v, 0.02), axis=1)
    assert (~boundary).sum() == 8
    body = ElasticBody(v, t, np.repeat(boundary[:, None], 3, axis=1))
    body.set_material(*ke.material_parameters(E, NU), 1070.0)
    x0 = v.copy()
    x0[boundary] = target[boundary]
    res = newton_minimize(body, [], x0, SPDSolver(reuse=False))
    assert res.converged
    assert np.abs(res.x - target).max() < 1e-9


def _uniaxial_analytic(stretch, mu, lam):
    """Nominal stress [Pa] of the stable Neo-Hookean bar with free lateral faces.

    Lateral stretch t from dPsi/dt = 0:  mu (1 - s) + lam s (s t^2 - 1) = 0.
    """
    s = stretch
    t2 = (1 + mu * (s - 1) / (lam * s)) / s
    return mu * s - mu * t2 + lam * (s * t2 - 1) * t2


@pytest.mark.parametrize("stretch", [0.75, 1.25, 1.8])
def test_uniaxial_stretch_matches_analytic_curve(stretch):
    mu, lam = ke.material_parameters(E, NU)
    length, side = 0.03, 0.01
    v, t = box_mesh((length, side, side), (6, 2, 2))
    fixed = np.zeros_like(v, bool)
    ends = np.isclose(v[:, 0], 0) | np.isclose(v[:, 0], length)
    fixed[ends, 0] = True  # pulled ends slide freely laterally
    fixed[np.isclose(v[:, 1], 0), 1] = True  # symmetry planes remove rigid motion
    fixed[np.isclose(v[:, 2], 0), 2] = True
    body = ElasticBody(v, t, fixed)
    body.set_material(mu, lam, 1070.0)
    res = newton_minimize(body, [], v * np.array([stretch, 1, 1]), SPDSolver(reuse=False))
    assert res.converged
    g = np.zeros_like(v)
    body.add_gradient(res.x, g)
    nominal = g[np.isclose(v[:, 0], length), 0].sum() / side**2  # reaction force / rest area
    assert nominal == pytest.approx(_uniaxial_analytic(stretch, mu, lam), rel=0.01)
    # and the lateral contraction is the analytic one
    t_lat = np.sqrt((1 + mu * (stretch - 1) / (lam * stretch)) / stretch)
    assert res.x[:, 1].max() / side == pytest.approx(t_lat, rel=1e-3)


def test_cantilever_tip_deflection_matches_euler_bernoulli():
    """A slender bar (L/h = 10) under a small tip load: delta = P L^3 / (3 E I) within 10 %.

    Linear tets are stiff in bending; this needs 8 cells through the thickness at nu = 0.3
    (measured ratio 0.94; 0.79 with 4 cells; nu = 0.45 locks further: 0.84 with 8 cells).
    """
    e_mod, nu = 0.17e6, 0.3
    length, h, load = 0.1, 0.01, 1e-3
    v, t = box_mesh((length, h, h), (80, 8, 8))
    body = ElasticBody(v, t, np.repeat(np.isclose(v[:, 0], 0)[:, None], 3, axis=1))
    body.set_material(*ke.material_parameters(e_mod, nu), 1070.0)
    tip = np.isclose(v[:, 0], length)
    f = np.zeros_like(v)
    f[tip, 1] = -load / tip.sum()
    res = newton_minimize(body, [DeadLoad(f)], v, SPDSolver(reuse=False))
    assert res.converged
    delta = -(res.x[tip, 1] - v[tip, 1]).mean()
    delta_eb = load * length**3 / (3 * e_mod * h**4 / 12)
    assert delta / delta_eb == pytest.approx(1.0, abs=0.10)


def _cable_setup():
    v, t = box_mesh((0.04, 0.01, 0.01), (8, 2, 2))
    pts = np.stack([np.linspace(0.0, 0.035, 6), np.full(6, 0.008), np.full(6, 0.005)], axis=1)
    from scipy.spatial import Delaunay

    tri = Delaunay(v)  # box_mesh is convex: any containing tet works for the embedding test
    simplex = tri.find_simplex(pts)
    # barycentric in our own tets: locate by brute force
    tet_idx, bary = [], []
    for p in pts:
        x = v[t]
        dm = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
        lam = np.linalg.solve(dm, (p - x[:, 0])[:, :, None])[:, :, 0]
        b = np.concatenate([1 - lam.sum(1, keepdims=True), lam], axis=1)
        k = int(np.argmax(b.min(axis=1)))
        tet_idx.append(k)
        bary.append(b[k])
    assert np.all(simplex >= 0)
    return v, t, Embedding.from_located(t, np.array(tet_idx), np.array(bary))


def test_cable_length_derivatives_match_finite_differences():
    v, t, emb = _cable_setup()
    cable = Cable(emb)
    rng = np.random.default_rng(1)
    x = v + 0.001 * rng.standard_normal(v.shape)
    ln, g = cable.length_gradient(x)
    h = cable.length_hessian(x)
    assert ln == pytest.approx(cable.length(x))

    def with_local(y):  # full positions with the cable's vertices replaced by y: [V, 3]
        out = x.copy()
        out[cable.vertices] = y
        return out

    y0 = x[cable.vertices]
    assert np.abs(g - _fd_gradient(lambda y: cable.length(with_local(y)), y0)).max() < 1e-6
    hfd = np.stack([_fd_gradient(lambda y, i=i: cable.length_gradient(with_local(y))[1].ravel()[i], y0).ravel()
                    for i in range(y0.size)])
    assert np.abs(h - hfd).max() < 1e-4 * np.abs(h).max()


def test_cable_term_gradient_consistent_with_energy_both_modes():
    v, t, emb = _cable_setup()
    cable = Cable(emb)
    fixed = np.repeat(np.isclose(v[:, 0], 0)[:, None], 3, axis=1)
    body = ElasticBody(v, t, fixed, couplings=[(cable.vertices, cable.segment_cliques())])
    rng = np.random.default_rng(2)
    x = v + 0.0005 * rng.standard_normal(v.shape)
    for term in (CableTerm(body, 0, cable, tension=2.0),
                 CableTerm(body, 0, cable, target_length=cable.length(v) - 0.002, stiffness=1e3)):
        g = np.zeros_like(x)
        term.add_gradient(x, g)
        assert np.abs(g - _fd_gradient(term.energy, x)).max() < 1e-6


@pytest.mark.parametrize("obstacle", [Sphere((0.02, 0.012, 0.005), 0.004),
                                      Capsule((0.015, 0.012, 0.0), (0.04, 0.012, 0.01), 0.003),
                                      Box((0.02, 0.013, 0.005), (0.01, 0.004, 0.02))])
def test_contact_gradient_and_obstacle_pushes_the_bar_out(obstacle):
    v, t = box_mesh((0.04, 0.01, 0.01), (8, 2, 2))
    body = ElasticBody(v, t, np.repeat(np.isclose(v[:, 0], 0)[:, None], 3, axis=1))
    body.set_material(*ke.material_parameters(E, NU), 1070.0)
    surf = np.arange(len(v))
    ct = ContactTerm(body, surf, [obstacle], 1e4)
    rng = np.random.default_rng(3)
    x = v + 0.0003 * rng.standard_normal(v.shape)
    g = np.zeros_like(x)
    ct.add_gradient(x, g)
    assert np.abs(g - _fd_gradient(ct.energy, x, h=1e-8)).max() < 1e-3 * max(np.abs(g).max(), 1e-9)
    assert ct.energy(v) > 0  # the obstacle overlaps the rest shape
    res = newton_minimize(body, [ct], v, SPDSolver(reuse=False))
    assert res.converged
    phi, _ = obstacle.signed_distance(res.x)
    assert phi.min() > -2e-4  # penetration resolved to a fraction of a millimetre
    assert res.x[:, 1].min() < -1e-4  # the bar was pushed down (-y), away from the obstacle


def _tip_loaded_bar(cells):
    """A 50 x 10 x 10 mm bar clamped at x = 0: rest vertices [N, 3] m, its body, and a 0.02 N tip load [N, 3] N."""
    v, t = box_mesh((0.05, 0.01, 0.01), cells)
    body = ElasticBody(v, t, np.repeat(np.isclose(v[:, 0], 0)[:, None], 3, axis=1))
    body.set_material(*ke.material_parameters(E, NU), 1070.0)
    tip = np.isclose(v[:, 0], 0.05)
    f = np.zeros_like(v)
    f[tip, 1] = -0.02 / tip.sum()
    return v, body, f


@pytest.mark.parametrize("backend", available_backends())
def test_backends_agree_and_stale_factor_reuse_gives_same_answer(backend):
    v, body, f = _tip_loaded_bar((10, 2, 2))
    opts = NewtonOptions(tol_step=1e-10)
    ref = newton_minimize(body, [DeadLoad(f)], v, SPDSolver("superlu", reuse=False), opts)
    solver = SPDSolver(backend, reuse=True)
    a = newton_minimize(body, [DeadLoad(0.5 * f)], v, solver, opts)
    b = newton_minimize(body, [DeadLoad(f)], a.x, solver, opts)  # warm start, stale factor
    assert ref.converged and a.converged and b.converged
    assert np.abs(b.x - ref.x).max() < 1e-8
    assert b.factorizations <= 1 < b.iterations + 1


def test_no_oversolving_saves_cg_iterations_and_meets_the_same_stopping_test():
    """Warm-started loads on a stale factor: the linear solves stop at oversolve * tol_residual instead of
    the Eisenstat-Walker forcing alone. Every solve still passes the (unchanged) stopping test, the states
    agree to within the step tolerance, and far fewer CG iterations are spent (measured 121 against 209)."""
    v, body, f = _tip_loaded_bar((20, 4, 4))
    runs = {}
    for oversolve in (0.0, 0.1):  # 0: the forcing term alone (the old behaviour)
        opts = NewtonOptions(tol_step=1e-7, tol_residual=1e-5, oversolve=oversolve)
        solver = SPDSolver(reuse=True, max_cg=12, refactor_after=12)
        x, cg = v, 0
        for s in np.linspace(0.2, 1.5, 8):
            r = newton_minimize(body, [DeadLoad(s * f)], x, solver, opts)
            assert r.converged and r.residual < opts.tol_residual
            x, cg = r.x, cg + r.cg_iterations
        runs[oversolve] = (x, cg)
    (x_old, cg_old), (x_new, cg_new) = runs[0.0], runs[0.1]
    assert np.abs(x_new - x_old).max() < 1e-7
    assert cg_new < 0.8 * cg_old


def test_solves_run_with_one_blas_thread_and_give_the_same_answer():
    """SPDSolver limits BLAS to blas_threads (default 1; a 2-thread OpenBLAS made a hollow-finger solve 3.5x
    slower on 2 cores) during the solve only, and the answer does not depend on it."""
    import scipy.sparse as sp
    from threadpoolctl import threadpool_info, threadpool_limits

    def blas_threads_now() -> set[int]:
        return {lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"}

    rng = np.random.default_rng(0)
    m = sp.random(300, 300, density=0.02, random_state=1, format="csc")
    a = (m @ m.T + sp.eye(300) * 5.0).tocsc()
    b = rng.standard_normal(300)
    with threadpool_limits(2, user_api="blas"):  # a process that runs two BLAS threads
        before = blas_threads_now()
        seen = {}
        for n in (1, None):
            s = SPDSolver(reuse=False, blas_threads=n)
            inner = s._solve

            def spy(*args, s=s, inner=inner, n=n):
                seen[n] = blas_threads_now()
                return inner(*args)

            s._solve = spy
            seen[f"x{n}"] = s.solve(a, b)
        assert blas_threads_now() == before  # restored after the solve
    assert seen[1] == {1} and seen[None] == before
    np.testing.assert_allclose(seen["x1"], seen["xNone"], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(a @ seen["x1"], b, atol=1e-8)
    with pytest.raises(ValueError, match="blas_threads"):
        SPDSolver(blas_threads=0)
