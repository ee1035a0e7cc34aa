"""Analytic stand-in for the simulator: a tapered beam bent by two tendon pairs, optionally pushed.

For tests and smoke benchmarks while the FEM dataset does not exist. It is not physics: the centre line
bends with a curvature that grows toward the tip (so constant curvature is not exact), the beam shortens
axially with tendon pull, a push adds a moment (extra bending beyond the push point) and a smooth local dent.
Sensor strains are the relative length changes of 4 sensor polylines mapped through the same deformation, so
strains and shape are consistent the way the FEM data is.
"""

from __future__ import annotations

import numpy as np

from kinesoft.shape.samples import ShapeSamples, canonical_hash


def tapered_beam_mesh(
    length: float = 0.12,
    radius_base: float = 0.016,
    radius_tip: float = 0.009,
    n_levels: int = 12,
    n_around: int = 10,
    n_layers: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Structured point set and outward surface triangles of a tapered cylinder along +y.

    Returns vertices [N, 3] m (N = n_levels * (1 + n_layers * n_around)) and faces [K, 3] int64 (outer
    layer quads split in two, plus fans closing base and tip). Base at y = 0.
    """
    ys = np.linspace(0.0, length, n_levels)
    ang = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    per = 1 + n_layers * n_around
    verts = []
    for y in ys:
        r = radius_base + (radius_tip - radius_base) * y / length
        verts.append([0.0, y, 0.0])
        for layer in range(1, n_layers + 1):
            rl = r * layer / n_layers
            verts.extend([[rl * np.cos(a), y, rl * np.sin(a)] for a in ang])
    v = np.asarray(verts, dtype=np.float64)

    def outer(level: int, k: int) -> int:
        return level * per + 1 + (n_layers - 1) * n_around + (k % n_around)

    faces = []
    for lv in range(n_levels - 1):
        for k in range(n_around):
            a, b, c, d = outer(lv, k), outer(lv, k + 1), outer(lv + 1, k + 1), outer(lv + 1, k)
            # Angle increases from +x to +z; with y up, (a, d, c) winds counter-clockwise seen from outside.
            faces += [[a, d, c], [a, c, b]]
    top, base = (n_levels - 1) * per, 0
    for k in range(n_around):
        faces.append([top, outer(n_levels - 1, k + 1), outer(n_levels - 1, k)])
        faces.append([base, outer(0, k), outer(0, k + 1)])
    return v, np.asarray(faces, dtype=np.int64)


def _sensor_lines(length: float, radius_base: float, radius_tip: float, n_pts: int = 16) -> list[np.ndarray]:
    """4 sensors between the tendons (at 45 + 90k degrees), 55 % of the local radius, y from 8 % to 85 %."""
    ys = np.linspace(0.08 * length, 0.85 * length, n_pts)
    r = 0.55 * (radius_base + (radius_tip - radius_base) * ys / length)
    lines = []
    for k in range(4):
        a = np.pi / 4 + k * np.pi / 2
        lines.append(np.stack([r * np.cos(a), ys, r * np.sin(a)], axis=1))
    return lines


def _deform(
    p: np.ndarray, kappa: np.ndarray, growth: float, axial: float, y0: float, length: float,
    push: tuple[np.ndarray, np.ndarray, float] | None,
) -> np.ndarray:
    """Map rest points [P, 3] to deformed points [P, 3] (all m).

    kappa: [2] (x, z) base curvature 1/m; curvature at arc length s is kappa * (1 + growth * s / length);
    axial: uniform axial strain of the bending part; push: (centre [3] m, force-like vector [3] m, radius m).
    """
    q = p.copy()
    moment = np.zeros(2)
    y_push = 0.0
    if push is not None:
        c, f, rad = push
        w = np.exp(-np.sum((p - c) ** 2, axis=1) / (2 * rad**2))
        q = q + w[:, None] * f[None, :]  # local dent, in the rest frame
        moment = 800.0 * np.array([f[0], f[2]])  # lateral push bends the part below the push point
        y_push = float(c[1])
    s_grid = np.linspace(0.0, length * 1.2, 400)
    prof = 1.0 + growth * s_grid / length
    k_grid = kappa[None, :] * prof[:, None] + moment[None, :] * np.clip(y_push - y0 - s_grid, 0, None)[:, None] / length
    # Bending-plane angles (x and z components) integrated along the arc; small-coupling approximation:
    # the tangent tilts by the integrated curvature vector.
    dth = np.concatenate([np.zeros((1, 2)), np.cumsum(0.5 * (k_grid[1:] + k_grid[:-1]) * np.diff(s_grid)[:, None], 0)])
    th_norm = np.linalg.norm(dth, axis=1)
    safe = np.maximum(th_norm, 1e-12)
    dirs = dth / safe[:, None]
    tang = np.stack(
        [np.sin(th_norm) * dirs[:, 0], np.cos(th_norm), np.sin(th_norm) * dirs[:, 1]], axis=1
    )
    cen = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (tang[1:] + tang[:-1]) * np.diff(s_grid)[:, None], 0)])
    s = np.clip(q[:, 1] - y0, 0.0, None) * (1.0 + axial)
    out = q.copy()
    m = q[:, 1] > y0
    if not np.any(m):
        return out
    sm = s[m]
    idx = np.clip(np.searchsorted(s_grid, sm) - 1, 0, len(s_grid) - 2)
    t = (sm - s_grid[idx]) / (s_grid[idx + 1] - s_grid[idx])

    def lerp(a: np.ndarray) -> np.ndarray:
        return a[idx] * (1 - t[:, None]) + a[idx + 1] * t[:, None]

    centre = lerp(cen) + np.array([0.0, y0, 0.0])
    tn = lerp(tang)
    tn /= np.linalg.norm(tn, axis=1, keepdims=True)
    # Rotate the cross-section offset (x, 0, z) with the minimal rotation taking +y to the tangent.
    off = np.stack([q[m, 0], np.zeros(m.sum()), q[m, 2]], axis=1)
    ey = np.array([0.0, 1.0, 0.0])
    axis = np.cross(ey, tn)
    sin_a = np.linalg.norm(axis, axis=1)
    cos_a = tn[:, 1]
    ax = axis / np.maximum(sin_a, 1e-12)[:, None]
    rot = (
        off * cos_a[:, None]
        + np.cross(ax, off) * sin_a[:, None]
        + ax * np.sum(ax * off, axis=1, keepdims=True) * (1 - cos_a)[:, None]
    )
    out[m] = centre + rot
    return out


def make_bent_finger_samples(
    n_trajectories: int = 8,
    steps: int = 12,
    push_fraction: float = 0.5,
    seed: int = 0,
    n_levels: int = 12,
    n_around: int = 10,
    n_layers: int = 2,
    max_curvature: float = 12.0,
    growth_range: tuple[float, float] = (0.5, 0.5),
    strain_noise: float = 0.0,
) -> ShapeSamples:
    """Synthetic dataset of n_trajectories x steps samples of a bent tapered finger (R = product).

    Servo-like commands follow smooth random paths per trajectory; in `push_fraction` of the trajectories a
    push acts during the second half. max_curvature: 1/m (12 / m bends a 0.12 m beam by ~80 degrees).
    growth_range: per-trajectory curvature growth toward the tip; a range > 0 makes part of the shape
    unobservable from the strains (like unmodelled material variation); fixed (default) makes tendon-only
    shapes a deterministic function of the strains.
    Returns ShapeSamples with rest_vertices [N, 3] m, vertices [R, N, 3] f4 m, sensor_strain [R, 4] f4,
    trajectory [R], push_force [R, 3] N, and a design dict holding the 4 sensor polylines.
    """
    length, rb, rt = 0.12, 0.016, 0.009
    y0 = 0.006  # mount flange: nothing below it moves
    rng = np.random.default_rng(seed)
    rest, faces = tapered_beam_mesh(length, rb, rt, n_levels, n_around, n_layers)
    sensors = _sensor_lines(length, rb, rt)
    sens_len0 = [np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)) for p in sensors]
    n_push = int(round(push_fraction * n_trajectories))
    pushed_traj = set(rng.permutation(n_trajectories)[:n_push].tolist())
    verts, strains, trajs, forces, tensions, moduli = [], [], [], [], [], []
    for r in range(n_trajectories):
        phase = rng.uniform(0, 2 * np.pi, 2)
        freq = rng.uniform(0.5, 1.5, 2)
        amp = rng.uniform(0.3, 1.0, 2)
        growth = rng.uniform(*growth_range)
        modulus = rng.uniform(0.12e6, 0.25e6)
        push_c = rest[rng.integers(len(rest))].copy()
        push_dir = rng.normal(size=3)
        push_dir[1] = 0.3 * push_dir[1]
        push_dir /= np.linalg.norm(push_dir)
        push_rad = rng.uniform(0.01, 0.02)
        for t in range(steps):
            tau = t / max(steps - 1, 1)
            a = amp * np.sin(2 * np.pi * freq * tau + phase)  # [2] servo-like, in [-1, 1]
            kappa = max_curvature * a
            axial = -0.02 * np.sum(np.abs(a))
            push = None
            force = np.zeros(3)
            if r in pushed_traj and t >= steps // 2:
                mag = 0.004 * np.sin(np.pi * (t - steps // 2 + 1) / (steps - steps // 2 + 1))
                push = (push_c, mag * push_dir, push_rad)
                force = 2.0 * mag / 0.004 * push_dir  # N, for bookkeeping only
            v = _deform(rest, kappa, growth, axial, y0, length, push)
            sv = [_deform(p, kappa, growth, axial, y0, length, push) for p in sensors]
            lengths = [np.sum(np.linalg.norm(np.diff(q, axis=0), axis=1)) for q in sv]
            e = np.asarray(lengths) / np.asarray(sens_len0) - 1.0
            if strain_noise > 0:
                e = e + rng.normal(scale=strain_noise, size=e.shape)
            verts.append(v)
            strains.append(e)
            trajs.append(r)
            forces.append(force)
            tensions.append(np.array([a[0], -a[0], a[1], -a[1]]).clip(0, None) * 5.0)
            moduli.append(modulus)
    design = {
        "name": "synthetic-tapered-beam",
        "length": length,
        "radius": [rb, rt],
        "fixed": {"y_max": y0},
        "sensors": [p.tolist() for p in sensors],
    }
    return ShapeSamples(
        rest_vertices=rest,
        surface_faces=faces,
        vertices=np.asarray(verts, dtype=np.float32),
        sensor_strain=np.asarray(strains, dtype=np.float32),
        trajectory=np.asarray(trajs, dtype=np.int64),
        push_force=np.asarray(forces, dtype=np.float32),
        tendon_tension=np.asarray(tensions, dtype=np.float32),
        youngs_modulus=np.asarray(moduli, dtype=np.float64),
        design=design,
        design_hash=canonical_hash(design),
    )
