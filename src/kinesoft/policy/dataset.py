"""Training samples from a demonstration store (format "kinesoft-demos" v1, the Diffusion Policy replay-buffer
layout: data/<key> [T_total, ...] concatenated over episodes, meta/episode_ends [E]).

A sample is one frame t of one episode: its observation is frames t-To+1..t, its action chunk the targets of frames
t+1..t+H; indices outside the episode are clamped to its first / last frame (Diffusion Policy pads the same way,
so the end of a demonstration teaches "stay").

The store is read episode by episode through `kinesoft.data.demos` (which validates it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kinesoft.data.demos import DemoDataset, open_demos
from kinesoft.data.store import DatasetError
from kinesoft.policy.geometry import check_poses, farthest_point_sample, farthest_point_sample_batch, wrist_features


def open_demo_store(path: str | Path) -> DemoDataset:
    """The validated store (kinesoft.data.demos.open_demos; DatasetError naming the problem)."""
    return open_demos(path)


def fps_frames(points: np.ndarray, k: int) -> np.ndarray:
    """Farthest-point sample every frame of points [T, M, 3] m down (or up, by repetition) to [T, k, 3] float32.
    A store already at k points is taken as it is (the recorder sampled it the same way)."""
    p = np.asarray(points, dtype=np.float32)
    if p.shape[1] == k:
        return p
    if np.isfinite(p).all():
        idx = farthest_point_sample_batch(p, k)
        return np.take_along_axis(p, idx[..., None], axis=1)
    return np.stack([frame[farthest_point_sample(frame[np.isfinite(frame).all(axis=1)], k)] for frame in p])


@dataclass
class DemoFrames:
    """Frames of the selected episodes, concatenated: measurement [T, F, N, 3] m or [T, F, S] (only while
    preparing), wrist poses [T, 4, 4], points [T, P, 3] m or None; `episodes` [E] store indices and `bounds`
    [E, 2] start/end rows into these arrays."""

    measurement: np.ndarray
    wrist: np.ndarray
    points: np.ndarray | None
    episodes: np.ndarray
    bounds: np.ndarray
    attrs: dict[str, Any] = field(default_factory=dict)


class DemoDataError(DatasetError):
    """A demonstration store lacks what the policy needs (keys, episodes, finite estimates)."""


def measurement_key(kind: str, truth: bool = False) -> str:
    """The frame key a policy kind observes (truth=True: the simulator's true vertices, an ablation)."""
    if kind == "kinesoft":
        return "truth/vertices" if truth else "vertices"
    return "strain"


def select_episodes(store: DemoDataset, episodes: list[int] | None = None) -> tuple[list[int], dict[str, Any]]:
    """Complete, successful episodes (or the given ones); and a note of what was left out."""
    n = store.n_episodes
    if n == 0:
        raise DemoDataError(f"{store.path}: the demonstration store holds no episodes")
    complete = np.asarray(store.episode_complete, bool)
    success = np.asarray(store.episode_success, bool)
    if episodes is None:
        chosen = [e for e in range(n) if complete[e] and success[e]]
    else:
        bad = [e for e in episodes if not 0 <= e < n]
        if bad:
            raise DemoDataError(f"episodes {bad} do not exist (the store has {n})")
        chosen = list(episodes)
    if not chosen:
        raise DemoDataError(f"no complete, successful episode among {n} (complete: {int(complete.sum())}, "
                            f"successful: {int(success.sum())})")
    skipped = {"incomplete": [e for e in range(n) if not complete[e]],
               "failed": [e for e in range(n) if complete[e] and not success[e]]}
    return chosen, skipped


def load_frames(store: DemoDataset, episodes: list[int], key: str, n_points: int | None,
                transform: Callable[[np.ndarray], np.ndarray] | None = None) -> DemoFrames:
    """Read the measurement `key`, wrist poses and (n_points not None) clouds of `episodes`. transform: applied to
    each frame's measurement (e.g. [F, N_w, 3] true vertices on the world mesh -> [F, N, 3] on the estimator's)."""
    keys = [key, "wrist_pose"] + (["points"] if n_points else [])
    missing = [k for k in keys if k not in store.keys]
    if missing:
        raise DemoDataError(f"{store.path}: the demonstration store has no {missing}, which this policy needs "
                            f"(it holds {list(store.keys)})")
    meas, wrist, pts, bounds, start = [], [], [], [], 0
    for e in episodes:
        ep = store.episode(e, keys)
        m = np.asarray(ep[key], dtype=np.float32)
        if len(m) < 1:
            raise DemoDataError(f"{store.path}: episode {e} has no frames")
        if transform is not None:
            m = np.stack([np.asarray(transform(x), dtype=np.float32) for x in m])
        meas.append(m)
        wrist.append(check_poses(ep["wrist_pose"], f"episode {e} wrist_pose"))
        if n_points:
            pts.append(fps_frames(ep["points"], n_points))
        bounds.append((start, start + len(m)))
        start += len(m)
    meas_all = np.concatenate(meas)
    if not np.isfinite(meas_all).all():
        rows = np.unique(np.argwhere(~np.isfinite(meas_all.reshape(len(meas_all), -1)))[:, 0])
        raise DemoDataError(f"{key} has non-finite values in {len(rows)} frame(s) (first row {int(rows[0])}); "
                            "a demonstration must be estimated at every frame")
    return DemoFrames(measurement=meas_all, wrist=np.concatenate(wrist),
                      points=np.concatenate(pts) if n_points else None, episodes=np.asarray(episodes),
                      bounds=np.asarray(bounds, dtype=np.int64), attrs=dict(store.attrs))


def window_indices(bounds: np.ndarray, obs_horizon: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """For every frame of every episode (bounds [E, 2]): observation rows [M, To] (t-To+1..t) and action rows
    [M, 1 + H] (t, then t+1..t+H), clamped to the episode."""
    obs, act = [], []
    for s, e in bounds:
        t = np.arange(s, e)
        obs.append(np.clip(t[:, None] + np.arange(-obs_horizon + 1, 1)[None], s, e - 1))
        act.append(np.clip(t[:, None] + np.arange(0, horizon + 1)[None], s, e - 1))
    return np.concatenate(obs), np.concatenate(act)


def wrist_feature_rows(wrist: np.ndarray) -> np.ndarray:
    """Wrist poses [T, 4, 4] -> [T, 9] features."""
    return wrist_features(wrist).astype(np.float32)
