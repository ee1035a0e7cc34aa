"""The manipulation world: FEM fingers on a wrist, rigid bodies with joints, a table, gravity, IPC contact.

May import kinesoft.sim and kinesoft.hand; nothing in shape/align/control/policy may import it (they see the
world only through `kinesoft.devices.virtual_world`).
"""

from kinesoft.world.bodies import (
                                   Breakaway,
                                   Detent,
                                   FixedJoint,
                                   FreeJoint,
                                   HingeJoint,
                                   PrismaticJoint,
                                   RigidBody,
                                   ScrewJoint,
                                   SurfaceMesh,
                                   box_mesh,
                                   cylinder_mesh,
                                   sphere_mesh,
)
from kinesoft.world.world import StepStats, TableConfig, World, WorldConfig, WorldError

__all__ = ["Breakaway", "Detent", "FixedJoint", "FreeJoint", "HingeJoint", "PrismaticJoint", "RigidBody",
           "ScrewJoint", "StepStats", "SurfaceMesh", "TableConfig", "World", "WorldConfig", "WorldError", "box_mesh",
           "cylinder_mesh", "sphere_mesh"]
