"""The world's speed-ups keep its answers: the kept broad-phase candidates find every contact ipctk's own build
finds and CCD on them never lets surfaces pass; the small contact Jacobian is dx/dq; the kept Newton pattern holds
the matrix its parts add up to; stale-factor CG reaches the steps fresh factorisations reach; the cable geometry
and the closed-form elastic Hessian agree with the reference computations."""

from __future__ import annotations

import numpy as np
import pytest

ipctk = pytest.importorskip("ipctk")

from kinesoft.hand import FingerDesign  # noqa: E402
from kinesoft.sim import FingerSim, SimConfig  # noqa: E402
from kinesoft.sim import energy as ke  # noqa: E402
from kinesoft.sim.terms import CableTerm  # noqa: E402
from kinesoft.world import RigidBody, World, WorldConfig, cylinder_mesh  # noqa: E402
from kinesoft.world.world import _NewtonPattern  # noqa: E402

SERVO = 1.2  # rad, the closing command of bench world's grasp


def grasp_world(**config) -> tuple[World, list[FingerSim]]:
    """bench world's scene: the coarse task hand (`task_hand`), fingers down, over a 50 g cylinder on the table."""
    from kinesoft.tasks.base import task_hand

    hd = task_hand()
    sims = [FingerSim(fd, config=SimConfig(element_size=8e-3)) for fd in hd.fingers]
    wrist = np.eye(4)
    wrist[:3, :3] = np.diag([1.0, -1.0, -1.0])
    wrist[:3, 3] = (0.0, 0.0, float(sims[0].rest_vertices[:, 1].max()) + 0.02)
    cyl = RigidBody("cylinder", cylinder_mesh(0.028, 0.03, 16), mass=0.05, position=(0.0, 0.0, 0.0301))
    return World(WorldConfig(**config), fingers=sims, mounts=hd.mounts, wrist=wrist, bodies=[cyl]), sims


def close(world: World, sims, servo: float) -> None:
    for k, s in enumerate(sims):
        world.set_finger_load(k, tendon_displacement=s.servo_to_tendon_displacement([servo, 0.0]))


def grip(world: World, sims) -> list:
    """Close on the cylinder (8 steps of 0.05 s to the full command), then hold (3 steps of 0.01 s)."""
    stats = []
    for i in range(8):
        close(world, sims, SERVO * (i + 1) / 8)
        stats.append(world.step(0.05))
    stats += [world.step(0.01) for _ in range(3)]
    return stats


@pytest.fixture(scope="module")
def runs():
    """The grip twice: Newton systems by CG on the last factor (the default) and by a fresh factorisation each
    iteration; each world with its step statistics and its state right after."""
    out = {}
    for reuse in (True, False):
        world, sims = grasp_world(reuse_factorization=reuse)
        stats = grip(world, sims)
        out[reuse] = (world, sims, stats, [f.x.copy() for f in world.fingers], world.bodies[0].pose()[1].copy())
    return out


@pytest.fixture(scope="module")
def gripping(runs):
    world, sims, stats, _, _ = runs[True]
    assert stats[-1].contacts > 0 and all(s.converged for s in stats)
    return world, sims


def test_kept_candidates_find_every_contact_and_ccd_on_them_never_passes_through(gripping):
    world, _ = gripping
    x = world.surface_positions()
    full = ipctk.NormalCollisions()
    full.build(world.mesh, x, world.config.dhat, 0.0, world.broad_phase)
    world._collision_cache = None
    kept = world._collisions(x)
    assert len(kept) == len(full) > 0
    e_full, e_kept = world.barrier(full, world.mesh, x), world.barrier(kept, world.mesh, x)
    assert e_kept == pytest.approx(e_full, rel=1e-12)
    rng = np.random.default_rng(3)
    stopped = 0
    for _ in range(12):  # random moves within the margin, many of them into the cylinder
        x1 = x + rng.uniform(-1, 1, x.shape) * 0.9 * world.config.contact_margin
        t_full = float(ipctk.compute_collision_free_stepsize(world.mesh, x, x1, 0.0, world.broad_phase,
                                                             world.narrow_phase))
        t = world._ccd(x, x1)
        assert 0.0 < t <= 1.0 and (t_full > 0.0)
        assert not ipctk.has_intersections(world.mesh, x + t * (x1 - x))
        stopped += t < 1.0
    assert stopped > 0  # the moves did run into something


def test_candidates_are_kept_while_nothing_moves_more_than_the_margin(gripping):
    world, _ = gripping
    world.step(0.01)  # holding: the vertices move far less than the margin
    kept = world._candidate_cache[1]
    world.step(0.01)
    assert world._candidate_cache[1] is kept
    lifted = world.wrist
    lifted[2, 3] += 2 * world.config.contact_margin
    world.set_wrist(lifted)
    world.step(0.01)
    assert world._candidate_cache[1] is not kept
    assert not world.has_intersections()


def _surface_at(world: World, c: int, eps: float) -> np.ndarray:
    """Surface positions [V, 3] m with generalised coordinate c moved by eps (m or rad)."""
    fx = [f.x.copy() for f in world.fingers]
    bq = [np.zeros(b.joint.n) for b in world.bodies]
    for k, f in enumerate(world.fingers):
        if f.offset <= c < f.offset + f.sim.body.n_free:
            fx[k].reshape(-1)[f.sim.body.free[c - f.offset]] += eps
    for k, b in enumerate(world.bodies):
        if b._offset <= c < b._offset + b.joint.n:
            bq[k][c - b._offset] += eps
    return world.surface_positions(fx, bq)


def test_contact_jacobian_is_the_derivative_of_the_surface_positions(gripping):
    world, _ = gripping
    world._layout()
    x = world.surface_positions()
    force = world.barrier.gradient(world._collisions(x), world.mesh, x).reshape(-1, 3)
    verts = np.flatnonzero(np.any(force != 0, axis=1))  # the touching vertices: fingers' and the cylinder's
    cols, jac = world._contact_jacobian(verts, [b.joint.derivatives() for b in world.bodies])
    body = world.bodies[0]
    assert set(range(body._offset, body._offset + body.joint.n)) <= set(cols.tolist())
    assert cols.min() < body._offset  # finger coordinates too
    eps = 1e-6
    for j, c in enumerate(cols):
        fd = (_surface_at(world, c, eps) - _surface_at(world, c, -eps))[verts].reshape(-1) / (2 * eps)
        np.testing.assert_allclose(jac[:, j], fd, rtol=0, atol=1e-6)
    # a coordinate the touching vertices do not move with is left out
    others = np.setdiff1d(np.arange(body._offset), cols)
    fd = (_surface_at(world, others[0], eps) - x)[verts]
    assert float(np.abs(fd).max()) == 0.0


def test_newton_pattern_holds_the_sum_of_its_blocks_and_grows_for_new_couplings():
    rng = np.random.default_rng(0)
    n = 9
    blocks, dense = [], np.zeros((n, n))
    for off, size in ((0, 4), (4, 3), (7, 2)):
        d = off + np.arange(size)
        blocks.append(np.add.outer(d * n, d).ravel())
    pattern = _NewtonPattern(n, blocks, layout=None)
    assert pattern.nnz == 16 + 9 + 4
    values = [rng.standard_normal(len(b)) for b in blocks]
    keys = np.array([2 * n + 5, 5 * n + 2, 8 * n + 0, 0 * n + 8, 1 * n + 1])  # couplings across blocks, one inside
    pos = pattern.locate(keys)
    assert pattern.nnz == 29 + 4  # the inside one was there already
    data = np.zeros(pattern.nnz)
    for k, (b, v) in enumerate(zip(blocks, values, strict=True)):
        data[pattern.block_pos[k]] += v
        np.add.at(dense, (b % n, b // n), v)
    cv = rng.standard_normal(len(keys))
    data[pos] += cv
    np.add.at(dense, (keys % n, keys // n), cv)
    np.testing.assert_allclose(pattern.matrix(data).toarray(), dense, rtol=0, atol=1e-15)
    again = pattern.locate(keys)
    np.testing.assert_array_equal(again, pos)  # known couplings: no growth, same positions


def test_stale_factor_cg_reaches_the_steps_fresh_factorisations_reach(runs):
    (_, _, s_cg, fx_cg, t_cg), (_, _, s_lu, fx_lu, t_lu) = runs[True], runs[False]
    assert all(s.converged for s in s_cg + s_lu) and s_cg[-1].contacts > 0
    tol = 0.1 * WorldConfig().tol_step  # both converge to tol_step; they agree far closer
    for a, b in zip(fx_cg, fx_lu, strict=True):
        assert float(np.abs(a - b).max()) < tol
    assert float(np.abs(t_cg - t_lu).max()) < tol
    assert sum(s.factorizations for s in s_lu) == sum(s.iterations for s in s_lu)
    assert sum(s.factorizations for s in s_cg) < 0.5 * sum(s.factorizations for s in s_lu)
    assert sum(s.cg_iterations for s in s_cg) > 0 and sum(s.cg_iterations for s in s_lu) == 0


def test_cable_term_geometry_matches_the_cable_and_is_computed_once_per_configuration():
    sim = FingerSim(FingerDesign.moe(), config=SimConfig(element_size=8e-3))
    x = sim.solve(servo_angles=[0.8, 0.0]).vertices
    for k, cable in enumerate(sim.cables):
        term = CableTerm(sim.body, k, cable, target_length=float(sim.tendon_rest_length[k]) - 3e-3)
        length, grad = term._geometry(x, "gradient")
        assert length == pytest.approx(cable.length(x), rel=1e-13)
        np.testing.assert_allclose(grad, cable.length_gradient(x)[1], rtol=0, atol=1e-12)
        hess = term._geometry(x, "hessian")
        ref = cable.length_hessian(x)
        np.testing.assert_allclose(hess, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
        assert term._geometry(x.copy(), "hessian") is hess  # the same configuration: no recomputation
        moved = x.copy()
        moved[cable.vertices[0]] += 1e-4
        assert term._geometry(moved, "length") == pytest.approx(cable.length(moved), rel=1e-13)
        assert term._geometry(moved, "hessian") is not hess


def _element_hessians_through_dp_df(x, body) -> np.ndarray:
    """Reference element Hessians [M, 12, 12] N/m: V G^T (dP/dF) G with dP_ij/dF_kl = mu d_ik d_jl + lam C_ij C_kl
    + s eps_ikm eps_jln F_mn (the stable Neo-Hookean of kinesoft.sim.energy, written out in numpy)."""
    g = body.grad_n  # [M, 4, 3]
    f = np.einsum("mai,maj->mij", x[body.tets], g)
    c = np.linalg.det(f)[:, None, None] * np.linalg.inv(f).transpose(0, 2, 1)  # cofactor
    s = body.lam * (np.linalg.det(f) - 1.0) - body.mu
    eps = np.zeros((3, 3, 3))
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        eps[i, j, k], eps[j, i, k] = 1.0, -1.0
    eye = np.eye(3)
    dpdf = (body.mu[:, None, None, None, None] * np.einsum("ik,jl->ijkl", eye, eye)[None]
            + body.lam[:, None, None, None, None] * np.einsum("mij,mkl->mijkl", c, c)
            + s[:, None, None, None, None] * np.einsum("ikp,jlq,mpq->mijkl", eps, eps, f))
    h = np.einsum("maj,mijkl,mbl->maibk", g, dpdf, g) * body.volume[:, None, None, None, None]
    return h.reshape(-1, 12, 12)


def test_closed_form_elastic_hessian_equals_the_dp_df_route():
    sim = FingerSim(FingerDesign.moe(), config=SimConfig(element_size=8e-3))
    body = sim.body
    rng = np.random.default_rng(1)
    # compressed and sheared, with noise: the cofactor-derivative part is far from its rest value
    y = body.rest @ np.array([[0.8, 0.3, 0.0], [0.0, 1.1, 0.2], [0.1, 0.0, 0.9]]) + 3e-4 * rng.standard_normal(
        body.rest.shape)
    blocks = np.zeros(len(body.tets) * 144)
    ke.elastic_hessian_assemble(y, body.tets, body.grad_n, body.volume, body.mu, body.lam, False,
                                np.arange(len(blocks)), blocks)
    ref = _element_hessians_through_dp_df(y, body).reshape(-1)
    np.testing.assert_allclose(blocks, ref, rtol=0, atol=1e-11 * np.abs(ref).max())
    # assembled over the free DOFs, against the gradient's finite differences along a direction
    exact = np.zeros(body.nnz)
    ke.elastic_hessian_assemble(y, body.tets, body.grad_n, body.volume, body.mu, body.lam, False,
                                body.elem_index, exact)
    v = np.zeros(y.size)
    v[body.free] = rng.standard_normal(len(body.free))
    v = v.reshape(y.shape)
    step = 1e-7
    gp, gm = np.zeros_like(y), np.zeros_like(y)
    body.add_gradient(y + step * v, gp)
    body.add_gradient(y - step * v, gm)
    fd = ((gp - gm) / (2 * step)).reshape(-1)[body.free]
    hv = body.matrix(exact) @ v.reshape(-1)[body.free]
    np.testing.assert_allclose(hv, fd, rtol=0, atol=1e-6 * np.abs(fd).max())


def test_a_singular_newton_matrix_falls_back_to_a_shifted_factor(gripping):
    """SPDSolver refuses a matrix with a zero pivot; the world then factors it shifted by a small multiple of its
    largest diagonal entry. (Simplicial CHOLMOD is LDL^T, which does not flag negative pivots, as before: an
    indefinite matrix gives a direction that Newton's descent test rejects for a gradient step.)"""
    import scipy.sparse as sp

    from kinesoft.world.world import StepStats

    world, _ = gripping
    n = 40
    b = np.linspace(1.0, 2.0, n)
    st = StepStats()
    x = world._solve(sp.diags(np.r_[0.0, np.ones(n - 1)], format="csc"), b, np.zeros((n, 0)), np.zeros(0), st)
    assert x is not None and np.all(np.isfinite(x)) and st.factorizations == 2
    np.testing.assert_allclose(x[1:], b[1:], rtol=1e-6)
    assert abs(x[0]) > 1e6  # the singular direction, 1 / (1e-8 of the largest pivot)
