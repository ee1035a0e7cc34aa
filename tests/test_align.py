"""Domain alignment: Chamfer scoring, recordings and calibrations on disk, planted kappa/phi recovery, the
record -> calibrate pipeline on the virtual hand."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from kinesoft.align import (
    CalibrateConfig,
    Calibration,
    CalibrationError,
    CalibrationOptions,
    RecordConfig,
    Recording,
    RecordingError,
    calibrate,
    evaluate_ucd,
    place_fingers,
    run_calibrate,
    run_record,
    sign_coverage,
)
from kinesoft.align.chamfer import CandidateChamfer
from kinesoft.devices.virtual import GapConfig, draw_truth, surface_push
from kinesoft.hand import FingerDesign, HandDesign
from kinesoft.hand.tetmesh import point_triangle_distance
from kinesoft.sensing import apply_kappa, remove_kappa, resistance_from_raw_strain
from kinesoft.sim import FingerSim, SimConfig

COARSE = 8e-3


class LinearStandIn:
    """Stand-in shape estimator (until kinesoft.shape's lands here): vertices = rest + [1, e] @ W, fitted by least
    squares on a few simulator solves. predict(strain [B, F, S]) -> [B, F, N, 3] m."""

    kind = "standin-linear"

    def __init__(self, rest: np.ndarray, faces: np.ndarray, strain: np.ndarray, vertices: np.ndarray):
        self.rest_vertices, self.surface_faces = rest, faces
        self.n_sensors = strain.shape[1]
        x = np.c_[np.ones(len(strain)), strain]
        self.w = np.linalg.lstsq(x, (vertices - rest).reshape(len(strain), -1), rcond=None)[0]

    def predict(self, strain):
        s = np.asarray(strain, dtype=np.float64)
        b, f, n_s = s.shape
        x = np.c_[np.ones(b * f), s.reshape(-1, n_s)]
        return (self.rest_vertices.reshape(-1) + x @ self.w).reshape(b, f, -1, 3).astype(np.float32)


@pytest.fixture(scope="module")
def standin():
    """Stand-in estimator and its training strains [16, S] (pushes from 8 directions at two heights)."""
    sim = FingerSim(FingerDesign.moe(), config=SimConfig(element_size=COARSE))
    strains, verts = [], []
    for k in range(16):
        push = surface_push(sim.rest_vertices, sim.surface_vertices, 2 * np.pi * k / 8 + 0.3,
                            0.08 if k < 8 else 0.105, 0.5)
        st = sim.solve(pushes=[push])
        strains.append(st.sensor_strain)
        verts.append(st.vertices)
    strains = np.asarray(strains)
    return LinearStandIn(sim.rest_vertices, sim.surface_faces, strains, np.asarray(verts)), strains


def _synthetic_recording(est, strains, kappa, phi, frames=10, points=600, noise=3e-4, seed=0, held=None
                         ) -> Recording:
    """Observations made by the stand-in itself (so the planted kappa/phi are the exact optimum, up to noise)."""
    from kinesoft.shape.metrics import surface_points  # deterministic in-triangle sampling of a surface

    rng = np.random.default_rng(seed)
    hand = HandDesign.moe()
    e = np.stack([strains[(np.arange(frames) * 3 + 5 * f) % len(strains)] for f in range(3)], axis=1)  # [T, F, S]
    v = place_fingers(est.predict(e), hand.mounts, phi)
    pts = []
    for t in range(frames):
        p = surface_points(v[t], est.surface_faces, 2).reshape(-1, 3)
        p = p[rng.choice(len(p), points, replace=False)]
        pts.append(p + noise * rng.standard_normal(p.shape))
    r0 = rng.uniform(8e3, 4e4, (3, 4))
    res = resistance_from_raw_strain(remove_kappa(e, kappa), r0)
    return Recording(resistance=res, timestamps=0.1 * np.arange(frames), points=pts, extrinsics=np.eye(4), r0=r0,
                     hand=hand.to_dict(), held=held)


def test_candidate_chamfer_matches_brute_force():
    rng = np.random.default_rng(0)
    verts = rng.normal(0, 0.01, (2, 30, 3))  # [T, U, 3] (hand frame, identity placement)
    tri = rng.integers(0, 30, (40, 3))
    owner = np.zeros(30, dtype=np.int64)
    obs = rng.normal(0, 0.012, (2, 25, 3))
    ch = CandidateChamfer(obs, tri, owner, k=40)  # every triangle is a candidate: exact
    ch.refresh(verts)
    got = ch.loss(verts[None], np.eye(3)[None, None], np.zeros((1, 3)))[0]
    want = np.mean([[point_triangle_distance(np.repeat(p[None], len(tri), 0), *(verts[t][tri[:, i]] for i in range(3)))
                     .min() ** 2 for p in obs[t]] for t in range(2)])
    assert got == pytest.approx(want, rel=1e-9)
    # With few candidates the score is an upper bound of the exact one.
    few = CandidateChamfer(obs, tri, owner, k=2)
    few.refresh(verts)
    assert few.loss(verts[None], np.eye(3)[None, None], np.zeros((1, 3)))[0] >= got - 1e-15


def test_candidate_chamfer_reads_rows_in_place_and_assigns_the_nearest_finger():
    rng = np.random.default_rng(1)
    t_count, n_pts = 3, 20
    owner = np.repeat(np.arange(2), n_pts)  # two fingers, 20 scored points each
    tri = np.concatenate([rng.integers(0, n_pts, (15, 3)) + f * n_pts for f in range(2)])
    verts = rng.normal(0, 0.01, (t_count, 2 * n_pts, 3)) + np.where(owner[:, None] == 1, 0.02, 0.0)
    obs = rng.normal(0.01, 0.015, (t_count, 30, 3))
    ch = CandidateChamfer(obs, tri, owner, k=3)
    ch.refresh(verts)
    # Finger assignment: the finger owning the nearest centroid of all triangles.
    cen = verts[:, tri].mean(axis=2)  # [T, Q, 3]
    nearest = np.linalg.norm(obs[:, :, None] - cen[:, None], axis=-1).argmin(axis=2)
    np.testing.assert_array_equal(ch.obs_finger, owner[tri[nearest, 0]])
    # The scored points read in place from a larger float32 array (rows `index`) score as the gathered float64.
    cands = verts[None] + rng.normal(0, 1e-3, (4, *verts.shape))  # [L, T, U, 3]
    rot = np.broadcast_to(np.eye(3), (4, 2, 3, 3))
    trans = np.array([[0.0, 0.0, 0.0], [0.001, 0.0, 0.0]])
    index = rng.permutation(60)[: 2 * n_pts]
    big = np.zeros((4, t_count, 60, 3), np.float32)
    big[:, :, index] = cands
    want = ch.loss_per_finger(big[:, :, index].astype(np.float64), rot, trans)
    got = ch.loss_per_finger(big, rot, trans, index=index)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    np.testing.assert_allclose(got, ch.loss_per_finger(cands, rot, trans), rtol=1e-5)  # float32 round-off only
    with pytest.raises(ValueError, match="index must be"):
        ch.loss_per_finger(big, rot, trans, index=index[:-1])


class _TwoModeRig:
    """A mode-input estimator whose output depends on the mode and on the batch it is given: the output points
    move with the strains, by 1 cm in x while the servos hold; it records every batch's modes."""

    mode_input = True

    def __init__(self, n: int = 6):
        self.n, self.batches = n, []

    def predict(self, strain, held=None, rows=None):
        held = np.asarray(held, np.float32)
        self.batches.append(np.unique(held))
        v = np.asarray(strain)[:, :, :1, None] * np.arange(1, self.n + 1)[None, None, :, None] + np.zeros(3)
        v = v + 0.01 * held[:, None, None, None] * np.array([1.0, 0.0, 0.0])
        return (v if rows is None else v[:, :, np.asarray(rows)]).astype(np.float32)


def test_calibration_predicts_each_servo_mode_in_its_own_batch():
    from kinesoft.align.calibration import _Problem

    rng = np.random.default_rng(2)
    raw = rng.normal(0, 0.01, (5, 3, 4))
    held = np.array([1.0, 0.0, 0.0, 1.0, 1.0])
    rig = _TwoModeRig()
    pb = _Problem(rig, raw, np.zeros((5, 1, 3)), HandDesign.moe().mounts, None, rig.n, 2, True, held=held)
    kappa = np.exp(rng.normal(0, 0.1, (2, 3, 4, 2)))
    got = pb.predict_all(kappa)  # [L, T, F * N, 3]
    assert all(len(b) == 1 for b in rig.batches)  # never a batch of mixed modes
    strain = apply_kappa(raw[None], kappa[:, None]).astype(np.float32)  # [L, T, F, S]
    want = _TwoModeRig().predict(strain.reshape(10, 3, 4), held=np.tile(held, 2)).reshape(2, 5, -1, 3)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9)
    rows = np.array([4, 1])
    np.testing.assert_allclose(pb.predict_all(kappa, rows=rows), want.reshape(2, 5, 3, 6, 3)[:, :, :, rows]
                               .reshape(2, 5, -1, 3), rtol=1e-6, atol=1e-9)


def test_recording_and_calibration_files_round_trip(tmp_path, standin):
    est, strains = standin
    rec = _synthetic_recording(est, strains, np.ones((3, 4, 2)), np.zeros(3), frames=3, points=50)
    rec.meta["note"] = "test"
    path = rec.save(tmp_path / "rec.npz")
    back = Recording.load(path)
    np.testing.assert_array_equal(back.resistance, rec.resistance)
    assert [len(p) for p in back.points] == [50, 50, 50] and back.extrinsics.shape == (3, 4, 4)
    np.testing.assert_allclose(back.points[2], rec.points[2], atol=1e-7)
    assert back.hand_design().design_hash() == HandDesign.moe().design_hash() and back.meta["note"] == "test"
    z = dict(np.load(path))
    z["meta"] = np.array(json.dumps({**json.loads(str(z["meta"])), "format_version": 99}))
    np.savez(tmp_path / "future.npz", **z)
    with pytest.raises(RecordingError, match="format_version 99"):
        Recording.load(tmp_path / "future.npz")
    with pytest.raises(RecordingError, match=r"\[T, F, S\]"):
        Recording(resistance=np.ones((3, 4)), timestamps=[0], points=[np.zeros((1, 3))], extrinsics=np.eye(4),
                  r0=np.ones(4))

    kappa = np.random.default_rng(1).uniform(0.8, 1.2, (3, 4, 2))
    cal = Calibration(kappa=kappa, phi=np.array([0.01, -0.02, 0.03]), r0=rec.r0,
                      estimator={"design_hash": "abc", "weights_sha256": "123"}, report={"x": np.float64(1.5)})
    again = Calibration.load(cal.save(tmp_path / "cal.json"))
    np.testing.assert_array_equal(again.kappa, kappa)
    np.testing.assert_array_equal(again.phi, cal.phi)
    assert again.report["x"] == 1.5 and again.estimator["design_hash"] == "abc"
    r = np.full((2, 3, 4), 1.1) * rec.r0
    np.testing.assert_allclose(again.sensor_model().strain(r), (np.sqrt(1.1) - 1) * kappa[..., 0][None].repeat(2, 0))
    with pytest.raises(CalibrationError, match="design_hash"):
        again.check_estimator(dataclasses.make_dataclass("E", [("design_hash", str)])("other"))
    with pytest.raises(CalibrationError, match="format"):
        Calibration.from_json(json.dumps({"format": "something-else"}))


def test_calibration_recovers_planted_kappa_and_phi(standin):
    est, strains = standin
    truth = draw_truth(GapConfig(seed=4), HandDesign.moe(), np.full((3, 4), 0.08))
    rec = _synthetic_recording(est, strains, truth.kappa, truth.phi)
    assert sign_coverage(rec).min() >= 2  # every sensor sees both signs
    opts = CalibrationOptions(generations=80, points=128, frames=10, seed=0)
    cal = calibrate(rec, est, options=opts, progress=False)
    rel = np.abs(cal.kappa / truth.kappa - 1)
    assert rel.max() < 0.05, rel
    assert np.degrees(np.abs(cal.phi - truth.phi)).max() < 1.0
    r = cal.report
    assert r["ucd_final_mm"] < 0.7 * r["ucd_initial_mm"] and r["generations"] <= 80
    # Frames with invalid resistances are left out (and reported), not silently used.
    bad = rec.subset(np.arange(rec.n_frames))
    bad.resistance[3, 1, 2] = np.nan
    quick = calibrate(bad, est, options=dataclasses.replace(opts, generations=2), progress=False)
    assert quick.report["frames_with_faults"] == 1 and 3 not in quick.report["frames_used"]
    assert "finger 1 sensor 2" in quick.report["faults"][0]


def test_record_then_calibrate_on_the_virtual_hand(tmp_path, standin):
    est, _ = standin
    cfg = RecordConfig(out=tmp_path / "rec.npz", frames=10, element_size=COARSE, resolution=(212, 120),
                       progress=False, actuation_fraction=0.1)
    rep = run_record(cfg)
    rec = Recording.load(rep.path)
    assert rec.n_frames == 10 and rep.points_per_frame > 300
    assert np.all(np.diff(rec.timestamps) > 0) and rec.rest_resistance.shape[0] == 100  # 0.25 s at 400 Hz
    assert rep.coverage_min >= 1, rep.details["coverage"]  # pushes from several directions: both signs everywhere
    opts = CalibrationOptions(generations=15, points=64, frames=6)
    cal = calibrate(rec, est, options=opts, progress=False)
    assert np.all(np.isfinite(cal.kappa)) and cal.kappa.shape == (3, 4, 2)
    assert cal.report["ucd_final_mm"] <= cal.report["ucd_initial_mm"] + 1e-9
    ucd = evaluate_ucd(rec, est, cal)
    assert ucd.shape == (10,) and np.all(ucd < 0.01)  # m: the coarse stand-in is within a few mm


def test_run_calibrate_writes_json_and_png(tmp_path, standin):
    shape = pytest.importorskip("kinesoft.shape")
    if not hasattr(shape, "LinearShape") or not hasattr(shape, "ShapeSamples"):
        pytest.skip("kinesoft.shape has no LinearShape yet")
    est, strains = standin
    fd = FingerDesign.moe()
    verts = est.predict(strains[:, None])[:, 0]
    samples = shape.ShapeSamples(rest_vertices=np.array(est.rest_vertices), surface_faces=np.array(est.surface_faces),
                                 vertices=verts,
                                 sensor_strain=strains, trajectory=np.arange(len(strains)),
                                 push_force=np.zeros((len(strains), 3)), design=fd.to_dict(),
                                 design_hash=fd.design_hash())
    model = shape.LinearShape.from_samples(samples)
    model.fit(samples)
    model.save(str(tmp_path / "ckpt"))
    # the linear model takes the servo mode (mode_input, the default): a recording that does not say it fails
    # by name; these samples are all servo-held poses, and so is the recording
    assert model.mode_input
    rec = _synthetic_recording(est, strains, np.ones((3, 4, 2)), np.zeros(3), frames=4, points=100)
    with pytest.raises(CalibrationError, match="Recording.held"):
        calibrate(rec, model, options=CalibrationOptions(generations=1, points=32))
    rec = _synthetic_recording(est, strains, np.ones((3, 4, 2)), np.zeros(3), frames=4, points=100,
                               held=np.ones(4))
    rec_path = rec.save(tmp_path / "rec.npz")
    assert np.array_equal(Recording.load(rec_path).held, np.ones(4))  # the mode survives the file
    cal = run_calibrate(CalibrateConfig(recording=rec_path, estimator=tmp_path / "ckpt", out=tmp_path / "c/cal.json",
                                        options=CalibrationOptions(generations=3, points=32), progress=False))
    assert (tmp_path / "c" / "cal.json").is_file() and (tmp_path / "c" / "convergence.png").stat().st_size > 1000
    back = Calibration.load(tmp_path / "c" / "cal.json")
    assert back.estimator["design_hash"] == fd.design_hash() and back.estimator["checkpoint"].endswith("ckpt")
    assert back.estimator["weights_sha256"] == cal.estimator["weights_sha256"]
    back.check_estimator(model)
