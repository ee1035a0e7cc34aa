"""`kinesoft simulate --backend ray`: the same bits as the process backend, resume, Ctrl-C, a missing Ray.

One local Ray instance (2 CPUs, no dashboard) serves the whole module; run_simulate uses a connection it
finds and leaves it open. Coarse mesh, 4 trajectories of 3 steps.
"""

from __future__ import annotations

import functools
import logging
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from kinesoft.data import DatasetError, SimulateConfig, open_sim_dataset, run_simulate
from kinesoft.data.store import SAMPLE_ARRAYS

COARSE = 0.010  # m: ~250-vertex finger
ARRAYS = (*SAMPLE_ARRAYS, "youngs_modulus", "poisson_ratio", "density", "done")
N_TRAJ = 4


def _cfg(out: Path, **kw) -> SimulateConfig:
    # Half the trajectories kinesthetic (servos released), so both kinds of trajectory are compared.
    base = dict(out=out, samples=3 * N_TRAJ, steps_per_trajectory=3, workers=2, seed=11, element_size=COARSE,
                waypoint_spacing=2, push_probability=1.0, push_duration=(0.6, 1.0), release_probability=0.5,
                progress=False, backend="ray")
    base.update(kw)
    return SimulateConfig(**base)


def _arrays(path: Path) -> dict[str, np.ndarray]:
    ds = open_sim_dataset(path)
    return {k: np.asarray(ds[k][:]) for k in ARRAYS}


def _assert_same_bits(a: dict, b: dict) -> None:
    # Exact equality is right here: same code, same inputs, same machine, one BLAS thread per worker.
    # On a mismatch, say where: every array that differs, per trajectory, with the plan's material beside it
    # (a different material or servo plan points at the planning; the same plan with other vertices at the solve).
    bad = [k for k in ARRAYS if not np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f")]
    if not bad:
        return
    lines = [f"arrays that differ: {bad}"]
    for k in bad:
        if a[k].ndim == 1:
            lines.append(f"  {k}: process {a[k].tolist()} ray {b[k].tolist()}")
            continue
        gap = np.abs(a[k].astype(float) - b[k].astype(float)).reshape(len(a[k]), a[k].shape[1], -1)
        lines.append(f"  {k}: max |difference| per trajectory and step {np.nanmax(gap, axis=2).tolist()}")
    lines.append(f"  youngs_modulus process {a['youngs_modulus'].tolist()} ray {b['youngs_modulus'].tolist()}")
    lines.append(f"  converged process {a['converged'].tolist()} ray {b['converged'].tolist()}")
    raise AssertionError("\n".join(lines))


@pytest.fixture(scope="module")
def ray_instance():
    ray = pytest.importorskip("ray")
    # Tasks unpickle the failing factory below by reference; this module is not importable in Ray's workers.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The dataset made by the process backend (1 worker process): (config, arrays)."""
    cfg = _cfg(tmp_path_factory.mktemp("ref") / "ref.zarr", backend="process", workers=1)
    rep = run_simulate(cfg, quiet=True)
    assert rep.complete and rep.parallel_backend == "process"
    a = _arrays(cfg.out)
    released = np.isnan(a["servo_angles"]).all(axis=(1, 2))
    assert released.any() and not released.all()  # both kinds of trajectory are in the comparison
    return cfg, a


def _counting_factory(cfg: SimulateConfig, log: str):
    """The real simulator; appends the building process's id to the file log."""
    from kinesoft.data.generate import default_sim_factory

    with open(log, "a") as f:
        f.write(f"{os.getpid()}\n")
    return default_sim_factory(cfg)


def test_ray_backend_gives_the_same_bits_as_the_process_backend(ray_instance, reference, tmp_path):
    _, a = reference
    cfg = _cfg(tmp_path / "ray.zarr")
    log = tmp_path / "builds.txt"
    rep = run_simulate(cfg, sim_factory=functools.partial(_counting_factory, log=str(log)), quiet=True)
    assert rep.complete and not rep.interrupted and rep.trajectories_run == N_TRAJ
    assert rep.parallel_backend == "ray" and rep.workers == 2
    assert rep.backend in ("cholmod", "superlu") and len(rep.solve_ms) == 3 * N_TRAJ
    assert rep.worker_threads == 1  # the tasks' BLAS pools and numba really ran single-threaded
    # each Ray worker builds its simulator once and reuses it for its next trajectories, as a process does
    builds = [int(pid) for pid in log.read_text().split() if int(pid) != os.getpid()]  # the driver meshes too
    assert 1 <= len(builds) <= 2 and len(set(builds)) == len(builds)
    _assert_same_bits(a, _arrays(cfg.out))
    ds = open_sim_dataset(cfg.out)
    assert ds.attrs["parallel_backends"] == ["ray"]
    assert ds.attrs["generation"] == open_sim_dataset(reference[0].out).attrs["generation"]
    assert run_simulate(cfg, quiet=True).trajectories_run == 0  # complete: a rerun computes nothing


def _failing_factory(cfg: SimulateConfig, fail_youngs: float):
    """The real simulator, which raises when it is given the material of one particular trajectory."""
    from kinesoft.data.generate import default_sim_factory

    design, sim = default_sim_factory(cfg)
    real = sim.set_material

    def set_material(m):
        if m.youngs_modulus == fail_youngs:  # the very float the planner drew for that trajectory
            raise RuntimeError("injected failure")
        real(m)

    sim.set_material = set_material
    return design, sim


def test_a_failed_ray_run_keeps_finished_work_and_resumes_to_the_same_store(ray_instance, reference, tmp_path):
    _, a = reference
    out = tmp_path / "crash.zarr"
    factory = functools.partial(_failing_factory, fail_youngs=float(a["youngs_modulus"][2]))
    with pytest.raises(RuntimeError, match=r"simulation task failed on trajectory 2:(.|\n)*injected failure"):
        run_simulate(_cfg(out), sim_factory=factory, quiet=True)
    done = open_sim_dataset(out).done()
    assert not done[2] and done.sum() < N_TRAJ
    rep = run_simulate(_cfg(out), quiet=True)  # the rerun builds the real simulator, not the cached failing one
    assert rep.complete and rep.trajectories_run == N_TRAJ - int(done.sum())
    _assert_same_bits(a, _arrays(out))


def test_a_store_resumes_across_backends(ray_instance, reference, tmp_path):
    cfg, a = reference
    out = tmp_path / "mixed.zarr"
    shutil.copytree(cfg.out, out)
    ds = open_sim_dataset(out, mode="r+")
    ds["done"][1] = False
    ds["done"][3] = False
    ds["vertices"][1] = np.float32(123.0)  # half-written garbage from a worker that died
    rep = run_simulate(_cfg(out), quiet=True)
    assert rep.trajectories_run == 2 and rep.complete
    _assert_same_bits(a, _arrays(out))
    assert open_sim_dataset(out).attrs["parallel_backends"] == ["process", "ray"]
    with pytest.raises(DatasetError, match="different settings(.|\n)*seed"):  # the settings still guard resume
        run_simulate(_cfg(out, seed=12), quiet=True)


def test_ctrl_c_cancels_the_tasks_keeps_what_is_done_and_resumes(ray_instance, reference, tmp_path, monkeypatch,
                                                                 capsys):
    _, a = reference
    out = tmp_path / "interrupted.zarr"
    real_wait = ray_instance.wait
    seen = {"ready": 0}

    def wait_then_ctrl_c(refs, **kw):  # Ctrl-C arrives in the driver once the first trajectory is in
        if seen["ready"]:
            raise KeyboardInterrupt
        ready, rest = real_wait(refs, **kw)
        seen["ready"] += len(ready)
        return ready, rest

    monkeypatch.setattr(ray_instance, "wait", wait_then_ctrl_c)
    rep = run_simulate(_cfg(out))
    monkeypatch.undo()
    assert rep.interrupted and not rep.complete and rep.trajectories_done == 1
    err = capsys.readouterr().err
    assert "interrupted: 1/4 trajectories are safely stored" in err
    assert rep.resume_command in err and "--backend ray" in rep.resume_command
    rep = run_simulate(_cfg(out), quiet=True)
    assert rep.complete and rep.trajectories_run == N_TRAJ - 1
    _assert_same_bits(a, _arrays(out))


def test_ray_missing_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    from kinesoft import cli

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    out = tmp_path / "never.zarr"
    with pytest.raises(ImportError, match=r"Ray is not installed: pip install 'kinesoft\[ray\]'"):
        run_simulate(_cfg(out), quiet=True)
    assert not out.exists()  # it failed before meshing or creating the store
    code = cli.main(["simulate", "--out", str(out), "--backend", "ray", "--no-progress"])
    assert code != 0 and "Ray is not installed: pip install 'kinesoft[ray]'" in capsys.readouterr().err


def test_ray_settings_are_checked(tmp_path):
    with pytest.raises(ValueError, match="workers must be >= 1 with backend 'ray'"):
        _cfg(tmp_path / "x", workers=0).validate()
    with pytest.raises(ValueError, match="ray_address is only used with backend 'ray'"):
        _cfg(tmp_path / "x", backend="process", ray_address="auto").validate()
    with pytest.raises(ValueError, match="backend must be 'process' or 'ray', got 'dask'"):
        _cfg(tmp_path / "x", backend="dask").validate()
    # the backend is not a generation setting: a store made with one is resumable with the other
    assert _cfg(tmp_path / "x").generation_params() == _cfg(tmp_path / "x", backend="process").generation_params()
