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
# use ("pretrained" there is the shipped estimator of this variant). Still the solid finger, although the hollow
# one is the MOE default: the scripted demonstrators were tuned, the demonstrations recorded and the shipped
# berry_pick policy trained on it, and with the hollow finger the berry demonstrator as tuned drops the berry in 7
# of 9 episodes (seeds 0-8, 8 mm world mesh; solid: 20/20). Moving the tasks to the hollow finger means tuning the
# demonstrators on it and recording again.
TASK_FINGER_VARIANT = "solid"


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


def timed_out(time: float, limit: float, what: str) -> Outcome:
    """The failure outcome at the time limit (what: the unmet goal, for the reason)."""
    return Outcome(True, False, f"timed out after {time:.2f} s (limit {limit:.2f} s): {what}")
