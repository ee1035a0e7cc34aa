"""Figures: deformed fingers in the hand frame, coloured by sensor strain (matplotlib, Agg backend).

Only geometry in, PNG out; nothing here knows about the simulator. SI units (m) in, mm on the axes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class FingerView:
    """One finger to draw.

    vertices: [N, 3] m deformed, finger frame; surface_faces: [K, 3]; rest_vertices: [N, 3] m;
    sensor_paths: per sensor s a [P_s, 3] m deformed polyline (finger frame); sensor_paths_rest: the
    same at rest (used to spread the strain over the surface); sensor_strain: [S] (-);
    rotation: [3, 3], translation: [3] m (finger frame -> hand frame, the finger's mount pose).
    """

    vertices: np.ndarray
    surface_faces: np.ndarray
    rest_vertices: np.ndarray
    sensor_paths: Sequence[np.ndarray]
    sensor_paths_rest: Sequence[np.ndarray]
    sensor_strain: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    label: str = ""
    push_point: np.ndarray | None = None
    """[3] m, deformed position of the push centre (finger frame), or None."""
    push_force: np.ndarray | None = None
    """[3] N, the push (finger frame), drawn as an arrow ending at push_point."""


def embed_points(tets: np.ndarray, tet_index: np.ndarray, bary: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Positions [P, 3] m of points embedded in tets (tet_index [P], bary [P, 4]) for vertices [N, 3] m."""
    return np.einsum("pj,pjd->pd", np.asarray(bary, float), np.asarray(vertices)[np.asarray(tets)[tet_index]])


def to_hand_frame(x: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Points [..., 3] m from a finger frame to the hand frame: R x + t."""
    return np.asarray(x) @ np.asarray(rotation, float).T + np.asarray(translation, float)


def surface_strain_field(rest_vertices: np.ndarray, sensor_paths_rest: Sequence[np.ndarray],
                         sensor_strain: np.ndarray, length_scale: float = 0.004) -> np.ndarray:
    """Per-vertex strain [N] spread from the sensors: Gaussian-weighted by rest distance to each sensor.

    Far from every sensor the value fades to the sensors' mean (a display aid, not a physical field).
    """
    x = np.asarray(rest_vertices, float)
    d = np.stack([_polyline_distance(x, np.asarray(p, float)) for p in sensor_paths_rest], axis=1)  # [N, S]
    w = np.exp(-0.5 * (d / length_scale) ** 2)
    eps = np.asarray(sensor_strain, float)
    w_bg = 0.05
    return (w @ eps + w_bg * eps.mean()) / (w.sum(axis=1) + w_bg)


def _polyline_distance(x: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Distance [N] from points x [N, 3] to the polyline p [P, 3]."""
    if len(p) == 1:
        return np.linalg.norm(x - p[0], axis=1)
    a, b = p[:-1], p[1:]
    ab = b - a
    t = np.einsum("nsd,sd->ns", x[:, None, :] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-18)
    t = np.clip(t, 0.0, 1.0)
    q = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(x[:, None, :] - q, axis=2).min(axis=1)


def _lambert(tri: np.ndarray, light: np.ndarray) -> np.ndarray:
    """Brightness factor [K] in [0.55, 1] of triangles tri [K, 3, 3] lit from direction light [3]."""
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-18)
    return 0.55 + 0.45 * np.abs(n @ light)


def plot_hand(fingers: Sequence[FingerView], path: str | Path, title: str = "",
              views: Sequence[tuple[float, float]] = ((22.0, -60.0), (8.0, 30.0)),
              arrow_mm_per_n: float = 30.0) -> Path:
    """Draw the fingers (hand frame) from each (elevation, azimuth) view, coloured by sensor strain.

    The surface is tinted by `surface_strain_field`; each sensor is drawn as a thick line in its strain's
    colour; the rest shape is a faint ghost; a push is a black arrow (arrow_mm_per_n mm per N) ending where
    it presses. Writes a PNG to `path` and returns it.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib import cm, colors
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    if not fingers:
        raise ValueError("plot_hand needs at least one finger")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    vmax = max(1e-3, max(float(np.max(np.abs(f.sensor_strain))) for f in fingers))
    norm = colors.TwoSlopeNorm(vmin=-vmax, vcenter=0.0, vmax=vmax)
    cmap = matplotlib.colormaps["coolwarm"]

    fig = plt.figure(figsize=(5.5 * len(views) + 1.5, 6.0), dpi=110)
    fig.subplots_adjust(left=0.0, right=0.86, bottom=0.02, top=0.92, wspace=0.0)
    pts_all = []
    for f in fingers:
        pts_all.append(to_hand_frame(f.vertices, f.rotation, f.translation))
        pts_all.append(to_hand_frame(f.rest_vertices, f.rotation, f.translation))
    allp = np.concatenate(pts_all) * 1e3
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo).max() * 1.05

    for k, (elev, azim) in enumerate(views):
        ax = fig.add_subplot(1, len(views), k + 1, projection="3d")
        el, az = np.radians(elev + 30.0), np.radians(azim - 30.0)  # light from above-left of the viewer
        light = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        for f in fingers:
            faces = np.asarray(f.surface_faces)
            ghost = to_hand_frame(f.rest_vertices, f.rotation, f.translation)[faces] * 1e3
            ax.add_collection3d(Poly3DCollection(ghost, facecolors=(0.6, 0.6, 0.6, 0.06), edgecolors="none"))
            field = surface_strain_field(f.rest_vertices, f.sensor_paths_rest, f.sensor_strain)
            tri = to_hand_frame(f.vertices, f.rotation, f.translation)[faces] * 1e3
            fc = cmap(norm(field[faces].mean(axis=1)))
            fc[:, :3] *= _lambert(tri, light)[:, None]
            fc[:, 3] = 0.6
            ax.add_collection3d(Poly3DCollection(tri, facecolors=fc, edgecolors="none"))
            segs, seg_c = [], []
            for p, e in zip(f.sensor_paths, f.sensor_strain, strict=True):
                q = to_hand_frame(np.asarray(p), f.rotation, f.translation) * 1e3
                segs += [q[i:i + 2] for i in range(len(q) - 1)]
                seg_c += [cmap(norm(float(e)))] * (len(q) - 1)
            if segs:
                ax.add_collection3d(Line3DCollection(segs, colors=seg_c, linewidths=3.0))
            if f.push_point is not None and f.push_force is not None and np.linalg.norm(f.push_force) > 0:
                tip = to_hand_frame(np.asarray(f.push_point), f.rotation, f.translation) * 1e3
                vec = np.asarray(f.rotation, float) @ np.asarray(f.push_force, float) * arrow_mm_per_n
                ax.quiver(*(tip - vec), *vec, color="k", linewidth=1.5, arrow_length_ratio=0.25)
            if f.label:
                tip = to_hand_frame(f.vertices, f.rotation, f.translation)[np.argmax(f.vertices[:, 1])] * 1e3
                ax.text(*tip, f" {f.label}", fontsize=8)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=elev, azim=azim)
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        ax.set_zlabel("z [mm]")
    sm = cm.ScalarMappable(norm=norm, cmap=cmap)
    cax = fig.add_axes((0.89, 0.2, 0.015, 0.6))
    fig.colorbar(sm, cax=cax, label="sensor strain L/L0 - 1 [-]")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.savefig(path)
    plt.close(fig)
    return path
