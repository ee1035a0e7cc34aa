"""The MOE finger simulator: loads, tendons, sensors, contact and dynamics on the real finger mesh."""

import numpy as np
import pytest

from kinesoft.hand import FingerDesign
from kinesoft.sim import FingerSim, Push, SimConfig, Sphere


@pytest.fixture(scope="module")
def sim():
    return FingerSim(FingerDesign.moe())


def _tip(sim):
    return int(np.argmax(sim.rest_vertices[:, 1]))


def test_mesh_and_api_shapes(sim):
    n = sim.n_vertices
    assert 4500 <= n <= 6500  # the hollow default: 2.3 mm linear tets, two through the 4.25 mm wall
    assert sim.rest_vertices.shape == (n, 3) and sim.tets.shape[1] == 4
    assert sim.n_tendons == 4 and sim.n_sensors == 4
    assert sim.backend in ("cholmod", "superlu")


def test_zero_load_returns_rest_shape(sim):
    st = sim.solve()
    assert st.converged
    assert np.abs(st.vertices - sim.rest_vertices).max() < 1e-12
    assert np.abs(st.sensor_strain).max() < 1e-12
    assert np.all(st.tendon_tension == 0)


def test_antagonistic_tendons_bend_in_mirrored_directions(sim):
    """Tendon 0 runs along +z and tendon 2 along -z: pulling each bends the tip to its own side."""
    tip = _tip(sim)
    for a, b, axis in ((0, 2, 2), (1, 3, 0)):
        ta, tb = np.zeros(4), np.zeros(4)
        ta[a] = tb[b] = 1.0
        da = sim.solve(tendon_tension=ta).vertices[tip] - sim.rest_vertices[tip]
        db = sim.solve(tendon_tension=tb).vertices[tip] - sim.rest_vertices[tip]
        assert da[axis] > 0.005 and db[axis] < -0.005  # > 5 mm towards the pulled side
        assert da[axis] == pytest.approx(-db[axis], rel=0.05)  # mirror images (mesh is not exactly symmetric)
        assert da[1] == pytest.approx(db[1], rel=0.05, abs=2e-4)


def test_displacement_control_reproduces_tension_control(sim):
    pull = sim.servo_to_tendon_displacement([0.6, -0.3])
    by_disp = sim.solve(tendon_displacement=pull)
    assert by_disp.converged
    # The pulled cables carry tension, the released ones go slack.
    assert by_disp.tendon_tension[0] > 0.1 and by_disp.tendon_tension[3] > 0.05
    assert by_disp.tendon_tension[2] == 0 and by_disp.tendon_tension[1] == 0
    # The servo's cable is as long as it was told (up to its small elastic stretch T / k).
    taut = by_disp.tendon_tension > 0
    target = sim.tendon_rest_length - pull
    stretch = by_disp.tendon_tension / sim.config.tendon_stiffness
    np.testing.assert_allclose(by_disp.tendon_length[taut], (target + stretch)[taut], atol=1e-9)
    by_tension = sim.solve(tendon_tension=by_disp.tendon_tension)
    assert by_tension.converged
    assert np.abs(by_tension.vertices - by_disp.vertices).max() < 2e-6
    # servo_angles is the same as the displacement it maps to
    by_servo = sim.solve(servo_angles=[0.6, -0.3])
    assert np.abs(by_servo.vertices - by_disp.vertices).max() < 1e-9


def test_slack_cable_carries_nothing(sim):
    st = sim.solve(tendon_displacement=[-0.003, -0.001, -0.002, 0.0])
    assert np.all(st.tendon_tension == 0)
    assert np.abs(st.vertices - sim.rest_vertices).max() < 1e-12


def test_sensors_beside_pulled_tendon_compress_more_than_opposite(sim):
    """Sensors sit at 45/135/225/315 deg; tendon 0 is at 0 deg, so sensors 0 and 3 are beside it."""
    st = sim.solve(tendon_tension=[1.5, 0, 0, 0])
    s = st.sensor_strain
    beside, opposite = s[[0, 3]], s[[1, 2]]
    assert beside.max() < -0.01  # clearly compressed (> 1 % strain)
    assert beside.max() < opposite.min() - 0.01
    assert beside[0] == pytest.approx(beside[1], rel=0.1)  # the two beside it read alike
    # Opposite sensors: the tendon also compresses the finger axially; with the default layout
    # (sensors 2.5 mm inside the surface) they read positive, i.e. they sit beyond the neutral axis.
    assert np.all(opposite > 0)


def test_push_bends_towards_force_and_reaction_balances_it(sim):
    tip = _tip(sim)
    center = sim.rest_vertices[tip] - np.array([0, 0.01, 0])
    force = np.array([0.5, 0.0, 0.0])
    st = sim.solve(pushes=[Push(center, force, radius=0.02)])
    assert st.converged
    assert st.vertices[tip, 0] - sim.rest_vertices[tip, 0] > 0.002
    g = np.zeros_like(st.vertices)
    sim.body.add_gradient(st.vertices, g)  # elastic force on vertices = -g
    reaction = g[sim.fixed].sum(axis=0)  # force the clamp exerts, balancing the elastic pull on it
    np.testing.assert_allclose(reaction + force, 0.0, atol=1e-3 * np.linalg.norm(force))
    assert np.linalg.norm(reaction) == pytest.approx(0.5, rel=1e-3)


def test_push_outside_finger_is_an_error(sim):
    with pytest.raises(ValueError, match="touches no surface vertex"):
        sim.solve(pushes=[Push((1.0, 1.0, 1.0), (0.1, 0, 0), 0.01)])


def test_obstacle_stops_the_bending_finger(sim):
    tip = _tip(sim)
    free = sim.solve(tendon_tension=[0, 1.5, 0, 0])
    bend = free.vertices[tip] - sim.rest_vertices[tip]
    # A sphere half way along the tip's free path.
    c = sim.rest_vertices[tip] + 0.5 * bend + np.array([0.012, 0, 0]) * np.sign(bend[0])
    blocked = sim.solve(tendon_tension=[0, 1.5, 0, 0], obstacles=[Sphere(tuple(c), 0.01)])
    assert blocked.converged
    assert abs(blocked.vertices[tip, 0] - sim.rest_vertices[tip, 0]) < abs(bend[0]) * 0.9
    phi, _ = Sphere(tuple(c), 0.01).signed_distance(blocked.vertices[sim.surface_vertices])
    assert phi.min() > -5e-4
    assert np.linalg.norm(blocked.contact_force) > 0.01


def test_dynamics_overshoots_then_settles_to_the_static_solution(sim):
    tendon = [0, 0, 0.8, 0]
    static = sim.solve(tendon_tension=tendon)
    tip = _tip(sim)
    static_tip = static.vertices[tip, 2] - sim.rest_vertices[tip, 2]
    st, path = None, []
    for _ in range(6):  # a suddenly applied load: inertia carries the tip past equilibrium
        st = sim.step(st, 0.02, tendon_tension=tendon)
        assert st.converged and st.velocity is not None
        path.append(st.vertices[tip, 2] - sim.rest_vertices[tip, 2])
    assert abs(path[0]) < abs(static_tip)  # the first 20 ms move only part of the way
    assert max(abs(p) for p in path) > 1.1 * abs(static_tip)
    st = None
    for _ in range(16):  # implicit Euler damps: it comes to rest at the quasi-static solution
        st = sim.step(st, 0.05, tendon_tension=tendon)
    assert np.abs(st.vertices - static.vertices).max() < 1e-6
    assert np.abs(st.velocity).max() < 1e-4


def test_bad_inputs_are_rejected_with_clear_errors(sim):
    with pytest.raises(ValueError, match="outside the limit"):
        sim.solve(servo_angles=[10.0, 0.0])
    with pytest.raises(ValueError, match="NaN"):
        sim.solve(servo_angles=[np.nan, 0.0])
    with pytest.raises(ValueError, match="cannot push"):
        sim.solve(tendon_tension=[-1.0, 0, 0, 0])
    with pytest.raises(ValueError, match="at most one"):
        sim.solve(tendon_tension=[0, 0, 0, 0], servo_angles=[0, 0])


def test_unconverged_solve_is_flagged_not_returned_as_data():
    sim = FingerSim(FingerDesign.moe(), config=SimConfig(max_iterations=1))
    st = sim.solve(tendon_tension=[0, 2.0, 0, 0])
    assert not st.converged
    assert st.residual > sim.config.tol_residual
    assert "no convergence" in st.message
