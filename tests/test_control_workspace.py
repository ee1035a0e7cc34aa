"""Tests of the in-workspace virtual demonstrator (kinesoft.control.workspace_demo) and of the two-set control
bench: the pushes press within the friction cone and reproduce tendon-made shapes, the demonstration's frames
are released pushes toward drawn servo shapes, the floor search and its frames, the bench's JSON for both sets.

One coarse virtual hand (~250 vertices per finger, 10 mm elements) is shared; solves take a few ms each."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

import rigs
from kinesoft.control.bench import floor_frames_of, reachable_floor
from kinesoft.control.workspace_demo import (
    FingerPushFitter,
    WorkspaceDemoConfig,
    draw_peak_servo,
    true_shape,
    workspace_demonstration,
)

ELEMENT = 1e-2  # m

_one_thread = pytest.fixture(scope="module", autouse=True)(rigs.one_compute_thread)


@pytest.fixture(scope="module")
def hand():
    from kinesoft.devices.virtual import GapConfig, VirtualHand, VirtualHandConfig
    from kinesoft.sim import SimConfig

    return VirtualHand(VirtualHandConfig(element_size=ELEMENT, gap=GapConfig(seed=1),
                                         sim=SimConfig(tol_step=1e-5, tol_residual=1e-3)))


def _mean_mm(a: np.ndarray, b: np.ndarray) -> float:
    return 1e3 * float(np.linalg.norm(a - b, axis=-1).mean())


def test_push_fit_reproduces_a_tendon_shape_with_a_push_a_hand_can_make(hand):
    cfg = WorkspaceDemoConfig()
    fitter = FingerPushFitter(hand, 0, cfg)
    target = true_shape(hand, 0, servo=np.array([0.6, -0.2]))
    deformation = _mean_mm(target, fitter.rest)
    fit = fitter.fit(target)
    assert deformation > 2.0
    # Measured on this mesh: 15-25 % of the deformation (the tendon shortens the finger more than a push does);
    # doing nothing would leave 100 %.
    assert fit.residual_mm < 0.35 * deformation, (fit.residual_mm, deformation)
    assert fit.residual_mm == pytest.approx(_mean_mm(fit.vertices, target), rel=1e-9)
    used = np.any(fit.forces != 0, axis=1)
    assert used.any() and fit.n_patches == int(used.sum())
    for c, f in zip(np.asarray(fit.centres)[used], fit.forces[used], strict=True):
        n = fitter.normals[c]
        fn = float(f @ n)
        ft = float(np.linalg.norm(f - fn * n))
        assert fn < 0, "a demonstrator pushes, never pulls"
        assert ft <= np.sqrt(2) * cfg.friction * abs(fn) + 1e-9  # the friction pyramid lies inside this cone
        assert np.linalg.norm(f) < 5.0  # N: a hand's push, not a squeeze of cancelling forces
    # The pushes it reports make that shape on the released finger.
    again = true_shape(hand, 0, pushes=fit.pushes())
    assert _mean_mm(again, fit.vertices) < 0.05


def test_outward_normals_point_out(hand):
    fitter = FingerPushFitter(hand, 1, WorkspaceDemoConfig())
    surf = fitter.surface
    pts, n = fitter.rest[surf], fitter.normals[surf]
    side = pts[:, 1] < pts[:, 1].max() - 0.02
    radial = pts[side] * np.array([1.0, 0.0, 1.0])
    dot = np.einsum("kc,kc->k", n[side], radial)
    assert np.all(dot > -1e-9) and np.mean(dot > 0) > 0.8  # none inward; zero: flat faces (the base flange)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)


def test_demonstration_pushes_released_fingers_toward_drawn_tendon_shapes(hand):
    times = np.linspace(0.0, 0.6, 5)  # envelope 0, 0.81, 1, 0.81, 0: two levels to fit per finger
    cfg = WorkspaceDemoConfig(servo_fraction=0.6, min_angle=0.3)
    demo = workspace_demonstration(hand, times, 0.6, seed=3, gestures=1, cfg=cfg)
    assert len(demo.loads) == 5 and all(ld.servo_angles is None for ld in demo.loads)  # tendons slack
    assert all(p == () for p in demo.loads[0].pushes) and all(p == () for p in demo.loads[-1].pushes)
    lim = hand.servo_limits.high
    assert np.all(np.abs(demo.servo) <= 0.6 * lim + 1e-12)
    peak = int(np.argmax(np.abs(demo.servo).sum(axis=(1, 2))))
    assert np.all(np.abs(demo.servo[peak]).max(axis=1) >= 0.3)
    rest = np.stack([true_shape(hand, f) for f in range(3)])
    for f in range(3):  # each target is the tendon shape of its servo angles
        np.testing.assert_allclose(demo.targets[peak, f], true_shape(hand, f, servo=demo.servo[peak, f]), atol=2e-5)
    pushed = demo.force_n > 0
    assert pushed[peak].all() and not pushed[0].any()
    deform = 1e3 * np.linalg.norm(demo.targets - rest, axis=-1).mean(axis=-1)
    assert np.all(demo.residual_mm[pushed] < 0.4 * deform[pushed] + 0.05), (demo.residual_mm, deform)
    rep = demo.report()
    assert rep["pushed_frames"] == int(pushed.any(axis=1).sum()) and rep["fit_residual_mm_mean"] > 0
    json.dumps(rep)
    np.testing.assert_allclose(demo.servo[1], demo.servo[3])  # rise and fall share a level: one fit
    assert demo.loads[1].pushes == demo.loads[3].pushes


def test_peak_draw_is_seeded_and_beyond_the_slack(hand):
    cfg = WorkspaceDemoConfig(servo_fraction=0.7, min_angle=0.4)
    a = [draw_peak_servo(hand.servo_limits, cfg, np.random.default_rng(s)) for s in (1, 1, 2)]
    np.testing.assert_array_equal(a[0], a[1])
    assert not np.allclose(a[0], a[2])
    for u in a:
        assert np.all(np.abs(u) <= 0.7 * hand.servo_limits.high) and np.all(np.abs(u).max(axis=1) >= 0.4)


@pytest.mark.parametrize("kw", [{"servo_fraction": 0.0}, {"servo_fraction": 1.5}, {"min_angle": -0.1},
                                {"patch_depths": ()}, {"friction": -1.0}, {"iterations": 0}])
def test_bad_config_is_refused(kw):
    with pytest.raises(ValueError):
        WorkspaceDemoConfig(**kw)


def test_min_angle_beyond_the_drawable_range_is_refused(hand):
    with pytest.raises(ValueError, match="min_angle"):
        workspace_demonstration(hand, np.linspace(0, 0.2, 3), 0.2,
                                cfg=WorkspaceDemoConfig(servo_fraction=0.1, min_angle=1.0))


def test_floor_frames_are_span_middles_never_rest():
    assert floor_frames_of(41, 4).tolist() == [6, 16, 26, 36]
    assert floor_frames_of(2, 1).tolist() == [1]
    assert floor_frames_of(6, 5).tolist() == [1, 2, 3, 4, 5]  # every frame but the rest (view.teach relies on it)
    assert floor_frames_of(5, 10).tolist() == [1, 2, 3, 4]
    with pytest.raises(ValueError):
        floor_frames_of(1, 1)


def test_floor_search_uses_its_starts(hand):
    u = np.array([[0.7, -0.4], [-0.5, 0.6], [0.3, 0.8]])
    rest = np.stack([true_shape(hand, f) for f in range(3)])
    target = np.stack([true_shape(hand, f, servo=u[f]) for f in range(3)])
    ref = SimpleNamespace(t=np.array([0.0, 1.0]), true_vertices=np.stack([rest, target]))
    session = SimpleNamespace(hand=hand, reference=ref)
    started = reachable_floor(session, 1, starts=u[None, None], max_evals=4)
    assert started["floor_mm_mean"] < 0.02 and started["solves"] <= 3 * 4 + 3
    blind = reachable_floor(session, 1, max_evals=4)  # from rest only, 4 solves: far from it
    assert blind["floor_mm_mean"] > 5 * started["floor_mm_mean"] + 0.1
    assert started["floor_fraction_of_deformation"] < 0.01


def test_bench_control_reports_both_sets(hand, monkeypatch):
    """The bench end to end on the coarse mesh (uncalibrated, a 0.2 s reference at 50 Hz, a tiny floor search), with the
    rig's linear stand-in as the estimator."""
    import kinesoft.control.track as track
    from kinesoft.control.bench import BenchControlConfig, run_bench_control

    sim = hand._sims[0]  # tendon poses of the fixture hand's finger 0 (evaluation-only access, a test)
    poses = [sim.solve(servo_angles=np.array([a, b])) for a in np.linspace(-1, 1, 5) for b in np.linspace(-1, 1, 3)]
    est = rigs.LinearStandIn(sim.rest_vertices.copy(), np.array([p.sensor_strain for p in poses]),
                             np.array([p.vertices for p in poses]))
    monkeypatch.setattr(track, "resolve_estimator", lambda *a, **k: (est, {"kind": est.kind, "stand_in": True}))
    out = run_bench_control(BenchControlConfig(element_size=ELEMENT, calibrate=False, duration=0.2, frame_dt=0.1,
                                               rate_hz=50.0, gestures=1, floor_frames=1, floor_evals=4))
    assert set(out["sets"]) == {"in_workspace", "free"} and out["targets_on"] == "in_workspace"
    for name, block in out["sets"].items():
        for key in ("shape_controller", "strain_baseline"):
            b = block[key]
            assert np.isfinite(b["error_mm_mean"]) and b["mean_offset_axial_mm"] >= 0
            assert b["mean_offset_bending_plane_mm"] >= 0
        assert block["error_ratio"] == pytest.approx(block["shape_controller"]["error_mm_mean"]
                                                     / block["strain_baseline"]["error_mm_mean"])
        fl = block["reachable_floor"]
        assert fl["floor_mm_mean"] >= 0 and fl["reference_deformation_mm_mean"] > 0, name
        assert fl["floor_fraction_of_deformation"] == pytest.approx(fl["floor_mm_mean"]
                                                                    / fl["reference_deformation_mm_mean"])
        assert block["reference"]["demonstrator"] == name
        assert isinstance(block["targets"]["floor_met"], bool)
    assert out["sets"]["in_workspace"]["reference"]["push_fit"]["fit_residual_mm_mean"] > 0
    assert out["sets"]["free"]["reference"]["push_fit"] is None
    assert out["directions_fit_s"] > 0 and out["targets"] == out["sets"]["in_workspace"]["targets"]
    json.dumps(out, default=str)
