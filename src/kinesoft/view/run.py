"""`kinesoft view`: serve the live view of a hand (virtual MOE hand by default) until Ctrl-C or --duration.

On the virtual hand a scripted demonstrator slowly presses the fingers (so there is something to see); on a real
hand a person does. The page shows the estimated meshes coloured by strain (or by the workspace feedback with
--colour-by reach), the camera cloud, sensor health and servo state.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
from tyro.conf import OmitArgPrefixes

from kinesoft.view.session import SessionSpec


@dataclass
class ViewConfig:
    """Serve the live browser view of the hand (estimated finger meshes, camera cloud, sensors, servos)."""

    session: Annotated[SessionSpec, OmitArgPrefixes] = field(default_factory=SessionSpec)
    """Hand, estimator, calibration, rates (flags without a prefix: --config hand.toml, --estimator, ...)."""
    host: str = "127.0.0.1"
    """Address to serve on (0.0.0.0: reachable from other machines)."""
    port: int = 8080
    duration: float | None = None
    """Stop after this much hand time [s] (None: until Ctrl-C)."""
    colour_by: str = "strain"
    """Finger colours: strain | reach (green/amber/red distance to the tendon-reachable shapes)."""
    demonstrator: bool = True
    """Virtual hand: a scripted demonstrator presses the fingers."""
    seed: int = 0


def run_view(cfg: ViewConfig) -> dict[str, Any]:
    """Serve the view; returns a summary (frames shown, seconds)."""
    from kinesoft.control.track import single_thread
    from kinesoft.view.live import ViewStatus, require_viser
    from kinesoft.view.session import make_view, open_session
    from kinesoft.view.teach import TeacherConfig, VirtualTeacher, reachable_for

    require_viser()
    t_wall = time.perf_counter()
    frames = 0
    with single_thread(), open_session(cfg.session) as s:
        reach = reachable_for(s.estimator, cfg.session.estimator)
        view = make_view(s, host=cfg.host, port=cfg.port, colour_by=cfg.colour_by)
        print(f"kinesoft view: {view.url} ({'virtual' if s.virtual else 'real'} hand; Ctrl-C to stop)", flush=True)
        teacher = None
        if s.virtual and cfg.demonstrator:
            teacher = VirtualTeacher(s.hand, TeacherConfig(duration=6.0), seed=cfg.seed)
        t0, w0 = s.clock.now(), time.perf_counter()
        try:
            while cfg.duration is None or s.clock.now() - t0 < cfg.duration:
                if teacher is not None:
                    teacher.apply((s.clock.now() - t0) % teacher.cfg.duration)
                fr = s.read_frame()
                r = reach.assess(fr.vertices) if reach is not None else None
                view.update(fr.vertices, strain=fr.strain, points=fr.points,
                            status=ViewStatus(time_s=fr.timestamp, sensor_bad=np.isnan(fr.strain), reach=r))
                view.events()  # no recording here: buttons are ignored
                frames += 1
                if s.virtual:  # show the simulated hand at real speed, not as fast as the FEM runs
                    time.sleep(max(0.0, (s.clock.now() - t0) - (time.perf_counter() - w0)))
        finally:
            view.close()
    return {"frames": frames, "wall_s": time.perf_counter() - t_wall}
