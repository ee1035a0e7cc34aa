"""The `kinesoft` command line: thin tyro fronts over pure run_* functions.

    kinesoft simulate --out data/sim.zarr --samples 2000 --workers 2 --seed 0
    kinesoft train-shape --data data/sim.zarr --model kinesoft --out runs/shape/kinesoft
    kinesoft train-policy --data data/T.zarr --policy kinesoft --out runs/policy/T
    kinesoft eval-shape --data data/test.zarr --ckpts runs/shape/kinesoft runs/shape/linear
    kinesoft record --out runs/record/rec.npz      (virtual hand: kinesthetic sequence + camera frames)
    kinesoft calibrate --recording runs/record/rec.npz --estimator runs/shape/kinesoft
    kinesoft track                                 (replay kinesthetic references with both controllers)
    kinesoft bench {sim,shape,align,control,world,tasks,policy}
    kinesoft demo
    kinesoft info

Every subcommand parses into a config dataclass and calls a function that takes it, so the same runs
are available from Python (`kinesoft.data.run_simulate(SimulateConfig(...))`, ...) and from tests.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
import tyro
from tyro.conf import OmitSubcommandPrefixes, Suppress, subcommand

from kinesoft.align.record import RecordConfig, run_record
from kinesoft.align.run import CalibrateConfig, run_calibrate
from kinesoft.bench.align import BenchAlignConfig, run_bench_align
from kinesoft.bench.policy import BenchPolicyConfig, run_bench_policy
from kinesoft.bench.shape import run_bench_shape_default
from kinesoft.bench.sim import BenchSimConfig, run_bench_sim
from kinesoft.bench.tasks import BenchTasksConfig, run_bench_tasks
from kinesoft.control.bench import BenchControlConfig, run_bench_control
from kinesoft.control.track import TrackConfig, run_track
from kinesoft.data.generate import SimulateConfig, SimulateReport, run_simulate
from kinesoft.data.lerobot import ExportLeRobotConfig, export_lerobot
from kinesoft.data.reachable import ReachableConfig, run_reachable
from kinesoft.data.store import DatasetError
from kinesoft.demo import DemoConfig, run_demo
from kinesoft.devices.check import HandCheckConfig, run_hand_check
from kinesoft.io import write_atomic
from kinesoft.policy.train import TrainPolicyConfig, run_train_policy
from kinesoft.shape.evaluate import BenchShapeConfig, EvalShapeConfig, run_eval_shape
from kinesoft.shape.train import TrainShapeConfig, run_train_shape
from kinesoft.tasks import TasksConfig, run_tasks
from kinesoft.tasks.record import RecordDemosConfig, run_record_demos
from kinesoft.tasks.rollout import RolloutConfig, run_rollout
from kinesoft.tasks.show import ShowDemoConfig, run_show_demo
from kinesoft.view.run import ViewConfig, run_view
from kinesoft.view.teach import TeachConfig, run_teach
from kinesoft.world.bench import BenchWorldConfig, run_bench_world

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


@dataclass
class InfoConfig:
    """Print versions, the hand design, the finger mesh and the available solvers as JSON."""

    mesh: bool = True
    """Also mesh the default finger and report its size and quality (a few seconds)."""
    element_size: float | None = None
    """Finger mesh size [m] for --mesh (None: default)."""


def run_info(cfg: InfoConfig) -> dict[str, Any]:
    """Environment and design summary (JSON-able)."""
    import numpy
    import scipy
    import zarr

    import kinesoft

    info: dict[str, Any] = {
        "kinesoft": kinesoft.__version__,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "zarr": zarr.__version__,
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
    }
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:
        info["torch"] = None
    try:
        from kinesoft.sim import available_backends

        info["solver_backends"] = available_backends()
    except ImportError as e:
        info["solver_backends"] = f"unavailable ({e})"
    try:
        from kinesoft.hand import HandDesign, mesh_finger

        hand = HandDesign.moe()
        f0 = hand.fingers[0]
        info["hand"] = {
            "fingers": len(hand.fingers),
            "tendons_per_finger": int(f0.n_tendons),
            "sensors_per_finger": int(f0.n_sensors),
            "servos_per_finger": int(f0.n_servos),
            "servo_limit_rad": float(f0.servo_limit),
            "design_hash": f0.design_hash(),
        }
        if cfg.mesh:
            m = mesh_finger(f0, element_size=cfg.element_size)
            info["finger_mesh"] = {
                "vertices": int(len(m.vertices)),
                "tets": int(len(m.tets)),
                "surface_faces": int(len(m.surface_faces)),
                "fixed_vertices": int(m.fixed.sum()),
                "quality": {k: (float(v) if isinstance(v, (int, float)) else v) for k, v in m.quality.items()},
            }
    except ImportError as e:
        info["hand"] = f"unavailable ({e})"
    return info


def _print_simulate_report(rep: SimulateReport) -> None:
    state = "complete" if rep.complete else ("interrupted" if rep.interrupted else "incomplete")
    lines = [
        f"dataset: {rep.path} ({state})",
        f"  trajectories: {rep.trajectories_done}/{rep.n_trajectories} done "
        f"({rep.trajectories_run} computed now, {rep.steps_per_trajectory} steps each)",
        f"  samples: {rep.samples_done} stored, {rep.dropped} unconverged (dropped by load_samples)"
        + (f", {rep.solver_errors} solver errors" if rep.solver_errors else ""),
        f"  mesh: {rep.n_vertices} vertices, {rep.n_tets} tets; solver: {rep.backend}",
        f"  time: {rep.wall_s:.1f} s, {rep.samples_per_s:.1f} samples/s with {rep.workers} worker(s)",
    ]
    print("\n".join(lines))


BenchCommand = Annotated[
    Annotated[BenchSimConfig, subcommand("sim", description=BenchSimConfig.__doc__)]
    | Annotated[BenchShapeConfig, subcommand("shape", description=BenchShapeConfig.__doc__)]
    | Annotated[BenchAlignConfig, subcommand("align", description=BenchAlignConfig.__doc__)]
    | Annotated[BenchControlConfig, subcommand("control", description=BenchControlConfig.__doc__)]
    | Annotated[BenchWorldConfig, subcommand("world", description=BenchWorldConfig.__doc__)]
    | Annotated[BenchTasksConfig, subcommand("tasks", description=BenchTasksConfig.__doc__)]
    | Annotated[BenchPolicyConfig, subcommand("policy", description=BenchPolicyConfig.__doc__)]
    | Annotated[None, Suppress],
    subcommand("bench", description="Benchmarks; each prints one JSON object on stdout."),
]

HandCommand = Annotated[
    Annotated[HandCheckConfig, subcommand("check", description=HandCheckConfig.__doc__)]
    | Annotated[None, Suppress],
    subcommand("hand", description="The hand's hardware (virtual without --config)."),
]

ExportCommand = Annotated[
    Annotated[ExportLeRobotConfig, subcommand("lerobot", description=ExportLeRobotConfig.__doc__)]
    | Annotated[None, Suppress],
    subcommand("export", description="Write demonstrations in another format."),
]

Command = (
    Annotated[SimulateConfig, subcommand("simulate", description="Generate or resume a simulated finger dataset.")]
    | Annotated[TrainShapeConfig, subcommand("train-shape", description="Train a shape model on a dataset.")]
    | Annotated[TrainPolicyConfig, subcommand("train-policy", description="Train the KineSoft shape policy or the "
                                                                          "strain policy on demonstrations.")]
    | Annotated[EvalShapeConfig, subcommand("eval-shape", description="Compare shape checkpoints on a dataset.")]
    | Annotated[RecordConfig, subcommand("record", description="Record a kinesthetic sequence with camera frames "
                                                               "on the virtual hand.")]
    | Annotated[CalibrateConfig, subcommand("calibrate", description="Fit kappa and phi (CMA-ES) to a recording.")]
    | Annotated[TrackConfig, subcommand("track", description="Replay kinesthetic references with the shape "
                                                             "controller and the strain baseline.")]
    | BenchCommand
    | HandCommand
    | Annotated[TasksConfig, subcommand("tasks", description="List the manipulation tasks (kinesoft.tasks).")]
    | Annotated[RolloutConfig, subcommand("rollout", description=RolloutConfig.__doc__)]
    | Annotated[RecordDemosConfig, subcommand("record-demos", description=RecordDemosConfig.__doc__)]
    | ExportCommand
    | Annotated[ShowDemoConfig, subcommand("show-demo", description=ShowDemoConfig.__doc__)]
    | Annotated[ViewConfig, subcommand("view", description=ViewConfig.__doc__)]
    | Annotated[TeachConfig, subcommand("teach", description=TeachConfig.__doc__)]
    | Annotated[ReachableConfig, subcommand("reachable", description=ReachableConfig.__doc__)]
    | Annotated[DemoConfig, subcommand("demo")]
    | Annotated[InfoConfig, subcommand("info")]
)


def parse(argv: list[str] | None = None) -> Any:
    """Parse a command line into one of the config dataclasses (SystemExit on --help or a bad flag)."""
    return tyro.cli(
        Command,
        args=argv,
        prog="kinesoft",
        description="kinesoft: a sensorised soft robot hand (MOE) that feels its own shape.",
        config=(OmitSubcommandPrefixes,),
    )


def run(cfg: Any) -> int:
    """Execute a parsed config; returns the process exit code."""
    if isinstance(cfg, SimulateConfig):
        rep = run_simulate(cfg)
        _print_simulate_report(rep)
        return EXIT_INTERRUPTED if rep.interrupted else 0
    benches = {BenchSimConfig: run_bench_sim, BenchShapeConfig: run_bench_shape_default,
               BenchAlignConfig: run_bench_align, BenchControlConfig: run_bench_control,
               BenchWorldConfig: run_bench_world, BenchTasksConfig: run_bench_tasks,
               BenchPolicyConfig: run_bench_policy}
    if type(cfg) in benches:
        text = json.dumps(benches[type(cfg)](cfg))
        if isinstance(cfg, (BenchAlignConfig, BenchControlConfig)) and cfg.out is not None:  # keep the JSON too
            write_atomic(cfg.out, text + "\n")
        print(text, flush=True)
        return 0
    if isinstance(cfg, TrainPolicyConfig):
        truth_map = None
        if cfg.truth_vertices:  # the world mesh's true vertices, mapped to the estimator's mesh the policy acts on
            from kinesoft.tasks.rollout import demo_truth_map

            truth_map = demo_truth_map(cfg.data)
        res = run_train_policy(cfg, truth_map)
        s = res.summary
        print(f"checkpoint: {res.out}\n  {s['epochs_run']} epochs, {s['train_s']:.0f} s "
              f"({s['epoch_s_median']:.1f} s/epoch); final loss {s['final_train_loss']:.4f}, held-out "
              f"{s['final_val_loss'] if s['final_val_loss'] is None else round(s['final_val_loss'], 4)}; inference "
              f"{1e3 * s['inference_1thread']['median_s']:.1f} ms/chunk on one thread"
              + (f"\n  shape basis: {s['basis']['components']} components/finger, held-out error "
                 f"{s['basis']['change_mean_mm']:.4f} mm (chunk changes), {s['basis']['shape_mean_mm']:.4f} mm "
                 "(shapes)" if "basis" in s else ""))
        return 0
    if isinstance(cfg, TrainShapeConfig):
        res = run_train_shape(cfg)
        print(f"checkpoint: {res.out}\n  best validation vertex error: "
              f"{res.summary.get('best_val_error_mm', float('nan')):.4f} mm")
        return 0
    if isinstance(cfg, EvalShapeConfig):
        run_eval_shape(cfg)  # prints its table and writes JSON
        return 0
    if isinstance(cfg, RecordConfig):
        rep = run_record(cfg)
        print(f"recording: {rep.path} ({rep.frames} frames, {rep.points_per_frame:.0f} points/frame, "
              f"every sensor seen >= {rep.coverage_min} frames per strain sign)")
        return 0
    if isinstance(cfg, CalibrateConfig):
        cal = run_calibrate(cfg)
        r = cal.report
        phi_deg = [round(float(p), 3) for p in np.degrees(cal.phi)]
        print(f"calibration: {cfg.out}\n  UCD {r.get('ucd_initial_mm', float('nan')):.3f} -> "
              f"{r.get('ucd_final_mm', float('nan')):.3f} mm; phi {phi_deg} deg")
        return 0
    if isinstance(cfg, TrackConfig):
        rep = run_track(cfg)
        print(f"tracking: {rep.figure}\n  summary: {rep.summary_path}")
        return 0
    if isinstance(cfg, HandCheckConfig):
        rep = run_hand_check(cfg)
        print(rep.text(), flush=True)
        return 0 if rep.ok else 1
    if isinstance(cfg, RolloutConfig):
        run_rollout(cfg)  # prints its table
        return 0
    if isinstance(cfg, RecordDemosConfig):
        rep = run_record_demos(cfg)  # prints the demonstrator's success rate
        return 0 if rep.summary["complete"] else 1
    if isinstance(cfg, ExportLeRobotConfig):
        export_lerobot(cfg)  # prints what it wrote
        return 0
    if isinstance(cfg, ShowDemoConfig):
        run_show_demo(cfg)  # prints the paths
        return 0
    if isinstance(cfg, TasksConfig):
        for t in run_tasks(cfg):
            print(f"{t['name']:12s} time limit {t['time_limit']:.1f} s  {t['doc']}")
        return 0
    if isinstance(cfg, ViewConfig):
        run_view(cfg)
        return 0
    if isinstance(cfg, TeachConfig):
        rep = run_teach(cfg)
        print(json.dumps(rep.to_dict(), default=str), flush=True)
        return 0
    if isinstance(cfg, ReachableConfig):
        meta = run_reachable(cfg)
        print(f"reachable set: {cfg.out} ({meta['grid_shape'][0]}x{meta['grid_shape'][1]} servo grid, "
              f"{meta['unconverged']} unconverged, {meta.get('storage', 'dense')} storage, "
              f"error {1e3 * meta['quantisation_error_m']:.4f} mm)")
        return 0
    if isinstance(cfg, DemoConfig):
        run_demo(cfg)
        return 0
    if isinstance(cfg, InfoConfig):
        print(json.dumps(run_info(cfg), indent=2))
        return 0
    raise TypeError(f"unknown command config {type(cfg).__name__}")


def main(argv: list[str] | None = None) -> int:
    """Console-script entry point: `kinesoft ...`."""
    cfg = parse(argv)
    try:
        return run(cfg)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (DatasetError, ValueError, FileExistsError) as e:
        if os.environ.get("KINESOFT_DEBUG"):
            raise
        print(f"kinesoft: error: {e}\n(set KINESOFT_DEBUG=1 for a traceback)", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
