"""Sim-to-real domain alignment (KineSoft paper, "Sim-to-Real Domain Alignment" and the appendix algorithm).

Find the sensor correction kappa [F, S, 2] (stretch, compression factor per sensor) and the finger mount rotations
phi [F] (about each finger's own axis) that make a shape estimator's predictions, placed in the hand frame,
explain a depth camera's observations:

    min_{kappa, phi}  mean_t mean_{p in P_t}  min_{q in surface_t(kappa, phi)} |p - q|^2
    surface_t = U_f  R_f R_y(phi_f) V_tf + t_f,   V_t = estimator.predict(kappa[sign] * (sqrt(R_t / R0) - 1))

with CMA-ES (`cma`) over x = (log kappa, phi), started at kappa = 1, phi = 0 (the correction is
multiplicative, hence log kappa). A generation's candidates are predicted in one batch. The estimator is
duck-typed: anything with `predict(strain [B, F, S]) -> [B, F, N, 3] m` (finger frames); its `surface_faces`
(if any, and if its outputs are mesh vertices) make the target the predicted surface rather than its points.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.align.chamfer import (
    CandidateChamfer,
    approx_distances,
    mount_transforms,
    place_fingers,
    surface_primitives,
    ucd_per_frame,
)
from kinesoft.align.recording import Recording
from kinesoft.hand import HandDesign, MountPose
from kinesoft.io import read_versioned_json, to_jsonable, write_atomic
from kinesoft.sensing import SensorModel, apply_kappa, check_resistance, raw_strain

CALIBRATION_FORMAT = "kinesoft-calibration"
CALIBRATION_VERSION = 1


class CalibrationError(ValueError):
    """Calibration cannot run on this input (or a calibration file is invalid)."""


# ---------------------------------------------------------------------------------------------------------------
# Result
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class Calibration:
    """Result of `calibrate`, stored as JSON (format "kinesoft-calibration", version 1).

    kappa: [F, S, 2] (stretch, compression) strain correction. phi: [F] rad mount rotation about each finger's
    axis. r0: [F, S] ohm rest resistances. estimator: identity of the shape estimator it was fitted for (kind,
    design_hash, weights_sha256, checkpoint). hand_design_hash: HandDesign.design_hash() of the nominal hand.
    report: losses, UCD before/after (mm), generations, wall time, frames used, options, per-generation history.
    """

    kappa: np.ndarray
    phi: np.ndarray
    r0: np.ndarray
    estimator: dict[str, Any] = field(default_factory=dict)
    hand_design_hash: str | None = None
    report: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.r0 = np.asarray(self.r0, dtype=np.float64)
        self.kappa = np.asarray(self.kappa, dtype=np.float64)
        self.phi = np.asarray(self.phi, dtype=np.float64).reshape(-1)
        if self.kappa.shape != (*self.r0.shape, 2) or self.phi.shape != (self.r0.shape[0],):
            raise CalibrationError(f"inconsistent calibration: kappa {self.kappa.shape}, phi {self.phi.shape}, "
                                   f"r0 {self.r0.shape} (expected [F, S, 2], [F], [F, S])")

    def sensor_model(self) -> SensorModel:
        """Resistances [..., F, S] ohm -> corrected strains, with this r0 and kappa."""
        return SensorModel(r0=self.r0, kappa=self.kappa)

    def mounts(self, hand: HandDesign) -> tuple[MountPose, ...]:
        """The hand's nominal mounts turned by phi about each finger axis."""
        rot, trans = mount_transforms(hand.mounts, self.phi)
        return tuple(MountPose(rotation=r, translation=t) for r, t in zip(rot, trans, strict=True))

    def check_estimator(self, estimator: Any) -> None:
        """Raise CalibrationError if `estimator` is not the one this calibration was fitted for."""
        mine, theirs = self.estimator, estimator_ref(estimator)
        for key in ("design_hash", "weights_sha256"):
            if mine.get(key) and theirs.get(key) and mine[key] != theirs[key]:
                raise CalibrationError(
                    f"calibration was fitted for estimator {key} {mine[key][:12]}..., this estimator has "
                    f"{theirs[key][:12]}...; recalibrate (kappa and phi belong to one estimator)")

    def to_json(self) -> str:
        d = {
            "format": CALIBRATION_FORMAT, "format_version": CALIBRATION_VERSION,
            "units": {"kappa": "-", "phi": "rad", "r0": "ohm"},
            "kappa_axes": ["finger", "sensor", "stretch|compression"],
            "kappa": self.kappa.tolist(), "phi": self.phi.tolist(), "r0": self.r0.tolist(),
            "estimator": self.estimator, "hand_design_hash": self.hand_design_hash, "report": to_jsonable(self.report),
        }
        return json.dumps(d, indent=1, allow_nan=True)

    @classmethod
    def from_json(cls, text: str) -> Calibration:
        d = read_versioned_json(text, CALIBRATION_FORMAT, CALIBRATION_VERSION, CalibrationError, "calibration")
        return cls(kappa=np.asarray(d["kappa"]), phi=np.asarray(d["phi"]), r0=np.asarray(d["r0"]),
                   estimator=d.get("estimator") or {}, hand_design_hash=d.get("hand_design_hash"),
                   report=d.get("report") or {})

    def save(self, path: str | os.PathLike) -> Path:
        return write_atomic(path, self.to_json())

    @classmethod
    def load(cls, path: str | os.PathLike) -> Calibration:
        path = Path(path)
        if not path.is_file():
            raise CalibrationError(f"{path}: calibration file not found")
        return cls.from_json(path.read_text())



# ---------------------------------------------------------------------------------------------------------------
# Estimator adapter
# ---------------------------------------------------------------------------------------------------------------


def estimator_ref(estimator: Any, checkpoint: str | os.PathLike | None = None) -> dict[str, Any]:
    """Identity of a shape estimator: kind, design_hash, weights_sha256 (of its state dict, or the checkpoint's),
    checkpoint path, class. Missing pieces are None (a duck-typed stand-in)."""
    ref: dict[str, Any] = {"kind": getattr(estimator, "kind", None) or None,
                           "design_hash": getattr(estimator, "design_hash", None) or None,
                           "weights_sha256": None, "checkpoint": None if checkpoint is None else str(checkpoint),
                           "class": type(estimator).__name__}
    state_dict = getattr(estimator, "state_dict", None)
    if callable(state_dict):
        h = hashlib.sha256()
        for k, v in sorted(state_dict().items()):
            h.update(k.encode())
            h.update(np.ascontiguousarray(v.detach().cpu().numpy()).tobytes())
        ref["weights_sha256"] = h.hexdigest()
    return ref


def _as_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def estimator_faces(estimator: Any, n_outputs: int) -> np.ndarray | None:
    """Surface triangles [K, 3] of the estimator's output mesh, or None when its outputs are a point cloud (no
    correspondence, e.g. DeepSoRo) or it declares no faces."""
    if not getattr(estimator, "has_correspondence", True):
        return None
    faces = getattr(estimator, "surface_faces", None)
    if faces is None:
        return None
    f = _as_numpy(faces).astype(np.int64).reshape(-1, 3)
    if len(f) == 0 or f.max() >= n_outputs:
        return None
    return f


# ---------------------------------------------------------------------------------------------------------------
# Calibration
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CalibrationOptions:
    """CMA-ES alignment settings.

    generations: at most this many CMA-ES generations. popsize: candidates per generation (None: cma's default
    4 + 3 ln D: 10 per finger for D = 9, 13 for the joint D = 27). sigma_log_kappa, sigma_phi: initial search std
    of log kappa and of phi (rad). kappa_bounds: kappa box. phi_bound: |phi| <= this (rad). frames: at most this
    many frames used (evenly spread over the valid ones). points: observed points per frame in the loss.
    candidates: K surface primitives per point (see `CandidateChamfer`). refresh_every: re-pick candidates every
    this many generations. outlier_distance: drop observed points farther than this (m) from the uncalibrated
    prediction (a hand in the view, the table; None keeps all). tolfun: stop when the best losses of recent
    generations differ by less than this (loss units). eval_points: observed points per frame for the exact UCD
    reported before/after (and for picking the result). informative_sampling: draw the loss's points with
    probability growing with their distance from the undeformed fingers (1-20 mm), so the budget goes to the parts
    that bend. loss: "distance" (mean distance, mm: the UCD that is reported, and less swayed by the few points an
    imperfect estimator gets badly wrong; on the virtual hand it recovered kappa better) or "squared" (the
    paper's sum of squared distances, as a mean in mm^2). fit_phi: also optimise phi (False: kappa only).
    per_finger: one CMA-ES per finger (2 S + 1 parameters each, run in lockstep and predicted in one batch)
    instead of one over all F (2 S + 1); valid because each observed point is scored against one finger (see
    `CandidateChamfer`), and it converges in far fewer generations. seed: CMA-ES and subsampling seed.
    """

    generations: int = 200
    popsize: int | None = None
    sigma_log_kappa: float = 0.1
    sigma_phi: float = 0.05
    kappa_bounds: tuple[float, float] = (0.5, 2.0)
    phi_bound: float = 0.35
    frames: int = 24
    points: int = 256
    candidates: int = 8
    refresh_every: int = 5
    outlier_distance: float | None = 0.02
    tolfun: float = 1e-5
    eval_points: int = 1000
    informative_sampling: bool = True
    loss: str = "distance"
    fit_phi: bool = True
    per_finger: bool = True
    seed: int = 0


class _Problem:
    """The objective over a fixed set of frames; all arrays in the hand frame, m."""

    def __init__(self, estimator: Any, raw: np.ndarray, obs: np.ndarray, mounts: Sequence[MountPose],
                 faces: np.ndarray | None, n_outputs: int, k: int, fit_phi: bool, squared: bool = True,
                 held: np.ndarray | None = None):
        self.estimator = estimator
        self.squared = squared
        self.raw = raw  # [T, F, S]
        t_count, f_count, s_count = raw.shape
        self.mode_input = has_mode_input(estimator)
        self.held = None if held is None else np.asarray(held, dtype=np.float32).reshape(t_count)  # [T]
        if self.mode_input and self.held is None:
            raise CalibrationError("the estimator takes the servo mode (mode_input: held 1.0 holding / 0.0 released) "
                                   "but the recording does not say whether the servos held (Recording.held); record "
                                   "with a hand that reports servos_held, or calibrate a strain-only estimator")
        self.shape = (f_count, s_count)
        self.mounts = tuple(mounts)
        self.fit_phi = fit_phi
        tri, used = surface_primitives(f_count, n_outputs, faces)
        # Only the points the primitives touch are placed and scored: re-index them compactly.
        remap = np.full(f_count * n_outputs, -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        self.triangles = remap[tri]
        self.used = used
        self.owner = used // n_outputs  # finger of each scored point
        self.n_outputs = n_outputs
        self.k = k
        self.chamfer = CandidateChamfer(obs, self.triangles, self.owner, k=k)
        self.evaluations = 0
        # The loss decodes only the output points the candidates use, where the estimator can (predict's rows):
        # rows [M] per-finger output indices, index [U] where scored point u sits in the [F * M] prediction.
        self.predicts_rows = "rows" in inspect.signature(estimator.predict).parameters
        self.rows: np.ndarray | None = None
        self.index = self.used

    def refresh(self, vertices: np.ndarray) -> None:
        """Re-pick the Chamfer candidates from a reference prediction vertices [T, U, 3] m (hand frame) and the
        output points the loss decodes."""
        self.chamfer.refresh(vertices)
        if not self.predicts_rows:
            return
        need = self.chamfer.needed_points()  # scored points u
        local = self.used[need] % self.n_outputs  # their per-finger output index
        rows = np.unique(local)
        index = np.zeros(len(self.used), dtype=np.int64)  # points no candidate uses are never read
        index[need] = self.owner[need] * len(rows) + np.searchsorted(rows, local)
        self.rows, self.index = rows, index

    @property
    def per_finger_dim(self) -> int:
        """Parameters per finger: 2 S log kappa (+ phi)."""
        return 2 * self.shape[1] + int(self.fit_phi)

    @property
    def dim(self) -> int:
        return self.shape[0] * self.per_finger_dim

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x [L, D] (per finger: log kappa [S, 2] flattened, then phi) -> kappa [L, F, S, 2], phi [L, F] rad."""
        x = np.atleast_2d(x).reshape(-1, self.shape[0], self.per_finger_dim)
        kappa = np.exp(x[..., : 2 * self.shape[1]]).reshape(len(x), *self.shape, 2)
        phi = x[..., -1] if self.fit_phi else np.zeros((len(x), self.shape[0]))
        return kappa, phi

    def predict_all(self, kappa: np.ndarray, raw: np.ndarray | None = None, held: np.ndarray | None = None,
                    rows: np.ndarray | None = None) -> np.ndarray:
        """Finger-frame outputs of every finger [L, T, F * N, 3] m float32 for kappa [L, F, S, 2] (the scored
        points are its rows `used`), or with rows [M] only those outputs per finger, [L, T, F * M, 3]; raw
        [T, F, S] and held [T] default to the problem's frames."""
        raw = self.raw if raw is None else raw
        held = self.held if held is None else held
        strain = apply_kappa(raw[None], kappa[:, None]).astype(np.float32)  # [L, T, F, S]
        lc, t_count = strain.shape[:2]
        kw = {} if rows is None else {"rows": rows}
        n_out = self.n_outputs if rows is None else len(rows)
        # A mode-input estimator gets the frames of each servo mode in a batch of their own: a model with a
        # network per mode then runs each frame through its own network only, not both.
        groups = [np.arange(t_count)]
        if self.mode_input:
            h = np.asarray(held, np.float32).reshape(t_count)
            groups = [np.flatnonzero(h == m) for m in np.unique(h)]
        v = np.empty((lc, t_count, self.shape[0], n_out, 3), np.float32)
        for g in groups:
            n = lc * len(g)
            if self.mode_input:
                kw["held"] = np.full(n, held[g[0]], np.float32)
            vg = _as_numpy(self.estimator.predict(strain[:, g].reshape(n, *self.shape), **kw))
            if vg.shape != (n, self.shape[0], n_out, 3):
                raise CalibrationError(f"estimator.predict returned shape {vg.shape}, expected "
                                       f"[{n}, {self.shape[0]}, {n_out}, 3]")
            v[:, g] = vg.reshape(lc, len(g), self.shape[0], n_out, 3)
        self.evaluations += lc
        return v.reshape(lc, t_count, -1, 3)

    def predict_finger(self, kappa: np.ndarray, raw: np.ndarray | None = None,
                       held: np.ndarray | None = None) -> np.ndarray:
        """Finger-frame scored points [L, T, U, 3] m for kappa [L, F, S, 2] (U: points the surface uses); raw
        [T, F, S] and held [T] default to the problem's frames."""
        return self.predict_all(kappa, raw, held)[:, :, self.used]

    def predict(self, kappa: np.ndarray, phi: np.ndarray, raw: np.ndarray | None = None,
                held: np.ndarray | None = None) -> np.ndarray:
        """Hand-frame scored points [L, T, U, 3] m for kappa [L, F, S, 2], phi [L, F] rad."""
        v = self.predict_finger(kappa, raw, held).astype(np.float64)
        rot, trans = mount_transforms(self.mounts, phi)  # [L, F, 3, 3], [F, 3]
        r = rot[:, self.owner]  # [L, U, 3, 3]
        return np.einsum("luij,ltuj->ltui", r, v) + trans[self.owner][None, None]

    def loss_per_finger(self, x: np.ndarray) -> np.ndarray:
        """Each finger's share of the loss (mean squared distance, mm^2, or mean distance, mm) for each row of
        x [L, D]: [L, F]."""
        kappa, phi = self.unpack(x)
        rot, trans = mount_transforms(self.mounts, phi)
        lpf = self.chamfer.loss_per_finger(self.predict_all(kappa, rows=self.rows), rot, trans, squared=self.squared,
                                           index=self.index)
        return lpf * (1e6 if self.squared else 1e3)

    def loss(self, x: np.ndarray) -> np.ndarray:
        """The loss (mm^2 or mm, see loss_per_finger) for each row of x [L, D]: [L]."""
        return self.loss_per_finger(x).sum(axis=1)


def has_mode_input(estimator: Any) -> bool:
    """True if the estimator takes the servo mode `held` beside the strains (a kinesoft.shape model with
    config.mode_input)."""
    return bool(getattr(estimator, "mode_input", False))


def _probe(estimator: Any, shape: tuple[int, ...]) -> np.ndarray:
    """One prediction at zero strain (servos holding), [1, F, N, 3]: the estimator's output size."""
    kw = {"held": np.ones(1, np.float32)} if has_mode_input(estimator) else {}
    return _as_numpy(estimator.predict(np.zeros((1, *shape), np.float32), **kw))


def _select_frames(rec: Recording, opts: CalibrationOptions, valid: np.ndarray, min_points: int) -> np.ndarray:
    have = np.array([len(p) >= min_points for p in rec.points])
    idx = np.flatnonzero(valid & have)
    if len(idx) == 0:
        raise CalibrationError(
            f"no usable frames: {int((~valid).sum())} of {rec.n_frames} have sensor faults and "
            f"{int((~have).sum())} have fewer than {min_points} observed points")
    if len(idx) > opts.frames:
        idx = idx[np.round(np.linspace(0, len(idx) - 1, opts.frames)).astype(int)]
    return idx


def calibrate(
    recording: Recording,
    estimator: Any,
    *,
    hand: HandDesign | None = None,
    options: CalibrationOptions = CalibrationOptions(),
    faces: np.ndarray | None = None,
    checkpoint: str | os.PathLike | None = None,
    progress: bool = True,
    callback: Callable[[int, np.ndarray, float], None] | None = None,
) -> Calibration:
    """Fit kappa [F, S, 2] and phi [F] to a recording with CMA-ES (see the module doc).

    Args:
        recording: resistances [T, F, S] ohm, r0 [F, S] ohm, point clouds [P_t, 3] m in the hand frame.
        estimator: `predict(strain [B, F, S]) -> vertices [B, F, N, 3] m` (finger frames).
        hand: nominal HandDesign (mounts); default: the one stored in the recording.
        faces: [K, 3] surface triangles of the estimator's output (default: estimator.surface_faces when its
            outputs are mesh vertices; otherwise its outputs are scored as points).
        checkpoint: where the estimator was loaded from (recorded in the result).
        progress: tqdm bar over generations. callback(generation, mean x [D], best loss) per generation.

    Returns:
        Calibration with kappa, phi, r0 and a report (UCD before/after in mm, history, wall time).

    Frames with invalid resistances (NaN, open circuit, non-positive, implausible strain) are left out and
    counted in the report.
    """
    import cma
    from tqdm.auto import tqdm

    t_start = time.perf_counter()
    hand = hand if hand is not None else recording.hand_design()
    if hand is None:
        raise CalibrationError("calibrate needs the nominal HandDesign (pass hand=..., or record it)")
    if hand.n_fingers != recording.n_fingers:
        raise CalibrationError(f"hand has {hand.n_fingers} fingers, the recording {recording.n_fingers}")
    n_sens = getattr(estimator, "n_sensors", None)
    if n_sens is not None and int(n_sens) != recording.n_sensors:
        raise CalibrationError(f"estimator takes {n_sens} sensors per finger, the recording has {recording.n_sensors}")
    design_hash = getattr(estimator, "design_hash", None)
    finger_hashes = {fd.design_hash() for fd in hand.fingers}
    if design_hash and finger_hashes and design_hash not in finger_hashes:
        raise CalibrationError(f"estimator was trained for finger design {design_hash[:12]}..., the hand's fingers "
                               f"are {sorted(h[:12] for h in finger_hashes)}")

    faults = check_resistance(recording.resistance, recording.r0)
    rng = np.random.default_rng(options.seed)
    frames = _select_frames(recording, options, faults.ok, min_points=max(8, options.points // 8))
    raw = raw_strain(recording.resistance[frames], recording.r0, validate=False)

    # Output size and surface of the estimator, from one prediction at zero strain.
    probe = _probe(estimator, raw.shape[1:])
    n_outputs = int(probe.shape[2])
    faces = estimator_faces(estimator, n_outputs) if faces is None else np.asarray(faces, dtype=np.int64)

    if options.loss not in ("squared", "distance"):
        raise CalibrationError(f"options.loss must be 'squared' or 'distance', got {options.loss!r}")
    problem = _Problem(estimator, raw, np.zeros((len(frames), 1, 3)), hand.mounts, faces, n_outputs,
                       options.candidates, options.fit_phi, squared=options.loss == "squared",
                       held=None if recording.held is None else recording.held[frames])
    x0 = np.zeros(problem.dim)
    ones = problem.unpack(x0)
    v0 = problem.predict(*ones)[0]  # uncalibrated prediction [T, U, 3]
    v_rest = problem.predict(*ones, raw=np.zeros_like(raw))[0]  # undeformed fingers

    # Observed points per frame: drop outliers (far from the uncalibrated prediction: a hand in the view, the
    # table), then draw `points` of them, preferring points far from the undeformed fingers: the clamped base
    # barely moves and says little about kappa or phi.
    obs = np.empty((len(frames), options.points, 3), dtype=np.float32)
    dropped_outliers = 0
    for i, t in enumerate(frames):
        p = recording.points[t]
        if len(p) > 8 * options.points:  # plenty: thin uniformly first, distances cost per point
            p = p[rng.choice(len(p), 8 * options.points, replace=False)]
        if options.outlier_distance is not None:
            keep = approx_distances(p, v0[i], problem.triangles) <= options.outlier_distance
            if keep.sum() >= options.points // 8:  # else the prediction, not the data, is off: keep all
                dropped_outliers += int((~keep).sum())
                p = p[keep]
        w = np.ones(len(p))
        if options.informative_sampling:
            w = np.clip(approx_distances(p, v_rest[i], problem.triangles), 1e-3, 2e-2)
        obs[i] = p[rng.choice(len(p), options.points, replace=len(p) < options.points, p=w / w.sum())]
    problem.chamfer = CandidateChamfer(obs, problem.triangles, problem.owner, k=options.candidates)
    frame_points = [recording.points[t] for t in frames]
    ucd0 = float(np.nanmean(ucd_per_frame(frame_points, v0, problem.triangles, options.eval_points)))

    # Per-finger parameter block: (log kappa [S, 2] flattened, phi). One CMA-ES per finger when the loss
    # separates (options.per_finger), else one over everything.
    per = problem.per_finger_dim
    f_count = problem.shape[0]
    n_k, n_phi = per - int(problem.fit_phi), int(problem.fit_phi)
    stds_f = np.r_[np.full(n_k, options.sigma_log_kappa), np.full(n_phi, options.sigma_phi)]
    lo_f = np.r_[np.full(n_k, math.log(options.kappa_bounds[0])), np.full(n_phi, -options.phi_bound)]
    hi_f = np.r_[np.full(n_k, math.log(options.kappa_bounds[1])), np.full(n_phi, options.phi_bound)]
    groups = [[f] for f in range(f_count)] if options.per_finger else [list(range(f_count))]
    ess, cols = [], []
    for b, fingers in enumerate(groups):
        n = len(fingers)
        cma_opts = {"CMA_stds": np.tile(stds_f, n), "bounds": [np.tile(lo_f, n).tolist(), np.tile(hi_f, n).tolist()],
                    "seed": options.seed * 1000 + b + 1, "maxiter": options.generations, "verbose": -9,
                    "tolfun": options.tolfun, "tolx": 1e-6}
        if options.popsize is not None:
            cma_opts["popsize"] = options.popsize
        ess.append(cma.CMAEvolutionStrategy(np.zeros(n * per), 1.0, cma_opts))
        cols.append(np.concatenate([np.arange(f * per, (f + 1) * per) for f in fingers]))
    popsize = max(es.popsize for es in ess)

    history: dict[str, list[float]] = {"best": [], "median": [], "sigma": []}
    best_x = x0.copy()
    best_f = np.full(len(ess), np.inf)
    bar = tqdm(total=options.generations, desc="calibrate", unit="gen", disable=not progress, leave=False)
    gen = 0

    def mean_x() -> np.ndarray:
        x = np.zeros(problem.dim)
        for es, c in zip(ess, cols, strict=True):
            x[c] = es.mean
        return x

    while gen < options.generations and not all(es.stop() for es in ess):
        if gen % max(1, options.refresh_every) == 0:
            problem.refresh(problem.predict(*problem.unpack(mean_x()))[0])
        xs = np.tile(mean_x(), (popsize, 1))  # a finished search keeps proposing its mean
        asked = []
        for es, c in zip(ess, cols, strict=True):
            if es.stop():
                asked.append(None)
                continue
            xb = np.asarray(es.ask())
            xs[: len(xb), c] = xb
            asked.append(xb)
        lpf = problem.loss_per_finger(xs)  # [popsize, F]
        gen_best, gen_median = 0.0, 0.0
        for b, (es, xb) in enumerate(zip(ess, asked, strict=True)):
            fb = lpf[:, groups[b]].sum(axis=1)
            if xb is not None:
                fb = fb[: len(xb)]
                es.tell(list(xb), fb.tolist())
                i = int(np.argmin(fb))
                if fb[i] < best_f[b]:
                    best_f[b] = fb[i]
                    best_x[cols[b]] = xb[i]
            gen_best += float(fb.min())
            gen_median += float(np.median(fb))
        history["best"].append(gen_best)
        history["median"].append(gen_median)
        history["sigma"].append(float(max(es.sigma for es in ess)))
        if callback is not None:
            callback(gen, mean_x(), gen_best)
        gen += 1
        bar.update(1)
        bar.set_postfix(loss=f"{gen_best:.4f}")
    bar.close()

    # The candidate-based loss is an upper bound that moved as candidates were refreshed: pick between the final
    # mean and the best samples by the exact UCD.
    choices = {"mean": mean_x(), "best": best_x}
    scores = {}
    for name, x in choices.items():
        v = problem.predict(*problem.unpack(x))[0]
        scores[name] = float(np.nanmean(ucd_per_frame(frame_points, v, problem.triangles, options.eval_points)))
    pick = min(scores, key=scores.get)
    kappa, phi = (a[0] for a in problem.unpack(choices[pick]))
    wall = time.perf_counter() - t_start
    return Calibration(
        kappa=kappa, phi=phi, r0=recording.r0, estimator=estimator_ref(estimator, checkpoint),
        hand_design_hash=hand.design_hash(),
        report={
            "ucd_initial_mm": 1e3 * ucd0, "ucd_final_mm": 1e3 * scores[pick], "picked": pick,
            "generations": gen, "evaluations": problem.evaluations,
            "stop": sorted({k for es in ess for k in es.stop()}),
            "wall_s": wall, "frames_used": [int(t) for t in frames], "frames_total": recording.n_frames,
            "frames_with_faults": int((~faults.ok).sum()), "faults": [str(f) for f in faults.faults[:20]],
            "points_per_frame": options.points, "outlier_points_dropped": dropped_outliers,
            "output_points": n_outputs, "surface": "points" if faces is None else "triangles",
            "options": asdict(options), "history": history,
            "loss_unit": "mm^2" if options.loss == "squared" else "mm",
        },
    )


def evaluate_ucd(recording: Recording, estimator: Any, calibration: Calibration | None = None, *,
                 hand: HandDesign | None = None, kappa: np.ndarray | None = None, phi: np.ndarray | None = None,
                 faces: np.ndarray | None = None, frames: np.ndarray | None = None,
                 max_points: int | None = 3000) -> np.ndarray:
    """Exact UCD per frame [T'] m of an estimator on a recording, with a calibration (or explicit kappa
    [F, S, 2] and phi [F]; neither: uncalibrated). Frames with sensor faults are skipped (NaN). max_points: score
    a fixed random subset of at most this many observed points per frame (None: all)."""
    hand = hand if hand is not None else recording.hand_design()
    kappa, phi = _kappa_phi(recording, calibration, kappa, phi)
    f_count, s_count = recording.n_fingers, recording.n_sensors
    idx = np.arange(recording.n_frames) if frames is None else np.asarray(frames)
    ok = check_resistance(recording.resistance[idx], recording.r0).ok
    out = np.full(len(idx), np.nan)
    if not ok.any():
        return out
    good = idx[ok]
    raw = raw_strain(recording.resistance[good], recording.r0, validate=False)
    probe = _probe(estimator, (f_count, s_count))
    n_outputs = int(probe.shape[2])
    faces = estimator_faces(estimator, n_outputs) if faces is None else faces
    held = None if recording.held is None else recording.held[good]
    problem = _Problem(estimator, raw, np.zeros((len(good), 1, 3)), hand.mounts, faces, n_outputs, 1, True,
                       held=held)
    kappa_b, phi_b = kappa[None], phi[None]
    for start in range(0, len(good), 32):  # chunks bound memory for long recordings
        sl = slice(start, start + 32)
        v = problem.predict(kappa_b, phi_b, raw=raw[sl], held=None if held is None else held[sl])[0]
        out[np.flatnonzero(ok)[sl]] = ucd_per_frame([recording.points[t] for t in good[sl]], v, problem.triangles,
                                                    max_points, seed=start)
    return out


def evaluate_vertices(recording: Recording, estimator: Any, true_vertices: np.ndarray,
                      calibration: Calibration | None = None, *, hand: HandDesign | None = None,
                      kappa: np.ndarray | None = None, phi: np.ndarray | None = None) -> np.ndarray:
    """Mean vertex distance per frame [T] m between an estimator's hand-frame vertices, placed with a calibration
    (or explicit kappa [F, S, 2] and phi [F]; neither: uncalibrated), and known true hand-frame vertices
    true_vertices [T, F, N, 3] m (a simulator's, for evaluation: a real hand has no such truth). Frames with
    sensor faults are NaN. Raises ValueError if the estimator's vertex count is not N."""
    hand = hand if hand is not None else recording.hand_design()
    kappa, phi = _kappa_phi(recording, calibration, kappa, phi)
    truth = np.asarray(true_vertices, np.float64)
    if truth.ndim != 4 or truth.shape[:2] != (recording.n_frames, recording.n_fingers) or truth.shape[3] != 3:
        raise ValueError(f"true_vertices must be [T, F, N, 3] = [{recording.n_frames}, {recording.n_fingers}, N, 3] "
                         f"m, got {truth.shape}")
    ok = check_resistance(recording.resistance, recording.r0).ok
    out = np.full(recording.n_frames, np.nan)
    if not ok.any():
        return out
    good = np.flatnonzero(ok)
    strain = apply_kappa(raw_strain(recording.resistance[good], recording.r0, validate=False), kappa)
    if has_mode_input(estimator) and recording.held is None:
        raise CalibrationError("the estimator takes the servo mode but the recording has no `held`")
    kw = {"held": recording.held[good].astype(np.float32)} if has_mode_input(estimator) else {}
    v = _as_numpy(estimator.predict(strain.astype(np.float32), **kw)).astype(np.float64)  # [T', F, N, 3]
    if v.shape[2] != truth.shape[2]:
        raise ValueError(f"the estimator predicts {v.shape[2]} vertices per finger, the truth has {truth.shape[2]}: "
                         "another mesh")
    out[good] = np.linalg.norm(place_fingers(v, hand.mounts, phi) - truth[good], axis=-1).mean(axis=(1, 2))
    return out


def _kappa_phi(recording: Recording, calibration: Calibration | None, kappa: np.ndarray | None,
               phi: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """kappa [F, S, 2] and phi [F] rad of a calibration, or the explicit ones, or the identity (kappa 1, phi 0)."""
    if calibration is not None:
        kappa, phi = calibration.kappa, calibration.phi
    kappa = np.ones((recording.n_fingers, recording.n_sensors, 2)) if kappa is None else np.asarray(kappa)
    phi = np.zeros(recording.n_fingers) if phi is None else np.asarray(phi)
    return kappa, phi
