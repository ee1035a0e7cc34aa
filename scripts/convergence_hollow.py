"""Mesh-convergence study of the hollow MOE finger (issue 10, section 2), and the dataset-generation speed.

For each element size: tip deflection under 1 N on tendon 0, tip deflection under a 0.5 N side push at
y = 80 mm, and the four sensor strains under the tendon load. Richardson extrapolation over the three finest
sizes gives each quantity's observed order and its limit; the table lists every size's error against that
limit. The solid finger is run alongside for the hollow / solid ratios.

    nice -n 10 .venv/bin/python scripts/convergence_hollow.py --sizes 3.7 2.8 2.1 1.6 1.3 --json runs/conv.json
    nice -n 10 .venv/bin/python scripts/convergence_hollow.py --speed-only --speed 4 --hollow-size 2.1
    # quadratic (10-node) tets, and the speed of two quadratic candidates against the (linear) solid default:
    nice -n 10 .venv/bin/python scripts/convergence_hollow.py --order 2 --sizes 6 5 4 3.3 --solid-sizes
    nice -n 10 .venv/bin/python scripts/convergence_hollow.py --order 2 --speed-only --speed 4 --hollow-size 6 5

Prints a markdown table to stdout (the JSON goes to --json). Single-threaded BLAS, so it shares a machine
politely; the finest meshes take a minute or so per solve.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

for _k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_k, "1")  # before numpy loads: small sparse solves only lose from BLAS threads

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from kinesoft.hand import FingerDesign, Material, mesh_finger  # noqa: E402
from kinesoft.hand.mesh import default_element_size  # noqa: E402
from kinesoft.sim import FingerSim, Push, SimConfig  # noqa: E402

PUSH_Y = 0.080  # m, where the side push lands
PUSH_FORCE = 0.5  # N, along +x on the -x side of the finger
PUSH_RADIUS = 0.010  # m, patch radius
TENDON_TENSION = 1.0  # N on tendon 0 (+z side)
QUANTITIES = ("tendon_tip_mm", "push_tip_mm", "strain_0", "strain_1", "strain_2", "strain_3")


def measure(variant: str, element_size: float, material: Material, order: int = 1) -> dict:
    """The study's quantities for one mesh: tip deflections (mm, norm of the apex vertex's displacement) and
    sensor strains (-) under the tendon load, plus mesh size and solve times. order: 1 linear tets, 2
    quadratic (10-node) ones (the apex is then still a corner node)."""
    design = FingerDesign.moe(variant)
    t0 = time.perf_counter()
    mesh = mesh_finger(design, element_size, order=order)
    sim = FingerSim(design, material=material, mesh=mesh,
                    config=SimConfig(element_size=element_size, element_order=order))
    tip = int(np.argmax(sim.rest_vertices[:, 1]))
    t1 = time.perf_counter()
    tendon = sim.solve(tendon_tension=[TENDON_TENSION, 0.0, 0.0, 0.0])
    t2 = time.perf_counter()
    # The push centre is the exact surface point at y = 80 mm, not a mesh vertex, so every mesh is loaded
    # at the same height (a 1 mm shift moves the tip by ~2 %).
    centre = (-float(design.profile.cone_radius(PUSH_Y)), PUSH_Y, 0.0)
    push = sim.solve(pushes=[Push(centre, (PUSH_FORCE, 0.0, 0.0), radius=PUSH_RADIUS)])
    t3 = time.perf_counter()
    if not (tendon.converged and push.converged):
        raise RuntimeError(f"{variant} at {element_size} m: a solve did not converge")
    d_tendon = tendon.vertices[tip] - sim.rest_vertices[tip]
    d_push = push.vertices[tip] - sim.rest_vertices[tip]
    out = {
        "variant": variant,
        "order": order,
        "element_size_mm": 1e3 * element_size,
        "vertices": sim.n_vertices,
        "tets": int(len(sim.tets)),
        "tendon_tip_mm": 1e3 * float(np.linalg.norm(d_tendon)),
        "tendon_axial_mm": 1e3 * float(d_tendon[1]),
        "push_tip_mm": 1e3 * float(np.linalg.norm(d_push)),
        "mesh_s": t1 - t0,
        "tendon_solve_s": t2 - t1,
        "push_solve_s": t3 - t2,
    }
    out.update({f"strain_{i}": float(s) for i, s in enumerate(tendon.sensor_strain)})
    return out


def richardson(h: list[float], q: list[float]) -> dict:
    """Observed order p and limit q* from the three finest sizes (h descending, ratio not necessarily
    constant): solves q_i = q* + C h_i^p. Returns {"order", "limit"} (NaN when the differences change sign,
    i.e. the sequence is not in its asymptotic range)."""
    (h1, h2, h3), (q1, q2, q3) = h[-3:], q[-3:]
    d12, d23 = q1 - q2, q2 - q3
    if d12 == 0 or d23 == 0 or (d12 > 0) != (d23 > 0):
        return {"order": math.nan, "limit": math.nan}

    # g(p) = (h1^p - h2^p) / (h2^p - h3^p) - d12 / d23 = 0, by bisection on p in (0.05, 6).
    def g(p: float) -> float:
        return (h1**p - h2**p) / (h2**p - h3**p) - d12 / d23

    lo, hi = 0.05, 6.0
    if g(lo) * g(hi) > 0:
        return {"order": math.nan, "limit": math.nan}
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if g(lo) * g(mid) > 0 else (lo, mid)
    p = 0.5 * (lo + hi)
    c = d23 / (h2**p - h3**p)
    return {"order": p, "limit": q3 - c * h3**p}


def study(variant: str, sizes_mm: list[float], material: Material, order: int = 1) -> dict:
    rows = []
    for h in tqdm(sorted(sizes_mm, reverse=True), desc=f"{variant} meshes", file=sys.stderr):
        rows.append(measure(variant, 1e-3 * h, material, order))
        tqdm.write(json.dumps(rows[-1]), file=sys.stderr)  # each row as soon as it is there: fine meshes are slow
    h = [r["element_size_mm"] for r in rows]
    extrapolated = {q: richardson(h, [r[q] for r in rows]) for q in QUANTITIES} if len(rows) >= 3 else {}
    for r in rows:
        for q, ex in extrapolated.items():
            r[f"{q}_error"] = (r[q] - ex["limit"]) / abs(ex["limit"]) if math.isfinite(ex["limit"]) else math.nan
    return {"variant": variant, "order": order, "rows": rows, "richardson": extrapolated}


def markdown(result: dict) -> str:
    cols = ["h mm", "N", "tendon tip mm", "push tip mm", "s0", "s1", "s2", "s3", "solve s"]
    kind = "linear" if result.get("order", 1) == 1 else "quadratic"
    lines = [f"**{result['variant']}, {kind} tets**", "", "| " + " | ".join(cols) + " |",
             "|" + "---|" * len(cols)]

    def cell(r: dict, q: str, fmt: str) -> str:
        err = r.get(f"{q}_error", math.nan)
        return f"{r[q]:{fmt}}" + (f" ({100 * err:+.1f} %)" if math.isfinite(err) else "")

    for r in result["rows"]:
        lines.append("| " + " | ".join([
            f"{r['element_size_mm']:.2f}", str(r["vertices"]), cell(r, "tendon_tip_mm", ".2f"),
            cell(r, "push_tip_mm", ".2f"), *(cell(r, f"strain_{i}", ".4f") for i in range(4)),
            f"{r['tendon_solve_s']:.1f}",
        ]) + " |")
    ex = result["richardson"]
    if ex:
        lines.append("| limit | | " + " | ".join(
            f"{ex[q]['limit']:.4g} (p {ex[q]['order']:.2f})" for q in QUANTITIES) + " | |")
    return "\n".join(lines)


def speed(trajectories: int, hollow_sizes_mm: list[float | None], order: int = 1,
          linear_hollow_sizes_mm: list[float] = ()) -> dict:
    """Per-core samples/s of dataset generation (kinesoft simulate's per-trajectory code path,
    data.generate.TrajectoryRunner, default SimulateConfig otherwise) for the solid finger (its default mesh,
    linear tets) and the hollow finger at each of hollow_sizes_mm (None: its default) with `order` tets, and
    with linear tets at each of linear_hollow_sizes_mm (to compare orders in one run).

    Trajectories alternate between all the fingers in one process with one BLAS thread, so a shared machine's
    load hits them alike and the ratios are fair even when the absolute numbers are not. `kinesoft simulate`
    runs one such worker per core: on 2 cores it makes ~2x the per-core rate.
    """
    from kinesoft.data.generate import SimulateConfig, TrajectoryRunner

    cfg = SimulateConfig(out=Path(tempfile.gettempdir()) / "unused.zarr")
    fingers = {"solid": ("solid", None, 1)}
    for h in hollow_sizes_mm:
        fingers[f"hollow {h if h is not None else 'default'} mm"] = ("hollow", None if h is None else 1e-3 * h,
                                                                    order)
    for h in linear_hollow_sizes_mm:
        fingers[f"hollow {h} mm linear"] = ("hollow", 1e-3 * h, 1)
    runners = {}
    for name, (variant, size, k) in fingers.items():
        design = FingerDesign.moe(variant)
        sim = FingerSim(design, config=SimConfig(element_size=size, element_order=k))
        runners[name] = TrajectoryRunner(cfg, design, sim)
        runners[name].run(cfg.seed, 10_000)  # warm-up: numba compilation, first factorisation
    seconds = {name: 0.0 for name in runners}
    samples = {name: 0 for name in runners}
    per_trajectory: dict[str, list[float]] = {name: [] for name in runners}
    for r in tqdm(range(trajectories), desc="speed (trajectory rounds)", file=sys.stderr):
        for name, runner in runners.items():
            t0 = time.perf_counter()
            runner.run(cfg.seed, r)
            per_trajectory[name].append(time.perf_counter() - t0)
            seconds[name] += per_trajectory[name][-1]
            samples[name] += cfg.steps_per_trajectory
    out = {}
    for name, (variant, size, k) in fingers.items():
        runner = runners[name]
        out[name] = {"variant": variant, "order": k, "samples": samples[name], "seconds": seconds[name],
                     "trajectory_seconds": per_trajectory[name],
                     "samples_per_s_per_core": samples[name] / seconds[name],
                     "vertices": runner.sim.n_vertices,
                     "element_size_mm": 1e3 * (size or default_element_size(runner.design))}
    for name in out:
        out[name]["ratio_to_solid"] = out[name]["samples_per_s_per_core"] / out["solid"]["samples_per_s_per_core"]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=float, nargs="+", default=[3.7, 2.8, 2.1, 1.6, 1.3],
                    help="element sizes, mm (at least 3 for Richardson)")
    ap.add_argument("--solid-sizes", type=float, nargs="*", default=[3.7, 2.8, 2.1, 1.6],
                    help="element sizes for the solid finger, mm (empty: skip)")
    ap.add_argument("--youngs-modulus", type=float, default=Material().youngs_modulus, help="Pa")
    ap.add_argument("--poisson-ratio", type=float, default=Material().poisson_ratio)
    ap.add_argument("--speed", type=int, default=0,
                    help="also measure samples/s over this many trajectories of each finger (50 samples each)")
    ap.add_argument("--speed-only", action="store_true", help="skip the mesh study")
    ap.add_argument("--hollow-size", type=float, nargs="+", default=[None],
                    help="hollow element size(s) for --speed, mm (default: the hollow default)")
    ap.add_argument("--linear-hollow-size", type=float, nargs="*", default=[],
                    help="also time the hollow finger with linear tets at these sizes in --speed, mm")
    ap.add_argument("--order", type=int, default=1, choices=(1, 2),
                    help="element order of the study's meshes and of --speed's hollow finger: 1 linear tets, "
                         "2 quadratic (10-node) tets")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    args = ap.parse_args(argv)
    material = Material(youngs_modulus=args.youngs_modulus, poisson_ratio=args.poisson_ratio)
    results: dict = {"material": material.to_dict(), "tendon_tension_N": TENDON_TENSION,
                     "push": {"y_m": PUSH_Y, "force_N": PUSH_FORCE, "radius_m": PUSH_RADIUS},
                     "hollow_default_element_size_mm": 1e3 * default_element_size(FingerDesign.moe("hollow"))}
    if not args.speed_only:
        results["hollow"] = study("hollow", args.sizes, material, args.order)
        print(markdown(results["hollow"]), "\n", flush=True)
        if args.solid_sizes:
            results["solid"] = study("solid", args.solid_sizes, material, args.order)
            print(markdown(results["solid"]), "\n", flush=True)
    if args.speed:
        results["speed"] = speed(args.speed, args.hollow_size, args.order, args.linear_hollow_size)
        for name, s in results["speed"].items():
            print(f"samples/s per core, {name} (order {s['order']}, {s['vertices']} vertices at "
                  f"{s['element_size_mm']:.2f} mm): {s['samples_per_s_per_core']:.2f}; "
                  f"ratio to solid {s['ratio_to_solid']:.3f}", flush=True)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2, allow_nan=True))
    print(json.dumps(results, allow_nan=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
