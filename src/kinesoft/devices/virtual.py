"""Virtual devices: the simulator standing in for the MOE hand, a RealSense camera and an arm.

This is the only module where `kinesoft.sim` stands in for hardware. A `VirtualHand` owns a hidden *domain gap*
(`HiddenTruth`: material, per-sensor kappa, finger mount rotations phi, rest resistances, transmission errors,
noise, drift, creep) that calibration has to recover from resistances and point clouds alone. The truth lives in
private attributes and is never returned by a protocol method; benchmarks read it through
`VirtualHand._truth_for_evaluation()`, which nothing in shape/align/control/policy may call.

Physics is quasi-static: loads (servo commands, demonstrator pushes) change the equilibrium, which is solved
(warm-started, one FingerSim per finger) when the virtual clock next advances (`step`). Sensor dynamics (creep,
drift, noise) and the 400 Hz DAQ clock run on that virtual clock.

Resistance model (KineSoft paper, appendix "Details on Sensor Model"): true polyline strain e from the sim;
the real sensor, whose length is off by eps, reports e_obs = e / kappa_true(sign e) with kappa_true =
1 / (1 + eps / L0) (and a hysteresis gain making the compression factor differ); R = R0(t) (1 + e_sensor)^2
(1 + n), where e_sensor is e_obs through a small first-order creep, R0(t) drifts slowly and n is white noise.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from kinesoft.devices.camera import CameraIntrinsics, DepthNoise, depth_to_points, look_at, noisy_depth, render_depth
from kinesoft.devices.protocols import CommandRangeError, DeviceError, PointCloud, ServoLimits
from kinesoft.hand import HandDesign, Material, MaterialRange, MountPose
from kinesoft.sim import FingerSim, Push, SimConfig


def rotation_y(phi: float) -> np.ndarray:
    """[3, 3] rotation by phi rad about the finger's own axis (finger-frame y)."""
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotated_mount(mount: MountPose, phi: float) -> MountPose:
    """The mount turned by phi rad about the finger axis: p_hand = R (R_y(phi) p) + t (same convention as
    `kinesoft.align`)."""
    return MountPose(rotation=np.asarray(mount.rotation) @ rotation_y(phi), translation=mount.translation)


# ---------------------------------------------------------------------------------------------------------------
# Domain gap
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GapConfig:
    """How the hidden sim-to-real gap of a VirtualHand is drawn (all seeded by `seed`).

    kappa_range: each sensor's stretch factor kappa = 1 / (1 + eps / L0) is log-uniform in this range (the
        length offset eps follows from it); the compression factor is that times a hysteresis gain log-uniform
        in 1 / (1 + hysteresis) .. 1 + hysteresis, and both are clipped to kappa_range.
    phi_max_deg: each finger's mount is turned about its own axis by uniform(-phi_max, phi_max) deg.
    youngs_offset: true E = centre of `training_youngs_modulus` times (1 +- uniform(youngs_offset)), sign random
        (a batch of silicone outside the simulated training distribution's middle).
    r0_range: rest resistances, ohm, log-uniform.
    pulley_error: servo pulley radius relative error, uniform +-.
    tendon_slack: m, uniform per tendon: a pull smaller than this does nothing.
    noise: relative RMS resistance noise per DAQ sample.
    drift_rate: relative RMS of each sensor's linear R0 drift, 1/s.
    creep_fraction, creep_tau: a strain step first shows (1 - creep_fraction) of its size and creeps to the rest
        with time constant creep_tau s (viscoelastic conductive rubber).
    """

    seed: int = 0
    kappa_range: tuple[float, float] = (0.8, 1.25)
    hysteresis: float = 0.08
    phi_max_deg: float = 5.0
    training_youngs_modulus: tuple[float, float] = MaterialRange().youngs_modulus
    youngs_offset: tuple[float, float] = (0.2, 0.4)
    r0_range: tuple[float, float] = (8e3, 40e3)
    pulley_error: float = 0.05
    tendon_slack: tuple[float, float] = (0.0, 1.0e-3)
    noise: float = 0.002
    drift_rate: float = 2e-5
    creep_fraction: float = 0.02
    creep_tau: float = 1.5

    @classmethod
    def none(cls) -> GapConfig:
        """No gap at all: kappa = 1, phi = 0, the training-centre material, exact transmission, no noise."""
        return cls(kappa_range=(1.0, 1.0), hysteresis=0.0, phi_max_deg=0.0, youngs_offset=(0.0, 0.0),
                   pulley_error=0.0, tendon_slack=(0.0, 0.0), noise=0.0, drift_rate=0.0, creep_fraction=0.0)


@dataclass(frozen=True)
class HiddenTruth:
    """The virtual hand's real-world parameters (evaluation only; see `VirtualHand._truth_for_evaluation`).

    kappa: [F, S, 2] (stretch, compression) factors a perfect calibration would find. length_offset: [F, S] m
    (eps, the fabrication offset behind kappa's stretch factor). phi: [F] rad mount rotations about each finger
    axis. mounts: the true MountPose per finger. r0: [F, S] ohm at t = 0. drift_rate: [F, S] 1/s. material:
    the true Material. pulley_radius: [F, J] m. tendon_slack: [F, C] m. noise, creep_fraction, creep_tau: as in
    GapConfig. vertices: F arrays [N, 3] m, the current true shapes (finger frame). time: s.
    """

    kappa: np.ndarray
    length_offset: np.ndarray
    phi: np.ndarray
    mounts: tuple[MountPose, ...]
    r0: np.ndarray
    drift_rate: np.ndarray
    material: Material
    pulley_radius: np.ndarray
    tendon_slack: np.ndarray
    noise: float
    creep_fraction: float
    creep_tau: float
    vertices: tuple[np.ndarray, ...] = ()
    time: float = 0.0


def draw_truth(gap: GapConfig, hand: HandDesign, sensor_rest_length: np.ndarray) -> HiddenTruth:
    """Draw a HiddenTruth for `hand` (sensor_rest_length: [F, S] m). Fixed draw order, so a seed is a gap."""
    rng = np.random.default_rng([gap.seed, 0x6A9])  # own stream: independent of noise and trajectory seeds
    f_count = hand.n_fingers
    s_count = sensor_rest_length.shape[1]
    lo, hi = (math.log(v) for v in gap.kappa_range)
    k_stretch = np.exp(rng.uniform(lo, hi, (f_count, s_count)))
    h = math.log1p(gap.hysteresis)
    k_comp = np.clip(k_stretch * np.exp(rng.uniform(-h, h, (f_count, s_count))), *gap.kappa_range)
    kappa = np.stack([k_stretch, k_comp], axis=-1)
    length_offset = sensor_rest_length * (1.0 / k_stretch - 1.0)  # kappa = 1 / (1 + eps / L0)
    phi = np.radians(rng.uniform(-gap.phi_max_deg, gap.phi_max_deg, f_count))
    e_lo, e_hi = gap.training_youngs_modulus
    off = rng.uniform(*gap.youngs_offset) * rng.choice([-1.0, 1.0])
    base = hand.fingers[0].material
    material = Material(youngs_modulus=0.5 * (e_lo + e_hi) * (1.0 + off), poisson_ratio=base.poisson_ratio,
                        density=base.density)
    r0 = np.exp(rng.uniform(*(math.log(v) for v in gap.r0_range), (f_count, s_count)))
    drift = gap.drift_rate * rng.standard_normal((f_count, s_count))
    pulley = np.array([[fd.pulley_radius * (1.0 + rng.uniform(-gap.pulley_error, gap.pulley_error))
                        for _ in range(fd.n_servos)] for fd in hand.fingers])
    slack = np.array([rng.uniform(*gap.tendon_slack, fd.n_tendons) for fd in hand.fingers])
    mounts = tuple(rotated_mount(m, float(p)) for m, p in zip(hand.mounts, phi, strict=True))
    return HiddenTruth(kappa=kappa, length_offset=length_offset, phi=phi, mounts=mounts, r0=r0, drift_rate=drift,
                       material=material, pulley_radius=pulley, tendon_slack=slack, noise=gap.noise,
                       creep_fraction=gap.creep_fraction, creep_tau=gap.creep_tau)


# ---------------------------------------------------------------------------------------------------------------
# Virtual hand
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LoadFrame:
    """What acts on the hand from now on: pushes per finger (F tuples of Push, each in that finger's rest frame,
    as `kinesoft.sim.Push`) and servo_angles [F, J] rad, or None for released servos (slack tendons:
    kinesthetic teaching)."""

    pushes: tuple[tuple[Push, ...], ...]
    servo_angles: np.ndarray | None = None


@dataclass(frozen=True)
class VirtualHandConfig:
    """A simulated MOE hand with a hidden domain gap.

    hand: the nominal design (what the software believes; mounts without phi). element_size: finger mesh size
    for the simulation, m (None: the design default, ~1.6k vertices; 8e-3 is a coarse ~350-vertex test mesh).
    gap: how the truth is drawn. daq_rate: resistance sampling rate, Hz. noise_seed: DAQ noise stream.
    sim: simulator settings (its element_size is replaced by `element_size`).
    """

    hand: HandDesign = field(default_factory=HandDesign.moe)
    element_size: float | None = None
    gap: GapConfig = GapConfig()
    daq_rate: float = 400.0
    noise_seed: int = 0
    sim: SimConfig = SimConfig()


def _same_pushes(a: tuple[Push, ...], b: tuple[Push, ...]) -> bool:
    return len(a) == len(b) and all(
        np.array_equal(p.center, q.center) and np.array_equal(p.force, q.force) and p.radius == q.radius
        for p, q in zip(a, b, strict=True))


class VirtualHand:
    """Simulator-backed MOE hand implementing `kinesoft.devices.Hand`.

    >>> hand = VirtualHand(VirtualHandConfig(element_size=8e-3))
    >>> hand.command_servos(np.zeros((3, 2))); hand.step(0.05)
    >>> resistance, t = hand.read_resistance()            # [F, S] ohm, s

    Extra (virtual-only) controls: `apply_load` (a demonstrator's pushes), `step(dt)` (advance the clock),
    `time`. Everything that carries the hidden truth is private.
    """

    def __init__(self, config: VirtualHandConfig = VirtualHandConfig()):
        # The config names the gap's seed, a recipe for the truth: private like the truth itself.
        self._config = config
        self.design = config.hand  # nominal: no phi in these mounts
        self.daq_rate = float(config.daq_rate)
        """DAQ sampling rate, Hz."""
        self.element_size = config.element_size
        """Finger mesh size of the simulation, m (None: design default)."""
        sim_cfg = replace(config.sim, element_size=config.element_size)
        sims = [FingerSim(fd, config=sim_cfg) for fd in config.hand.fingers]
        if len({s.n_sensors for s in sims}) != 1:
            raise ValueError("VirtualHand needs the same number of sensors on every finger")
        truth = draw_truth(config.gap, config.hand, np.stack([s.sensor_rest_length for s in sims]))
        for s in sims:
            s.set_material(truth.material)
        self._sims = sims
        self._truth = truth
        self._rng = np.random.default_rng([config.noise_seed, 0xDA0])
        self._vertices = [s.rest_vertices.copy() for s in sims]
        self._strain = np.zeros((len(sims), sims[0].n_sensors))  # true polyline strain [F, S]
        self._e_slow = np.zeros_like(self._strain)  # creep state of the observed strain
        self._time = 0.0
        self._servo: np.ndarray | None = None
        self._pushes: tuple[tuple[Push, ...], ...] = tuple(() for _ in sims)
        self._dirty = np.zeros(len(sims), dtype=bool)  # fingers whose loads changed since the last solve
        self._sample_index = -1
        self._sample = np.zeros_like(self._strain)
        self._closed = False
        lim = np.array([[fd.servo_limit] * fd.n_servos for fd in config.hand.fingers])
        self._limits = ServoLimits(low=-lim, high=lim)
        self.stats = {"solves": 0, "solve_seconds": 0.0, "unconverged": 0}
        """Simulator bookkeeping: solves, total solve time s, solves that did not converge."""

    # -- Hand protocol ------------------------------------------------------------------------------------------
    @property
    def n_fingers(self) -> int:
        """F."""
        return len(self._sims)

    @property
    def n_sensors(self) -> int:
        """S, sensors per finger."""
        return int(self._strain.shape[1])

    @property
    def servo_limits(self) -> ServoLimits:
        """low/high [F, J] rad (the design's +-servo_limit)."""
        return ServoLimits(low=self._limits.low.copy(), high=self._limits.high.copy())

    @property
    def time(self) -> float:
        """Virtual clock, s."""
        return self._time

    def read_resistance(self) -> tuple[np.ndarray, float]:
        """Latest DAQ sample: (resistance [F, S] ohm, timestamp s = k / daq_rate). Two reads within one sample
        period return the same sample."""
        self._check_open()
        self._settle()
        k = int(math.floor(self._time * self.daq_rate + 1e-9))
        if k != self._sample_index:
            self._sample = self._resistance_sample(k / self.daq_rate)
            self._sample_index = k
        return self._sample.copy(), k / self.daq_rate

    def command_servos(self, angles: np.ndarray) -> None:
        """Servo targets [F, J] rad, reached at the next `step`. Raises CommandRangeError outside the limits
        (nothing is clipped)."""
        self._check_open()
        a = self._limits.check(angles)
        if self._servo is None:
            self._dirty[:] = True
        else:
            self._dirty |= np.any(a != self._servo, axis=1)
        self._servo = a.copy()

    def release_servos(self) -> None:
        """Disengage the servos: tendons slack, the fingers move only under pushes (kinesthetic mode)."""
        self._check_open()
        if self._servo is not None:
            self._servo = None
            self._dirty[:] = True

    @property
    def servos_held(self) -> bool:
        """True while the servos hold commanded angles, False once released (what the software last asked for:
        `kinesoft.control.feedback.servo_mode` reads it to give a mode-input estimator its `held` flag)."""
        return self._servo is not None

    def close(self) -> None:
        self._closed = True

    # -- virtual-only controls ------------------------------------------------------------------------------------
    def apply_load(self, load: LoadFrame) -> None:
        """Set the demonstrator's pushes (and the servo state) from `load`; takes effect at the next `step`."""
        self._check_open()
        if len(load.pushes) != self.n_fingers:
            raise ValueError(f"LoadFrame.pushes needs one tuple per finger ({self.n_fingers}), got {len(load.pushes)}")
        pushes = tuple(tuple(p) for p in load.pushes)
        for f, (new, old) in enumerate(zip(pushes, self._pushes, strict=True)):
            if not _same_pushes(new, old):
                self._dirty[f] = True
        self._pushes = pushes
        if load.servo_angles is None:
            self.release_servos()
        else:
            self.command_servos(load.servo_angles)

    def step(self, dt: float) -> None:
        """Advance the virtual clock by dt >= 0 s: re-solve the fingers if their loads changed, then let the
        sensors creep and drift for dt."""
        self._check_open()
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be a finite time >= 0 s, got {dt!r}")
        self._settle()
        tau = self._truth.creep_tau
        if dt > 0 and tau > 0:
            self._e_slow += (self._observed_strain() - self._e_slow) * (1.0 - math.exp(-dt / tau))
        self._time += dt

    # -- internals (truth) ----------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise DeviceError("VirtualHand is closed")

    def _tendon_displacement(self, f: int, servo: np.ndarray | None) -> np.ndarray | None:
        """Finger f's tendon pulls [C] m for servo angles [J] rad through the true transmission; None: released."""
        if servo is None:
            return None  # released: no cable term, the tendons are slack
        fd = self.design.fingers[f]
        d = np.zeros(fd.n_tendons)
        for j, (a, b) in enumerate(fd.servo_pairs):
            pull = self._truth.pulley_radius[f, j] * servo[j]
            d[a] += pull
            d[b] -= pull
        return d - self._truth.tendon_slack[f]  # slack eats the first part of every pull

    def _shape_at_servos(self, f: int, servo: np.ndarray) -> np.ndarray:
        """EVALUATION ONLY: finger f's true equilibrium [N, 3] m with servos at `servo` [J] rad and no push,
        solved aside (the hand's state is untouched)."""
        pulls = self._tendon_displacement(f, np.asarray(servo, float))
        return self._sims[f].solve(tendon_displacement=pulls).vertices

    def _settle(self) -> None:
        for f in np.flatnonzero(self._dirty):
            sim = self._sims[f]
            pulls = self._tendon_displacement(f, None if self._servo is None else self._servo[f])
            st = sim.solve(tendon_displacement=pulls, pushes=self._pushes[f], x0=self._vertices[f])
            if not st.converged:  # a poor warm start: retry from rest before accepting a partial solve
                st = sim.solve(tendon_displacement=pulls, pushes=self._pushes[f])
            self.stats["solves"] += 1
            self.stats["solve_seconds"] += float(st.seconds)
            self.stats["unconverged"] += int(not st.converged)
            self._vertices[f] = st.vertices
            self._strain[f] = st.sensor_strain
        self._dirty[:] = False

    def _observed_strain(self) -> np.ndarray:
        k = self._truth.kappa
        e = self._strain
        return e / np.where(e >= 0, k[..., 0], k[..., 1])

    def _resistance_sample(self, t: float) -> np.ndarray:
        tr = self._truth
        e_obs = self._observed_strain()
        e_sensor = e_obs - tr.creep_fraction * (e_obs - self._e_slow)
        r0_t = tr.r0 * (1.0 + tr.drift_rate * t)
        noise = tr.noise * self._rng.standard_normal(e_obs.shape)
        return r0_t * (1.0 + e_sensor) ** 2 * (1.0 + noise)

    def _true_surfaces(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Deformed surfaces in the hand frame placed by the TRUE mounts: (vertices [V, 3] m, faces [K, 3],
        finger index per face [K]). For the virtual camera only."""
        verts, faces, owner, offset = [], [], [], 0
        for f, sim in enumerate(self._sims):
            verts.append(self._truth.mounts[f].apply(self._vertices[f]))
            faces.append(sim.surface_faces + offset)
            owner.append(np.full(len(sim.surface_faces), f))
            offset += sim.n_vertices
        return np.concatenate(verts), np.concatenate(faces), np.concatenate(owner)

    def _truth_for_evaluation(self) -> HiddenTruth:
        """EVALUATION ONLY (benchmarks, tests): a copy of the hidden truth with the current true shapes.
        Calibration, shape estimation, control and policy code must never call this."""
        self._settle()
        return replace(copy.deepcopy(self._truth), vertices=tuple(v.copy() for v in self._vertices),
                       time=self._time)

    def _rest_geometry(self, f: int) -> tuple[np.ndarray, np.ndarray]:
        """Rest vertices [N, 3] m and surface vertex indices of finger f's simulation mesh (nominal geometry)."""
        return self._sims[f].rest_vertices, self._sims[f].surface_vertices


# ---------------------------------------------------------------------------------------------------------------
# Virtual depth camera
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraConfig:
    """A fixed depth camera looking at the hand.

    intrinsics: default a RealSense D405 at 848 x 480. eye, target: camera position and look-at point in the hand
    frame, m (default: 24 cm from the palm, above and to the side, looking down at the fingertips so every
    finger's bending is seen). up: image-up hint. noise: depth noise model. seed: noise stream.
    """

    intrinsics: CameraIntrinsics = field(default_factory=CameraIntrinsics.realsense_d405)
    eye: tuple[float, float, float] = (0.12, -0.14, 0.24)
    target: tuple[float, float, float] = (0.0, 0.0, 0.07)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    noise: DepthNoise = DepthNoise()
    seed: int = 0

    def extrinsics(self) -> np.ndarray:
        """[4, 4] camera -> hand."""
        return look_at(self.eye, self.target, self.up)


class SimDepthCamera:
    """What the simulated depth cameras share: a fixed pose and intrinsics, a seeded noise stream, `capture()`
    -> PointCloud in the hand frame, `close()`. A subclass gives `_capture_labelled()`: it calls
    `_ensure_open()`, builds its scene (vertices [V, 3] m hand frame, faces [T, 3], owner label per face [T])
    and returns `_render(...)`.

    hand: the VirtualHand whose clock stamps the clouds. config: needs intrinsics, noise, seed.
    extrinsics: [4, 4] camera -> hand (m). rng_salt: keeps each camera kind's noise stream its own.
    """

    def __init__(self, hand: VirtualHand, config, extrinsics: np.ndarray, rng_salt: int):
        self.config = config
        self._hand = hand
        self._extrinsics = extrinsics
        self._rng = np.random.default_rng([config.seed, rng_salt])
        self._closed = False

    @property
    def extrinsics(self) -> np.ndarray:
        """[4, 4] camera -> hand transform (m)."""
        return self._extrinsics.copy()

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.config.intrinsics

    def capture(self) -> PointCloud:
        """Points [P, 3] m in the hand frame of everything the camera sees now, with noise."""
        points, _ = self._capture_labelled()
        return PointCloud(points=points, extrinsics=self.extrinsics, timestamp=self._hand.time)

    def close(self) -> None:
        self._closed = True

    def _capture_labelled(self) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _ensure_open(self) -> None:
        if self._closed:
            raise DeviceError(f"{type(self).__name__} is closed")

    def _render(self, v: np.ndarray, faces: np.ndarray, owner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(points [P, 3] m hand frame, owner label per point [P]) of the scene v [V, 3] m, faces [T, 3], owner
        [T], as this camera sees it: z-buffer occlusion, then depth noise and dropouts."""
        intr = self.config.intrinsics
        img = render_depth(v, faces, intr, self._extrinsics)
        depth = noisy_depth(img, v, faces, intr, self._extrinsics, self.config.noise, self._rng)
        points, pix = depth_to_points(depth, intr, self._extrinsics)
        return points, owner[img.face.reshape(-1)[pix]]


class VirtualDepthCamera(SimDepthCamera):
    """A RealSense-like camera seeing a VirtualHand's true finger surfaces (true mounts incl. phi), with
    occlusion (z-buffer), depth noise and dropouts. Implements `kinesoft.devices.DepthCamera`."""

    def __init__(self, hand: VirtualHand, config: CameraConfig = CameraConfig()):
        super().__init__(hand, config, config.extrinsics(), rng_salt=0xCA3)

    def _capture_labelled(self, fingers: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(points [P, 3] m, finger index per point [P]); `fingers` restricts the scene to those fingers (to
        compare occluded and unoccluded views). Labels are ground truth: evaluation and tests only."""
        self._ensure_open()
        v, faces, owner = self._hand._true_surfaces()
        if fingers is not None:
            keep = np.isin(owner, np.asarray(fingers))
            faces, owner = faces[keep], owner[keep]
        return self._render(v, faces, owner)


# ---------------------------------------------------------------------------------------------------------------
# Virtual arm
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VirtualArmConfig:
    """A kinematic arm: the wrist teleports to any pose inside an axis-aligned workspace box (arm base frame,
    m) whose rotation is proper."""

    workspace_low: tuple[float, float, float] = (-0.6, -0.6, 0.0)
    workspace_high: tuple[float, float, float] = (0.6, 0.6, 0.8)
    home: tuple[float, float, float] = (0.4, 0.0, 0.3)


class VirtualArm:
    """Implements `kinesoft.devices.Arm`; out-of-workspace targets raise CommandRangeError."""

    def __init__(self, config: VirtualArmConfig = VirtualArmConfig()):
        self.config = config
        self._pose = np.eye(4)
        self._pose[:3, 3] = config.home
        self._closed = False

    def wrist_pose(self) -> np.ndarray:
        """[4, 4] hand frame -> arm base frame (m)."""
        if self._closed:
            raise DeviceError("VirtualArm is closed")
        return self._pose.copy()

    def move_to(self, pose: np.ndarray) -> None:
        """Wrist to pose [4, 4] (m); raises CommandRangeError for a non-rigid pose or one outside the box."""
        if self._closed:
            raise DeviceError("VirtualArm is closed")
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (4, 4) or not np.all(np.isfinite(p)):
            raise CommandRangeError(f"arm pose must be a finite [4, 4] transform, got shape {p.shape}")
        r = p[:3, :3]
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0 or not np.allclose(
                p[3], [0, 0, 0, 1]):
            raise CommandRangeError("arm pose is not a rigid transform (rotation must be proper)")
        lo, hi = np.asarray(self.config.workspace_low), np.asarray(self.config.workspace_high)
        t = p[:3, 3]
        if np.any(t < lo) or np.any(t > hi):
            raise CommandRangeError(
                f"arm target {t.tolist()} m is outside the workspace {lo.tolist()}..{hi.tolist()} m")
        self._pose = p.copy()

    def close(self) -> None:
        self._closed = True


# ---------------------------------------------------------------------------------------------------------------
# Simulated demonstrator
# ---------------------------------------------------------------------------------------------------------------


def surface_push(rest_vertices: np.ndarray, surface_vertices: np.ndarray, azimuth: float, height: float,
                 force: float, radius: float = 0.012, tangential: float = 0.0) -> Push:
    """A push at the rest-surface point of a finger nearest to height `height` m (finger y) and azimuth
    `azimuth` rad (direction (sin a, 0, cos a)), pressing inward with `force` N (plus `tangential` N along the
    finger's -y, a demonstrator's fingertip dragging toward the base)."""
    pts = np.asarray(rest_vertices)[np.asarray(surface_vertices)]
    direction = np.array([math.sin(azimuth), 0.0, math.cos(azimuth)])
    band = np.abs(pts[:, 1] - height) < 0.004
    if not band.any():
        raise ValueError(f"no surface vertex near height {height} m")
    cand = pts[band]
    centre = cand[np.argmax(cand @ direction)]
    return Push(center=tuple(centre), force=tuple(-force * direction + np.array([0.0, -tangential, 0.0])),
                radius=radius)


def kinesthetic_loads(hand: VirtualHand, frames: int, rng: np.random.Generator, *,
                      force: tuple[float, float] = (0.25, 0.8), heights: tuple[float, float] = (0.06, 0.11),
                      radius: float = 0.012, n_directions: int = 8, actuation_fraction: float = 0.2,
                      servo_fraction: float = 0.6) -> list[LoadFrame]:
    """A demonstrator's deformation sequence of `frames` LoadFrames that bends every finger from several
    directions (so each sensor sees both stretch and compression), plus some servo actuation.

    Each finger cycles through n_directions push azimuths (evenly spaced, a random phase per finger, jitter),
    at random heights in `heights` m with magnitudes in `force` N, tendons slack; a fraction
    `actuation_fraction` of the frames instead drives the servos to random angles within servo_fraction of the
    limit with no push.
    """
    f_count = hand.n_fingers
    phase = rng.uniform(0, 2 * math.pi, f_count)
    order = [rng.permutation(n_directions) for _ in range(f_count)]
    limits = hand.servo_limits
    loads: list[LoadFrame] = []
    n_push = 0
    for _t in range(frames):
        if rng.random() < actuation_fraction:
            angles = rng.uniform(servo_fraction * limits.low, servo_fraction * limits.high)
            loads.append(LoadFrame(pushes=tuple(() for _ in range(f_count)), servo_angles=angles))
            continue
        pushes = []
        for f in range(f_count):
            rest, surf = hand._rest_geometry(f)  # nominal geometry, not truth
            k = order[f][n_push % n_directions]
            az = phase[f] + 2 * math.pi * k / n_directions + rng.normal(0, 0.15)
            pushes.append((surface_push(rest, surf, az, rng.uniform(*heights), rng.uniform(*force), radius,
                                        tangential=rng.uniform(-0.05, 0.1)),))
        n_push += 1
        loads.append(LoadFrame(pushes=tuple(pushes), servo_angles=None))
    return loads

