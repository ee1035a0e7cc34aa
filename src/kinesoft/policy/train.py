"""`kinesoft train-policy`: train the KineSoft shape policy or the strain policy on a demonstration store.

    run_train_policy(TrainPolicyConfig(data=Path("data/T.zarr"), policy="kinesoft", out=Path("runs/policy/T")))

Steps: select the complete, successful episodes; hold out a few whole episodes (validation loss, shape-basis error,
open-loop chunk error); fit the shape basis (kinesoft) and the min-max normalisers on the training episodes; DDPM
training with AdamW, linear warm-up then cosine learning rate, EMA weights; write the EMA policy as a checkpoint
(also on Ctrl-C, marked interrupted), a loss-curve PNG, and print a summary.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tqdm.auto import tqdm

from kinesoft.policy.basis import ShapeBasis
from kinesoft.policy.dataset import (
    DemoDataError,
    load_frames,
    measurement_key,
    open_demo_store,
    select_episodes,
    window_indices,
    wrist_feature_rows,
)
from kinesoft.policy.geometry import relative_motion
from kinesoft.policy.model import EMA, DiffusionPolicy, PolicyConfig, PolicySpec


@dataclass
class TrainPolicyConfig:
    """Train a diffusion policy (KineSoft shape policy or strain policy) on demonstrations."""

    data: Path = Path("data/task.zarr")
    """Demonstration store (kinesoft record-demos)."""
    policy: Literal["kinesoft", "strain"] = "kinesoft"
    """kinesoft: estimated shapes in, shape changes out (ShapeController); strain: raw strains in and out
    (StrainTrackingController)."""
    out: Path = Path("runs/policy/task")
    """Checkpoint folder (policy.json, policy.safetensors, loss.png)."""
    epochs: int = 100
    """Passes over the training frames. Measured on the shared 2-core machine (load ~7): 12.6 s per epoch for 50
    demonstrations of 80 frames (3600 training samples, 57 steps), so 100 epochs take ~21 min plus ~40 s of
    preparation, inside the 30 min budget."""
    batch_size: int = 64
    """Samples per step."""
    lr: float = 3e-4
    """AdamW peak learning rate."""
    weight_decay: float = 1e-6
    """AdamW weight decay (Diffusion Policy's)."""
    warmup_steps: int = 200
    """Linear learning-rate warm-up, then cosine decay to 0 at the last step."""
    val_fraction: float = 0.1
    """Share of episodes held out (at least one when there are two or more)."""
    val_every: int = 5
    """Epochs between validation losses."""
    seed: int = 0
    """Seed of initialisation, batches, noise."""
    threads: int = 1
    """torch threads. 1 by default: on the shared 2-core machine a second thread made a training step 9x slower
    (2.4 s against 0.27 s, threads spinning against other processes); try 2 on an idle machine."""
    truth_vertices: bool = False
    """Ablation: train the kinesoft policy on the simulator's true vertices (truth/vertices) instead of the
    estimates."""
    max_minutes: float | None = None
    """Stop after this many minutes of training (the checkpoint says so); None: all epochs."""
    progress: bool = True
    """tqdm progress bar on stderr."""
    net: PolicyConfig = field(default_factory=PolicyConfig)
    """Network, horizons and diffusion settings."""


@dataclass
class TrainPolicyResult:
    out: Path
    policy: DiffusionPolicy
    summary: dict[str, Any]


@dataclass
class Prepared:
    """Normalised training tensors. state [T, Ds], wrist [T, 9], points [T, P, 3] or None (all frames);
    obs [M, To] and act [M, H, Da] per sample; train / val sample indices."""

    state: torch.Tensor
    wrist: torch.Tensor
    points: torch.Tensor | None
    obs: np.ndarray
    act: torch.Tensor
    train: np.ndarray
    val: np.ndarray
    actions_raw: np.ndarray

    def batch(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        rows = torch.as_tensor(self.obs[idx])
        b = {"state": self.state[rows], "wrist": self.wrist[rows], "actions": self.act[torch.as_tensor(idx)]}
        if self.points is not None:
            b["points"] = self.points[rows]
        return b


def split_episodes(n: int, val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions (into the selected episodes) of training and held-out episodes: the last ones are held out."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n_val = 0 if n < 2 else min(n - 1, max(1, int(round(val_fraction * n))))
    return np.arange(n - n_val), np.arange(n - n_val, n)


def build_spec(kind: str, frames: Any, store: Any, n_components: int, source: dict[str, Any]) -> PolicySpec:
    a = frames.attrs
    m = frames.measurement
    f = int(m.shape[1])
    if kind == "kinesoft":
        n = int(m.shape[2])
        s = int(a.get("n_sensors") or 0)
    else:
        n, s = int(a.get("n_vertices") or 0), int(m.shape[2])
    return PolicySpec(kind=kind, n_fingers=f, n_sensors=s, n_vertices=n, n_components=n_components,
                      design_hash=str(a.get("design_hash") or ""), frame_rate_hz=float(a.get("frame_rate_hz") or 10.0),
                      mounts=tuple(map(tuple, np.asarray(a.get("mounts", np.zeros((0, 16))), np.float64)
                                       .reshape(-1, 16).tolist())), source=source)


def basis_errors(basis: ShapeBasis, vertices: np.ndarray, bounds: np.ndarray, horizon: int) -> dict[str, float]:
    """Held-out reconstruction errors in mm: of the shapes [T, F, N, 3] and of the chunk changes V_{t+j} - V_t
    (what the actions carry), mean and 95th percentile vertex distance."""
    err_v = np.linalg.norm(basis.decode_np(basis.encode_np(vertices)) - vertices, axis=-1)
    _, act = window_indices(bounds, 1, horizon)
    pick = act[:: max(1, len(act) // 200)]  # ~200 chunks are plenty for a mean
    dv = vertices[pick[:, 1:]] - vertices[pick[:, :1]]
    err_d = np.linalg.norm(basis.decode_np(basis.encode_change_np(dv), change=True) - dv, axis=-1)
    return {"shape_mean_mm": 1e3 * float(err_v.mean()), "shape_p95_mm": 1e3 * float(np.percentile(err_v, 95)),
            "change_mean_mm": 1e3 * float(err_d.mean()), "change_p95_mm": 1e3 * float(np.percentile(err_d, 95)),
            "change_size_mean_mm": 1e3 * float(np.linalg.norm(dv, axis=-1).mean())}


def prepare(cfg: TrainPolicyConfig, truth_map: Callable[[np.ndarray], np.ndarray] | None = None
            ) -> tuple[DiffusionPolicy, Prepared, dict[str, Any]]:
    """Read the store, fit basis and normalisers, build the policy and the normalised training tensors.

    truth_map (cfg.truth_vertices only): one frame's true vertices [F, N_w, 3] m on the world's mesh -> [F, N, 3] m
    on the estimator's, the mesh the policy acts on (`kinesoft.tasks.rollout.demo_truth_map`); required when the
    store's two meshes differ."""
    net = cfg.net
    store = open_demo_store(cfg.data)
    chosen, skipped = select_episodes(store)
    if cfg.truth_vertices and cfg.policy != "kinesoft":
        raise ValueError("truth_vertices is an ablation of the kinesoft policy only")
    key = measurement_key(cfg.policy, cfg.truth_vertices)
    if cfg.truth_vertices and truth_map is None:
        n_est, n_true = store.attrs.get("n_vertices"), store.attrs.get("n_truth_vertices")
        if n_est != n_true:
            raise DemoDataError(
                f"{cfg.data}: truth/vertices are on the world's finger mesh ({n_true} vertices per finger) and the "
                f"estimates on the estimator's ({n_est}); the policy acts on the estimator's mesh, so training on "
                "the true vertices needs a truth_map (kinesoft.tasks.rollout.demo_truth_map)")
    frames = load_frames(store, chosen, key, net.n_points if net.use_camera else None,
                         transform=truth_map if cfg.truth_vertices else None)
    tr_pos, va_pos = split_episodes(len(chosen), cfg.val_fraction)
    in_train = np.zeros(len(frames.measurement), bool)
    for s, e in frames.bounds[tr_pos]:
        in_train[s:e] = True
    info: dict[str, Any] = {"data": str(cfg.data), "key": key, "episodes_used": [int(e) for e in chosen],
                            "episodes_train": [int(chosen[i]) for i in tr_pos],
                            "episodes_val": [int(chosen[i]) for i in va_pos], "skipped": skipped,
                            "frames": int(len(frames.measurement))}
    basis = None
    k = 0
    if cfg.policy == "kinesoft":
        v = frames.measurement
        basis = ShapeBasis.fit(v[in_train].reshape(-1, *v.shape[2:]), net.n_components, net.basis_tolerance,
                               net.max_components)
        k = basis.n_components
        held = va_pos if len(va_pos) else tr_pos
        rows = np.concatenate([np.arange(s, e) for s, e in frames.bounds[held]])
        sub_bounds = np.cumsum([0] + [e - s for s, e in frames.bounds[held]])
        info["basis"] = {"components": k, "held_out": bool(len(va_pos)),
                         **basis_errors(basis, v[rows].astype(np.float64),
                                        np.stack([sub_bounds[:-1], sub_bounds[1:]], 1), net.horizon)}
    spec = build_spec(cfg.policy, frames, store, k, {"data": str(cfg.data), "key": key})
    policy = DiffusionPolicy(net, spec)
    if basis is not None:
        policy.basis.load_state_dict(basis.state_dict())
    code = policy.target_code(frames.measurement)  # [T, F * (K or S)]
    same = cfg.policy == "strain" or net.shape_input == "pca"  # the state is the action code: encode once
    state = (code if same else policy.state_of(frames.measurement)).astype(np.float32)  # [T, Ds]
    wrist = wrist_feature_rows(frames.wrist)
    obs, act_rows = window_indices(frames.bounds, net.obs_horizon, net.horizon)
    now, fut = act_rows[:, 0], act_rows[:, 1:]
    target = code[fut] - code[now][:, None] if net.relative else code[fut]
    actions = np.concatenate([target, relative_motion(frames.wrist[now][:, None], frames.wrist[fut])], axis=-1)
    sample_train = in_train[now]
    policy.state_norm.fit(state[in_train])
    if cfg.policy == "kinesoft" and net.shape_input == "pca" and net.shape_state_scale == "finger":
        policy.state_norm.share_scale(spec.n_fingers)
    policy.wrist_norm.fit(wrist[in_train])
    policy.action_norm.fit(actions[sample_train])
    batch = policy.normalise_batch(state, wrist, frames.points, actions)
    prep = Prepared(state=batch["state"], wrist=batch["wrist"], points=batch.get("points"), obs=obs,
                    act=batch["actions"], train=np.flatnonzero(sample_train), val=np.flatnonzero(~sample_train),
                    actions_raw=actions)
    info["samples_train"], info["samples_val"] = int(len(prep.train)), int(len(prep.val))
    return policy, prep, info


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up over `warmup` steps, then cosine decay to 0 at `total`."""
    if step < warmup:
        return (step + 1) / warmup
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total - warmup))))


@torch.no_grad()
def mean_loss(policy: DiffusionPolicy, prep: Prepared, idx: np.ndarray, seed: int, batch: int = 256) -> float:
    """Diffusion loss over samples idx with a fixed noise stream (comparable between epochs)."""
    g = torch.Generator().manual_seed(seed)
    losses = [float(policy.loss(prep.batch(idx[i:i + batch]), g)) * len(idx[i:i + batch])
              for i in range(0, len(idx), batch)]
    return sum(losses) / max(1, len(idx))


@torch.no_grad()
def chunk_error(policy: DiffusionPolicy, prep: Prepared, idx: np.ndarray, seed: int) -> dict[str, float]:
    """Open-loop DDIM chunks against the demonstrated ones on samples idx: RMS error in normalised units, and for
    the kinesoft policy the mean vertex error of the shape changes in mm."""
    g = torch.Generator().manual_seed(seed)
    b = prep.batch(idx)
    pred = policy.sample(b, g)
    out = {"normalised_rms": float(torch.sqrt(torch.mean((pred - b["actions"]) ** 2)))}
    a_pred = policy.action_norm.inverse(pred).double().numpy()
    a_true = prep.actions_raw[idx]
    d = policy.spec.state_dim
    if policy.spec.kind == "kinesoft":
        f = policy.spec.n_fingers
        dv = policy.basis.decode_np((a_pred[..., :d] - a_true[..., :d]).reshape(*a_pred.shape[:2], f, -1),
                                    change=True)
        out["vertex_mm"] = 1e3 * float(np.linalg.norm(dv, axis=-1).mean())
    else:
        out["strain_rms"] = float(np.sqrt(np.mean((a_pred[..., :d] - a_true[..., :d]) ** 2)))
    out["wrist_translation_mm"] = 1e3 * float(np.linalg.norm(a_pred[..., d:d + 3] - a_true[..., d:d + 3],
                                                               axis=-1).mean())
    return out


@torch.no_grad()
def inference_seconds(policy: DiffusionPolicy, prep: Prepared, repeats: int = 5) -> dict[str, float]:
    """Wall time of one chunk (encoders + DDIM steps) on ONE torch thread, batch 1: median and max over `repeats`
    after a warm-up call, s."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        b = prep.batch(prep.train[:1])
        g = torch.Generator().manual_seed(0)
        policy.sample(b, g)
        times = []
        for _ in range(repeats):
            a = time.perf_counter()
            policy.sample(b, g)
            times.append(time.perf_counter() - a)
    finally:
        torch.set_num_threads(threads)
    return {"median_s": float(np.median(times)), "max_s": float(np.max(times)), "repeats": repeats}


def plot_losses(history: dict[str, list], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    ax.semilogy(history["epoch"], history["train"], label="train (EMA of batches)")
    if history["val_epoch"]:
        ax.semilogy(history["val_epoch"], history["val"], "o-", label="held-out episodes (EMA weights)")
    ax.set_xlabel("epoch")
    ax.set_ylabel("diffusion loss (noise MSE)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def run_train_policy(cfg: TrainPolicyConfig, truth_map: Callable[[np.ndarray], np.ndarray] | None = None
                     ) -> TrainPolicyResult:
    """Train, save the checkpoint to cfg.out (also when interrupted), and return it with a summary. truth_map: see
    `prepare` (the true-vertex ablation on a store whose world and estimator meshes differ)."""
    if cfg.epochs < 1 or cfg.batch_size < 1 or not cfg.lr > 0:
        raise ValueError(f"need epochs >= 1, batch_size >= 1, lr > 0; got {cfg.epochs}, {cfg.batch_size}, {cfg.lr}")
    from threadpoolctl import threadpool_limits

    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, cfg.threads))
    try:
        # numpy's BLAS too: its default thread count on the loaded shared machine made the shape-basis fit 120 s
        # instead of 10.
        with threadpool_limits(max(1, cfg.threads)):
            return _train(cfg, truth_map)
    finally:
        torch.set_num_threads(threads)


def _train(cfg: TrainPolicyConfig, truth_map: Callable[[np.ndarray], np.ndarray] | None) -> TrainPolicyResult:
    t_start = time.perf_counter()
    torch.manual_seed(cfg.seed)
    policy, prep, info = prepare(cfg, truth_map)
    if len(prep.train) == 0:
        raise DemoDataError("no training samples")
    t_prep = time.perf_counter() - t_start
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = math.ceil(len(prep.train) / cfg.batch_size)
    total = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg.warmup_steps, total))
    ema = EMA(policy)
    history: dict[str, list] = {"epoch": [], "train": [], "val_epoch": [], "val": [], "epoch_s": []}
    interrupted, stopped_early, step, smooth = False, False, 0, None
    bar = tqdm(range(cfg.epochs), desc=f"train-policy {cfg.policy}", unit="epoch", disable=not cfg.progress)
    t_train = time.perf_counter()
    try:
        for epoch in bar:
            t_ep = time.perf_counter()
            policy.train()
            order = rng.permutation(prep.train)
            for i in range(0, len(order), cfg.batch_size):
                loss = policy.loss(prep.batch(order[i:i + cfg.batch_size]), gen)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                ema.update(policy)
                step += 1
                val = float(loss.detach())
                smooth = val if smooth is None else 0.95 * smooth + 0.05 * val
            history["epoch"].append(epoch + 1)
            history["train"].append(smooth)
            history["epoch_s"].append(time.perf_counter() - t_ep)
            if len(prep.val) and ((epoch + 1) % cfg.val_every == 0 or epoch + 1 == cfg.epochs):
                history["val_epoch"].append(epoch + 1)
                history["val"].append(mean_loss(ema.model, prep, prep.val, cfg.seed + 7))
            bar.set_postfix(loss=f"{smooth:.4f}", **({"val": f"{history['val'][-1]:.4f}"} if history["val"] else {}))
            if cfg.max_minutes is not None and time.perf_counter() - t_train > 60.0 * cfg.max_minutes:
                stopped_early = True
                break
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    train_s = time.perf_counter() - t_train
    final = ema.model
    final.training_summary = {}
    summary: dict[str, Any] = {
        **info, "policy": cfg.policy, "epochs_run": len(history["epoch"]), "epochs": cfg.epochs, "steps": step,
        "batch_size": cfg.batch_size, "lr": cfg.lr, "seed": cfg.seed, "threads": cfg.threads,
        "interrupted": interrupted, "stopped_early": stopped_early, "prepare_s": t_prep, "train_s": train_s,
        "epoch_s_median": float(np.median(history["epoch_s"])) if history["epoch_s"] else None,
        "final_train_loss": history["train"][-1] if history["train"] else None,
        "final_val_loss": history["val"][-1] if history["val"] else None, "history": history,
        "parameters": int(sum(p.numel() for p in final.parameters())),
        "train_config": {k: v for k, v in asdict(replace(cfg, net=PolicyConfig())).items() if k != "net"},
    }
    if not interrupted and len(prep.val):
        pick = prep.val[:: max(1, len(prep.val) // 64)][:64]
        summary["val_chunk_error"] = chunk_error(final, prep, pick, cfg.seed + 11)
    if not interrupted:
        summary["inference_1thread"] = inference_seconds(final, prep)
    out = final.save(cfg.out, summary)
    if history["epoch"]:
        plot_losses(history, Path(cfg.out) / "loss.png", f"{cfg.policy} policy: {Path(cfg.data).name}")
    if interrupted:
        raise KeyboardInterrupt(f"training interrupted; checkpoint of epoch {len(history['epoch'])} saved in {out}")
    return TrainPolicyResult(out=Path(out), policy=final, summary=summary)
