"""Procedural worlds: the LoD-2 model + 1 m DTM the estimator gets, and the true world the scanners see.

Both are generated together from one seed, in the world frame (local ENU at the project origin, metres).
The model is a set of planar polygons (walls, roofs, ground surfaces, closure surfaces) of rectangular
buildings with flat or gable roofs. The true world is a triangle mesh built from the same buildings with the
LoD-2 generalisation undone (config `WorldEffects`): every wall shifted along its normal and tilted about its
bottom edge by a few cm / tenths of a degree, window and door openings with recessed reveals, balconies
(solid boxes), roof overhangs, a rough true terrain with curbs, and clutter the model lacks (parked cars,
bins, posts, containers, stored material).

Polygon orientation: counter-clockwise seen from outside (normals point away from the building); a wall
polygon starts with its bottom edge.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable

import mapbox_earcut as earcut
import numpy as np

from georef_fg.conventions import FloatArray
from georef_fg.sim.config import InnerCourtyardWorld, UrbanCanyonWorld, WorldEffects

log = logging.getLogger(__name__)

# labels of true-mesh triangles (for plots and diagnostics)
LABEL_TERRAIN, LABEL_WALL, LABEL_ROOF, LABEL_DETAIL, LABEL_CLUTTER = 0, 1, 2, 3, 4
_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class ModelSurface:
    """One LoD-2 polygon: id (gml:id), kind, building (part) id, polygon (M,3) world frame, not closed."""

    id: str
    kind: str
    building_id: str
    polygon: FloatArray


@dataclass(frozen=True)
class BuildingSpec:
    """A rectangular building (or building part). footprint (4,2) CCW; edge 0 (c0->c1) is the main facade,
    the gable ridge (if any) is parallel to it. openings[i]: windows/doors on the wall over edge i;
    closure[i]: the wall over edge i is a ClosureSurface (touching its parent)."""

    id: str
    footprint: FloatArray
    base_z: float
    eave_z: float
    roof: str = "flat"
    ridge_z: float = 0.0
    openings: tuple[bool, bool, bool, bool] = (True, False, True, False)
    closure: tuple[bool, bool, bool, bool] = (False, False, False, False)
    parent_id: str | None = None


@dataclass
class World:
    """Model (surfaces + DTM grid) and true world (triangle mesh) of one scenario, world frame."""

    kind: str
    buildings: list[BuildingSpec]
    surfaces: list[ModelSurface]
    true_vertices: FloatArray            # (V,3)
    true_triangles: np.ndarray           # (T,3) int32
    true_labels: np.ndarray              # (T,) uint8, LABEL_*
    dtm_x0: float                        # node [0,0] (west, south), world frame
    dtm_y0: float
    dtm_resolution_m: float
    dtm_heights: FloatArray              # (ny, nx), row 0 = south
    ground_height: Callable[[FloatArray], FloatArray]   # smooth true terrain (incl. curbs) at (N,2)
    constraint_facades: tuple[str, ...] = ()
    info: dict = field(default_factory=dict)   # street axis, yard extent: what the platform needs


class MeshBuilder:
    """Accumulates triangles with labels."""

    def __init__(self) -> None:
        self._v: list[FloatArray] = []
        self._t: list[np.ndarray] = []
        self._l: list[np.ndarray] = []
        self._n = 0

    def add(self, vertices: FloatArray, triangles: np.ndarray, label: int) -> None:
        v = np.asarray(vertices, dtype=float).reshape(-1, 3)
        t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        if len(t) == 0:
            return
        self._v.append(v)
        self._t.append(t + self._n)
        self._l.append(np.full(len(t), label, dtype=np.uint8))
        self._n += len(v)

    def quad(self, p0, p1, p2, p3, label: int) -> None:
        self.add(np.array([p0, p1, p2, p3]), np.array([[0, 1, 2], [0, 2, 3]]), label)

    def box(self, center, axes: FloatArray, half: FloatArray, label: int) -> None:
        """Oriented box: axes (3,3) rows = unit axes, half (3,) half sizes."""
        c = np.asarray(center, float)
        A = np.asarray(axes, float) * np.asarray(half, float)[:, None]
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        v = c + signs @ A
        t = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
        self.add(v, t, label)

    def build(self) -> tuple[FloatArray, np.ndarray, np.ndarray]:
        if not self._v:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.uint8)
        return (np.concatenate(self._v), np.concatenate(self._t).astype(np.int32), np.concatenate(self._l))


# ----------------------------------------------------------------------------------------------- model

def _lift(xy: FloatArray, z: float) -> FloatArray:
    return np.array([xy[0], xy[1], z], dtype=float)


def model_surfaces(b: BuildingSpec) -> list[ModelSurface]:
    """LoD-2 polygons of one building: ground, 4 walls (gable walls are pentagons), roof(s)."""
    c = b.footprint
    zb, ze = b.base_z, b.eave_z
    out: list[ModelSurface] = []
    out.append(ModelSurface(f"{b.id}_ground", "ground", b.id,
                            np.array([_lift(c[i], zb) for i in (0, 3, 2, 1)])))
    r0 = _lift((c[0] + c[3]) / 2, b.ridge_z)
    r1 = _lift((c[1] + c[2]) / 2, b.ridge_z)
    for i in range(4):
        a, e = c[i], c[(i + 1) % 4]
        ring = [_lift(a, zb), _lift(e, zb), _lift(e, ze)]
        if b.roof == "gable" and i == 1:
            ring.append(r1)
        if b.roof == "gable" and i == 3:
            ring.append(r0)
        ring.append(_lift(a, ze))
        kind = "closure" if b.closure[i] else "wall"
        out.append(ModelSurface(f"{b.id}_wall{i}", kind, b.id, np.array(ring)))
    if b.roof == "gable":
        out.append(ModelSurface(f"{b.id}_roof0", "roof", b.id,
                                np.array([_lift(c[0], ze), _lift(c[1], ze), r1, r0])))
        out.append(ModelSurface(f"{b.id}_roof1", "roof", b.id,
                                np.array([_lift(c[2], ze), _lift(c[3], ze), r0, r1])))
    else:
        out.append(ModelSurface(f"{b.id}_roof0", "roof", b.id, np.array([_lift(p, ze) for p in c])))
    return out


def polygon_normal(poly: FloatArray) -> FloatArray:
    """Newell normal of a polygon (unit), right-hand rule over the vertex order."""
    p = np.asarray(poly, float)
    q = np.roll(p, -1, axis=0)
    n = np.array([np.sum((p[:, 1] - q[:, 1]) * (p[:, 2] + q[:, 2])),
                  np.sum((p[:, 2] - q[:, 2]) * (p[:, 0] + q[:, 0])),
                  np.sum((p[:, 0] - q[:, 0]) * (p[:, 1] + q[:, 1]))])
    return n / np.linalg.norm(n)


# ----------------------------------------------------------------------------------------- true world

def _rotation_about(axis: FloatArray, angle: float) -> FloatArray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def true_wall(mb: MeshBuilder, poly: FloatArray, openings: bool, eff: WorldEffects,
              rng: np.random.Generator, below_ground_m: float = 0.4) -> None:
    """The real counterpart of one model wall polygon (bottom edge first): perturbed, with openings/balconies."""
    p0, p1 = poly[0], poly[1]
    L = float(np.linalg.norm((p1 - p0)[:2]))
    if L < 1e-3:
        return
    e = (p1 - p0) / np.linalg.norm(p1 - p0)
    n = np.cross(e, _Z)
    n /= np.linalg.norm(n)
    offset = rng.normal(0.0, eff.facade_offset_sigma_m) if eff.facade_offset_sigma_m > 0 else 0.0
    tilt = math.radians(rng.normal(0.0, eff.facade_tilt_sigma_deg)) if eff.facade_tilt_sigma_deg > 0 else 0.0
    R = _rotation_about(e, tilt)

    def to3d(u: FloatArray, w: FloatArray, depth: FloatArray | float = 0.0) -> FloatArray:
        local = u[:, None] * e + w[:, None] * _Z + np.asarray(depth).reshape(-1, 1) * n
        return p0 + local @ R.T + offset * n

    uw = np.column_stack([(poly - p0) @ e, poly[:, 2] - p0[2]])
    uw[0, 1] = uw[1, 1] = -below_ground_m
    top_rect = float(min(uw[2:, 1].min(), uw[2, 1], uw[-1, 1]))   # eave height above the wall bottom
    holes: list[FloatArray] = []
    balconies: list[tuple[float, float]] = []   # (u centre, floor level w)
    if openings and eff.window_recess_m > 0 and L > 2.0:
        fh = eff.floor_height_m
        n_slots = int((L - 1.2) // eff.window_spacing_m)
        n_floors = int(top_rect // fh)
        if n_slots > 0:
            u0 = (L - n_slots * eff.window_spacing_m) / 2 + eff.window_spacing_m / 2
            for f in range(n_floors):
                for s in range(n_slots):
                    uc = u0 + s * eff.window_spacing_m
                    if f == 0 and rng.random() < eff.door_probability:
                        hw, w_lo, w_hi = eff.door_width_m / 2, 0.05, min(eff.door_height_m, fh - 0.3)
                    else:
                        hw = eff.window_width_m / 2
                        w_lo = f * fh + eff.window_sill_m
                        w_hi = w_lo + eff.window_height_m
                    if w_hi > top_rect - 0.25 or hw * 2 > eff.window_spacing_m - 0.2:
                        continue
                    holes.append(np.array([[uc - hw, w_lo], [uc - hw, w_hi], [uc + hw, w_hi], [uc + hw, w_lo]]))
                    if f >= 1 and rng.random() < eff.balcony_probability:
                        balconies.append((uc, f * fh))
    rings = [uw] + holes
    verts2 = np.concatenate(rings)
    ends = np.cumsum([len(r) for r in rings]).astype(np.uint32)
    tri = earcut.triangulate_float64(verts2, ends).reshape(-1, 3)
    mb.add(to3d(verts2[:, 0], verts2[:, 1]), tri, LABEL_WALL)
    r = eff.window_recess_m
    for h in holes:
        (ua, wa), (ub, wb) = h[0], h[2]
        back = to3d(np.array([ua, ub, ub, ua]), np.array([wa, wa, wb, wb]), -r)
        front = to3d(np.array([ua, ub, ub, ua]), np.array([wa, wa, wb, wb]), 0.0)
        mb.quad(*back, LABEL_DETAIL)
        for i in range(4):
            j = (i + 1) % 4
            mb.quad(front[i], front[j], back[j], back[i], LABEL_DETAIL)
    for uc, wf in balconies:
        hw = eff.balcony_width_m / 2
        d = eff.balcony_depth_m
        center = to3d(np.array([uc]), np.array([wf + eff.balcony_height_m / 2]), d / 2)[0]
        mb.box(center, np.array([R @ e, R @ _Z, n]), np.array([hw, eff.balcony_height_m / 2, d / 2]),
               LABEL_DETAIL)


def _expand_rect(c: FloatArray, o: float) -> FloatArray:
    a = (c[1] - c[0]) / np.linalg.norm(c[1] - c[0])
    b = (c[3] - c[0]) / np.linalg.norm(c[3] - c[0])
    s = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * o
    return c + s[:, :1] * a + s[:, 1:] * b


def true_roof(mb: MeshBuilder, b: BuildingSpec, eff: WorldEffects) -> None:
    """Roof with overhang (eaves and gable ends), as single surfaces (flat roofs as a 25 cm slab)."""
    o = eff.roof_overhang_m if b.parent_id is None else min(eff.roof_overhang_m, 0.1)
    c = b.footprint
    if b.roof == "gable":
        a = (c[1] - c[0]) / np.linalg.norm(c[1] - c[0])
        half_depth = np.linalg.norm(c[3] - c[0]) / 2
        rise = b.ridge_z - b.eave_z
        drop = o * rise / half_depth
        r0 = (c[0] + c[3]) / 2 - o * a
        r1 = (c[1] + c[2]) / 2 + o * a
        for (i, j) in ((0, 1), (2, 3)):
            out = (c[i] + c[j]) / 2 - (c[0] + c[3] + c[1] + c[2]) / 4
            out = out / np.linalg.norm(out)
            ei = c[i] + o * out + (-o * a if i == 0 else o * a)
            ej = c[j] + o * out + (o * a if i == 0 else -o * a)
            ri, rj = (r1, r0) if i == 0 else (r0, r1)
            mb.quad(_lift(ei, b.eave_z - drop), _lift(ej, b.eave_z - drop), _lift(ri, b.ridge_z),
                    _lift(rj, b.ridge_z), LABEL_ROOF)
    else:
        e = _expand_rect(c, o)
        top = [_lift(p, b.eave_z) for p in e]
        bot = [_lift(p, b.eave_z - 0.25) for p in e]
        mb.quad(*top, LABEL_ROOF)
        mb.quad(*bot[::-1], LABEL_ROOF)
        for i in range(4):
            j = (i + 1) % 4
            mb.quad(bot[i], bot[j], top[j], top[i], LABEL_ROOF)


def terrain_mesh(mb: MeshBuilder, x0: float, y0: float, nx: int, ny: int, res: float,
                 height: Callable[[FloatArray], FloatArray], roughness: float, rng: np.random.Generator) -> None:
    xs = x0 + res * np.arange(nx)
    ys = y0 + res * np.arange(ny)
    X, Y = np.meshgrid(xs, ys)
    Z = height(np.column_stack([X.ravel(), Y.ravel()]))
    if roughness > 0:
        Z = Z + rng.normal(0.0, roughness, Z.shape)
    v = np.column_stack([X.ravel(), Y.ravel(), Z])
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b_, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    tri = np.concatenate([np.column_stack([a, b_, c]), np.column_stack([a, c, d])])
    mb.add(v, tri, LABEL_TERRAIN)


def car_box(mb: MeshBuilder, center_xy: FloatArray, heading: FloatArray, ground_z: float) -> None:
    """A parked car: body 4.4 x 1.8 x 0.85 m (0.25 m clearance) and cabin 2.4 x 1.6 x 0.6 m."""
    f = np.array([heading[0], heading[1], 0.0])
    f /= np.linalg.norm(f)
    side = np.cross(_Z, f)
    axes = np.array([f, side, _Z])
    c = np.array([center_xy[0], center_xy[1], ground_z])
    mb.box(c + _Z * (0.25 + 0.425), axes, np.array([2.2, 0.9, 0.425]), LABEL_CLUTTER)
    mb.box(c + _Z * (1.1 + 0.3) - 0.2 * f, axes, np.array([1.2, 0.8, 0.3]), LABEL_CLUTTER)


# ------------------------------------------------------------------------------------------------ rows

def row_buildings(prefix: str, origin: FloatArray, u: FloatArray, nvec: FloatArray, lengths, setbacks,
                  depth_range, eave_range, gable_p: float, pitch_range, ground, rng: np.random.Generator,
                  start_s: float = 0.0) -> list[BuildingSpec]:
    """A continuous row of buildings whose main facades (edge 0) face `nvec` (unit, horizontal 2-D).

    Point of the row: origin + s * u - q * nvec, q >= 0 behind the facade line; building i spans
    s in [start + sum(lengths[:i]), ...], q in [setback_i, setback_i + depth_i].
    """
    e = np.array([-nvec[1], nvec[0]])  # z x n: direction of edge 0 so that the outward normal is nvec
    out = []
    s = start_s
    for i, L in enumerate(lengths):
        sb = setbacks[i] if i < len(setbacks) else 0.0
        D = rng.uniform(*depth_range)
        a = origin + s * u - sb * nvec
        b = origin + (s + L) * u - sb * nvec
        c0, c1 = (a, b) if np.dot(b - a, e) > 0 else (b, a)
        c2, c3 = c1 - D * nvec, c0 - D * nvec
        fp = np.array([c0, c1, c2, c3])
        base = float(np.floor(ground(fp).min() * 100) / 100)
        eave = base + rng.uniform(*eave_range)
        gable = rng.random() < gable_p
        ridge = eave + D / 2 * math.tan(math.radians(rng.uniform(*pitch_range))) if gable else eave
        out.append(BuildingSpec(f"{prefix}{i:02d}", fp, base, float(eave), "gable" if gable else "flat",
                                float(ridge)))
        s += L
    return out


def jutty(parent: BuildingSpec, s_from_c0: float, width: float, depth: float, idx: int,
          ground) -> BuildingSpec:
    """A protruding bay (risalit) from the ground to below the parent's eave, in front of its edge 0."""
    c0, c1 = parent.footprint[0], parent.footprint[1]
    a = (c1 - c0) / np.linalg.norm(c1 - c0)
    nvec = np.array([a[1], -a[0]])  # outward normal of edge 0 (right of c0->c1)
    b0 = c0 + s_from_c0 * a
    b1 = b0 + width * a
    fp = np.array([b0 + depth * nvec, b1 + depth * nvec, b1, b0])
    base = float(np.floor(ground(fp).min() * 100) / 100)
    return BuildingSpec(f"{parent.id}_bay{idx}", fp, base, parent.eave_z - 1.0, "flat", parent.eave_z - 1.0,
                        openings=(True, False, False, False), closure=(False, False, True, False),
                        parent_id=parent.id)


def _grid_extent(points_xy: FloatArray, margin: float) -> tuple[float, float, int, int]:
    lo = np.floor(points_xy.min(axis=0) - margin)
    hi = np.ceil(points_xy.max(axis=0) + margin)
    return float(lo[0]), float(lo[1]), int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1


def assemble(kind: str, buildings: list[BuildingSpec], eff: WorldEffects, ground, rng: np.random.Generator,
             clutter: Callable[[MeshBuilder, np.random.Generator], None], margin: float = 12.0,
             info: dict | None = None, constraint: tuple[str, ...] = ()) -> World:
    """Model surfaces, model DTM (1 m nodes of the smooth terrain) and the true mesh of a set of buildings."""
    surfaces = [s for b in buildings for s in model_surfaces(b)]
    fp = np.concatenate([b.footprint for b in buildings])
    x0, y0, nx, ny = _grid_extent(fp, margin)
    xs = x0 + np.arange(nx)
    ys = y0 + np.arange(ny)
    X, Y = np.meshgrid(xs, ys)
    dtm = ground(np.column_stack([X.ravel(), Y.ravel()])).reshape(ny, nx)
    mb = MeshBuilder()
    rt = eff.terrain_true_resolution_m
    terrain_mesh(mb, x0, y0, int(round((nx - 1) / rt)) + 1, int(round((ny - 1) / rt)) + 1, rt, ground,
                 eff.terrain_roughness_sigma_m, rng)
    for b in buildings:
        for i in range(4):
            if b.closure[i]:
                continue
            s = next(s for s in surfaces if s.id == f"{b.id}_wall{i}")
            true_wall(mb, s.polygon, b.openings[i], eff, rng)
        true_roof(mb, b, eff)
    clutter(mb, rng)
    V, T, Lb = mb.build()
    log.info("world %s: %d buildings, %d model surfaces, %d true triangles", kind, len(buildings),
             len(surfaces), len(T))
    return World(kind, buildings, surfaces, V, T, Lb, x0, y0, 1.0, dtm, ground, constraint, info or {})


# ------------------------------------------------------------------------------------------ urban canyon

def urban_canyon(cfg: UrbanCanyonWorld, rng: np.random.Generator) -> World:
    """Street along azimuth `street_azimuth_deg`; s along the street, l to the left (west-ish) of it.

    The west row's first building (id UC_W00, street facade UC_W00_wall0) is long: it is the constraint
    facade, parallel to the street and seen for roughly the first 19 s of the car's drive.
    """
    eff = cfg.effects
    az = math.radians(cfg.street_azimuth_deg)
    u = np.array([math.sin(az), math.cos(az)])
    lv = np.array([-math.cos(az), math.sin(az)])
    half = cfg.street_width_m / 2
    g_s, g_l = cfg.slope_percent / 100, cfg.cross_slope_percent / 100
    curb_l = half - eff.sidewalk_width_m

    def ground(xy: FloatArray) -> FloatArray:
        xy = np.atleast_2d(xy)
        s = xy @ u
        lat = xy @ lv
        h = g_s * s + g_l * lat
        if eff.curb_height_m > 0 and eff.sidewalk_width_m > 0:
            h = h + eff.curb_height_m * np.clip((np.abs(lat) - curb_l) / 0.05 + 0.5, 0.0, 1.0)
        return h

    west = row_buildings("UC_W", half * lv, u, -lv, cfg.west_building_lengths_m, (), cfg.building_depth_m,
                         cfg.eave_height_m, cfg.gable_probability, cfg.roof_pitch_deg, ground, rng,
                         cfg.row_start_m)
    east = row_buildings("UC_E", -half * lv, u, lv, cfg.east_building_lengths_m, cfg.east_setbacks_m,
                         cfg.building_depth_m, cfg.eave_height_m, cfg.gable_probability, cfg.roof_pitch_deg,
                         ground, rng, cfg.row_start_m)
    bays = []
    if cfg.east_jutties > 0:
        cand = [b for b in east if np.linalg.norm(b.footprint[1] - b.footprint[0]) >= 8.0]
        picks = rng.choice(len(cand), size=min(cfg.east_jutties, len(cand)), replace=False)
        for k, i in enumerate(sorted(picks)):
            b = cand[i]
            L = float(np.linalg.norm(b.footprint[1] - b.footprint[0]))
            w = rng.uniform(3.0, 4.5)
            bays.append(jutty(b, rng.uniform(1.0, L - w - 1.0), w, rng.uniform(0.8, 1.4), k, ground))
    buildings = west + east + bays
    row_end = cfg.row_start_m + max(sum(cfg.west_building_lengths_m), sum(cfg.east_building_lengths_m))

    def clutter(mb: MeshBuilder, r: np.random.Generator) -> None:
        park_l = curb_l - 1.1
        taken: list[tuple[float, float]] = []
        tries = 0
        while len(taken) < eff.parked_cars and tries < 200:
            tries += 1
            side = 1.0 if r.random() < 0.5 else -1.0
            s = r.uniform(cfg.row_start_m + 3, row_end - 3)
            if any(abs(s - s2) < 5.5 and side == sd for s2, sd in taken):
                continue
            taken.append((s, side))
            xy = s * u + side * park_l * lv
            car_box(mb, xy, u, float(ground(xy)[0]))
        for _ in range(eff.clutter_objects):
            side = 1.0 if r.random() < 0.5 else -1.0
            s = r.uniform(cfg.row_start_m + 1, row_end - 1)
            kind = r.integers(0, 3)
            if kind == 0:    # post / lamp post at the curb
                xy = s * u + side * (curb_l + 0.3) * lv
                half_size = np.array([0.08, 0.08, r.uniform(2.0, 3.0)])
            elif kind == 1:  # waste bin on the sidewalk
                xy = s * u + side * (curb_l + r.uniform(0.6, max(0.7, eff.sidewalk_width_m - 0.5))) * lv
                half_size = np.array([0.35, 0.3, 0.55])
            else:            # box / electrical cabinet
                xy = s * u + side * (curb_l + r.uniform(0.5, max(0.6, eff.sidewalk_width_m - 0.5))) * lv
                half_size = np.array([0.5, 0.3, r.uniform(0.5, 0.8)])
            z = float(ground(xy)[0])
            mb.box(np.array([xy[0], xy[1], z + half_size[2]]),
                   np.array([[u[0], u[1], 0], [lv[0], lv[1], 0], [0, 0, 1]]), half_size, LABEL_CLUTTER)

    info = {"street_origin": [0.0, 0.0], "street_dir": u.tolist(), "street_left": lv.tolist(),
            "street_width_m": cfg.street_width_m, "row_start_m": cfg.row_start_m, "row_end_m": row_end}
    return assemble("urban_canyon", buildings, eff, ground, rng, clutter, info=info,
                    constraint=(f"{west[0].id}_wall0",))


# --------------------------------------------------------------------------------------- inner courtyard

def inner_courtyard(cfg: InnerCourtyardWorld, rng: np.random.Generator) -> World:
    """A closed yard [-X/2, X/2] x [-Y/2, Y/2] (east, north) ringed by four rows of buildings."""
    eff = cfg.effects
    X, Y = cfg.yard_size_m
    sx, sy = cfg.slope_percent[0] / 100, cfg.slope_percent[1] / 100

    def ground(xy: FloatArray) -> FloatArray:
        xy = np.atleast_2d(xy)
        return sx * xy[:, 0] + sy * xy[:, 1] + 0.15 * np.sin(xy[:, 0] / 9.0) * np.cos(xy[:, 1] / 11.0)

    dmax = cfg.building_depth_m[1]

    def split(total: float, n: int) -> list[float]:
        w = rng.uniform(0.7, 1.3, n)
        return list(total * w / w.sum())

    def setbacks(n: int) -> list[float]:
        sb = [0.0] + list(rng.uniform(-cfg.setback_m, cfg.setback_m, max(n - 2, 0)) * (rng.random(max(n - 2, 0)) < 0.7)) + [0.0]
        return [max(0.0, v) if k in (0, n - 1) else float(v) for k, v in enumerate(sb[:n])]

    nx_, ny_ = cfg.buildings_per_side
    rows = []
    args = (cfg.building_depth_m, cfg.eave_height_m, cfg.gable_probability, cfg.roof_pitch_deg, ground, rng)
    L_ew = X + 2 * dmax
    rows += row_buildings("IC_S", np.array([-X / 2 - dmax, -Y / 2]), np.array([1.0, 0.0]), np.array([0.0, 1.0]),
                          split(L_ew, nx_), setbacks(nx_), *args)
    rows += row_buildings("IC_N", np.array([-X / 2 - dmax, Y / 2]), np.array([1.0, 0.0]), np.array([0.0, -1.0]),
                          split(L_ew, nx_), setbacks(nx_), *args)
    rows += row_buildings("IC_W", np.array([-X / 2, -Y / 2]), np.array([0.0, 1.0]), np.array([1.0, 0.0]),
                          split(Y, ny_), setbacks(ny_), *args)
    rows += row_buildings("IC_E", np.array([X / 2, -Y / 2]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]),
                          split(Y, ny_), setbacks(ny_), *args)

    def clutter(mb: MeshBuilder, r: np.random.Generator) -> None:
        placed: list[tuple[float, float, float]] = []

        def free_spot(radius: float) -> FloatArray:
            for _ in range(200):
                p = np.array([r.uniform(-X / 2 + 3 + radius, X / 2 - 3 - radius),
                              r.uniform(-Y / 2 + 3 + radius, Y / 2 - 3 - radius)])
                if all(np.hypot(p[0] - a, p[1] - b) > radius + c for a, b, c in placed):
                    placed.append((p[0], p[1], radius))
                    return p
            return p

        for _ in range(eff.parked_cars):
            p = free_spot(2.6)
            h = r.uniform(0, 2 * math.pi)
            car_box(mb, p, np.array([math.cos(h), math.sin(h)]), float(ground(p)[0]))
        for _ in range(eff.containers):
            p = free_spot(3.3)
            h = r.choice([0.0, math.pi / 2]) + r.normal(0, 0.05)
            f = np.array([math.cos(h), math.sin(h), 0.0])
            axes = np.array([f, np.cross(_Z, f), _Z])
            z = float(ground(p)[0])
            mb.box(np.array([p[0], p[1], z + 1.3]), axes, np.array([3.05, 1.22, 1.3]), LABEL_CLUTTER)
        for _ in range(eff.material_stacks):
            p = free_spot(1.8)
            z = float(ground(p)[0])
            for k in range(int(r.integers(2, 5))):
                hs = np.array([r.uniform(0.4, 0.9), r.uniform(0.4, 0.9), r.uniform(0.2, 0.5)])
                h = r.uniform(0, math.pi)
                f = np.array([math.cos(h), math.sin(h), 0.0])
                c = np.array([p[0] + r.normal(0, 0.4), p[1] + r.normal(0, 0.4), z + hs[2] + 0.6 * k])
                mb.box(c, np.array([f, np.cross(_Z, f), _Z]), hs, LABEL_CLUTTER)

    info = {"yard_size_m": [X, Y]}
    return assemble("inner_courtyard", rows, eff, ground, rng, clutter, info=info)
