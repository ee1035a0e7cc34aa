"""The manipulation world: FEM fingers on a wrist, rigid bodies with joints, a table, gravity, IPC contact.

May import kinesoft.sim and kinesoft.hand; nothing in shape/align/control/policy may import it (they see the
world only through `kinesoft.devices.virtual_world`). Names are loaded on first use, so importing
`kinesoft.world.bench` (the CLI does) does not need the optional `ipctk` (extra "world").
"""

from __future__ import annotations

import importlib

_NAMES = {
    "kinesoft.world.bodies": ["Breakaway", "Detent", "FixedJoint", "FreeJoint", "HingeJoint", "PrismaticJoint",
                              "RigidBody", "ScrewJoint", "SurfaceMesh", "box_mesh", "cylinder_mesh", "sphere_mesh"],
    "kinesoft.world.world": ["StepStats", "TableConfig", "World", "WorldConfig", "WorldError"],
}
_WHERE = {name: mod for mod, names in _NAMES.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'kinesoft.world' has no attribute {name!r}")
