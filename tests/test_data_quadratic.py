"""Dataset generation with quadratic tets (`SimulateConfig.element_order`): the store holds every node
(corners and mid-edge), records the order among its settings, and linear stores keep resuming."""

from __future__ import annotations

import numpy as np
import pytest

from kinesoft.data import SimulateConfig, open_sim_dataset, run_simulate
from kinesoft.data.store import DatasetError
from kinesoft.hand import FingerDesign, mesh_finger

COARSE = 0.010  # m


def _cfg(out, **kw) -> SimulateConfig:
    base = dict(out=out, samples=2, steps_per_trajectory=2, workers=0, seed=3, element_size=COARSE,
                waypoint_spacing=2, push_probability=0.0, release_probability=0.0, progress=False)
    base.update(kw)
    return SimulateConfig(**base)


def test_quadratic_dataset_holds_every_node_and_records_its_order(tmp_path):
    out = tmp_path / "p2.zarr"
    run_simulate(_cfg(out, element_order=2), quiet=True)
    ds = open_sim_dataset(out)
    mesh2 = mesh_finger(FingerDesign.moe(), COARSE, order=2)
    n1 = mesh_finger(FingerDesign.moe(), COARSE).n_vertices
    assert ds.n_vertices == mesh2.n_vertices > n1  # corners + mid-edge nodes
    assert ds.attrs["generation"]["element_order"] == 2
    v = np.asarray(ds["vertices"][:])  # [R, T, N, 3] m
    assert np.isfinite(v).all() and np.abs(v - mesh2.vertices).max() > 1e-4  # m: the servos bent the finger
    with pytest.raises(DatasetError, match="different settings"):  # a linear run cannot resume it
        run_simulate(_cfg(out), quiet=True)


def test_linear_generation_settings_are_unchanged_by_the_order_field(tmp_path):
    assert "element_order" not in _cfg(tmp_path / "a").generation_params()  # older linear stores resume
    assert _cfg(tmp_path / "a", element_order=2).generation_params()["element_order"] == 2
    with pytest.raises(ValueError, match="element_order"):
        _cfg(tmp_path / "a", element_order=3).validate()
