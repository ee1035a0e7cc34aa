"""Manipulation tasks in the world (issue 11, section 2): parameters, seeded randomisation, success detectors.

Tasks are evaluation code: they may read the world's truth. Nothing a policy or controller calls may import
this package's detectors to decide what to do.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from kinesoft.tasks.base import Outcome
from kinesoft.tasks.berry import BerryPickTask
from kinesoft.tasks.bottle import BottleUnscrewTask
from kinesoft.tasks.container import ContainerUnlidTask
from kinesoft.tasks.lid import LidFlickTask

TASKS = {"lid_flick": LidFlickTask, "berry_pick": BerryPickTask, "bottle_unscrew": BottleUnscrewTask,
         "container_unlid": ContainerUnlidTask}
"""Registered tasks by name (the issue's four; paper grasping and fabric pickup need a deformable sheet)."""


def make_task(name: str, seed: int | None = None):
    """The task `name` with default parameters, randomised by `seed` when given; ValueError for an unknown name."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known: {sorted(TASKS)}")
    task = TASKS[name]()
    return task if seed is None else task.randomise(seed)


@dataclass
class TasksConfig:
    """List the registered manipulation tasks with their parameters."""


def run_tasks(cfg: TasksConfig) -> list[dict]:
    """[{name, time_limit, doc, parameters}] for every registered task (also printed by `kinesoft tasks`)."""
    out = []
    for name, cls in TASKS.items():
        task = cls()
        doc = " ".join((cls.__doc__ or "").split()).split(". ")[0]  # its first sentence
        out.append({"name": name, "time_limit": task.time_limit, "doc": doc,
                    "parameters": {f.name: getattr(task, f.name) for f in fields(task) if f.name != "name"}})
    return out


__all__ = ["TASKS", "BerryPickTask", "BottleUnscrewTask", "ContainerUnlidTask", "LidFlickTask",
           "Outcome", "TasksConfig", "make_task", "run_tasks"]
