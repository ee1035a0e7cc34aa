"""Bottle unscrewing: a cap on a screw joint with thread friction, released after one turn; success when the cap
is free and lifted 10 mm."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from kinesoft.tasks.base import Outcome, at_limit, timed_out


@dataclass(frozen=True)
class BottleUnscrewTask:
    """A fixed bottle (cylinder, `bottle_radius`, `bottle_half_height` m) at `position` [2] m on the table and a
    cap (`cap_radius`, `cap_half_height` m, `cap_mass` kg) on a screw joint about the bottle axis (`pitch` m per
    turn; unscrewing = counter-clockwise seen from above, the cap rises) with thread friction modelled as viscous
    damping `thread_damping` N m s/rad; it comes off after `turns` turns. lift: m above its start for success;
    time_limit: s. Ranges (for randomise): position +-position_jitter m, damping in damping_range.
    """

    name: str = "bottle_unscrew"
    position: tuple[float, float] = (0.0, 0.0)
    bottle_radius: float = 0.02
    bottle_half_height: float = 0.04
    cap_radius: float = 0.022
    cap_half_height: float = 0.006
    cap_mass: float = 0.01
    pitch: float = 0.003
    turns: float = 1.0
    thread_damping: float = 2e-4
    friction: float = 0.8
    lift: float = 0.01
    time_limit: float = 12.0
    position_jitter: float = 0.01
    damping_range: tuple[float, float] = (1e-4, 4e-4)

    def randomise(self, seed: int) -> BottleUnscrewTask:
        """This task with pose and thread friction drawn from its ranges (seeded)."""
        rng = np.random.default_rng([int(seed), 0xB07])
        j = self.position_jitter
        return replace(self, position=(self.position[0] + rng.uniform(-j, j), self.position[1] + rng.uniform(-j, j)),
                       thread_damping=rng.uniform(*self.damping_range))

    def bodies(self, table_height: float = 0.0) -> list:
        """[bottle (fixed), cap (screw joint, released after `turns` turns)] for the World."""
        from kinesoft.world import FixedJoint, RigidBody, ScrewJoint, cylinder_mesh

        x, y = self.position
        zb = table_height + self.bottle_half_height + 1e-4
        bottle = RigidBody("bottle", cylinder_mesh(self.bottle_radius, self.bottle_half_height, 16), density=800.0,
                           joint=FixedJoint(), position=(x, y, zb), friction=self.friction)
        # the thread carries the cap: start it clear of the bottle's rim by more than the barrier's reach (dhat),
        # or the barrier would press it on the rim and friction would lock the thread
        zc = zb + self.bottle_half_height + 1e-3 + self.cap_half_height
        screw = ScrewJoint(axis=(0.0, 0.0, 1.0), pivot=(x, y, 0.0), pitch=self.pitch,
                           release_angle=2 * math.pi * self.turns, damping=self.thread_damping)
        cap = RigidBody("cap", cylinder_mesh(self.cap_radius, self.cap_half_height, 16), mass=self.cap_mass,
                        joint=screw, position=(x, y, zc), friction=self.friction)
        cap.start_height = zc
        return [bottle, cap]

    def evaluate(self, world) -> Outcome:
        """Success once the cap is off its thread and lift m above its start; fails at time_limit or if dropped."""
        cap = world.body("cap")
        z0 = getattr(cap, "start_height", None)
        z = float(cap.pose()[1][2])
        rise = z - (z0 if z0 is not None else z)
        if cap.broken and rise >= self.lift:
            return Outcome(True, True, f"cap off and lifted {1e3 * rise:.0f} mm")
        if cap.broken and rise < -0.02:
            return Outcome(True, False, "dropped")
        if at_limit(world.time, self.time_limit):
            turns = 0.0 if cap.broken else cap.joint.theta / (2 * math.pi)
            what = f"cap off, {1e3 * rise:.0f} mm up" if cap.broken else f"cap turned {turns:.2f} of {self.turns}"
            return timed_out(world.time, self.time_limit, what)
        return Outcome(False, False, "in progress")
