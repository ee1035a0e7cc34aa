"""`kinesoft simulate --backend ray`: dataset generation as Ray tasks, on a local Ray instance or a cluster.

One Ray task per trajectory. A task runs the same unit of work as a process-pool worker
(kinesoft.data.generate.simulate_trajectory: plan trajectory r from (seed, r), solve it, write its chunks into
the zarr store) and returns r's material and stats; only the driver marks `done[r]`. So the samples are the
same bits as with the process backend, whatever the worker count, and a store started with one backend
resumes with the other.

- Threads: every task runs with one BLAS/OpenMP/numba thread: the THREAD_ENV_VARS go into the task's
  runtime_env (so they are set when Ray starts the worker process, before numpy, CHOLMOD or numba load),
  and the task applies threadpoolctl to the libraries already loaded. Each task reports the threads its
  worker had (SimulateReport.worker_threads).
- Simulator reuse: a Ray worker process lives on between tasks; the first task it runs builds the simulator
  (meshing, JIT, symbolic factorisation) and later tasks with the same settings reuse it, as a process-pool
  worker does. Each trajectory starts with a material change, which resets the solver state, so reuse does
  not change the data.
- Priority: Ray starts its workers at the driver's niceness + 15 (its `worker_niceness` default), so on a
  machine shared with other work the simulation yields the CPU first; the process backend's workers run at
  the driver's own priority.
- At most 2 x workers trajectories are in flight (submitted, not yet reported), so a Ctrl-C or crash loses
  little, and a large dataset does not queue R tasks at once.
- Ctrl-C: outstanding tasks are cancelled (force: their worker processes are killed mid-trajectory, whose
  done[r] stays False); what is done stays; the driver prints the resume command.
- A Python error in a task stops the run (RuntimeError naming the trajectory); a worker or node lost is
  retried by Ray (its default max_retries for system failures), which is safe since a task rewrites its
  whole trajectory.
- Ray instance: cfg.ray_address None starts a local instance with cfg.workers CPUs and shuts it down at the
  end; an address connects to that cluster (and only disconnects at the end); if this process is already
  connected to Ray (ray.init called by the caller, a notebook, a test) that connection is used and left open.
  On a cluster, the store path cfg.out must be on a filesystem that every node mounts at the same path, and
  kinesoft must be installed on every node (the tasks import it).
"""

from __future__ import annotations

import logging
import os
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from kinesoft.data.generate import (
    THREAD_ENV_VARS,
    Driver,
    SimFactory,
    SimulateConfig,
    Worker,
    _limit_threads_here,
    simulate_trajectory,
    start_worker,
)

RAY_MISSING = "Ray is not installed: pip install 'kinesoft[ray]'"

#: Seconds to wait for cancelled tasks to end (a resumed run in the same Ray session would otherwise meet
#: workers still being killed: seen as a start-up task failure and once as a Ray internal check failure).
CANCEL_WAIT_S = 10.0
IN_FLIGHT_PER_WORKER = 2
"""Trajectories submitted per worker before waiting for one: one running, one queued so a worker never idles."""


class RayUnavailableError(ImportError, ValueError):
    """--backend ray without Ray installed (a ValueError too, so the CLI prints it as a usage error)."""


def require_ray() -> Any:
    """The ray module; RayUnavailableError saying how to install it when it is missing."""
    try:
        import ray
    except ImportError:
        raise RayUnavailableError(RAY_MISSING) from None
    return ray


def thread_env() -> dict[str, str]:
    """Environment of every simulation task's worker process: one compute thread per library."""
    return {k: "1" for k in THREAD_ENV_VARS}


# ---------------------------------------------------------------------------------------------
# the task side (runs in Ray worker processes)

_cached: tuple[str, Worker] | None = None
"""(run id, worker) of the simulator this Ray worker process built for its first task of that run."""


def _worker_for(run_id: str, cfg: SimulateConfig, factory: SimFactory, warmup: bool) -> Worker:
    """This process's simulator for run run_id: built by its first task of the run, reused by later ones.

    Keyed by a per-run id rather than by (cfg, factory): a factory Ray ships by value (a closure, a function of
    a script) is a new object in every task, and a worker may outlive a run on a long-lived cluster.
    """
    global _cached
    import zarr

    _limit_threads_here()  # numpy's BLAS is loaded by Ray before any task; the env vars cover the rest
    if _cached is None or _cached[0] != run_id:
        _cached = None  # drop the old simulator before building the next one
        _cached = (run_id, start_worker(cfg, factory, warmup))
    # The group is reopened per task (a few small JSON reads): a store recreated at the same path by
    # --overwrite between runs on a long-lived cluster is then never written through stale metadata.
    return _cached[1]._replace(store=zarr.open_group(str(cfg.out), mode="r+"))


def _prepare_task(run_id: str, cfg: SimulateConfig, factory: SimFactory, warmup: bool) -> tuple[str, int]:
    """Build this worker's simulator ahead of the first trajectory: (solver, pid)."""
    return _worker_for(run_id, cfg, factory, warmup).solver, os.getpid()


def _trajectory_task(run_id: str, cfg: SimulateConfig, factory: SimFactory,
                     r: int) -> tuple[tuple[float, float, float], dict]:
    """One trajectory: simulate_trajectory on this worker's simulator. Returns (material, stats)."""
    return simulate_trajectory(_worker_for(run_id, cfg, factory, False), cfg.seed, r)


# ---------------------------------------------------------------------------------------------
# the driver side


def _connect(ray: Any, cfg: SimulateConfig, say: Callable[..., None]) -> bool:
    """Connect this process to Ray as cfg says. Returns whether we did (and so must disconnect at the end)."""
    if ray.is_initialized():
        say("ray: using this process's existing Ray connection")
        return False
    if cfg.ray_address is None:
        # address="local": a fresh instance of our own, never a cluster that `ray start` left on this machine.
        ray.init(address="local", num_cpus=cfg.workers, include_dashboard=False, logging_level=logging.WARNING)
        say(f"ray: started a local instance with {cfg.workers} CPUs")
    else:
        ray.init(address=cfg.ray_address, logging_level=logging.WARNING)
        cpus = ray.cluster_resources().get("CPU", 0)
        say(f"ray: connected to {cfg.ray_address} ({cpus:g} CPUs); running {cfg.workers} trajectories at once")
        if cpus < cfg.workers:
            say(f"ray: warning: --workers {cfg.workers} exceeds the cluster's {cpus:g} CPUs")
    return True


def _result(ray: Any, ref: Any, r: int, stage: str) -> Any:
    """ray.get(ref), a failed task turned into a RuntimeError that names its trajectory (or the start-up)."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayError as e:  # the task's exception (with its remote traceback), a worker lost, ...
        where = f"on trajectory {r}" if r >= 0 else stage
        raise RuntimeError(f"simulation task failed {where}:\n{e}") from None


def run_ray(cfg: SimulateConfig, factory: SimFactory, pending: list[int], warmup: bool, driver: Driver,
            say: Callable[..., None]) -> None:
    """Run the pending trajectories as Ray tasks, reporting each to driver.accept as it completes.

    Returns when all are done; raises RuntimeError when a task fails and KeyboardInterrupt on Ctrl-C, after
    cancelling the outstanding tasks (and stopping the local Ray instance it started).
    """
    ray = require_ray()
    # Tasks may run with another working directory (a cluster node): give them the absolute store path.
    cfg = SimulateConfig(**{**asdict(cfg), "out": Path(cfg.out).resolve()})
    opts = {"num_cpus": 1, "runtime_env": {"env_vars": thread_env()}}
    prepare = ray.remote(_prepare_task).options(**opts)
    trajectory = ray.remote(_trajectory_task).options(**opts)
    n_workers = min(cfg.workers, len(pending))
    run_id = uuid.uuid4().hex
    in_flight: dict[Any, int] = {}  # object ref -> trajectory (-1: a prepare task)
    connected = False
    try:
        connected = _connect(ray, cfg, say)
        # Start the workers (simulator, JIT) before the clock, as the process pool does; a broken factory
        # then fails here, once, rather than in every trajectory.
        refs = [prepare.remote(run_id, cfg, factory, warmup) for _ in range(n_workers)]
        in_flight.update(dict.fromkeys(refs, -1))
        solvers = [_result(ray, ref, -1, "while starting the workers") for ref in refs]
        in_flight.clear()
        driver.started(solvers[0][0])

        todo = iter(pending)
        cfg_ref, factory_ref = ray.put(cfg), ray.put(factory)  # shipped once, not with every task

        def submit() -> None:
            while len(in_flight) < IN_FLIGHT_PER_WORKER * cfg.workers:
                r = next(todo, None)
                if r is None:
                    return
                in_flight[trajectory.remote(run_id, cfg_ref, factory_ref, r)] = r

        submit()
        while in_flight:
            # A timeout keeps the driver responsive to Ctrl-C between completions.
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=1.0)
            for ref in ready:
                r = in_flight.pop(ref)
                material, stats = _result(ray, ref, r, "")
                driver.accept(r, material, stats)
            submit()
    finally:
        for ref in in_flight:  # force: a solve in C (CHOLMOD) would not see a KeyboardInterrupt
            try:
                ray.cancel(ref, force=True)
            except Exception:  # already finished or gone with its node: nothing to cancel
                pass
        if in_flight:  # cancelling is asynchronous: let the killed workers go before a next run submits tasks
            try:
                ray.wait(list(in_flight), num_returns=len(in_flight), timeout=CANCEL_WAIT_S)
            except Exception:
                pass
        if connected:
            t0 = time.perf_counter()
            ray.shutdown()  # stops the local instance we started; on a cluster only disconnects this driver
            what = "shut down the local instance" if cfg.ray_address is None else "disconnected"
            say(f"ray: {what} ({time.perf_counter() - t0:.1f} s)")
