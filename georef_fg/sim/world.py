"""Procedural worlds: the LoD-2 model + 1 m DTM the estimator gets, and the true world the scanners see.

Both are generated together from one seed, in the world frame (local ENU at the project origin, metres).
The model is a set of planar polygons (walls, roofs, ground surfaces, closure surfaces) of rectangular
buildings (row houses, each its own building, and BuildingParts: bays, stair towers, extensions) with flat
or gable roofs. The true world is a triangle mesh built from the same buildings with the LoD-2
generalisation undone (config `WorldEffects`; walls and roofs: `georef_fg.sim.facades`): every wall shifted
along its normal and tilted about its bottom edge by a few cm / tenths of a degree, openings with reveals
and rooms behind a share of the windows, recessed entrances, balconies, loggias, oriels, shop fronts, roof
overhangs, a rough true terrain with curbs, structures added after the survey (balcony towers) and objects
the model lacks (`georef_fg.sim.objects`: parked cars and vans, trees, shrubs, bicycles, posts, signs,
bins, containers, stored material).

This module: the data structures, the model polygons, rows of buildings and `assemble`; the two scenes are
`georef_fg.sim.canyon.urban_canyon` and `georef_fg.sim.courtyard.inner_courtyard` (re-exported here).
Random streams: the layout draws from the world generator first; then the terrain, every wall and every
kind of object get their own generator, so switching one effect off leaves the rest unchanged.

Polygon orientation: counter-clockwise seen from outside (normals point away from the building); a wall
polygon starts with its bottom edge.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from georef_fg.conventions import FloatArray
from georef_fg.sim.config import WorldEffects
from georef_fg.sim.facades import ROOM_END_MARGIN_M, true_roof, true_wall  # noqa: F401 - re-exported
from georef_fg.sim.mesh import (LABEL_CLUTTER, LABEL_DETAIL, LABEL_INTERIOR, LABEL_NAMES,  # noqa: F401
                                LABEL_ROOF, LABEL_TERRAIN, LABEL_UNMODELLED, LABEL_VEGETATION, LABEL_WALL,
                                MeshBuilder, _lift)
from georef_fg.sim.objects import bicycle, bush, car_box, leaf_cloud, prism, tree  # noqa: F401 - re-exported

log = logging.getLogger(__name__)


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
    unmodelled: list[BuildingSpec] = field(default_factory=list)   # true world only (annexes, sheds)


# ----------------------------------------------------------------------------------------------- model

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


def annex(parent: BuildingSpec, s_from_c0: float, width: float, depth: float, eave_z: float, name: str,
          ground, openings: tuple[bool, bool, bool, bool] = (True, False, False, False)) -> BuildingSpec:
    """A BuildingPart in front of the parent's edge 0 (bay / risalit, stair tower, one-storey extension):
    footprint width x depth starting s_from_c0 along edge 0, flat roof at eave_z; its edge 0 is the front,
    edges 1 and 3 the sides, edge 2 the ClosureSurface against the parent."""
    c0, c1 = parent.footprint[0], parent.footprint[1]
    a = (c1 - c0) / np.linalg.norm(c1 - c0)
    nvec = np.array([a[1], -a[0]])  # outward normal of edge 0 (right of c0->c1)
    b0 = c0 + s_from_c0 * a
    b1 = b0 + width * a
    fp = np.array([b0 + depth * nvec, b1 + depth * nvec, b1, b0])
    base = float(np.floor(ground(fp).min() * 100) / 100)
    return BuildingSpec(f"{parent.id}_{name}", fp, base, float(eave_z), "flat", float(eave_z),
                        openings=openings, closure=(False, False, True, False), parent_id=parent.id)


def jutty(parent: BuildingSpec, s_from_c0: float, width: float, depth: float, idx: int,
          ground) -> BuildingSpec:
    """A protruding bay (risalit) from the ground to 1 m below the parent's eave, in front of its edge 0."""
    return annex(parent, s_from_c0, width, depth, parent.eave_z - 1.0, f"bay{idx}", ground)


def _footprint_depths(b: BuildingSpec) -> tuple[float, float, float, float]:
    """Per edge, the building's extent behind that wall (m): how deep a room or porch may reach."""
    c = b.footprint
    along = float(np.linalg.norm(c[1] - c[0]))
    across = float(np.linalg.norm(c[3] - c[0]))
    return across, along, across, along


def _streams(rng: np.random.Generator, n: int) -> list[np.random.Generator]:
    """n independent generators derived from rng (one per kind of object: switching one off keeps the rest)."""
    return [np.random.default_rng(int(v)) for v in rng.integers(0, 2**63 - 1, n)]


def _grid_extent(points_xy: FloatArray, margin: float) -> tuple[float, float, int, int]:
    lo = np.floor(points_xy.min(axis=0) - margin)
    hi = np.ceil(points_xy.max(axis=0) + margin)
    return float(lo[0]), float(lo[1]), int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1


def assemble(kind: str, buildings: list[BuildingSpec], eff: WorldEffects, ground, rng: np.random.Generator,
             clutter: Callable[[MeshBuilder, np.random.Generator], None], margin: float = 12.0,
             info: dict | None = None, constraint: tuple[str, ...] = (),
             unmodelled: list[BuildingSpec] | None = None, unmodelled_open: list[BuildingSpec] | None = None
             ) -> World:
    """Model surfaces, model DTM (1 m nodes of the smooth terrain) and the true mesh of a set of buildings;
    `unmodelled` buildings (parts) are in the true world only (label LABEL_UNMODELLED), built like the others;
    `unmodelled_open` ones (balcony towers: footprint = outline) are built by `clutter` and only recorded.

    Random streams: the terrain, every wall (building index, edge) and the clutter each draw from their own
    generator derived from `rng`, so switching one effect off (a study) leaves the others as they were."""
    unmodelled = list(unmodelled or [])
    s_terrain, s_walls, s_clutter = (int(v) for v in rng.integers(0, 2**63 - 1, 3))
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
                 eff.terrain_roughness_sigma_m, np.random.default_rng(s_terrain))
    by_id = {s.id: s for s in surfaces}
    for b in unmodelled:
        by_id.update({s.id: s for s in model_surfaces(b)})
    for j, b in enumerate(buildings + unmodelled):
        depths = _footprint_depths(b)
        lab = LABEL_UNMODELLED if b in unmodelled else None
        for i in range(4):
            if b.closure[i]:
                continue
            true_wall(mb, by_id[f"{b.id}_wall{i}"].polygon, b.openings[i], eff, np.random.default_rng([s_walls, j, i]),
                      room_depth_max_m=depths[i] - ROOM_END_MARGIN_M, label=LABEL_WALL if lab is None else lab)
        true_roof(mb, b, eff, LABEL_ROOF if lab is None else lab)
    clutter(mb, np.random.default_rng(s_clutter))
    V, T, Lb = mb.build()
    log.info("world %s: %d buildings, %d model surfaces, %d true triangles", kind, len(buildings),
             len(surfaces), len(T))
    return World(kind, buildings, surfaces, V, T, Lb, x0, y0, 1.0, dtm, ground, constraint, info or {},
                 unmodelled + list(unmodelled_open or []))


# the two scenes (their modules import the building blocks above)
from georef_fg.sim.canyon import urban_canyon  # noqa: E402,F401
from georef_fg.sim.courtyard import inner_courtyard  # noqa: E402,F401
