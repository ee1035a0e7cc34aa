"""Container unlidding: a snap lid released above a pull force at its rim while the container must not slip;
success when the lid is 15 mm clear."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from kinesoft.tasks.base import Outcome, at_limit, timed_out


@dataclass(frozen=True)
class ContainerUnlidTask:
    """A free container (box, `container_half` [3] m, `container_mass` kg, table friction `friction`) at
    `position` [2] m with a lid (`lid_half` [3] m, `lid_mass` kg) snapped on: a breakaway weld that lets go above
    `snap_force` N. The container must not slip more than `max_slip` m on the table. clear: m the lid must rise
    above its start; time_limit: s. Ranges: position +-position_jitter m, snap force in snap_range N.

    snap_range is 0.6-1.3 N (it was 0.6-1.4 N): three MOE fingers, each pressed onto the 6 mm rim by a pad of
    ~1 N (what a person presses a soft finger with; ~30 mm/N at the fingertip) hold it with ~0.9 N normal force
    each at the start of the pull, but the soft fingers stretch and tilt as the wrist rises and slide off the rim.
    Measured in the world with the scripted demonstrator (pads squeezed up to 1.2 N while pulling, re-grips): a
    1.31 and a 1.34 N snap came off at the first pull, 1.35 N at the second, 1.38 N never (three pulls in 10 s).
    """

    name: str = "container_unlid"
    position: tuple[float, float] = (0.0, 0.0)
    container_half: tuple[float, float, float] = (0.035, 0.035, 0.025)
    container_mass: float = 0.15
    lid_half: tuple[float, float, float] = (0.037, 0.037, 0.003)
    lid_mass: float = 0.01
    snap_force: float = 1.0
    friction: float = 0.6
    max_slip: float = 0.01
    clear: float = 0.015
    time_limit: float = 10.0
    position_jitter: float = 0.01
    snap_range: tuple[float, float] = (0.6, 1.3)

    def randomise(self, seed: int) -> ContainerUnlidTask:
        """This task with pose and snap force drawn from its ranges (seeded)."""
        rng = np.random.default_rng([int(seed), 0xC0A])
        j = self.position_jitter
        return replace(self, position=(self.position[0] + rng.uniform(-j, j), self.position[1] + rng.uniform(-j, j)),
                       snap_force=rng.uniform(*self.snap_range))

    def bodies(self, table_height: float = 0.0) -> list:
        """[container (free, on the table), lid (welded until pulled with more than snap_force)] for the World."""
        from kinesoft.world import Breakaway, FixedJoint, RigidBody, box_mesh

        x, y = self.position
        zc = table_height + self.container_half[2] + 1e-4
        container = RigidBody("container", box_mesh(self.container_half), mass=self.container_mass,
                              position=(x, y, zc), friction=self.friction)
        # the snap holds the lid: start it clear of the container's top by more than the barrier's reach (dhat,
        # 0.2 mm by default), or the barrier between the two would push on the lid with more than snap_force and
        # pop it off by itself in the first step (it did, at 1e-4 m)
        zl = zc + self.container_half[2] + 1e-3 + self.lid_half[2]
        lid = RigidBody("lid", box_mesh(self.lid_half), mass=self.lid_mass, position=(x, y, zl),
                        joint=FixedJoint(breakaway=Breakaway(max_force=self.snap_force)), friction=self.friction)
        container.start_position = np.array([x, y, zc])
        lid.start_position = np.array([x, y, zl])
        return [container, lid]

    def evaluate(self, world) -> Outcome:
        """Fails if the container slipped more than max_slip; success when the lid is clear m above its start."""
        container, lid = world.body("container"), world.body("lid")
        slip = float(np.linalg.norm((container.pose()[1] - container.start_position)[:2]))
        if slip > self.max_slip:
            return Outcome(True, False, f"container slipped {1e3 * slip:.0f} mm > {1e3 * self.max_slip:.0f} mm")
        rise = float(lid.pose()[1][2] - lid.start_position[2])
        if lid.broken and rise >= self.clear:
            return Outcome(True, True, f"lid {1e3 * rise:.0f} mm clear")
        if at_limit(world.time, self.time_limit):
            what = "lid still snapped on" if not lid.broken else f"lid only {1e3 * rise:.0f} mm up"
            return timed_out(world.time, self.time_limit, what)
        return Outcome(False, False, "in progress")
