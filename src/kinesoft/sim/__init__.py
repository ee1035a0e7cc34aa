"""Neo-Hookean finite-element simulation of tendon-driven soft fingers (physics only, no learning).

Public API: FingerSim, SimConfig, SimState, Push, Sphere, Box, Capsule.
"""

from kinesoft.sim.finger import FingerSim, SimConfig, SimState
from kinesoft.sim.linsolve import available_backends
from kinesoft.sim.loads import Box, Capsule, Push, Sphere

__all__ = ["FingerSim", "SimConfig", "SimState", "Push", "Sphere", "Box", "Capsule", "available_backends"]
