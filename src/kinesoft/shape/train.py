"""Training of shape models on simulated samples (`run_train_shape`, a pure function for the CLI).

* Split by trajectory (never by sample): consecutive steps of one trajectory are near duplicates.
* Gradient models (kinesoft, deepsoro, mlp): Adam, cosine learning-rate decay, random vertex subsets per step
  (validation always uses all vertices), early stopping on the validation error, best weights kept.
  Deterministic for a seed: seeded init, one torch.Generator for every random draw, deterministic algorithms,
  fixed thread count. Resumable: `out`/resume.pt holds model + optimiser + scheduler + generator state at an
  epoch boundary; rerunning with the same `out` and config continues there (and gives the same result as an
  uninterrupted run).
* Closed-form models (linear, probe, cc) are fitted once.
* A mode-split kinesoft estimator (`KineSoftConfig.mode_split`) trains its two branches one after the other,
  each on its own servo mode's samples only (held: tendon-only and tendon-held pushes; released: kinesthetic),
  each with its own early stopping, output refit, resume file and loss curve in `out`/held and `out`/released.
* Models with mode input get each sample's servo mode (`samples.servos_held`: 1 holding, 0 released, from the
  store's servo_angles) beside its strains, in training, validation and the output refit alike.
Outputs in `out`: shape.json + shape.safetensors (checkpoint), loss_curve.png, train_log.json, resume.pt.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kinesoft.shape.base import MODEL_KINDS, Normaliser, ShapeModel, config_to_dict
from kinesoft.shape.baselines import CCConfig, DeepSoRoConfig, LinearConfig, MLPConfig, ProbeConfig, chamfer_sq
from kinesoft.shape.checkpoint import save_checkpoint
from kinesoft.shape.kinesoft_model import KineSoftConfig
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

RESUME_NAME = "resume.pt"


@dataclass
class TrainShapeConfig:
    """Training of one shape model.

    data: dataset path (kinesoft-sim store) or, from Python, pass samples to run_train_shape(cfg, data=...).
    model: kinesoft | deepsoro | linear | mlp | cc | probe. out: output directory (checkpoint + logs).
    epochs: passes over the training split (steps_per_epoch = ceil(R_train / batch_size), at least
      min_steps_per_epoch). patience: stop after this many epochs without validation improvement (0: never).
    lr decays with a cosine from lr to lr_final over all steps. vertices_per_step: random vertex subset per
    step (0: all). max_val_samples: validation frames (evenly spaced over the validation trajectories).
    threads: torch threads (1 for determinism and a fair one-thread budget). resume: continue from
    out/resume.pt when its config and data match. refit_output: after gradient training, solve the
    separable kinesoft decoder's output layer in closed form on the training split (kept only if the
    validation error improves; see ShapeEstimator.refit_output). max_epochs_per_run: stop this call after
    that many epochs as if interrupted (resume file written, no checkpoint unless training finished); the
    next call with the same out continues. For time-sliced runs on shared machines (0: no limit).
    loss: "mse" (paper) or "l2" (mean vertex distance; see base.vertex_loss). push_weight: loss weight of
    samples with a push relative to tendon-only ones, for every model kind (0 drops them from the fit;
    validation keeps all). Default 0 from measurement on the 60-trajectory MOE set: what a push does beyond
    the bending the strains see is unobservable, and with few push trajectories fitting it is fitting
    noise, which also blurs the tendon map: weight 1 gave 0.20 / 0.69 mm (tendon-only / pushes held-out
    mean vertex error), 0.1 gave 0.09 / 0.66, 0 gave 0.027 / 0.31. Revisit with much more push data.
    kinesthetic_weight: loss weight of kinesthetic samples (servos released, a demonstrator pressing; see
    `kinesoft.data.SimulateConfig.release_probability`). Demonstrations are recorded in this mode, so the
    estimator must know how a released finger bends. Measured on the 5000-sample MOE set (40 % kinesthetic
    trajectories), held-out mean vertex error tendon-only / kinesthetic: trained without kinesthetic data 0.021 /
    0.60 mm, 1.0 gave 0.110 / 0.260 mm, 0.3 (default) 0.080 / 0.269 mm. Some strains occur in both modes with
    different shapes, so the mixture costs tendon-only accuracy.
    strain_noise: std of Gaussian noise added to the input strains of every gradient-training batch (and to
    the strains the closed-form output refit sees); validation stays clean. Real sensors are noisy (the MOE
    DAQ: ~0.2 % resistance noise, ~1e-3 strain). Measured without it: the kinesoft estimator's tendon-only error
    went 0.083 -> 0.227 mm with 1e-3 strain noise at test time (the unconstrained MLP: 0.225 -> 0.252), which
    made it lose to the MLP and constant curvature on the virtual hand. Closed-form models ignore it.
    """

    data: str = ""
    model: str = "kinesoft"
    out: str = "runs/shape/kinesoft"
    epochs: int = 300
    seed: int = 0
    val_fraction: float = 0.15
    batch_size: int = 64
    min_steps_per_epoch: int = 1
    lr: float = 2e-3
    lr_final: float = 1e-5
    weight_decay: float = 0.0
    patience: int = 40
    vertices_per_step: int = 256
    max_val_samples: int = 512
    threads: int = 1
    progress: bool = True
    resume: bool = True
    resume_every_s: float = 30.0
    refit_output: bool = True
    max_epochs_per_run: int = 0
    loss: str = "mse"
    push_weight: float = 0.0
    kinesthetic_weight: float = 0.3
    strain_noise: float = 1e-3
    lr_schedule: str = "cosine"
    """ "cosine": lr decays from lr to lr_final over `epochs` (the shipped estimator's recipe; early stopping
    after `patience` epochs without improvement). "plateau": a convergence rule that does not depend on the
    epoch budget, used by the benchmarks so every model trains to convergence under the same rule: lr is
    halved when the validation error has not improved by `min_delta` (relative) for `lr_patience` epochs,
    never below lr_final, and training stops after `patience` epochs without such an improvement; `epochs` is
    then only a cap (a run that reaches it reports `hit_epoch_cap`)."""
    lr_patience: int = 10
    min_delta: float = 1e-3
    kinesoft: KineSoftConfig = field(default_factory=KineSoftConfig)
    deepsoro: DeepSoRoConfig = field(default_factory=DeepSoRoConfig)
    mlp: MLPConfig = field(default_factory=MLPConfig)
    linear: LinearConfig = field(default_factory=LinearConfig)
    cc: CCConfig = field(default_factory=CCConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)

    def model_config(self) -> Any:
        if self.model not in MODEL_KINDS:
            raise ValueError(f"unknown shape model {self.model!r}; choose from {sorted(MODEL_KINDS)}")
        return getattr(self, self.model)


@dataclass
class TrainResult:
    model: ShapeModel
    summary: dict[str, Any]
    out: Path


@contextlib.contextmanager
def torch_determinism(threads: int):
    """Single-threaded, deterministic torch for the duration (restores the previous settings)."""
    prev_threads = torch.get_num_threads()
    prev_det = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.set_num_threads(prev_threads)
        torch.use_deterministic_algorithms(prev_det)


def sample_weights(train: SamplesLike, cfg: TrainShapeConfig) -> np.ndarray:
    """[R] loss weights: 1 for tendon-only samples, cfg.push_weight for tendon-held samples under a push,
    cfg.kinesthetic_weight for kinesthetic ones (servos released)."""
    return np.where(is_released(train), cfg.kinesthetic_weight, np.where(is_pushed(train), cfg.push_weight, 1.0))


def noisy_copy(s: SamplesLike, sigma: float, seed: int) -> SamplesLike:
    """s with Gaussian noise of std sigma added to its strains (s itself when sigma is 0)."""
    if sigma <= 0:
        return s
    import dataclasses

    c = subset(s, np.arange(len(np.asarray(s.sensor_strain))))
    e = np.asarray(c.sensor_strain, np.float64)
    noise = np.random.default_rng([seed, 0x5EA]).standard_normal(e.shape)
    return dataclasses.replace(c, sensor_strain=(e + sigma * noise).astype(np.float32))


def _fingerprint(cfg: TrainShapeConfig, train: SamplesLike, val: SamplesLike) -> str:
    """Identity of (training-relevant config, data split): a resume file only continues the same run."""
    d = dataclasses.asdict(cfg)
    for k in ("epochs", "progress", "resume", "out", "data", "resume_every_s", "max_epochs_per_run", "refit_output"):
        d.pop(k)
    d = {k: v for k, v in d.items() if k not in MODEL_KINDS or k == cfg.model}
    h = hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode())
    for s in (train, val):
        h.update(np.ascontiguousarray(s.sensor_strain, dtype=np.float32).tobytes())
        h.update(np.ascontiguousarray(s.trajectory, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(train.rest_vertices, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def _val_subset(val: SamplesLike, n: int) -> SamplesLike:
    r = len(val.sensor_strain)
    if n <= 0 or r <= n:
        return val
    return subset(val, np.linspace(0, r - 1, n).round().astype(np.int64))


VAL_SURFACE_POINTS = 256  # true surface vertices scored per validation frame for point-cloud models


def validation_error(model: ShapeModel, s: SamplesLike, chunk: int = 64, weights: np.ndarray | None = None) -> float:
    """Mean per-vertex error (m) over all vertices of all samples; for point models, the mean distance from
    the true surface vertices to the predicted points (UCD). weights: [R] per-sample weights of that mean
    (training passes the loss's sample weights, so early stopping selects for what is being fitted; samples
    of weight 0, e.g. tendon-held pushes at push_weight 0, then do not steer it). None or all zero: uniform."""
    strain = torch.as_tensor(np.asarray(s.sensor_strain), dtype=torch.float32)
    verts = torch.as_tensor(np.asarray(s.vertices), dtype=torch.float32)
    held = torch.as_tensor(servos_held(s))
    w = np.ones(len(strain)) if weights is None or not np.any(weights) else np.asarray(weights, np.float64)
    per_sample = []
    was = model.training
    model.eval()
    with torch.inference_mode():
        for i in range(0, len(strain), chunk):
            p = model(strain[i : i + chunk], held[i : i + chunk])
            t = verts[i : i + chunk]
            if model.has_correspondence:
                e = torch.linalg.norm(p - t, dim=-1)
            else:  # UCD from a fixed, evenly spaced subset of the true surface vertices: an unbiased estimate
                # of the full mean at a fraction of the [B, Q, P] distance cost (the reported UCD uses them all)
                surf = model.surface_index
                if len(surf) > VAL_SURFACE_POINTS:
                    surf = surf[torch.linspace(0, len(surf) - 1, VAL_SURFACE_POINTS).round().long()]
                t = t[:, surf]
                e = torch.cdist(t, p).min(dim=2).values
            per_sample.append(e.double().mean(dim=1).numpy())
    model.train(was)
    if not per_sample:
        return 0.0
    return float(np.sum(w * np.concatenate(per_sample)) / np.sum(w))


def _lr_lambda(total: int, ratio: float):
    def f(step: int) -> float:
        t = min(step / max(total, 1), 1.0)
        return ratio + (1.0 - ratio) * 0.5 * (1.0 + math.cos(math.pi * t))

    return f


def _plot_curve(history: list[dict[str, float]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(ep, [h["train_loss"] for h in history], label="train loss (normalised MSE)")
    ax2 = ax.twinx()
    ax2.semilogy(ep, [h["val_error_mm"] for h in history], color="C1", label="val error (mm)")
    ax.set_xlabel("epoch")
    ax.set_ylabel("train loss")
    ax2.set_ylabel("validation error [mm]")
    ax.set_title(title)
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _train_gradient(
    model: ShapeModel, train: SamplesLike, val: SamplesLike, cfg: TrainShapeConfig, out: Path, fp: str
) -> dict[str, Any]:
    targets = model.targets(train)  # [R, Q, 3]
    strain = torch.as_tensor(np.asarray(train.sensor_strain), dtype=torch.float32)
    held = torch.as_tensor(servos_held(train))  # [R] 1 servos holding, 0 released (used by mode-input models)
    weight = torch.as_tensor(sample_weights(train, cfg), dtype=torch.float32)
    if not bool((weight > 0).all()):  # zero-weight samples only cost time: leave them out
        keep = weight > 0
        targets, strain, held, weight = targets[keep], strain[keep], held[keep], weight[keep]
    val_w = sample_weights(val, cfg)
    r = len(strain)
    bs = min(cfg.batch_size, r)
    spe = max(cfg.min_steps_per_epoch, math.ceil(r / bs))
    total = cfg.epochs * spe
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.lr_schedule not in ("cosine", "plateau"):
        raise ValueError(f"lr_schedule must be 'cosine' or 'plateau', got {cfg.lr_schedule!r}")
    plateau = cfg.lr_schedule == "plateau"
    if plateau:  # stepped once per epoch on the validation error
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=cfg.lr_patience,
                                                           threshold=cfg.min_delta, min_lr=cfg.lr_final, eps=0.0)
    else:
        sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(total, cfg.lr_final / cfg.lr))
    gen = torch.Generator().manual_seed(cfg.seed)
    st: dict[str, Any] = {"epoch": 0, "best": math.inf, "best_epoch": -1, "bad": 0, "history": [],
                          "best_state": None, "wall_s": 0.0, "stopped_early": False}
    rpath = out / RESUME_NAME
    if cfg.resume and rpath.is_file():
        saved = torch.load(rpath, weights_only=True)
        if saved.get("fingerprint") != fp:
            raise RuntimeError(f"{rpath} belongs to a different run (config or data changed); "
                               "use another --out or delete the resume file")
        model.load_state_dict(saved["model"])
        opt.load_state_dict(saved["opt"])
        sched.load_state_dict(saved["sched"])
        gen.set_state(saved["gen"])
        st = saved["state"]
        if not plateau:  # a longer run than the one saved stretches the cosine over the new total
            sched.lr_lambdas[0] = _lr_lambda(total, cfg.lr_final / cfg.lr)

    def save_resume() -> None:
        tmp = rpath.with_name(RESUME_NAME + ".tmp")
        torch.save({"fingerprint": fp, "model": model.state_dict(), "opt": opt.state_dict(),
                    "sched": sched.state_dict(), "gen": gen.get_state(), "state": st}, tmp)
        tmp.replace(rpath)

    t_start = time.perf_counter() - st["wall_s"]
    last_save = time.perf_counter()
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.epochs, initial=st["epoch"], desc=f"train {model.kind}", unit="ep", file=sys.stderr,
                   dynamic_ncols=True)
    model.train()
    ran = 0
    interrupted = False
    while st["epoch"] < cfg.epochs and not st["stopped_early"]:
        if cfg.max_epochs_per_run and ran >= cfg.max_epochs_per_run:
            interrupted = True
            break
        ran += 1
        perm = torch.randperm(r, generator=gen)
        if spe * bs > r:  # more steps than one pass: keep drawing permutations
            perm = torch.cat([perm] + [torch.randperm(r, generator=gen) for _ in range(math.ceil(spe * bs / r))])
        losses = []
        for k in range(spe):
            idx = perm[k * bs : (k + 1) * bs]
            vidx = model.target_subset(cfg.vertices_per_step, gen)
            tgt = targets[idx] if vidx is None else targets[idx[:, None], vidx[None, :]]
            w = weight[idx]
            x = strain[idx]
            if cfg.strain_noise > 0:  # sensor noise: a net that is not told about it amplifies it
                x = x + cfg.strain_noise * torch.randn(x.shape, generator=gen)
            loss = (model.batch_loss(x, tgt, vidx, cfg.loss, held=held[idx]) * w).sum() / w.sum().clamp_min(1e-12)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if not plateau:
                sched.step()
            losses.append(float(loss.detach()))
        v = validation_error(model, val, weights=val_w)
        if plateau:
            sched.step(v)
        st["epoch"] += 1
        st["history"].append({"epoch": st["epoch"], "train_loss": float(np.mean(losses)), "val_error_mm": v * 1e3,
                              "lr": float(opt.param_groups[0]["lr"])})
        # cosine: any improvement resets the patience; plateau: only one by more than min_delta (relative),
        # so a model creeping down by rounding-level steps counts as converged.
        significant = v < st["best"] * (1.0 - cfg.min_delta) if plateau else v < st["best"]
        if v < st["best"]:
            st.update(best=v, best_epoch=st["epoch"],
                      best_state={k: t.detach().clone() for k, t in model.state_dict().items()})
        if significant:
            st["bad"] = 0
        else:
            st["bad"] += 1
            if cfg.patience and st["bad"] >= cfg.patience:
                st["stopped_early"] = True
        st["wall_s"] = time.perf_counter() - t_start
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{st['history'][-1]['train_loss']:.3g}", val_mm=f"{v * 1e3:.4f}",
                            best_mm=f"{st['best'] * 1e3:.4f}")
        done = st["epoch"] >= cfg.epochs or st["stopped_early"]
        pause = bool(cfg.max_epochs_per_run) and ran >= cfg.max_epochs_per_run
        if cfg.resume and (done or pause or time.perf_counter() - last_save > cfg.resume_every_s):
            save_resume()
            last_save = time.perf_counter()
    if bar is not None:
        bar.close()
    if interrupted:
        return {"interrupted": True, "epochs_run": st["epoch"], "train_wall_s": st["wall_s"],
                "best_val_error_mm": st["best"] * 1e3, "history": st["history"]}
    if st["best_state"] is not None:
        model.load_state_dict(st["best_state"])
    model.eval()
    refit = None
    if cfg.refit_output and getattr(model, "config", None) is not None and hasattr(model, "refit_output") \
            and getattr(model.config, "decoder", "") == "separable":
        t0 = time.perf_counter()
        before = {k: t.detach().clone() for k, t in model.state_dict().items()}
        info = model.refit_output(noisy_copy(train, cfg.strain_noise, cfg.seed), select=val,
                                  sample_weight=sample_weights(train, cfg))
        v = validation_error(model, val, weights=val_w)
        refit = {**info, "val_error_mm_before": st["best"] * 1e3, "val_error_mm_after": v * 1e3,
                 "kept": v < st["best"], "wall_s": time.perf_counter() - t0}
        if v < st["best"]:
            st["best"] = v
        else:
            model.load_state_dict(before)
        st["wall_s"] += refit["wall_s"]
    if st["history"]:
        _plot_curve(st["history"], out / "loss_curve.png", f"{model.kind}: best val {st['best'] * 1e3:.4f} mm")
    return {"epochs_run": st["epoch"], "steps_per_epoch": spe, "best_epoch": st["best_epoch"],
            "best_val_error_mm": st["best"] * 1e3, "stopped_early": st["stopped_early"],
            "hit_epoch_cap": bool(st["epoch"] >= cfg.epochs and not st["stopped_early"]),
            "lr_schedule": cfg.lr_schedule, "final_lr": float(opt.param_groups[0]["lr"]),
            "train_wall_s": st["wall_s"], "refit_output": refit, "history": st["history"]}


#: Branch index (the servo mode `held`) -> name of the branch and of its subdirectory of `out`.
SPLIT_BRANCHES = {1: "held", 0: "released"}


def _train_split(
    model: ShapeModel, train: SamplesLike, val: SamplesLike, cfg: TrainShapeConfig, out: Path, fp: str
) -> dict[str, Any]:
    """Train each branch of a mode-split estimator on its mode's samples (see module doc); summary dict."""
    branches: dict[str, Any] = {}
    held_tr, held_va, weighted = servos_held(train), servos_held(val), sample_weights(train, cfg) > 0
    for mode, name in SPLIT_BRANCHES.items():
        tr_m, va_m = held_tr == mode, held_va == mode
        n_tr = int((tr_m & weighted).sum())
        if n_tr == 0:
            raise ValueError(f"mode-split training: no {name} samples with loss weight > 0 in the training split; "
                             "the data need both servo-held and released trajectories (or train with "
                             "mode_split=False)")
        val_m = subset(val, va_m)
        if not va_m.any():  # tiny datasets: the split by trajectory may leave one mode out of validation
            print(f"[train] warning: no {name} frames in the validation split; the {name} branch is validated on "
                  "its training frames (early stopping then sees no overfitting)", file=sys.stderr)
            val_m = subset(train, tr_m)
        sub = out / name
        sub.mkdir(parents=True, exist_ok=True)
        print(f"[train] {name} branch on {n_tr} samples", file=sys.stderr)
        branch, tr_sub = model.branches[mode], subset(train, tr_m)
        branch.set_normaliser(Normaliser.fit(tr_sub))  # the branch's own scales: it depends on its mode only
        info = _train_gradient(branch, tr_sub, val_m, cfg, sub, f"{fp}:{name}")
        branches[name] = {k: v for k, v in info.items() if k != "history"}
        (sub / "train_log.json").write_text(json.dumps({"summary": branches[name],
                                                        "history": info.get("history", [])}, default=str))
        if info.get("interrupted"):
            return {"interrupted": True, "branches": branches,
                    "epochs_run": sum(b.get("epochs_run", 0) for b in branches.values())}
    model.eval()
    bs = list(branches.values())
    return {"epochs_run": sum(b["epochs_run"] for b in bs), "best_epoch": None,
            "best_val_error_mm": validation_error(model, val, weights=sample_weights(val, cfg)) * 1e3,
            "stopped_early": all(b["stopped_early"] for b in bs),
            "hit_epoch_cap": any(b["hit_epoch_cap"] for b in bs), "lr_schedule": cfg.lr_schedule,
            "train_wall_s": sum(b["train_wall_s"] for b in bs), "branches": branches, "history": []}


def train_model(
    train: SamplesLike,
    val: SamplesLike,
    cfg: TrainShapeConfig,
    out: str | Path | None = None,
    extra_summary: dict[str, Any] | None = None,
) -> TrainResult:
    """Build and train `cfg.model` on in-memory splits; writes the checkpoint to `out` (default cfg.out)."""
    outp = Path(out if out is not None else cfg.out)
    outp.mkdir(parents=True, exist_ok=True)
    cls = MODEL_KINDS[cfg.model] if cfg.model in MODEL_KINDS else None
    mcfg = cfg.model_config()
    if getattr(mcfg, "mode_split", False) and getattr(mcfg, "mode_input", False):
        modes = set(np.unique(servos_held(train)).tolist())
        if modes != {0.0, 1.0}:  # nothing to split: one network (its mode flag is then a constant)
            print(f"[train] the training data hold only {'servo-held' if 1.0 in modes else 'released'} frames: "
                  "training one network (mode_split=False)", file=sys.stderr)
            mcfg = dataclasses.replace(mcfg, mode_split=False)
    vsub = _val_subset(val, cfg.max_val_samples)
    with torch_determinism(cfg.threads):
        torch.manual_seed(cfg.seed)
        model = cls.from_samples(train, mcfg)
        t0 = time.perf_counter()
        if model.fit_mode == "closed_form":
            fit_info = model.fit(train, sample_weight=sample_weights(train, cfg))
            wall = time.perf_counter() - t0
            v = validation_error(model, vsub, weights=sample_weights(vsub, cfg))
            info = {"fit": fit_info, "train_wall_s": wall, "best_val_error_mm": v * 1e3, "epochs_run": 0}
        elif getattr(model, "branches", None) is not None:
            info = _train_split(model, train, vsub, cfg, outp, _fingerprint(cfg, train, vsub))
        else:
            info = _train_gradient(model, train, vsub, cfg, outp, _fingerprint(cfg, train, vsub))
    summary = {
        "kind": cfg.model,
        "seed": cfg.seed,
        "n_train_samples": len(train.sensor_strain),
        "n_val_samples": len(val.sensor_strain),
        "train_trajectories": sorted(int(t) for t in np.unique(train.trajectory)),
        "val_trajectories": sorted(int(t) for t in np.unique(val.trajectory)),
        "train_config": {k: v for k, v in config_to_dict(cfg).items() if k not in MODEL_KINDS},
        **{k: v for k, v in info.items() if k != "history"},
        **(extra_summary or {}),
    }
    (outp / "train_log.json").write_text(json.dumps({"summary": summary, "history": info.get("history", [])},
                                                    indent=1, default=str))
    if not info.get("interrupted"):
        save_checkpoint(model, outp, training=summary)
    return TrainResult(model=model, summary=summary, out=outp)


def run_train_shape(cfg: TrainShapeConfig, data: str | Path | SamplesLike | None = None) -> TrainResult:
    """Train `cfg.model` on a dataset (path, or an in-memory samples object via `data`), split by trajectory.

    Returns TrainResult(model, summary, out); the checkpoint is `cfg.out` (load with load_estimator).
    """
    src = data if data is not None else cfg.data
    if src is None or (isinstance(src, str) and not src):
        raise ValueError("no training data: set TrainShapeConfig.data or pass data=")
    s = as_samples(src)
    keep, hold = split_by_trajectory(s, cfg.val_fraction, cfg.seed)
    desc = str(src) if isinstance(src, (str, Path)) else "in-memory"
    return train_model(subset(s, keep), subset(s, hold), cfg,
                       extra_summary={"data": desc, "data_fingerprint": samples_fingerprint(s)})


def copy_config(cfg: TrainShapeConfig, **changes: Any) -> TrainShapeConfig:
    """A modified copy of a training config (nested model configs copied, not shared)."""
    return dataclasses.replace(copy.deepcopy(cfg), **changes)


__all__ = ["TrainResult", "TrainShapeConfig", "chamfer_sq", "copy_config", "run_train_shape", "train_model",
           "validation_error"]
