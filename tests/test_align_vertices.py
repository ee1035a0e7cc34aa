"""Vertex error after calibration (`align.evaluate_vertices`), the Table 1 target on kinesthetic frames, and the
recording hook that lets a benchmark keep the virtual hand's true shapes."""

from __future__ import annotations

import numpy as np
import pytest

from kinesoft.align import Calibration, RecordConfig, evaluate_vertices, place_fingers
from kinesoft.align.record import record_virtual
from kinesoft.bench.align import _kappa_phi_error, _true_hand_vertices
from kinesoft.devices.virtual import GapConfig, draw_truth
from kinesoft.hand import HandDesign
from test_align import COARSE, _synthetic_recording, standin  # noqa: F401  (fixture)


def test_vertex_error_is_zero_with_the_true_calibration_only(standin):  # noqa: F811
    est, strains = standin
    truth = draw_truth(GapConfig(seed=4), HandDesign.moe(), np.full((3, 4), 0.08))
    held = np.array([1.0, 0.0] * 3)
    rec = _synthetic_recording(est, strains, truth.kappa, truth.phi, frames=6, held=held)
    e = np.stack([strains[(np.arange(6) * 3 + 5 * f) % len(strains)] for f in range(3)], axis=1)
    true_v = place_fingers(est.predict(e), HandDesign.moe().mounts, truth.phi)  # [T, F, N, 3] m, hand frame
    exact = evaluate_vertices(rec, est, true_v, kappa=truth.kappa, phi=truth.phi)
    assert exact.shape == (6,) and np.all(exact < 2e-6)  # m: float32 round-off only
    cal = Calibration(kappa=truth.kappa, phi=truth.phi, r0=rec.r0)
    np.testing.assert_allclose(evaluate_vertices(rec, est, true_v, cal), exact, atol=1e-12)
    uncal = evaluate_vertices(rec, est, true_v)
    assert np.all(uncal > 10 * exact) and uncal.mean() > 1e-4  # m: the gap shows
    bad = rec.subset(np.arange(rec.n_frames))
    bad.resistance[2, 0, 1] = np.nan
    assert np.isnan(evaluate_vertices(bad, est, true_v, cal)[2])
    with pytest.raises(ValueError, match=r"\[T, F, N, 3\]"):
        evaluate_vertices(rec, est, true_v[:, :2], cal)
    with pytest.raises(ValueError, match="another mesh"):
        evaluate_vertices(rec, est, true_v[:, :, :10], cal)


def test_kappa_error_is_reported_per_side():
    truth = draw_truth(GapConfig(seed=4), HandDesign.moe(), np.full((3, 4), 0.08))
    k = truth.kappa.copy()
    k[..., 0] *= 1.10  # stretch side 10 % off, compression exact
    err = _kappa_phi_error(Calibration(kappa=k, phi=truth.phi, r0=np.ones((3, 4))), truth)
    assert err["kappa_stretch_err_max_pct"] == pytest.approx(10.0)
    assert err["kappa_compression_err_max_pct"] == pytest.approx(0.0, abs=1e-9)
    assert err["kappa_err_max_pct"] == pytest.approx(10.0) and err["phi_err_max_deg"] == pytest.approx(0.0)


def test_record_hook_keeps_one_true_shape_per_frame(tmp_path):
    kept = []
    cfg = RecordConfig(out=tmp_path / "r.npz", frames=3, element_size=COARSE, resolution=(106, 60), progress=False)
    rec, hand, _ = record_virtual(cfg, after_step=lambda h: kept.append(_true_hand_vertices(h)))
    assert rec.n_frames == 3 and len(kept) == 3
    v = np.stack(kept)
    assert v.shape[:2] == (3, hand.n_fingers) and v.shape[3] == 3
    assert np.all(np.isfinite(v)) and np.abs(v[1] - v[0]).max() > 1e-5  # m: the demonstrator moved the fingers


def test_recording_on_the_hollow_variant(tmp_path):
    cfg = RecordConfig(out=tmp_path / "r.npz", frames=1, variant="hollow", element_size=5e-3, resolution=(106, 60),
                       progress=False)
    rec, hand, _ = record_virtual(cfg)
    assert hand.design.fingers[0].name == "moe_hollow" and rec.n_frames == 1
    assert rec.hand_design().fingers[0].name == "moe_hollow"  # what calibrate checks estimators against
