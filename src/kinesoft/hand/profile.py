"""Finger body profile (a solid of revolution) and the tendon / sensor paths laid out inside it.

Finger frame: y along the finger (base at y = 0, tip at +y), the body is revolved about the y axis.
Azimuth a (degrees) names the direction (sin a, 0, cos a): azimuth 0 is +z, azimuth 90 is +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np


def _segments_distance(q: np.ndarray, points: list[tuple[float, float]]) -> np.ndarray:
    """Distance from (r, y) points q [P, 2] m to the open polyline through `points` [(r, y), ...] m, [P] m."""
    dist = np.full(len(q), np.inf)
    for s0, s1 in zip(points[:-1], points[1:], strict=True):
        a, b = np.array(s0), np.array(s1)
        e = b - a
        t = np.clip(((q - a) @ e) / (e @ e), 0.0, 1.0)
        dist = np.minimum(dist, np.linalg.norm(q - (a + t[:, None] * e), axis=1))
    return dist


@dataclass(frozen=True)
class FingerCavity:
    """The hollow core of a finger (a body of revolution about y, like the outside). Lengths in m.

    Defaults are the published MOE cavity (Finger_with_Tip.stl, measured in tests/test_hand.py): an 8 mm-radius
    bore through the base flange (y = 0..flange_height, open at the base), a conical cavity of radius 12.04 mm
    at the flange top tapering to 5 mm at y = 106.7 mm, then a 3 mm-radius bore to y = 110.7 mm that ends in a
    cone (a drill point) with its apex at y = 114 mm. The taper of the cavity equals the outer cone's, so the
    MOE wall is a constant 4.26 mm thick (radially; 4.25 mm normal to the wall) over y = 6..106.7 mm.

    Attributes:
        bore_radius: radius of the bore through the flange, m.
        base_radius: cavity radius at the flange top (y = FingerProfile.flange_height), m.
        end_radius: cavity radius at y = end_y, m.
        end_y: end of the conical cavity, m.
        tip_bore_radius: radius of the narrow bore from end_y to tip_bore_end_y, m.
        tip_bore_end_y: end of the narrow bore's cylinder, m.
        apex_y: apex of the bore's conical end, m.
    """

    bore_radius: float = 8.0e-3
    base_radius: float = 12.04e-3
    end_radius: float = 5.0e-3
    end_y: float = 106.7e-3
    tip_bore_radius: float = 3.0e-3
    tip_bore_end_y: float = 110.7e-3
    apex_y: float = 114.0e-3

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"FingerCavity.{f.name} must be a finite length > 0 m, got {value!r}")
        if not self.end_y < self.tip_bore_end_y < self.apex_y:
            raise ValueError(
                f"FingerCavity needs end_y < tip_bore_end_y < apex_y, got {self.end_y}, {self.tip_bore_end_y}, "
                f"{self.apex_y} m"
            )
        if self.tip_bore_radius > self.end_radius:
            raise ValueError(
                f"FingerCavity.tip_bore_radius ({self.tip_bore_radius} m) must not exceed end_radius "
                f"({self.end_radius} m)"
            )
        if self.apex_y > 1.0:
            raise ValueError(f"FingerCavity lengths are in metres; got {self} (did you pass mm?)")

    def outline(self, flange_height: float) -> list[tuple[float, float]]:
        """The cavity's boundary in the (r, y) half-plane, base (below y = 0, where it opens) to apex, m."""
        return [
            (self.bore_radius, -flange_height),  # the bore opens through the base face
            (self.bore_radius, flange_height),
            (self.base_radius, flange_height),
            (self.end_radius, self.end_y),
            (self.tip_bore_radius, self.end_y),
            (self.tip_bore_radius, self.tip_bore_end_y),
            (0.0, self.apex_y),
        ]

    def radius_at(self, y: np.ndarray, flange_height: float) -> np.ndarray:
        """Cavity radius at height y, [P] m (0 above apex_y; the bore radius below the flange top, base_radius at
        it). y: [P] m."""
        y = np.asarray(y, dtype=np.float64)
        taper = (self.end_radius - self.base_radius) / (self.end_y - flange_height)
        cone_end = (self.apex_y - y) / (self.apex_y - self.tip_bore_end_y) * self.tip_bore_radius
        r = np.where(y < flange_height, self.bore_radius, self.base_radius + taper * (y - flange_height))
        r = np.where(y > self.end_y, self.tip_bore_radius, r)
        r = np.where(y > self.tip_bore_end_y, cone_end, r)
        return np.where(y > self.apex_y, 0.0, r)

    def signed_distance(self, points: np.ndarray, flange_height: float) -> np.ndarray:
        """Signed distance to the cavity surface, [P] m, negative inside the cavity. points: [P, 3] m."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        q = np.stack([np.hypot(p[:, 0], p[:, 2]), p[:, 1]], axis=1)
        dist = _segments_distance(q, self.outline(flange_height))
        inside = (q[:, 1] >= -flange_height) & (q[:, 0] < self.radius_at(q[:, 1], flange_height))
        return np.where(inside, -dist, dist)

    def volume(self, flange_height: float) -> float:
        """Cavity volume inside the body (bore from y = 0), m^3."""
        r0, r1, rb = self.base_radius, self.end_radius, self.tip_bore_radius
        bore = math.pi * self.bore_radius**2 * flange_height
        frustum = math.pi * (self.end_y - flange_height) / 3.0 * (r0 * r0 + r0 * r1 + r1 * r1)
        tip_bore = math.pi * rb**2 * (self.tip_bore_end_y - self.end_y)
        point = math.pi * rb**2 * (self.apex_y - self.tip_bore_end_y) / 3.0
        return bore + frustum + tip_bore + point

    def to_dict(self) -> dict[str, float]:
        """JSON-serialisable dict of the seven lengths, m."""
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict) -> FingerCavity:
        """Inverse of `to_dict`."""
        return cls(**{f.name: float(d[f.name]) for f in fields(cls)})


@dataclass(frozen=True)
class FingerProfile:
    """Outline of the finger body: base flange cylinder + tapering cone + hemispherical tip. Lengths in m.

    Defaults are the published MOE finger: flange radius 29.46 mm over y = 0..6 mm, body radius 16.3 mm at
    y = 6 mm tapering linearly to 8.75 mm at y = 114 mm, hemispherical tip of radius 8.75 mm centred at
    y = 114 mm (apex y = 122.75 mm).

    With `cavity` (a FingerCavity) the body is hollow: the published MOE finger is `FingerProfile.moe_hollow()`.

    Attributes:
        flange_radius: radius of the mounting flange, m.
        flange_height: flange thickness; the flange occupies 0 <= y <= flange_height, m.
        base_radius: body radius where it leaves the flange (y = flange_height), m.
        tip_radius: body radius at the start of the tip and radius of the hemisphere, m.
        tip_center_y: y of the hemisphere centre = end of the cone, m.
        cavity: the hollow core, or None for a solid body.
    """

    flange_radius: float = 29.46e-3
    flange_height: float = 6.0e-3
    base_radius: float = 16.3e-3
    tip_radius: float = 8.75e-3
    tip_center_y: float = 114.0e-3
    cavity: FingerCavity | None = None

    @classmethod
    def moe_hollow(cls) -> FingerProfile:
        """The published MOE outline with its published cavity (FingerCavity defaults)."""
        return cls(cavity=FingerCavity())

    def __post_init__(self) -> None:
        if self.cavity is not None:
            if not isinstance(self.cavity, FingerCavity):
                raise TypeError(f"FingerProfile.cavity must be a FingerCavity, got {type(self.cavity).__name__}")
            self._check_cavity_fits()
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

    def _check_cavity_fits(self) -> None:
        # The cavity must leave a wall everywhere: sample its outline densely and ask the outer surface.
        c = self.cavity
        outline = np.array(c.outline(self.flange_height)[1:])  # from the flange's base plane up
        t = np.linspace(0.0, 1.0, 50)[:, None]
        pts = np.concatenate([a + t * (b - a) for a, b in zip(outline[:-1], outline[1:], strict=True)])
        pts[:, 1] = np.maximum(pts[:, 1], 0.0)
        xyz = np.stack([pts[:, 0], pts[:, 1], np.zeros(len(pts))], axis=1)
        wall = -self._outer_signed_distance(xyz)
        if wall.min() <= 0:
            i = int(np.argmin(wall))
            raise ValueError(
                f"FingerProfile.cavity reaches the outer surface at (r, y) = ({pts[i, 0]:.4g}, {pts[i, 1]:.4g}) m: "
                f"the wall would be {wall[i]:.3g} m thick"
            )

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
        """Analytic volume of the body, m^3: flange cylinder + cone frustum + hemisphere - cavity."""
        r0, r1, length = self.base_radius, self.tip_radius, self.body_length
        flange = math.pi * self.flange_radius**2 * self.flange_height
        frustum = math.pi * length / 3.0 * (r0 * r0 + r0 * r1 + r1 * r1)
        hemisphere = 2.0 / 3.0 * math.pi * self.tip_radius**3
        hollow = 0.0 if self.cavity is None else self.cavity.volume(self.flange_height)
        return flange + frustum + hemisphere - hollow

    @property
    def is_hollow(self) -> bool:
        """True when the body has a cavity."""
        return self.cavity is not None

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
        """Signed distance to the body surface, [P] m, negative inside. points: [P, 3] m.

        Exact inside the body (the distance to the nearer of the outer skin and the cavity wall) and for the
        solid body everywhere; outside a hollow body it is a lower bound of the distance.
        """
        outer = self._outer_signed_distance(points)
        if self.cavity is None:
            return outer
        return np.maximum(outer, -self.cavity.signed_distance(points, self.flange_height))

    def _outer_signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Exact signed distance to the outer skin (ignoring the cavity), [P] m. points: [P, 3] m."""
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

    def to_dict(self) -> dict:
        """JSON-serialisable dict of the five lengths, m, plus "cavity" (FingerCavity.to_dict()) when hollow.

        A solid profile's dict has no "cavity" key, so its design hash is what it was before cavities existed.
        """
        d: dict = {k: float(getattr(self, k)) for k in _OUTER_FIELDS}
        if self.cavity is not None:
            d["cavity"] = self.cavity.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> FingerProfile:
        """Inverse of `to_dict`."""
        cavity = d.get("cavity")
        return cls(
            **{k: float(d[k]) for k in _OUTER_FIELDS},
            cavity=None if cavity is None else FingerCavity.from_dict(cavity),
        )


_OUTER_FIELDS = ("flange_radius", "flange_height", "base_radius", "tip_radius", "tip_center_y")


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


# --- The hollow MOE finger's layout -----------------------------------------------------------------------
# Tendons: the published paths (above) run 0.07-0.43 mm inside the cavity, i.e. in air, where nothing can hold
# them. As the published SOFA scene maps its cable points barycentrically onto the mesh, we move each guide
# point above the flange radially outwards onto a cone MOE_HOLLOW_GUIDE_OFFSET inside the wall (measured
# normal to the cavity surface), at the published height and azimuth; the guides in the flange (y = 0 and
# 4.75 mm) are already in silicone and stay where they are published. 0.2 mm: far enough in that every guide
# lies inside the faceted mesh (whose chords cut into the cavity, not the wall), close enough that the moment
# arm is within 0.65 mm of the published one (tests/test_hand.py checks it). The guides are not mesh nodes;
# they are embedded barycentrically, like the sensors (mesh.py).
MOE_HOLLOW_GUIDE_OFFSET = 0.2e-3
# Sensors: at azimuths 45/135/225/315 deg (between the tendons), on the wall's mid-surface (the cavity's taper
# equals the outer cone's, so that is a straight line 2.13 mm from both wall surfaces), y = 10 to 90 mm like
# the solid finger's, 20 points: radius 13.9 mm at y = 10 mm to 8.3 mm at y = 90 mm.
MOE_HOLLOW_SENSOR_START_Y = MOE_SENSOR_START_Y
MOE_HOLLOW_SENSOR_END_Y = MOE_SENSOR_END_Y


def moe_hollow_tendons(profile: FingerProfile, offset: float = MOE_HOLLOW_GUIDE_OFFSET) -> tuple[np.ndarray, ...]:
    """The four MOE tendons of a hollow `profile`, each [21, 3] m: the published paths (moe_tendons) with every
    guide point that lies in the cavity or closer than `offset` (m, normal to the wall) to it moved radially
    outwards to `offset` inside the wall."""
    cavity = profile.cavity
    if cavity is None:
        raise ValueError("moe_hollow_tendons needs a profile with a cavity")
    h = profile.flange_height
    taper = (cavity.end_radius - cavity.base_radius) / (cavity.end_y - h)
    radial_offset = offset * math.sqrt(1.0 + taper**2)
    out = []
    for path in moe_tendons():
        r = np.hypot(path[:, 0], path[:, 2])
        y = path[:, 1]
        if (y > cavity.end_y).any():
            raise ValueError("moe_hollow_tendons: a published guide point lies beyond the conical cavity")
        wall = np.where(y > h, cavity.radius_at(y, h) + radial_offset, 0.0)
        scale = np.maximum(r, wall) / r
        p = path * np.stack([scale, np.ones_like(scale), scale], axis=1)
        out.append(p)
    return tuple(out)


def moe_wall_sensors(profile: FingerProfile) -> tuple[np.ndarray, ...]:
    """The four MOE sensors of a hollow `profile`, each [20, 3] m: on the wall's mid-surface between the
    tendons (see MOE_HOLLOW_* constants). Raises ValueError if the wall is not a parallel-sided cone there."""
    cavity = profile.cavity
    if cavity is None:
        raise ValueError("moe_wall_sensors needs a profile with a cavity")
    y = np.linspace(MOE_HOLLOW_SENSOR_START_Y, MOE_HOLLOW_SENSOR_END_Y, MOE_SENSOR_POINTS)
    r = 0.5 * (profile.cone_radius(y) + cavity.radius_at(y, profile.flange_height))
    return tuple(azimuth_points(r, y, a) for a in MOE_SENSOR_AZIMUTHS_DEG)
