"""`kinesoft show-demo`: draw one recorded demonstration from its store (a filmstrip PNG, an MP4 where ffmpeg exists).

    kinesoft show-demo --data data/lid_flick.zarr --episode 0 --out demo.png [--mp4]

The scene is rebuilt from the store alone: the task's bodies from its name and the episode's seed
(`make_task(attrs["task"]["name"], meta/episode_seed[e])`: their meshes), placed at the recorded truth/object_pose
of each frame; the fingers are the recorded truth/vertices (the world's finger mesh, rebuilt at the recording's
element size) placed by the wrist pose and the store's nominal mounts; the wrist camera's points (hand frame) go
to the world by the wrist pose. Side view (world x-z) as the rollout's filmstrips: fingers blue, objects orange,
table grey, camera points black. The title names the task, seed and the detector's verdict (from the attempts
log beside the store when there is one).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class ShowDemoConfig:
    """Draw one recorded demonstration (fingers, objects, camera points, success) as a filmstrip PNG / MP4."""

    data: Path = Path("data/lid_flick.zarr")
    """The demonstration store (kinesoft record-demos)."""
    episode: int = 0
    """Episode index in the store (negative counts from the end)."""
    out: Path = Path("demo.png")
    """The PNG to write (the MP4 goes beside it, same name)."""
    panels: int = 6
    """Instants in the filmstrip, evenly spaced over the episode."""
    mp4: bool = False
    """Also write an MP4 of every frame (needs ffmpeg on PATH)."""
    points: bool = True
    """Draw the wrist camera's points."""

    def __post_init__(self) -> None:
        if self.panels < 1:
            raise ValueError(f"panels must be >= 1, got {self.panels}")


@dataclass
class DemoScene:
    """One episode's scene over its frames: verts [T, V, 3] m world, faces [K, 3], owner [K] into names,
    points [T, P, 3] m world or None, times [T] s from the episode start, title."""

    verts: np.ndarray
    faces: np.ndarray
    owner: np.ndarray
    names: list[str]
    points: np.ndarray | None
    times: np.ndarray
    title: str


def episode_verdict(path: Path, seed: int, success: bool) -> str:
    """The detector's words for an episode: from the attempts log beside the store, else success / fail."""
    from kinesoft.tasks.record import attempts_path

    log = attempts_path(path)
    if log.is_file():
        for line in log.read_text().splitlines()[1:]:
            try:
                row = json.loads(line)
            except ValueError:
                continue
            if int(row.get("seed", -10**9)) == seed and bool(row.get("success")) == success:
                return f"{'success' if success else 'fail'}: {row.get('reason', '')}"
    return "success" if success else "fail"


def load_scene(path: Path, episode: int, *, with_points: bool = True) -> DemoScene:
    """The scene of one stored episode (see the module doc). DatasetError for an unreadable store; ValueError
    when it lacks the truth needed to draw it."""
    from kinesoft.data.demos import open_demos
    from kinesoft.hand import mesh_finger
    from kinesoft.tasks import make_task
    from kinesoft.tasks.base import task_hand

    ds = open_demos(path)
    need = [k for k in ("truth/vertices", "truth/object_pose", "wrist_pose") if k not in ds.keys]
    if need:
        raise ValueError(f"{path}: cannot draw an episode without {need} (a recording of a real hand has no "
                         "truth/ arrays; this draws simulated demonstrations)")
    ds.episode_slice(episode)  # IndexError naming the range
    index = episode % ds.n_episodes
    task_attr = ds.attrs.get("task") or {}
    name = task_attr.get("name")
    seed = int(ds.episode_seed[index])
    element = (task_attr.get("record") or {}).get("element_size", 8e-3)
    keys = ["timestamp", "truth/vertices", "truth/object_pose", "wrist_pose"]
    if with_points and "points" in ds.keys:
        keys.append("points")
    ep = ds.episode(index, keys)
    task = make_task(name, seed)  # ValueError for a task this kinesoft does not know
    bodies = task.bodies()
    poses = np.asarray(ep["truth/object_pose"], np.float64)  # [T, B, 4, 4]
    if poses.shape[1] != len(bodies):
        raise ValueError(f"{path}: episode {index} holds {poses.shape[1]} body poses but task {name!r} seed {seed} "
                         f"builds {len(bodies)} bodies")
    mesh = mesh_finger(task_hand().fingers[0], element_size=element)
    fv = np.asarray(ep["truth/vertices"], np.float64)  # [T, F, N_t, 3] finger frames
    if fv.shape[2] != len(mesh.vertices):
        raise ValueError(f"{path}: truth/vertices has {fv.shape[2]} vertices per finger, the MOE finger at "
                         f"element_size={element} has {len(mesh.vertices)}")
    wrist = np.asarray(ep["wrist_pose"], np.float64)
    mounts = np.asarray(ds.spec.mounts, np.float64)
    t_count, f_count = fv.shape[:2]
    parts, faces, owner, names, offset = [], [], [], [], 0
    sf = np.asarray(mesh.surface_faces, np.int64)
    for f in range(f_count):
        m = wrist @ mounts[f]  # [T, 4, 4] finger -> world
        parts.append(np.einsum("tij,tnj->tni", m[:, :3, :3], fv[:, f]) + m[:, None, :3, 3])
        faces.append(sf + offset)
        owner.append(np.full(len(sf), len(names)))
        names.append(f"finger{f}")
        offset += fv.shape[2]
    for b, body in enumerate(bodies):
        loc = np.asarray(body.local_vertices, np.float64)
        parts.append(np.einsum("tij,nj->tni", poses[:, b, :3, :3], loc) + poses[:, b, None, :3, 3])
        faces.append(np.asarray(body.faces, np.int64) + offset)
        owner.append(np.full(len(body.faces), len(names)))
        names.append(body.name)
        offset += len(loc)
    # the table's top face seen edge on: a 0.2 m x 3 mm band just under z = 0, behind the scene
    c = np.vstack([p[0] for p in parts[f_count:]]).mean(axis=0) if bodies else np.zeros(3)
    sq = np.array([[-0.1, 0.1, 0.0], [0.1, 0.1, 0.0], [0.1, 0.1, -0.003], [-0.1, 0.1, -0.003]]) + [c[0], c[1], 0.0]
    parts.append(np.broadcast_to(sq, (t_count, 4, 3)))
    faces.append(np.array([[0, 1, 2], [0, 2, 3]]) + offset)
    owner.append(np.full(2, len(names)))
    names.append("table")
    pts = None
    if "points" in ep:
        p = np.asarray(ep["points"], np.float64)
        pts = np.einsum("tij,tnj->tni", wrist[:, :3, :3], p) + wrist[:, None, :3, 3]
    t = np.asarray(ep["timestamp"], np.float64)
    verdict = episode_verdict(Path(path), seed, bool(ds.episode_success[index]))
    title = f"{name} seed {seed} (episode {index}, {len(t)} frames): {verdict}"
    return DemoScene(verts=np.concatenate(parts, axis=1), faces=np.concatenate(faces), owner=np.concatenate(owner),
                     names=names, points=pts, times=t - t[0], title=title)


def _colours(names: list[str], owner: np.ndarray) -> np.ndarray:
    is_table = np.array([names[o] == "table" for o in owner])
    is_finger = np.array([names[o].startswith("finger") for o in owner])
    return np.where(is_finger[:, None], [[0.3, 0.55, 0.9]], np.where(is_table[:, None], [[0.8, 0.8, 0.8]],
                                                                     [[0.95, 0.55, 0.2]]))


def _draw(ax: Any, scene: DemoScene, j: int, colour: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    """Frame j of the scene on ax: triangles in painter's order along +y (side view x-z), then the points."""
    from matplotlib.collections import PolyCollection

    tri = scene.verts[j][scene.faces]  # [K, 3, 3]
    order = np.argsort(-tri[:, :, 1].mean(axis=1))  # far (large y) first
    ax.add_collection(PolyCollection(tri[order][:, :, [0, 2]], facecolors=colour[order], edgecolors="none"))
    if scene.points is not None:
        p = scene.points[j]
        ax.scatter(p[:, 0], p[:, 2], s=1.5, c="k", linewidths=0, alpha=0.6)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(min(lo[2], -0.004), hi[2])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def _limits(scene: DemoScene) -> tuple[np.ndarray, np.ndarray]:
    keep = np.unique(scene.faces[np.array([scene.names[o] != "table" for o in scene.owner])])
    x = scene.verts[:, keep].reshape(-1, 3)
    return x.min(axis=0) - 0.01, x.max(axis=0) + 0.01


def write_demo_filmstrip(scene: DemoScene, path: Path, panels: int = 6) -> Path:
    """A PNG of `panels` instants evenly spaced over the episode (see the module doc)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(scene.times)
    idx = np.unique(np.linspace(0, n - 1, min(panels, n)).round().astype(int))
    colour = _colours(scene.names, scene.owner)
    lo, hi = _limits(scene)
    fig, axes = plt.subplots(1, len(idx), figsize=(2.4 * len(idx), 3.2), squeeze=False)
    for ax, j in zip(axes[0], idx, strict=True):
        _draw(ax, scene, int(j), colour, lo, hi)
        ax.set_title(f"t = {scene.times[j]:.1f} s", fontsize=8)
    fig.suptitle(scene.title[:120], fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def ffmpeg_available() -> bool:
    """matplotlib can write MP4 (an ffmpeg binary on PATH or in matplotlib's rcParams)."""
    from matplotlib import animation

    return bool(animation.writers.is_available("ffmpeg"))


def write_demo_mp4(scene: DemoScene, path: Path, fps: float) -> Path:
    """An MP4 of every frame at `fps` (RuntimeError naming the fix when ffmpeg is missing)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation

    if not ffmpeg_available():
        raise RuntimeError("--mp4 needs ffmpeg, which is not installed here (apt-get install ffmpeg, or conda "
                           "install ffmpeg); the PNG filmstrip was written")
    colour = _colours(scene.names, scene.owner)
    lo, hi = _limits(scene)
    fig, ax = plt.subplots(figsize=(4.8, 4.0))

    def frame(j: int):
        ax.clear()
        _draw(ax, scene, j, colour, lo, hi)
        ax.set_title(f"{scene.title[:70]}\nt = {scene.times[j]:.1f} s", fontsize=7)
        return []

    anim = animation.FuncAnimation(fig, frame, frames=len(scene.times), blit=False)
    path = Path(path)
    anim.save(str(path), writer=animation.FFMpegWriter(fps=fps))
    plt.close(fig)
    return path


def run_show_demo(cfg: ShowDemoConfig) -> dict[str, Any]:
    """Draw cfg.episode of cfg.data; returns {png, mp4 (path or None), mp4_note, title}."""
    from kinesoft.data.demos import open_demos

    scene = load_scene(cfg.data, cfg.episode, with_points=cfg.points)
    png = write_demo_filmstrip(scene, cfg.out, cfg.panels)
    out: dict[str, Any] = {"png": str(png), "mp4": None, "mp4_note": None, "title": scene.title}
    print(f"show-demo: {png} ({scene.title})", flush=True)
    if cfg.mp4:
        if ffmpeg_available():
            fps = float(open_demos(cfg.data).spec.frame_rate_hz)
            out["mp4"] = str(write_demo_mp4(scene, Path(cfg.out).with_suffix(".mp4"), fps))
            print(f"show-demo: {out['mp4']}", flush=True)
        else:
            out["mp4_note"] = "no MP4: ffmpeg is not installed (apt-get install ffmpeg); the PNG was written"
            print(f"show-demo: {out['mp4_note']}", flush=True)
    return out
