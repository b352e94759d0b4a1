"""Controlled fault injection (issue 8): model errors, clutter near facades, a burst of pose outliers.

All faults are configured in `georef_fg.sim.config.FaultsConfig` (defaults: none). Frames: world = local ENU
(m), scanner frame as in conventions.py (p_b = R_bs p_s + t_bs, p_w = t + R p_b).

- `apply_model_faults(world, cfg, source)`: a copy of the World whose model surfaces lack a building, have one
  facade moved along its outward normal, or one facade tilted about its bottom edge. The true mesh is unchanged,
  so the scanners still see the true building where the model is wrong.
- `add_clutter(...)`: per scanner and epoch, round(share * M) extra points (M: all measured points, or with
  clutter_share_of = "facade" those near a model wall), each seeded at a measured point that
  lies within `clutter_near_facade_m` of a model wall and displaced along that wall's normal towards the sensor
  by U(clutter_offset_m) (vegetation, signs, people in front of the facade: points the model lacks). A clutter
  point carries its seed point's time; the returned points are sorted by time (stable).
- `pose_outlier_mask(times, cfg)` / `apply_pose_outliers(series, cfg)`: the offset added to the pose
  information in epochs start <= t < start + duration.
"""
from __future__ import annotations

import dataclasses
import logging
import math

import numpy as np

from georef_fg.conventions import FloatArray
from georef_fg.errors import ConfigError
from georef_fg.sim.config import FaultsConfig

log = logging.getLogger(__name__)


def _rotation_about(axis: FloatArray, angle: float) -> FloatArray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def moved_polygon(poly: FloatArray, normal: FloatArray, offset_m: float) -> FloatArray:
    """Polygon (M,3) shifted by offset_m along the unit normal."""
    return np.asarray(poly, float) + float(offset_m) * np.asarray(normal, float)


def tilted_polygon(poly: FloatArray, normal: FloatArray, angle_deg: float) -> FloatArray:
    """Polygon (M,3) rotated about its first edge (a wall's bottom edge) so its top leans along +normal."""
    p = np.asarray(poly, float)
    a = p[1] - p[0]
    a = a / np.linalg.norm(a)
    sign = 1.0 if np.dot(np.cross(a, [0.0, 0.0, 1.0]), normal) >= 0 else -1.0
    R = _rotation_about(a, sign * math.radians(angle_deg))
    return p[0] + (p - p[0]) @ R.T


def apply_model_faults(world, cfg: FaultsConfig, source=None):
    """World -> a copy with the model faults applied to `surfaces`/`buildings` (true mesh shared, unchanged)."""
    from georef_fg.sim.world import ModelSurface, polygon_normal

    if not (cfg.missing_building or cfg.moved_facade or cfg.moved_facade_m or cfg.tilted_facade
            or cfg.tilted_facade_deg):
        return world
    if "model" in world.info:
        raise ConfigError("simulation.faults: model faults are supported for procedural worlds only", source)
    if cfg.moved_facade_m and not cfg.moved_facade:
        raise ConfigError("simulation.faults.moved_facade: a facade id is needed with moved_facade_m", source)
    if cfg.tilted_facade_deg and not cfg.tilted_facade:
        raise ConfigError("simulation.faults.tilted_facade: a facade id is needed with tilted_facade_deg", source)
    ids = {s.id for s in world.surfaces}
    for key in ("moved_facade", "tilted_facade"):
        fid = getattr(cfg, key)
        if fid and fid not in ids:
            raise ConfigError(f"simulation.faults.{key}: no surface {fid!r} in the model", source)
    surfaces = list(world.surfaces)
    buildings = list(world.buildings)
    if cfg.missing_building:
        drop = {b.id for b in buildings if b.id == cfg.missing_building or b.parent_id == cfg.missing_building}
        if not drop:
            raise ConfigError(f"simulation.faults.missing_building: no building {cfg.missing_building!r}", source)
        surfaces = [s for s in surfaces if s.building_id not in drop]
        buildings = [b for b in buildings if b.id not in drop]
        for key in ("moved_facade", "tilted_facade"):
            if getattr(cfg, key) and getattr(cfg, key) not in {s.id for s in surfaces}:
                raise ConfigError(f"simulation.faults.{key}: facade is on the missing building", source)
    out = []
    for s in surfaces:
        poly = s.polygon
        if s.id == cfg.moved_facade and cfg.moved_facade_m:
            poly = moved_polygon(poly, polygon_normal(poly), cfg.moved_facade_m)
        if s.id == cfg.tilted_facade and cfg.tilted_facade_deg:
            poly = tilted_polygon(poly, polygon_normal(poly), cfg.tilted_facade_deg)
        out.append(s if poly is s.polygon else ModelSurface(s.id, s.kind, s.building_id, poly))
    log.info("model faults: %s", cfg.model_dump())
    return dataclasses.replace(world, surfaces=out, buildings=buildings)


def add_clutter(points_s: FloatArray, frac: FloatArray, R_bs: FloatArray, t_bs: FloatArray, t: FloatArray,
                R: FloatArray, walls, cfg: FaultsConfig, rng: np.random.Generator
                ) -> tuple[FloatArray, FloatArray, int]:
    """One scanner's epoch points (M,3) scanner frame + firing fractions (M,) -> the same with the clutter
    points appended (and their count). `walls`: BuildingModel of the (unfaulted) model walls; t, R: body pose."""
    m = points_s.shape[0]
    if cfg.clutter_share <= 0 or m == 0:
        return points_s, frac, 0
    o_w = t + R @ t_bs
    p_w = (points_s @ R_bs.T + t_bs) @ R.T + t
    idx, closest, dist = walls.closest_facade(p_w)
    near = np.flatnonzero(dist <= cfg.clutter_near_facade_m)
    n_extra = int(round(cfg.clutter_share * (m if cfg.clutter_share_of == "all" else near.size)))
    if near.size == 0 or n_extra == 0:
        return points_s, frac, 0
    pick = near[rng.integers(0, near.size, n_extra)]
    normals = np.array([f.plane.n for f in walls.facades])[idx[pick]]
    side = np.sign(np.einsum("ij,ij->i", o_w - p_w[pick], normals))
    side[side == 0] = 1.0
    a, b = cfg.clutter_offset_m
    d = rng.uniform(min(a, b), max(a, b), n_extra)
    q_w = p_w[pick] + (side * d)[:, None] * normals
    q_s = ((q_w - t) @ R - t_bs) @ R_bs            # R^T, R_bs^T applied row-wise
    pts, fr = np.concatenate([points_s, q_s]), np.concatenate([frac, frac[pick]])
    order = np.argsort(fr, kind="stable")       # times stay sorted; a clutter point follows its seed point
    return pts[order], fr[order], n_extra


def pose_outlier_mask(times_s: FloatArray, cfg: FaultsConfig) -> np.ndarray:
    """(K,) bool: epochs that get the pose outlier offset."""
    t = np.asarray(times_s, float)
    if cfg.pose_outlier_duration_s <= 0 or not np.any(np.asarray(cfg.pose_outlier_m) != 0):
        return np.zeros(t.shape, bool)
    return (t >= cfg.pose_outlier_start_s) & (t < cfg.pose_outlier_start_s + cfg.pose_outlier_duration_s)


def apply_pose_outliers(series, cfg: FaultsConfig):
    """PoseSeries -> a copy with the outlier offset (world frame, m) added in the burst epochs."""
    mask = pose_outlier_mask(series.times_s, cfg)
    if not mask.any():
        return series
    t = np.array(series.t, float, copy=True)
    t[mask] += np.asarray(cfg.pose_outlier_m, float)
    return dataclasses.replace(series, t=t)
