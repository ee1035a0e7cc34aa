"""Lid flicking: a hinged lid held shut by a detent; success when the lid is past 60 degrees."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from kinesoft.tasks.base import Outcome, at_limit, timed_out


@dataclass(frozen=True)
class LidFlickTask:
    """A box (the container, fixed) with a lid on a hinge along its back edge, held by a detent.

    position: [2] m, container centre on the table (x, y); yaw: rad about world z (the hinge direction);
    container_half: [3] m half extents; lid_thickness: m; lip: m the lid's front edge overhangs the container's
    front face (the thumb tab of a flip-top lid); lid_mass: kg; detent_torque: N m that opens it;
    hinge_damping: N m s/rad; friction: Coulomb coefficient of the lid; open_angle: rad for success;
    time_limit: s. Ranges (for randomise): position +-position_jitter m, yaw +-yaw_jitter rad, detent torque
    in detent_range N m, lid mass in mass_range kg.

    Why the lip: a lid flush with the container's front face can only be lifted by friction on its 4 mm front
    face. Measured with the released MOE fingertip pressed on that face by a 0.5 N pad push: 0.2-0.3 N of normal
    force, so at mu 0.6 at most ~0.2 N of lift, against the 0.17-0.38 N the detent and the lid's weight need at
    its front edge (60 mm from the hinge); and a finger pointing down cannot get under any overhang (its own
    body is above its tip). Flip-top lids carry an overhanging lip (thumb tab) for exactly this: the demonstrator
    points a finger at the container and slips its tip under the lip. The fingertip (8.75 mm radius) stops 10-11
    mm short of the container's face, so a 14 mm lip leaves 3-4 mm of lip over the tip's centre.
    """

    name: str = "lid_flick"
    position: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0
    container_half: tuple[float, float, float] = (0.03, 0.03, 0.02)
    lid_thickness: float = 0.004
    lip: float = 0.014
    lid_mass: float = 0.02
    detent_torque: float = 0.01
    hinge_damping: float = 2e-4
    friction: float = 0.6
    open_angle: float = math.radians(60.0)
    time_limit: float = 8.0
    position_jitter: float = 0.01
    yaw_jitter: float = math.radians(15.0)
    detent_range: tuple[float, float] = (0.006, 0.014)
    mass_range: tuple[float, float] = (0.015, 0.03)

    def randomise(self, seed: int) -> LidFlickTask:
        """This task with pose and properties drawn from its ranges (seeded: the same seed, the same episode)."""
        rng = np.random.default_rng([int(seed), 0x11D])
        j = self.position_jitter
        return replace(self, position=(self.position[0] + rng.uniform(-j, j), self.position[1] + rng.uniform(-j, j)),
                       yaw=self.yaw + rng.uniform(-self.yaw_jitter, self.yaw_jitter),
                       detent_torque=rng.uniform(*self.detent_range), lid_mass=rng.uniform(*self.mass_range))

    def bodies(self, table_height: float = 0.0) -> list:
        """[container (fixed), lid (hinge + detent, opening upward about the back edge)] for the World."""
        from kinesoft.world import Detent, FixedJoint, HingeJoint, RigidBody, box_mesh
        from kinesoft.world.bodies import rotvec_matrix

        hx, hy, hz = self.container_half
        rot = rotvec_matrix([0.0, 0.0, self.yaw])
        centre = np.array([*self.position, table_height + hz + 1e-4])
        container = RigidBody("container", box_mesh(self.container_half), density=800.0, joint=FixedJoint(),
                              rotation=rot, position=centre, friction=self.friction)
        gap = 1e-4
        lid_centre = centre + [0.0, 0.0, hz + gap + self.lid_thickness / 2] + rot @ np.array([0.0, -self.lip / 2, 0])
        back = lid_centre + rot @ np.array([0.0, hy + self.lip / 2, 0.0])
        # opening lifts the front edge (-y): positive rotation about -x of the container frame
        hinge = HingeJoint(axis=tuple(rot @ np.array([-1.0, 0.0, 0.0])), pivot=tuple(back),
                           detent=Detent(torque=self.detent_torque), limits=(0.0, math.radians(150.0)),
                           damping=self.hinge_damping)
        lid = RigidBody("lid", box_mesh([hx, hy + self.lip / 2, self.lid_thickness / 2]), mass=self.lid_mass,
                        joint=hinge, rotation=rot, position=lid_centre, friction=self.friction)
        return [container, lid]

    def lid_angle(self, world) -> float:
        """Lid opening angle, rad (0 shut)."""
        return float(world.body("lid").joint.theta)

    def evaluate(self, world) -> Outcome:
        """Success once the lid is past open_angle; fails at time_limit (or if the lid came off its hinge)."""
        lid = world.body("lid")
        if lid.broken:
            return Outcome(True, False, "lid torn off its hinge")
        ang = self.lid_angle(world)
        if ang >= self.open_angle:
            return Outcome(True, True, f"lid opened to {math.degrees(ang):.0f} deg")
        if at_limit(world.time, self.time_limit):
            return timed_out(world.time, self.time_limit, f"lid at {math.degrees(ang):.0f} deg "
                                                          f"< {math.degrees(self.open_angle):.0f} deg")
        return Outcome(False, False, f"in progress: lid at {math.degrees(ang):.0f} deg")
