"""Silicone material parameters for the finger body (geometry-side description, no physics).

All values are SI: Young's modulus in Pa, Poisson ratio dimensionless, density in kg/m^3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Neo-Hookean shear moduli fitted to published uniaxial tensile data (ASTM D412 dumbbell tests) from the
# Soft Robotics Materials Database. For a Neo-Hookean solid at small strain E = 3 * mu (incompressible
# limit), so we store E = 3 * mu. Densities are the manufacturer's (Smooth-On) specific gravities.
# Poisson ratio 0.45 for all: silicone is nearly incompressible (~0.49), but linear tetrahedra lock above
# about 0.47, so 0.45 is the value the simulator can actually use.
_PRESETS: dict[str, tuple[float, float]] = {
    # name: (Neo-Hookean mu [Pa], density [kg/m^3])
    "dragon_skin_10": (56e3, 1070.0),
    "dragon_skin_20": (160e3, 1080.0),
    "dragon_skin_30": (223e3, 1080.0),
    "ecoflex_00_30": (16e3, 1070.0),
    "ecoflex_00_50": (22e3, 1070.0),
}
PRESET_NAMES: tuple[str, ...] = tuple(_PRESETS)


def _normalise_preset_name(name: str) -> str:
    # Accept "Dragon Skin 10", "dragon-skin-10", "Ecoflex 00-30" ... as the same key.
    return "_".join(name.strip().lower().replace("-", " ").replace("_", " ").split())


@dataclass(frozen=True)
class Material:
    """Neo-Hookean silicone parameters. Defaults: Dragon Skin 10 class silicone.

    Attributes:
        youngs_modulus: small-strain Young's modulus E, Pa (> 0).
        poisson_ratio: nu, dimensionless, 0 <= nu < 0.5. Note that linear tetrahedra lock (become
            artificially stiff) above about nu = 0.47, so keep it at or below that for simulation.
        density: mass density, kg/m^3 (> 0).
    """

    youngs_modulus: float = 0.17e6
    poisson_ratio: float = 0.45
    density: float = 1070.0

    def __post_init__(self) -> None:
        e, nu, rho = self.youngs_modulus, self.poisson_ratio, self.density
        if not (math.isfinite(e) and e > 0):
            raise ValueError(f"Material.youngs_modulus must be a finite value > 0 Pa, got {e!r}")
        if not (math.isfinite(nu) and 0.0 <= nu < 0.5):
            raise ValueError(f"Material.poisson_ratio must satisfy 0 <= nu < 0.5, got {nu!r}")
        if not (math.isfinite(rho) and rho > 0):
            raise ValueError(f"Material.density must be a finite value > 0 kg/m^3, got {rho!r}")

    def lame(self) -> tuple[float, float]:
        """Classical Lame parameters (mu, lambda), both in Pa.

        mu = E / (2 (1 + nu)), lambda = E nu / ((1 + nu)(1 - 2 nu)).
        """
        e, nu = self.youngs_modulus, self.poisson_ratio
        mu = e / (2.0 * (1.0 + nu))
        lam = e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
        return mu, lam

    @classmethod
    def preset(cls, name: str, poisson_ratio: float = 0.45) -> Material:
        """A published silicone: "dragon_skin_10", "dragon_skin_20", "dragon_skin_30", "ecoflex_00_30",
        "ecoflex_00_50" (case, spaces and hyphens are ignored, e.g. "Ecoflex 00-30").

        E = 3 mu from Neo-Hookean fits of ASTM D412 tensile tests in the Soft Robotics Materials Database
        (mu: DS10 56 kPa, DS20 160 kPa, DS30 223 kPa, Ecoflex 00-30 16 kPa, Ecoflex 00-50 22 kPa); density
        from the manufacturer's specific gravity. poisson_ratio is a modelling choice (default 0.45).
        """
        key = _normalise_preset_name(name)
        if key not in _PRESETS:
            raise ValueError(f"unknown material preset {name!r}; known presets: {', '.join(PRESET_NAMES)}")
        mu, density = _PRESETS[key]
        return cls(youngs_modulus=3.0 * mu, poisson_ratio=poisson_ratio, density=density)

    def to_dict(self) -> dict[str, float]:
        """JSON-serialisable dict {"youngs_modulus": Pa, "poisson_ratio": -, "density": kg/m^3}."""
        return {
            "youngs_modulus": float(self.youngs_modulus),
            "poisson_ratio": float(self.poisson_ratio),
            "density": float(self.density),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Material:
        """Inverse of `to_dict`."""
        return cls(
            youngs_modulus=float(d["youngs_modulus"]),
            poisson_ratio=float(d["poisson_ratio"]),
            density=float(d["density"]),
        )


def _check_range(name: str, bounds: tuple[float, float]) -> tuple[float, float]:
    if len(bounds) != 2:
        raise ValueError(f"MaterialRange.{name} must be a (low, high) pair, got {bounds!r}")
    lo, hi = float(bounds[0]), float(bounds[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"MaterialRange.{name} must be finite with low <= high, got ({lo!r}, {hi!r})")
    return lo, hi


@dataclass(frozen=True)
class MaterialRange:
    """Uniform ranges to draw materials from for data generation (domain randomisation).

    Defaults bracket Dragon Skin 10 batch-to-batch and cure variation.

    Attributes:
        youngs_modulus: (low, high) Pa.
        poisson_ratio: (low, high), dimensionless; high must stay < 0.5.
        density: (low, high) kg/m^3.
    """

    youngs_modulus: tuple[float, float] = (0.12e6, 0.25e6)
    poisson_ratio: tuple[float, float] = (0.42, 0.47)
    density: tuple[float, float] = (1050.0, 1100.0)

    def __post_init__(self) -> None:
        for name in ("youngs_modulus", "poisson_ratio", "density"):
            object.__setattr__(self, name, _check_range(name, getattr(self, name)))
        # Both ends must be valid materials, so every sample is (Material validates and names the problem).
        Material(self.youngs_modulus[0], self.poisson_ratio[0], self.density[0])
        Material(self.youngs_modulus[1], self.poisson_ratio[1], self.density[1])

    def sample(self, rng: np.random.Generator) -> Material:
        """Draw one Material, each parameter uniform in its range. Deterministic for a seeded `rng`."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(
                f"MaterialRange.sample needs a numpy.random.Generator (np.random.default_rng(seed)), "
                f"got {type(rng).__name__}"
            )
        # Fixed draw order (E, nu, rho) so a given seed always gives the same material.
        e = rng.uniform(*self.youngs_modulus)
        nu = rng.uniform(*self.poisson_ratio)
        rho = rng.uniform(*self.density)
        return Material(youngs_modulus=float(e), poisson_ratio=float(nu), density=float(rho))

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-serialisable dict of [low, high] lists (Pa, -, kg/m^3)."""
        return {k: list(getattr(self, k)) for k in ("youngs_modulus", "poisson_ratio", "density")}

    @classmethod
    def from_dict(cls, d: dict) -> MaterialRange:
        """Inverse of `to_dict`."""
        return cls(**{k: tuple(d[k]) for k in ("youngs_modulus", "poisson_ratio", "density")})
