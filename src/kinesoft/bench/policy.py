"""`kinesoft bench policy`: policy inference time per action chunk on one CPU core (issue 12's <= 30 ms).

One chunk is what `PolicyRunner` pays every `action_steps` frames: `DiffusionPolicy.predict_chunk` on the last
`obs_horizon` observations (state encoding, the point encoder over the prepared wrist cloud, `inference_steps`
DDIM denoising passes of the U-Net, un-normalising and decoding the targets). The observations are synthetic
but of the checkpoint's exact shapes (the basis mean shape, or zero strain, plus noise; a wrist pose; a cloud
of points in the crop box), which is all the cost depends on. The process is pinned to one core and torch to
one thread; after `warmup` untimed calls, `repeats` calls are timed and their median, 90th percentile and
maximum reported, with the thread's CPU time per chunk (on a core shared with another process the wall time
includes its time slices; the CPU time does not). Also timed, to show where the time goes, the parts as `sample`
runs them (traced and frozen: `DiffusionPolicy.trace_inference`): the observation encoding with every step's FiLM
parameters (`step_films`, once per chunk), one U-Net denoising pass (`ConditionalUnet1D.denoise`, inference_steps
per chunk) and one diffusers DDIMScheduler.step (as many).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from kinesoft.policy.synthetic import synthetic_observation


@dataclass
class BenchPolicyConfig:
    """Time the policy's inference (encoders + DDIM steps for one chunk) on one core, printing one JSON object."""

    ckpt: str = "pretrained"
    """Policy checkpoint directory, or "pretrained" (the shipped berry_pick policy)."""
    task: str = "berry_pick"
    """Shipped policy to time when ckpt is "pretrained"."""
    repeats: int = 50
    """Timed chunks."""
    warmup: int = 3
    """Untimed chunks first (allocations, lazy initialisation)."""
    one_core: bool = True
    """Pin the process to one core and torch to one thread (the issue's 'on one CPU core')."""
    target_ms: float = 30.0
    """Issue 12's budget for one chunk [ms]."""
    seed: int = 0


def run_bench_policy(cfg: BenchPolicyConfig) -> dict[str, Any]:
    """Time cfg's policy; returns the JSON-ready dict (median/p90/max ms per chunk, one U-Net pass, target)."""
    import torch

    from kinesoft.bench.common import provenance
    from kinesoft.policy import Policy
    from kinesoft.policy.checkpoint import pretrained_policy_dir

    if cfg.repeats < 1 or cfg.warmup < 0:
        raise ValueError(f"need repeats >= 1 and warmup >= 0, got {cfg.repeats} and {cfg.warmup}")
    t_start = time.perf_counter()
    pinned = None
    if cfg.one_core and hasattr(os, "sched_setaffinity"):
        pinned = max(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {pinned})
    threads = torch.get_num_threads()
    if cfg.one_core:
        torch.set_num_threads(1)
    try:
        path = pretrained_policy_dir(cfg.task) if cfg.ckpt == "pretrained" else cfg.ckpt
        policy = Policy.load(path).eval()
        rng = np.random.default_rng(cfg.seed)
        m, poses, points = synthetic_observation(policy, rng)
        gen = torch.Generator().manual_seed(cfg.seed)
        with torch.no_grad():
            for _ in range(cfg.warmup):
                policy.predict_chunk(m, poses, points, generator=gen)
            chunk, chunk_cpu = _seconds(lambda: policy.predict_chunk(m, poses, points, generator=gen), cfg.repeats)
            parts = {k: 1e3 * float(np.median(v)) for k, v in _part_seconds(policy, m, poses, points,
                                                                             cfg.repeats).items()}
    finally:
        torch.set_num_threads(threads)
    ms = 1e3 * np.asarray(chunk)
    c = policy.config
    return {
        "bench": "policy",
        "ckpt": str(path),
        "kind": policy.spec.kind,
        "down_dims": list(c.down_dims),
        "inference_steps": int(c.inference_steps),
        "n_points": int(c.n_points) if c.use_camera else 0,
        "repeats": cfg.repeats,
        "chunk_ms_median": float(np.median(ms)),
        "chunk_ms_p90": float(np.percentile(ms, 90)),
        "chunk_ms_max": float(ms.max()),
        "chunk_cpu_ms_median": float(1e3 * np.median(chunk_cpu)),
        "films_ms_median": parts["films"],
        "unet_pass_ms_median": parts["unet_pass"],
        "ddim_step_ms_median": parts["ddim_step"],
        "traced": bool(policy.trace_inference),
        "core": pinned,
        "torch_threads": 1 if cfg.one_core else threads,
        "load_average": list(os.getloadavg()),
        "targets": {"chunk_ms_median_le": cfg.target_ms, "met": bool(np.median(ms) <= cfg.target_ms)},
        "provenance": provenance(t_start),
    }


def _seconds(call: Any, repeats: int) -> tuple[np.ndarray, np.ndarray]:
    """(wall time [s], the thread's CPU time [s]) of each of `repeats` calls of call()."""
    times, cpu_times = np.empty(repeats), np.empty(repeats)
    for i in range(repeats):
        c = time.thread_time()
        a = time.perf_counter()
        call()
        times[i] = time.perf_counter() - a
        cpu_times[i] = time.thread_time() - c
    return times, cpu_times


def _part_seconds(policy: Any, m: np.ndarray, poses: np.ndarray, points: np.ndarray | None,
                  repeats: int) -> dict[str, np.ndarray]:
    """s of each of `repeats` calls of the parts of a chunk at batch 1, as sample() runs them: "films" (encoders
    and every step's FiLM parameters), "unet_pass" (one denoising pass), "ddim_step" (one scheduler step)."""
    import torch

    batch = policy.normalise_batch(policy.state_of(m)[None], np.asarray(poses)[None],
                                   None if points is None else np.asarray(points)[None])
    _, ddim = policy.schedulers()
    films, denoise = policy.inference_modules(batch)  # what sample() runs (the frozen traces by default)
    film = films(ddim.timesteps, batch)
    x = torch.zeros(1, policy.config.horizon, policy.action_dim)
    k = int(ddim.timesteps[len(ddim.timesteps) // 2])
    return {"films": _seconds(lambda: films(ddim.timesteps, batch), repeats)[0],
            "unet_pass": _seconds(lambda: denoise(x, film[0]), repeats)[0],
            "ddim_step": _seconds(lambda: ddim.step(x, k, x, return_dict=False), repeats)[0]}
