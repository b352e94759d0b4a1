"""A real LoD-2 model as the model; the true world is made from it with the same generalisation effects.

- model: the CityGML file clipped to the waypoints' bounding box + margin (read with read_citygml in the
  scenario's frame);
- DTM: derived from the model's GroundSurfaces (their vertices are the terrain heights at the footprints):
  linear interpolation between footprints (Delaunay), nearest value outside their hull, on a 1 m grid;
- true world: every wall shifted/tilted (per WorldEffects), with window/door openings and balconies where
  the wall is a plain vertical quadrilateral or gable pentagon over a horizontal bottom edge; roofs as in the
  model; true terrain = DTM + roughness on a 0.25 m grid; parked cars beside the route, off the footprints.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from georef_fg.conventions import FloatArray
from georef_fg.sim.config import CityGMLWorld, PlatformConfig
from georef_fg.sim import world as W

log = logging.getLogger(__name__)


def _bottom_first(poly: FloatArray) -> FloatArray | None:
    """Rotate a wall ring so that its first edge is the horizontal bottom edge; None if it has none."""
    n = len(poly)
    zmin = poly[:, 2].min()
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        if abs(a[2] - zmin) < 0.05 and abs(b[2] - zmin) < 0.05 and np.linalg.norm((b - a)[:2]) > 0.5:
            return np.roll(poly, -i, axis=0)
    return None


def _plain_wall(poly: FloatArray) -> bool:
    """Quad or gable pentagon whose non-bottom vertices all lie above the ends of the bottom edge."""
    if len(poly) not in (4, 5):
        return False
    e = poly[1] - poly[0]
    L = np.linalg.norm(e[:2])
    u = (poly - poly[0])[:, :2] @ (e[:2] / L)
    return bool(abs(u[2] - L) < 0.05 and abs(u[-1]) < 0.05 and np.all(u[2:] > -0.05) and np.all(u[2:] < L + 0.05))


def citygml_world(cfg: CityGMLWorld, model_path: Path, platform: PlatformConfig, frame: Any,
                  rng: np.random.Generator) -> W.World:
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator

    from georef_fg.io.citygml import read_citygml
    from georef_fg.objectspace.building import triangulate_facade

    if len(platform.waypoints) < 2:
        from georef_fg.errors import ConfigError

        raise ConfigError("simulation.platform.waypoints: a citygml world needs at least two waypoints")
    wp = np.asarray(platform.waypoints, float)
    m = cfg.aoi_margin_m
    aoi = (wp[:, 0].min() - m, wp[:, 1].min() - m, wp[:, 0].max() + m, wp[:, 1].max() + m)
    model = read_citygml(model_path, frame=frame, aoi=aoi, on_degenerate="skip")
    eff = cfg.effects
    surfaces = [W.ModelSurface(f.id, f.kind, f.building_id, np.asarray(f.polygon, float)) for f in model.facades]
    ground_pts = np.concatenate([s.polygon for s in surfaces if s.kind == "ground"]) \
        if any(s.kind == "ground" for s in surfaces) else np.concatenate([s.polygon for s in surfaces])
    if not any(s.kind == "ground" for s in surfaces):
        ground_pts = ground_pts[ground_pts[:, 2] <= np.quantile(ground_pts[:, 2], 0.05) + 0.5]
    lin = LinearNDInterpolator(ground_pts[:, :2], ground_pts[:, 2])
    near = NearestNDInterpolator(ground_pts[:, :2], ground_pts[:, 2])

    def raw_ground(xy: FloatArray) -> FloatArray:
        xy = np.atleast_2d(xy)
        z = lin(xy)
        bad = ~np.isfinite(z)
        if bad.any():
            z[bad] = near(xy[bad])
        return z

    wp_local = frame.to_local(np.column_stack([wp, np.full(len(wp), frame.origin[2])]))[:, :2]
    allxy = np.concatenate([ground_pts[:, :2], wp_local])
    x0, y0, nx, ny = W._grid_extent(allxy, 15.0)
    res = cfg.dtm_resolution_m
    nx, ny = int((nx - 1) / res) + 1, int((ny - 1) / res) + 1
    X, Y = np.meshgrid(x0 + res * np.arange(nx), y0 + res * np.arange(ny))
    dtm = raw_ground(np.column_stack([X.ravel(), Y.ravel()])).reshape(ny, nx)
    from georef_fg.objectspace.dtm import DTM

    dtm_obj = DTM(x0, y0, res, dtm)

    def ground(xy: FloatArray) -> FloatArray:
        return dtm_obj.height(np.atleast_2d(xy))

    mb = W.MeshBuilder()
    rt = eff.terrain_true_resolution_m
    W.terrain_mesh(mb, x0, y0, int(round((nx - 1) * res / rt)) + 1, int(round((ny - 1) * res / rt)) + 1, rt,
                   lambda q: np.nan_to_num(ground(q), nan=float(np.nanmedian(dtm))), eff.terrain_roughness_sigma_m,
                   rng)
    n_open = 0
    for f, s in zip(model.facades, surfaces):
        if s.kind == "wall":
            ring = _bottom_first(s.polygon)
            if ring is not None:
                plain = _plain_wall(ring)
                n_open += plain
                W.true_wall(mb, ring, plain, eff, rng)
                continue
        if s.kind in ("wall", "roof"):
            V, T = triangulate_facade(f)
            mb.add(V, T, W.LABEL_WALL if s.kind == "wall" else W.LABEL_ROOF)
    # parked cars beside the route, not inside a footprint
    from matplotlib.path import Path as MPath

    feet = [MPath(s.polygon[:, :2]) for s in surfaces if s.kind == "ground"]
    seg = np.diff(wp_local, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    placed = 0
    for _ in range(200):
        if placed >= eff.parked_cars:
            break
        s = rng.uniform(5.0, cum[-1] - 5.0)
        i = min(int(np.searchsorted(cum, s, side="right") - 1), len(seg) - 1)
        d = seg[i] / np.linalg.norm(seg[i])
        left = np.array([-d[1], d[0]])
        c = wp_local[i] + (s - cum[i]) * d + (1 if rng.random() < 0.5 else -1) * 3.8 * left
        corners = c + np.array([[2.3, 1.0], [2.3, -1.0], [-2.3, 1.0], [-2.3, -1.0]]) @ np.array([d, left])
        if any(fp.contains_points(corners).any() for fp in feet):
            continue
        W.car_box(mb, c, d, float(np.nan_to_num(ground(c)[0])))
        placed += 1
    V, T, Lb = mb.build()
    log.info("citygml world %s: %d facades (%d walls with openings), %d true triangles", model_path,
             len(surfaces), n_open, len(T))
    parts = model.meta.get("parts", {}) if isinstance(model.meta, dict) else {}
    buildings = [W.BuildingSpec(b, np.zeros((4, 2)), 0.0, 0.0, parent_id=parts.get(b))
                 for b in dict.fromkeys(s.building_id for s in surfaces)]
    wld = W.World("citygml", buildings, surfaces, V, T, Lb, x0, y0, res, dtm, ground, (),
                  {"waypoints_local": wp_local.tolist(), "source_model": str(model_path)})
    wld.info["model"] = model
    return wld
