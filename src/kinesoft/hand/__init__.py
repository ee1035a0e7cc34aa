"""kinesoft.hand: finger and hand geometry, tendon/sensor layout, materials and tet meshing (no physics).

SI units throughout (m, N, Pa, rad). See docs/CONTRACTS.md for the API other packages rely on.
"""

from .design import MOE_DEFAULT_VARIANT, MOE_VARIANTS, FingerDesign, HandDesign, MountPose, UserMesh
from .material import Material, MaterialRange
from .mesh import (
    DEFAULT_ELEMENT_SIZE,
    HOLLOW_DEFAULT_ELEMENT_SIZE,
    clear_mesh_cache,
    default_element_size,
    mesh_finger,
    outer_surface_faces,
)
from .profile import (
    FingerCavity,
    FingerProfile,
    moe_hollow_tendons,
    moe_sensors,
    moe_tendons,
    moe_wall_sensors,
    straight_tendons,
    surface_parallel_sensors,
)
from .tetmesh import FingerMesh, MeshError, distance_to_triangles, validate_mesh

__all__ = [
    "DEFAULT_ELEMENT_SIZE",
    "HOLLOW_DEFAULT_ELEMENT_SIZE",
    "MOE_DEFAULT_VARIANT",
    "MOE_VARIANTS",
    "FingerCavity",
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
    "default_element_size",
    "distance_to_triangles",
    "mesh_finger",
    "moe_hollow_tendons",
    "moe_sensors",
    "moe_tendons",
    "moe_wall_sensors",
    "outer_surface_faces",
    "straight_tendons",
    "surface_parallel_sensors",
    "validate_mesh",
]
