"""Synthetic demonstration stores for tests and training-time measurements (no simulator, no world).

Each episode is a smooth, seeded "gesture": every finger bends in two modes with amplitudes a(t) (sinusoids of
random phase and period) plus a quadratic third mode, so its vertices span a few principal components like a real
finger's; strains are a fixed linear map of the amplitudes; the wrist translates and turns slowly; the camera sees
a ball-shaped object that moves with the episode's phase. The store goes through kinesoft.data.demos.DemoWriter,
in the agreed layout, so what a policy trains on here is exactly what it reads from a recording.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.data.demos import DemoSpec, DemoWriter

KEYS = ("timestamp", "strain", "vertices", "wrist_pose", "points", "truth/vertices")


def finger_rest(n_vertices: int) -> np.ndarray:
    """A column of vertices [N, 3] m along +y (the finger frame's length axis), 0.1 m long, 8 mm thick."""
    t = np.linspace(0.0, 1.0, n_vertices)
    ang = 2.399963 * np.arange(n_vertices)  # golden-angle spiral around the axis: a 3-D point set
    r = 0.004 * (1.0 - 0.3 * t)
    return np.stack([r * np.cos(ang), 0.1 * t, r * np.sin(ang)], axis=1)


def finger_modes(rest: np.ndarray) -> np.ndarray:
    """Three displacement fields [3, N, 3] m per unit amplitude: bend in x, bend in z, shortening (quadratic)."""
    s = rest[:, 1] / 0.1
    bend = 0.02 * s**2
    modes = np.zeros((3, len(rest), 3))
    modes[0, :, 0] = bend
    modes[1, :, 2] = bend
    modes[2, :, 1] = -0.004 * s**3
    return modes


def write_synthetic_demos(path: str | Path, *, episodes: int = 4, frames: int = 30, n_vertices: int = 40,
                          n_fingers: int = 3, n_sensors: int = 4, points_per_frame: int = 64, seed: int = 0,
                          design_hash: str = "synthetic", overwrite: bool = True, rest: np.ndarray | None = None,
                          truth_every: int = 1) -> Path:
    """Write a demonstration store of `episodes` x `frames` (10 Hz) synthetic episodes; returns its path.
    rest: the finger's rest vertices [N, 3] m (e.g. an estimator's mesh; default `finger_rest(n_vertices)`).
    truth_every: truth/vertices keep every k-th vertex (a coarser "world" mesh, as a recording's; 1: the same mesh)."""
    if truth_every < 1:
        raise ValueError(f"truth_every must be >= 1, got {truth_every}")
    rng = np.random.default_rng(seed)
    rest = finger_rest(n_vertices) if rest is None else np.asarray(rest, dtype=np.float64)
    n_vertices = len(rest)
    modes = finger_modes(rest)
    strain_map = rng.normal(0.0, 0.03, (3, n_sensors))
    n_truth = len(rest[::truth_every]) if truth_every > 1 else None
    spec = DemoSpec(n_vertices=n_vertices, n_fingers=n_fingers, n_sensors=n_sensors, points_per_frame=points_per_frame,
                    design_hash=design_hash, keys=KEYS, task={"name": "synthetic", "seed": seed},
                    created_by="kinesoft.policy.synthetic", n_truth_vertices=n_truth)
    t = np.arange(frames) / spec.frame_rate_hz
    with DemoWriter(path, spec=spec, overwrite=overwrite) as w:
        for e in range(episodes):
            phase = rng.uniform(0, 2 * np.pi, (n_fingers, 2))
            period = rng.uniform(2.5, 4.0, (n_fingers, 2))
            a = 0.8 * np.sin(2 * np.pi * t[:, None, None] / period[None] + phase[None])  # [T, F, 2]
            amp = np.concatenate([a, (a**2).sum(axis=-1, keepdims=True)], axis=-1)  # [T, F, 3]
            v = rest[None, None] + np.einsum("tfm,mnc->tfnc", amp, modes)
            strain = np.einsum("tfm,ms->tfs", amp, strain_map)
            pose = np.tile(np.eye(4), (frames, 1, 1))
            yaw = 0.3 * t / t[-1] * rng.uniform(-1, 1) if frames > 1 else np.zeros(frames)
            pose[:, 0, 0], pose[:, 0, 1], pose[:, 1, 0], pose[:, 1, 1] = (np.cos(yaw), -np.sin(yaw), np.sin(yaw),
                                                                          np.cos(yaw))
            pose[:, :3, 3] = np.array([0.4, 0.0, 0.3]) + np.outer(t, rng.uniform(-0.02, 0.02, 3))
            centre = np.array([0.0, 0.0, 0.12]) + 0.02 * np.stack([np.cos(phase[0, 0] + t), np.sin(phase[0, 0] + t),
                                                                   0 * t], axis=1)
            ball = rng.normal(size=(frames, points_per_frame, 3))
            ball = 0.015 * ball / np.linalg.norm(ball, axis=-1, keepdims=True)
            w.write_episode({"timestamp": t, "strain": strain, "vertices": v, "truth/vertices": v[:, :, ::truth_every],
                             "wrist_pose": pose, "points": centre[:, None] + ball}, seed=seed * 1000 + e, success=True)
    return Path(path)


def synthetic_observation(policy: Any, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(measurements [To, F, N, 3] m or [To, F, S], wrist poses [To, 4, 4], prepared points [To, P, 3] m or None)
    of the policy's shapes: its basis mean shape (kinesoft) or zero strain (strain) plus small noise."""
    spec, cfg = policy.spec, policy.config
    to = cfg.obs_horizon
    if spec.kind == "kinesoft":
        mean = policy.basis.mean.double().numpy().reshape(-1, 3)  # one basis for every finger: [N, 3] m
        m = mean[None, None] + 1e-4 * rng.standard_normal((to, spec.n_fingers, *mean.shape))
    else:
        m = 1e-3 * rng.standard_normal((to, spec.n_fingers, spec.n_sensors))
    poses = np.repeat(np.eye(4)[None], to, axis=0)
    poses[:, :3, 3] = (0.0, 0.0, 0.15)
    points = None
    if cfg.use_camera:
        lo, hi = np.asarray(cfg.workspace_low), np.asarray(cfg.workspace_high)
        points = lo + (hi - lo) * rng.random((to, cfg.n_points, 3))
    return m, poses, points
