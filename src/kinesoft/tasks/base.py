"""Task protocol: parameters, seeded randomisation, the scene it builds, a success detector and a time limit.

A task is a frozen dataclass of its parameters (SI units). `randomise(seed)` returns the episode's parameters
(object pose and properties drawn from the task's ranges by `numpy.random.default_rng(seed)`, so a seed is an
episode); `bodies()` builds the rigid bodies of the scene for `kinesoft.world.World`; `evaluate(world)` judges
the current world (tasks may read the world's truth: they are evaluation code) and returns an `Outcome` with
the reason on failure. `time_limit` s: past it an unfinished episode fails with "timed out".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

# The MOE finger variant of the task world's hand, its demonstrators and the estimator its recordings and policies
# use ("pretrained" there is the shipped estimator of this variant); None: the MOE default, the hollow finger. The
# scripted demonstrators were first tuned on the solid finger; on the hollow one the lid, bottle and container
# demonstrators work unchanged, and the berry demonstrator closes more slowly (it dropped the berry in 7 of 9
# episodes with the solid finger's closing rate; tasks.demo_berry). "solid" runs the tasks on the solid finger.
TASK_FINGER_VARIANT: str | None = None


def task_hand() -> Any:
    """The HandDesign of the task world: the MOE hand with TASK_FINGER_VARIANT fingers."""
    from kinesoft.hand import HandDesign

    return HandDesign.moe(TASK_FINGER_VARIANT)


@dataclass(frozen=True)
class Outcome:
    """done: the episode is over; success: it succeeded; reason: why it ended or what is missing
    ("lid opened to 72 deg", "dropped", "crushed: 3.1 N > 2.0 N", "timed out", "in progress")."""

    done: bool
    success: bool
    reason: str


# A world's clock is a sum of steps: after 1200 steps of 0.01 s it reads 11.99999999999997 s, not 12. Within this
# of the limit an episode is at its limit, so the detector names what is missing instead of "in progress".
CLOCK_TOLERANCE = 1e-6  # s


def at_limit(time: float, limit: float) -> bool:
    """Whether a world clock reading time s has reached limit s (within CLOCK_TOLERANCE of rounding)."""
    return time >= limit - CLOCK_TOLERANCE


def timed_out(time: float, limit: float, what: str) -> Outcome:
    """The failure outcome at the time limit (what: the unmet goal, for the reason)."""
    return Outcome(True, False, f"timed out after {time:.2f} s (limit {limit:.2f} s): {what}")
