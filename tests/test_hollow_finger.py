"""FEM sanity of the hollow (published) MOE finger on a coarse mesh, against the solid variant.

Coarse meshes keep these fast (~1k vertices each, a second per solve). What a coarse mesh cannot give is the
converged tip deflection: docs/convergence.md has that study (scripts/convergence_hollow.py).
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from kinesoft.hand import FingerDesign
from kinesoft.sim import FingerSim, Push, SimConfig

COARSE = 5e-3  # m; ~1 element through the 4.25 mm wall: fast, but stiffer than the converged finger


@pytest.fixture(scope="module")
def hollow():
    return FingerSim(FingerDesign.moe("hollow"), config=SimConfig(element_size=COARSE))


@pytest.fixture(scope="module")
def solid():
    # The solid finger at its own default mesh (3.7 mm, ~9 elements across): at 5 mm it locks far more than
    # the hollow one does (7.7 mm tip at 1 N against 12.3 mm converged), which would make any ratio meaningless.
    return FingerSim(FingerDesign.moe("solid"))


def _tip(sim):
    return int(np.argmax(sim.rest_vertices[:, 1]))


def _tip_deflection(sim, st):
    tip = _tip(sim)
    return st.vertices[tip] - sim.rest_vertices[tip]


def test_zero_load_returns_rest_shape(hollow):
    st = hollow.solve()
    assert st.converged
    assert np.abs(st.vertices - hollow.rest_vertices).max() < 1e-12
    assert np.abs(st.sensor_strain).max() < 1e-12


def test_tendons_bend_towards_their_side_and_antagonists_mirror(hollow):
    """Tendon 0 runs along +z, 2 along -z, 1 along +x, 3 along -x."""
    for a, b, axis in ((0, 2, 2), (1, 3, 0)):
        ta, tb = np.zeros(4), np.zeros(4)
        ta[a] = tb[b] = 1.0
        sa, sb = hollow.solve(tendon_tension=ta), hollow.solve(tendon_tension=tb)
        assert sa.converged and sb.converged
        da, db = _tip_deflection(hollow, sa), _tip_deflection(hollow, sb)
        assert da[axis] > 0.008 and db[axis] < -0.008  # > 8 mm towards the pulled side at 1 N
        assert da[axis] == pytest.approx(-db[axis], rel=0.03)  # mirror images (the mesh is not exactly symmetric)
        assert da[1] == pytest.approx(db[1], rel=0.03)
        assert da[1] < -0.001  # the tendon also shortens the finger


def test_sensor_signs_beside_and_opposite_the_pulled_tendon(hollow):
    """Sensors at 45/135/225/315 deg: 0 and 3 flank tendon 0 (0 deg), 1 and 2 face away from it."""
    s = hollow.solve(tendon_tension=[1.0, 0, 0, 0]).sensor_strain
    beside, opposite = s[[0, 3]], s[[1, 2]]
    assert beside.max() < -0.02  # clearly compressed
    assert beside[0] == pytest.approx(beside[1], rel=0.05)
    assert opposite.min() > beside.max() + 0.02
    # Opposite the tendon the bending stretch and the tendon's axial compression nearly cancel: the converged
    # study reads +0.002 there; on this coarse mesh it is small and may have either sign.
    assert np.abs(opposite).max() < 0.005


def test_hollow_is_more_compliant_than_solid(hollow, solid):
    """Same 1 N tendon load. The converged ratio is in docs/convergence.md (the issue's independent FEM: 1.39).
    Here both meshes are under-resolved: the hollow one at 5 mm reads ~8 % below its converged tip deflection,
    the solid default (3.7 mm) ~13 % below its own (measured 15.3 / 10.7 mm: ratio 1.42). Asserted: clearly
    more compliant, within a band around 1.4 that a wrong cavity, wall or tendon moment arm would leave."""
    t = [1.0, 0, 0, 0]
    dh = np.linalg.norm(_tip_deflection(hollow, hollow.solve(tendon_tension=t)))
    ds = np.linalg.norm(_tip_deflection(solid, solid.solve(tendon_tension=t)))
    print(f"tip at 1 N, {COARSE * 1e3:g} mm mesh: hollow {dh * 1e3:.2f} mm, solid {ds * 1e3:.2f} mm, "
          f"ratio {dh / ds:.3f}")
    assert 1.25 < dh / ds < 1.6


def test_side_push_bends_the_hollow_finger_more(hollow, solid):
    """0.5 N along +x on the -x side at y = 80 mm (the convergence study's push)."""
    def push_tip(sim):
        c = (-float(sim.design.profile.cone_radius(0.08)), 0.08, 0.0)
        st = sim.solve(pushes=[Push(c, (0.5, 0.0, 0.0), radius=0.01)])
        assert st.converged
        return _tip_deflection(sim, st)

    dh, ds = push_tip(hollow), push_tip(solid)
    print(f"tip under the 0.5 N push: hollow {dh[0] * 1e3:.2f} mm, solid {ds[0] * 1e3:.2f} mm")
    assert dh[0] > 0.015 and ds[0] > 0.01  # towards +x
    assert 1.25 < dh[0] / ds[0] < 1.6  # measured 1.46 (converged study: see docs/convergence.md)


def test_pushes_load_the_skin_not_the_cavity_wall(hollow):
    """A push's patch reaches 10 mm, through the 4.25 mm wall: only skin vertices may carry it."""
    skin = np.unique(hollow.surface_faces)
    profile = hollow.design.profile
    depth = profile.cavity.signed_distance(hollow.rest_vertices[skin], profile.flange_height)
    on_rim = np.abs(hollow.rest_vertices[skin, 1]) < 1e-12  # the bore's edge on the base face is both
    assert ((np.abs(depth) < 1e-7) <= on_rim).all()
    c = (-float(profile.cone_radius(0.08)), 0.08, 0.0)
    loads = hollow._terms(None, None, None, [Push(c, (0.5, 0, 0), radius=0.01)], (), None)[0]
    f = loads[0].f
    loaded = np.flatnonzero(np.abs(f).sum(axis=1) > 0)
    assert np.isin(loaded, skin).all()
    on_cavity = np.abs(profile.cavity.signed_distance(hollow.rest_vertices[loaded], profile.flange_height)) < 1e-7
    assert not on_cavity.any()
    np.testing.assert_allclose(f.sum(axis=0), [0.5, 0, 0], atol=1e-12)


def test_convergence_script_richardson_recovers_a_known_limit():
    """scripts/convergence_hollow.py's extrapolation on q = 2 + 3 h^1.5 (unequal size ratios), and its refusal
    of a sequence whose differences change sign."""
    path = Path(__file__).parents[1] / "scripts" / "convergence_hollow.py"
    spec = importlib.util.spec_from_file_location("convergence_hollow", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    h = [2.1, 1.5, 1.05]
    ex = module.richardson(h, [2.0 + 3.0 * x**1.5 for x in h])
    assert ex["order"] == pytest.approx(1.5, abs=1e-6)
    assert ex["limit"] == pytest.approx(2.0, abs=1e-6)
    assert np.isnan(module.richardson(h, [1.0, 1.2, 1.1])["limit"])
