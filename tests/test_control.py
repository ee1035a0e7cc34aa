"""Tests of kinesoft.control: servo safety (property tests), actuation directions and closed-loop convergence on a
coarse virtual hand, the loop's hold-on-NaN, the files, and a tiny end-to-end `run_track`.

The shape estimator is a stand-in (a linear strain -> vertex map fitted in ~1 s on simulated tendon poses), so
these tests do not depend on a trained model. One coarse virtual hand (~250 vertices per finger) is shared.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from threadpoolctl import threadpool_limits

import rigs
from kinesoft.control import (
    ActuationDirections,
    ActuationError,
    ServoGuard,
    ShapeController,
    ShapeControllerConfig,
    SimulatedClock,
    StrainControllerConfig,
    StrainFeedback,
    StrainTrackingController,
    actuation_path_for,
    default_gain_for,
    run_loop,
    sensitivity_weights,
    tip_weights,
)
from kinesoft.devices import CommandRangeError, ServoLimits
from kinesoft.sensing import SensorModel, check_resistance

torch.set_num_threads(1)

ELEMENT = 1e-2  # m: ~250-vertex finger meshes, a few ms per solve


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    # Threads fight over the 2 shared cores and make the simulator ~5x slower.
    with threadpool_limits(1):
        yield


# ---------------------------------------------------------------------------------------------------------------
# Synthetic controllers (no hand): the safety properties
# ---------------------------------------------------------------------------------------------------------------


def _directions(f: int = 3, n: int = 12, s: int = 4, gain: float = 4e-3) -> ActuationDirections:
    """Servo 0 along +z, servo 1 along +x, every vertex moving by `gain` m/rad (plant of a stiff finger)."""
    d = np.tile(np.array([[0.0, 1.0], [1.0, 0.0]]), (f, 1, 1))
    vj = np.broadcast_to(gain * d[:, None], (f, n, 2, 2)).copy()
    jac = np.tile(np.array([[-1.0, 0.2], [1.0, 0.3], [1.0, -0.2], [-1.0, -0.3]])[:s] * 0.03, (f, 1, 1))
    return ActuationDirections(directions=d, gains=np.full((f, 2), gain), strain_jacobian=jac, vertex_jacobian=vj)


def _limits(f: int = 3, lo: float = -1.5, hi: float = 1.5) -> ServoLimits:
    return ServoLimits(low=np.full((f, 2), lo), high=np.full((f, 2), hi))


special = st.sampled_from([np.nan, np.inf, -np.inf, 1e308, -1e308, 0.0])
values = st.one_of(st.floats(-1e3, 1e3, allow_nan=False), special)


@settings(max_examples=60, deadline=None)
@given(vertices=hnp.arrays(np.float64, (3, 12, 3), elements=values),
       target=hnp.arrays(np.float64, (3, 12, 3), elements=values),
       k_p=st.floats(1e-3, 400.0), max_rate=st.floats(1e-3, 50.0),
       lo=st.floats(-2.0, 0.5), width=st.floats(0.0, 3.0), start=hnp.arrays(np.float64, (3, 2), elements=values),
       steps=st.integers(1, 4))
def test_shape_controller_never_leaves_limits(vertices, target, k_p, max_rate, lo, width, start, steps):
    limits = _limits(lo=lo, hi=lo + width)
    ctl = ShapeController(_directions(), limits, ShapeControllerConfig(k_p=k_p, max_rate=max_rate))
    prev = ctl.reset(start)
    limits.check(prev)  # reset clips (non-finite -> the limit nearest 0)
    for _ in range(steps):
        out = ctl.update(vertices, target)
        limits.check(out.command)  # the hand's own check: raises CommandRangeError outside the limits
        assert np.all(np.abs(out.command - prev) <= ctl.guard.max_step * (1 + 1e-9) + 1e-12)
        bad = ~np.isfinite(vertices).all(axis=(1, 2)) | ~np.isfinite(target).all(axis=(1, 2))
        assert np.all(out.held[bad])  # a non-finite estimate or target holds that finger, flagged
        assert np.all(out.command[out.held] == prev[out.held])
        prev = out.command


@settings(max_examples=40, deadline=None)
@given(strain=hnp.arrays(np.float64, (3, 4), elements=values), target=hnp.arrays(np.float64, (3, 4), elements=values),
       k_s=st.floats(1e-3, 30.0), max_rate=st.floats(1e-3, 50.0), lo=st.floats(-2.0, 0.5), width=st.floats(0.0, 3.0))
def test_strain_controller_never_leaves_limits(strain, target, k_s, max_rate, lo, width):
    limits = _limits(lo=lo, hi=lo + width)
    cfg = StrainControllerConfig(k_s=k_s, max_rate=max_rate)
    ctl = StrainTrackingController(_directions().strain_jacobian, limits, cfg)
    prev = ctl.reset()
    for _ in range(3):
        out = ctl.update(strain, target)
        limits.check(out.command)
        assert np.all(np.abs(out.command - prev) <= ctl.guard.max_step * (1 + 1e-9) + 1e-12)
        bad = ~np.isfinite(strain).all(axis=1) | ~np.isfinite(target).all(axis=1)
        assert np.all(out.held[bad]) and np.all(np.isnan(out.error[out.held]))
        prev = out.command


@pytest.mark.parametrize("gain", [0.0, -1.0, -1e9, np.nan, np.inf, -np.inf, 1e12, "fast", None])
def test_invalid_gains_rejected_at_construction(gain):
    with pytest.raises(ValueError, match="k_p"):
        ShapeController(_directions(), _limits(), ShapeControllerConfig(k_p=gain))
    with pytest.raises(ValueError, match="k_s"):
        StrainTrackingController(_directions().strain_jacobian, _limits(), StrainControllerConfig(k_s=gain))


def test_unstable_gain_rejected_with_the_bound():
    d = _directions(gain=4e-3)  # loop gain = k_p * 4e-3: unstable from k_p = 500 rad/m
    ShapeController(d, _limits(), ShapeControllerConfig(k_p=450.0))
    with pytest.raises(ValueError, match=r"unstable.*k_p < 500"):
        ShapeController(d, _limits(), ShapeControllerConfig(k_p=600.0))
    assert default_gain_for(d, 0.5) == pytest.approx(125.0)


@pytest.mark.parametrize("field,value",
                         [("max_rate", 0.0), ("max_rate", np.nan), ("period", -0.01), ("period", np.inf)])
def test_invalid_rate_or_period_rejected(field, value):
    with pytest.raises(ValueError, match=field):
        ShapeController(_directions(), _limits(), replace(ShapeControllerConfig(), **{field: value}))


def test_rate_limit_and_hold_flags():
    ctl = ShapeController(_directions(), _limits(), ShapeControllerConfig(k_p=100.0, max_rate=2.0, period=0.01))
    v = np.zeros((3, 12, 3))
    t = v.copy()
    t[..., 2] = 0.05  # 5 cm along +z on every finger: asks for 5 rad on servo 0 -> cut to 0.02 rad/step
    t[1, 3, 0] = np.nan  # finger 1's target is broken
    out = ctl.update(v, t)
    assert out.held.tolist() == [False, True, False]
    np.testing.assert_allclose(out.command[[0, 2], 0], 0.02)
    assert out.saturated[0, 0] and not out.saturated[1].any()
    assert ctl.hold_count.tolist() == [0, 1, 0]


def test_weights_change_the_direction_and_are_validated():
    d = _directions(n=4)
    d.vertex_jacobian[:, 2:, 0] = [0.004, 0.0]  # servo 0 moves the distal half along x instead of z
    tip = d.weighted(np.array([0.0, 0.0, 1.0, 1.0]))
    np.testing.assert_allclose(tip.directions[:, 0], [[1.0, 0.0]] * 3, atol=1e-12)
    with pytest.raises(ValueError, match="all zero"):
        d.weighted(np.zeros(4))
    with pytest.raises(ValueError, match=">= 0"):
        d.weighted(np.array([1.0, -1.0, 1.0, 1.0]))
    assert sensitivity_weights(d).shape == (3, 4)
    w = tip_weights(np.array([[0.0, 0.0, 0.0], [0.0, 0.05, 0.0], [0.0, 0.1, 0.0]]))
    np.testing.assert_allclose(w, [0.0, 0.25, 1.0])


@settings(max_examples=40, deadline=None)
@given(r=hnp.arrays(np.float64, (3, 4), elements=st.one_of(st.floats(-10.0, 1e8), special)))
def test_strain_feedback_flags_what_sensing_flags(r):
    r0 = np.full((3, 4), 1e4)
    sm = SensorModel(r0=r0, kappa=np.full((3, 4, 2), 1.1))
    e = StrainFeedback(sm)(r)
    bad = check_resistance(r, r0).bad.any(axis=1)
    assert np.array_equal(np.isnan(e).any(axis=1), bad)
    if not bad.all():
        np.testing.assert_allclose(e[~bad], 1.1 * (np.sqrt(r[~bad] / 1e4) - 1.0))


def test_actuation_file_round_trip(tmp_path):
    d = _directions()
    d.estimator = {"kind": "linear", "design_hash": "abc", "weights_sha256": "123"}
    path = d.save(actuation_path_for(tmp_path / "cal" / "calibration.json"))
    assert path == tmp_path / "cal" / "actuation.json"
    back = ActuationDirections.load(path)
    np.testing.assert_allclose(back.directions, d.directions)
    np.testing.assert_allclose(back.vertex_jacobian, d.vertex_jacobian)
    assert json.loads(path.read_text())["units"]["gains"] == "m/rad"
    other = type("Est", (), {"kind": "linear", "design_hash": "xyz"})()
    with pytest.raises(ActuationError, match="design_hash"):
        back.check_estimator(other)
    path.write_text(path.read_text().replace('"format_version": 1', '"format_version": 9'))
    with pytest.raises(ActuationError, match="format_version"):
        ActuationDirections.load(path)


class _StubHand:
    """A Hand with fixed resistances (finger 1 reads NaN) that records the commands."""

    n_fingers, n_sensors = 3, 4

    def __init__(self):
        self.servo_limits = _limits()
        self.sent = []
        self.r = np.full((3, 4), 1e4)
        self.r[1, 2] = np.nan

    def read_resistance(self):
        return self.r.copy(), 0.0

    def command_servos(self, a):
        self.sent.append(self.servo_limits.check(a))

    def release_servos(self):
        pass

    def close(self):
        pass


def test_loop_holds_a_finger_with_a_broken_sensor():
    hand = _StubHand()
    sm = SensorModel.uncalibrated(np.full((3, 4), 1e4))
    ctl = StrainTrackingController(_directions().strain_jacobian, hand.servo_limits, sensor_model=sm)
    target = np.tile([-0.02, 0.02, 0.02, -0.02], (3, 1))  # a +z bend on every finger
    clock = SimulatedClock(lambda dt: None)
    log = run_loop(hand, ctl, lambda t: target, 0.1, clock=clock)
    assert len(log.t) == 10 and clock.now() == pytest.approx(0.1)
    assert log.held[:, 1].all() and not log.held[:, [0, 2]].any()
    assert np.all(log.command[:, 1] == 0.0) and np.all(np.diff(log.command[:, 0, 0]) > 0)
    assert len(hand.sent) == 11 and np.all(np.isfinite(log.step_seconds))


def test_control_does_not_import_the_simulator():
    code = ("import sys, kinesoft.control, kinesoft.control.track, kinesoft.control.bench; "
            "bad = [m for m in sys.modules if m.startswith(('kinesoft.sim', 'kinesoft.devices.virtual'))]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------------------------------------------------------
# On the virtual hand (coarse mesh) with a stand-in estimator
# ---------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_setup():
    return rigs.virtual_rig(ELEMENT, n_servo0=5)


def test_directions_point_the_expected_way(sim_setup):
    _, _, _, dirs = sim_setup
    # Servo 0 pulls tendon 0 (at +z) for positive angles: the fingers bend toward +z; servo 1 pulls tendon 1 (+x).
    assert np.all(dirs.directions[:, 0] @ np.array([0.0, 1.0]) > 0.95), dirs.directions
    assert np.all(dirs.directions[:, 1] @ np.array([1.0, 0.0]) > 0.95), dirs.directions
    assert np.all((dirs.gains > 1e-3) & (dirs.gains < 2e-2))  # m/rad of mean vertex displacement
    assert np.all(np.asarray(dirs.report["r2"]) > 0.9)
    assert dirs.strain_jacobian.shape == (3, 4, 2) and dirs.vertex_jacobian.shape[2:] == (2, 2)
    assert dirs.estimator["kind"] == "linear-stand-in" and dirs.calibration is None


def test_controllers_reach_a_reachable_shape(sim_setup):
    from kinesoft.devices.virtual import LoadFrame

    hand, clock, est, dirs = sim_setup
    sm = SensorModel.uncalibrated(np.asarray(dirs.report["r0"]))
    goal = np.array([[0.6, -0.4], [-0.5, 0.7], [0.8, 0.4]])  # rad, beyond the tendon slack

    def truth():
        return np.stack(hand._truth_for_evaluation().vertices)

    hand.command_servos(goal)
    clock.wait_until(clock.now() + 0.2)
    r, _ = hand.read_resistance()
    target_v = ShapeController(dirs, hand.servo_limits, estimator=est, sensor_model=sm).measure(r)
    target_s, true_goal = StrainFeedback(sm)(r), truth()
    start = 1e3 * np.linalg.norm(np.stack([s.rest_vertices for s in hand._sims]) - true_goal, axis=-1).mean()
    ctl = ShapeController(dirs, hand.servo_limits, ShapeControllerConfig(k_p=default_gain_for(dirs, 0.5)),
                          estimator=est, sensor_model=sm)
    for controller, target in ((ctl, target_v), (StrainTrackingController(
            dirs.strain_jacobian, hand.servo_limits, StrainControllerConfig(k_s=8.0), sensor_model=sm), target_s)):
        elsewhere = np.array([[-0.3, 0.3]] * 3)
        hand.apply_load(LoadFrame(pushes=((),) * 3, servo_angles=elsewhere))
        clock.wait_until(clock.now() + 0.1)
        log = run_loop(hand, controller, lambda t, tg=target: tg, 0.45, clock=clock, initial=elsewhere)
        err = 1e3 * np.linalg.norm(truth() - true_goal, axis=-1).mean(axis=-1)  # mm per finger, truth
        assert np.all(err < 0.4), (type(controller).__name__, err, start)
        assert not log.held.any() and np.all(np.isfinite(log.error[-1]))
        # (Not the commands themselves: under a strong servo-0 pull the finger shortens and tendon 1 goes slack,
        # so several servo-1 angles give the same shape.)
        print(type(controller).__name__, "final error mm", err, "from", start)


def test_command_out_of_range_is_refused_by_the_hand(sim_setup):
    hand = sim_setup[0]
    with pytest.raises(CommandRangeError):
        hand.command_servos(np.full((3, 2), 2.0))
    guard = ServoGuard(hand.servo_limits, max_rate=4.0, period=0.01)
    hand.servo_limits.check(guard.reset(np.full((3, 2), 9.0)))  # the guard clips what the hand would refuse


def test_run_track_end_to_end(tmp_path, sim_setup):
    from kinesoft.control.track import TrackConfig, run_track
    from kinesoft.hand import FingerDesign
    from kinesoft.shape import LinearShape
    from kinesoft.shape.samples import ShapeSamples

    # A real kinesoft.shape checkpoint (closed-form linear model) fitted on tendon poses of the stand-in data.
    est = sim_setup[2]
    rng = np.random.default_rng(0)
    s = rng.normal(0, 0.03, (40, 4))
    v = est.predict_frame(s)
    samples = ShapeSamples(rest_vertices=est.rest, surface_faces=np.zeros((0, 3), np.int64), vertices=v,
                           sensor_strain=s, trajectory=np.arange(40), push_force=np.zeros((40, 3)),
                           design_hash=FingerDesign.moe().design_hash())
    model = LinearShape.from_samples(samples)
    model.fit(samples)
    model.save(str(tmp_path / "est"))
    rep = run_track(TrackConfig(out=tmp_path / "track", estimator=str(tmp_path / "est"), element_size=ELEMENT,
                                duration=0.2, frame_dt=0.05, gestures=1, calibration_frames=6))
    assert rep.figure.is_file() and rep.figure.stat().st_size > 10_000
    summary = json.loads(rep.summary_path.read_text())
    for key in ("shape_controller", "strain_baseline"):
        assert summary[key]["steps"] == 20 and np.isfinite(summary[key]["error_mm_mean"])
    assert summary["step_us"]["shape"]["median"] > 0
    assert ActuationDirections.load(rep.actuation).n_fingers == 3
    assert summary["calibrated"] and summary["timings_s"]["calibration_s"] > 0  # calibrated on the hand first


def test_reachable_floor_is_near_zero_for_a_reference_the_tendons_made():
    from types import SimpleNamespace

    from kinesoft.control.bench import reachable_floor
    from kinesoft.devices.virtual import GapConfig, VirtualHand, VirtualHandConfig

    hand = VirtualHand(VirtualHandConfig(element_size=ELEMENT, gap=GapConfig(seed=1)))
    rest = np.stack([hand._shape_at_servos(f, np.zeros(2)) for f in range(3)])
    target = np.stack([hand._shape_at_servos(f, np.array([0.5, -0.3])) for f in range(3)])  # reachable
    ref = SimpleNamespace(t=np.array([0.0, 1.0]), true_vertices=np.stack([rest, target]))
    out = reachable_floor(SimpleNamespace(hand=hand, reference=ref), 1)
    assert out["frames"] == [1] and out["reference_deformation_mm_mean"] > 1.0
    assert out["floor_mm_mean"] < 0.1 * out["reference_deformation_mm_mean"]


class _LinearHand:
    """A noise-free Hand whose strains are linear in the servo angles, strain [F, S] = jac [F, S, J] @ angles,
    on a 400 Hz DAQ clock advanced by a SimulatedClock. Counts settles: settings it was read at (a command that
    changed the servos, then a read), the cost that matters (a servo move and wait on hardware, a FEM solve on
    the virtual hand)."""

    n_fingers, n_sensors = 3, 4

    def __init__(self, jac: np.ndarray):
        self.servo_limits = _limits()
        self.jac = jac
        self.r0 = np.full((3, 4), 1e4)
        self.angles = np.zeros((3, 2))
        self.time = 0.0
        self.settles = 0
        self._moved = True

    def advance(self, dt):
        self.time += dt

    def read_resistance(self):
        if self._moved:
            self.settles += 1
            self._moved = False
        strain = np.einsum("fsj,fj->fs", self.jac, self.angles)
        return self.r0 * (1.0 + strain) ** 2, np.floor(self.time * 400.0 + 1e-9) / 400.0

    def command_servos(self, a):
        a = self.servo_limits.check(a)
        self._moved |= not np.array_equal(a, self.angles)
        self.angles = a.copy()

    def release_servos(self):
        self._moved = True

    def close(self):
        pass


class _LinearEstimator:
    """strain [F, S] -> vertices [F, N, 3] m, linear (finger-independent map [S, N, 3])."""

    def __init__(self, n: int = 6):
        self.map = np.random.default_rng(3).normal(0.0, 0.05, (4, n, 3))

    def predict_frame(self, strain):
        return np.einsum("fs,snc->fnc", np.asarray(strain, np.float64), self.map)


def test_direction_fit_settle_count_and_time():
    """The default sweep reads 1 + 2 J settings (shared rest, +a, -a per servo) and waits ~1.7 s on MOE; the
    original sweep read 18 (17 moves). Both recover the plant of a linear hand."""
    from kinesoft.control import DirectionFitConfig, fit_actuation_directions

    jac = np.random.default_rng(2).normal(0.0, 0.02, (3, 4, 2))
    est = _LinearEstimator()
    plant = np.einsum("fsj,snc->fjc", jac, est.map.mean(axis=1)[:, None])[..., [0, 2]]  # [F, J, 2] m/rad
    truth = plant / np.linalg.norm(plant, axis=-1, keepdims=True)
    results = {}
    for name, cfg in (("default", DirectionFitConfig()), ("original", DirectionFitConfig.original())):
        hand = _LinearHand(jac)
        sm = SensorModel.uncalibrated(hand.r0)
        cal = type("Cal", (), {"sensor_model": lambda self, sm=sm: sm, "kappa": np.ones((3, 4, 2)),
                               "phi": np.zeros(3), "r0": hand.r0})()
        clock = SimulatedClock(hand.advance)
        dirs = fit_actuation_directions(hand, est, cal, config=cfg, clock=clock)
        np.testing.assert_allclose(dirs.directions, truth, atol=1e-6)
        np.testing.assert_allclose(dirs.strain_jacobian, jac, rtol=1e-6, atol=1e-9)
        assert np.all(hand.angles == 0.0)  # left at rest
        results[name] = (hand.settles, clock.now(), dirs.report["settles"])
    settles, seconds, reported = results["default"]
    assert settles == reported == 5, results  # a regression to more settles (e.g. revisiting the rest) fails here
    assert seconds <= 5 * (0.3 + 17 * 0.0025) + 1e-9, results
    assert results["original"][0] == 17  # 18 settings; servo 1's first rest is servo 0's last: no move


def test_session_variant_needs_an_estimator_of_that_finger(tmp_path, monkeypatch):
    import kinesoft.shape.checkpoint as ckpt
    from kinesoft.control.track import resolve_estimator
    from kinesoft.hand import FingerDesign
    from kinesoft.shape import DesignMismatchError

    # "pretrained" is the shipped model of the variant's finger: "moe" (hollow, the default), "moe_solid"
    model, info = resolve_estimator("pretrained", tmp_path, None, 10, variant="solid")
    assert info["name"] == "moe_solid" and model.design_hash == FingerDesign.moe("solid").design_hash()
    model, info = resolve_estimator("auto", tmp_path, None, 10, variant=None)
    assert info["name"] == "moe" and model.design_hash == FingerDesign.moe().design_hash()
    with pytest.raises(DesignMismatchError, match="finger design"):  # a checkpoint of the other finger
        resolve_estimator(str(ckpt.pretrained_dir("moe")), tmp_path, None, 10, variant="solid")
    model, info = resolve_estimator(str(ckpt.pretrained_dir("moe")), tmp_path, None, 10, variant=None)
    assert info["kind"] == "kinesoft" and model.n_outputs > 0
    # an installation without the variant's model says so by name
    monkeypatch.setattr(ckpt, "pretrained_dir", lambda name: tmp_path / "none" / name)
    with pytest.raises(ValueError, match="no shipped 'pretrained' estimator for MOE finger variant 'solid'"):
        resolve_estimator("pretrained", tmp_path, None, 10, variant="solid")
