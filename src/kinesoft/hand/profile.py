"""Finger body profile (a solid of revolution) and the tendon / sensor paths laid out inside it.

Finger frame: y along the finger (base at y = 0, tip at +y), the body is revolved about the y axis.
Azimuth a (degrees) names the direction (sin a, 0, cos a): azimuth 0 is +z, azimuth 90 is +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FingerProfile:
    """Outline of the finger body: base flange cylinder + tapering cone + hemispherical tip. Lengths in m.

    Defaults are the published MOE finger: flange radius 29.46 mm over y = 0..6 mm, body radius 16.3 mm at
    y = 6 mm tapering linearly to 8.75 mm at y = 114 mm, hemispherical tip of radius 8.75 mm centred at
    y = 114 mm (apex y = 122.75 mm).

    Attributes:
        flange_radius: radius of the mounting flange, m.
        flange_height: flange thickness; the flange occupies 0 <= y <= flange_height, m.
        base_radius: body radius where it leaves the flange (y = flange_height), m.
        tip_radius: body radius at the start of the tip and radius of the hemisphere, m.
        tip_center_y: y of the hemisphere centre = end of the cone, m.
    """

    flange_radius: float = 29.46e-3
    flange_height: float = 6.0e-3
    base_radius: float = 16.3e-3
    tip_radius: float = 8.75e-3
    tip_center_y: float = 114.0e-3

    def __post_init__(self) -> None:
        for name in ("flange_radius", "flange_height", "base_radius", "tip_radius", "tip_center_y"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"FingerProfile.{name} must be a finite length > 0 m, got {value!r}")
        if self.tip_center_y <= self.flange_height:
            raise ValueError(
                f"FingerProfile.tip_center_y ({self.tip_center_y} m) must be above flange_height "
                f"({self.flange_height} m): the cone needs a positive length"
            )
        if self.tip_center_y > 1.0 or self.flange_radius > 1.0:
            # Everything is in metres; a 114 m finger is almost certainly a value given in mm.
            raise ValueError(f"FingerProfile lengths are in metres; got {self} (did you pass mm?)")

    @property
    def body_length(self) -> float:
        """Length of the cone, flange top to tip centre, m."""
        return self.tip_center_y - self.flange_height

    @property
    def apex_y(self) -> float:
        """y of the fingertip apex, m."""
        return self.tip_center_y + self.tip_radius

    @property
    def taper(self) -> float:
        """dr/dy of the cone (negative when the finger narrows towards the tip), dimensionless."""
        return (self.tip_radius - self.base_radius) / self.body_length

    @property
    def volume(self) -> float:
        """Analytic volume of the solid, m^3: flange cylinder + cone frustum + hemisphere."""
        r0, r1, length = self.base_radius, self.tip_radius, self.body_length
        flange = math.pi * self.flange_radius**2 * self.flange_height
        frustum = math.pi * length / 3.0 * (r0 * r0 + r0 * r1 + r1 * r1)
        hemisphere = 2.0 / 3.0 * math.pi * self.tip_radius**3
        return flange + frustum + hemisphere

    def cone_radius(self, y: np.ndarray) -> np.ndarray:
        """Radius of the (extended) cone surface at height y, [P] m. y: [P] m. Valid for any y (linear)."""
        return self.base_radius + self.taper * (np.asarray(y, dtype=np.float64) - self.flange_height)

    def radius_at(self, y: np.ndarray) -> np.ndarray:
        """Outer radius of the body at height y, [P] m (0 outside 0 <= y <= apex_y). y: [P] m.

        At y = flange_height exactly the flange radius is returned.
        """
        y = np.asarray(y, dtype=np.float64)
        tip = np.sqrt(np.clip(self.tip_radius**2 - (y - self.tip_center_y) ** 2, 0.0, None))
        r = np.where(y <= self.flange_height, self.flange_radius, self.cone_radius(y))
        r = np.where(y > self.tip_center_y, tip, r)
        return np.where((y < 0) | (y > self.apex_y), 0.0, r)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Exact signed distance to the body surface, [P] m, negative inside. points: [P, 3] m."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        q = np.stack([np.hypot(p[:, 0], p[:, 2]), p[:, 1]], axis=1)  # (r, y) half-plane
        rf, h, r0, rt, yc = (
            self.flange_radius,
            self.flange_height,
            self.base_radius,
            self.tip_radius,
            self.tip_center_y,
        )
        # Straight boundary pieces of the half-plane outline: base, flange side, flange top, cone.
        segments = [((0.0, 0.0), (rf, 0.0)), ((rf, 0.0), (rf, h)), ((rf, h), (r0, h)), ((r0, h), (rt, yc))]
        dist = np.full(len(q), np.inf)
        for s0, s1 in segments:
            a, b = np.array(s0), np.array(s1)
            e = b - a
            t = np.clip(((q - a) @ e) / (e @ e), 0.0, 1.0)
            dist = np.minimum(dist, np.linalg.norm(q - (a + t[:, None] * e), axis=1))
        # Tip quarter-circle: radial distance above the centre, else the nearest end is (rt, yc).
        to_centre = np.hypot(q[:, 0], q[:, 1] - yc)
        arc = np.where(q[:, 1] >= yc, np.abs(to_centre - rt), np.hypot(q[:, 0] - rt, q[:, 1] - yc))
        dist = np.minimum(dist, arc)
        r, y = q[:, 0], q[:, 1]
        inside = (
            ((y >= 0) & (y <= h) & (r <= rf))
            | ((y >= h) & (y <= yc) & (r <= self.cone_radius(y)))
            | ((y >= yc) & (to_centre <= rt))
        )
        return np.where(inside, -dist, dist)

    def to_dict(self) -> dict[str, float]:
        """JSON-serialisable dict of the five lengths, m."""
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict) -> FingerProfile:
        """Inverse of `to_dict`."""
        return cls(**{k: float(d[k]) for k in cls.__dataclass_fields__})


def azimuth_points(radius: np.ndarray, y: np.ndarray, azimuth_deg: float) -> np.ndarray:
    """Points (r sin a, y, r cos a), [P, 3] m. radius, y: [P] m; azimuth_deg: a in degrees (0 = +z,
    90 = +x)."""
    a = math.radians(azimuth_deg)
    # Snap the ~1e-17 residues of sin/cos at multiples of 90 deg to exact zeros so that paths (and the design
    # hash) are exactly symmetric and platform independent.
    s, c = (0.0 if abs(v) < 1e-12 else v for v in (math.sin(a), math.cos(a)))
    r = np.asarray(radius, dtype=np.float64)
    return np.stack([r * s, np.asarray(y, dtype=np.float64) + 0.0 * r, r * c], axis=1)


def straight_tendons(
    azimuths_deg: tuple[float, ...],
    start_radius: float,
    end_radius: float,
    start_y: float,
    end_y: float,
    n_points: int,
) -> tuple[np.ndarray, ...]:
    """Straight tendon paths, one per azimuth, each [n_points, 3] m from (start_radius, start_y) to
    (end_radius, end_y) in the (r, y) half-plane at that azimuth. Lengths in m, azimuths in degrees."""
    if n_points < 2:
        raise ValueError(f"a tendon path needs at least 2 points, got n_points={n_points}")
    y = np.linspace(start_y, end_y, n_points)
    r = np.linspace(start_radius, end_radius, n_points)
    return tuple(azimuth_points(r, y, a) for a in azimuths_deg)


def surface_parallel_sensors(
    profile: FingerProfile,
    azimuths_deg: tuple[float, ...],
    depth: float,
    start_y: float,
    end_y: float,
    n_points: int,
) -> tuple[np.ndarray, ...]:
    """Straight sensor paths a constant `depth` (m, measured normal to the cone surface) inside the tapering
    body, from y = start_y to y = end_y (m), one [n_points, 3] m polyline per azimuth (degrees)."""
    if n_points < 2:
        raise ValueError(f"a sensor path needs at least 2 points, got n_points={n_points}")
    if not (profile.flange_height <= start_y < end_y <= profile.tip_center_y):
        raise ValueError(
            f"sensor span y = {start_y}..{end_y} m must lie on the cone, "
            f"y = {profile.flange_height}..{profile.tip_center_y} m"
        )
    y = np.linspace(start_y, end_y, n_points)
    # A line parallel to the cone's generator; the radial offset is depth / cos(cone half-angle).
    radial_offset = depth * math.sqrt(1.0 + profile.taper**2)
    r = profile.cone_radius(y) - radial_offset
    if (r <= 0).any():
        raise ValueError(
            f"sensor depth {depth} m is deeper than the body radius along y = {start_y}..{end_y} m"
        )
    return tuple(azimuth_points(r, y, a) for a in azimuths_deg)


# --- The published MOE layout (mm in comments, m in code) -----------------------------------------------
# Tendons: straight from radius 12 mm at y = 0 to 5.75 mm at y = 95 mm, sampled like the published
# cable*.json files (21 points, 4.75 mm apart), at azimuths 0, 90, 180, 270 deg. Order = azimuth order, so
# tendons (0, 2) and (1, 3) are the antagonistic pairs; tendon 0 = cable1 (+z), 1 = cable3 (+x),
# 2 = cable2 (-z), 3 = cable4 (-x).
MOE_TENDON_AZIMUTHS_DEG = (0.0, 90.0, 180.0, 270.0)
MOE_TENDON_START_RADIUS = 12.0e-3
MOE_TENDON_END_RADIUS = 5.75e-3
MOE_TENDON_END_Y = 95.0e-3
MOE_TENDON_POINTS = 21
# Sensors: between the tendons (azimuths 45, 135, 225, 315 deg), a straight line 2.5 mm inside the tapering
# surface from y = 10 to 90 mm. Why these numbers: 2.5 mm depth keeps >= 2 mm of silicone over the sensor
# even after the mesh facets the curved surface (chord sag ~0.2 mm at 3.5 mm elements); starting at 10 mm
# keeps it ~4.9 mm clear of the flange top; ending at 90 mm stays on the cone where the depth is exact.
# 45 deg from the tendons, the sensor-tendon gap shrinks towards the tip, to about 5.6 mm at y = 90 mm
# (checked in tests/test_hand.py).
MOE_SENSOR_AZIMUTHS_DEG = (45.0, 135.0, 225.0, 315.0)
MOE_SENSOR_DEPTH = 2.5e-3
MOE_SENSOR_START_Y = 10.0e-3
MOE_SENSOR_END_Y = 90.0e-3
MOE_SENSOR_POINTS = 20


def moe_tendons() -> tuple[np.ndarray, ...]:
    """The four published MOE tendon paths, each [21, 3] m (see MOE_TENDON_* constants)."""
    return straight_tendons(
        MOE_TENDON_AZIMUTHS_DEG,
        MOE_TENDON_START_RADIUS,
        MOE_TENDON_END_RADIUS,
        0.0,
        MOE_TENDON_END_Y,
        MOE_TENDON_POINTS,
    )


def moe_sensors(profile: FingerProfile | None = None) -> tuple[np.ndarray, ...]:
    """The four MOE strain-sensor paths for `profile` (default MOE), each [20, 3] m (MOE_SENSOR_*
    constants)."""
    return surface_parallel_sensors(
        FingerProfile() if profile is None else profile,
        MOE_SENSOR_AZIMUTHS_DEG,
        MOE_SENSOR_DEPTH,
        MOE_SENSOR_START_Y,
        MOE_SENSOR_END_Y,
        MOE_SENSOR_POINTS,
    )
