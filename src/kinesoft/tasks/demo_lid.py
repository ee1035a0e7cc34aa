"""Scripted kinesthetic demonstrator of lid flicking (issue 11, section 3).

What the person does, servos released (one policy frame = 0.1 s):

1. approach: turn the wrist about the vertical so the finger nearest the lid's front faces it squarely and carry
   that fingertip over a point clear in front of the lid's lip (wrist height unchanged);
2. descend: lower the hand until that fingertip's centre is just below the lip's underside (the other two fingers
   come down outside the container, behind and beside it);
3. move in: slide the fingertip in under the lip, almost touching the container's front face;
4. lift: press the finger's outer side with the fingertip pad (toward the container, so the tip stays under the
   lip) and raise the wrist: the tip lifts the lip and breaks the lid out of its detent;
5. arc: once the lid is a few degrees open, carry the fingertip along the arc the lid's front edge sweeps about
   the hinge, a little ahead of the lid (`lead`), so the pressed finger keeps pushing the lid's underside up and
   back until it is past the task's open angle.

The demonstrator sees the lid's true pose (a person sees the lid) and the task's geometry; it never reads the
hand's hidden gap. The wrist targets use the rigid finger (mount) geometry: the finger's compliance under the pad
and the lid is what sets the contact force, as a person's soft finger would. Trial-to-trial variation (`self.rng`):
phase durations, lift speed, pad force/height/radius, how far under the lip and where along it the tip goes, the
arc's lead.

Measured on the default task (coarse 8 mm world mesh, world dt 0.05 s): the lid opens in about 2 s of sim time;
the finger-lid contact force stays below ~1 N.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kinesoft.devices.virtual import surface_push
from kinesoft.sim.loads import Push
from kinesoft.tasks.demonstrator import DemoCommand, Demonstrator, DemoView
from kinesoft.world.bodies import rotvec_matrix
from kinesoft.world.world import interpolate_pose


def rot_z(angle: float) -> np.ndarray:
    """[3, 3] rotation by `angle` rad about world z."""
    return rotvec_matrix([0.0, 0.0, angle])


def wrap_angle(a: float) -> float:
    """a rad wrapped to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


def tip_geometry(rest_vertices: np.ndarray, surface: np.ndarray) -> tuple[float, float]:
    """(y m of the fingertip hemisphere's centre in the finger frame, its radius m) from a finger's rest
    vertices [N, 3] m and surface indices [Ns]: the radius is the largest distance from the finger axis within
    12 mm of the apex, the centre that far below the apex (MOE: 0.114 m, 8.75 mm)."""
    pts = np.asarray(rest_vertices)[np.asarray(surface)]
    apex = float(pts[:, 1].max())
    band = pts[:, 1] > apex - 0.012
    radius = float(np.hypot(pts[band, 0], pts[band, 2]).max())
    return apex - radius, radius


def draw(rng: np.random.Generator, span: tuple[float, float]) -> float:
    """One value uniform in span (lo, hi)."""
    return float(rng.uniform(*span))


@dataclass(frozen=True)
class LidFlickDemoConfig:
    """How the lid-flick demonstrator moves; (lo, hi) pairs are ranges drawn once per episode. SI units.

    approach_time, descend_time, move_in_time: s of phases 1-3. clear_front: m between the fingertip and the
    lip's front edge during the descent. standoff: m between the fingertip and the container's front face under
    the lip. below_lip: m from the lip's underside down to the fingertip's centre when it moves in (just under
    the tip's radius, so the tip touches the lip as soon as it lifts). along_edge: m the fingertip sits off the
    lid's centre line along the front edge (more than ~4 mm brings a side fingertip within 1 mm of the container's
    back corner). press_force: N of the pad on the finger's outer side (toward the
    container); press_height: m finger y of the pad's centre (tip region); pad_radius: m. lift_speed: m/s of
    phase 4. lift_max: m of lift after which phase 4 stops rising (the lid did not catch). lean_in: m the tip moves
    toward the container per m of lift in phase 4. switch_angle: rad of
    lid opening that starts the arc. lead: rad the fingertip's target runs ahead of the lid on the arc.
    under: m the fingertip's target sits behind the lid's front edge (under the lid) on the arc. press_in: m the
    target sits inside the lid's underside (the finger's compliance makes that a push). arc_limit: rad, largest
    arc target. max_step: m, largest wrist move per frame on the arc.
    """

    approach_time: tuple[float, float] = (0.3, 0.4)
    descend_time: tuple[float, float] = (0.3, 0.4)
    move_in_time: float = 0.2
    clear_front: float = 0.003
    standoff: tuple[float, float] = (0.0003, 0.001)
    below_lip: tuple[float, float] = (0.0098, 0.0108)
    along_edge: tuple[float, float] = (-0.003, 0.003)
    press_force: tuple[float, float] = (0.6, 0.8)
    press_height: tuple[float, float] = (0.095, 0.105)
    pad_radius: tuple[float, float] = (0.010, 0.014)
    lift_speed: tuple[float, float] = (0.04, 0.05)
    lift_max: float = 0.04
    lean_in: float = 0.5
    switch_angle: float = math.radians(8.0)
    lead: tuple[float, float] = (math.radians(12.0), math.radians(18.0))
    under: tuple[float, float] = (0.002, 0.004)
    press_in: tuple[float, float] = (0.002, 0.004)
    arc_limit: float = math.radians(100.0)
    max_step: float = 0.008


class LidFlickDemonstrator(Demonstrator):
    """Opens a `LidFlickTask` lid with one fingertip under its lip (see the module doc for the phases).

    task: the episode's LidFlickTask (its position, yaw, container size, lid thickness and lip); other arguments
    as `Demonstrator`. `config` (class attribute) holds the ranges; `finger` is the finger that lifts the lid.
    """

    config = LidFlickDemoConfig()

    def __init__(self, task, **kw):
        super().__init__(task, **kw)
        c, rng = self.config, self.rng
        self.t_approach = draw(rng, c.approach_time)
        self.t_descend = draw(rng, c.descend_time)
        self.standoff = draw(rng, c.standoff)
        self.below = draw(rng, c.below_lip)
        self.along = draw(rng, c.along_edge)
        self.force = draw(rng, c.press_force)
        self.height = draw(rng, c.press_height)
        self.pad = draw(rng, c.pad_radius)
        self.lift_speed = draw(rng, c.lift_speed)
        self.lead = draw(rng, c.lead)
        self.under = draw(rng, c.under)
        self.press_in = draw(rng, c.press_in)
        self.tip_y, self.tip_r = tip_geometry(self.fingers[0].vertices, self.fingers[0].surface)

        # the container frame (x along the hinge, -y the lid's front, z up), origin at the container's centre
        hx, hy, hz = task.container_half
        self.rot = rot_z(task.yaw)
        self.centre = np.array([*task.position, hz + 1e-4])
        self.lid_bottom = hz + 1e-4  # container frame z of the lid's underside (the task's 0.1 mm gap)
        self.pivot = np.array([0.0, hy, hz + 1e-4 + task.lid_thickness / 2])  # hinge line at the back edge
        self.length = 2 * hy + task.lip  # hinge to the lip's front edge, m

        # the finger nearest the lid's front, and the wrist turned about z so it faces the front squarely
        front = self.rot @ np.array([0.0, -1.0, 0.0])
        start_r = self.start_wrist[:3, :3]
        azimuths = [math.atan2(p[1], p[0]) for p in (start_r @ m[:3, 3] for m in self.mounts)]
        turn = [wrap_angle(math.atan2(front[1], front[0]) - a) for a in azimuths]
        self.finger = int(np.argmin(np.abs(turn)))
        self.rotation = rot_z(turn[self.finger]) @ start_r
        m = self.mounts[self.finger]
        self.tip_offset = self.rotation @ (m[:3, :3] @ np.array([0.0, self.tip_y, 0.0]) + m[:3, 3])  # wrist -> tip

        # fingertip-centre waypoints (world): above and in front of the lip, below it, in under it
        z_low = self.lid_bottom - self.below
        self.tip_low = self.to_world([self.along, -(hy + task.lip + self.tip_r + c.clear_front), z_low])
        self.tip_high = self.tip_low.copy()
        self.tip_high[2] = float(self.start_wrist[2, 3]) + self.tip_offset[2]
        self.tip_under = self.to_world([self.along, -(hy + self.tip_r + self.standoff), z_low])
        self.phase = "approach"
        self.lift_start: float | None = None

    # ---- geometry ----------------------------------------------------------------------------------------
    def to_world(self, p) -> np.ndarray:
        """A container-frame point [3] m in the world."""
        return self.centre + self.rot @ np.asarray(p, float)

    def wrist_for_tip(self, tip: np.ndarray) -> np.ndarray:
        """[4, 4] wrist pose (turned) that puts the lifting finger's rigid tip centre at `tip` [3] m."""
        pose = np.eye(4)
        pose[:3, :3] = self.rotation
        pose[:3, 3] = np.asarray(tip, float) - self.tip_offset
        return pose

    def arc_target(self, theta: float) -> np.ndarray:
        """[3] m world: the fingertip centre's target under the lid's front edge with the lid open theta rad."""
        rel = np.array([self.along, -self.length + self.under,
                        -self.task.lid_thickness / 2 - self.tip_r + self.press_in])  # from the hinge, lid shut
        return self.to_world(self.pivot + rotvec_matrix([-theta, 0.0, 0.0]) @ rel)  # opening: about -x

    def lid_angle(self, view: DemoView) -> float:
        """How far the lid is open, rad, from its pose (a person sees it): its y axis tilts down by theta."""
        y = self.rot.T @ np.asarray(view.object_poses["lid"])[:3, 1]
        return math.atan2(-y[2], y[1])

    def pad_push(self) -> Push:
        """The pad on the lifting finger's outer side, pressing it toward the hand's axis (the container)."""
        rest = self.fingers[self.finger]
        return surface_push(rest.vertices, rest.surface, azimuth=self.inward_azimuth(self.finger) + math.pi,
                            height=self.height, force=self.force, radius=self.pad)

    # ---- the frame's command -----------------------------------------------------------------------------
    def command(self, view: DemoView) -> DemoCommand:
        c = self.config
        t_end = view.time + 0.1  # targets are for the end of the frame
        t1 = self.t_approach
        t2 = t1 + self.t_descend
        t3 = t2 + c.move_in_time
        theta = self.lid_angle(view)
        pushes = [() for _ in self.fingers]
        if t_end <= t1 + 1e-9:
            self.phase = "approach"
            wrist = interpolate_pose(self.start_wrist, self.wrist_for_tip(self.tip_high), t_end / t1)
        elif t_end <= t2 + 1e-9:
            self.phase = "descend"
            s = (t_end - t1) / self.t_descend
            wrist = self.wrist_for_tip(self.tip_high + s * (self.tip_low - self.tip_high))
        elif t_end <= t3 + 1e-9:
            self.phase = "move in"
            s = (t_end - t2) / c.move_in_time
            wrist = self.wrist_for_tip(self.tip_low + s * (self.tip_under - self.tip_low))
        else:
            pushes[self.finger] = (self.pad_push(),)
            if self.phase != "arc" and theta >= c.switch_angle:
                self.phase = "arc"
            if self.phase != "arc":
                if self.lift_start is None:
                    self.phase, self.lift_start = "lift", view.time
                dz = min(c.lift_max, self.lift_speed * max(0.0, t_end - self.lift_start - 0.1))
                # rising, the tip also leans in toward the container so the lid's weight cannot push it out
                back = self.rot @ np.array([0.0, c.lean_in * dz, dz])
                wrist = self.wrist_for_tip(self.tip_under + back)
            else:
                goal = self.arc_target(min(theta + self.lead, c.arc_limit)) - self.tip_offset
                now = np.asarray(view.wrist)[:3, 3]
                step = goal - now
                n = float(np.linalg.norm(step))
                if n > c.max_step:
                    step *= c.max_step / n
                wrist = self.wrist_for_tip(now + step + self.tip_offset)
        return DemoCommand(wrist=wrist, pushes=tuple(pushes), done=theta >= self.task.open_angle)
