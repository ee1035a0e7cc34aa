"""Reference trajectories for tracking: recorded while a demonstrator deforms the fingers (tendons slack), then
replayed with tendons only (KineSoft paper, "Shape-conditioned Controller Performance").

`record_reference` and `track_reference` need only the `Hand` protocol and a clock (a real hand with a person
pushing works the same); the simulated demonstrator and the ground-truth hooks are passed in as callables by the
virtual-hand entry points (`kinesoft.control.track`).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.control.clock import Clock
from kinesoft.control.controllers import ShapeController, StrainTrackingController
from kinesoft.control.feedback import ShapeFeedback
from kinesoft.control.loop import LoopLog, run_loop
from kinesoft.devices.protocols import Hand

REFERENCE_FORMAT = "kinesoft-reference"
REFERENCE_VERSION = 1


def interpolate(times: np.ndarray, values: np.ndarray, t: float) -> np.ndarray:
    """Linear interpolation of values [T, ...] sampled at increasing times [T] s, at t s (clamped to the ends)."""
    if t <= times[0]:
        return values[0]
    if t >= times[-1]:
        return values[-1]
    i = int(np.searchsorted(times, t, side="right")) - 1
    w = (t - times[i]) / (times[i + 1] - times[i])
    return (1.0 - w) * values[i] + w * values[i + 1]


def gesture_envelope(p: np.ndarray) -> np.ndarray:
    """Press-hold-release profile on phase p in [0, 1]: smooth (sin^2) rise over 0-0.35, hold, fall 0.65-1."""
    p = np.clip(np.asarray(p, dtype=np.float64), 0.0, 1.0)
    rise = np.sin(0.5 * np.pi * np.clip(p / 0.35, 0.0, 1.0)) ** 2
    fall = np.sin(0.5 * np.pi * np.clip((1.0 - p) / 0.35, 0.0, 1.0)) ** 2
    return np.minimum(rise, fall)


@dataclass
class Reference:
    """A recorded deformation trajectory, T frames.

    t: [T] s from the start. vertices: [T, F, N, 3] m estimated shapes (finger frames; what ShapeController
    tracks). strain: [T, F, S] corrected strains (what the strain baseline tracks). resistance: [T, F, S] ohm.
    true_vertices: [T, F, N_sim, 3] m simulator truth (virtual hand, evaluation only) or None. meta: how it was
    recorded.
    """

    t: np.ndarray
    vertices: np.ndarray
    strain: np.ndarray
    resistance: np.ndarray
    true_vertices: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def shape_at(self, t: float) -> np.ndarray:
        """Estimated target vertices [F, N, 3] m at t s."""
        return interpolate(self.t, self.vertices, t)

    def strain_at(self, t: float) -> np.ndarray:
        """Target strains [F, S] at t s."""
        return interpolate(self.t, self.strain, t)

    def truth_at(self, t: float) -> np.ndarray:
        """True reference vertices [F, N_sim, 3] m at t s (evaluation only)."""
        if self.true_vertices is None:
            raise ValueError("this reference has no ground truth (recorded on a real hand)")
        return interpolate(self.t, self.true_vertices, t)

    def save(self, path: str | os.PathLike) -> Path:
        """Write an .npz (format kinesoft-reference v1); returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {"t": self.t, "vertices": self.vertices, "strain": self.strain, "resistance": self.resistance}
        if self.true_vertices is not None:
            arrays["true_vertices"] = self.true_vertices
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, format=REFERENCE_FORMAT, format_version=REFERENCE_VERSION,
                            meta=json.dumps(self.meta, default=str), **arrays)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> Reference:
        with np.load(Path(path), allow_pickle=False) as z:
            if str(z.get("format", "")) != REFERENCE_FORMAT or int(z["format_version"]) != REFERENCE_VERSION:
                raise ValueError(f"{path}: not a {REFERENCE_FORMAT} v{REFERENCE_VERSION} file")
            return cls(t=z["t"], vertices=z["vertices"], strain=z["strain"], resistance=z["resistance"],
                       true_vertices=z["true_vertices"] if "true_vertices" in z else None,
                       meta=json.loads(str(z["meta"])))


def record_reference(hand: Hand, feedback: ShapeFeedback, times: np.ndarray, clock: Clock, *,
                     before_frame: Callable[[int], None] | None = None,
                     truth: Callable[[], np.ndarray] | None = None) -> Reference:
    """Record one frame at each of `times` [T] s (from now): before_frame(i) (a simulated demonstrator sets its
    pushes; on a real hand a person is deforming the fingers), wait until the frame time, read resistances,
    estimate shapes. truth() -> [F, N_sim, 3] m is stored as ground truth when given (evaluation only)."""
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1 or len(times) < 2 or np.any(np.diff(times) <= 0):
        raise ValueError("times must be at least 2 increasing instants in s")
    t0 = clock.now()
    verts, strains, res, true = [], [], [], []
    for i, t in enumerate(times):
        if before_frame is not None:
            before_frame(i)
        clock.wait_until(t0 + t)
        r, _ = hand.read_resistance()
        e = feedback.strain(r)
        if feedback.last_bad.any():
            raise ValueError(f"invalid sensor readings on finger(s) {np.flatnonzero(feedback.last_bad).tolist()} "
                             f"at reference frame {i}; a reference must be fully observed")
        strains.append(e)
        verts.append(feedback(r))
        res.append(np.asarray(r, dtype=np.float64))
        if truth is not None:
            true.append(np.asarray(truth(), dtype=np.float64))
    return Reference(t=times - times[0], vertices=np.asarray(verts), strain=np.asarray(strains),
                     resistance=np.asarray(res), true_vertices=np.asarray(true) if true else None)


@dataclass
class TrackResult:
    """One controller replaying a reference. log: the loop log. achieved: [T, F, N_sim, 3] m true shapes at
    each step, reference_truth: [T, F, N_sim, 3] m the reference's true shapes at the same instants (None
    without ground truth). error: [T, F] mm mean vertex distance between the two (None without truth)."""

    name: str
    log: LoopLog
    achieved: np.ndarray | None = None
    reference_truth: np.ndarray | None = None
    error: np.ndarray | None = None

    def summary(self) -> dict[str, Any]:
        """Tracking error mean/std over (step, finger) in mm, per finger, max; step time in us; holds."""
        d: dict[str, Any] = {"controller": self.name, "steps": int(len(self.log.t)),
                             "step_us": self.log.step_summary_us(), "held_steps": int(self.log.held.any(1).sum()),
                             "saturated_fraction": float(self.log.saturated.mean())}
        if self.error is not None:
            d.update(error_mm_mean=float(np.mean(self.error)), error_mm_std=float(np.std(self.error)),
                     error_mm_per_finger=np.mean(self.error, axis=0).tolist(),
                     error_mm_max=float(np.max(self.error)))
        if self.achieved is not None and self.reference_truth is not None:
            # Where the error is: the mean vertex offset split into the bending plane (x, z: what the shape
            # controller acts on) and the finger axis (y: tendons shorten a finger as they bend it, pushes
            # do not, and no servo command can undo that).
            off = 1e3 * (self.achieved - self.reference_truth).mean(axis=2)  # [T, F, 3] mm
            d.update(mean_offset_bending_plane_mm=float(np.mean(np.hypot(off[..., 0], off[..., 2]))),
                     mean_offset_axial_mm=float(np.mean(np.abs(off[..., 1]))))
        return d


def track_reference(hand: Hand, controller: ShapeController | StrainTrackingController, reference: Reference,
                    clock: Clock, *, truth: Callable[[], np.ndarray] | None = None, name: str | None = None,
                    lookahead: float = 0.0) -> TrackResult:
    """Replay `reference` with `controller` on `hand` (tendons only): ShapeController tracks the estimated
    shapes, StrainTrackingController the strains. The servos start at 0 and the loop runs for the reference's
    duration. truth() -> [F, N_sim, 3] m (evaluation only) is read at every step, giving the error against the
    reference's own truth. lookahead: s, the target is taken that much ahead (0: the paper's controller)."""
    if isinstance(controller, ShapeController):
        target_fn, kind = (lambda t: reference.shape_at(t + lookahead)), "shape"
    elif isinstance(controller, StrainTrackingController):
        target_fn, kind = (lambda t: reference.strain_at(t + lookahead)), "strain"
    else:
        raise TypeError(f"unknown controller {type(controller).__name__}")
    achieved: list[np.ndarray] = []

    def on_step(k: int, t: float, measurement: np.ndarray, out: Any) -> None:
        if truth is not None:
            achieved.append(np.asarray(truth(), dtype=np.float64))

    log = run_loop(hand, controller, target_fn, reference.duration, clock=clock, on_step=on_step)
    res = TrackResult(name=name or kind, log=log)
    if truth is not None and reference.true_vertices is not None:
        res.achieved = np.asarray(achieved)
        res.reference_truth = np.asarray([reference.truth_at(t) for t in log.t])
        res.error = 1e3 * np.linalg.norm(res.achieved - res.reference_truth, axis=-1).mean(axis=-1)
    return res


def time_step(controller: ShapeController | StrainTrackingController, resistance: np.ndarray, target: np.ndarray,
              repeats: int = 1000) -> dict[str, float]:
    """Estimation + control time of one step (measure + update) on fixed inputs, microseconds (median, p95,
    mean). The controller's state is restored afterwards."""
    saved = controller.command
    ts = np.empty(repeats)
    for i in range(repeats + 20):
        a = time.perf_counter()
        controller.update(controller.measure(resistance), target)
        if i >= 20:  # warm-up: caches, allocator
            ts[i - 20] = time.perf_counter() - a
    controller.reset(saved)
    us = 1e6 * ts
    return {"median": float(np.median(us)), "p95": float(np.percentile(us, 95)), "mean": float(us.mean())}
