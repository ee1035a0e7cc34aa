"""Domain-alignment benchmark: calibrate shape estimators on a virtual hand with a hidden sim-to-real gap and
score them on held-out kinesthetic recordings (prints ONE JSON object).

For every estimator given (checkpoint directories, e.g. constant curvature, DeepSoRo, linear, unconstrained
MLP, KineSoft) the same procedure runs: `kinesoft.align.calibrate` on a calibration recording, then the UCD
(one-way Chamfer, observed points -> predicted surface, mm) on held-out recordings of the same hand. For
reference the KineSoft estimator is also scored with the hidden TRUE kappa and phi. Reported beside the paper's
ratios (KineSoft / DeepSoRo 0.59 = 1.92 / 3.27 mm, KineSoft / linear 0.39 = 1.92 / 4.91 mm, Table "Shape
Estimation Fidelity") with kappa and phi errors against the hidden truth and calibration wall times.

This is an evaluation harness: it is the one place (with tests) allowed to read the virtual hand's truth.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.bench.common import checkpoint_hash, provenance

PAPER_UCD_MM = {"kinesoft": 1.92, "deepsoro": 3.27, "linear": 4.91, "mlp": 4.36}
PAPER_RATIOS = {"kinesoft/deepsoro": round(1.92 / 3.27, 2), "kinesoft/linear": round(1.92 / 4.91, 2)}
BENCH_MODELS = ("kinesoft", "deepsoro", "linear", "mlp", "cc")  # the paper's Table 1 rows
KIND_NAMES = {"cc": "constant_curvature", "deepsoro": "deepsoro", "linear": "linear", "mlp": "mlp",
              "kinesoft": "kinesoft", "probe": "probe"}


@dataclass
class BenchAlignConfig:
    """Calibrate estimators on a virtual hand with a hidden gap and score them on held-out recordings."""

    estimators: tuple[str, ...] = ()
    """Shape checkpoints, each "name=path" or "path" (name from the checkpoint's kind). None given: the five
    models of the paper's table (KineSoft, DeepSoRo, linear, MLP, constant curvature) trained on the same data
    by `kinesoft bench shape` (runs/bench/shape/<kind>), training the ones that are missing."""
    stand_ins: bool = False
    """Quick run: closed-form stand-ins (linear, constant curvature) fitted on a few in-process simulated
    samples instead of the real models (not the paper's comparison)."""
    calibration_frames: int = 48
    """Frames of the calibration recording."""
    eval_frames: int = 24
    """Frames per held-out recording."""
    eval_recordings: int = 1
    """Held-out recordings (other demonstrator seeds, same hand)."""
    gap_seed: int = 0
    """Seed of the hidden domain gap (the "real" hand)."""
    seed: int = 0
    """Demonstrator / noise seed of the calibration recording (held-out ones use seed + 1, ...)."""
    variant: str | None = None
    """MOE finger variant of the virtual hand ("solid", "hollow"; None: the MOE default). Another variant than
    the default needs --estimators trained on it (the bench's own checkpoints are of the default)."""
    element_size: float | None = None
    """Virtual hand finger mesh size [m] (None: the design default, the estimators' training mesh; a coarser
    hand adds a discretisation gap that calibration absorbs into kappa)."""
    generations: int = 200
    """CMA-ES generations at most."""
    calibration_points: int = 256
    """Observed points per frame in the CMA-ES loss."""
    calibration_max_frames: int = 48
    """Frames of the calibration recording used by CMA-ES (48 instead of 24: held-out UCD 0.491 -> 0.464 mm,
    kappa error 7.9 -> 6.5 % mean, 22 -> 36 s)."""
    fallback_samples: int = 240
    """Simulated training samples for the stand-in estimators when no checkpoint is given."""
    out: Path | None = None
    """Also write the JSON here."""
    progress: bool = False


def _parse_estimators(specs: tuple[str, ...]) -> list[tuple[str | None, Path]]:
    out = []
    for spec in specs:
        name, _, path = spec.rpartition("=") if "=" in spec else (None, "", spec)
        out.append((name or None, Path(path)))
    return out


def _load_checkpoints(specs: tuple[str, ...], finger_design) -> tuple[dict[str, Any], dict[str, str]]:
    from kinesoft.shape import check_design, load_estimator

    models, paths = {}, {}
    for name, path in _parse_estimators(specs):
        model = load_estimator(path)
        check_design(model, finger_design, source=str(path))
        key = name or KIND_NAMES.get(model.kind, model.kind)
        if key in models:
            raise ValueError(f"two estimators named {key!r}; use name=path to tell them apart")
        models[key], paths[key] = model, str(path)
    return models, paths


def _fallback_estimators(cfg: BenchAlignConfig) -> dict[str, Any]:
    """Closed-form stand-ins fitted on a small simulated dataset of the nominal finger at the training range."""
    from kinesoft.data import SimulateConfig, load_samples, run_simulate
    from kinesoft.shape import ConstantCurvature, LinearShape

    with tempfile.TemporaryDirectory(prefix="kinesoft-bench-align-") as tmp:
        store = Path(tmp) / "train.zarr"
        run_simulate(SimulateConfig(out=store, samples=cfg.fallback_samples, workers=0, seed=cfg.seed + 7,
                                    element_size=cfg.element_size, progress=cfg.progress, steps_per_trajectory=10))
        train = load_samples(store)
    models = {}
    for name, cls in (("linear", LinearShape), ("constant_curvature", ConstantCurvature)):
        m = cls.from_samples(train)
        m.fit(train)
        m.eval()
        models[name] = m
    return models


def _kappa_phi_error(cal, truth) -> dict[str, float]:
    """kappa errors overall and per side (kappa[..., 0] stretch, [..., 1] compression), %, and phi errors, deg.
    The sides differ in observability: tendon bending compresses the whole finger, so compression appears in
    every frame, while stretch appears only in push frames, where four strains do not fix the push (issue 4)."""
    rel = np.abs(cal.kappa / truth.kappa - 1.0)  # [F, S, 2]
    dphi = np.degrees(np.abs(cal.phi - truth.phi))
    out = {"kappa_err_mean_pct": 100 * float(rel.mean()), "kappa_err_max_pct": 100 * float(rel.max())}
    for side, i in (("stretch", 0), ("compression", 1)):
        out[f"kappa_{side}_err_mean_pct"] = 100 * float(rel[..., i].mean())
        out[f"kappa_{side}_err_max_pct"] = 100 * float(rel[..., i].max())
    return out | {"phi_err_mean_deg": float(dphi.mean()), "phi_err_max_deg": float(dphi.max())}


def _true_hand_vertices(hand) -> np.ndarray:
    """The virtual hand's true vertices now, hand frame: [F, N, 3] m (evaluation only)."""
    truth = hand._truth_for_evaluation()
    return np.stack([m.apply(v) for m, v in zip(truth.mounts, truth.vertices, strict=True)])


def run_bench_align(cfg: BenchAlignConfig) -> dict[str, Any]:
    """Run the benchmark; returns the JSON-able result (the CLI prints it as one line)."""
    import torch

    from kinesoft.align import CalibrationOptions, calibrate, evaluate_ucd, evaluate_vertices, sign_coverage
    from kinesoft.align.record import RecordConfig, record_virtual

    torch.set_num_threads(1)
    t_all = time.perf_counter()
    notes: list[str] = []
    rec_cfg = RecordConfig(frames=cfg.calibration_frames, seed=cfg.seed, gap_seed=cfg.gap_seed,
                           variant=cfg.variant, element_size=cfg.element_size, progress=cfg.progress)
    t0 = time.perf_counter()
    cal_rec, hand, step_s = record_virtual(rec_cfg)
    record_s = time.perf_counter() - t0
    truth = hand._truth_for_evaluation()  # evaluation only
    finger = hand.design.fingers[0]
    evals, eval_truth = [], []  # held-out recordings and their true hand-frame vertices [T, F, N, 3] m
    for i in range(cfg.eval_recordings):
        frames_truth: list[np.ndarray] = []
        evals.append(record_virtual(replace(rec_cfg, frames=cfg.eval_frames, seed=cfg.seed + 1 + i),
                                    after_step=lambda h, acc=frames_truth: acc.append(_true_hand_vertices(h)))[0])
        eval_truth.append(np.stack(frames_truth))

    if cfg.estimators:
        models, paths = _load_checkpoints(cfg.estimators, finger)
    elif cfg.stand_ins:
        msg = ("bench align --stand-ins: closed-form stand-ins (linear, constant curvature) fitted on "
               f"{cfg.fallback_samples} in-process simulated samples; not the paper's five-model comparison.")
        print(msg, file=sys.stderr)
        notes.append(msg)
        models, paths = _fallback_estimators(cfg), {}
    else:
        from kinesoft.bench.shape import ensure_shape_models

        specs = tuple(f"{KIND_NAMES[k]}={p}" for k, p in ensure_shape_models(BENCH_MODELS).items())
        models, paths = _load_checkpoints(specs, finger)

    opts = CalibrationOptions(generations=cfg.generations, points=cfg.calibration_points,
                              frames=cfg.calibration_max_frames, seed=cfg.seed)

    def heldout_ucd_mm(model, **kw) -> float:
        return 1e3 * float(np.nanmean(np.concatenate([evaluate_ucd(r, model, **kw) for r in evals])))

    def heldout_kinesthetic_vertex_mm(model, **kw) -> float | None:
        """Mean vertex error on the held-out frames with the servos released (kinesthetic), mm; None for a model
        without vertex correspondence (DeepSoRo) or another mesh than the hand's."""
        if not getattr(model, "has_correspondence", True):
            return None
        errs = []
        for r, t in zip(evals, eval_truth, strict=True):
            if t.shape[2] != int(getattr(model, "n_outputs", t.shape[2])):
                return None
            e = evaluate_vertices(r, model, t, **kw)
            errs.append(e if r.held is None else e[np.asarray(r.held) == 0.0])
        e = np.concatenate(errs)
        return None if not np.isfinite(e).any() else 1e3 * float(np.nanmean(e))

    results: dict[str, Any] = {}
    for name, model in models.items():
        t0 = time.perf_counter()
        cal = calibrate(cal_rec, model, options=opts, checkpoint=paths.get(name), progress=cfg.progress)
        wall = time.perf_counter() - t0
        results[name] = {
            "kind": getattr(model, "kind", None), "checkpoint": paths.get(name),
            "ucd_mm": heldout_ucd_mm(model, calibration=cal),
            "ucd_uncalibrated_mm": heldout_ucd_mm(model),
            "ucd_calibration_recording_mm": cal.report["ucd_final_mm"],
            "kinesthetic_vertex_mm": heldout_kinesthetic_vertex_mm(model, calibration=cal),
            "kinesthetic_vertex_uncalibrated_mm": heldout_kinesthetic_vertex_mm(model),
            **_kappa_phi_error(cal, truth),
            "calibration_s": wall, "generations": cal.report["generations"], "stop": cal.report["stop"],
        }

    ref_name = "kinesoft" if "kinesoft" in models else min(results, key=lambda k: results[k]["ucd_mm"])
    if ref_name != "kinesoft":
        notes.append(f"no kinesoft estimator: the true-calibration reference uses {ref_name!r}")
    reference = {"estimator": ref_name,
                 "ucd_mm": heldout_ucd_mm(models[ref_name], kappa=truth.kappa, phi=truth.phi),
                 "kinesthetic_vertex_mm": heldout_kinesthetic_vertex_mm(models[ref_name], kappa=truth.kappa,
                                                                        phi=truth.phi)}
    ratios: dict[str, Any] = {}
    for other in ("deepsoro", "linear"):
        if "kinesoft" in results and other in results:
            ratios[f"kinesoft/{other}"] = results["kinesoft"]["ucd_mm"] / results[other]["ucd_mm"]
        ratios[f"kinesoft/{other}_paper"] = PAPER_RATIOS[f"kinesoft/{other}"]
    best = min(results, key=lambda k: results[k]["ucd_mm"])
    targets: dict[str, Any] = {}
    if "kinesoft" in results:
        k = results["kinesoft"]
        targets = {
            "kinesoft_lowest_ucd": best == "kinesoft",
            "kinesoft_ucd_le_1.5mm": k["ucd_mm"] <= 1.5,
            "within_1.2x_of_true_calibration": k["ucd_mm"] <= 1.2 * reference["ucd_mm"],
            # Issue 10: the stretch-side kappas are only partly observable (see _kappa_phi_error), so the kappa
            # target is on the compression side; the stretch side is reported (kappa_stretch_err_*).
            "compression_kappa_within_5pct": k["kappa_compression_err_max_pct"] <= 5.0,
            "phi_within_1deg": k["phi_err_max_deg"] <= 1.0,
            "kinesthetic_vertex_within_1.2x_of_true_calibration": (
                None if k["kinesthetic_vertex_mm"] is None or reference["kinesthetic_vertex_mm"] is None
                else k["kinesthetic_vertex_mm"] <= 1.2 * reference["kinesthetic_vertex_mm"]),
            "calibration_le_60s": k["calibration_s"] <= 60.0,
        }
    cov = sign_coverage(cal_rec)
    return {
        "benchmark": "align",
        "config": json.loads(json.dumps(asdict(cfg), default=str)),
        "gap": {"youngs_modulus_pa": truth.material.youngs_modulus,
                "kappa_range": [float(truth.kappa.min()), float(truth.kappa.max())],
                "phi_deg": np.degrees(truth.phi).tolist()},
        "recording": {"frames": cal_rec.n_frames, "points_per_frame": float(np.mean([len(p) for p in cal_rec.points])),
                      "sign_coverage_min_frames": int(cov.min()), "virtual_step_s": step_s, "record_s": record_s,
                      "eval_frames": int(sum(r.n_frames for r in evals))},
        "estimators": results,
        "best": best,
        "reference_true_calibration": reference,
        "ratios": ratios,
        "paper_ucd_mm": PAPER_UCD_MM,
        "targets": targets,
        "notes": notes,
        "checkpoints": {k: {"path": p, "hash": checkpoint_hash(p)} for k, p in paths.items()},
        "training_data": {k: _training_summary(models[k]) for k in paths},
        "provenance": provenance(t_all),
        "wall_s": time.perf_counter() - t_all,
    }


def _training_summary(model: Any) -> dict[str, Any]:
    """What a loaded checkpoint says it was trained on (dataset, epochs, validation error, time)."""
    tr = getattr(model, "training_summary", None) or {}
    return {key: tr.get(key) for key in ("data", "data_fingerprint", "n_train_samples", "epochs_run",
                                          "best_val_error_mm", "train_wall_s", "hit_epoch_cap")}


__all__ = ["BenchAlignConfig", "run_bench_align"]
