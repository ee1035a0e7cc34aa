"""kinesoft.hand: finger and hand geometry, tendon/sensor layout, materials and tet meshing (no physics).

SI units throughout (m, N, Pa, rad). See docs/CONTRACTS.md for the API other packages rely on.
"""

from .design import FingerDesign, HandDesign, MountPose, UserMesh
from .material import Material, MaterialRange
from .mesh import DEFAULT_ELEMENT_SIZE, clear_mesh_cache, mesh_finger
from .profile import FingerProfile, moe_sensors, moe_tendons, straight_tendons, surface_parallel_sensors
from .tetmesh import FingerMesh, MeshError, distance_to_triangles, validate_mesh

__all__ = [
    "DEFAULT_ELEMENT_SIZE",
    "FingerDesign",
    "FingerMesh",
    "FingerProfile",
    "HandDesign",
    "Material",
    "MaterialRange",
    "MeshError",
    "MountPose",
    "UserMesh",
    "clear_mesh_cache",
    "distance_to_triangles",
    "mesh_finger",
    "moe_sensors",
    "moe_tendons",
    "straight_tendons",
    "surface_parallel_sensors",
    "validate_mesh",
]
