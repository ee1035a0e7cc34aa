"""A virtual hand rig for the closed-loop tests (test_control, test_policy): a VirtualHand with its default
hidden gap, a quick linear shape estimator fitted on the nominal simulated finger, and fitted actuation
directions. Building it costs seconds, so each test module builds it once (module-scoped fixture)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np


class LinearStandIn:
    """strain [F, S] -> vertices [F, N, 3] m: least squares rest + [1, strain] @ W, fitted on simulated tendon
    poses of the nominal finger (a quick stand-in for the shape estimator)."""

    kind = "linear-stand-in"

    def __init__(self, rest: np.ndarray, strains: np.ndarray, vertices: np.ndarray):
        x = np.hstack([np.ones((len(strains), 1)), strains])
        y = (vertices - rest).reshape(len(strains), -1)
        self.w = np.linalg.lstsq(x, y, rcond=None)[0]
        self.rest = rest
        self.rest_vertices = rest

    def predict_frame(self, strain: np.ndarray) -> np.ndarray:
        x = np.hstack([np.ones((len(strain), 1)), np.asarray(strain, np.float64)])
        return self.rest + (x @ self.w).reshape(len(strain), -1, 3)

    def predict(self, strain: np.ndarray) -> np.ndarray:
        return np.stack([self.predict_frame(s) for s in strain])


def virtual_rig(element: float, n_servo0: int):
    """(hand, clock, estimator, directions). element: mesh size m. n_servo0: servo-0 angles in [-1, 1] rad the
    estimator is fitted on (x 3 servo-1 angles); more makes a better estimator, fewer a faster rig."""
    from kinesoft.control import DirectionFitConfig, SimulatedClock, fit_actuation_directions
    from kinesoft.devices.virtual import VirtualHand, VirtualHandConfig
    from kinesoft.hand import FingerDesign
    from kinesoft.sim import FingerSim, SimConfig

    sim_cfg = SimConfig(element_size=element, tol_step=1e-5, tol_residual=1e-3)
    sim = FingerSim(FingerDesign.moe(), config=sim_cfg)
    strains, verts, x0 = [], [], None
    for a in np.linspace(-1.0, 1.0, n_servo0):
        for b in np.linspace(-1.0, 1.0, 3):
            st_ = sim.solve(servo_angles=np.array([a, b]), x0=x0)
            x0 = st_.vertices
            strains.append(st_.sensor_strain)
            verts.append(st_.vertices)
    est = LinearStandIn(sim.rest_vertices.copy(), np.asarray(strains), np.asarray(verts))
    # The default hidden gap (kappa, material, slack, noise, drift) stays on: the controller must cope with it.
    hand = VirtualHand(VirtualHandConfig(element_size=element, sim=replace(sim_cfg, element_size=None)))
    clock = SimulatedClock(hand.step, hand.time)
    cfg = DirectionFitConfig(amplitudes=(0.5,), settle=0.05, samples=2, rest_samples=10, rest_settle=0.05)
    dirs = fit_actuation_directions(hand, est, None, config=cfg, clock=clock)
    return hand, clock, est, dirs


def one_compute_thread():
    """Generator for a module fixture: torch and BLAS on one thread for the module's duration (on a shared
    2-core machine a second thread makes each small training step several times slower, not faster)."""
    import torch
    from threadpoolctl import threadpool_limits

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    with threadpool_limits(1):
        yield
    torch.set_num_threads(n)
