"""Device protocols and the virtual devices: limits, the DAQ, the hidden truth, the depth camera."""

from __future__ import annotations

import dataclasses
import inspect
import math

import numpy as np
import pytest

from kinesoft.devices import Arm, CameraIntrinsics, CommandRangeError, DepthCamera, DepthNoise, DeviceError, Hand
from kinesoft.devices.virtual import (
    CameraConfig,
    GapConfig,
    HiddenTruth,
    LoadFrame,
    VirtualArm,
    VirtualDepthCamera,
    VirtualHand,
    VirtualHandConfig,
    draw_truth,
    surface_push,
)
from kinesoft.hand import HandDesign, Material, MaterialRange, MountPose, distance_to_triangles
from kinesoft.sensing import apply_kappa

COARSE = 8e-3  # ~350-vertex finger: ~0.05 s per solve


@pytest.fixture(scope="module")
def hand() -> VirtualHand:
    return VirtualHand(VirtualHandConfig(element_size=COARSE))


def _push(hand: VirtualHand, f: int, azimuth: float, force: float = 0.5):
    rest, surf = hand._rest_geometry(f)
    return surface_push(rest, surf, azimuth, 0.10, force)


def test_virtual_devices_implement_the_protocols(hand):
    cam = VirtualDepthCamera(hand)
    assert isinstance(hand, Hand)
    assert isinstance(cam, DepthCamera)
    assert isinstance(VirtualArm(), Arm)
    assert hand.n_fingers == 3 and hand.n_sensors == 4  # derived from the MOE HandDesign
    lim = hand.servo_limits
    assert lim.low.shape == lim.high.shape == (3, 2)
    assert np.all(lim.high == HandDesign.moe().fingers[0].servo_limit)


def test_servo_commands_out_of_range_raise_and_change_nothing():
    hand = VirtualHand(VirtualHandConfig(element_size=COARSE, gap=GapConfig.none()))
    ok = np.zeros((3, 2))
    ok[1, 0] = 0.5
    hand.command_servos(ok)
    hand.step(0.01)
    before = hand.read_resistance()[0]
    bad = ok.copy()
    bad[2, 1] = 1.6  # limit is 1.5 rad
    with pytest.raises(CommandRangeError, match=r"finger 2 servo 1 = 1.6 rad"):
        hand.command_servos(bad)
    bad[2, 1] = np.nan
    with pytest.raises(CommandRangeError, match="finger 2 servo 1"):
        hand.command_servos(bad)
    with pytest.raises(CommandRangeError, match=r"\[F, J\]"):
        hand.command_servos(np.zeros((3, 3)))
    hand.step(0.01)
    np.testing.assert_allclose(hand.read_resistance()[0], before)  # the rejected commands were not applied
    # Servo 0 of finger 1 pulls tendon 0 (+z side): the sensors nearest +z (45 and 315 deg) shorten.
    strain = hand._strain[1]
    assert strain[0] < -0.01 and strain[3] < -0.01
    arm = VirtualArm()
    pose = arm.wrist_pose()
    pose[0, 3] = 5.0
    with pytest.raises(CommandRangeError, match="workspace"):
        arm.move_to(pose)
    hand.close()
    with pytest.raises(DeviceError):
        hand.read_resistance()


def test_daq_clock_and_resistance_model():
    gap = dataclasses.replace(GapConfig(seed=3), noise=0.0, drift_rate=0.0, creep_fraction=0.0)
    hand = VirtualHand(VirtualHandConfig(element_size=COARSE, gap=gap))
    truth = hand._truth_for_evaluation()
    hand.apply_load(LoadFrame(pushes=tuple((_push(hand, f, 2.0 * f),) for f in range(3))))
    hand.step(0.0126)
    r, t = hand.read_resistance()
    assert r.shape == (3, 4) and t == pytest.approx(5 / 400)  # latest 400 Hz sample at t = 12.6 ms
    # R = R0 (1 + e / kappa(sign e))^2 (paper appendix), inverted with the true R0 and kappa.
    raw = np.sqrt(r / truth.r0) - 1.0
    e = hand._strain
    assert (e > 0.005).any() and (e < -0.005).any()
    np.testing.assert_allclose(apply_kappa(raw, truth.kappa), e, atol=1e-12)
    # Noise: successive samples differ by ~0.2 % of R, the same sample is returned within one period.
    noisy = VirtualHand(VirtualHandConfig(element_size=COARSE, gap=GapConfig(seed=3)))
    samples = []
    for _ in range(40):
        noisy.step(1 / 400)
        samples.append(noisy.read_resistance()[0])
    assert np.array_equal(noisy.read_resistance()[0], samples[-1])
    rel = np.std(np.asarray(samples) / np.mean(samples, axis=0), axis=0)
    assert 0.001 < rel.mean() < 0.004


def test_gap_defaults_are_realistic_and_seeded():
    hand = HandDesign.moe()
    lengths = np.full((3, 4), 0.08)
    t0, t0b, t1 = (draw_truth(GapConfig(seed=s), hand, lengths) for s in (0, 0, 1))
    assert np.array_equal(t0.kappa, t0b.kappa) and not np.array_equal(t0.kappa, t1.kappa)
    for tr in (t0, t1):
        assert tr.kappa.shape == (3, 4, 2) and np.all((tr.kappa >= 0.8) & (tr.kappa <= 1.25))
        assert np.all(np.abs(tr.phi) <= math.radians(5.0))
        centre = np.mean(MaterialRange().youngs_modulus)
        assert 0.2 <= abs(tr.material.youngs_modulus / centre - 1.0) <= 0.4
        # kappa = 1 / (1 + eps / L0): the length offsets reproduce the stretch factors.
        np.testing.assert_allclose(1.0 / (1.0 + tr.length_offset / lengths), tr.kappa[..., 0])
        assert tr.mounts[0].rotation.shape == (3, 3)
    none = draw_truth(GapConfig.none(), hand, lengths)
    assert np.all(none.kappa == 1.0) and np.all(none.phi == 0.0) and none.noise == 0.0


def _arrays_in(obj, depth=0):
    """Every ndarray / float / Material / MountPose reachable from obj (dataclasses, containers)."""
    if depth > 6:
        return
    if isinstance(obj, np.ndarray | float | Material | MountPose):
        yield obj
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            yield from _arrays_in(getattr(obj, f.name), depth + 1)
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _arrays_in(v, depth + 1)
    elif isinstance(obj, list | tuple):
        for v in obj:
            yield from _arrays_in(v, depth + 1)


def _carries_truth(value, truth: HiddenTruth) -> bool:
    """True if value holds a hidden array (same shape and values) or any single hidden number."""
    arrays = [truth.kappa, truth.length_offset, truth.phi, truth.r0, truth.drift_rate, truth.pulley_radius,
              truth.tendon_slack] + [np.asarray(m.rotation) for m in truth.mounts]
    numbers = np.concatenate([np.ravel(a) for a in arrays[:7]] + [[truth.material.youngs_modulus]])
    numbers = numbers[numbers != 0]  # slack can be exactly 0: not a secret
    for x in _arrays_in(value):
        if isinstance(x, Material):
            if x == truth.material:
                return True
            x = np.array([x.youngs_modulus])
        if isinstance(x, MountPose):
            x = np.asarray(x.rotation)
        a = np.asarray(x, dtype=float)
        if any(a.shape == s.shape and np.allclose(a, s) for s in arrays):
            return True
        if a.size and np.isin(a.ravel(), numbers).any():
            return True
    return False


def test_virtual_hand_never_exposes_its_truth(hand):
    truth = hand._truth_for_evaluation()
    assert np.any(truth.phi != 0) and np.any(truth.kappa != 1)
    # The detector itself finds truth where it is (so the checks below can fail).
    assert _carries_truth(hand._truth_for_evaluation(), truth)
    assert _carries_truth({"x": [float(truth.r0[1, 2])]}, truth)
    assert _carries_truth(truth.mounts[2], truth)
    # Protocol methods and properties return measurements only.
    cam = VirtualDepthCamera(hand)
    returned = [hand.read_resistance(), hand.servo_limits, hand.n_fingers, hand.n_sensors, cam.capture(),
                cam.extrinsics, hand.time]
    for value in returned:
        assert not _carries_truth(value, truth), value
    # No public attribute carries truth: the nominal design has the nominal mounts, the material is the design's.
    for obj in (hand, cam):
        for name, value in inspect.getmembers(obj):
            if name.startswith("_") or inspect.ismethod(value):
                continue
            assert not _carries_truth(value, truth), f"{type(obj).__name__}.{name} carries hidden truth"
    # Nor a recipe for it: the gap's seed stays private too.
    public = [v for k, v in inspect.getmembers(hand) if not k.startswith("_")]
    assert not any(isinstance(v, GapConfig | VirtualHandConfig) for v in public)
    for m, nominal in zip(hand.design.mounts, HandDesign.moe().mounts, strict=True):
        np.testing.assert_array_equal(m.rotation, nominal.rotation)


def test_camera_occlusion_and_points_on_the_true_surface():
    hand = VirtualHand(VirtualHandConfig(element_size=COARSE))
    hand.apply_load(LoadFrame(pushes=tuple((_push(hand, f, 1.0 + f),) for f in range(3))))
    hand.step(0.1)
    # Looking along +y through finger 0 (at -60 deg) at finger 1 (at +60 deg): finger 0 hides most of finger 1.
    cfg = CameraConfig(intrinsics=CameraIntrinsics.realsense_d405(424, 240), eye=(0.025, -0.30, 0.06),
                       target=(0.025, 0.0, 0.06), noise=DepthNoise(enabled=False))
    cam = VirtualDepthCamera(hand, cfg)
    _, labels = cam._capture_labelled()
    alone, _ = cam._capture_labelled(fingers=[1])
    assert len(alone) > 500
    assert (labels == 1).sum() < 0.5 * len(alone)
    # Noise-free points lie exactly on the true (phi-rotated) surface; with noise, within a few sigma of it.
    v, faces, _ = hand._true_surfaces()
    exact = cam.capture().points
    assert distance_to_triangles(exact, v, faces).max() < 1e-9
    noisy_cam = VirtualDepthCamera(hand, dataclasses.replace(cfg, noise=DepthNoise()))
    pc = noisy_cam.capture()
    assert pc.points.shape[1] == 3 and pc.extrinsics.shape == (4, 4)
    z = (pc.points - pc.extrinsics[:3, 3]) @ pc.extrinsics[:3, :3]
    ratio = distance_to_triangles(pc.points, v, faces) / cfg.intrinsics.depth_sigma(z[:, 2])
    assert np.median(ratio) < 1.0 and ratio.max() < 6.0
    assert 0.8 * len(exact) < len(pc.points) < len(exact)  # dropouts at grazing angles and at random
    # The camera sees the TRUE mounts: placing the same shapes with the nominal mounts fits worse.
    nominal = np.concatenate([m.apply(x) for m, x in
                              zip(hand.design.mounts, hand._truth_for_evaluation().vertices, strict=True)])
    assert distance_to_triangles(exact, nominal, faces).mean() > 1e-4
