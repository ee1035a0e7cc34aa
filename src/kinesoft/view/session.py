"""The hand as `kinesoft view` and `kinesoft teach` use it: devices from the hand config (virtual MOE hand by
default), a clock, the shape estimator, the sensor model, mounts, and one call that reads a frame.

    with open_session(SessionSpec()) as s:                   # virtual MOE hand, pretrained estimator
        fr = s.read_frame()                                  # one frame: DAQ window, strain, vertices, cloud

A frame spans 1 / frame_rate_hz s of hand time: `read_frame` collects the K DAQ samples of that window
(resistance_daq), then converts the last one (resistance -> strain -> vertices, faulty fingers NaN). On the
virtual hand the clock is simulated (the FEM solves while it "waits"), on a real hand it is wall time.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class SessionSpec:
    """Which hand, estimator and calibration; the frame and DAQ rates."""

    config: Path | None = None
    """Hand config TOML (`kinesoft hand check` documents it); None: the virtual MOE hand."""
    estimator: str = "pretrained"
    """Shape estimator: "pretrained" (the shipped MOE model) or a checkpoint directory."""
    calibration: Path | None = None
    """Calibration JSON (kinesoft calibrate) for this hand and estimator; None: R0 measured at rest, kappa = 1,
    phi = 0 (nothing may touch the fingers for the first 0.4 s)."""
    element_size: float | None = None
    """Virtual hand only: its simulation mesh size [m] (None: the hand config's, default mesh)."""
    frame_rate_hz: float = 10.0
    """Frames (policy steps) per second."""
    camera: bool = True
    """Capture the depth camera's cloud (when the hand config has a camera)."""
    points_per_frame: int = 512
    """P: the cloud is cropped to the workspace box and farthest-point sampled to exactly P points."""
    workspace_low: tuple[float, float, float] | None = None
    """Crop box low corner [m], hand frame (None: the policy's default box)."""
    workspace_high: tuple[float, float, float] | None = None
    """Crop box high corner [m], hand frame (None: the policy's default box)."""


@dataclass
class Frame:
    """One frame. timestamp s; resistance [F, S] ohm; resistance_daq [K, F, S] ohm (NaN-padded); strain [F, S];
    bad [F] bool (faulty fingers: NaN strain/vertices); vertices [F, N, 3] m finger frames; points [P, 3] m hand
    frame or None; wrist_pose [4, 4]."""

    timestamp: float
    resistance: np.ndarray
    resistance_daq: np.ndarray
    strain: np.ndarray
    bad: np.ndarray
    vertices: np.ndarray
    points: np.ndarray | None
    wrist_pose: np.ndarray


@dataclass
class Session:
    """An open hand session (see module doc). `virtual` is True for the simulator-backed hand, whose extra
    controls (apply_load, the evaluation-only truth) the virtual teacher uses."""

    spec: SessionSpec
    devices: Any
    clock: Any
    estimator: Any
    estimator_info: dict[str, Any]
    sensor_model: Any
    mounts: np.ndarray
    virtual: bool
    feedback: Any = None
    box: tuple[np.ndarray, np.ndarray] = field(default_factory=lambda: (np.zeros(3), np.ones(3)))

    @property
    def hand(self) -> Any:
        return self.devices.hand

    @property
    def camera(self) -> Any:
        return self.devices.camera if self.spec.camera else None

    @property
    def daq_rate_hz(self) -> float:
        cfg = getattr(self.devices, "config", None)
        rate = getattr(self.hand, "daq_rate", None) or (getattr(cfg.daq, "rate_hz", None) if cfg else None)
        return float(rate or 400.0)

    @property
    def daq_samples_per_frame(self) -> int:
        return max(1, int(round(self.daq_rate_hz / self.spec.frame_rate_hz)))

    def read_frame(self) -> Frame:
        """Advance one frame period collecting DAQ samples, then estimate the shape from the last one."""
        from kinesoft.control.feedback import as_numpy, estimate_frame, servo_mode

        hand, clock = self.hand, self.clock
        k = self.daq_samples_per_frame
        f, s = self.sensor_model.r0.shape
        daq = np.full((k, f, s), np.nan)
        t0 = clock.now()
        last_t, n = None, 0
        for i in range(k):
            clock.wait_until(t0 + (i + 1) / self.daq_rate_hz)
            r, t = hand.read_resistance()
            if t != last_t and n < k:
                daq[n] = r
                n += 1
                last_t = t
        r, t = hand.read_resistance()
        strain = self.feedback(r)
        bad = self.feedback.last_bad.copy()
        e = np.where(bad[:, None], 0.0, strain)  # the estimator never sees NaN; its output is masked instead
        held = servo_mode(hand)  # the hand's servo mode where it reports it; teaching otherwise: released
        v = as_numpy(estimate_frame(self.estimator, e, 0.0 if held is None else held)).astype(np.float64)
        v[bad] = np.nan
        points = None
        if self.camera is not None:
            from kinesoft.policy.geometry import prepare_cloud

            points, _ = prepare_cloud(self.camera.capture().points, self.box[0], self.box[1],
                                      self.spec.points_per_frame)
        arm = self.devices.arm
        wrist = arm.wrist_pose() if arm is not None else np.eye(4)
        return Frame(timestamp=float(t), resistance=np.asarray(r, float), resistance_daq=daq, strain=strain, bad=bad,
                     vertices=v, points=points, wrist_pose=np.asarray(wrist, float))

    def truth_vertices(self) -> np.ndarray | None:
        """EVALUATION ONLY (virtual hand): the simulator's true vertices [F, N_t, 3] m, finger frames."""
        if not self.virtual:
            return None
        return np.stack(self.hand._truth_for_evaluation().vertices)


def resolve_estimator(spec: str, variant: str | None = None) -> tuple[Any, dict[str, Any]]:
    """The shape estimator named by spec ("pretrained": the shipped model of the MOE finger `variant`, None the
    default; or a checkpoint directory) and a description."""
    from kinesoft.shape import load_estimator, load_pretrained, pretrained_name

    if spec == "pretrained":
        name = pretrained_name(variant)
        return load_pretrained(name), {"kind": "pretrained", "name": name}
    path = Path(spec)
    if not path.exists():
        raise ValueError(f"estimator {spec!r} is neither 'pretrained' nor an existing checkpoint directory")
    return load_estimator(path), {"kind": "checkpoint", "checkpoint": str(path)}


@contextlib.contextmanager
def open_session(spec: SessionSpec) -> Iterator[Session]:
    """Open the devices (servos released on exit, whatever the reason) and everything a frame needs."""
    from kinesoft.align import Calibration
    from kinesoft.control.clock import SimulatedClock, WallClock
    from kinesoft.control.directions import measure_rest_r0
    from kinesoft.control.feedback import StrainFeedback
    from kinesoft.data.demos import mount_matrix
    from kinesoft.devices.config import load_hand_config, open_devices
    from kinesoft.hand import HandDesign
    from kinesoft.policy.model import PolicyConfig
    from kinesoft.sensing import SensorModel

    if not (math.isfinite(spec.frame_rate_hz) and spec.frame_rate_hz > 0):
        raise ValueError(f"frame_rate_hz must be > 0, got {spec.frame_rate_hz!r}")
    cfg = load_hand_config(spec.config)
    if spec.element_size is not None and cfg.virtual:
        cfg = replace(cfg, sim=replace(cfg.sim, element_size=spec.element_size))
    estimator, info = resolve_estimator(spec.estimator)
    hand_design = HandDesign.moe()
    pc = PolicyConfig()
    box = (np.asarray(spec.workspace_low or pc.workspace_low, float),
           np.asarray(spec.workspace_high or pc.workspace_high, float))
    with open_devices(cfg) as dev:
        hand = dev.hand
        virtual = bool(cfg.virtual)
        # The virtual hand's physics runs on its own clock: waiting advances (and solves) it.
        clock = SimulatedClock(hand.step, hand.time) if virtual else WallClock()
        if spec.calibration is not None:
            cal = Calibration.load(spec.calibration)
            cal.check_estimator(estimator)
            sm = cal.sensor_model()
            mounts = np.stack([mount_matrix(m) for m in cal.mounts(hand_design)])
        else:
            sm = SensorModel.uncalibrated(measure_rest_r0(hand, clock))
            mounts = np.stack([mount_matrix(m) for m in hand_design.mounts])
        yield Session(spec=spec, devices=dev, clock=clock, estimator=estimator, estimator_info=info, sensor_model=sm,
                      mounts=mounts, virtual=virtual, feedback=StrainFeedback(sm), box=box)


def make_view(session: Session, *, host: str, port: int, colour_by: str = "strain", title: str = "kinesoft"):
    """A LiveView of the session's estimator mesh and mounts (needs viser)."""
    from kinesoft.hand import HandDesign
    from kinesoft.view.live import LiveView

    est = session.estimator
    return LiveView(est.surface_faces.cpu().numpy(), session.mounts, rest_vertices=est.rest_vertices.cpu().numpy(),
                    sensor_paths_rest=HandDesign.moe().fingers[0].sensors, host=host, port=port, title=title,
                    colour_by=colour_by)
