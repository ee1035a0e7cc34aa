"""Scripted kinesthetic demonstrator of bottle unscrewing (issue 11, section 3).

What the person does, servos released: lower the hand until the fingertips surround the cap, press the three
fingers inward near their tips with a broad pad so they close on the cap, turn the wrist counter-clockwise (seen
from above) about the cap's axis, rising with the thread's pitch, and, when the wrist has turned as far as they
like in one grip, let go, turn back and grip again. Once the cap comes off its thread (they see it lift free) they
lift the hand with the cap held. Grip force, grip height, turning speed, turn per grip and lift speed vary from
trial to trial (`self.rng`).

The pads press where the tendons can also bend the fingers (toward the axis, near the tip, y 0.07-0.11 m), so
the finger shapes of a demonstration are ones the shape controller can make at run time (issue 12).

Geometry (MOE hand, start pose fingers down): the inner surfaces of the straight fingertips lie ~41 mm from the
hand axis and the cap's radius is 22 mm, so a pad of ~0.65 N closes a finger onto the cap (finger compliance
~30 mm/N at the tip) and the rest of the push becomes grip force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kinesoft.devices.virtual import surface_push
from kinesoft.tasks.demonstrator import DemoCommand, Demonstrator, DemoView


@dataclass(frozen=True)
class BottleDemoConfig:
    """Ranges the demonstrator draws one value from per episode (SI units).

    grip_force: N of pad force per finger; pad_height: m along the finger (finger y) of the pad centre (104-110
    mm. With the servos released 4 strains cannot tell where a push lands and the estimate is about the mean
    over the estimator's training prior of push heights, unbiased near 78 mm: here the grip is over-stated by
    3.5-3.7 mm with a perfect calibration, at 75-82 mm by 1.2-1.3 mm, and replays of the low pads' estimates
    unscrew and lift the cap. Yet policies trained on 75-82 mm demonstrations unscrewed it on none of 13
    held-out trials, so the pads stay here; session 13, `scripts/pad_push_gap.py`);
    pad_radius: m; grip_depth: m the straight fingertips' lowest point goes below the cap's top face (25-27 mm:
    the bent tips hold the cap's side over its lower half. At 8-11 mm they pressed on the cap's top edge, which
    pushed the cap down and tilted it out of the grip once it came free. At 15-18 mm the demonstrations
    succeeded, but the same shapes made by the tendons (the shape controller replaying them, true shapes
    included) rode over the cap's top edge or did not turn it off its thread; at 25-27 mm the replayed true
    shapes unscrew the cap and lift it, session 12); descend_speed, lift_speed: m/s of the wrist (the lift slow,
    as one lifts a cap just freed); turn_speed: rad/s of the wrist about the cap axis; turn_per_grip: rad the
    wrist turns in one grip before re-gripping (more than the cap's turn: one grip does it unless the cap slips);
    return_speed: rad/s turning back with the fingers open; lift: m the hand rises with the cap once it is off
    the thread; press_time, release_time: s the pad takes to close on the cap and to let go; settle_time: s the
    hand holds still, gripping, between the cap coming free and the lift. Off (0) by default: a still, closed
    hand then also follows the press, so what a policy sees need not say whether to turn or to lift (the
    policies trained with 0.5 s lifted soon after closing, session 12). Without it the replayed true shapes
    hold the freed cap through the lift all the same.

    No `after_success` field: the episode ends when the cap is 10 mm up. Policies trained on such
    demonstrations held the cap 6-8 mm up on 3 of 13 trials and stopped there (session 12); with a 0.6 s lift
    past success (`Demonstrator.after_success`, 6-9 mm more) they unscrewed it on none of their trials, the
    turn failing earlier (session 13).
    """

    grip_force: tuple[float, float] = (0.9, 1.0)
    pad_height: tuple[float, float] = (0.104, 0.11)
    pad_radius: tuple[float, float] = (0.010, 0.014)
    grip_depth: tuple[float, float] = (0.025, 0.027)
    descend_speed: tuple[float, float] = (0.04, 0.06)
    turn_speed: tuple[float, float] = (4.0, 5.0)
    turn_per_grip: tuple[float, float] = (2.3 * math.pi, 2.6 * math.pi)
    return_speed: tuple[float, float] = (5.0, 6.0)
    lift_speed: tuple[float, float] = (0.01, 0.015)
    lift: float = 0.02
    press_time: float = 0.3
    release_time: float = 0.2
    settle_time: float = 0.0


def rotation_z(angle: float) -> np.ndarray:
    """[3, 3] rotation by angle rad about world +z."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class BottleUnscrewDemonstrator(Demonstrator):
    """Grip the cap with three pads, turn the wrist about the cap axis (re-gripping as needed), lift it off.

    Phases: descend -> press -> turn -> (release -> turn back -> press -> turn)* -> settle -> lift -> done (no
    settle when settle_time is 0). The wrist target of each frame moves at the episode's drawn speeds; pushes ramp
    over press_time / release_time.
    """

    config = BottleDemoConfig()

    def __init__(self, task, **kw):
        super().__init__(task, **kw)
        c, r = self.config, self.rng
        self.grip_force = float(r.uniform(*c.grip_force))
        self.pad_height = float(r.uniform(*c.pad_height))
        self.pad_radius = float(r.uniform(*c.pad_radius))
        self.grip_depth = float(r.uniform(*c.grip_depth))
        self.descend_speed = float(r.uniform(*c.descend_speed))
        self.turn_speed = float(r.uniform(*c.turn_speed))
        self.turn_per_grip = float(r.uniform(*c.turn_per_grip))
        self.return_speed = float(r.uniform(*c.return_speed))
        self.lift_speed = float(r.uniform(*c.lift_speed))
        self.tip_depth = self.tip_below_wrist()  # fingertips below the wrist, m
        self.phase = "descend"
        self.phase_start = 0.0
        self.wrist = self.start_wrist.copy()
        self.angle = 0.0  # rad the wrist has turned about the cap axis from the start orientation
        self.grip_angle = 0.0  # wrist angle when the current grip closed
        self.pad = 0.0  # pad force fraction 0..1 (ramps)
        self.lift_start_z = 0.0
        self.axis_xy: np.ndarray | None = None

    # ---- geometry --------------------------------------------------------------------------------------------
    def grip_wrist_z(self, view: DemoView) -> float:
        """Wrist height m at which the straight fingertips reach grip_depth below the cap's top face."""
        cap_top = float(view.object_poses["cap"][2, 3]) + self.task.cap_half_height
        return cap_top - self.grip_depth + self.tip_depth

    def pose_at(self, axis_xy: np.ndarray, angle: float, z: float) -> np.ndarray:
        """[4, 4] wrist turned `angle` rad about the vertical axis through axis_xy [2] m, at height z m."""
        pose = np.eye(4)
        rz = rotation_z(angle)
        pose[:3, :3] = rz @ self.start_wrist[:3, :3]
        offset = rz[:2, :2] @ (self.start_wrist[:2, 3] - axis_xy)
        pose[:2, 3] = axis_xy + offset
        pose[2, 3] = z
        return pose

    def pushes(self, scale: float) -> tuple:
        """One inward pad push per finger at `scale` of grip_force (none at scale 0)."""
        if scale <= 0:
            return self.no_pushes()
        return tuple((surface_push(fr.vertices, fr.surface, azimuth=self.inward_azimuth(f) + math.pi,
                                   height=self.pad_height, force=scale * self.grip_force,
                                   radius=self.pad_radius),)
                     for f, fr in enumerate(self.fingers))

    def set_phase(self, name: str, t: float) -> None:
        self.phase, self.phase_start = name, t

    # ---- one frame -------------------------------------------------------------------------------------------
    def command(self, view: DemoView) -> DemoCommand:
        t = float(view.time)
        dt = view.frame_dt
        c = self.config
        if self.axis_xy is None:  # the cap's axis (its thread is fixed to the bottle), seen once
            self.axis_xy = np.asarray(view.object_poses["cap"][:2, 3], float).copy()
        free = bool(view.broken.get("cap", False))
        z = float(self.wrist[2, 3])
        done = False

        if self.phase == "descend":
            target = self.grip_wrist_z(view)
            z = max(target, z - self.descend_speed * dt)
            if z <= target + 1e-9:
                self.set_phase("press", t + dt)
        elif self.phase == "press":
            self.pad = min(1.0, self.pad + dt / c.press_time)
            if self.pad >= 1.0:
                self.grip_angle = self.angle
                self.set_phase("turn", t + dt)
        elif self.phase == "turn":
            if free:
                self.lift_start_z = z
                self.set_phase("settle" if c.settle_time > 0 else "lift", t)
            else:
                step = self.turn_speed * dt
                self.angle += step
                z += self.task.pitch / (2 * math.pi) * step  # rise with the thread
                if self.angle - self.grip_angle >= self.turn_per_grip:
                    self.set_phase("release", t + dt)
        elif self.phase == "release":
            self.pad = max(0.0, self.pad - dt / c.release_time)
            if self.pad <= 0.0:
                self.set_phase("return", t + dt)
        elif self.phase == "return":
            self.angle = max(self.grip_angle, self.angle - self.return_speed * dt)
            # back down to the cap's current grip height (it rose with the thread)
            z = max(self.grip_wrist_z(view), z - self.descend_speed * dt)
            if self.angle <= self.grip_angle + 1e-9:
                self.angle = self.grip_angle
                self.set_phase("press", t + dt)
        elif self.phase == "settle" and t - self.phase_start >= c.settle_time:
            self.set_phase("lift", t)
        if self.phase == "lift":
            z += self.lift_speed * dt
            if z - self.lift_start_z >= c.lift:
                done = True

        self.wrist = self.pose_at(self.axis_xy, self.angle, z)
        return DemoCommand(wrist=self.wrist.copy(), pushes=self.pushes(self.pad), done=done)
