"""`LiveView`: a viser web page showing the hand as the estimator sees it.

    view = LiveView(faces, mounts, rest_vertices=rest, sensor_paths_rest=design.sensors, port=8080)
    view.update(vertices, strain=strain, points=cloud, targets=None, status=ViewStatus(...))
    for event in view.events(): ...          # "start", "stop", "discard" (the recording buttons)

Scene (hand frame, m): the F estimated finger meshes (estimator output in finger frames, placed by `mounts`)
coloured by strain (the sensors' strains spread over the surface, `kinesoft.viz.surface_strain_field`) or by
the workspace-feedback level (green / amber / red), target shapes as wireframes while tracking, and the camera
cloud. Panel: sensor health, servo state, reachability per finger with a warning, recording state and buttons.

viser is an optional dependency (extra `view`); constructing a LiveView without it raises ImportError saying
how to install it. Nothing here knows about the simulator.
"""

from __future__ import annotations

import io
import queue
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from kinesoft.control.reachability import LEVEL_RGB, ReachResult

INSTALL_HINT = ("the live view needs viser, the optional 'view' extra: pip install 'kinesoft[view]' "
                "(or pip install viser)")
EVENTS = ("start", "stop", "discard")


def require_viser():
    """The viser module, or ImportError with the install command."""
    try:
        import viser
    except ImportError as e:
        raise ImportError(INSTALL_HINT) from e
    return viser


@dataclass
class ViewStatus:
    """What the panel shows besides the scene.

    time_s: hand clock. sensor_bad: [F, S] bool (True: a faulty reading) or None. servo_angles: [F, J] rad
    commanded (None or NaN while released). servo_released: bool. recording: a line about the recording
    (e.g. "episode 3: 42 frames") or "". reach: per-finger reachability (kinesoft.control.reachability) or None.
    warning: an extra line shown in red, or None. note: free text.
    """

    time_s: float = 0.0
    sensor_bad: np.ndarray | None = None
    servo_angles: np.ndarray | None = None
    servo_released: bool = True
    recording: str = ""
    reach: ReachResult | None = None
    warning: str | None = None
    note: str = ""


def strain_colours(strain: np.ndarray, scale: float) -> np.ndarray:
    """RGB [N, 3] uint8 for per-vertex strain [N]: blue (compression) - white - red (stretch), +-scale."""
    import matplotlib

    x = np.clip(0.5 + 0.5 * np.nan_to_num(np.asarray(strain, float)) / scale, 0.0, 1.0)
    return (255 * np.asarray(matplotlib.colormaps["coolwarm"](x))[:, :3]).astype(np.uint8)


def homogeneous(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Points [..., 3] through a [4, 4] transform."""
    t = np.asarray(transform, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ t[:3, :3].T + t[:3, 3]


class LiveView:
    """A viser server showing F finger meshes, targets, a point cloud and a status panel.

    faces: [K, 3] surface triangles of the estimator's mesh; mounts: [F, 4, 4] finger -> hand (m);
    rest_vertices: [N, 3] m (with sensor_paths_rest, per sensor a [P_s, 3] m rest polyline in the finger frame,
    they spread the sensors' strains over the surface; without them a finger shows its mean strain).
    host/port: where to serve (port 0: any free port). colour_by: "strain" or "reach" (the feedback level when
    a status carries one). strain_scale: the strain at full colour. recording_controls: show the buttons.
    on_event: called with "start" / "stop" / "discard" from viser's thread (events() queues them too).
    """

    def __init__(self, faces: np.ndarray, mounts: np.ndarray, *, rest_vertices: np.ndarray | None = None,
                 sensor_paths_rest: Sequence[np.ndarray] | None = None, host: str = "127.0.0.1", port: int = 8080,
                 title: str = "kinesoft", colour_by: str = "strain", strain_scale: float = 0.03,
                 recording_controls: bool = True, on_event: Callable[[str], None] | None = None):
        viser = require_viser()
        if colour_by not in ("strain", "reach"):
            raise ValueError(f"colour_by must be 'strain' or 'reach', got {colour_by!r}")
        self.faces = np.asarray(faces, dtype=np.int64)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must be [K, 3], got {self.faces.shape}")
        self.mounts = np.asarray(mounts, dtype=np.float64)
        if self.mounts.ndim != 3 or self.mounts.shape[1:] != (4, 4):
            raise ValueError(f"mounts must be [F, 4, 4], got {self.mounts.shape}")
        self.n_fingers = len(self.mounts)
        self.colour_by = colour_by
        self.strain_scale = float(strain_scale)
        self._field = None
        if rest_vertices is not None and sensor_paths_rest:
            self._field = _StrainField(np.asarray(rest_vertices, float), sensor_paths_rest)
        self._events: queue.Queue[str] = queue.Queue()
        self._on_event = on_event
        if port == 0:
            port = free_port(host)
        self.server = viser.ViserServer(host=host, port=port, label=title, verbose=False)
        self.host, self.port = host, int(port)
        sc = self.server.scene
        self.server.initial_camera.position = (0.22, -0.26, 0.22)
        self.server.initial_camera.look_at = (0.0, 0.0, 0.06)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        sc.set_up_direction("+z")
        sc.add_grid("/ground", width=0.3, height=0.3, cell_size=0.01, section_size=0.05, position=(0.0, 0.0, 0.0))
        self.fingers: list[Any] = [None] * self.n_fingers
        """Scene handles of the finger meshes (None until the first update)."""
        self.targets: list[Any] = [None] * self.n_fingers
        self.cloud: Any = None
        g = self.server.gui
        self._md_reach = g.add_markdown("**Workspace**: waiting for a shape")
        self._md_sensors = g.add_markdown("**Sensors**: -")
        self._md_servos = g.add_markdown("**Servos**: -")
        self._md_rec = g.add_markdown("**Recording**: idle")
        self.buttons: dict[str, Any] = {}
        if recording_controls:
            for name, colour in zip(EVENTS, ("green", "blue", "red"), strict=True):
                b = g.add_button(name.capitalize() + (" episode" if name != "stop" else ""), color=colour)
                b.on_click(lambda _e, name=name: self._emit(name))
                self.buttons[name] = b
        self.frames_shown = 0

    # -- public -----------------------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    @property
    def n_clients(self) -> int:
        """Browsers connected now."""
        return len(self.server.get_clients())

    def events(self) -> list[str]:
        """Button presses since the last call, oldest first."""
        out = []
        while True:
            try:
                out.append(self._events.get_nowait())
            except queue.Empty:
                return out

    def update(self, vertices: np.ndarray, strain: np.ndarray | None = None, points: np.ndarray | None = None,
               targets: np.ndarray | None = None, status: ViewStatus | None = None) -> None:
        """Show a frame. vertices: [F, N, 3] m, finger frames (a NaN finger is hidden: a faulty reading);
        strain: [F, S] (-); points: [P, 3] m hand frame (NaN rows skipped); targets: [F, N, 3] m finger frames
        or None (hidden); status: the panel."""
        v = np.asarray(vertices, dtype=np.float64)
        if v.ndim != 3 or v.shape[0] != self.n_fingers or v.shape[2] != 3:
            raise ValueError(f"vertices must be [F, N, 3] with F = {self.n_fingers}, got shape {v.shape}")
        if self.faces.size and self.faces.max() >= v.shape[1]:
            raise ValueError(f"vertices have {v.shape[1]} per finger but faces index vertex {self.faces.max()}")
        reach = status.reach if status is not None else None
        with self.server.atomic():
            for f in range(self.n_fingers):
                ok = bool(np.isfinite(v[f]).all())
                colours = self._colours(f, strain, reach)
                if ok:
                    self._show_finger(f, homogeneous(v[f], self.mounts[f]), colours)
                elif self.fingers[f] is not None:
                    self.fingers[f].visible = False
                self._show_target(f, None if targets is None else np.asarray(targets)[f])
            if points is not None:
                self._show_points(np.asarray(points, dtype=np.float64))
            if status is not None:
                self._show_status(status)
        self.frames_shown += 1

    def notify(self, title: str, body: str) -> None:
        """A toast in every connected browser (e.g. the "finger out of reach" warning)."""
        for c in self.server.get_clients().values():
            c.add_notification(title=title, body=body, auto_close_seconds=3.0, color="red")

    def close(self) -> None:
        self.server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------------------------
    def _emit(self, name: str) -> None:
        self._events.put(name)
        if self._on_event is not None:
            self._on_event(name)

    def _colours(self, f: int, strain: np.ndarray | None, reach: ReachResult | None) -> np.ndarray:
        n = int(self.faces.max()) + 1 if self.faces.size else 0
        if self.colour_by == "reach" and reach is not None:
            return np.tile(np.asarray(LEVEL_RGB[int(reach.level[f])], np.uint8), (n, 1))
        if strain is None:
            return np.tile(np.array([90, 200, 255], np.uint8), (n, 1))
        e = np.asarray(strain, dtype=np.float64)[f]
        per_vertex = self._field(e) if self._field is not None else np.full(n, np.nanmean(e))
        return strain_colours(per_vertex, self.strain_scale)

    def _show_finger(self, f: int, vh: np.ndarray, colours: np.ndarray) -> None:
        import trimesh

        mesh = trimesh.Trimesh(vertices=vh, faces=self.faces, vertex_colors=colours[: len(vh)], process=False)
        buf = io.BytesIO()
        mesh.export(buf, file_type="glb")
        if self.fingers[f] is None:
            self.fingers[f] = self.server.scene.add_glb(f"/finger{f}", glb_data=buf.getvalue())
        else:
            self.fingers[f].glb_data = buf.getvalue()
            self.fingers[f].visible = True

    def _show_target(self, f: int, target: np.ndarray | None) -> None:
        if target is None or not np.isfinite(target).all():
            if self.targets[f] is not None:
                self.targets[f].visible = False
            return
        vh = homogeneous(target, self.mounts[f]).astype(np.float32)
        if self.targets[f] is None:
            self.targets[f] = self.server.scene.add_mesh_simple(f"/target{f}", vh, self.faces.astype(np.uint32),
                                                                color=(40, 40, 40), wireframe=True)
        else:
            self.targets[f].vertices = vh
            self.targets[f].visible = True

    def _show_points(self, p: np.ndarray) -> None:
        p = p[np.isfinite(p).all(axis=1)].astype(np.float32)
        colours = np.tile(np.array([[60, 60, 60]], np.uint8), (len(p), 1))
        if self.cloud is None:
            self.cloud = self.server.scene.add_point_cloud("/cloud", p, colours, point_size=0.0015)
        else:
            self.cloud.points = p
            self.cloud.colors = colours

    def _show_status(self, s: ViewStatus) -> None:
        if s.reach is not None:
            rows = []
            for f, (d, lab) in enumerate(zip(s.reach.distance, s.reach.labels(), strict=True)):
                txt = "--" if not np.isfinite(d) else f"{1e3 * d:.1f} mm"
                rows.append(f"finger {f}: **{lab}** ({txt})")
            warn = s.reach.worst >= 2
            head = "**Workspace** (distance to the tendon-reachable shapes)"
            self._md_reach.content = head + "  \n" + "  \n".join(rows) + (
                "  \n**Warning: a finger is outside what the tendons can reach, ease off.**" if warn else "")
        elif s.warning:
            self._md_reach.content = f"**Warning**: {s.warning}"
        if s.sensor_bad is not None:
            bad = np.argwhere(np.asarray(s.sensor_bad, bool))
            self._md_sensors.content = "**Sensors**: all readings valid" if len(bad) == 0 else (
                "**Sensors**: faulty " + ", ".join(f"finger {a} sensor {b}" for a, b in bad))
        if s.servo_released or s.servo_angles is None:
            self._md_servos.content = f"**Servos**: released (kinesthetic)  \nt = {s.time_s:.2f} s"
        else:
            a = np.degrees(np.asarray(s.servo_angles, float))
            self._md_servos.content = "**Servos** (deg): " + "; ".join(
                f"f{f} " + ", ".join(f"{x:+.0f}" for x in row) for f, row in enumerate(a)) + f"  \nt = {s.time_s:.2f} s"
        self._md_rec.content = f"**Recording**: {s.recording or 'idle'}" + (f"  \n{s.note}" if s.note else "")


class _StrainField:
    """Per-vertex strain spread from the sensors (kinesoft.viz.surface_strain_field's weights, computed once)."""

    def __init__(self, rest_vertices: np.ndarray, sensor_paths_rest: Sequence[np.ndarray]):
        from kinesoft.viz import surface_strain_field

        s = len(sensor_paths_rest)
        # The field is linear in the strains: its response to each unit strain gives the [N, S] weights.
        self.weights = np.stack([surface_strain_field(rest_vertices, sensor_paths_rest, np.eye(s)[k])
                                 for k in range(s)], axis=1)

    def __call__(self, strain: np.ndarray) -> np.ndarray:
        return self.weights @ np.nan_to_num(np.asarray(strain, float))


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on host now."""
    import socket

    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
