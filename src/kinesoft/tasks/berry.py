"""Berry picking: a 10 mm berry on a stem that breaks above a pull force; crushed above a contact force limit;
success when it is off the stem and held 20 mm above its start, uncrushed."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from kinesoft.tasks.base import Outcome, at_limit, timed_out


@dataclass(frozen=True)
class BerryPickTask:
    """A berry (sphere, `radius` m, `mass` kg) hanging at `position` [3] m (world) on a stem modelled as a
    breakaway weld that lets go above `stem_break_force` N; any finger contact force above `crush_force` N
    crushes it. lift: m above the start for success; time_limit: s. Ranges (for randomise): position
    +-position_jitter m per axis, stem force in stem_range N, mass in mass_range kg.
    """

    name: str = "berry_pick"
    position: tuple[float, float, float] = (0.0, 0.0, 0.08)
    radius: float = 0.005
    mass: float = 0.004
    stem_break_force: float = 0.3
    crush_force: float = 2.0
    friction: float = 0.8
    lift: float = 0.02
    time_limit: float = 8.0
    position_jitter: float = 0.01
    stem_range: tuple[float, float] = (0.2, 0.4)
    mass_range: tuple[float, float] = (0.003, 0.006)

    def randomise(self, seed: int) -> BerryPickTask:
        """This task with pose and properties drawn from its ranges (seeded)."""
        rng = np.random.default_rng([int(seed), 0xBE2])
        j = self.position_jitter
        pos = tuple(float(p + rng.uniform(-j, j)) for p in self.position)
        return replace(self, position=pos, stem_break_force=rng.uniform(*self.stem_range),
                       mass=rng.uniform(*self.mass_range))

    def bodies(self, table_height: float = 0.0) -> list:
        """[berry (welded to its stem until pulled off)] for the World."""
        from kinesoft.world import Breakaway, FixedJoint, RigidBody, sphere_mesh

        if self.position[2] - self.radius <= table_height:
            raise ValueError(f"berry at z = {self.position[2]} m with radius {self.radius} m is in the table")
        berry = RigidBody("berry", sphere_mesh(self.radius, 1), mass=self.mass, friction=self.friction,
                          joint=FixedJoint(breakaway=Breakaway(max_force=self.stem_break_force)),
                          position=self.position)
        return [berry]

    def max_finger_force(self, world) -> float:
        """Largest contact force on the berry from one finger now, N."""
        forces = world.contact_forces()
        return max((float(np.linalg.norm(f)) for (a, b), f in forces.items()
                    if a == "berry" and b.startswith("finger")), default=0.0)

    def evaluate(self, world, peak_force: float | None = None) -> Outcome:
        """Crushed if a finger force (now, or `peak_force` N seen so far) exceeds crush_force; dropped if it fell
        below its start after coming off; success when off the stem and lift m above its start."""
        berry = world.body("berry")
        f = self.max_finger_force(world) if peak_force is None else max(peak_force, self.max_finger_force(world))
        if f > self.crush_force:
            return Outcome(True, False, f"crushed: {f:.2f} N > {self.crush_force:.2f} N")
        z = float(berry.pose()[1][2])
        if berry.broken and z < self.position[2] - 0.03:
            return Outcome(True, False, "dropped")
        if berry.broken and z >= self.position[2] + self.lift:
            return Outcome(True, True, f"picked: {1e3 * (z - self.position[2]):.0f} mm above its start")
        if at_limit(world.time, self.time_limit):
            what = "still on the stem" if not berry.broken else f"only {1e3 * (z - self.position[2]):.0f} mm up"
            return timed_out(world.time, self.time_limit, what)
        return Outcome(False, False, "in progress")
