"""Objects the LoD-2 model lacks: parked cars and vans, trees (trunk, branches, leafy crown), shrubs,
bicycles. World frame (local ENU, metres); each call adds triangles to a MeshBuilder.
"""
from __future__ import annotations

import math

import numpy as np

from georef_fg.conventions import FloatArray
from georef_fg.sim.config import WorldEffects
from georef_fg.sim.mesh import LABEL_CLUTTER, LABEL_VEGETATION, MeshBuilder, _Z, prism


def car_box(mb: MeshBuilder, center_xy: FloatArray, heading: FloatArray, ground_z: float, van: bool = False) -> None:
    """A parked car: body 4.4 x 1.8 x 0.85 m (0.25 m clearance) and cabin 2.4 x 1.6 x 0.6 m; a van: one box
    5.2 x 2.0 x 2.15 m (0.25 m clearance) with a lower bonnet 0.9 m long."""
    f = np.array([heading[0], heading[1], 0.0])
    f /= np.linalg.norm(f)
    side = np.cross(_Z, f)
    axes = np.array([f, side, _Z])
    c = np.array([center_xy[0], center_xy[1], ground_z])
    if van:
        mb.box(c + _Z * (0.25 + 1.075) - 0.45 * f, axes, np.array([2.15, 1.0, 1.075]), LABEL_CLUTTER)
        mb.box(c + _Z * (0.25 + 0.45) + 2.15 * f, axes, np.array([0.45, 0.95, 0.45]), LABEL_CLUTTER)
        return
    mb.box(c + _Z * (0.25 + 0.425), axes, np.array([2.2, 0.9, 0.425]), LABEL_CLUTTER)
    mb.box(c + _Z * (1.1 + 0.3) - 0.2 * f, axes, np.array([1.2, 0.8, 0.3]), LABEL_CLUTTER)


def leaf_cloud(mb: MeshBuilder, center: FloatArray, radii: FloatArray, lad: float, leaf_size: float,
               rng: np.random.Generator, label: int = LABEL_VEGETATION) -> int:
    """Randomly oriented equilateral leaves (side leaf_size) uniformly in an ellipsoid (semi-axes radii, m),
    leaf area density `lad` m^2/m^3 (a beam crossing a path of length l inside passes with probability about
    exp(-0.5 lad l)). Returns the number of leaves."""
    radii = np.asarray(radii, float)
    vol = 4.0 / 3.0 * math.pi * float(np.prod(radii))
    area = math.sqrt(3.0) / 4.0 * leaf_size ** 2
    n = int(round(lad * vol / area))
    if n <= 0:
        return 0
    g = rng.normal(size=(n, 3))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    c = np.asarray(center, float) + g * (rng.random(n) ** (1 / 3))[:, None] * radii
    a = rng.normal(size=(n, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = rng.normal(size=(n, 3))
    b -= np.einsum("ij,ij->i", a, b)[:, None] * a
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    ang = np.array([0.0, 2 * math.pi / 3, 4 * math.pi / 3])
    rad = leaf_size / math.sqrt(3.0)
    v = c[:, None, :] + rad * (np.cos(ang)[None, :, None] * a[:, None, :] + np.sin(ang)[None, :, None] * b[:, None, :])
    mb.add(v.reshape(-1, 3), np.arange(3 * n).reshape(n, 3), label)
    return n


def tree(mb: MeshBuilder, base: FloatArray, eff: WorldEffects, rng: np.random.Generator,
         crown_radius_m: float | None = None) -> float:
    """A tree (not in the model): trunk (hexagonal prism, 0.12-0.22 m radius) up into a leafy crown (an
    ellipsoid of radius tree_crown_radius_m from tree_crown_base_m to + tree_crown_height_m, plus a few
    branches). Returns the crown radius."""
    R = rng.uniform(*eff.tree_crown_radius_m) if crown_radius_m is None else crown_radius_m
    z0 = rng.uniform(*eff.tree_crown_base_m)
    H = rng.uniform(*eff.tree_crown_height_m)
    base = np.asarray(base, float)
    rt = rng.uniform(0.12, 0.22)
    prism(mb, base - 0.2 * _Z, z0 + 0.45 * H + 0.2, rt, LABEL_VEGETATION)
    for _ in range(int(rng.integers(3, 6))):              # main branches from the trunk into the crown
        az = rng.uniform(0, 2 * math.pi)
        d = np.array([math.cos(az), math.sin(az), rng.uniform(0.6, 1.2)])
        d /= np.linalg.norm(d)
        start = base + _Z * (z0 + rng.uniform(0.0, 0.3 * H))
        ln = rng.uniform(0.5, 0.8) * R
        side = np.cross(d, _Z)
        side /= np.linalg.norm(side)
        mb.box(start + d * ln / 2, np.array([d, side, np.cross(d, side)]), np.array([ln / 2, 0.06, 0.06]),
               LABEL_VEGETATION)
    leaf_cloud(mb, base + _Z * (z0 + H / 2), np.array([R, R, H / 2]), eff.leaf_area_density, eff.leaf_size_m, rng)
    return R


def bush(mb: MeshBuilder, base: FloatArray, rng: np.random.Generator, eff: WorldEffects) -> float:
    """A shrub: a dense leaf cloud 0.6-1.8 m high (not in the model). Returns its radius."""
    rx = rng.uniform(0.5, 1.2)
    rz = rng.uniform(0.3, 0.9)
    leaf_cloud(mb, np.asarray(base, float) + _Z * rz, np.array([rx, rng.uniform(0.7, 1.0) * rx, rz]),
               3.0 * max(eff.leaf_area_density, 0.1), 0.6 * eff.leaf_size_m, rng)
    return rx


def bicycle(mb: MeshBuilder, center_xy: FloatArray, heading: FloatArray, ground_z: float) -> None:
    """A parked bicycle: two wheels (thin 0.66 m discs as boxes), frame, saddle, handlebar."""
    f = np.array([heading[0], heading[1], 0.0])
    f /= np.linalg.norm(f)
    side = np.cross(_Z, f)
    axes = np.array([f, side, _Z])
    c = np.array([center_xy[0], center_xy[1], ground_z])
    for sgn in (-1.0, 1.0):
        mb.box(c + 0.53 * sgn * f + 0.33 * _Z, axes, np.array([0.33, 0.02, 0.33]), LABEL_CLUTTER)
    mb.box(c + 0.6 * _Z, axes, np.array([0.5, 0.02, 0.03]), LABEL_CLUTTER)
    mb.box(c - 0.2 * f + 0.9 * _Z, axes, np.array([0.13, 0.07, 0.03]), LABEL_CLUTTER)
    mb.box(c + 0.45 * f + 1.0 * _Z, axes, np.array([0.03, 0.3, 0.02]), LABEL_CLUTTER)
