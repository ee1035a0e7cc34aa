"""`kinesoft demo`: the virtual MOE hand end to end, small enough to run in about a minute.

Stage 1: mesh the hand's three fingers, simulate short warm-started tendon + push trajectories into a
small dataset (the same generator as `kinesoft simulate`), and draw the deformed fingers in the hand
frame (mount poses) coloured by sensor strain.
Stage 2 (shape estimation): drive the virtual hand (simulator plus a hidden sim-to-real gap) through a
few servo poses and a demonstrator's push, read its 12 resistances, turn them into strains and let the
pretrained MOE estimator reconstruct every finger's mesh; compare with the simulator's truth (evaluation
only) and draw estimate against truth. Later stages (calibration, control, policy) extend this function.
Last stage (demonstration): one scripted kinesthetic demonstration of the cheapest task whose demonstrator has
landed, recorded through the device protocols by the `kinesoft record-demos` recorder for a short time limit, and
drawn by `kinesoft show-demo` (skipped with a message when no demonstrator imports).
Policy stage: the shipped KineSoft policy (`kinesoft/assets/policy/<task>/`, trained on 50 recorded demonstrations
by the README's command) rolled out for one trial of its task on a held-out seed: the diffusion policy at 10 Hz
predicts shape changes and wrist motion, the 100 Hz shape controller tracks them with the tendons; a filmstrip
of the trial.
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
    shape_estimation: bool = True
    """Stage 2: estimate the virtual hand's shapes with the pretrained MOE estimator."""
    calibration: bool = True
    """Stage 3: record a kinesthetic session, calibrate kappa and phi by CMA-ES, estimate again."""
    demonstration: bool = True
    """Last stage: one scripted demonstration of the cheapest task with a demonstrator, recorded and drawn."""
    demonstration_time_limit: float = 2.0
    """Time limit of that demonstration [s] (short, so the stage stays well under 90 s; the task's own is longer)."""
    policy: bool = True
    """Policy stage: one rollout of the shipped KineSoft policy on its task."""
    policy_task: str = "lid_flick"
    """Task of the policy stage (a policy must be shipped for it: lid_flick, where the shipped policy opens the lid
    on held-out seeds, or berry_pick, which the tendons cannot reach)."""
    policy_time_limit: float = 3.0
    """Time limit of that trial [s] (the task's own is 8 s; the shipped lid policy opened the lid within 2.3-2.4 s
    on held-out seeds, its demonstrations in 2.5-2.9 s). Short because a trial at the controller's 100 Hz with
    contact costs ~20-35 s of wall time per simulated second on one core of this 2-core machine."""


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
    if cfg.shape_estimation:
        info["shape_estimation"] = _stage_shape_estimation(hand, out, cfg.seed, cfg.calibration, cfg.progress)
    if cfg.demonstration:
        info["demonstration"] = _stage_demonstration(out, cfg.seed, cfg.demonstration_time_limit, cfg.element_size)
    if cfg.policy:
        info["policy"] = _stage_policy(out, cfg.seed, cfg.policy_task, cfg.policy_time_limit)
    info["seconds"] = round(time.perf_counter() - t0, 1)
    summary = out / "summary.json"
    summary.write_text(json.dumps({"dataset": str(dataset), "figure": str(figure), **info}, indent=2) + "\n")
    print("wrote:")
    print(f"  dataset  {dataset}  ({rep.samples_done} samples, {rep.dropped} unconverged)")
    print(f"  figure   {figure}")
    if "shape_estimation" in info:
        print(f"  estimate {info['shape_estimation']['figure']}")
    if (info.get("demonstration") or {}).get("figure"):
        print(f"  demo     {info['demonstration']['figure']}")
    if (info.get("policy") or {}).get("figure"):
        print(f"  policy   {info['policy']['figure']}")
    print(f"  summary  {summary}")
    print(f"done in {info['seconds']} s")
    return DemoResult(out=out, dataset=dataset, figure=figure, summary=summary, info=info)


def _stage_demonstration(out: Path, seed: int, time_limit: float, element_size: float | None) -> dict[str, Any]:
    """Last stage: one scripted kinesthetic demonstration of the cheapest task whose demonstrator has landed,
    recorded through the device protocols (the `kinesoft record-demos` recorder, stored whatever its outcome) for
    its first `time_limit` s (world finger mesh element_size m, None: the recorder's 8 mm), then drawn by
    `kinesoft show-demo`. Skipped with a message when no demonstrator
    imports; a demonstrator that raises is reported, not fatal (the earlier stages' results stand)."""
    from kinesoft.tasks.record import RecordDemosConfig, available_demonstrators, record_single
    from kinesoft.tasks.show import ShowDemoConfig, run_show_demo

    t0 = time.perf_counter()
    tasks = available_demonstrators()
    if not tasks:
        print("  last stage, demonstration: skipped (no task has a scripted demonstrator yet)", flush=True)
        return {"skipped": "no scripted demonstrator imports"}
    cfg = RecordDemosConfig(task=tasks[0], episodes=1, out=out / "demonstration.zarr", jobs=1, seed=seed,
                            time_limit=time_limit, points_per_frame=256, progress=False,
                            element_size=element_size if element_size is not None else 8e-3)
    print(f"  last stage, demonstration: {cfg.task} (seed {seed}), scripted kinesthetic demonstrator, recorded "
          f"through the device protocols for {time_limit:g} s", flush=True)
    try:
        rec = record_single(cfg)
        r = rec.result
        print(f"    {'success' if r.success else 'not done'}: {r.reason} ({r.frames} frames)", flush=True)
        shown = run_show_demo(ShowDemoConfig(data=cfg.out, episode=0, out=out / "demonstration.png", panels=5)) \
            if rec.frames is not None else {"png": None}
    except Exception as e:  # a draft demonstrator's bug must not hide the earlier stages
        print(f"    demonstration failed: {type(e).__name__}: {e}", flush=True)
        return {"task": cfg.task, "error": f"{type(e).__name__}: {e}"}
    return {"task": cfg.task, "seed": seed, "time_limit_s": time_limit, "success": bool(r.success),
            "reason": r.reason, "frames": int(r.frames), "store": str(cfg.out), "figure": shown["png"],
            "seconds": round(time.perf_counter() - t0, 1)}


def _stage_policy(out: Path, seed: int, task: str, time_limit: float) -> dict[str, Any]:
    """Policy stage: one trial of the shipped KineSoft policy on `task` (held-out seed 100000 + seed, `time_limit`
    s), with a filmstrip. Skipped with a message when no policy is shipped for the task."""
    from kinesoft.policy import PolicyCheckpointError, pretrained_policy_dir
    from kinesoft.tasks.rollout import RolloutConfig, run_rollout

    t0 = time.perf_counter()
    try:
        pretrained_policy_dir(task)
    except PolicyCheckpointError as e:
        print(f"  policy stage: skipped ({e})", flush=True)
        return {"skipped": str(e)}
    print(f"  policy stage: the shipped KineSoft policy on {task} (held-out seed {100_000 + seed}, {time_limit:g} s): "
          "diffusion policy at 10 Hz, shape controller at 100 Hz", flush=True)
    rep = run_rollout(RolloutConfig(task=task, ckpt=Path("pretrained"), trials=1, seed=100_000 + seed,
                                    time_limit=time_limit, out=out / "rollout", filmstrip=True, filmstrip_panels=5,
                                    progress=False, fresh=True))
    r = rep.results[0]
    return {"task": task, "seed": r.seed, "success": r.success, "reason": r.reason, "frames": r.frames,
            "sim_time_s": r.sim_time_s, "inference_ms": r.inference_ms, "figure": r.filmstrip,
            "results": str(rep.json_path), "seconds": round(time.perf_counter() - t0, 1)}


def _demo_poses(f_count: int):
    """(name, servo angles [F, 2] rad or None, pushes per finger) of the demo's test poses."""
    from kinesoft.sim import Push

    tip = np.array([0.0, 0.105, 0.0])  # near the fingertip, finger frame
    side = [(0.0, 0.0, -0.4), (0.4, 0.0, 0.0), (0.0, 0.0, 0.4)]
    return [
        ("servo pose A", np.array([[0.8, 0.0], [0.0, -0.6], [0.5, 0.5]])[:f_count], None),
        ("servo pose B", np.array([[-0.5, 0.4], [0.9, 0.0], [-0.3, -0.7]])[:f_count], None),
        ("demonstrator push (tendons slack)", None,
         tuple((Push(tip, side[f % 3], 0.02),) for f in range(f_count))),
    ]


def _estimate_poses(vh, est, sensors, label: str) -> tuple[list[dict[str, Any]], tuple]:
    """Drive the virtual hand through the demo poses; estimated vs true vertices (evaluation only)."""
    from kinesoft.control.feedback import estimate_frame
    from kinesoft.devices.virtual import LoadFrame

    f_count = vh.n_fingers
    rows, last = [], None
    for name, servo, pushes in _demo_poses(f_count):
        vh.apply_load(LoadFrame(pushes=pushes or tuple(() for _ in range(f_count)), servo_angles=servo))
        vh.step(0.05)
        resistance, _ = vh.read_resistance()
        v_est = estimate_frame(est, sensors.strain(resistance), 0.0 if servo is None else 1.0)  # [F, N, 3] m
        truth = vh._truth_for_evaluation()  # evaluation only: the simulator's true shapes
        err = [np.linalg.norm(v_est[f] - truth.vertices[f], axis=1) for f in range(f_count)]
        disp = [np.linalg.norm(truth.vertices[f] - vh._rest_geometry(f)[0], axis=1) for f in range(f_count)]
        rows.append({"pose": name, "vertex_error_mm": [round(float(e.mean()) * 1e3, 3) for e in err],
                     "true_displacement_mm": [round(float(d.mean()) * 1e3, 3) for d in disp]})
        print(f"    [{label}] {name}: mean vertex error per finger "
              f"{', '.join(f'{float(e.mean()) * 1e3:.2f}' for e in err)} mm "
              f"(true mean displacement {', '.join(f'{float(d.mean()) * 1e3:.1f}' for d in disp)} mm)", flush=True)
        last = (name, v_est, truth.vertices, err)
    return rows, last


def _stage_shape_estimation(hand, out: Path, seed: int, calibrate_too: bool, progress: bool) -> dict[str, Any]:
    """Stages 2-3: the pretrained estimator on the virtual hand's resistances, uncalibrated, then after a
    CMA-ES calibration on a recorded kinesthetic session; scored against the hidden truth."""
    from kinesoft.devices.virtual import GapConfig, VirtualHand, VirtualHandConfig
    from kinesoft.sensing import SensorModel, estimate_r0
    from kinesoft.shape import load_pretrained

    est = load_pretrained("moe", design=hand.fingers[0])
    vh = VirtualHand(VirtualHandConfig(hand=hand, gap=GapConfig(seed=seed), noise_seed=seed))
    print(f"  stage 2, shape estimation: virtual hand ({vh.n_fingers} fingers, hidden material/gain/mount gap), "
          f"pretrained estimator {est.kind!r}", flush=True)
    # R0 from a short rest recording, servos released (what a user does before a session).
    vh.release_servos()
    rest = []
    for _ in range(8):
        vh.step(1.0 / vh.daq_rate)
        rest.append(vh.read_resistance()[0])
    uncal = SensorModel.uncalibrated(estimate_r0(np.stack(rest)))  # kappa = 1
    rows, last = _estimate_poses(vh, est, uncal, "uncalibrated")
    result: dict[str, Any] = {"estimator": est.kind, "uncalibrated": rows}
    if calibrate_too:
        result["calibrated"], last, result["calibration"] = _stage_calibration(vh, est, out, seed, uncal.r0, progress)
    result["figure"] = str(_plot_estimate(hand, est, last, out / "shape_estimate.png"))
    vh.close()
    return result


def _stage_calibration(vh, est, out: Path, seed: int, r0: np.ndarray, progress: bool):
    """Stage 3: record a kinesthetic session with the virtual depth camera, fit kappa and phi by CMA-ES,
    then estimate the demo poses again with the calibrated sensor model."""
    from kinesoft.align.record import RecordConfig, hidden_gap_error, record_and_calibrate

    t0 = time.perf_counter()
    rc = RecordConfig(out=out / "recording.npz", frames=24, seed=seed, gap_seed=seed, progress=False)
    print(f"  stage 3, calibration: recording {rc.frames} kinesthetic frames with a virtual depth camera", flush=True)
    cal = record_and_calibrate(rc, est, out / "calibration.json", progress=progress)
    kappa_err, phi_err = hidden_gap_error(cal, vh._truth_for_evaluation())  # evaluation only
    r = cal.report
    ucd0, ucd1 = r.get("ucd_initial_mm", float("nan")), r.get("ucd_final_mm", float("nan"))
    print(f"    CMA-ES: UCD {ucd0:.2f} -> {ucd1:.2f} mm in {time.perf_counter() - t0:.0f} s; "
          f"kappa max error {100 * kappa_err:.1f} %, phi max error "
          f"{phi_err:.2f} deg (against the hidden truth)", flush=True)
    from kinesoft.sensing import SensorModel

    # R0 as measured on this hand at rest for the uncalibrated run; kappa from the calibration.
    rows, last = _estimate_poses(vh, est, SensorModel(r0=r0, kappa=cal.kappa), "calibrated")
    info = {"path": str(out / "calibration.json"), "ucd_initial_mm": r.get("ucd_initial_mm"),
            "ucd_final_mm": r.get("ucd_final_mm"), "kappa_max_error": round(kappa_err, 4),
            "phi_max_error_deg": round(phi_err, 3)}
    return rows, last, info


def _plot_estimate(hand, est, last, path: Path) -> Path:
    """Estimated finger surfaces coloured by vertex error over the true ones (grey), hand frame, mm."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    name, v_est, v_true, err = last
    faces = est.surface_faces.cpu().numpy()
    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    vmax = max(float(np.max(np.concatenate(err))) * 1e3, 1e-3)
    for f, mount in enumerate(hand.mounts):
        t = mount.apply(np.asarray(v_true[f])) * 1e3
        e = mount.apply(np.asarray(v_est[f])) * 1e3
        ax.plot_trisurf(t[:, 0], t[:, 1], t[:, 2], triangles=faces, color="0.75", alpha=0.25, linewidth=0)
        c = err[f][faces].mean(axis=1) * 1e3
        surf = ax.plot_trisurf(e[:, 0], e[:, 1], e[:, 2], triangles=faces, cmap="viridis", linewidth=0,
                               alpha=0.85, vmin=0.0, vmax=vmax)
        surf.set_array(c)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z [mm]")
    ax.set_box_aspect((1, 1, 1))
    fig.colorbar(surf, ax=ax, shrink=0.6, label="vertex error [mm]")
    ax.set_title(f"Estimated from 12 resistances: {name}\ngrey: simulator truth (evaluation only)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
