"""Scripted kinesthetic demonstrator of container unlidding (issue 11, section 3).

What the person does, servos released: press the three fingers OUTWARD (pad on their inner sides) so the
fingertips clear the lid's rim, lower the hand until the fingertips are level with the rim, move the pads to the
fingers' outer sides so the fingers close on the rim, and lift the wrist: the fingers' grip pulls the snap open
and carries the lid up, clear of the container. If the lid has not come off after the wrist has risen
`retry_rise` (the grip slipped), they open the hand, go back down and grip harder, nearer the fingertips.
Spread and grip forces, pad height and radius, grip height and lift speed vary from trial to trial (`self.rng`).

Geometry (MOE hand, start pose): fingers sit on a 50 mm circle at world azimuths 60, -60 and 180 deg, their
straight fingertips' inner surfaces ~41 mm from the axis. The 74 mm square lid's sides are 37 mm from its centre,
so the finger at 180 deg clears its side by ~4 mm but the two at +-60 deg overlap its rim by ~3 mm (no turn of
the wrist clears all three); a 0.3-0.4 N outward pad (~30 mm/N fingertip compliance) spreads them ~10 mm.
The pads press where the tendons can bend the fingers too (toward or away from the axis near the tip), so the
shapes are ones the shape controller can make at run time (issue 12).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kinesoft.devices.virtual import surface_push
from kinesoft.tasks.demonstrator import DemoCommand, Demonstrator, DemoView


@dataclass(frozen=True)
class ContainerDemoConfig:
    """Ranges the demonstrator draws one value from per episode (SI units).

    spread_force: N of outward pad force per finger while approaching; grip_force: N of inward pad force per
    finger; pad_height: m along the finger (finger y) of the pad centre; pad_radius: m; rim_offset: m of the
    straight fingertips' hemisphere centre below the lid's top face; descend_speed, lift_speed: m/s of the
    wrist; close_time, release_time: s the pads take to move from spreading to gripping and to let go;
    clear_margin: m beyond the task's `clear` the lid is lifted before the demonstrator is done; retry_rise: m
    of wrist rise after which a lid still snapped on means the grip slipped; retry_force_gain: factor on the grip
    force of each retry, retry_pad_step: m the pad moves toward the fingertip on each retry (up to max_pad_height
    m; nearer the contact, more of the pad's force presses on the rim); squeeze: factor the pad force grows to
    over the first squeeze_rise m of the pull (a person squeezes harder as they pull: the soft fingers stretch
    and tilt, and their grip on the rim weakens).
    No pad presses harder than max_grip_force N.
    """

    spread_force: tuple[float, float] = (0.3, 0.4)
    grip_force: tuple[float, float] = (0.9, 1.0)
    pad_height: tuple[float, float] = (0.106, 0.11)
    pad_radius: tuple[float, float] = (0.010, 0.014)
    rim_offset: tuple[float, float] = (0.009, 0.011)
    descend_speed: tuple[float, float] = (0.04, 0.06)
    lift_speed: tuple[float, float] = (0.03, 0.045)
    close_time: float = 0.3
    release_time: float = 0.2
    clear_margin: float = 0.005
    retry_rise: float = 0.03
    retry_force_gain: float = 1.15
    retry_pad_step: float = 0.003
    max_pad_height: float = 0.112
    squeeze: float = 1.2
    squeeze_rise: float = 0.008
    max_grip_force: float = 1.2


class ContainerUnlidDemonstrator(Demonstrator):
    """Spread the fingers, lower them around the lid's rim, close them on it and lift the lid off its snap.

    Phases: spread -> descend -> close -> lift -> done, with (open -> descend -> close -> lift) retries when the
    grip slips. The pad command is a signed fraction: -1 full outward spread, +1 full inward grip (up to
    `squeeze` while pulling).
    """

    config = ContainerDemoConfig()

    def __init__(self, task, **kw):
        super().__init__(task, **kw)
        c, r = self.config, self.rng
        self.spread_force = float(r.uniform(*c.spread_force))
        self.grip_force = float(r.uniform(*c.grip_force))
        self.pad_height = float(r.uniform(*c.pad_height))
        self.pad_radius = float(r.uniform(*c.pad_radius))
        self.rim_offset = float(r.uniform(*c.rim_offset))
        self.descend_speed = float(r.uniform(*c.descend_speed))
        self.lift_speed = float(r.uniform(*c.lift_speed))
        self.tip_depth = self.tip_below_wrist()  # fingertips below the wrist, m
        # the tip hemisphere's radius from the mesh
        tip = self.fingers[0].vertices
        near_tip = tip[tip[:, 1] > tip[:, 1].max() - 0.02]
        self.tip_radius = float(np.max(np.hypot(near_tip[:, 0], near_tip[:, 2])))
        self.phase = "spread"
        self.pad = 0.0  # signed pad fraction: < 0 spreading (outward), > 0 gripping (inward)
        self.wrist = self.start_wrist.copy()
        self.lift_start_z = 0.0
        self.retries = 0
        self.lid_z0: float | None = None

    # ---- geometry --------------------------------------------------------------------------------------------
    def grip_wrist_z(self, view: DemoView) -> float:
        """Wrist height m at which the straight fingertips' hemisphere centres sit rim_offset below the lid top."""
        lid_top = float(view.object_poses["lid"][2, 3]) + self.task.lid_half[2]
        apex = lid_top - self.rim_offset - self.tip_radius
        return apex + self.tip_depth

    def pushes(self, pad: float) -> tuple:
        """Each finger's pad push for the signed pad fraction (see the class doc); none at 0."""
        if pad == 0:
            return self.no_pushes()
        out = []
        for f, fr in enumerate(self.fingers):
            a = self.inward_azimuth(f)
            if pad > 0:  # on the outer side, pressing toward the axis
                p = surface_push(fr.vertices, fr.surface, azimuth=a + math.pi, height=self.pad_height,
                                 force=min(self.config.max_grip_force, pad * self.grip_force),
                                 radius=self.pad_radius)
            else:  # on the inner side, pressing away from it
                p = surface_push(fr.vertices, fr.surface, azimuth=a, height=self.pad_height,
                                 force=-pad * self.spread_force, radius=self.pad_radius)
            out.append((p,))
        return tuple(out)

    # ---- one frame -------------------------------------------------------------------------------------------
    def command(self, view: DemoView) -> DemoCommand:
        dt = view.frame_dt
        c = self.config
        if self.lid_z0 is None:  # where the lid sits snapped on, seen once
            self.lid_z0 = float(view.object_poses["lid"][2, 3])
        free = bool(view.broken.get("lid", False))
        z = float(self.wrist[2, 3])
        done = False

        if self.phase == "spread":
            self.pad = max(-1.0, self.pad - dt / c.close_time)
            if self.pad <= -1.0:
                self.phase = "descend"
        elif self.phase == "descend":
            target = self.grip_wrist_z(view)
            z = max(target, z - self.descend_speed * dt)
            if z <= target + 1e-9:
                self.phase = "close"
        elif self.phase == "close":
            self.pad = min(1.0, self.pad + 2.0 * dt / c.close_time)
            if self.pad >= 1.0:
                self.phase, self.lift_start_z = "lift", z
        elif self.phase == "lift":
            z += self.lift_speed * dt
            self.pad = 1.0 + (c.squeeze - 1.0) * min(1.0, (z - self.lift_start_z) / c.squeeze_rise)
            if free and self.lid_rise(view) >= self.task.clear + c.clear_margin:
                done = True
            elif not free and z - self.lift_start_z >= c.retry_rise:
                self.phase = "open"
        elif self.phase == "open":
            self.pad = max(-1.0, self.pad - 2.0 * dt / c.release_time)
            if self.pad <= -1.0:
                self.retries += 1
                self.grip_force = min(c.max_grip_force, self.grip_force * c.retry_force_gain)
                self.pad_height = min(c.max_pad_height, self.pad_height + c.retry_pad_step)
                self.phase = "descend"

        self.wrist = self.start_wrist.copy()
        self.wrist[2, 3] = z
        return DemoCommand(wrist=self.wrist.copy(), pushes=self.pushes(self.pad), done=done)

    def lid_rise(self, view: DemoView) -> float:
        """m the lid's centre has risen above where it was first seen."""
        return float(view.object_poses["lid"][2, 3]) - self.lid_z0
