"""kinesoft.data: the zarr store, trajectory planning, and dataset generation with the real FingerSim."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from kinesoft.data import (
    FORMAT,
    DatasetError,
    SimulateConfig,
    create_sim_dataset,
    load_samples,
    open_sim_dataset,
    run_simulate,
    write_trajectory,
)
from kinesoft.data.generate import (
    SurfaceSampler,
    resume_command,
    smooth_waypoints,
    trajectory_rng,
    tukey_envelope,
)
from kinesoft.data.store import SAMPLE_ARRAYS

# ---------------------------------------------------------------------------------------------
# store


def _tiny_store(path: Path, r: int = 3, t: int = 4, n: int = 5, s: int = 4, c: int = 4):
    rest = np.arange(n * 3, dtype=float).reshape(n, 3) * 1e-3
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    faces = np.array([[0, 1, 2], [1, 2, 4]])
    ds = create_sim_dataset(path, design={"name": "tiny", "servo_limit": 1.5}, design_hash="abc123",
                            rest_vertices=rest, tets=tets, surface_faces=faces, n_trajectories=r,
                            steps_per_trajectory=t, n_sensors=s, n_tendons=c, sim_config={"tol": 1e-4}, seed=7)
    return ds, rest


def _traj_arrays(rng, t, n, s, c, converged):
    return {
        "vertices": rng.normal(size=(t, n, 3)),
        "sensor_strain": rng.normal(size=(t, s)),
        "tendon_tension": rng.uniform(size=(t, c)),
        "tendon_length": rng.uniform(size=(t, c)),
        "servo_angles": rng.uniform(-1, 1, size=(t, 2)),
        "push_center": rng.normal(size=(t, 3)),
        "push_force": rng.normal(size=(t, 3)),
        "push_radius": rng.uniform(size=t),
        "converged": np.asarray(converged, bool),
    }


def test_store_round_trip(tmp_path):
    path = tmp_path / "ds.zarr"
    ds, rest = _tiny_store(path)
    rng = np.random.default_rng(0)
    conv = [[True, True, True, True], [True, False, True, True], [True, True, True, True]]
    written = [_traj_arrays(rng, 4, 5, 4, 4, conv[r]) for r in range(3)]
    mats = [(1.1e5, 0.45, 1070.0), (1.2e5, 0.44, 1080.0), (1.3e5, 0.43, 1090.0)]
    for r in range(3):
        write_trajectory(ds, r, written[r])
    ds.mark_done(0, mats[0])
    ds.mark_done(1, mats[1])  # trajectory 2 written but not done: must not be loaded
    assert ds.count_dropped() == 1

    s = load_samples(path)
    assert len(s) == 7  # 4 + 3 converged, trajectory 2 excluded
    assert s.vertices.shape == (7, 5, 3) and s.vertices.dtype == np.float32
    assert s.sensor_strain.shape == (7, 4) and s.tendon_tension.shape == (7, 4)
    assert s.push_radius.shape == (7,) and s.servo_angles.shape == (7, 2)
    np.testing.assert_array_equal(s.trajectory, [0, 0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(s.step, [0, 1, 2, 3, 0, 2, 3])
    np.testing.assert_array_equal(s.rest_vertices, rest)
    np.testing.assert_allclose(s.vertices[:4], written[0]["vertices"].astype(np.float32))
    np.testing.assert_allclose(s.vertices[4:], written[1]["vertices"][[0, 2, 3]].astype(np.float32))
    np.testing.assert_allclose(s.push_force[5], written[1]["push_force"][2].astype(np.float32))
    np.testing.assert_array_equal(s.youngs_modulus, [1.1e5] * 4 + [1.2e5] * 3)
    assert s.design == {"name": "tiny", "servo_limit": 1.5} and s.design_hash == "abc123"
    assert s.units["vertices"] == "m" and s.units["push_force"] == "N"
    assert s.attrs["format"] == FORMAT and s.attrs["sim_config"] == {"tol": 1e-4} and s.attrs["seed"] == 7

    # A selection of trajectories: not-done ones are skipped, out-of-range ones raise.
    s1 = load_samples(path, trajectories=[1, 2])
    np.testing.assert_array_equal(s1.trajectory, [1, 1, 1])
    with pytest.raises(IndexError, match="out of range"):
        load_samples(path, trajectories=[3])
    ds2 = open_sim_dataset(path)
    assert ds2.n_trajectories == 3 and ds2.steps_per_trajectory == 4
    np.testing.assert_array_equal(ds2.done(), [True, True, False])


def test_create_refuses_to_clobber(tmp_path):
    path = tmp_path / "ds.zarr"
    _tiny_store(path)
    with pytest.raises(FileExistsError):
        _tiny_store(path)
    other = tmp_path / "notastore"
    other.mkdir()
    (other / "precious.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="not a zarr store"):
        create_sim_dataset(other, design={}, design_hash="x", rest_vertices=np.zeros((4, 3)),
                           tets=np.array([[0, 1, 2, 3]]), surface_faces=np.array([[0, 1, 2]]),
                           n_trajectories=1, steps_per_trajectory=1, n_sensors=1, n_tendons=1, overwrite=True)
    assert (other / "precious.txt").exists()
    with pytest.raises(ValueError, match=r"rest_vertices must be \[N, 3\]"):
        create_sim_dataset(tmp_path / "bad.zarr", design={}, design_hash="x", rest_vertices=np.zeros((4, 2)),
                           tets=np.array([[0, 1, 2, 3]]), surface_faces=np.array([[0, 1, 2]]),
                           n_trajectories=1, steps_per_trajectory=1, n_sensors=1, n_tendons=1)


def test_bad_stores_raise_dataset_error(tmp_path):
    import zarr

    with pytest.raises(DatasetError, match="does not exist"):
        open_sim_dataset(tmp_path / "missing.zarr")
    plain = tmp_path / "plain"
    plain.mkdir()
    with pytest.raises(DatasetError, match="not a zarr v3 store"):
        load_samples(plain)

    foreign = tmp_path / "foreign.zarr"
    g = zarr.open_group(str(foreign), mode="w")
    g.attrs["format"] = "someone-else"
    with pytest.raises(DatasetError, match="foreign store.*someone-else"):
        open_sim_dataset(foreign)

    good = tmp_path / "good.zarr"
    _tiny_store(good)

    newer = tmp_path / "newer.zarr"
    shutil.copytree(good, newer)
    zarr.open_group(str(newer), mode="r+").attrs["format_version"] = 2
    with pytest.raises(DatasetError, match="unsupported kinesoft-sim format_version 2"):
        open_sim_dataset(newer)

    no_attr = tmp_path / "noattr.zarr"
    shutil.copytree(good, no_attr)
    meta = json.loads((no_attr / "zarr.json").read_text())
    del meta["attributes"]["design_hash"]
    (no_attr / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="missing attribute.*design_hash"):
        open_sim_dataset(no_attr)

    no_array = tmp_path / "noarray.zarr"
    shutil.copytree(good, no_array)
    shutil.rmtree(no_array / "sensor_strain")
    with pytest.raises(DatasetError, match="missing array.*sensor_strain"):
        open_sim_dataset(no_array)

    garbage = tmp_path / "garbage.zarr"
    shutil.copytree(good, garbage)
    (garbage / "zarr.json").write_text("{not json")
    with pytest.raises(DatasetError, match="corrupt store metadata"):
        open_sim_dataset(garbage)

    wrong_shape = tmp_path / "shape.zarr"
    shutil.copytree(good, wrong_shape)
    zarr.open_group(str(wrong_shape), mode="r+").attrs["n_trajectories"] = 5
    with pytest.raises(DatasetError, match="'vertices' has shape"):
        open_sim_dataset(wrong_shape)

    # A chunk of data that does not decode: found when reading, named as a DatasetError.
    bad_chunk = tmp_path / "chunk.zarr"
    ds, _ = _tiny_store(bad_chunk, r=1)
    write_trajectory(ds, 0, _traj_arrays(np.random.default_rng(1), 4, 5, 4, 4, [True] * 4))
    ds.mark_done(0, (1e5, 0.45, 1070.0))
    chunks = [p for p in (bad_chunk / "vertices").rglob("*") if p.is_file() and p.name != "zarr.json"]
    assert chunks
    chunks[0].write_bytes(b"\x00garbage" * 7)
    with pytest.raises(DatasetError, match="cannot read data"):
        load_samples(bad_chunk)


# ---------------------------------------------------------------------------------------------
# trajectory planning


def test_planning_is_smooth_bounded_and_seeded():
    a = smooth_waypoints(trajectory_rng(3, 5), t=40, spacing=5, limit=1.2, n=2)
    b = smooth_waypoints(trajectory_rng(3, 5), t=40, spacing=5, limit=1.2, n=2)
    c = smooth_waypoints(trajectory_rng(3, 6), t=40, spacing=5, limit=1.2, n=2)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert a.shape == (40, 2) and np.abs(a).max() <= 1.2
    # successive samples are close: at most 1.5 x (waypoint range / spacing) per step
    assert np.abs(np.diff(a, axis=0)).max() <= 1.5 * 2 * 1.2 / 5 + 1e-12
    w = tukey_envelope(9)
    assert w.shape == (9,) and np.all(w > 0) and np.all(w <= 1) and w[4] == 1.0
    assert w[0] < 0.3 and w[-1] < 0.3 and np.allclose(w, w[::-1])


def test_surface_sampler_avoids_clamped_faces():
    # unit square split in two triangles; vertex 0 clamped -> only the second face is used
    x = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [1, 3, 2]])  # second face: normal -z
    fixed = np.array([True, False, False, False])
    s = SurfaceSampler.from_mesh(x, faces, fixed)
    rng = np.random.default_rng(0)
    for _ in range(20):
        k, p = s.sample(rng)
        assert k == 0 and p[0] + p[1] >= 1 - 1e-12  # inside triangle (1, 3, 2)
    fr = s.frame(0, x)
    np.testing.assert_allclose(fr @ fr.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(fr[2], [0, 0, -1], atol=1e-12)


def test_config_validation_names_the_problem(tmp_path):
    with pytest.raises(ValueError, match="samples must be >= 1"):
        SimulateConfig(out=tmp_path / "x", samples=0).validate()
    with pytest.raises(ValueError, match="element_size is in metres"):
        SimulateConfig(out=tmp_path / "x", element_size=3.0).validate()
    with pytest.raises(ValueError, match="push_radius range"):
        SimulateConfig(out=tmp_path / "x", push_radius=(0.03, 0.01)).validate()
    assert SimulateConfig(out=tmp_path / "x", samples=41, steps_per_trajectory=20).n_trajectories() == 3
    cmd = resume_command(SimulateConfig(out=tmp_path / "x", samples=41, seed=3))
    assert "--samples 41" in cmd and "--seed 3" in cmd and "--overwrite" not in cmd


# ---------------------------------------------------------------------------------------------
# generation with the real FingerSim (coarse mesh, few short trajectories)

COARSE = 0.010  # m: ~250-vertex finger
ARRAYS = (*SAMPLE_ARRAYS, "youngs_modulus", "poisson_ratio", "density", "done")


def _cfg(out: Path, **kw) -> SimulateConfig:
    base = dict(out=out, samples=9, steps_per_trajectory=3, workers=1, seed=11, element_size=COARSE,
                waypoint_spacing=2, push_probability=1.0, push_duration=(0.6, 1.0), release_probability=0.0,
                progress=False)
    base.update(kw)
    return SimulateConfig(**base)


def _arrays(path: Path) -> dict[str, np.ndarray]:
    ds = open_sim_dataset(path)
    return {k: np.asarray(ds[k][:]) for k in ARRAYS}


def _assert_same(a: dict, b: dict) -> None:
    for k in ARRAYS:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # bitwise, NaN == NaN


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted 1-worker run: (config, arrays, report)."""
    out = tmp_path_factory.mktemp("ref") / "ref.zarr"
    cfg = _cfg(out)
    rep = run_simulate(cfg, quiet=True)
    return cfg, _arrays(out), rep


def test_simulate_writes_a_consistent_dataset(reference):
    cfg, a, rep = reference
    assert rep.complete and not rep.interrupted and rep.trajectories_run == 3 and rep.samples_run == 9
    assert rep.backend in ("cholmod", "superlu")
    assert a["vertices"].shape == (3, 3, rep.n_vertices, 3) and a["done"].all()
    assert a["converged"].mean() >= 0.5
    ds = open_sim_dataset(cfg.out)
    assert ds.attrs["dropped"] == int((~a["converged"]).sum()) == rep.dropped
    assert ds.attrs["generation"]["element_size"] == COARSE and ds.attrs["seed"] == 11
    from kinesoft.hand import FingerDesign

    d = FingerDesign.moe()
    assert ds.attrs["design_hash"] == d.design_hash()
    assert np.all(np.abs(a["servo_angles"]) <= d.servo_limit)
    # materials drawn per trajectory inside the configured ranges, all different
    assert np.all((a["youngs_modulus"] >= 0.12e6) & (a["youngs_modulus"] <= 0.25e6))
    assert len(np.unique(a["youngs_modulus"])) == 3
    # pushes: on the finger surface, forces within range, radii within range while active
    f = np.linalg.norm(a["push_force"], axis=-1)
    active = f > 0
    assert active.any() and f.max() <= 1.0 + 1e-6
    assert np.all((a["push_radius"][active] >= 0.010) & (a["push_radius"][active] <= 0.025))
    assert np.all(a["push_radius"][~active] == 0)
    rest = np.asarray(ds["rest_vertices"][:])
    c = a["push_center"][active]
    assert np.min(np.linalg.norm(rest[None] - c[:, None], axis=2), axis=1).max() < 0.01
    # the deformation does something, and sensors read it
    conv = a["converged"]
    assert np.abs(a["vertices"][conv] - rest.astype(np.float32)).max() > 1e-4
    assert np.abs(a["sensor_strain"][conv]).max() > 1e-4
    s = load_samples(cfg.out)
    assert len(s) == int(conv.sum())


def test_kinesthetic_trajectories_release_the_servos_and_bend_further(tmp_path):
    from kinesoft.shape.samples import is_released

    cfg = _cfg(tmp_path / "k.zarr", samples=12, steps_per_trajectory=6, release_probability=1.0,
               kinesthetic_pushes=2, kinesthetic_push_force=(1.0, 1.0), push_force=(1.0, 1.0))
    run_simulate(cfg, quiet=True)
    a = _arrays(cfg.out)
    assert np.isnan(a["servo_angles"]).all()  # released: no servo command at all
    f = np.linalg.norm(a["push_force"], axis=-1)  # [R, T]
    assert (f > 0).all() and f.max() <= 1.0 + 1e-6
    # two pushes one after another: the push centre changes once per trajectory
    changes = (np.linalg.norm(np.diff(a["push_center"], axis=1), axis=-1) > 1e-9).sum(axis=1)
    assert np.all(changes == 1)
    length = np.asarray(open_sim_dataset(cfg.out)["rest_vertices"][:])[:, 1].max()
    y = a["push_center"][..., 1] / length  # on the distal part, where a demonstrator presses
    assert np.all((y >= cfg.kinesthetic_heights[0] - 1e-6) & (y <= cfg.kinesthetic_heights[1] + 1e-6))
    r = a["push_radius"]
    assert np.all((r >= cfg.kinesthetic_push_radius[0] - 1e-7) & (r <= cfg.kinesthetic_push_radius[1] + 1e-7))
    # a demonstrator pushes in a fixed direction (dead load): one direction per push, however the finger bends
    unit = a["push_force"] / np.linalg.norm(a["push_force"], axis=-1, keepdims=True)
    same = np.linalg.norm(np.diff(unit, axis=1), axis=-1) < 1e-6  # [R, T-1]
    assert same.sum(axis=1).tolist() == [unit.shape[1] - 2] * unit.shape[0]  # changes only between the pushes
    s = load_samples(cfg.out)
    assert is_released(s).all()
    assert np.all(s.tendon_tension == 0)  # slack tendons carry nothing
    # a held servo would tension the convex-side tendon under these 1 N pushes; released, none carries load
    assert np.abs(s.vertices - s.rest_vertices.astype(np.float32)).max() > 1e-3


def test_simulate_is_deterministic_and_independent_of_worker_count(reference, tmp_path):
    cfg, a, _ = reference
    rep = run_simulate(_cfg(tmp_path / "w2.zarr", workers=2), quiet=True)
    assert rep.workers == 2 and rep.complete
    _assert_same(a, _arrays(tmp_path / "w2.zarr"))


def test_resume_recomputes_only_unfinished_trajectories(reference, tmp_path):
    import zarr

    cfg, a, _ = reference
    out = tmp_path / "partial.zarr"
    shutil.copytree(cfg.out, out)
    g = zarr.open_group(str(out), mode="r+")
    # trajectory 1: half-written garbage, not done (a worker died while writing it); 2: never marked done
    g["vertices"][1] = np.full(g["vertices"].shape[1:], 123.0, dtype=np.float32)
    g["sensor_strain"][1] = -7.0
    g["done"][1] = False
    g["done"][2] = False
    rep = run_simulate(_cfg(out, workers=2), quiet=True)
    assert rep.trajectories_run == 2 and rep.complete
    _assert_same(a, _arrays(out))
    assert len(load_samples(out)) == int(a["converged"].sum())  # nothing lost, nothing duplicated
    # a complete store: rerunning computes nothing
    assert run_simulate(_cfg(out, workers=2), quiet=True).trajectories_run == 0


def test_resume_refuses_different_settings(reference, tmp_path):
    cfg, _, _ = reference
    out = tmp_path / "copy.zarr"
    shutil.copytree(cfg.out, out)
    with pytest.raises(DatasetError, match="different settings(.|\n)*seed"):
        run_simulate(_cfg(out, seed=12), quiet=True)
    with pytest.raises(DatasetError, match="different settings(.|\n)*n_trajectories"):
        run_simulate(_cfg(out, samples=30), quiet=True)


def test_ctrl_c_keeps_finished_work_and_resume_completes_it(reference, tmp_path):
    import zarr

    cfg, a, _ = reference
    out = tmp_path / "interrupted.zarr"
    exe = Path(sys.executable).parent / "kinesoft"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "kinesoft.cli"]
    cmd += ["simulate", "--out", str(out), "--samples", "9", "--steps-per-trajectory", "3", "--workers", "1",
            "--seed", "11", "--element-size", str(COARSE), "--waypoint-spacing", "2", "--push-probability",
            "1.0", "--push-duration", "0.6", "1.0", "--release-probability", "0.0", "--no-progress"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 120
    n_done = 0
    while p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
        try:
            n_done = int(np.asarray(zarr.open_group(str(out), mode="r")["done"][:]).sum())
        except Exception:  # store not created yet
            continue
        if n_done >= 1:
            os.killpg(p.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole process group
            break
    stdout, stderr = p.communicate(timeout=60)
    print(f"simulate exited with {p.returncode} after {n_done} done trajectories")
    if p.returncode == 130:  # interrupted mid-run: finished trajectories kept, resume command printed
        assert "interrupted" in stderr and "Resume with" in stderr and "kinesoft simulate --out" in stderr
        kept = open_sim_dataset(out).done()
        assert 1 <= kept.sum() < 3
    else:  # it finished before the signal landed: still a valid, complete store
        assert p.returncode == 0, stderr
    rep = run_simulate(_cfg(out, workers=2), quiet=True)
    assert rep.complete
    _assert_same(a, _arrays(out))


def _flaky_factory(cfg):
    """The real simulator, but every trajectory's middle sample reports non-convergence."""
    from kinesoft.data.generate import default_sim_factory

    design, sim = default_sim_factory(cfg)
    real_solve = sim.solve
    calls = {"n": 0}

    def solve(*args, **kw):
        st = real_solve(*args, **kw)
        calls["n"] += 1
        if calls["n"] % 3 == 2:
            st.converged = False
        return st

    sim.solve = solve
    return design, sim


def test_unconverged_samples_are_dropped_and_counted(tmp_path):
    out = tmp_path / "flaky.zarr"
    rep = run_simulate(_cfg(out, samples=3, workers=0), sim_factory=_flaky_factory, quiet=True)
    assert rep.dropped == rep.dropped_run == 1
    ds = open_sim_dataset(out)
    assert ds.attrs["dropped"] == 1
    np.testing.assert_array_equal(np.asarray(ds["converged"][0]), [True, False, True])
    s = load_samples(out)
    np.testing.assert_array_equal(s.step, [0, 2])


def test_a_store_being_written_is_locked(reference, tmp_path):
    import fcntl

    cfg, _, _ = reference
    out = tmp_path / "locked.zarr"
    shutil.copytree(cfg.out, out)
    fd = os.open(out, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a concurrent run holds it
        with pytest.raises(DatasetError, match="another `kinesoft simulate` is writing"):
            run_simulate(_cfg(out), quiet=True)
    finally:
        os.close(fd)
    assert run_simulate(_cfg(out), quiet=True).trajectories_run == 0  # released: fine again


def _crashing_factory(cfg):
    """The real simulator; a worker process dies hard when it starts its second trajectory."""
    import multiprocessing

    from kinesoft.data.generate import default_sim_factory

    design, sim = default_sim_factory(cfg)
    if multiprocessing.parent_process() is not None:  # only inside workers
        real, calls = sim.set_material, {"n": 0}

        def set_material(m):
            calls["n"] += 1
            if calls["n"] == 2:
                os._exit(3)
            real(m)

        sim.set_material = set_material
    return design, sim


def test_worker_crash_is_reported_and_resume_completes(reference, tmp_path):
    cfg, a, _ = reference
    out = tmp_path / "crash.zarr"
    with pytest.raises(RuntimeError, match="worker died"):
        run_simulate(_cfg(out, workers=1), sim_factory=_crashing_factory, quiet=True)
    np.testing.assert_array_equal(open_sim_dataset(out).done(), [True, False, False])
    rep = run_simulate(_cfg(out, workers=2), quiet=True)
    assert rep.trajectories_run == 2
    _assert_same(a, _arrays(out))


def _other_mesh_factory(cfg):
    """The real simulator, whose mesh inside worker processes is not the driver's (as on a mismatched node)."""
    import multiprocessing

    from kinesoft.data.generate import default_sim_factory

    design, sim = default_sim_factory(cfg)
    if multiprocessing.parent_process() is not None:
        sim.tets = sim.tets[:, [1, 0, 2, 3]]  # same vertices, other tets
    return design, sim


def test_a_worker_that_meshes_differently_is_refused(tmp_path):
    out = tmp_path / "other.zarr"
    with pytest.raises(RuntimeError, match="mesh has .* tets that differ"):
        run_simulate(_cfg(out, samples=3, workers=1), sim_factory=_other_mesh_factory, quiet=True)
    assert not open_sim_dataset(out).done().any()


def test_simulate_a_named_variant(tmp_path):
    """`variant` picks the MOE finger (the solid one here; the hollow one is the default), and the store's design
    hash pins it: the default finger cannot resume it."""
    from kinesoft.hand import FingerDesign

    out = tmp_path / "solid.zarr"
    rep = run_simulate(_cfg(out, samples=2, steps_per_trajectory=2, element_size=0.008, variant="solid"),
                       quiet=True)
    assert rep.complete
    ds = open_sim_dataset(out)
    assert ds.attrs["design_hash"] == FingerDesign.moe("solid").design_hash() != FingerDesign.moe().design_hash()
    assert "variant" not in ds.attrs["generation"]  # the design hash already pins it
    with pytest.raises(DatasetError, match="design_hash"):  # the default (hollow) finger cannot resume it
        run_simulate(_cfg(out, samples=2, steps_per_trajectory=2, element_size=0.008), quiet=True)
    with pytest.raises(ValueError, match="variant"):
        run_simulate(_cfg(tmp_path / "x.zarr", variant="hollw"), quiet=True)


def test_warm_start_extrapolates_the_last_converged_samples():
    """Cold start, the last sample, then the polynomial through the last two, three and four samples: exact
    one sample ahead on a path of that degree (a cubic path, as the smoothstep commands are, needs all four)."""
    from kinesoft.data.generate import WARM_START_ORDER, warm_start

    rng = np.random.default_rng(0)
    a, b, c, d = (rng.normal(size=(5, 3)) for _ in range(4))
    cubic = [a + b * t + c * t**2 + d * t**3 for t in range(5)]  # [N, 3] m
    quadratic = [a + b * t + c * t**2 for t in range(4)]
    assert warm_start([]) is None
    assert np.array_equal(warm_start(cubic[:1]), cubic[0])
    assert np.allclose(warm_start(cubic[:2]), 2 * cubic[1] - cubic[0])
    assert np.allclose(warm_start(quadratic[:3]), quadratic[3])
    assert WARM_START_ORDER == 3
    assert np.allclose(warm_start(cubic[:4]), cubic[4])
    assert not np.allclose(warm_start(cubic[1:4]), cubic[4])  # the quadratic misses a cubic path
    assert np.allclose(warm_start(cubic), warm_start(cubic[1:]))  # only the last four count


def test_bench_dataset_cache_is_per_finger_design(tmp_path):
    """The benches' cached datasets carry the default finger's design name in their path, and a store of another
    design found at that path is refused by name instead of being benchmarked as the default finger."""
    from kinesoft.bench.common import BenchDataset, ensure_dataset
    from kinesoft.data.store import DatasetError
    from kinesoft.hand import FingerDesign

    ds = BenchDataset("tiny", 3, 11)
    path = ds.path(tmp_path)
    assert FingerDesign.moe().name in path.name and path.parent == tmp_path
    rep = run_simulate(_cfg(path, samples=3, variant="solid"), quiet=True)  # the solid finger at the default's path
    assert rep.complete and FingerDesign.moe("solid").name != FingerDesign.moe().name
    with pytest.raises(DatasetError, match="another finger design"):
        ensure_dataset(ds, root=tmp_path, workers=1, progress=False)
