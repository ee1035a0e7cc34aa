"""`kinesoft track` and the shared session of `kinesoft bench control`: kinesthetic references on the virtual hand,
replayed with tendons by the shape-conditioned controller and by the strain-tracking baseline.

Session (all on one `VirtualHand` with its hidden sim-to-real gap, on a simulated 100 Hz clock):

1. shape estimator: a checkpoint, the shipped pretrained "moe" model, or (fallback, "probe") a cubic-probe
   stand-in fitted in seconds on a small simulated dataset (cached in the output folder);
2. sensing: a calibration file, or an uncalibrated one (R0 measured at rest, kappa = 1);
3. actuation directions (and the baseline's strain Jacobian) fitted by stepping the servos (`actuation.json`);
4. a demonstrator pushes the fingers with the tendons slack: smooth push gestures from random directions; the
   estimated shapes, strains and (evaluation only) the simulator's true vertices are recorded;
5. each controller replays the reference from rest with tendons only; the error is the mean vertex distance
   between achieved and reference shapes, both from the simulator's truth (mm).

This module imports the virtual devices (and through them the simulator) lazily, inside the entry points only.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.control.clock import SimulatedClock
from kinesoft.control.controllers import (
    ShapeController,
    ShapeControllerConfig,
    StrainControllerConfig,
    StrainTrackingController,
    default_gain_for,
    default_strain_gain_for,
)
from kinesoft.control.directions import ActuationDirections, DirectionFitConfig, fit_actuation_directions
from kinesoft.control.feedback import ShapeFeedback, as_numpy
from kinesoft.control.reference import (
    Reference,
    TrackResult,
    gesture_envelope,
    record_reference,
    time_step,
    track_reference,
)
from kinesoft.control.weights import vertex_weights
from kinesoft.control.workspace_demo import WorkspaceDemoConfig, workspace_demonstration

DEMONSTRATORS = ("free", "in_workspace")
"""Virtual demonstrators: "free" pushes from random directions and heights (`demonstrator_loads`; much of what it
makes is beyond the tendons' reach), "in_workspace" pushes toward tendon-made shapes
(`kinesoft.control.workspace_demo`)."""
__all__ = ["DEMONSTRATORS", "gesture_envelope"]  # gesture_envelope: re-exported (it moved to reference)

STAND_IN_RIDGE = 1e-2


@dataclass
class SessionConfig:
    """Virtual hand, estimator, demonstrator and controller settings shared by `kinesoft track` and
    `kinesoft bench control` (MOE defaults)."""

    estimator: str = "auto"
    """Shape estimator: a checkpoint directory, "pretrained" (the shipped model of the variant: "moe", or
    "moe_solid" for the solid finger), "probe" (a cubic-probe
    stand-in fitted on a small simulated dataset, cached in the work folder) or "auto" (pretrained if shipped,
    else probe)."""
    calibration: Path | None = None
    """Calibration JSON (kinesoft calibrate) for this estimator and hand; None: see `calibrate`."""
    calibrate: bool = True
    """Without --calibration: record a calibration session on the virtual hand (pushes and servo moves, seen
    by the virtual D405) and calibrate the estimator first, as a user would. --no-calibrate: R0 measured at
    rest, kappa = 1, phi = 0."""
    calibration_frames: int = 48
    """Frames of that calibration recording (all used by CMA-ES)."""
    variant: str | None = None
    """MOE finger variant of the virtual hand: "solid", "hollow" (the published shell) or None (the MOE
    default). A checkpoint --estimator must be trained on the same variant (its design is checked)."""
    element_size: float | None = None
    """Virtual hand (and stand-in estimator) finger mesh size [m]; None: the design default, the mesh the
    shipped estimator was trained on. A coarser virtual hand adds a discretisation gap on top of the drawn one
    (at 8 mm the strain per mm of tendon bending is 25 % off), which calibration must then absorb."""
    gap_seed: int = 0
    """Seed of the virtual hand's hidden sim-to-real gap (kappa, material, R0, slack, noise)."""
    seed: int = 0
    """Demonstrator seed (push directions, heights, forces)."""
    duration: float = 2.0
    """Reference length [s]."""
    frame_dt: float = 0.05
    """Reference frame period [s] (the controller interpolates between frames)."""
    gestures: int = 2
    """Push gestures per finger within the reference (each: press, hold, release)."""
    push_force: tuple[float, float] = (0.6, 1.2)
    """Peak push force range [N]."""
    push_heights: tuple[float, float] = (0.06, 0.105)
    """Push height range along the finger [m] (the finger is ~0.1 m long)."""
    demonstrator: str = "free"
    """Virtual demonstrator: free (random push directions, heights and forces: push_force, push_heights) |
    in_workspace (pushes toward shapes the tendons can make; settings in --in-workspace.*)."""
    in_workspace: WorkspaceDemoConfig = field(default_factory=WorkspaceDemoConfig)
    """The in-workspace demonstrator's settings (its seed and gestures are --seed and --gestures)."""
    k_p: float | None = None
    """ShapeController gain [rad/m per step] on the mean bending-plane vertex error (None: the gain that gives
    the fitted plant a per-step loop gain of `loop_gain`)."""
    k_s: float | None = None
    """Strain baseline gain [rad per unit strain per step] (None: loop gain `loop_gain` on the fitted Jacobian)."""
    loop_gain: float = 0.5
    """Per-step loop gain (0-2) the automatic gains aim at; the same for both controllers, so they are equally
    aggressive."""
    max_rate: float = 4.0
    """Servo rate limit [rad/s]."""
    rate_hz: float = 100.0
    """Control rate [Hz] (paper: 100)."""
    lookahead: float = 0.0
    """Take targets this far ahead [s] (0: the paper's controller)."""
    weighting: str = "uniform"
    """ShapeController vertex weights: uniform (paper) | sensitivity (each vertex by how much the servos move it:
    the fixed point approaches the least-squares fit of all vertices) | tip (grows with the height along the
    finger, squared)."""
    estimator_samples: int = 400
    """Simulated samples for the stand-in probe estimator."""
    work: Path | None = None
    """Folder for cached artefacts (stand-in estimator); None: the output folder."""


@dataclass
class TrackConfig(SessionConfig):
    """Record a kinesthetic reference on the virtual hand and replay it with the shape controller and the strain
    baseline; writes a figure (tip position and error over time), the reference, the actuation directions and a
    JSON summary."""

    out: Path = Path("runs/track")
    """Output folder."""
    view: bool = False
    """Afterwards, play the replay back in the browser (viser; kinesoft.view): targets and achieved shapes."""
    view_port: int = 8080


@dataclass
class Session:
    """Everything a tracking run is built from (the hand is a VirtualHand)."""

    hand: Any
    clock: SimulatedClock
    estimator: Any
    estimator_info: dict[str, Any]
    calibration: Any
    directions: ActuationDirections
    reference: Reference | None
    timings: dict[str, float] = field(default_factory=dict)

    def truth(self) -> np.ndarray:
        """True vertices [F, N_sim, 3] m of the virtual hand now (EVALUATION ONLY)."""
        return np.stack(self.hand._truth_for_evaluation().vertices)


@contextlib.contextmanager
def single_thread():
    """One BLAS/OpenMP/torch thread for the duration: the machine is shared, and threads fight over 2 cores
    (a 5x slower simulator when they do)."""
    import torch
    from threadpoolctl import threadpool_limits

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(1):
            yield
    finally:
        torch.set_num_threads(n)


# ---------------------------------------------------------------------------------------------------------------
# Estimator
# ---------------------------------------------------------------------------------------------------------------


def stand_in_estimator(work: Path, element_size: float | None, samples: int,
                       seed: int = 0, variant: str | None = None) -> tuple[Any, dict[str, Any]]:
    """A cubic-probe estimator (kinesoft.shape "probe") fitted on `samples` simulated samples of the MOE finger
    at `element_size` m; dataset and checkpoint cached under `work`. Returns (model, info).

    The ridge is strong on purpose (STAND_IN_RIDGE): with the probe's default 1e-6 a +-25 % sensor gain error
    (an uncalibrated kappa) moves its estimate by ~10 mm on held-out data; at 1e-2 by ~0.6 mm, for 0.25 instead
    of 0.17 mm on clean strains."""
    from kinesoft.data.generate import SimulateConfig, run_simulate
    from kinesoft.shape import ProbeConfig, load_estimator
    from kinesoft.shape.train import TrainShapeConfig, run_train_shape

    mesh = "default" if element_size is None else f"{1e3 * element_size:g}mm"
    if variant is not None:
        mesh = f"{variant}_{mesh}"
    tag = f"{samples}_{mesh}_s{seed}_r{STAND_IN_RIDGE:g}"
    ckpt = work / f"probe_{tag}"
    info = {"kind": "probe", "checkpoint": str(ckpt), "stand_in": True, "samples": samples}
    if (ckpt / "shape.json").is_file():
        return load_estimator(ckpt), {**info, "cached": True}
    data = work / f"sim_{samples}_{mesh}_s{seed}.zarr"
    t0 = time.perf_counter()
    run_simulate(SimulateConfig(out=data, samples=samples, workers=0, seed=seed, element_size=element_size,
                                variant=variant, progress=False), quiet=True)
    sim_s = time.perf_counter() - t0
    res = run_train_shape(TrainShapeConfig(data=str(data), model="probe", out=str(ckpt), progress=False,
                                           probe=ProbeConfig(ridge=STAND_IN_RIDGE)))
    return res.model, {**info, "cached": False, "simulate_s": sim_s,
                       "val_error_mm": res.summary.get("best_val_error_mm")}


def resolve_estimator(spec: str, work: Path, element_size: float | None, samples: int,
                      variant: str | None = None) -> tuple[Any, dict[str, Any]]:
    """The estimator named by `spec` (see SessionConfig.estimator) for the MOE finger `variant` (None: the
    default) and a description of it."""
    from kinesoft.hand import FingerDesign
    from kinesoft.shape import PretrainedNotFoundError, load_estimator, load_pretrained, pretrained_name

    design = FingerDesign.moe(variant)
    name = pretrained_name(variant)  # "moe" for the default (hollow) finger, "moe_solid" for the solid one
    if spec in ("auto", "pretrained"):
        try:
            from kinesoft.shape.checkpoint import pretrained_dir

            return load_pretrained(name, design=design), {"kind": "pretrained", "name": name, "stand_in": False,
                                                          "checkpoint": str(pretrained_dir(name))}
        except PretrainedNotFoundError as e:
            if spec == "pretrained":
                raise ValueError(f"no shipped 'pretrained' estimator for MOE finger variant {variant!r} ({e}): "
                                 "pass a checkpoint trained on that variant (--estimator DIR) or --estimator "
                                 "probe") from e
    if spec in ("auto", "probe"):
        return stand_in_estimator(work, element_size, samples, variant=variant)
    path = Path(spec)
    if not path.exists():
        raise ValueError(f"estimator {spec!r} is neither auto|pretrained|probe nor an existing checkpoint")
    model = load_estimator(path, design=design)
    return model, {"kind": getattr(model, "kind", "?"), "checkpoint": str(path), "stand_in": False}


# ---------------------------------------------------------------------------------------------------------------
# Simulated demonstrator
# ---------------------------------------------------------------------------------------------------------------


def demonstrator_loads(hand: Any, cfg: SessionConfig, times: np.ndarray) -> list[Any]:
    """One LoadFrame per time [T] s: every finger gets `cfg.gestures` push gestures (random azimuth, drifting by
    up to +-0.4 rad within the gesture, random height and peak force), servos released (tendons slack)."""
    from kinesoft.devices.virtual import LoadFrame, surface_push

    rng = np.random.default_rng([cfg.seed, 0x7AC])
    f_count, g = hand.n_fingers, max(1, cfg.gestures)
    plan = [[(rng.uniform(0, 2 * math.pi), rng.uniform(-0.4, 0.4), rng.uniform(*cfg.push_heights),
              rng.uniform(*cfg.push_force)) for _ in range(g)] for _ in range(f_count)]
    span = cfg.duration / g
    loads = []
    for t in times:
        k = min(int(t // span), g - 1)
        p = (t - k * span) / span
        env = float(gesture_envelope(p))
        pushes = []
        for f in range(f_count):
            az, drift, height, force = plan[f][k]
            if env <= 1e-3:
                pushes.append(())
                continue
            rest, surf = hand._rest_geometry(f)  # nominal rest geometry (what a demonstrator sees), not truth
            pushes.append((surface_push(rest, surf, az + drift * (p - 0.5), height, force * env),))
        loads.append(LoadFrame(pushes=tuple(pushes), servo_angles=None))
    return loads


# ---------------------------------------------------------------------------------------------------------------
# Session
# ---------------------------------------------------------------------------------------------------------------


def calibrate_on_virtual_hand(estimator: Any, cfg: SessionConfig) -> Any:
    """Record `cfg.calibration_frames` camera frames on the session's virtual hand (same gap seed; its own
    demonstrator seed) and fit kappa and phi for `estimator` (kinesoft.align.calibrate); returns the
    Calibration."""
    from kinesoft.align import CalibrationOptions, calibrate
    from kinesoft.align.record import RecordConfig, record_virtual

    rec, _, _ = record_virtual(RecordConfig(frames=cfg.calibration_frames, seed=cfg.seed + 1000,
                                            gap_seed=cfg.gap_seed, variant=cfg.variant, element_size=cfg.element_size,
                                            progress=False))
    return calibrate(rec, estimator, options=CalibrationOptions(frames=cfg.calibration_frames, seed=cfg.seed),
                     progress=False)


def prepare_session(cfg: SessionConfig, work: Path) -> Session:
    """Virtual hand, estimator, calibration and fitted directions (see module doc); no reference yet (None)."""
    from kinesoft.align import Calibration, estimator_ref
    from kinesoft.control.directions import measure_rest_r0
    from kinesoft.devices.virtual import GapConfig, VirtualHand, VirtualHandConfig
    from kinesoft.hand import HandDesign

    if not (cfg.duration > 0 and cfg.frame_dt > 0 and cfg.rate_hz > 0):
        raise ValueError("duration, frame_dt and rate_hz must be > 0")
    if cfg.demonstrator not in DEMONSTRATORS:
        raise ValueError(f"demonstrator must be one of {DEMONSTRATORS}, got {cfg.demonstrator!r}")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    estimator, info = resolve_estimator(cfg.estimator, work, cfg.element_size, cfg.estimator_samples, cfg.variant)
    timings["estimator_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    # 10 um / 1 mN Newton tolerances: 100x below the errors measured here, and ~2x fewer iterations per step.
    sim = replace(VirtualHandConfig().sim, tol_step=1e-5, tol_residual=1e-3)
    hand = VirtualHand(VirtualHandConfig(hand=HandDesign.moe(cfg.variant), element_size=cfg.element_size,
                                         gap=GapConfig(seed=cfg.gap_seed), noise_seed=cfg.seed, sim=sim))
    clock = SimulatedClock(hand.step, hand.time)
    if cfg.calibration is not None:
        cal = Calibration.load(cfg.calibration)
    elif cfg.calibrate:
        t1 = time.perf_counter()
        cal = calibrate_on_virtual_hand(estimator, cfg)
        timings["calibration_s"] = time.perf_counter() - t1
    else:
        r0 = measure_rest_r0(hand, clock)
        cal = Calibration(kappa=np.ones((*r0.shape, 2)), phi=np.zeros(r0.shape[0]), r0=r0,
                          estimator=estimator_ref(estimator), report={"kind": "uncalibrated: R0 at rest, kappa = 1"})
    timings["hand_and_calibration_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()  # the fit alone (it used to include building the hand and calibrating)
    directions = fit_actuation_directions(hand, estimator, cal, clock=clock, config=DirectionFitConfig())
    timings["directions_s"] = time.perf_counter() - t0
    return Session(hand=hand, clock=clock, estimator=estimator, estimator_info=info, calibration=cal,
                   directions=directions, reference=None, timings=timings)


def record_demonstration(session: Session, cfg: SessionConfig, demonstrator: str | None = None) -> Reference:
    """Record a reference on the session's hand with `demonstrator` ("free" | "in_workspace"; None:
    cfg.demonstrator), servos released; sets and returns session.reference. Its meta names the demonstrator and,
    for in_workspace, the push fit's report (residual of the pushed shapes to their tendon-made targets)."""
    from kinesoft.devices.virtual import LoadFrame

    kind = cfg.demonstrator if demonstrator is None else demonstrator
    if kind not in DEMONSTRATORS:
        raise ValueError(f"demonstrator must be one of {DEMONSTRATORS}, got {kind!r}")
    hand, clock = session.hand, session.clock
    t0 = time.perf_counter()
    n_frames = int(round(cfg.duration / cfg.frame_dt)) + 1
    times = np.linspace(0.0, cfg.duration, n_frames)
    meta: dict[str, Any] = {"demonstrator": kind}
    if kind == "free":
        loads = demonstrator_loads(hand, cfg, times)
        meta["settings"] = {k: v for k, v in asdict(cfg).items()
                            if k in ("seed", "gestures", "push_force", "push_heights", "duration", "frame_dt")}
        demo = None
    else:
        demo = workspace_demonstration(hand, times, cfg.duration, seed=cfg.seed, gestures=cfg.gestures,
                                       cfg=cfg.in_workspace)
        loads = demo.loads
        meta["settings"] = {**asdict(cfg.in_workspace), "seed": cfg.seed, "gestures": cfg.gestures,
                            "duration": cfg.duration, "frame_dt": cfg.frame_dt}
        meta["push_fit"] = demo.report()
    t1 = time.perf_counter()
    hand.apply_load(LoadFrame(pushes=tuple(() for _ in range(hand.n_fingers)), servo_angles=None))
    clock.wait_until(clock.now() + 0.3)
    feedback = ShapeFeedback(session.estimator, session.calibration.sensor_model())
    if hasattr(feedback, "held"):  # the servos are released: estimators with mode input get the kinesthetic mode
        feedback.held = 0.0
    ref = record_reference(hand, feedback, times, clock,
                           before_frame=lambda i: hand.apply_load(loads[i]),
                           truth=lambda: np.stack(hand._truth_for_evaluation().vertices))  # evaluation only
    meta.update(gap_seed=cfg.gap_seed, element_size=cfg.element_size)
    ref.meta = meta
    if demo is not None:
        ref.meta["servo_targets"] = demo.servo.tolist()  # [T, F, J] rad that made each frame's target
    session.timings[f"reference_{kind}_s"] = time.perf_counter() - t0
    session.timings[f"reference_{kind}_record_s"] = time.perf_counter() - t1
    session.reference = ref
    return ref


def build_session(cfg: SessionConfig, work: Path) -> Session:
    """Virtual hand, estimator, calibration, fitted directions and a recorded reference (see module doc)."""
    session = prepare_session(cfg, work)
    record_demonstration(session, cfg)
    return session


def rest_vertices_of(estimator: Any, reference: Reference) -> np.ndarray:
    """The estimator's rest vertices [N, 3] m (its `rest_vertices`, else the reference's first estimated frame)."""
    rest = getattr(estimator, "rest_vertices", None)
    if rest is not None:
        return as_numpy(rest).astype(np.float64)
    return np.asarray(reference.vertices[0, 0], dtype=np.float64)


def controllers(session: Session, cfg: SessionConfig) -> tuple[ShapeController, StrainTrackingController]:
    """The two controllers of a session, at cfg's gains and rate."""
    limits = session.hand.servo_limits
    sm = session.calibration.sensor_model()
    period = 1.0 / cfg.rate_hz
    d = session.directions
    weights = vertex_weights(cfg.weighting, d, rest_vertices_of(session.estimator, session.reference))
    k_p = cfg.k_p if cfg.k_p is not None else default_gain_for(d, cfg.loop_gain, weights)
    k_s = cfg.k_s if cfg.k_s is not None else default_strain_gain_for(d.strain_jacobian, cfg.loop_gain)
    shape = ShapeController(d, limits, ShapeControllerConfig(k_p=k_p, max_rate=cfg.max_rate, period=period),
                            weights=weights, estimator=session.estimator, sensor_model=sm)
    strain = StrainTrackingController(d.strain_jacobian, limits,
                                      StrainControllerConfig(k_s=k_s, max_rate=cfg.max_rate, period=period),
                                      sensor_model=sm)
    return shape, strain


def replay(session: Session, controller: ShapeController | StrainTrackingController, name: str,
           lookahead: float = 0.0) -> TrackResult:
    """Return the virtual hand to rest (no pushes, servos at 0), then track the session's reference."""
    from kinesoft.devices.virtual import LoadFrame

    hand = session.hand
    hand.apply_load(LoadFrame(pushes=tuple(() for _ in range(hand.n_fingers)),
                              servo_angles=np.zeros(hand.servo_limits.low.shape)))
    session.clock.wait_until(session.clock.now() + 0.3)
    return track_reference(hand, controller, session.reference, session.clock, truth=session.truth, name=name,
                           lookahead=lookahead)


def replay_both(session: Session, cfg: SessionConfig) -> tuple[dict[str, TrackResult], dict[str, Any]]:
    """Replay the session's reference with fresh shape and strain controllers; returns (results by "shape" /
    "strain", JSON-able block: both summaries, error ratio, step times, the reference's deformation)."""
    ref = session.reference
    if ref is None:
        raise ValueError("the session has no reference yet (record_demonstration)")
    shape_ctl, strain_ctl = controllers(session, cfg)
    results = {}
    t0 = time.perf_counter()
    results["shape"] = replay(session, shape_ctl, "shape", cfg.lookahead)
    results["strain"] = replay(session, strain_ctl, "strain", cfg.lookahead)
    session.timings[f"replay_{ref.meta.get('demonstrator', 'free')}_s"] = time.perf_counter() - t0
    r_last, _ = session.hand.read_resistance()
    step = {"shape": time_step(shape_ctl, r_last, ref.shape_at(0.5 * cfg.duration)),
            "strain": time_step(strain_ctl, r_last, ref.strain_at(0.5 * cfg.duration))}
    s, b = results["shape"].summary(), results["strain"].summary()
    ref_disp = 1e3 * np.linalg.norm(ref.true_vertices - ref.true_vertices[0], axis=-1).mean(axis=-1)  # [T, F]
    block = {
        "shape_controller": s, "strain_baseline": b,
        "error_ratio": s["error_mm_mean"] / b["error_mm_mean"] if b.get("error_mm_mean") else None,
        "step_us": step,
        "reference": {"demonstrator": ref.meta.get("demonstrator"), "frames": int(len(ref.t)),
                      "duration_s": ref.duration, "mean_deformation_mm": float(ref_disp.mean()),
                      "max_deformation_mm": float(ref_disp.max()), "push_fit": ref.meta.get("push_fit")},
        "loop_gain": {"shape": shape_ctl.loop_gain, "strain": strain_ctl.loop_gain},
        "gains": {"k_p": shape_ctl.k_p, "k_s": strain_ctl.k_s},
    }
    return results, block


def session_summary(session: Session, cfg: SessionConfig) -> dict[str, Any]:
    """What every reference of a session shares: directions, estimator, calibration, mesh sizes, sim stats."""
    cal = session.calibration
    n_sim = len(session.hand._rest_geometry(0)[0])  # evaluation only: the simulation mesh's size
    n_est = getattr(session.estimator, "n_vertices", None)
    if n_est is None and session.reference is not None:
        n_est = session.reference.vertices.shape[2]
    return {
        "directions": session.directions.directions.tolist(),
        "gains_mm_per_rad": (1e3 * session.directions.gains).tolist(),
        "estimator": session.estimator_info, "calibrated": cfg.calibration is not None or cfg.calibrate,
        "calibration": {"kappa": cal.kappa.tolist(), "phi_deg": np.degrees(cal.phi).tolist(),
                        "report": {k: cal.report.get(k) for k in ("ucd_initial_mm", "ucd_final_mm", "generations",
                                                                  "wall_s")}},
        "n_estimator_vertices": None if n_est is None else int(n_est), "n_sim_vertices": int(n_sim),
        "sim": dict(session.hand.stats), "timings_s": session.timings,
    }


def run_session(cfg: SessionConfig, work: Path) -> tuple[Session, dict[str, TrackResult], dict[str, Any]]:
    """Build the session, replay with both controllers; returns (session, results, JSON-able summary)."""
    t_start = time.perf_counter()
    session = build_session(cfg, work)
    results, block = replay_both(session, cfg)
    summary = {**block, **session_summary(session, cfg), "wall_s": time.perf_counter() - t_start}
    return session, results, summary


# ---------------------------------------------------------------------------------------------------------------
# Figure and entry point
# ---------------------------------------------------------------------------------------------------------------


def plot_tracking(session: Session, results: dict[str, TrackResult], path: Path) -> Path:
    """PNG: per finger, true tip position x and z (finger frame, mm) of the reference and of each controller
    over time, and the tracking error (mm) over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = session.reference
    rest = ref.true_vertices[0]
    f_count = rest.shape[0]
    tip = [int(np.argmax(rest[f, :, 1])) for f in range(f_count)]
    colors = {"shape": "tab:blue", "strain": "tab:orange"}
    labels = {"shape": "shape controller", "strain": "strain baseline"}
    fig, axes = plt.subplots(f_count, 3, figsize=(13, 2.6 * f_count), squeeze=False, sharex=True)
    for f in range(f_count):
        for c, (axis, name) in enumerate(((0, "x"), (2, "z"))):
            ax = axes[f, c]
            ax.plot(ref.t, 1e3 * ref.true_vertices[:, f, tip[f], axis], "k-", lw=2, label="reference (demonstrator)")
            for key, res in results.items():
                ax.plot(res.log.t, 1e3 * res.achieved[:, f, tip[f], axis], color=colors.get(key), label=labels.get(key))
            ax.set_ylabel(f"finger {f} tip {name} [mm]")
        ax = axes[f, 2]
        for key, res in results.items():
            ax.plot(res.log.t, res.error[:, f], color=colors.get(key),
                    label=f"{labels.get(key)} ({res.error[:, f].mean():.2f} mm)")
        ax.set_ylabel("mean vertex error [mm]")
        ax.legend(fontsize=7, loc="upper left")
    axes[0, 0].legend(fontsize=7, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    s, b = results["shape"].error.mean(), results["strain"].error.mean()
    fig.suptitle(f"Tracking a kinesthetic reference with tendons: shape controller {s:.2f} mm, strain baseline "
                 f"{b:.2f} mm (truth, finger frames)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


@dataclass
class TrackReport:
    """What run_track wrote: figure, reference (.npz), actuation directions (.json), summary (.json), and the
    summary itself."""

    figure: Path
    reference: Path
    actuation: Path
    summary_path: Path
    summary: dict[str, Any]


def run_track(cfg: TrackConfig) -> TrackReport:
    """`kinesoft track`: record a kinesthetic reference on the virtual hand, replay it with both controllers,
    write out/tracking.png, out/reference.npz, out/actuation.json and out/track.json."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    with single_thread():
        session, results, summary = run_session(cfg, Path(cfg.work) if cfg.work is not None else out)
    fig = plot_tracking(session, results, out / "tracking.png")
    if cfg.view:  # the view sits on top of control: imported only when asked for
        from kinesoft.view.hooks import play_tracking

        play_tracking(session, results, port=cfg.view_port)
    ref = session.reference.save(out / "reference.npz")
    act = session.directions.save(out / "actuation.json")
    summary["config"] = json.loads(json.dumps(asdict(cfg), default=str))
    sp = out / "track.json"
    sp.write_text(json.dumps(summary, indent=1, default=str))
    return TrackReport(figure=fig, reference=ref, actuation=act, summary_path=sp, summary=summary)
