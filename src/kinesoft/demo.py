"""`kinesoft demo`: the virtual MOE hand end to end, small enough to run in about a minute.

Stage 1: mesh the hand's three fingers, simulate short warm-started tendon + push trajectories into a
small dataset (the same generator as `kinesoft simulate`), and draw the deformed fingers in the hand
frame (mount poses) coloured by sensor strain. Later stages (shape estimation, sim-to-real, policy)
extend this function.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class DemoConfig:
    """Run the virtual-hand demo: mesh, simulate a short tendon + push trajectory, write a dataset and a figure."""

    out: Path = Path("runs/demo")
    """Output directory (dataset, figure, summary)."""
    trajectories: int = 3
    """Trajectories to simulate (one is drawn per finger)."""
    steps_per_trajectory: int = 10
    """Samples per trajectory."""
    workers: int = 2
    """Worker processes for the simulation."""
    seed: int = 0
    element_size: float | None = None
    """Finger mesh size [m] (None: default)."""
    progress: bool = True


@dataclass
class DemoResult:
    """Paths the demo wrote and what it measured."""

    out: Path
    dataset: Path
    figure: Path
    summary: Path
    info: dict[str, Any] = field(default_factory=dict)


def _pick_step(push_force: np.ndarray, converged: np.ndarray) -> int:
    """The converged step with the strongest push (or the last converged step)."""
    mag = np.linalg.norm(push_force, axis=1)
    mag = np.where(converged, mag, -1.0)
    if mag.max() > 0:
        return int(np.argmax(mag))
    ok = np.nonzero(converged)[0]
    return int(ok[-1]) if len(ok) else -1


def run_demo(cfg: DemoConfig) -> DemoResult:
    """Run the demo; prints progress and where the files went. Returns DemoResult."""
    from kinesoft.data.generate import SimulateConfig, run_simulate
    from kinesoft.data.store import open_sim_dataset
    from kinesoft.hand import HandDesign, mesh_finger
    from kinesoft.viz import FingerView, embed_points, plot_hand

    if cfg.trajectories < 1 or cfg.steps_per_trajectory < 1:
        raise ValueError("trajectories and steps_per_trajectory must be >= 1")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    hand = HandDesign.moe()
    f0 = hand.fingers[0]
    print(f"kinesoft demo: MOE hand, {len(hand.fingers)} fingers, {f0.n_tendons} tendons + "
          f"{f0.n_sensors} sensors each", flush=True)

    meshes = []
    for k, fd in enumerate(hand.fingers):
        m = mesh_finger(fd, element_size=cfg.element_size)
        meshes.append(m)
        q = m.quality
        print(f"  mesh finger {k}: {len(m.vertices)} vertices, {len(m.tets)} tets, "
              f"{q.get('metric', 'quality')} min {float(q.get('min', float('nan'))):.3f}", flush=True)

    dataset = out / "sim.zarr"
    sc = SimulateConfig(out=dataset, samples=cfg.trajectories * cfg.steps_per_trajectory,
                        steps_per_trajectory=cfg.steps_per_trajectory, workers=cfg.workers, seed=cfg.seed,
                        element_size=cfg.element_size, overwrite=True, progress=cfg.progress,
                        push_probability=1.0, push_force=(0.5, 1.0))
    print(f"  simulating {sc.n_trajectories()} trajectories x {sc.steps_per_trajectory} steps "
          f"(servo waypoints + pushes) with {cfg.workers} worker(s)", flush=True)
    rep = run_simulate(sc)
    if rep.interrupted:
        raise KeyboardInterrupt

    ds = open_sim_dataset(dataset)
    done = np.nonzero(ds.done())[0]
    views, picked = [], []
    for k, (fd, mount) in enumerate(zip(hand.fingers, hand.mounts, strict=True)):
        m = meshes[k]
        if fd.design_hash() != ds.attrs["design_hash"] or len(m.vertices) != ds.n_vertices:
            raise RuntimeError(f"finger {k} differs from the simulated design; the demo expects identical fingers")
        r = int(done[k % len(done)])
        step = _pick_step(np.asarray(ds["push_force"][r]), np.asarray(ds["converged"][r], bool))
        if step < 0:
            x = np.asarray(m.vertices)
            strain = np.zeros(fd.n_sensors)
        else:
            x = np.asarray(ds["vertices"][r, step], float)
            strain = np.asarray(ds["sensor_strain"][r, step], float)
        push_point = push_force = None
        if step >= 0 and np.linalg.norm(ds["push_force"][r, step]) > 0:
            push_force = np.asarray(ds["push_force"][r, step], float)
            c = np.asarray(ds["push_center"][r, step], float)
            near = np.argmin(np.linalg.norm(np.asarray(m.vertices) - c, axis=1))
            push_point = c + (x[near] - np.asarray(m.vertices)[near])  # moves with the nearest vertex
        rest_paths, paths = [], []
        for p in fd.sensors:
            tet, bary = m.locate(np.asarray(p, float))
            rest_paths.append(np.asarray(p, float))
            paths.append(embed_points(m.tets, tet, bary, x))
        views.append(FingerView(vertices=x, surface_faces=np.asarray(m.surface_faces), rest_vertices=m.vertices,
                                sensor_paths=paths, sensor_paths_rest=rest_paths, sensor_strain=strain,
                                rotation=np.asarray(mount.rotation), translation=np.asarray(mount.translation),
                                label=f"finger {k}", push_point=push_point, push_force=push_force))
        picked.append({
            "finger": k, "trajectory": r, "step": step,
            "servo_angles_rad": np.asarray(ds["servo_angles"][r, max(step, 0)]).round(4).tolist(),
            "push_force_N": np.asarray(ds["push_force"][r, max(step, 0)]).round(4).tolist(),
            "sensor_strain": strain.round(5).tolist(),
        })
    figure = plot_hand(views, out / "hand.png",
                       title="MOE hand (simulated): deformed fingers coloured by sensor strain; arrows: pushes")
    info = {
        "fingers": len(hand.fingers),
        "vertices_per_finger": int(ds.n_vertices),
        "tets_per_finger": int(ds["tets"].shape[0]),
        "backend": rep.backend,
        "samples": rep.samples_done,
        "dropped": rep.dropped,
        "samples_per_s": round(rep.samples_per_s, 2),
        "shown": picked,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    summary = out / "summary.json"
    summary.write_text(json.dumps({"dataset": str(dataset), "figure": str(figure), **info}, indent=2) + "\n")
    print("wrote:")
    print(f"  dataset  {dataset}  ({rep.samples_done} samples, {rep.dropped} unconverged)")
    print(f"  figure   {figure}")
    print(f"  summary  {summary}")
    print(f"done in {info['seconds']} s")
    return DemoResult(out=out, dataset=dataset, figure=figure, summary=summary, info=info)
