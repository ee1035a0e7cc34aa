"""Workspace feedback: the tendon-reachable set (kinesoft.data.reachable builds it on the simulator,
kinesoft.control.reachability reads it without the simulator)."""

from __future__ import annotations

import numpy as np
import pytest

from kinesoft.control.reachability import (
    ReachableError,
    ReachableSet,
    ReachThresholds,
    pretrained_reach_dir,
)


@pytest.fixture(scope="module")
def coarse(tmp_path_factory):
    """A 5 x 5 grid of the MOE finger on the coarse 8 mm test mesh, saved and loaded back, plus the sim."""
    from kinesoft.data.reachable import build_reachable, save_reachable
    from kinesoft.hand import FingerDesign
    from kinesoft.sim import FingerSim, SimConfig

    design = FingerDesign.moe()
    sim = FingerSim(design, config=SimConfig(element_size=8e-3))
    arrays = build_reachable(design, sim.rest_vertices, grid=5, fraction=0.8, element_size=8e-3)
    path = save_reachable(tmp_path_factory.mktemp("reach"), arrays, design_hash=design.design_hash(), estimator=None,
                          dtype="float32")
    return ReachableSet.load(path), sim, arrays


def test_grid_shapes_are_at_distance_zero_and_off_grid_ones_near(coarse):
    reach, sim, arrays = coarse
    assert reach.n == 5 and reach.vertices.shape == (25, sim.n_vertices, 3)
    assert arrays["converged"].all()
    d, servo = reach.distance(arrays["vertices"][[0, 7, 24]])
    assert np.all(d < 1e-6)
    np.testing.assert_allclose(servo, arrays["servo_grid"][[0, 7, 24]], atol=1e-6)
    # a tendon shape between grid nodes: far closer with interpolation than the nearest node alone
    u = 0.5 * (arrays["axes"][3] + arrays["axes"][4])  # mid-cell in servo 0, servo 1 at 0
    mid = sim.solve(servo_angles=np.array([u, arrays["axes"][2]])).vertices
    d_node, _ = reach.distance(mid, refine=False)
    d_ref, s_ref = reach.distance(mid)
    assert d_node[0] > 0.5e-3 and d_ref[0] < 0.2 * d_node[0], (d_node, d_ref)
    assert abs(s_ref[0, 0] - u) < 0.1 and abs(s_ref[0, 1] - arrays["axes"][2]) < 0.1


def test_pushed_shape_is_far_and_levels(coarse):
    from kinesoft.devices.virtual import surface_push

    reach, sim, _ = coarse
    push = surface_push(sim.rest_vertices, sim.surface_vertices, azimuth=0.3, height=0.1, force=1.0,
                        tangential=0.3)
    pushed = sim.solve(pushes=(push,)).vertices  # servos released: only the push bends it
    grid0 = reach.vertices[12]
    both = np.stack([grid0, pushed, np.full_like(pushed, np.nan)])
    r = reach.assess(both)
    assert r.distance[0] < 1e-6 and r.distance[1] > 2e-3 and np.isnan(r.distance[2])
    assert r.level[0] == 0 and r.level[1] >= 1 and r.level[2] == -1
    assert r.labels()[0] == "green" and r.labels()[2] == "unknown"
    th = ReachThresholds(green_m=1e-3, red_m=2e-3)
    assert th.level(np.array([0.5e-3, 1.5e-3, 2.5e-3, np.nan])).tolist() == [0, 1, 2, -1]
    with pytest.raises(ValueError, match="green_m"):
        ReachThresholds(green_m=3e-3, red_m=2e-3)
    with pytest.raises(ValueError, match="N = "):
        reach.distance(np.zeros((3, 10, 3)))


def test_build_refuses_a_foreign_mesh(coarse):
    from kinesoft.data.reachable import build_reachable
    from kinesoft.hand import FingerDesign

    _, sim, _ = coarse
    with pytest.raises(ValueError, match="estimator's mesh"):
        build_reachable(FingerDesign.moe(), sim.rest_vertices[:-1], grid=2, element_size=8e-3)


def test_basis_and_dense_storage_load_the_same_shapes(tmp_path, coarse):
    """The default storage (principal components) and the dense one give the same grid to within the storage error
    the JSON states, which is the true largest coordinate error; a truncated basis states its larger error."""
    from kinesoft.data.reachable import save_reachable

    _, _, arrays = coarse
    disp = arrays["vertices"] - arrays["rest_vertices"]
    for name, kw in {"dense": dict(basis=0, dtype="float32"), "full": dict(basis=32), "k3": dict(basis=3)}.items():
        r = ReachableSet.load(save_reachable(tmp_path / name, arrays, design_hash="h", estimator=None, **kw))
        err = np.abs((r.vertices - r.rest_vertices[None]).astype(np.float64) - disp).max()
        stated = r.meta["quantisation_error_m"]
        assert err <= stated + 1e-6 and r.meta["storage"] == ("dense" if name == "dense" else "basis")
        if name == "k3":
            assert r.meta["basis"] == 3 and stated > 1e-5  # three directions do not span a 5 x 5 grid's shapes
        else:
            assert stated < 1e-6 and (name == "dense" or r.meta["basis"] == len(disp))  # capped at G = 25
    with pytest.raises(ValueError, match="basis"):
        save_reachable(tmp_path / "bad", arrays, design_hash="h", estimator=None, basis=-1)


def test_load_errors(tmp_path, coarse):
    with pytest.raises(ReachableError, match="no reachable set there"):
        ReachableSet.load(tmp_path)
    (tmp_path / "reachable.json").write_text('{"format": "kinesoft-sim", "format_version": 1}')
    (tmp_path / "reachable.safetensors").write_bytes(b"x")
    with pytest.raises(ReachableError, match="not a kinesoft"):
        ReachableSet.load(tmp_path)
    (tmp_path / "reachable.json").write_text('{"format": "kinesoft-reachable", "format_version": 1}')
    with pytest.raises(ReachableError, match="corrupt reachable set"):
        ReachableSet.load(tmp_path)


@pytest.mark.skipif(not (pretrained_reach_dir("moe") / "reachable.json").is_file(), reason="asset not shipped")
def test_shipped_moe_set_matches_the_pretrained_estimator():
    from kinesoft.shape import load_pretrained

    est = load_pretrained("moe")
    reach = ReachableSet.pretrained("moe")
    reach.check_estimator(est)  # same design and mesh
    assert reach.n == 21 and reach.meta["unconverged"] == 0
    assert reach.meta["quantisation_error_m"] < 5e-5  # the stored basis reproduces every shape to < 0.05 mm
    np.testing.assert_allclose(reach.rest_vertices, est.rest_vertices.numpy(), atol=1e-6)
    # the rest shape is on the grid (servos at 0 are the centre node)
    d, servo = reach.distance(est.rest_vertices.numpy())
    assert d[0] < 1e-4 and np.all(np.abs(servo) < 1e-6)

    class Other:
        design_hash = "0" * 64
        n_vertices = 1601

    with pytest.raises(ReachableError, match="finger design"):
        reach.check_estimator(Other())
    # the solid finger's set (format v1, dense float16) still loads, for its own estimator
    solid = ReachableSet.pretrained("moe_solid")
    assert solid.meta["format_version"] == 1 and solid.meta["dtype"] == "float16" and "storage" not in solid.meta
    solid.check_estimator(load_pretrained("moe_solid"))
    with pytest.raises(ReachableError, match="finger design"):
        solid.check_estimator(est)


def test_lookup_and_view_import_neither_simulator_nor_viser():
    import subprocess
    import sys

    code = ("import sys, kinesoft.control.reachability, kinesoft.view.live, kinesoft.view.teach; "
            "bad = [m for m in sys.modules if m.startswith(('kinesoft.sim', 'kinesoft.devices.virtual', 'viser'))]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)
