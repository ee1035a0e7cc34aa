"""Scripted kinesthetic demonstrator of berry picking (issue 11, section 3).

What the person does, servos released (one policy frame = 0.1 s):

1. descend: lower the hand, centred over the berry, until the fingertips' centres are `below` under the berry's
   centre (the fingers bending inward raise their tips by several mm, so closed they cradle the berry from
   below its equator instead of squeezing over its top);
2. close: press every finger's outer side with the fingertip pad, raising each pad's force step by step until
   that finger feels `grip` N on the berry (a person feels the berry through the fingers: DemoView's contact
   forces), easing off a finger that presses more than twice that (the crush limit is 2 N);
3. lift: once all three fingers hold the berry, raise the wrist at `lift_speed`, still adjusting the pads;
   the stem breaks under the pull and the berry comes up in the fingers until the task sees it 20 mm up.

Why the pads press harder than a light touch: the MOE fingertips sit 50 mm from the hand's axis, so closing on a
10 mm berry takes ~36 mm of tip travel. Measured on the released coarse world finger: 31 mm of tip travel per N
at y = 0.1 m in free air, and with the berry in the way a 1.8 N pad leaves only ~0.1 N on the berry (the rest
holds the finger's own bend). So the pads ramp up to whatever gives `grip` on the berry (about 2-2.5 N),
bounded by `max_push`. The shape is an inward bend of each finger, but not one the tendons can make (below).

Trial-to-trial variation (`self.rng`): descent time and depth, the pads' ramp rate, target grip, height and
radius, the lift speed.

The hollow finger (the default since session 9) bends 1.3-1.4x further per N than the solid one it was first tuned
on, so the pads now ramp at 1.5-1.8 N/s (was 3.0-3.5) and the tips go 11-13 mm under the berry's centre (was
9-12). With the old settings the hollow fingertips snapped onto the berry, broke the stem at the first touch and
squeezed the berry out over their tips (7 of seeds 0-8 dropped it); a deeper descent alone (13-16 mm) still
dropped 6 of 18, a higher grip (0.5-0.6 N) 3 of 4.

Measured (seeds 0-19, coarse 8 mm world mesh, world dt 0.05 s): hollow finger, these settings: 19/20 picked
(20-23 mm up; seed 17 dropped), 3-9 s wall per episode on one core. Solid finger, the earlier settings
(scripts/demo_success.py): 20/20 picked (20-24 mm up), 1.7-2.0 s of sim time (mean 1.78 s); the berry's
contact forces seen stayed at 0.4-0.6 N per finger (crush limit 2 N).

What a policy can replay of these demonstrations on the solid finger (scripts/policy_diagnose.py replay /
feasibility: the recorded actions through PolicyRunner and the 100 Hz shape controller, servos held): nothing,
with the design's 1.5 rad servo range (no tendon command brings a finger surface within 10 mm of the hand axis;
the pads bring it to 2-6 mm): the replayed tips stall 5-9 mm short and never touch the berry. With the range
widened to 2.5 rad the tendon-bent fingers, matching the pad-bent shapes' mean displacement, curl their tips
higher and meet above the berry; demonstrations descending 17-20 mm under the berry's centre instead replayed to
a pick (seed 100: 23 mm up, 1.3-1.9 N summed grip), but this demonstrator then succeeded on only 4 of seeds 0-6
(the others timed out without all three fingers feeling `grip`), so `below` stayed at 9-12 mm until the hand's
range is settled (not re-measured on the hollow finger).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kinesoft.devices.virtual import surface_push
from kinesoft.tasks.demo_lid import draw, tip_geometry
from kinesoft.tasks.demonstrator import DemoCommand, Demonstrator, DemoView


@dataclass(frozen=True)
class BerryPickDemoConfig:
    """How the berry-pick demonstrator moves; (lo, hi) pairs are ranges drawn once per episode. SI units.

    descend_time: s of the descent. below: m the (rest) fingertip centres go under the berry's centre.
    close_rate: N/s a pad's force rises while its finger feels less than `grip` N on the berry; max_push: N,
    largest pad force. press_height: m finger y of the pads' centres (tip region); pad_radius: m.
    lift_speed: m/s of the lift; lift_delay: s between all three fingers holding and the lift starting.
    search_after: s after the descent at which a demonstrator whose fingers do not all hold the berry yet starts
    raising the wrist at search_speed m/s (the closed fingertips come up under the berry until each feels `grip`),
    as a person who went too deep would; None: never (the wrist waits at the bottom, as recorded so far).
    """

    descend_time: tuple[float, float] = (0.4, 0.5)
    below: tuple[float, float] = (0.011, 0.013)
    close_rate: tuple[float, float] = (1.5, 1.8)
    grip: tuple[float, float] = (0.3, 0.4)
    max_push: float = 3.0
    press_height: tuple[float, float] = (0.098, 0.106)
    pad_radius: tuple[float, float] = (0.011, 0.014)
    lift_speed: tuple[float, float] = (0.03, 0.04)
    lift_delay: float = 0.1
    search_after: float | None = None
    search_speed: float = 0.01


class BerryPickDemonstrator(Demonstrator):
    """Picks a `BerryPickTask` berry with all three fingertips (see the module doc for the phases).

    task: the episode's BerryPickTask (the berry's position); other arguments as `Demonstrator`. `push` [F] N is
    the current pad force per finger; `held_at` the time s all three fingers first held the berry (None before).
    """

    config = BerryPickDemoConfig()

    def __init__(self, task, **kw):
        super().__init__(task, **kw)
        c, rng = self.config, self.rng
        self.t_descend = draw(rng, c.descend_time)
        self.below = draw(rng, c.below)
        self.rate = draw(rng, c.close_rate)
        self.grip = draw(rng, c.grip)
        self.height = draw(rng, c.press_height)
        self.pad = draw(rng, c.pad_radius)
        self.lift_speed = draw(rng, c.lift_speed)
        self.tip_y, self.tip_r = tip_geometry(self.fingers[0].vertices, self.fingers[0].surface)
        self.start_z = float(self.start_wrist[2, 3])
        # fingers point straight down: the tip centres are tip_y below the wrist
        self.down_z = float(task.position[2]) - self.below + self.tip_y
        self.push = np.zeros(self.n_fingers)
        self.held_at: float | None = None
        self.base_z = self.down_z  # the wrist height the lift starts from (raised by the search, if any)

    def finger_forces(self, view: DemoView) -> np.ndarray:
        """[F] N: the contact force each finger feels from the berry now."""
        return np.array([float(np.linalg.norm(view.contact_forces.get(("berry", f"finger{f}"), np.zeros(3))))
                         for f in range(self.n_fingers)])

    def command(self, view: DemoView) -> DemoCommand:
        c = self.config
        dt = view.frame_dt  # one frame
        t_end = view.time + dt
        wrist = self.start_wrist.copy()
        wrist[:2, 3] = self.task.position[:2]
        if t_end <= self.t_descend + 1e-9:
            wrist[2, 3] = self.start_z + t_end / self.t_descend * (self.down_z - self.start_z)
            return DemoCommand(wrist=wrist, pushes=self.no_pushes())
        felt = self.finger_forces(view)
        for f in range(self.n_fingers):
            if felt[f] > 2.0 * self.grip:
                self.push[f] = max(0.0, self.push[f] - 0.5 * dt * self.rate)
            elif felt[f] < self.grip:
                self.push[f] = min(c.max_push, self.push[f] + dt * self.rate)
        if self.held_at is None and felt.min() >= self.grip:
            self.held_at = view.time
        if self.held_at is None and c.search_after is not None:
            self.base_z = self.down_z + c.search_speed * max(0.0, t_end - self.t_descend - c.search_after)
        lift = 0.0 if self.held_at is None else self.lift_speed * max(0.0, t_end - self.held_at - c.lift_delay)
        wrist[2, 3] = self.base_z + lift
        pushes = []
        for f in range(self.n_fingers):
            if self.push[f] <= 0:
                pushes.append(())
                continue
            rest = self.fingers[f]
            pushes.append((surface_push(rest.vertices, rest.surface, azimuth=self.inward_azimuth(f) + math.pi,
                                        height=self.height, force=float(self.push[f]), radius=self.pad),))
        return DemoCommand(wrist=wrist, pushes=tuple(pushes))
