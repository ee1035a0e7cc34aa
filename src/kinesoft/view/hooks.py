"""The live view attached to other commands: `kinesoft calibrate --view` and `kinesoft track --view`.

calibrate: every CMA-ES generation, one recording frame (cycling through them) is shown with the search mean's
kappa and phi: the estimated meshes settle onto the camera cloud as the calibration converges.
track: after the replay, the reference (wireframe targets) and each controller's achieved shapes are played back
at real speed, so a person can see where tracking falls short.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np


def _mounts4(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """[F, 4, 4] from rotations [F, 3, 3] and translations [F, 3] m."""
    m = np.tile(np.eye(4), (len(rotation), 1, 1))
    m[:, :3, :3] = rotation
    m[:, :3, 3] = translation
    return m


def view_for_estimator(estimator: Any, mounts: np.ndarray, *, host: str, port: int, title: str):
    """A LiveView of `estimator`'s mesh (needs viser), without recording buttons."""
    from kinesoft.hand import HandDesign
    from kinesoft.view.live import LiveView

    return LiveView(np.asarray(estimator.surface_faces.cpu().numpy()), mounts,
                    rest_vertices=estimator.rest_vertices.cpu().numpy(),
                    sensor_paths_rest=HandDesign.moe().fingers[0].sensors, host=host, port=port, title=title,
                    recording_controls=False)


def calibration_view(recording: Any, estimator: Any, hand: Any, fit_phi: bool, *, host: str = "127.0.0.1",
                     port: int = 8080) -> tuple[Any, Callable[[int, np.ndarray, float], None]]:
    """(view, callback) for `kinesoft.align.calibrate(callback=...)`: callback(generation, mean x, best loss)."""
    from kinesoft.align.chamfer import mount_transforms
    from kinesoft.control.feedback import estimate_frame
    from kinesoft.sensing import SensorModel
    from kinesoft.view.live import ViewStatus

    f_count, s_count = recording.resistance.shape[1:]
    rot, trans = mount_transforms(hand.mounts, np.zeros(f_count))
    view = view_for_estimator(estimator, _mounts4(rot, trans), host=host, port=port, title="kinesoft calibrate")
    print(f"calibration view: {view.url}", flush=True)
    per = 2 * s_count + int(fit_phi)

    def callback(gen: int, mean: np.ndarray, loss: float) -> None:
        x = np.asarray(mean, float).reshape(f_count, per)
        kappa = np.exp(x[:, : 2 * s_count]).reshape(f_count, s_count, 2)
        phi = x[:, -1] if fit_phi else np.zeros(f_count)
        r, t = mount_transforms(hand.mounts, phi)
        view.mounts = _mounts4(r, t)
        i = gen % len(recording.resistance)
        strain = SensorModel(r0=recording.r0, kappa=kappa).strain(recording.resistance[i])
        rec_held = getattr(recording, "held", None)  # [T] servo mode, when the recording says it
        held = 1.0 if rec_held is None else float(rec_held[i])
        v = estimate_frame(estimator, np.nan_to_num(strain), held)
        view.update(v, strain=strain, points=recording.points[i],
                    status=ViewStatus(time_s=float(recording.timestamps[i]),
                                      note=f"generation {gen}: loss {loss:.4g}; frame {i}; "
                                           f"phi {np.round(np.degrees(phi), 2).tolist()} deg"))

    return view, callback


def play_tracking(session: Any, results: dict[str, Any], *, host: str = "127.0.0.1", port: int = 8080,
                  speed: float = 1.0) -> None:
    """Play back a tracking session (`kinesoft.control.track`): targets (the estimated reference) as
    wireframes, each controller's achieved true shapes as meshes when they are on the estimator's mesh."""
    from kinesoft.data.demos import mount_matrix
    from kinesoft.hand import HandDesign
    from kinesoft.view.live import ViewStatus

    est = session.estimator
    view = view_for_estimator(est, np.stack([mount_matrix(m) for m in HandDesign.moe().mounts]), host=host,
                              port=port, title="kinesoft track")
    print(f"tracking view: {view.url} (playing back; Ctrl-C to stop)", flush=True)
    ref = session.reference
    try:
        for name, res in results.items():
            same_mesh = res.achieved is not None and res.achieved.shape[2] == est.n_vertices
            w0 = time.perf_counter()
            for k, t in enumerate(res.log.t):
                shown = res.achieved[k] if same_mesh else ref.shape_at(float(t))
                err = "" if res.error is None else f"; error {np.round(res.error[k], 2).tolist()} mm"
                view.update(shown, targets=ref.shape_at(float(t)),
                            status=ViewStatus(time_s=float(t), servo_angles=res.log.command[k], servo_released=False,
                                              note=f"{name} controller{err}" + ("" if same_mesh else
                                                                                " (targets only: other mesh)")))
                time.sleep(max(0.0, float(t) / speed - (time.perf_counter() - w0)))
    finally:
        view.close()
