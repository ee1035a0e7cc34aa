"""The pretrained MOE shape estimator shipped in the package, checked against fresh simulations."""

import numpy as np
import pytest
import torch

from kinesoft.hand import FingerDesign, HandDesign
from kinesoft.shape import DesignMismatchError, load_pretrained
from kinesoft.sim import FingerSim, Push


@pytest.fixture(scope="module")
def est():
    return load_pretrained("moe", design=FingerDesign.moe())


@pytest.fixture(scope="module")
def sim():
    return FingerSim(FingerDesign.moe())


def test_pretrained_matches_the_moe_mesh(est, sim):
    rest = est.rest_vertices.cpu().numpy()
    assert rest.shape == sim.rest_vertices.shape
    assert np.abs(rest - sim.rest_vertices).max() < 1e-8  # stored as float32
    assert est.n_sensors == sim.n_sensors


def test_pretrained_refuses_another_design():
    other = HandDesign.moe().fingers[0]
    other = FingerDesign(pulley_radius=other.pulley_radius * 1.5)
    with pytest.raises(DesignMismatchError):
        load_pretrained("moe", design=other)


@pytest.mark.parametrize(("load", "max_ratio"), [("servo", 0.15), ("push", 0.4)])
def test_pretrained_reconstructs_unseen_simulations(est, sim, load, max_ratio):
    """Fresh solves (not in its training set) on the default (hollow) finger. Tendon bends: error < 15 % of the
    displacement (measured 0.034 mm on 3.6 mm). A kinesthetic push near the tip (servos released) is only partly
    observable from 4 sensors (measured: 1.6 mm error on a 7.3 mm mean displacement; the solid finger's estimator
    erred 1.3 mm on its 4.6 mm), so there the estimate must be well inside 40 % of the displacement."""
    from kinesoft.hand import Material

    sim.set_material(Material(youngs_modulus=0.2e6))
    if load == "servo":
        st = sim.solve(servo_angles=[0.7, -0.4])
    else:
        tip = sim.rest_vertices[np.argmax(sim.rest_vertices[:, 1])] - np.array([0, 0.015, 0])
        st = sim.solve(pushes=[Push(tip, (0.3, 0.0, 0.2), 0.02)])
    assert st.converged
    held = 1.0 if load == "servo" else 0.0  # the push is kinesthetic: servos released, tendons slack
    pred = est.predict(st.sensor_strain[None, None, :], held=held)[0, 0]  # [N, 3] m
    err = np.linalg.norm(pred - st.vertices, axis=1).mean()
    disp = np.linalg.norm(st.vertices - sim.rest_vertices, axis=1).mean()
    assert disp > 2e-3
    assert err < max_ratio * disp


def test_shipped_policy_loads_for_the_task_hands_estimator():
    """The KineSoft policy shipped for berry_pick runs with the shipped estimator of the task hand's finger
    (TASK_FINGER_VARIANT: the default, hollow, "moe") and the MOE hand (a mismatch raises by name, which is what
    this checks it does not), is refused beside the other finger's estimator, and a task without one says which
    are shipped."""
    from kinesoft.policy import Policy, PolicyCheckpointError, pretrained_policy_dir
    from kinesoft.policy.checkpoint import PolicyMismatchError
    from kinesoft.shape import pretrained_name
    from kinesoft.tasks.base import TASK_FINGER_VARIANT

    name = pretrained_name(TASK_FINGER_VARIANT)
    est = load_pretrained(name)
    other = load_pretrained("moe_solid" if name == "moe" else "moe")
    for task in ("berry_pick", "lid_flick"):
        d = pretrained_policy_dir(task)
        pol = Policy.load(d, design_hash=est.design_hash, n_vertices=int(est.rest_vertices.shape[0]), n_fingers=3,
                          n_sensors=int(est.n_sensors))
        with pytest.raises(PolicyMismatchError, match="finger design hash"):
            Policy.load(d, design_hash=other.design_hash, n_vertices=int(other.rest_vertices.shape[0]),
                        n_fingers=3, n_sensors=int(other.n_sensors))
        assert pol.spec.kind == "kinesoft" and pol.spec.n_vertices == est.rest_vertices.shape[0]
        assert pol.training_summary.get("epochs_run", 0) >= 1
        # berry_pick predates the per-finger shape-state scale (and loads as fitted, per component); lid_flick
        # was trained with it, and its normaliser shows it: one half-range per finger.
        assert pol.config.shape_state_scale == {"berry_pick": "component", "lid_flick": "finger"}[task]
        half = (0.5 * (pol.state_norm.high - pol.state_norm.low)).reshape(3, -1)
        assert torch.allclose(half, half[:, :1].expand_as(half), rtol=1e-4) is (task == "lid_flick")
    with pytest.raises(PolicyCheckpointError, match="berry_pick"):
        pretrained_policy_dir("juggling")
