"""Controlled fault injection (issue 8): model errors, clutter near facades, a burst of pose outliers.

All faults are configured in `georef_fg.sim.config.FaultsConfig` (defaults: none). Frames: world = local ENU
(m), scanner frame as in conventions.py (p_b = R_bs p_s + t_bs, p_w = t + R p_b).

- `apply_model_faults(world, cfg, source)`: a copy of the World whose model surfaces lack a building, have one
  facade moved along its outward normal, or one facade tilted about its bottom edge. The true mesh is unchanged,
  so the scanners still see the true building where the model is wrong.
- Clutter (`clutter_kind`):
  * "objects" (default): `ClutterObjects` -- thin vertical panels parallel to the (unfaulted) model walls, at
    U(clutter_offset_m) in front of them (outward normal), in cells of U(clutter_object_size_m) width and
    height tiling each wall: shop signs, awnings, vegetation, people, bins; objects the model lacks. Each cell
    has a random key; the cells with key < coverage carry a panel, so a larger coverage only adds panels.
    `add_clutter` casts every measured ray against the panels: a ray that meets a panel before its measured
    range is OCCLUDED, its point replaced by the panel point on the same ray (range noise added); nothing is
    added, so the share of clutter points survives the voxel subsampling. The panels are fixed in the world:
    consecutive epochs see the same objects. Coverage: clutter_share_of = "facade": the share of the wall area
    covered (about the share of wall points replaced); "all": calibrated by `ClutterObjects.calibrate` on
    pilot epochs (bisection on the coverage) so that clutter_share of ALL measured points are clutter points.
  * "scatter": per scanner and epoch, round(share * M) extra points (M: all measured points, or with
    clutter_share_of = "facade" those near a model wall), each seeded at a measured point that lies within
    `clutter_near_facade_m` of a model wall and displaced along that wall's normal towards the sensor by
    U(clutter_offset_m). A clutter point carries its seed point's time; the returned points are sorted by time
    (stable). Measured: after the 25 cm voxel subsampling 20 % extra raw points become ~46 % of the points and
    more than half of every facade's points (the scattered points fill voxels in front of the wall that the
    dense wall points share), so this model is far harsher than its share says.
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


#: a ray meeting a clutter panel this much before its measured range is occluded (m)
OCCLUSION_MARGIN_M = 0.01
#: epochs (over the whole trajectory) the coverage calibration of clutter_share_of = "all" scans
PILOT_EPOCHS = 16


def _point_in_polygon(uv: FloatArray, poly_uv: FloatArray) -> np.ndarray:
    """(N,) bool: even-odd rule for points uv (N,2) in the polygon poly_uv (M,2)."""
    a, b = poly_uv, np.roll(poly_uv, -1, axis=0)
    y = uv[:, 1:2]
    strad = (a[:, 1] > y) != (b[:, 1] > y)
    xc = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / np.where(strad, b[:, 1] - a[:, 1], 1.0)
    return (np.sum(strad & (uv[:, :1] < xc), axis=1) % 2) == 1


def _segments(lo: float, hi: float, size: tuple[float, float], rng: np.random.Generator) -> FloatArray:
    """Cut [lo, hi] into consecutive pieces of length U(size) (the last one shorter): (S,2) bounds."""
    edges = [lo]
    a, b = min(size), max(size)
    while edges[-1] < hi - 1e-9:
        edges.append(min(hi, edges[-1] + float(rng.uniform(a, b))))
    e = np.asarray(edges)
    return np.column_stack([e[:-1], e[1:]])


class ClutterObjects:
    """Candidate clutter panels in front of model walls; the active ones (key < coverage) occlude rays.

    corners (P,4,3) world m, keys (P,) U(0,1), depth (P,) m in front of the wall, facade (P,) index into
    walls.facades. `coverage` None until set (clutter_share_of = "all": by `calibrate`)."""

    def __init__(self, walls, cfg: FaultsConfig, rng: np.random.Generator, source=None) -> None:
        if cfg.clutter_share >= 1.0:
            raise ConfigError("simulation.faults.clutter_share: clutter objects replace points, the share must "
                              f"be < 1 (got {cfg.clutter_share})", source)
        a, b = cfg.clutter_object_size_m
        if min(a, b) <= 0:
            raise ConfigError("simulation.faults.clutter_object_size_m: sizes must be > 0", source)
        lo, hi = sorted(cfg.clutter_offset_m)
        corners, depth, fac = [], [], []
        for i, f in enumerate(walls.facades):
            n = np.asarray(f.plane.n, float)
            u = np.cross([0.0, 0.0, 1.0], n)
            if np.linalg.norm(u) < 1e-6:
                continue
            u /= np.linalg.norm(u)
            v = np.cross(n, u)
            P = np.asarray(f.polygon, float)
            o = P.mean(axis=0)
            o = o - (n @ o - f.plane.d) * n                      # on the plane
            uv = np.column_stack([(P - o) @ u, (P - o) @ v])
            su = _segments(uv[:, 0].min(), uv[:, 0].max(), (a, b), rng)
            sv = _segments(uv[:, 1].min(), uv[:, 1].max(), (a, b), rng)
            U0, V0 = np.meshgrid(np.arange(len(su)), np.arange(len(sv)), indexing="ij")
            cu, cv = su[U0.ravel()], sv[V0.ravel()]
            ctr = np.column_stack([cu.mean(axis=1), cv.mean(axis=1)])
            ok = _point_in_polygon(ctr, uv)
            cu, cv = cu[ok], cv[ok]
            d = rng.uniform(lo, hi, len(cu))
            for (u0, u1), (v0, v1), dk in zip(cu, cv, d):
                base = o + dk * n
                corners.append([base + u0 * u + v0 * v, base + u1 * u + v0 * v, base + u1 * u + v1 * v,
                                base + u0 * u + v1 * v])
            depth.append(d)
            fac.append(np.full(len(cu), i))
        self.corners = np.asarray(corners, float).reshape(-1, 4, 3)
        self.depth = np.concatenate(depth) if depth else np.zeros(0)
        self.facade = np.concatenate(fac).astype(np.int64) if fac else np.zeros(0, np.int64)
        self.keys = rng.uniform(0.0, 1.0, len(self.corners))
        self.walls = walls
        self._scene = None
        self.coverage: float | None = None
        if cfg.clutter_share_of == "facade":
            self.set_coverage(cfg.clutter_share)

    @property
    def active(self) -> np.ndarray:
        """(P,) bool: panels present at the current coverage."""
        return self.keys < (self.coverage or 0.0)

    def set_coverage(self, coverage: float) -> None:
        self.coverage = float(coverage)
        self._scene = self._build(self.active)

    def _build(self, mask: np.ndarray):
        from georef_fg._o3d import o3d

        C = self.corners[mask]
        if not len(C):
            return None
        V = C.reshape(-1, 3)
        q = 4 * np.arange(len(C))[:, None]
        T = np.concatenate([q + [0, 1, 2], q + [0, 2, 3]])
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(T.astype(np.uint32)))
        return scene

    @staticmethod
    def _cast(scene, origins: FloatArray, dirs: FloatArray) -> FloatArray:
        if scene is None or not len(origins):
            return np.full(len(origins), np.inf)
        from georef_fg._o3d import o3d

        rays = np.ascontiguousarray(np.hstack([origins, dirs]), dtype=np.float32)
        return scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)["t_hit"].numpy().astype(float)

    def occluded_range(self, origins: FloatArray, dirs: FloatArray) -> FloatArray:
        """(N,) distance along the unit rays to the first active panel (inf: none)."""
        return self._cast(self._scene, origins, dirs)

    def calibrate(self, rays: list[tuple[FloatArray, FloatArray, FloatArray]], share: float) -> float:
        """Coverage at which `share` of the pilot rays (origins (N,3), unit dirs (N,3), measured ranges (N,))
        are occluded: bisection (the occluded share grows with the coverage: panels are only added)."""
        O = np.concatenate([r[0] for r in rays]) if rays else np.zeros((0, 3))
        D = np.concatenate([r[1] for r in rays]) if rays else np.zeros((0, 3))
        R = np.concatenate([r[2] for r in rays]) if rays else np.zeros(0)

        def frac(c: float) -> float:
            th = self._cast(self._build(self.keys < c), O, D)
            return float(np.mean(th < R - OCCLUSION_MARGIN_M)) if R.size else 0.0

        lo, hi = 0.0, 1.0
        if frac(1.0) < share:
            log.warning("clutter objects cover every wall and occlude %.1f %% of the pilot points < %.1f %%",
                        100 * frac(1.0), 100 * share)
            lo = 1.0
        else:
            for _ in range(20):
                mid = 0.5 * (lo + hi)
                if frac(mid) < share:
                    lo = mid
                else:
                    hi = mid
        self.set_coverage(hi if lo < 1.0 else 1.0)
        log.info("clutter objects: coverage %.3f of the wall cells for %.1f %% of the pilot points",
                 self.coverage, 100 * share)
        return self.coverage


def clutter_source(walls, cfg: FaultsConfig, rng: np.random.Generator, source=None):
    """What `add_clutter` needs for cfg.clutter_kind: the walls (scatter) or their ClutterObjects (objects)."""
    return ClutterObjects(walls, cfg, rng, source) if cfg.clutter_kind == "objects" else walls


def epoch_rays(measured: list[tuple[FloatArray, FloatArray]], scanners, t: FloatArray, R: FloatArray
               ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per-scanner measured points (scanner frame) at body pose (t, R) -> world ray origins, unit directions
    and ranges, all scanners stacked (for ClutterObjects.calibrate)."""
    O, D, L = [], [], []
    for sc, (p, _) in zip(scanners, measured):
        r = np.linalg.norm(p, axis=1)
        O.append(np.broadcast_to(t + R @ sc.t_bs, p.shape))
        D.append((p / np.maximum(r, 1e-12)[:, None]) @ (R @ sc.R_bs).T)
        L.append(r)
    return np.concatenate(O), np.concatenate(D), np.concatenate(L)


def add_clutter(points_s: FloatArray, frac: FloatArray, R_bs: FloatArray, t_bs: FloatArray, t: FloatArray,
                R: FloatArray, walls, cfg: FaultsConfig, rng: np.random.Generator, range_noise_m: float = 0.0
                ) -> tuple[FloatArray, FloatArray, int]:
    """One scanner's epoch points (M,3) scanner frame + firing fractions (M,) -> the same with clutter (and
    the number of clutter points). `walls`: `clutter_source(...)` -- ClutterObjects ("objects": occluded
    points replaced, range noise N(0, range_noise_m)) or the BuildingModel of the (unfaulted) model walls
    ("scatter": points appended); t, R: body pose."""
    m = points_s.shape[0]
    if cfg.clutter_share <= 0 or m == 0:
        return points_s, frac, 0
    if isinstance(walls, ClutterObjects):
        r = np.linalg.norm(points_s, axis=1)
        d_s = points_s / np.maximum(r, 1e-12)[:, None]
        th = walls.occluded_range(np.broadcast_to(t + R @ t_bs, points_s.shape), d_s @ (R @ R_bs).T)
        hit = np.flatnonzero(th < r - OCCLUSION_MARGIN_M)
        if not hit.size:
            return points_s, frac, 0
        pts = np.array(points_s, float, copy=True)
        rr = th[hit] + (rng.normal(0.0, range_noise_m, hit.size) if range_noise_m > 0 else 0.0)
        pts[hit] = d_s[hit] * rr[:, None]
        return pts, frac, int(hit.size)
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
