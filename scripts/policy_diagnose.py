"""Why does the berry_pick policy fail? Two measurements that need no policy rollout.

    python scripts/policy_diagnose.py openloop --ckpt runs/bench/tasks/berry_pick/kinesoft/policy \
        --data runs/bench/tasks/demos/berry_pick.zarr --out runs/diag/openloop
    python scripts/policy_diagnose.py replay --data runs/bench/tasks/demos/berry_pick.zarr --episode 45 \
        --out runs/diag/replay [--observe true] [--targets relative|absolute|truth]

openloop: the recorded observations of demonstrations (held-out by default: the checkpoint's episodes_val) are fed
    to the trained policy frame by frame (the last To frames, as the runner does), and each predicted chunk is
    compared with the recorded future: wrist translation error (mm) and target-shape error (mm, mean vertex
    distance) against time in the episode; the fingertip closing predicted by the first action of every chunk
    and by the chunks the runner would execute (one sampled every Ta frames) against the demonstration's.
    Writes openloop.json and openloop.png.

replay: a demonstration's recorded actions executed in the world through PolicyRunner's execution path (the same
    `step`: Arm.move_to the frame's wrist target, the 100 Hz ShapeController tracking the target interpolated over
    the frame, servos held), from the demonstration's task seed and start pose; only the chunk source is replaced
    (the recorded future instead of DDIM). Targets are the runner's (current observation + the recorded change,
    `relative`), the recorded estimates themselves (`absolute`) or the demonstration's true shapes (`truth`: what a
    perfect estimator would have recorded). A strain checkpoint replays the recorded strains through the
    StrainTrackingController instead. `--kappa true` gives the controller the hidden strain gains (a perfect
    calibration) instead of kappa = 1. Measures the controller's tracking of the
    demonstration's shapes (estimated and true fingertip positions against the recorded ones), the contact forces
    and the berry outcome. Writes replay.json, replay.png and a filmstrip.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")


# ---------------------------------------------------------------------------------------------------------------
# Shared helpers
# ---------------------------------------------------------------------------------------------------------------


def tip_index(rest: np.ndarray) -> np.ndarray:
    """Indices of the fingertip vertices of a rest finger [N, 3] m (finger frame, length along +y): the 5 % with
    the largest y."""
    y = rest[:, 1]
    return np.flatnonzero(y >= np.quantile(y, 0.95))


def closure(vertices: np.ndarray, rest: np.ndarray, tips: np.ndarray) -> np.ndarray:
    """Fingertip travel from rest [..., F] m: mean tip-vertex displacement per finger. vertices [..., F, N, 3]."""
    return np.linalg.norm(vertices[..., tips, :] - rest[..., tips, :], axis=-1).mean(axis=-1)


def force_by_body(contact_forces: dict) -> dict:
    """{body: N} the fingers' summed normal force on each non-finger body, from World.contact_forces
    {(a, b): [3] N}."""
    out: dict = {}
    for (a, b), f in contact_forces.items():
        if b.startswith("finger") and not a.startswith("finger"):
            out[a] = out.get(a, 0.0) + float(np.linalg.norm(f))
    return out


def onset(series: np.ndarray, t: np.ndarray, threshold: float) -> float:
    """First time series [T] exceeds threshold (NaN if never)."""
    hit = np.flatnonzero(series > threshold)
    return float(t[hit[0]]) if len(hit) else float("nan")


def json_dump(path: Path, obj) -> None:
    from kinesoft.io import to_jsonable

    path.write_text(json.dumps(to_jsonable(obj), indent=1) + "\n")


# ---------------------------------------------------------------------------------------------------------------
# Open loop
# ---------------------------------------------------------------------------------------------------------------


def openloop(args) -> dict:
    import torch

    from kinesoft.policy import Policy, read_policy_meta
    from kinesoft.policy.dataset import fps_frames, measurement_key, open_demo_store

    torch.set_num_threads(1)
    policy = Policy.load(args.ckpt).eval()
    meta = read_policy_meta(args.ckpt)
    train = meta.get("training") or {}
    store = open_demo_store(args.data)
    if args.episodes:
        episodes = [int(x) for x in args.episodes.split(",")]
        which = "given"
    else:
        episodes = list(train.get("episodes_val") or [])
        which = "held-out (checkpoint episodes_val)"
    cfg, spec = policy.config, policy.spec
    key = measurement_key(spec.kind, args.truth)
    H, To, Ta = cfg.horizon, cfg.obs_horizon, cfg.action_steps
    rest = policy.basis.mean.double().numpy().reshape(-1, 3)  # only for tip indices; closure uses frame 0
    tips = tip_index(rest)
    g = torch.Generator().manual_seed(args.seed)
    per_ep = []
    truth_map = None
    if args.truth:  # the world mesh's true vertices on the estimator's mesh, as the true-shape policy was trained
        from kinesoft.tasks.rollout import demo_truth_map

        truth_map = demo_truth_map(args.data)
    for e in episodes:
        ep = store.episode(e, [key, "wrist_pose", "points", "vertices"])
        v = np.asarray(ep[key], np.float64)
        if truth_map is not None:
            v = np.stack([truth_map(x) for x in v])
        w = np.asarray(ep["wrist_pose"], np.float64)
        pts = fps_frames(ep["points"], cfg.n_points) if cfg.use_camera else None
        T = len(v)
        t = np.arange(T) / spec.frame_rate_hz
        v0 = v[0]
        demo_cl = closure(v, v0[None], tips).mean(axis=-1)  # [T] m, mean over fingers
        wrist_err = np.zeros((T, H))
        shape_err = np.zeros((T, H))
        pred_cl = np.zeros((T, H))  # predicted closure of frame t+1+j (mean over fingers)
        pred_dz = np.zeros((T, H))  # predicted world z motion of the wrist from frame t, m
        demo_dz = np.zeros((T, H))
        for k in range(T):
            obs = np.clip(np.arange(k - To + 1, k + 1), 0, T - 1)
            fut = np.clip(np.arange(k + 1, k + 1 + H), 0, T - 1)
            out = policy.predict_chunk(v[obs], w[obs], None if pts is None else pts[obs], generator=g)
            tgt = out["targets"]  # [H, F, N, 3]
            shape_err[k] = np.linalg.norm(tgt - v[fut], axis=-1).mean(axis=(1, 2))
            wrist_err[k] = np.linalg.norm(out["wrist"][:, :3, 3] - w[fut][:, :3, 3], axis=-1)
            pred_cl[k] = closure(tgt, v0[None], tips).mean(axis=-1)
            pred_dz[k] = out["wrist"][:, 2, 3] - w[k, 2, 3]
            demo_dz[k] = w[fut][:, 2, 3] - w[k, 2, 3]
        # What the runner would execute if the world followed the demonstration: a chunk at frames 0, Ta, 2Ta...,
        # its first Ta actions; closure of the executed targets at frames 1..T.
        exec_cl = np.full(T, np.nan)
        exec_z = np.full(T, np.nan)
        for k in range(0, T, Ta):
            for j in range(Ta):
                if k + 1 + j < T:
                    exec_cl[k + 1 + j] = pred_cl[k, j]
                    exec_z[k + 1 + j] = w[k, 2, 3] + pred_dz[k, j]
        exec_cl[0] = 0.0
        exec_z[0] = w[0, 2, 3]
        thr = args.close_threshold
        row = {"episode": e, "seed": int(store.episode_seed[e]), "frames": T,
               "demo_close_onset_s": onset(demo_cl, t, thr),
               "pred_first_action_close_onset_s": onset(np.r_[0.0, pred_cl[:-1, 0]], t, thr),
               "executed_close_onset_s": onset(exec_cl, t, thr),
               "chunk0_close_onset_s": onset(np.r_[0.0, pred_cl[0, :T - 1]], t[:min(T, H + 1)], thr)
               if T > 1 else float("nan"),
               "demo_descent_end_s": float(t[np.argmin(w[:, 2, 3])]),
               "wrist_err_mm_first_action_mean": 1e3 * float(wrist_err[:, 0].mean()),
               "wrist_err_mm_executed_mean": 1e3 * float(wrist_err[:, :Ta].mean()),
               "shape_err_mm_first_action_mean": 1e3 * float(shape_err[:, 0].mean()),
               "shape_err_mm_executed_mean": 1e3 * float(shape_err[:, :Ta].mean()),
               "series": {"t": t, "demo_closure_mm": 1e3 * demo_cl, "exec_closure_mm": 1e3 * exec_cl,
                          "first_action_closure_mm": 1e3 * np.r_[0.0, pred_cl[:-1, 0]],
                          "chunk0_closure_mm": 1e3 * np.r_[0.0, pred_cl[0]],
                          "demo_wrist_z_mm": 1e3 * w[:, 2, 3], "exec_wrist_z_mm": 1e3 * exec_z,
                          "wrist_err_mm_first": 1e3 * wrist_err[:, 0], "wrist_err_mm_exec": 1e3 *
                          wrist_err[:, :Ta].mean(axis=1), "shape_err_mm_first": 1e3 * shape_err[:, 0],
                          "shape_err_mm_exec": 1e3 * shape_err[:, :Ta].mean(axis=1)}}
        per_ep.append(row)
        print(f"episode {e}: close onset demo {row['demo_close_onset_s']:.1f} s, executed "
              f"{row['executed_close_onset_s']:.1f} s, first action {row['pred_first_action_close_onset_s']:.1f} s; "
              f"wrist err {row['wrist_err_mm_executed_mean']:.1f} mm, shape err "
              f"{row['shape_err_mm_executed_mean']:.2f} mm (executed frames)", flush=True)

    def m(k):
        return float(np.nanmean([r[k] for r in per_ep]))

    lead = [r["demo_close_onset_s"] - r["executed_close_onset_s"] for r in per_ep]
    summary = {"checkpoint": str(args.ckpt), "data": str(args.data), "episodes": episodes, "which": which,
               "key": key, "close_threshold_mm": 1e3 * args.close_threshold, "seed": args.seed,
               "executed_close_lead_s_mean": float(np.nanmean(lead)),
               **{k: m(k) for k in ("wrist_err_mm_first_action_mean", "wrist_err_mm_executed_mean",
                                    "shape_err_mm_first_action_mean", "shape_err_mm_executed_mean")}}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    json_dump(out / "openloop.json", {"summary": summary, "episodes": per_ep})
    plot_openloop(per_ep, out / "openloop.png", f"{Path(args.ckpt).name}: open loop on {which} demos")
    print(json.dumps(summary, indent=1))
    return summary


def plot_openloop(rows, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(11, 7), dpi=100)
    for i, r in enumerate(rows):
        s = r["series"]
        c = f"C{i % 10}"
        ax[0, 0].plot(s["t"], s["demo_closure_mm"], "-", color=c, label=f"ep {r['episode']} demo" if i < 6 else None)
        ax[0, 0].plot(s["t"], s["exec_closure_mm"], "--", color=c)
        ax[0, 1].plot(s["t"], s["demo_wrist_z_mm"], "-", color=c)
        ax[0, 1].plot(s["t"], s["exec_wrist_z_mm"], "--", color=c)
        ax[1, 0].plot(s["t"], s["wrist_err_mm_exec"], "-", color=c)
        ax[1, 1].plot(s["t"], s["shape_err_mm_exec"], "-", color=c)
    ax[0, 0].set_title("fingertip travel (mean of fingers): demo (-), executed chunks (--)", fontsize=9)
    ax[0, 0].set_ylabel("mm")
    ax[0, 0].legend(fontsize=7)
    ax[0, 1].set_title("wrist z (world): demo (-), executed chunks' targets (--)", fontsize=9)
    ax[0, 1].set_ylabel("mm")
    ax[1, 0].set_title("wrist position error of the chunk from frame t (first Ta)", fontsize=9)
    ax[1, 0].set_ylabel("mm")
    ax[1, 1].set_title("target-shape error of the chunk from frame t (first Ta)", fontsize=9)
    ax[1, 1].set_ylabel("mm")
    for a in ax.flat:
        a.set_xlabel("episode time s")
        a.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------------------------
# Replay
# ---------------------------------------------------------------------------------------------------------------


def replay(args) -> dict:
    """See the module doc."""
    import torch

    from kinesoft.policy.dataset import open_demo_store

    torch.set_num_threads(1)
    store = open_demo_store(args.data)
    e = int(args.episode)
    seed = int(store.episode_seed[e])
    task_name = (store.attrs.get("task") or {}).get("name", "berry_pick")
    ep = store.episode(e, ["vertices", "strain", "wrist_pose", "truth/vertices", "truth/contact_force"])
    return replay_frames(args, ep, seed, task_name, e)


def hand_kappa(hand_cfg) -> np.ndarray:
    """The hidden kappa [F, S, 2] of a virtual hand of this configuration (evaluation only: a perfect calibration)."""
    from kinesoft.devices.virtual import VirtualHand

    hand = VirtualHand(hand_cfg)
    try:
        return np.asarray(hand._truth_for_evaluation().kappa)
    finally:
        hand.close()


def replay_frames(args, ep: dict, seed: int, task_name: str, e) -> dict:
    """Replay one demonstration's frames ep {vertices, wrist_pose, truth/vertices, truth/contact_force} (see the
    module doc)."""
    from dataclasses import replace

    import torch

    from kinesoft.control import SimulatedClock, fit_actuation_directions
    from kinesoft.control.feedback import as_numpy
    from kinesoft.devices.virtual import VirtualHand, VirtualHandConfig
    from kinesoft.devices.virtual_world import WorldArm, WorldHand, WristCamera
    from kinesoft.policy import Policy, PolicyRunner, RunnerConfig
    from kinesoft.tasks import make_task
    from kinesoft.tasks.rollout import (
        _controller,
        _evaluator,
        _uncalibrated,
        hand_rest_points,
        start_wrist_pose,
        truth_to_estimator_mesh,
        write_filmstrip,
    )
    from kinesoft.view.session import resolve_estimator
    from kinesoft.world import WorldConfig
    from kinesoft.world.world import WorldError

    torch.set_num_threads(1)
    t_wall = time.perf_counter()
    v_demo = np.asarray(ep["vertices"], np.float64)
    w_demo = np.asarray(ep["wrist_pose"], np.float64)
    tv_demo = np.asarray(ep["truth/vertices"], np.float64)
    cf_demo = np.asarray(ep["truth/contact_force"], np.float64)
    T = len(v_demo)
    est, _ = resolve_estimator("pretrained")
    rest = as_numpy(est.rest_vertices).astype(np.float64)
    policy = Policy.load(args.ckpt)
    kind = policy.spec.kind  # "kinesoft": vertex targets for the shape controller; "strain": strain targets
    if kind == "strain" and args.targets == "truth":
        raise SystemExit("--targets truth replays true shapes: it needs a kinesoft checkpoint")
    # the recorded measurement the chunks are made of (the strain policy's are the recorded strains)
    m_demo = np.asarray(ep["strain"], np.float64) if kind == "strain" else v_demo
    element_size = 8e-3
    hand_cfg = VirtualHandConfig(element_size=element_size)
    if args.servo_limit:  # a what-if: the same hand with a wider servo range (the design's limit is 1.5 rad)
        from dataclasses import replace as _replace

        hd = hand_cfg.hand
        hand_cfg = _replace(hand_cfg, hand=_replace(hd, fingers=tuple(_replace(fd, servo_limit=args.servo_limit)
                                                                      for fd in hd.fingers)))
    fit_hand = VirtualHand(hand_cfg)
    cal = None
    if args.calibration:  # a `kinesoft calibrate` result, as `rollout --calibration` uses it
        from kinesoft.align import Calibration

        cal = Calibration.load(args.calibration)
        cal.check_estimator(est)
    dirs = fit_actuation_directions(fit_hand, est, cal, clock=SimulatedClock(fit_hand.step, fit_hand.time))
    fit_hand.close()
    sensor_model = cal.sensor_model() if cal is not None else _uncalibrated(dirs.report["r0"])
    if args.kappa == "true":  # a what-if: a perfect calibration of the strain gains (the hidden kappa)
        from kinesoft.sensing import SensorModel

        sensor_model = SensorModel(r0=sensor_model.r0, kappa=hand_kappa(hand_cfg))
    task = make_task(task_name, seed)
    bodies = task.bodies()
    start = start_wrist_pose(bodies, hand_rest_points(element_size), 0.01)
    start_err = float(np.abs(start - w_demo[0]).max())
    hand = WorldHand(hand_cfg, WorldConfig(dt=args.world_dt), bodies=bodies, wrist=start)
    world = hand._world_for_evaluation()
    arm = WorldArm(hand)
    camera = WristCamera(hand) if policy.config.use_camera else None
    if args.tip_y:  # a what-if of the controller: track the distal vertices (y >= tip_y m) rather than the mean
        from kinesoft.control import ShapeController, ShapeControllerConfig, default_gain_for

        weights = np.where(rest[:, 1] >= args.tip_y, 1.0, 0.0)
        ctl = ShapeController(dirs, hand.servo_limits,
                              ShapeControllerConfig(k_p=default_gain_for(dirs, args.loop_gain, weights)),
                              weights=weights, estimator=est, sensor_model=sensor_model)
    else:
        ctl = _controller(kind, dirs, hand.servo_limits, est, sensor_model, args.loop_gain)
    to_est = truth_to_estimator_mesh(element_size, rest)
    observe = None
    if args.observe == "true":
        observe = lambda _r: to_est(hand.world_truth_for_evaluation().finger_vertices)  # noqa: E731
    runner = PolicyRunner(policy, hand, ctl, arm=arm, camera=camera, clock=SimulatedClock(hand.step, hand.time),
                          config=RunnerConfig(action_steps=policy.config.action_steps), observe=observe)
    evaluate = _evaluator(task)
    ta = runner.action_steps
    frame = [0]

    def demo_chunk() -> None:  # in place of DDIM: the recorded future of this frame
        k = frame[0]
        obs = runner.history[-1]
        fut = np.clip(np.arange(k + 1, k + 1 + ta), 0, T - 1)
        if args.targets == "relative":
            tg = obs.measurement[None] + (m_demo[fut] - m_demo[k][None])
        elif args.targets == "truth":  # the demonstration's true shapes (what a perfect estimator would record)
            tg = np.stack([to_est(list(tv_demo[j])) for j in fut])
        else:
            tg = m_demo[fut]
        runner.queue = [(tg[j], w_demo[fut[j]]) for j in range(ta)]
        runner.chunks += 1

    runner._sample = demo_chunk
    tips_est = tip_index(rest)
    rows, shots, outcome, error = [], [], None, None
    peak = 0.0
    frames = T + args.extra_frames
    for k in range(frames):
        frame[0] = min(k, T - 1)
        truth = hand.world_truth_for_evaluation()
        true_est = to_est(truth.finger_vertices)
        outcome = evaluate(world)
        peak = max(peak, task.max_finger_force(world)) if hasattr(task, "max_finger_force") else peak
        shots.append((world.time, world.scene()[0].copy()))
        holder = {}

        def on_obs(o, holder=holder, done=bool(outcome.done)):
            holder["obs"] = o
            return done

        try:
            rec = runner.step(on_obs)
        except WorldError as err:
            error = f"{type(err).__name__}: {err}"
            rec = None
        obs = holder.get("obs")
        if kind == "strain" and obs is not None:  # the shape metrics below read the observation's shape estimate
            obs = replace(obs, measurement=np.asarray(as_numpy(est.predict_frame(obs.measurement, held=True)),
                                                      np.float64))
        kd = min(k, T - 1)
        by_body = force_by_body(truth.contact_forces)
        row = {"k": k, "t": float(obs.t) if obs is not None else float("nan"), "outcome": outcome.reason,
               "contact_force": float(sum(by_body.values())),
               "demo_contact_force": float(cf_demo[kd]),
               "contact_force_by_body": {a: round(f, 4) for a, f in by_body.items()},
               "body_position_mm": {bd.name: np.round(1e3 * np.asarray(bd.pose()[1], float), 2).tolist()
                                    for bd in world.bodies if type(bd.joint).__name__ != "FixedJoint"},
               "joint_angle_rad": {bd.name: float(bd.joint.theta) for bd in world.bodies
                                   if hasattr(bd.joint, "theta")},
               "tip_est_mm": 1e3 * closure(obs.measurement, v_demo[0], tips_est) if obs is not None else None,
               "tip_true_mm": 1e3 * closure(true_est, to_est_rest(to_est, tv_demo[0]), tips_est),
               "tip_demo_est_mm": 1e3 * closure(v_demo[kd], v_demo[0], tips_est),
               "tip_demo_true_mm": 1e3 * closure(to_est(list(tv_demo[kd])), to_est_rest(to_est, tv_demo[0]),
                                                 tips_est),
               "shape_err_true_vs_demo_true_mm": 1e3 * float(np.linalg.norm(
                   true_est - to_est(list(tv_demo[kd])), axis=-1).mean()),
               "shape_err_est_vs_demo_est_mm": 1e3 * float(np.linalg.norm(obs.measurement - v_demo[kd], axis=-1)
                                                           .mean()) if obs is not None else None,
               "est_vs_true_mm": 1e3 * float(np.linalg.norm(obs.measurement - true_est, axis=-1).mean())
               if obs is not None else None,
               "demo_est_vs_true_mm": 1e3 * float(np.linalg.norm(v_demo[kd] - to_est(list(tv_demo[kd])),
                                                                 axis=-1).mean()),
               "wrist_z_mm": 1e3 * float(arm.wrist_pose()[2, 3]), "demo_wrist_z_mm": 1e3 * float(w_demo[kd, 2, 3]),
               "servo": ctl.command.tolist(),
               "control_error_mm": None if rec is None else (1e3 * np.asarray(rec["error"])).tolist()}
        rows.append(row)
        print(f"k {k:2d} t {row['t']:.1f}: tip est {np.round(row['tip_est_mm'], 1) if obs is not None else '-'} "
              f"demo est {np.round(row['tip_demo_est_mm'], 1)} | true {np.round(row['tip_true_mm'], 1)} demo true "
              f"{np.round(row['tip_demo_true_mm'], 1)} | force {row['contact_force']:.2f} (demo "
              f"{row['demo_contact_force']:.2f}) | servo {np.round(ctl.command, 2).tolist()} | {outcome.reason}",
              flush=True)
        if rec is None:
            break
        if time.perf_counter() - t_wall > 60 * args.max_minutes:
            error = f"wall-time limit {args.max_minutes} min"
            break
    final = evaluate(world)
    result = {"episode": e, "seed": seed, "task": task_name, "targets": args.targets, "observe": args.observe,
              "world_dt": args.world_dt, "loop_gain": args.loop_gain, "servo_limit": args.servo_limit or None,
              "tip_y": args.tip_y or None, "kappa": args.kappa,
              "calibration": args.calibration or None,
              "start_pose_max_diff": start_err,
              "success": bool(final.done and final.success), "reason": final.reason, "error": error,
              "peak_force": peak, "sim_time_s": float(world.time), "wall_s": time.perf_counter() - t_wall,
              "servo_limits": {"low": np.asarray(hand.servo_limits.low).tolist(),
                               "high": np.asarray(hand.servo_limits.high).tolist()}, "frames": rows}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = (f"ep{e}_{args.targets}_{args.observe}" + (f"_r{1e3 * args.radius:.0f}mm" if args.radius else "")
           + (f"_servo{args.servo_limit:g}" if args.servo_limit else "")
           + (f"_tip{args.tip_y:g}" if args.tip_y else "") + ("_kappatrue" if args.kappa == "true" else "")
           + ("_cal" if args.calibration else ""))
    json_dump(out / f"replay_{tag}.json", result)
    _, faces, owner = world.scene()
    write_filmstrip(out / f"replay_{tag}_film.png", shots, faces, owner, world.component_names(), panels=6,
                    title=f"replay ep {e} seed {seed} ({args.targets}, observe {args.observe}): {final.reason}")
    plot_replay(rows, out / f"replay_{tag}.png", f"replay ep {e} ({args.targets}, observe {args.observe}): "
                f"{final.reason}")
    hand.close()
    print(json.dumps({k: v for k, v in result.items() if k != "frames"}, indent=1))
    return result


def use_berry_radius(radius: float) -> None:
    """In this process only: berry_pick's berry gets `radius` m (make_task("berry_pick") and every worker of this
    process build it so); the demonstrator reads the berry's position as before."""
    import functools

    from kinesoft.tasks import TASKS, BerryPickTask

    TASKS["berry_pick"] = functools.partial(BerryPickTask, radius=float(radius))


def feasibility(args) -> dict:
    """Record one berry_pick demonstration with the scripted demonstrator (in this process, berry radius
    --radius), then replay its actions through the runner with the servos held (see replay)."""
    from kinesoft.tasks.record import RecordDemosConfig, record_episode
    from kinesoft.view.session import resolve_estimator

    if args.radius:
        use_berry_radius(args.radius)
    if args.below:  # a what-if of the demonstrator: how far the fingertips go under the berry's centre, m
        from dataclasses import replace as _replace

        from kinesoft.tasks.demo_berry import BerryPickDemonstrator

        lo, hi = (float(x) for x in args.below.split(","))
        BerryPickDemonstrator.config = _replace(BerryPickDemonstrator.config, below=(lo, hi))
    if args.search_after:
        from dataclasses import replace as _replace

        from kinesoft.tasks.demo_berry import BerryPickDemonstrator

        BerryPickDemonstrator.config = _replace(BerryPickDemonstrator.config, search_after=args.search_after)
    est, _ = resolve_estimator("pretrained")
    if args.demo_only:  # the demonstrator alone on several seeds: its success rate
        rows = []
        for seed in [int(x) for x in args.demo_only.split(",")]:
            t0 = time.perf_counter()
            r = record_episode(RecordDemosConfig(task="berry_pick", jobs=1, out=Path(args.out) / "unused.zarr"),
                               seed, est).result
            rows.append({"seed": seed, "success": bool(r.success), "reason": r.reason})
            print(f"demonstration seed {seed}: {r.reason} ({time.perf_counter() - t0:.0f} s wall)", flush=True)
        print(f"demonstrator: {sum(x['success'] for x in rows)}/{len(rows)} succeeded", flush=True)
        return {"demonstrations": rows}
    t0 = time.perf_counter()
    rec = record_episode(RecordDemosConfig(task="berry_pick", jobs=1, out=Path(args.out) / "unused.zarr"),
                         int(args.seed), est, keep_failed=True)
    r = rec.result
    print(f"demonstration seed {args.seed}, berry radius {1e3 * args.radius:.1f} mm: {r.reason} "
          f"({r.frames} frames, {time.perf_counter() - t0:.0f} s wall)", flush=True)
    f = rec.frames
    print("demo contact force", np.round(f["truth/contact_force"], 2).tolist(), flush=True)
    tag = (f"s{args.seed}" + (f"_below{args.below.replace(',', '-')}" if args.below else "")
           + (f"_search{args.search_after:g}" if args.search_after else ""))
    out = replay_frames(args, f, int(args.seed), "berry_pick", tag)
    out["demonstration"] = {"success": bool(r.success), "reason": r.reason, "frames": int(r.frames)}
    return out


def to_est_rest(to_est, tv0) -> np.ndarray:
    """The demo's first true shape on the estimator's mesh (the rest the closure is measured from)."""
    return to_est(list(tv0))


def plot_replay(rows, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([r["k"] for r in rows]) * 0.1
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.8), dpi=100)
    for f in range(3):
        c = f"C{f}"
        ax[0].plot(t, [r["tip_true_mm"][f] for r in rows], "-", color=c, label=f"finger {f} replay (true)")
        ax[0].plot(t, [r["tip_demo_true_mm"][f] for r in rows], "--", color=c, label=f"finger {f} demo (true)")
        ax[1].plot(t, [np.nan if r["tip_est_mm"] is None else r["tip_est_mm"][f] for r in rows], "-", color=c)
        ax[1].plot(t, [r["tip_demo_est_mm"][f] for r in rows], "--", color=c)
    ax[0].set_title("true fingertip travel: replay (-), demo (--)", fontsize=9)
    ax[1].set_title("estimated fingertip travel: replay (-), demo (--)", fontsize=9)
    ax[2].plot(t, [r["contact_force"] for r in rows], label="replay")
    ax[2].plot(t, [r["demo_contact_force"] for r in rows], "--", label="demo")
    ax[2].set_title("summed finger contact force on objects, N", fontsize=9)
    ax[0].legend(fontsize=6)
    ax[2].legend(fontsize=7)
    for a in ax:
        a.set_xlabel("s")
        a.grid(alpha=0.3)
    fig.suptitle(title[:140], fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    o = sub.add_parser("openloop")
    o.add_argument("--ckpt", default="runs/bench/tasks/berry_pick/kinesoft/policy")
    o.add_argument("--data", default="runs/bench/tasks/demos/berry_pick.zarr")
    o.add_argument("--episodes", default="", help="comma-separated store episodes (default: the held-out ones)")
    o.add_argument("--truth", action="store_true", help="feed truth/vertices (a policy trained on them)")
    o.add_argument("--close-threshold", type=float, default=0.005, help="m of fingertip travel = closing")
    o.add_argument("--seed", type=int, default=0)
    o.add_argument("--out", default="runs/diag/openloop")
    r = sub.add_parser("replay")
    r.add_argument("--ckpt", default="runs/bench/tasks/berry_pick/kinesoft/policy")
    r.add_argument("--data", default="runs/bench/tasks/demos/berry_pick.zarr")
    r.add_argument("--episode", type=int, default=45)
    r.add_argument("--targets", choices=("relative", "absolute", "truth"), default="relative")
    r.add_argument("--observe", choices=("estimated", "true"), default="estimated")
    r.add_argument("--world-dt", type=float, default=0.01)
    r.add_argument("--loop-gain", type=float, default=0.5)
    r.add_argument("--extra-frames", type=int, default=5, help="frames after the demo's end (holding its last)")
    r.add_argument("--max-minutes", type=float, default=20.0)
    r.add_argument("--out", default="runs/diag/replay")
    r.add_argument("--radius", type=float, default=0.0, help="(feasibility) berry radius m")
    r.add_argument("--servo-limit", type=float, default=0.0, help="what-if servo limit rad (0: the design's)")
    r.add_argument("--calibration", default="", help="a calibration JSON for the controller (as rollout's)")
    r.add_argument("--kappa", choices=("one", "true"), default="one",
                   help="the controller's strain gains: kappa = 1 (uncalibrated, as the bench) or the hidden truth")
    r.add_argument("--tip-y", type=float, default=0.0, help="what-if: the controller tracks vertices with y >= this m")
    fz = sub.add_parser("feasibility", parents=[], add_help=True)
    for a in r._actions[1:]:
        fz._add_action(a)
    fz.add_argument("--seed", type=int, default=100)
    fz.add_argument("--below", default="", help="demonstrator's fingertip depth under the berry centre 'lo,hi' m")
    fz.add_argument("--search-after", type=float, default=0.0, help="demonstrator's search_after s (0: off)")
    fz.add_argument("--demo-only", default="", help="comma-separated seeds: run the demonstrator only")
    args = p.parse_args(argv)
    if args.cmd == "openloop":
        openloop(args)
    elif args.cmd == "feasibility":
        feasibility(args)
    else:
        replay(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
