"""Rigid bodies, their surface meshes and the joints that hold them (SI units: m, kg, N, rad, s).

A body's pose is (R, t): world point x = R r + t for a body-frame point r, t the centre of mass. Every joint
maps its own coordinates q (a few numbers, an *increment* dq around the current configuration) to the pose and
gives the first and second derivatives of (R, t) with respect to dq at dq = 0. That is all the world's Newton
solver needs: any energy written in world points x_i = R r_i + t chains to the joint coordinates as

    dE/dq_k       = <dR_k, S> + f . dt_k                          (S = sum_i g_i r_i^T, f = sum_i g_i)
    d2E/dq_k dq_l = J_k^T H J_l + <d2R_kl, S> + f . d2t_kl        (J_k: the vertices' dx/dq_k)

with g_i = dE/dx_i. Joints:

- FreeJoint: 6 coordinates (translation [3] m, rotation vector [3] rad applied on the left of R).
- HingeJoint: angle about a world axis through a pivot; optional detent (a well that holds the joint until a
  set torque) and angle limits (stiff one-sided springs).
- ScrewJoint: a hinge whose body also advances `pitch` m per turn along the axis.
- PrismaticJoint: slide along a world axis.
- FixedJoint: no coordinates (a body welded in place until its breakaway lets it go).

Any joint may carry a `Breakaway(max_force, max_torque)` (or, for hinge/screw, a `release_angle`): after each
step the world measures the wrench the joint exerts on the body and, when it exceeds the limit, the body
continues as a free body with its pose and velocity. A joint may also carry a `drive`: a constant generalized
force along its coordinate (N for prismatic, N m for hinge/screw), a dead load used by tests and tasks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """[3, 3] cross-product matrix: skew(a) @ b = a x b."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotvec_matrix(w: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] of a rotation vector w [3] rad (Rodrigues)."""
    w = np.asarray(w, float)
    th = float(np.linalg.norm(w))
    k = skew(w)
    if th < 1e-8:
        return np.eye(3) + k + 0.5 * k @ k
    return np.eye(3) + math.sin(th) / th * k + (1.0 - math.cos(th)) / th**2 * k @ k


def matrix_rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation vector [3] rad of a rotation matrix [3, 3] (inverse of rotvec_matrix, angle < pi)."""
    c = float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    th = math.acos(c)
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if th < 1e-8:
        return 0.5 * v
    return th / (2.0 * math.sin(th)) * v


# ---------------------------------------------------------------------------------------------------------------
# Surface meshes (closed, outward triangles) and their mass properties
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SurfaceMesh:
    """A closed triangle surface: vertices [V, 3] m, faces [K, 3] int (outward, counter-clockwise)."""

    vertices: np.ndarray
    faces: np.ndarray

    def mass_properties(self, density: float) -> tuple[float, np.ndarray, np.ndarray]:
        """(mass kg, centre of mass [3] m, second moment J = int rho r r^T dV about the centre [3, 3] kg m^2)
        of the solid the surface encloses (divergence theorem over origin tetrahedra)."""
        v, f = np.asarray(self.vertices, float), np.asarray(self.faces)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        vol = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0  # signed tet volumes with the origin
        total = float(vol.sum())
        if not total > 0:
            raise ValueError(f"surface mesh encloses volume {total} m^3: faces must be closed and outward")
        com = (vol[:, None] * (a + b + c) / 4.0).sum(axis=0) / total
        # Second moment of a tet (0, a, b, c): V/20 (sum_i p_i p_i^T + (sum p)(sum p)^T).
        s = a + b + c
        outer = (np.einsum("ni,nj->nij", a, a) + np.einsum("ni,nj->nij", b, b) + np.einsum("ni,nj->nij", c, c)
                 + np.einsum("ni,nj->nij", s, s))
        j0 = (vol[:, None, None] * outer).sum(axis=0) / 20.0
        j_com = j0 - total * np.outer(com, com)
        return density * total, com, density * j_com


def box_mesh(half_extents) -> SurfaceMesh:
    """Axis-aligned box centred at the origin, half extents [3] m: 8 vertices, 12 triangles."""
    hx, hy, hz = (float(h) for h in half_extents)
    if min(hx, hy, hz) <= 0:
        raise ValueError(f"box half extents must be positive, got {half_extents} m")
    v = np.array([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)])
    # vertex index = 4 ix + 2 iy + iz
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # -x, +x
                  [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # -y, +y
                  [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])  # -z, +z
    return SurfaceMesh(v, f)


def cylinder_mesh(radius: float, half_height: float, segments: int = 16) -> SurfaceMesh:
    """Cylinder along z centred at the origin: radius m, half height m, `segments` around."""
    if radius <= 0 or half_height <= 0 or segments < 3:
        raise ValueError(f"cylinder needs radius, half_height > 0 and segments >= 3, got {radius}, "
                         f"{half_height}, {segments}")
    a = 2 * math.pi * np.arange(segments) / segments
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    v = np.concatenate([np.c_[ring, np.full(segments, -half_height)], np.c_[ring, np.full(segments, half_height)],
                        [[0, 0, -half_height], [0, 0, half_height]]])
    n = segments
    i = np.arange(n)
    j = (i + 1) % n
    side = np.concatenate([np.stack([i, j, n + j], 1), np.stack([i, n + j, n + i], 1)])
    bottom = np.stack([np.full(n, 2 * n), j, i], 1)
    top = np.stack([np.full(n, 2 * n + 1), n + i, n + j], 1)
    return SurfaceMesh(v, np.concatenate([side, bottom, top]))


def sphere_mesh(radius: float, subdivisions: int = 1) -> SurfaceMesh:
    """Icosphere of `radius` m (subdivisions 0: 12 vertices, 1: 42, 2: 162)."""
    if radius <= 0:
        raise ValueError(f"sphere radius must be positive, got {radius} m")
    p = (1 + math.sqrt(5)) / 2
    v = [[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
         [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11],
         [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    verts = [np.array(x, float) / np.linalg.norm(x) for x in v]
    faces = f
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(i, j, cache=cache):
            key = (min(i, j), max(i, j))
            if key not in cache:
                m = verts[i] + verts[j]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = new
    return SurfaceMesh(radius * np.array(verts), np.array(faces))


# ---------------------------------------------------------------------------------------------------------------
# Joints
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Breakaway:
    """The joint lets go (the body becomes free) when the wrench it must exert exceeds max_force N or
    max_torque N m (about the centre of mass). inf: never on that account."""

    max_force: float = math.inf
    max_torque: float = math.inf


@dataclass(frozen=True)
class Detent:
    """A hinge detent: a potential well at `angle` rad that holds the joint until the torque `torque` N m.

    E(theta) = A (1 - exp(-u^2 / 2)), u = (theta - angle) / width; its restoring torque peaks at u = 1 with
    A e^(-1/2) / width, so A = torque * width * e^(1/2). Beyond a few widths the lid turns freely.
    """

    torque: float
    angle: float = 0.0
    width: float = math.radians(4.0)

    def energy_derivatives(self, theta: float) -> tuple[float, float, float]:
        """(E J, dE/dtheta N m, d2E/dtheta2 N m/rad)."""
        a = self.torque * self.width * math.exp(0.5)
        u = (theta - self.angle) / self.width
        e = math.exp(-0.5 * u * u)
        return a * (1 - e), a * u * e / self.width, a * (1 - u * u) * e / self.width**2


def _unit_axis(axis) -> np.ndarray:
    """A joint axis [3] as a unit vector; a wrong shape or a zero vector is a ValueError naming it."""
    a = np.asarray(axis, float)
    if a.shape != (3,) or not np.linalg.norm(a) > 0:
        raise ValueError(f"joint axis must be a non-zero 3-vector, got {axis}")
    return a / np.linalg.norm(a)


@dataclass
class Joint:
    """Base class: n coordinates; see the module docstring for the derivative contract."""

    breakaway: Breakaway | None = None
    n: int = field(init=False, default=0)

    def reset(self, rotation: np.ndarray, position: np.ndarray) -> None:
        """Put the joint's body at (R [3, 3], t [3] m)."""
        raise NotImplementedError

    def pose(self, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R [3, 3], t [3] m) at the increment dq [n] from the current configuration."""
        raise NotImplementedError

    def derivatives(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(dR [n, 3, 3], dt [n, 3], d2R [n, n, 3, 3], d2t [n, n, 3]) at dq = 0."""
        raise NotImplementedError

    def commit(self, dq: np.ndarray) -> None:
        """Make current + dq the current configuration."""
        raise NotImplementedError

    def energy(self, dq: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Joint's own energy (detent, limits, drive) at dq: (E J, gradient [n], Hessian [n, n])."""
        return 0.0, np.zeros(self.n), np.zeros((self.n, self.n))

    def released(self, step_angle: float | None = None) -> bool:
        """True when a kinematic release condition (e.g. a screw's release angle) is met."""
        return False

    def predicted_increment(self, velocity: np.ndarray, angular_velocity: np.ndarray, h: float) -> np.ndarray:
        """Increment dq [n] that carries the body on with its velocity [3] m/s and angular velocity [3] rad/s
        (world frame) for h s: the world's first guess of a step (its inertial prediction). Base: stay."""
        return np.zeros(self.n)


@dataclass
class _StoredPoseJoint(Joint):
    """A joint whose configuration is a stored pose (R [3, 3], t [3] m), set by reset(): fixed and free."""

    def __post_init__(self):
        self._r, self._t = np.eye(3), np.zeros(3)

    def reset(self, rotation, position):
        self._r, self._t = np.array(rotation, float), np.array(position, float)


@dataclass
class FixedJoint(_StoredPoseJoint):
    """No coordinates: the body stays where it was put (until a breakaway releases it)."""

    def pose(self, dq):
        return self._r, self._t

    def derivatives(self):
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 0, 3, 3)), np.zeros((0, 0, 3))

    def commit(self, dq):
        pass


@dataclass
class FreeJoint(_StoredPoseJoint):
    """6 coordinates: dq = (translation [3] m, rotation vector [3] rad, R <- exp(w) R)."""

    n: int = field(init=False, default=6)

    def pose(self, dq):
        return rotvec_matrix(dq[3:]) @ self._r, self._t + dq[:3]

    def derivatives(self):
        dr = np.zeros((6, 3, 3))
        dt = np.zeros((6, 3))
        d2r = np.zeros((6, 6, 3, 3))
        e = np.eye(3)
        k = [skew(e[j]) for j in range(3)]
        for j in range(3):
            dt[j] = e[j]
            dr[3 + j] = k[j] @ self._r
            for m in range(3):
                d2r[3 + j, 3 + m] = 0.5 * (k[j] @ k[m] + k[m] @ k[j]) @ self._r
        return dr, dt, d2r, np.zeros((6, 6, 3))

    def predicted_increment(self, velocity, angular_velocity, h):
        return h * np.concatenate([velocity, angular_velocity])  # exactly the body's inertial prediction

    def commit(self, dq):
        self._r, self._t = self.pose(dq)
        # re-orthonormalise: rotations composed over thousands of steps drift from SO(3) by round-off
        u, _, vt = np.linalg.svd(self._r)
        self._r = u @ vt


@dataclass
class HingeJoint(Joint):
    """Rotation by angle theta rad about the world `axis` through `pivot` (m), from the reset pose.

    detent: optional Detent. limits: (low, high) rad, enforced by stiff one-sided springs of `limit_stiffness`
    N m/rad. drive: constant torque N m about the axis. pitch: m per turn of axial travel (ScrewJoint).
    release_angle: the joint lets go once |theta| passes it (a cap unscrewed off its thread), rad.
    """

    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    pivot: tuple[float, float, float] = (0.0, 0.0, 0.0)
    detent: Detent | None = None
    limits: tuple[float, float] = (-math.inf, math.inf)
    limit_stiffness: float = 5.0
    drive: float = 0.0
    pitch: float = 0.0
    release_angle: float = math.inf
    damping: float = 0.0  # N m s/rad, viscous (thread friction of a screw, a lid's hinge)

    def __post_init__(self):
        self.n = 1
        self._a = _unit_axis(self.axis)
        self._p = np.asarray(self.pivot, float)
        self.theta = 0.0
        self._theta_n = 0.0  # at the start of the step (damping)
        self._dt = 1.0
        self._r0, self._t0 = np.eye(3), np.zeros(3)

    def reset(self, rotation, position):
        self._r0, self._t0 = np.array(rotation, float), np.array(position, float)
        self.theta = self._theta_n = 0.0

    def begin_step(self, dt: float) -> None:
        self._theta_n, self._dt = self.theta, dt

    def pose(self, dq):
        th = self.theta + float(dq[0])
        rot = rotvec_matrix(self._a * th)
        t = self._p + rot @ (self._t0 - self._p) + self.pitch / (2 * math.pi) * th * self._a
        return rot @ self._r0, t

    def derivatives(self):
        r, t = self.pose(np.zeros(1))
        k = skew(self._a)
        arm = t - self._p - self.pitch / (2 * math.pi) * self.theta * self._a  # lever of the COM from the axis
        dr = (k @ r)[None]
        dt = (np.cross(self._a, arm) + self.pitch / (2 * math.pi) * self._a)[None]
        d2r = (k @ k @ r)[None, None]
        d2t = np.cross(self._a, np.cross(self._a, arm))[None, None]
        return dr, dt, d2r, d2t

    def predicted_increment(self, velocity, angular_velocity, h):
        return np.array([h * float(np.dot(angular_velocity, self._a))])

    def commit(self, dq):
        self.theta += float(dq[0])

    def energy(self, dq):
        th = self.theta + float(dq[0])
        e, g, h = -self.drive * th, -self.drive, 0.0
        if self.detent is not None:
            de, dg, dh = self.detent.energy_derivatives(th)
            e, g, h = e + de, g + dg, h + dh
        lo, hi = self.limits
        k = self.limit_stiffness
        if th < lo:  # one-sided springs past the limits
            e, g, h = e + 0.5 * k * (lo - th) ** 2, g - k * (lo - th), h + k
        if th > hi:
            e, g, h = e + 0.5 * k * (th - hi) ** 2, g + k * (th - hi), h + k
        if self.damping > 0:  # implicit viscous damping: Rayleigh dissipation c/(2h) (theta - theta_n)^2
            c = self.damping / self._dt
            e += 0.5 * c * (th - self._theta_n) ** 2
            g += c * (th - self._theta_n)
            h += c
        return e, np.array([g]), np.array([[h]])

    def released(self, step_angle=None):
        return abs(self.theta) >= self.release_angle


@dataclass
class ScrewJoint(HingeJoint):
    """A hinge that advances `pitch` m along its axis per turn (a bottle cap on its thread)."""

    pitch: float = 0.002


@dataclass
class PrismaticJoint(Joint):
    """Slide s m along the world `axis` from the reset pose; drive: constant force N along the axis; limits:
    (low, high) m with stiff one-sided springs of limit_stiffness N/m."""

    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    drive: float = 0.0
    limits: tuple[float, float] = (-math.inf, math.inf)
    limit_stiffness: float = 1e4

    def __post_init__(self):
        self.n = 1
        self._a = _unit_axis(self.axis)
        self.s = 0.0
        self._r0, self._t0 = np.eye(3), np.zeros(3)

    def reset(self, rotation, position):
        self._r0, self._t0 = np.array(rotation, float), np.array(position, float)
        self.s = 0.0

    def pose(self, dq):
        return self._r0, self._t0 + (self.s + float(dq[0])) * self._a

    def derivatives(self):
        return np.zeros((1, 3, 3)), self._a[None].copy(), np.zeros((1, 1, 3, 3)), np.zeros((1, 1, 3))

    def predicted_increment(self, velocity, angular_velocity, h):
        return np.array([h * float(np.dot(velocity, self._a))])

    def commit(self, dq):
        self.s += float(dq[0])

    def energy(self, dq):
        s = self.s + float(dq[0])
        e, g, h = -self.drive * s, -self.drive, 0.0
        lo, hi = self.limits
        k = self.limit_stiffness
        if s < lo:
            e, g, h = e + 0.5 * k * (lo - s) ** 2, g - k * (lo - s), h + k
        if s > hi:
            e, g, h = e + 0.5 * k * (s - hi) ** 2, g + k * (s - hi), h + k
        return e, np.array([g]), np.array([[h]])


# ---------------------------------------------------------------------------------------------------------------
# Rigid body
# ---------------------------------------------------------------------------------------------------------------


class RigidBody:
    """A rigid object: a closed surface (body frame, m), a density or mass, a joint and a pose.

    >>> cube = RigidBody("cube", box_mesh([0.01] * 3), density=500.0, position=(0, 0, 0.05))

    mass: kg (overrides density), friction: Coulomb coefficient of this body's surface (a contact uses the
    product-free mean of the two sides' coefficients, see World). The mesh is re-centred on its centre of mass.
    """

    def __init__(self, name: str, mesh: SurfaceMesh, *, density: float = 1000.0, mass: float | None = None,
                 joint: Joint | None = None, rotation=None, position=(0.0, 0.0, 0.0), friction: float = 0.5):
        m, com, j = mesh.mass_properties(1.0)
        rho = density if mass is None else mass / m
        if not rho > 0:
            raise ValueError(f"body {name!r}: density/mass must be positive, got density {density}, mass {mass}")
        self.name = name
        self.local_vertices = np.asarray(mesh.vertices, float) - com  # [V, 3] m about the centre of mass
        self.faces = np.asarray(mesh.faces, np.int64)
        self.mass = float(m * rho)
        _, _, self.second_moment = SurfaceMesh(self.local_vertices, self.faces).mass_properties(rho)
        self.friction = float(friction)
        self.joint = joint if joint is not None else FreeJoint()
        r = np.eye(3) if rotation is None else np.asarray(rotation, float)
        self.joint.reset(r, np.asarray(position, float) + r @ com)
        self.velocity = np.zeros(3)  # m/s of the centre of mass
        self.angular_velocity = np.zeros(3)  # rad/s, world frame
        self.external_force = np.zeros(3)  # N at the centre of mass (dead load)
        self.broken = False  # its breakaway has let go

    @property
    def inertia(self) -> np.ndarray:
        """World-frame inertia tensor about the centre of mass [3, 3] kg m^2."""
        r, _ = self.pose()
        jb = self.second_moment
        return r @ (np.trace(jb) * np.eye(3) - jb) @ r.T

    def pose(self, dq: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(R [3, 3], t [3] m): centre of mass and orientation, at increment dq of the joint coordinates."""
        return self.joint.pose(np.zeros(self.joint.n) if dq is None else dq)

    def matrix(self) -> np.ndarray:
        """[4, 4] body -> world (origin at the centre of mass)."""
        r, t = self.pose()
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = r, t
        return m

    def vertices(self, dq: np.ndarray | None = None) -> np.ndarray:
        """World surface vertices [V, 3] m."""
        r, t = self.pose(dq)
        return self.local_vertices @ r.T + t

    def release(self) -> None:
        """Replace the joint by a free one at the current pose (breakaway or release angle reached)."""
        r, t = self.pose()
        free = FreeJoint()
        free.reset(r, t)
        self.joint = free
        self.broken = True
