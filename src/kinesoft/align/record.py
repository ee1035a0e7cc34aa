"""Recording a calibration session: rest resistances, then synchronised resistance + point-cloud frames while the
fingers are deformed.

`record_session` needs only the device protocols (a real hand and camera work the same, with a person pushing
the fingers while `advance` waits). `run_record` is the `kinesoft record` entry point; it drives the virtual hand
with a simulated demonstrator (`kinesoft.devices.virtual` is imported lazily, only there).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.align.recording import Recording
from kinesoft.devices.protocols import DepthCamera, Hand
from kinesoft.sensing import check_resistance, estimate_r0, raw_strain


def record_session(hand: Hand, camera: DepthCamera, frames: int, advance: Callable[[int], None], *,
                   rest_samples: int = 100, rest_wait: Callable[[], None] | None = None, progress: bool = True,
                   hand_design: dict[str, Any] | None = None, meta: dict[str, Any] | None = None) -> Recording:
    """Record `rest_samples` DAQ samples at rest (servos released, nobody touching) for R0, then `frames` frames.

    advance(t) is called before frame t: it moves the fingers (a simulated demonstrator) or waits while a person
    does. rest_wait() is called between rest samples (waits one DAQ period). Each frame pairs the camera's points
    with the DAQ sample read right after capture.
    """
    from tqdm.auto import tqdm

    hand.release_servos()
    rest = []
    last_t = None
    for _ in range(rest_samples):
        if rest_wait is not None:
            rest_wait()
        r, t = hand.read_resistance()
        if t != last_t:  # count distinct DAQ samples only
            rest.append(r)
            last_t = t
    rest_r = np.asarray(rest) if rest else np.zeros((0, hand.n_fingers, hand.n_sensors))
    r0 = estimate_r0(rest_r)
    res, ts, pts, ext, pts_t, held = [], [], [], [], [], []
    for t in tqdm(range(frames), desc="record", unit="frame", disable=not progress, leave=False):
        advance(t)
        pc = camera.capture()
        r, tr = hand.read_resistance()
        res.append(r)
        ts.append(tr)
        pts.append(pc.points)
        ext.append(pc.extrinsics)
        pts_t.append(pc.timestamp)
        h = getattr(hand, "servos_held", None)  # a hand that reports its servo mode (the virtual one does)
        held.append(None if h is None else float(bool(h() if callable(h) else h)))
    return Recording(resistance=np.asarray(res).reshape(frames, hand.n_fingers, hand.n_sensors),
                     timestamps=np.asarray(ts), points=pts, extrinsics=np.asarray(ext).reshape(frames, 4, 4),
                     r0=r0, rest_resistance=rest_r, point_timestamps=np.asarray(pts_t), hand=hand_design,
                     meta=dict(meta or {}), held=None if None in held else np.asarray(held))


def sign_coverage(recording: Recording, threshold: float = 0.003) -> np.ndarray:
    """Frames per sensor in which its raw strain exceeds +threshold / is below -threshold: [F, S, 2] int
    (stretch, compression). Calibrating a kappa needs frames of its sign."""
    ok = check_resistance(recording.resistance, recording.r0).ok
    e = raw_strain(recording.resistance[ok], recording.r0, validate=False)
    return np.stack([(e > threshold).sum(0), (e < -threshold).sum(0)], axis=-1)


@dataclass
class RecordConfig:
    """Record a calibration session on the virtual hand: a simulated demonstrator bends every finger from
    several directions (tendons slack) with some servo actuation in between; a virtual RealSense D405 watches."""

    out: Path = Path("runs/record/recording.npz")
    """Output recording (.npz)."""
    frames: int = 48
    """Camera frames to record."""
    seed: int = 0
    """Demonstrator trajectory seed."""
    gap_seed: int = 0
    """Seed of the virtual hand's hidden domain gap (kappa, phi, material, R0, ...): same seed, same hand."""
    variant: str | None = None
    """MOE finger variant of the virtual hand: "solid", "hollow" (the published shell) or None (the MOE
    default). The estimator calibrated on the recording must be trained on the same variant."""
    element_size: float | None = None
    """Virtual hand finger mesh size [m] (None: the design default, ~1.6k vertices, the mesh the shipped
    estimator was trained on). A coarser hand is faster but stiffer, and its different strain per mm of bending
    (18 % at 5 mm) is a discretisation gap that calibration then absorbs into kappa."""
    frame_dt: float = 0.1
    """Virtual time between frames [s]."""
    rest_seconds: float = 0.25
    """Rest recording for R0 before the frames [s] (at the 400 Hz DAQ rate)."""
    push_force: tuple[float, float] = (0.25, 0.8)
    """Demonstrator push magnitude range [N]."""
    push_heights: tuple[float, float] = (0.06, 0.11)
    """Range of push heights along the finger [m]."""
    directions: int = 8
    """Push directions per finger (evenly spaced azimuths)."""
    actuation_fraction: float = 0.5
    """Fraction of frames with servo actuation instead of pushes. Tendon frames, where the estimator is most
    accurate, pin the compression kappas; pushes give the stretch. Measured (MOE, gap seed 0, 48 frames):
    kappa error 4.3 % mean / 10.7 % max at 0.2, 3.6 / 9.8 % at 0.5."""
    camera_eye: tuple[float, float, float] = (0.12, -0.14, 0.24)
    """Camera position in the hand frame [m]."""
    camera_target: tuple[float, float, float] = (0.0, 0.0, 0.07)
    """Look-at point in the hand frame [m]."""
    resolution: tuple[int, int] = (848, 480)
    """Depth stream width, height [px] (the D405's recommended depth mode; lower modes are noisier)."""
    camera_noise: bool = True
    """RealSense-like depth noise and dropouts."""
    progress: bool = True


@dataclass
class RecordReport:
    """What run_record did: path, frames, mean points per frame, coverage [F, S, 2] (frames per sign),
    seconds per virtual-hand step, wall time."""

    path: Path
    frames: int
    points_per_frame: float
    coverage_min: int
    step_seconds: float
    wall_s: float
    details: dict[str, Any] = field(default_factory=dict)


def record_virtual(cfg: RecordConfig, after_step: Callable[[Any], None] | None = None):
    """Build a virtual hand and camera from cfg and record; returns (Recording, VirtualHand, step seconds).

    after_step(hand), if given, is called once per frame after the hand has moved and before the frame is read
    (a benchmark's hook to keep the hidden true shapes for evaluation)."""
    from kinesoft.devices.camera import CameraIntrinsics, DepthNoise
    from kinesoft.devices.virtual import (
        CameraConfig,
        GapConfig,
        VirtualDepthCamera,
        VirtualHand,
        VirtualHandConfig,
        kinesthetic_loads,
    )
    from kinesoft.hand import HandDesign

    hand = VirtualHand(VirtualHandConfig(hand=HandDesign.moe(cfg.variant), element_size=cfg.element_size,
                                         gap=GapConfig(seed=cfg.gap_seed), noise_seed=cfg.seed))
    cam = VirtualDepthCamera(hand, CameraConfig(
        intrinsics=CameraIntrinsics.realsense_d405(*cfg.resolution), eye=cfg.camera_eye, target=cfg.camera_target,
        noise=DepthNoise(enabled=cfg.camera_noise), seed=cfg.seed))
    rng = np.random.default_rng([cfg.seed, 0x5EC])
    loads = kinesthetic_loads(hand, cfg.frames, rng, force=cfg.push_force, heights=cfg.push_heights,
                              n_directions=cfg.directions, actuation_fraction=cfg.actuation_fraction)
    step_s: list[float] = []

    def advance(t: int) -> None:
        t0 = time.perf_counter()
        hand.apply_load(loads[t])
        hand.step(cfg.frame_dt)
        step_s.append(time.perf_counter() - t0)
        if after_step is not None:
            after_step(hand)

    period = 1.0 / hand.daq_rate
    rec = record_session(hand, cam, cfg.frames, advance, rest_samples=max(1, int(round(cfg.rest_seconds / period))),
                         rest_wait=lambda: hand.step(period), progress=cfg.progress,
                         hand_design=hand.design.to_dict(),
                         meta={"source": "virtual", "record_config": json.loads(json.dumps(asdict(cfg), default=str))})
    return rec, hand, float(np.mean(step_s)) if step_s else float("nan")


def run_record(cfg: RecordConfig) -> RecordReport:
    """`kinesoft record`: record a virtual calibration session to cfg.out."""
    t0 = time.perf_counter()
    rec, hand, step_s = record_virtual(cfg)
    path = rec.save(cfg.out)
    cov = sign_coverage(rec)
    return RecordReport(path=path, frames=rec.n_frames, points_per_frame=float(np.mean([len(p) for p in rec.points])),
                        coverage_min=int(cov.min()), step_seconds=step_s, wall_s=time.perf_counter() - t0,
                        details={"coverage": cov.tolist(), "sim": dict(hand.stats)})


def record_and_calibrate(cfg: RecordConfig, estimator: Any, out: Path, *, progress: bool = True) -> Any:
    """Record a calibration session on the virtual hand (`record_virtual`, saved to cfg.out) and calibrate
    `estimator` on it by CMA-ES; the Calibration is saved to `out` (JSON) and returned. The loss plateaus well
    before the 200-generation cap, so the search stops at a change of 1e-3 (1 um of UCD, below anything visible)."""
    from kinesoft.align.calibration import CalibrationOptions, calibrate

    recording, hand, _ = record_virtual(cfg)
    recording.save(cfg.out)
    hand.close()
    cal = calibrate(recording, estimator, options=CalibrationOptions(tolfun=1e-3), progress=progress)
    cal.report["recording"] = str(cfg.out)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    cal.save(out)
    return cal


def hidden_gap_error(cal: Any, truth: Any) -> tuple[float, float]:
    """(kappa max relative error, phi max error deg) of a Calibration against a virtual hand's hidden truth
    (`VirtualHand._truth_for_evaluation()`; evaluation only)."""
    return (float(np.max(np.abs(cal.kappa / truth.kappa - 1.0))),
            float(np.degrees(np.max(np.abs(cal.phi - truth.phi)))))
