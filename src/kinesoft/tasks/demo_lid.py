"""Scripted kinesthetic demonstrator of lid flicking (issue 11, section 3).

A fingertip cannot lift a lid from above (a finger pointing down has nothing but its tip below its body, and the
tip meets the lip's front face, pushing it back and down: measured) and its body cannot get under the lid's lip
either. So the person turns the hand to point the fingers at the container (12 degrees below the horizontal, so
the finger's 29 mm base flange clears the table), slips one fingertip under the lip, and then opens the lid with
the hand "riding" on it: the hand turns about the hinge line with the lid, a little ahead of it, while the
fingertip pad presses that finger up into the lip. What the person does, servos released (one policy frame =
0.1 s):

1. forward: carry the hand (fingers still down, above the scene) to a point in front of the container, 40 mm higher;
2. turn: turn it in place until the fingers point at the container's front, the lifting finger lowest (the
   other two sit 75 mm above it, either side of the lid);
3. descend: lower it until the lifting fingertip is just under the lip's height, 40 mm in front of it;
4. insert: slide the fingertip in under the lip, stopping short of the container's front face;
5. open: press the lifting finger's underside with the fingertip pad (up, toward the hand's axis) and turn the
   hand about the hinge line, `lead` ahead of the lid as it is seen (the lid and the hand turn together, so
   the fingertip stays under the lip and the other fingers clear of the lid), until the lid is open.

The demonstrator sees the lid's true pose (a person sees the lid) and the task's geometry; it never reads the
hand's hidden gap. Wrist targets use the nominal rigid finger geometry; the finger's compliance under the pad
and the lid sets the contact force, as a person's soft fingers do. Trial-to-trial variation (`self.rng`):
phase durations, how far under the lip and where along it the fingertip goes, the pad's force, height and
radius, the lead and the opening rate.

Measured (scripts/demo_success.py, seeds 0-19, coarse 8 mm world mesh, world dt 0.05 s): 20/20 opened (61-65
deg), 2.5-2.9 s of sim time (mean 2.7 s), 63-125 s wall per episode on a 2-core machine at load 13-19.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kinesoft.devices.virtual import surface_push
from kinesoft.sim.loads import Push
from kinesoft.tasks.demonstrator import DemoCommand, Demonstrator, DemoView
from kinesoft.world.bodies import matrix_rotvec, rotvec_matrix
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

    forward_time, turn_time, descend_time, insert_time: s of phases 1-4. rise: m the hand rises in phase 1.
    pitch: rad the fingers point below the horizontal once turned.
    front_clear: m from the lip's front edge to the fingertip's centre before the insert. face_gap: m the
    fingertip's apex stops short of the container's front face. under_clear: m between the fingertip's top and
    the lip's underside during the insert. along_edge: m the fingertip sits off the lid's centre line.
    press_force: N of the pad on the lifting finger's underside; press_height: m finger y of the pad's centre
    (tip region); pad_radius: m. press_in: m the fingertip's target sits above its insert height, in the lid
    frame (the finger's compliance turns it into a lift). lead: rad the hand turns ahead of the lid;
    open_rate: rad/s, fastest turn of the hand; open_limit: rad, largest turn.
    """

    forward_time: tuple[float, float] = (0.4, 0.5)
    turn_time: tuple[float, float] = (0.3, 0.4)
    descend_time: tuple[float, float] = (0.3, 0.4)
    insert_time: tuple[float, float] = (0.25, 0.35)
    rise: float = 0.04
    pitch: float = math.radians(12.0)
    front_clear: float = 0.04
    face_gap: tuple[float, float] = (0.001, 0.002)
    under_clear: tuple[float, float] = (0.002, 0.003)
    along_edge: tuple[float, float] = (-0.004, 0.004)
    press_force: tuple[float, float] = (0.3, 0.5)
    press_height: tuple[float, float] = (0.095, 0.105)
    pad_radius: tuple[float, float] = (0.010, 0.014)
    press_in: tuple[float, float] = (0.001, 0.002)
    lead: tuple[float, float] = (math.radians(8.0), math.radians(14.0))
    open_rate: tuple[float, float] = (math.radians(40.0), math.radians(55.0))
    open_limit: float = math.radians(95.0)


class LidFlickDemonstrator(Demonstrator):
    """Opens a `LidFlickTask` lid with one fingertip under its lip (see the module doc for the phases).

    task: the episode's LidFlickTask (position, yaw, container size, lid thickness, lip); other arguments as
    `Demonstrator`. `config` (class attribute) holds the ranges; `finger` is the lifting finger; `phase` the
    current phase; `turned` rad the hand's turn about the hinge so far.
    """

    config = LidFlickDemoConfig()

    def __init__(self, task, **kw):
        super().__init__(task, **kw)
        c, rng = self.config, self.rng
        self.t_forward = draw(rng, c.forward_time)
        self.t_turn = draw(rng, c.turn_time)
        self.t_descend = draw(rng, c.descend_time)
        self.t_insert = draw(rng, c.insert_time)
        self.face_gap = draw(rng, c.face_gap)
        self.under_clear = draw(rng, c.under_clear)
        self.along = draw(rng, c.along_edge)
        self.force = draw(rng, c.press_force)
        self.height = draw(rng, c.press_height)
        self.pad = draw(rng, c.pad_radius)
        self.press_in = draw(rng, c.press_in)
        self.lead = draw(rng, c.lead)
        self.open_rate = draw(rng, c.open_rate)
        self.tip_y, self.tip_r = tip_geometry(self.fingers[0].vertices, self.fingers[0].surface)

        # the container frame: x along the hinge, y toward the hinge (the lid's front is -y), z up; origin at the
        # container's centre
        hx, hy, hz = task.container_half
        self.rot = rot_z(task.yaw)
        self.centre = np.array([*task.position, hz + 1e-4])
        lid_bottom = hz + 1e-4  # the lid's underside (the task's 0.1 mm gap), container frame z
        self.pivot = self.to_world([0.0, hy, lid_bottom + task.lid_thickness / 2])  # the hinge line (world)
        self.hinge_axis = self.rot @ np.array([-1.0, 0.0, 0.0])  # opening turns the lid about it

        # the hand turned to point its fingers at the container (hand +z -> container +y), finger f lowest,
        # the finger chosen is the one needing the least turn from the start pose
        # pitched `pitch` rad tip-down, so the finger's 29 mm flange at its base clears the table
        b = c.pitch
        back = self.rot @ np.array([0.0, math.cos(b), -math.sin(b)])
        down = self.rot @ np.array([0.0, -math.sin(b), -math.cos(b)])
        world_basis = np.column_stack([np.cross(back, down), down, back])
        best = None
        for f, m in enumerate(self.mounts):
            radial = np.array([m[0, 3], m[1, 3], 0.0]) / math.hypot(m[0, 3], m[1, 3])
            hand_basis = np.column_stack([np.cross([0.0, 0.0, 1.0], radial), radial, [0.0, 0.0, 1.0]])
            r = world_basis @ hand_basis.T
            angle = float(np.linalg.norm(matrix_rotvec(r @ self.start_wrist[:3, :3].T)))
            if best is None or angle < best[0]:
                best = (angle, f, r)
        _, self.finger, self.rotation = best
        m = self.mounts[self.finger]
        self.tip_offset = self.rotation @ (m[:3, :3] @ np.array([0.0, self.tip_y, 0.0]) + m[:3, 3])  # wrist -> tip

        # the lifting fingertip's centre at the insert: short of the container's face, just under the lip
        z_tip = lid_bottom - self.tip_r - self.under_clear
        tip_in = self.to_world([self.along, -(hy + self.tip_r + self.face_gap), z_tip])
        tip_out = self.to_world([self.along, -(hy + task.lip + self.tip_r + c.front_clear), z_tip])
        self.insert = self.wrist_pose(tip_in - self.tip_offset)
        self.pre_insert = self.wrist_pose(tip_out - self.tip_offset)
        self.high_turned = self.pre_insert.copy()
        self.high_turned[2, 3] = float(self.start_wrist[2, 3]) + c.rise
        self.forward = self.high_turned.copy()
        self.forward[:3, :3] = self.start_wrist[:3, :3]
        self.phase = "forward"
        self.turned = 0.0

    # ---- geometry ----------------------------------------------------------------------------------------
    def to_world(self, p) -> np.ndarray:
        """A container-frame point [3] m in the world."""
        return self.centre + self.rot @ np.asarray(p, float)

    def wrist_pose(self, position: np.ndarray) -> np.ndarray:
        """[4, 4] the turned hand (fingers at the container) with its origin at `position` [3] m."""
        pose = np.eye(4)
        pose[:3, :3] = self.rotation
        pose[:3, 3] = position
        return pose

    def riding_pose(self, turn: float) -> np.ndarray:
        """[4, 4] the wrist riding on the lid: the insert pose lifted press_in in the lid's frame, turned `turn`
        rad about the hinge line."""
        lifted = self.insert.copy()
        lifted[2, 3] += self.press_in
        r = rotvec_matrix(self.hinge_axis * turn)
        out = np.eye(4)
        out[:3, :3] = r @ lifted[:3, :3]
        out[:3, 3] = self.pivot + r @ (lifted[:3, 3] - self.pivot)
        return out

    def lid_angle(self, view: DemoView) -> float:
        """How far the lid is open, rad, from its pose (a person sees it): its y axis tilts down by theta."""
        y = self.rot.T @ np.asarray(view.object_poses["lid"])[:3, 1]
        return math.atan2(-y[2], y[1])

    def pad_push(self) -> Push:
        """The pad on the lifting finger's underside (its outer side), pressing it up toward the hand's axis."""
        rest = self.fingers[self.finger]
        return surface_push(rest.vertices, rest.surface, azimuth=self.inward_azimuth(self.finger) + math.pi,
                            height=self.height, force=self.force, radius=self.pad)

    # ---- the frame's command -----------------------------------------------------------------------------
    def command(self, view: DemoView) -> DemoCommand:
        c = self.config
        dt = view.frame_dt  # one frame
        t_end = view.time + dt  # targets are for the end of the frame
        ends = np.cumsum([self.t_forward, self.t_turn, self.t_descend, self.t_insert])
        legs = [(self.start_wrist, self.forward), (self.forward, self.high_turned),
                (self.high_turned, self.pre_insert), (self.pre_insert, self.insert)]
        names = ["forward", "turn", "descend", "insert"]
        theta = self.lid_angle(view)
        pushes = [() for _ in self.fingers]
        for k, end in enumerate(ends):
            if t_end <= end + 1e-9:
                start = 0.0 if k == 0 else ends[k - 1]
                self.phase = names[k]
                wrist = interpolate_pose(*legs[k], (t_end - start) / (end - start))
                return DemoCommand(wrist=wrist, pushes=tuple(pushes))
        self.phase = "open"
        pushes[self.finger] = (self.pad_push(),)
        goal = min(theta + self.lead, c.open_limit)
        self.turned = float(np.clip(goal, self.turned - self.open_rate * dt, self.turned + self.open_rate * dt))
        return DemoCommand(wrist=self.riding_pose(self.turned), pushes=tuple(pushes),
                           done=theta >= self.task.open_angle)
