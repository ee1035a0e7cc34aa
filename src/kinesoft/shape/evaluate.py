"""Evaluation and benchmark of shape models (`run_eval_shape`, `run_bench_shape`: pure functions for the CLI).

Metrics per evaluation set (see metrics.py): vertex error mean / p95 mm and tip error mm (models with vertex
correspondence), UCD mm (all models; observed = true surface, predicted = predicted surface or points),
inference time of one 3-finger frame through `predict_frame` on one CPU thread (median, microseconds) and
the training wall time recorded in the checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
import tyro

from kinesoft.shape.base import MODEL_KINDS, ShapeModel
from kinesoft.shape.checkpoint import load_estimator
from kinesoft.shape.metrics import error_summary_mm, tip_error, ucd_mm, vertex_errors
from kinesoft.shape.samples import (
    SamplesLike,
    as_samples,
    is_pushed,
    is_released,
    samples_fingerprint,
    servos_held,
    split_by_trajectory,
    subset,
)
from kinesoft.shape.train import TrainShapeConfig, copy_config, torch_determinism, train_model

PAPER_BASELINES = ("cc", "deepsoro", "linear", "mlp")
# Bench entries that are not model kinds: the strain-only ablation of KineSoft (mode_input=False), the
# one-network ablation (mode input, mode_split=False: the flag as one more encoder input) and the cubic probe
# fitted on each held-out set's mode alone (the reference of the push / kinesthetic targets).
STRAIN_ONLY = "kinesoft_strain_only"
ONE_NETWORK = "kinesoft_one_network"
KINESOFT_ABLATIONS = {STRAIN_ONLY: {"mode_input": False, "mode_split": False},
                      ONE_NETWORK: {"mode_input": True, "mode_split": False}}
PROBE_PER_MODE = "probe_per_mode"
BENCH_BASELINES = (*PAPER_BASELINES, STRAIN_ONLY)
# What the benchmark reports of each model's training run (closed-form fits have no epochs).
TRAINING_KEYS = ("epochs_run", "best_epoch", "best_val_error_mm", "train_wall_s", "stopped_early", "hit_epoch_cap",
                 "lr_schedule", "final_lr", "steps_per_epoch")


def time_frame(model: ShapeModel, n_fingers: int = 3, repeats: int = 2000, seed: int = 0) -> float:
    """Median wall time (microseconds) of predict_frame on a numpy [n_fingers, S] strain, one thread (a
    mode-input model gets held = 1.0, the control loop's call)."""
    rng = np.random.default_rng(seed)
    mean = model.strain_mean.cpu().numpy()
    std = model.strain_std.cpu().numpy()
    frames = (mean + std * rng.normal(size=(64, n_fingers, model.n_sensors))).astype(np.float32)
    held = 1.0 if model.mode_input else None
    with torch_determinism(1):
        for i in range(50):  # warm-up: builds the cache, touches the memory
            model.predict_frame(frames[i % 64], held)
        ts = np.empty(repeats)
        for i in range(repeats):
            t = time.perf_counter()
            model.predict_frame(frames[i % 64], held)
            ts[i] = time.perf_counter() - t
    return float(np.median(ts) * 1e6)


def predict_samples(model: ShapeModel, s: SamplesLike, chunk: int = 64) -> np.ndarray:
    """Model output for every sample: [R, N, 3] (or [R, P, 3]) m (each sample's servo mode as `held`)."""
    strain = np.asarray(s.sensor_strain, np.float32)
    return model.predict(strain[:, None, :], held=servos_held(s), chunk=chunk)[:, 0]


def evaluate_model(
    model: ShapeModel,
    s: SamplesLike,
    tip_k: int = 1,
    obs_level: int = 1,
    pred_level: int = 1,
    ucd_max_frames: int = 400,
) -> dict[str, Any]:
    """Metrics of `model` on samples `s` (one finger per sample). Errors in mm; NaN where not applicable.

    UCD uses at most ucd_max_frames evenly spaced frames (cKDTree per frame); obs_level / pred_level densify
    the observed true surface / the predicted mesh surface (0: vertices only).
    """
    r = len(s.sensor_strain)
    out: dict[str, Any] = {"n_samples": int(r)}
    if r == 0:
        return out | {"vertex_mean_mm": math.nan, "vertex_p95_mm": math.nan, "tip_mean_mm": math.nan,
                      "ucd_mm": math.nan}
    pred = predict_samples(model, s)
    true = np.asarray(s.vertices, np.float32)
    faces = np.asarray(s.surface_faces)
    if model.has_correspondence:
        es = error_summary_mm(vertex_errors(pred, true))
        tip = tip_error(pred, true, np.asarray(s.rest_vertices), tip_k) * 1e3
        out |= {"vertex_mean_mm": es["mean_mm"], "vertex_p95_mm": es["p95_mm"], "vertex_max_mm": es["max_mm"],
                "tip_mean_mm": float(tip.mean()), "tip_p95_mm": float(np.percentile(tip, 95))}
    else:
        out |= {"vertex_mean_mm": math.nan, "vertex_p95_mm": math.nan, "vertex_max_mm": math.nan,
                "tip_mean_mm": math.nan, "tip_p95_mm": math.nan}
    sel = np.linspace(0, r - 1, min(r, ucd_max_frames)).round().astype(np.int64)
    u = ucd_mm(true[sel], pred[sel], faces, pred_is_mesh=model.has_correspondence, obs_level=obs_level,
               pred_level=pred_level)
    out |= {"ucd_mm": float(u.mean()), "ucd_frames": int(len(sel))}
    return out


def _fmt(x: Any, nd: int = 4) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}" if abs(x) < 1000 else f"{x:.0f}"
    return str(x)


def format_table(rows: list[dict[str, Any]], cols: list[tuple[str, str]]) -> str:
    """Plain-text table: rows of dicts, cols = (key, header)."""
    cells = [[h for _, h in cols]] + [[_fmt(r.get(k)) for k, _ in cols] for r in rows]
    w = [max(len(c[i]) for c in cells) for i in range(len(cols))]
    lines = ["  ".join(c[i].rjust(w[i]) if i else c[i].ljust(w[i]) for i in range(len(cols))) for c in cells]
    lines.insert(1, "  ".join("-" * x for x in w))
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------------
# eval
# ---------------------------------------------------------------------------------------------------------------


@dataclass
class EvalShapeConfig:
    """Evaluate checkpoints on a dataset.

    data: dataset path (or pass samples to run_eval_shape). ckpts: checkpoint directories.
    split: "all" (every sample) or "holdout": when the dataset is the one the checkpoint was trained on
    (same content fingerprint), only the trajectories it was not trained on; another dataset is used whole.
    Results are reported for all samples, tendon-only samples (no push) and pushed ones.
    out: JSON path ("" : <first ckpt>/eval.json).
    """

    data: str = ""
    ckpts: Annotated[tuple[str, ...], tyro.conf.arg(aliases=("--ckpt",))] = ()
    split: str = "holdout"
    out: str = ""
    tip_k: int = 1
    obs_level: int = 1
    pred_level: int = 1
    ucd_max_frames: int = 400
    timing: bool = True


def mode_masks(s: SamplesLike) -> dict[str, np.ndarray]:
    """[R] bool masks of tendon_only (no push, servos holding), pushes (a push while the servos hold) and,
    only if s has any, kinesthetic (servos released, a demonstrator pressing) samples of s."""
    p, k = is_pushed(s), is_released(s)
    out = {"tendon_only": ~p & ~k, "pushes": p & ~k}
    if k.any():
        out["kinesthetic"] = k
    return out


def _modes(s: SamplesLike) -> dict[str, SamplesLike]:
    """The samples of s split by mode_masks."""
    return {name: subset(s, m) for name, m in mode_masks(s).items()}


def _partitions(s: SamplesLike) -> dict[str, SamplesLike]:
    return {"all": s, **_modes(s)}


def run_eval_shape(cfg: EvalShapeConfig, data: str | Path | SamplesLike | None = None) -> dict[str, Any]:
    """Evaluate every checkpoint of cfg.ckpts; prints a table, writes JSON; returns {"results": [...]}.

    A checkpoint for another finger design than the dataset's raises DesignMismatchError.
    """
    if cfg.split not in ("all", "holdout"):
        raise ValueError(f"split must be 'all' or 'holdout', got {cfg.split!r}")
    if not cfg.ckpts:
        raise ValueError("no checkpoints given (EvalShapeConfig.ckpts)")
    s = as_samples(data if data is not None else cfg.data)
    fingerprint = samples_fingerprint(s)
    rows = []
    for ck in cfg.ckpts:
        model = load_estimator(ck, design=s)
        ss = s
        same_data = model.training_summary.get("data_fingerprint") == fingerprint
        if cfg.split == "holdout" and same_data:
            # train + validation trajectories were both used for fitting / model selection.
            used = [*(model.training_summary.get("train_trajectories") or []),
                    *(model.training_summary.get("val_trajectories") or [])]
            ss = subset(s, ~np.isin(np.asarray(s.trajectory), np.asarray(used, dtype=np.int64)))
        us = time_frame(model) if cfg.timing else math.nan
        for part, ps in _partitions(ss).items():
            m = evaluate_model(model, ps, cfg.tip_k, cfg.obs_level, cfg.pred_level, cfg.ucd_max_frames)
            rows.append({"ckpt": str(ck), "kind": model.kind, "set": part, "holdout": cfg.split == "holdout"
                         and same_data, **m, "infer_us": us,
                         "frames_per_s": 1e6 / us if us == us else math.nan,
                         "train_wall_s": model.training_summary.get("train_wall_s")})
    cols = [("kind", "model"), ("set", "set"), ("n_samples", "n"), ("vertex_mean_mm", "vert mean mm"),
            ("vertex_p95_mm", "vert p95 mm"), ("tip_mean_mm", "tip mm"), ("ucd_mm", "UCD mm"),
            ("infer_us", "us/frame"), ("train_wall_s", "train s")]
    table = format_table(rows, cols)
    print(table)
    outp = Path(cfg.out) if cfg.out else Path(cfg.ckpts[0]) / "eval.json"
    outp.parent.mkdir(parents=True, exist_ok=True)
    res = {"config": {"data": str(cfg.data), "split": cfg.split, "ckpts": list(cfg.ckpts)}, "results": rows,
           "table": table}
    outp.write_text(json.dumps(res, indent=1, default=str))
    return res


# ---------------------------------------------------------------------------------------------------------------
# bench
# ---------------------------------------------------------------------------------------------------------------


def _bench_train_config() -> TrainShapeConfig:
    # Every learned model trains to convergence under the same rule: same data and validation split,
    # plateau lr halving and early stopping with the same patience, and a cap no model should reach.
    return TrainShapeConfig(lr_schedule="plateau", epochs=3000, patience=40, lr_patience=10)


@dataclass
class BenchShapeConfig:
    """Train every model of `models` and compare them on held-out sets (one JSON object on stdout).

    With no arguments it runs on its own datasets, generated with fixed seeds and cached under runs/bench/data
    (3000 default samples, seed 1, to train on; 1000 samples of seed 101 held out and split by mode into
    tendon-only, tendon-held pushes and kinesthetic sets), and trains the models into runs/bench/shape/<kind>,
    where `kinesoft bench align` reuses them.
    models: model kinds (kinesoft, mlp and linear with their default servo-mode input) and two entries that
    are not kinds: "kinesoft_strain_only" (KineSoft with mode_input=False, the ablation),
    "kinesoft_one_network" (mode input into one shared network, mode_split=False: the other ablation, reported
    but not a target) and "probe_per_mode"
    (a cubic probe fitted, unweighted, on the training samples of each held-out set's mode alone: tendon-only,
    tendon-held pushes, kinesthetic; each set is scored by its own probe).
    data: training dataset ("" = the benchmark's own). test: one held-out dataset split by mode.
    test_tendon / test_push / test_kinesthetic: separate held-out datasets (their tendon-only, tendon-driven and
    kinesthetic samples respectively). With data given and no test set, test_fraction of data's trajectories
    are held out and split by mode.
    train: shared training settings (model and out are set per model): every learned model trains to
    convergence under the same rule (lr_schedule "plateau": the same patience, the same validation split, an
    epoch cap the JSON shows no model reached). epochs_baseline overrides the cap for mlp / deepsoro when > 0.
    Targets checked (for "kinesoft"): tendon-only mean vertex error <= target_tendon_mm; pushes and kinesthetic
    mean vertex error each <= target_probe_ratio x that mode's probe (probe_per_mode; the mixed "probe" when
    it is not run); lower than every baseline (paper baselines and the strain-only ablation) on every set
    (mean vertex error, UCD against deepsoro); frames/s >= target_fps; no learned model stopped by the cap.
    """

    data: str = ""
    test: str = ""
    test_tendon: str = ""
    test_push: str = ""
    test_kinesthetic: str = ""
    out: str = "runs/bench/shape"
    models: tuple[str, ...] = ("kinesoft", STRAIN_ONLY, ONE_NETWORK, PROBE_PER_MODE, "probe", "linear", "mlp", "cc",
                               "deepsoro")
    test_fraction: float = 0.2
    seed: int = 0
    epochs_baseline: int = 0
    data_workers: int = 2
    """Worker processes generating the benchmark's own datasets when they are missing."""
    train: TrainShapeConfig = field(default_factory=_bench_train_config)
    tip_k: int = 1
    obs_level: int = 1
    pred_level: int = 1
    ucd_max_frames: int = 400
    timing_repeats: int = 2000
    target_tendon_mm: float = 0.05
    target_probe_ratio: float = 1.1
    target_fps: float = 4000.0


def _bench_sets(cfg: BenchShapeConfig, s: SamplesLike) -> tuple[SamplesLike, dict[str, SamplesLike]]:
    if cfg.test:
        return s, _modes(as_samples(cfg.test))
    if cfg.test_tendon or cfg.test_push or cfg.test_kinesthetic:
        sets = {}
        if cfg.test_tendon:
            sets["tendon_only"] = _modes(as_samples(cfg.test_tendon))["tendon_only"]
        if cfg.test_push:
            tp = as_samples(cfg.test_push)
            sets["pushes"] = subset(tp, ~is_released(tp))  # all its tendon-driven samples, as before
        if cfg.test_kinesthetic:
            tk = as_samples(cfg.test_kinesthetic)
            sets["kinesthetic"] = subset(tk, is_released(tk))
        return s, sets
    keep, hold = split_by_trajectory(s, cfg.test_fraction, cfg.seed + 1000)
    return subset(s, keep), _modes(subset(s, hold))


def check_targets(results: dict[str, dict[str, dict[str, Any]]], cfg: BenchShapeConfig) -> dict[str, Any]:
    """Pass/fail of the benchmark targets for "kinesoft" (missing entries count as not checked: None)."""
    k = results.get("kinesoft")
    if k is None:
        return {}
    t: dict[str, Any] = {}
    to = k.get("tendon_only", {})
    t["tendon_only_vertex_mean_le_target"] = (
        None if "vertex_mean_mm" not in to else bool(to["vertex_mean_mm"] <= cfg.target_tendon_mm))
    probe = results.get(PROBE_PER_MODE) or results.get("probe", {})
    for set_name in ("pushes", "kinesthetic"):
        pr, kp = probe.get(set_name, {}), k.get(set_name, {})
        t[f"{set_name}_within_ratio_of_probe"] = (
            None if "vertex_mean_mm" not in pr or "vertex_mean_mm" not in kp or pr.get("n_samples", 0) == 0
            else bool(kp["vertex_mean_mm"] <= cfg.target_probe_ratio * pr["vertex_mean_mm"]))
    for b in BENCH_BASELINES:
        for set_name in ("tendon_only", "pushes", "kinesthetic"):
            rb, rk = results.get(b, {}).get(set_name), k.get(set_name)
            if not rb or not rk or rb.get("n_samples", 0) == 0:
                continue
            key = "ucd_mm" if b == "deepsoro" else "vertex_mean_mm"
            t[f"beats_{b}_{set_name}"] = bool(rk[key] < rb[key])
    fps = k.get("tendon_only", {}).get("frames_per_s")
    t["fps_ge_target"] = None if fps is None else bool(fps >= cfg.target_fps)
    trained = [r.get("training", {}) for r in results.values()]
    trained = [tr for tr in trained if "hit_epoch_cap" in tr]
    if trained:
        t["no_model_hit_epoch_cap"] = not any(tr.get("hit_epoch_cap") for tr in trained)
    checked = [v for v in t.values() if v is not None]
    t["all_pass"] = bool(checked) and all(checked)
    return t


def _per_mode_probes(cfg: BenchShapeConfig, tr: SamplesLike, va: SamplesLike, sets: dict[str, SamplesLike],
                     out: Path, extra: dict[str, Any], rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """For each held-out set: a cubic probe fitted on the training samples of that set's mode alone, with
    uniform weights (push_weight / kinesthetic_weight 1: the mode's own best cubic fit), scored on that set."""
    tr_masks, va_masks = mode_masks(tr), mode_masks(va)
    res: dict[str, dict[str, Any]] = {}
    for set_name, ss in sets.items():
        m_tr = tr_masks.get(set_name)
        if m_tr is None or not m_tr.any():
            print(f"[bench] probe_per_mode: no {set_name} training samples; not fitted", file=sys.stderr)
            continue
        m_va = va_masks.get(set_name, np.zeros(len(va.sensor_strain), bool))
        tcfg = copy_config(cfg.train, model="probe", out=str(out / set_name), seed=cfg.seed, push_weight=1.0,
                           kinesthetic_weight=1.0)
        print(f"[bench] fitting the {set_name} probe on {int(m_tr.sum())} samples", file=sys.stderr)
        r = train_model(subset(tr, m_tr), subset(va, m_va) if m_va.any() else subset(tr, m_tr), tcfg,
                        extra_summary={**extra, "fitted_on": set_name})
        us = time_frame(r.model, repeats=cfg.timing_repeats)
        m = evaluate_model(r.model, ss, cfg.tip_k, cfg.obs_level, cfg.pred_level, cfg.ucd_max_frames)
        m |= {"infer_us": us, "frames_per_s": 1e6 / us, "train_wall_s": r.summary.get("train_wall_s"),
              "fitted_on": set_name, "n_fit_samples": int(m_tr.sum())}
        res[set_name] = m
        rows.append({"kind": PROBE_PER_MODE, "set": set_name, **m})
    return res


def run_bench_shape(cfg: BenchShapeConfig, data: str | Path | SamplesLike | None = None) -> dict[str, Any]:
    """Train (or resume) each model into out/<kind>/, evaluate on the held-out sets, print and write
    out/bench.json: per model and set vertex mean/p95 mm, tip mm, UCD mm, inference us per 3-finger frame,
    training wall time, and the target checks. Returns that dict."""
    s = as_samples(data if data is not None else cfg.data)
    train_s, sets = _bench_sets(cfg, s)
    keep, val = split_by_trajectory(train_s, cfg.train.val_fraction, cfg.seed)
    tr, va = subset(train_s, keep), subset(train_s, val)
    fp = samples_fingerprint(train_s)  # which data each checkpoint was trained on, as `train-shape` records it
    out = Path(cfg.out)
    results: dict[str, dict[str, dict[str, Any]]] = {}
    training: dict[str, dict[str, Any]] = {}
    rows = []
    mode_input: dict[str, bool] = {}
    extra = {"data": str(cfg.data) or "in-memory", "data_fingerprint": fp}
    for name in cfg.models:
        if name == PROBE_PER_MODE:
            results[name] = _per_mode_probes(cfg, tr, va, sets, out / name, extra, rows)
            mode_input[name] = False
            continue
        kind = "kinesoft" if name in KINESOFT_ABLATIONS else name
        if kind not in MODEL_KINDS:
            raise ValueError(f"unknown bench model {name!r}; choose from {sorted(MODEL_KINDS)} + "
                             f"{[*KINESOFT_ABLATIONS, PROBE_PER_MODE]}")
        ep = cfg.epochs_baseline if (cfg.epochs_baseline > 0 and kind in ("mlp", "deepsoro")) else cfg.train.epochs
        tcfg = copy_config(cfg.train, model=kind, out=str(out / name), seed=cfg.seed, epochs=ep)
        if name in KINESOFT_ABLATIONS:
            tcfg.kinesoft = dataclasses.replace(tcfg.kinesoft, **KINESOFT_ABLATIONS[name])
        print(f"[bench] training {name} on {len(tr.sensor_strain)} samples", file=sys.stderr)
        res = train_model(tr, va, tcfg, extra_summary=extra)
        model = res.model
        mode_input[name] = model.mode_input
        us = time_frame(model, repeats=cfg.timing_repeats)
        results[name] = {}
        training[name] = {k: res.summary.get(k) for k in TRAINING_KEYS if k in res.summary}
        for set_name, ss in sets.items():
            m = evaluate_model(model, ss, cfg.tip_k, cfg.obs_level, cfg.pred_level, cfg.ucd_max_frames)
            m |= {"infer_us": us, "frames_per_s": 1e6 / us, "train_wall_s": res.summary.get("train_wall_s")}
            results[name][set_name] = m
            rows.append({"kind": name, "set": set_name, **m})
    targets = check_targets({k: {**v, "training": training.get(k, {})} for k, v in results.items()}, cfg)
    cols = [("kind", "model"), ("set", "set"), ("n_samples", "n"), ("vertex_mean_mm", "vert mean mm"),
            ("vertex_p95_mm", "vert p95 mm"), ("tip_mean_mm", "tip mm"), ("ucd_mm", "UCD mm"),
            ("infer_us", "us/frame"), ("frames_per_s", "frames/s"), ("train_wall_s", "train s")]
    table = format_table(rows, cols)
    trows = [{"kind": k, **v} for k, v in training.items()]
    tcols = [("kind", "model"), ("epochs_run", "epochs"), ("best_epoch", "best epoch"),
             ("best_val_error_mm", "best val mm"), ("train_wall_s", "train s"), ("stopped_early", "early stop"),
             ("hit_epoch_cap", "hit cap")]
    table += "\n\ntraining (same data, same validation split, same stopping rule):\n" + format_table(trows, tcols)
    # The human-readable table goes to stderr: `kinesoft bench shape` prints one JSON object on stdout.
    print(table, file=sys.stderr)
    print("targets:", json.dumps(targets, indent=1), file=sys.stderr)
    out.mkdir(parents=True, exist_ok=True)
    report = {"results": results, "training": training, "targets": targets, "table": table,
              "mode_input": mode_input,
              "sets": {k: len(v.sensor_strain) for k, v in sets.items()},
              "n_train": len(tr.sensor_strain), "n_val": len(va.sensor_strain),
              "config": {"data": cfg.data, "models": list(cfg.models), "seed": cfg.seed,
                         "epoch_cap": cfg.train.epochs, "lr_schedule": cfg.train.lr_schedule,
                         "patience": cfg.train.patience, "lr_patience": cfg.train.lr_patience,
                         "test_fraction": cfg.test_fraction, "test": cfg.test}}
    (out / "bench.json").write_text(json.dumps(report, indent=1, default=str))
    return report


# ---------------------------------------------------------------------------------------------------------------
# inference cost of decoder shapes
# ---------------------------------------------------------------------------------------------------------------

DECODER_VARIANTS: dict[str, dict[str, Any]] = {
    "separable K=32 (default)": {"decoder": "separable", "basis_dim": 32},
    "separable K=48": {"decoder": "separable", "basis_dim": 48},
    "separable K=64": {"decoder": "separable", "basis_dim": 64},
    "separable K=96": {"decoder": "separable", "basis_dim": 96},
    "separable K=128": {"decoder": "separable", "basis_dim": 128},
    "pointwise 32": {"decoder": "pointwise", "decoder_hidden": (32,)},
    "pointwise 48": {"decoder": "pointwise", "decoder_hidden": (48,)},
    "pointwise 64": {"decoder": "pointwise", "decoder_hidden": (64,)},
    "pointwise 32-32": {"decoder": "pointwise", "decoder_hidden": (32, 32)},
    "pointwise 64-64": {"decoder": "pointwise", "decoder_hidden": (64, 64)},
    "pointwise 128-128 (paper-like)": {"decoder": "pointwise", "decoder_hidden": (128, 128), "pos_hidden": ()},
}


def decoder_cost_table(
    n_vertices: int = 2000, n_fingers: int = 3, n_sensors: int = 4, repeats: int = 1000,
    variants: dict[str, dict[str, Any]] | None = None,
) -> list[dict[str, Any]]:
    """Measured predict_frame time ([n_fingers, S] -> [n_fingers, N, 3]) of random-weight ShapeEstimators.

    One CPU thread, median over `repeats`. Returns rows {name, config, infer_us, frames_per_s}. The cost
    depends only on the architecture and N, not on the weights.
    """
    from kinesoft.shape.base import Normaliser
    from kinesoft.shape.kinesoft_model import KineSoftConfig, ShapeEstimator

    rng = np.random.default_rng(0)
    rest = rng.uniform(-0.015, 0.015, size=(n_vertices, 3)) + np.array([0.0, 0.06, 0.0])
    norm = Normaliser(np.zeros(n_sensors), np.ones(n_sensors), 0.01, rest.mean(0), 0.06)
    rows = []
    for name, kw in (variants or DECODER_VARIANTS).items():
        with torch_determinism(1):
            torch.manual_seed(0)
            est = ShapeEstimator(rest, np.zeros((0, 3), np.int64), norm, KineSoftConfig(**kw))
        est.eval()
        us = time_frame(est, n_fingers, repeats)
        rows.append({"name": name, "config": kw, "infer_us": us, "frames_per_s": 1e6 / us})
    return rows
