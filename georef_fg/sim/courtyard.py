"""The inner courtyard world (thesis section 5.5.1): a closed yard ringed by row houses.

World frame: local ENU at the project origin (metres), the yard [-X/2, X/2] x [-Y/2, Y/2] (east, north).
"""
from __future__ import annotations

import logging
import math

import numpy as np

from georef_fg.conventions import FloatArray
from georef_fg.sim.config import InnerCourtyardWorld
from georef_fg.sim.facades import true_roof, true_wall
from georef_fg.sim.mesh import LABEL_CLUTTER, LABEL_UNMODELLED, MeshBuilder, _Z
from georef_fg.sim.objects import bicycle, bush, car_box, leaf_cloud, tree
from georef_fg.sim.world import (BuildingSpec, World, _streams, annex, assemble, model_surfaces,
                                 row_buildings)

log = logging.getLogger(__name__)


def inner_courtyard(cfg: InnerCourtyardWorld, rng: np.random.Generator) -> World:
    """A closed yard [-X/2, X/2] x [-Y/2, Y/2] (east, north) ringed by four rows of buildings.

    The south and north rows run through the corners (their end houses are corner buildings, dmax + 3-6 m
    long); the west and east rows fill the sides between them. Yard side: house edges (setbacks), annexes
    (stair towers to below the eave, 1.0-1.5 m deep; one-storey extensions, 2-3 m deep; never more than 1.5 m
    resp. 3 m beyond the yard line) and a row of garages on the north side (all in the model). Not in the
    model: trees at tree_positions_m, shrubs, parked cars, bicycles, containers, stacks of stored material.
    """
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

    def split_through(total_inner: float, n: int) -> list[float]:
        """A row through the corners: end houses dmax + 3-6 m long, the rest splits the inner part."""
        if n < 3:
            return split(total_inner + 2 * dmax, n)
        a0, a1 = rng.uniform(3.0, 6.0, 2)
        return [dmax + a0] + split(total_inner - a0 - a1, n - 2) + [dmax + a1]

    def setbacks(n: int) -> list[float]:
        sb = [0.0] + list(rng.uniform(-cfg.setback_m, cfg.setback_m, max(n - 2, 0)) * (rng.random(max(n - 2, 0)) < 0.7)) + [0.0]
        return [max(0.0, v) if k in (0, n - 1) else float(v) for k, v in enumerate(sb[:n])]

    nx_, ny_ = cfg.buildings_per_side
    rows: list[BuildingSpec] = []
    row_sb: dict[str, float] = {}
    args = (cfg.building_depth_m, cfg.eave_height_m, cfg.gable_probability, cfg.roof_pitch_deg, ground, rng)
    for prefix, origin, u_row, nvec, lengths, n in (
            ("IC_S", (-X / 2 - dmax, -Y / 2), (1.0, 0.0), (0.0, 1.0), split_through(X, nx_), nx_),
            ("IC_N", (-X / 2 - dmax, Y / 2), (1.0, 0.0), (0.0, -1.0), split_through(X, nx_), nx_),
            ("IC_W", (-X / 2, -Y / 2), (0.0, 1.0), (1.0, 0.0), split(Y, ny_), ny_),
            ("IC_E", (X / 2, -Y / 2), (0.0, 1.0), (-1.0, 0.0), split(Y, ny_), ny_)):
        sbs = setbacks(n)
        row = row_buildings(prefix, np.array(origin), np.array(u_row), np.array(nvec), lengths, sbs, *args)
        row_sb.update({b.id: sb for b, sb in zip(row, sbs)})
        rows += row

    # garages on the north side: one row of 3 m wide, 6 m deep single garages, backs 1.8 m from the yard line
    garages: list[BuildingSpec] = []
    g_rect = None
    if cfg.garages > 0:
        gw, gd = 3.0, 6.0
        x0 = rng.uniform(-X / 2 + 3.0, max(-X / 2 + 3.0, X / 2 - 3.0 - cfg.garages * gw))
        y1 = Y / 2 - cfg.setback_m - 0.3
        z_eave = rng.uniform(2.5, 2.8)
        for i in range(cfg.garages):
            xa, xb = x0 + i * gw, x0 + (i + 1) * gw
            fp = np.array([[xa, y1 - gd], [xb, y1 - gd], [xb, y1], [xa, y1]])   # CCW, edge 0 faces south (yard)
            base = float(np.floor(ground(fp).min() * 100) / 100)
            ez = base + z_eave + rng.uniform(-0.05, 0.05)
            garages.append(BuildingSpec(f"IC_G{i:02d}", fp, base, float(ez), "flat", float(ez),
                                        openings=(False, False, False, False)))
        g_rect = (x0, x0 + cfg.garages * gw, y1 - gd, y1)

    # annexes on the yard side (BuildingParts): stair towers and one-storey extensions
    yard_lo, yard_hi = np.array([-X / 2 + 0.5, -Y / 2 + 0.5]), np.array([X / 2 - 0.5, Y / 2 - 0.5])
    parts: list[BuildingSpec] = []
    missing: list[BuildingSpec] = []      # annexes the LoD-2 model lacks (true world only)
    btowers: list[BuildingSpec] = []      # balcony towers (true world only; footprint = the stack's outline)
    for b in rows:
        if cfg.annex_probability <= 0 or rng.random() >= cfg.annex_probability:
            continue
        sb = row_sb[b.id]
        c0, c1 = b.footprint[0], b.footprint[1]
        L = float(np.linalg.norm(c1 - c0))
        a = (c1 - c0) / L
        nv = np.array([a[1], -a[0]])
        # in the model: stair towers (60 %) and one-storey extensions; missing from the model (added after
        # the survey): steel balcony towers (open stacks of balconies on posts, 1.6-2 m deep)
        unmod = rng.random() < cfg.annex_unmodelled_probability
        kind = ("tower" if rng.random() < 0.6 else "annex") if not unmod else "balconies"
        if kind == "tower":
            w = rng.uniform(2.6, 3.6)
            d = min(rng.uniform(1.0, 1.5), 1.5 + sb)
            ez = b.eave_z - rng.uniform(0.3, 1.5)
        elif kind == "annex":
            w = min(rng.uniform(4.0, 7.0), L - 2.0)
            d = min(rng.uniform(2.0, 3.0), 3.0 + sb)
            ez = b.base_z + rng.uniform(3.0, 3.6)
        else:
            w = min(rng.uniform(2.8, 4.0), L - 2.0)
            d = min(rng.uniform(1.6, 2.0), 2.0 + sb)
            ez = b.eave_z - 1.0
        if d < (1.6 if kind == "balconies" else 0.8) or w < 2.5 or L < w + 2.0:
            continue
        for _ in range(20):       # a position whose front lies inside the yard (corner houses: their yard end)
            s0 = rng.uniform(1.0, L - w - 1.0)
            front = np.array([c0 + s0 * a + d * nv, c0 + (s0 + w) * a + d * nv])
            mid = c0 + (s0 + w / 2) * a + d * nv
            ax = 0 if abs(a[0]) > 0.5 else 1            # the row's axis: the front must lie along the yard
            if not (np.all(front[:, ax] >= yard_lo[ax]) and np.all(front[:, ax] <= yard_hi[ax])):
                continue
            if g_rect is not None and (g_rect[0] - 1.5 < mid[0] < g_rect[1] + 1.5) and mid[1] > g_rect[2]:
                continue
            part = annex(b, s0, w, d, ez, f"{kind if kind != 'balconies' else 'btower'}0", ground,
                         openings=(True, False, False, False))
            if kind == "balconies":
                btowers.append(part)
            else:
                (missing if unmod else parts).append(part)
            break
    buildings = rows + garages + parts

    def clutter(mb: MeshBuilder, r: np.random.Generator) -> None:
        placed: list[tuple[float, float, float]] = []
        # the garages' access: 5 m in front of their doors stay free
        blocked = [(g_rect[0], g_rect[1], g_rect[2] - 5.0, g_rect[3])] if g_rect is not None else []
        for bt in btowers:            # balcony towers: a balcony box per upper floor, two posts at the front
            fp = bt.footprint
            f_dir = (fp[1] - fp[0]) / np.linalg.norm(fp[1] - fp[0])
            out = np.array([f_dir[1], -f_dir[0]])
            axes = np.array([[f_dir[0], f_dir[1], 0.0], [0.0, 0.0, 1.0], [out[0], out[1], 0.0]])
            wd, dp = float(np.linalg.norm(fp[1] - fp[0])), float(np.linalg.norm(fp[0] - fp[3]))
            mid = (fp[0] + fp[1] + fp[2] + fp[3]) / 4
            fh_ = eff.floor_height_m
            k = 1
            while bt.base_z + k * fh_ + eff.balcony_height_m < bt.eave_z:
                z = bt.base_z + k * fh_ + eff.balcony_height_m / 2
                mb.box(np.array([mid[0], mid[1], z]), axes, np.array([wd / 2, eff.balcony_height_m / 2, dp / 2]),
                       LABEL_UNMODELLED)
                k += 1
            top = bt.base_z + (k - 1) * fh_ + eff.balcony_height_m
            for corner, inward in ((fp[0], f_dir), (fp[1], -f_dir)):
                c = corner - 0.1 * out + 0.1 * inward
                mb.box(np.array([c[0], c[1], (bt.base_z + top) / 2]), axes,
                       np.array([0.06, (top - bt.base_z) / 2, 0.06]), LABEL_UNMODELLED)

        def free_spot(radius: float) -> FloatArray | None:
            for _ in range(300):
                p = np.array([r.uniform(-X / 2 + 3 + radius, X / 2 - 3 - radius),
                              r.uniform(-Y / 2 + 3 + radius, Y / 2 - 3 - radius)])
                if all(np.hypot(p[0] - a, p[1] - b) > radius + c for a, b, c in placed) and not any(
                        xa - radius < p[0] < xb + radius and ya - radius < p[1] < yb + radius
                        for xa, xb, ya, yb in blocked):
                    placed.append((p[0], p[1], radius))
                    return p
            log.info("courtyard clutter: no free spot of radius %.1f m left, object left out", radius)
            return None

        streams = _streams(r, 9)        # one random stream per kind of object
        r = streams[0]
        # parking along the south, west and east walls: cars / vans perpendicular to the wall, the nose 0.6 m
        # from the facade or the annex in front of it; yard_parking of the slots are taken
        feet = [b.footprint for b in buildings + missing]
        slots = []
        for ax, line, inward in ((0, -Y / 2, 1.0), (1, -X / 2, 1.0), (1, X / 2, -1.0)):
            half_len = (X if ax == 0 else Y) / 2
            t = -half_len + 1.3 + r.uniform(0.0, 1.0)
            while t < half_len - 1.3:
                prot = -np.inf
                for fp in feet:
                    al = fp[:, ax]
                    if al.max() > t - 1.25 and al.min() < t + 1.25:
                        perp = inward * (fp[:, 1 - ax] - line)
                        if perp.min() < 4.0:
                            prot = max(prot, float(perp.max()))
                if -2.0 <= prot <= 3.2:
                    slots.append((ax, line, inward, t, prot + 0.6))
                t += 2.6 + r.uniform(0.0, 0.4)
        for i in sorted(r.choice(len(slots), size=min(cfg.yard_parking, len(slots)), replace=False)):
            ax, line, inward, t, nose = slots[i]
            van = r.random() < eff.van_share
            hl = 2.6 if van else 2.2
            c = np.zeros(2)
            c[ax] = t
            c[1 - ax] = line + inward * (nose + hl)
            d = np.zeros(2)
            d[1 - ax] = -inward
            car_box(mb, c, d, float(ground(c)[0]), van=van)
            lo_, hi_ = np.minimum(c - 1.3, c - (hl + 0.2) * np.abs(d)), np.maximum(c + 1.3, c + (hl + 0.2) * np.abs(d))
            lo_[ax], hi_[ax] = t - 1.3, t + 1.3
            blocked.append((lo_[0], hi_[0], lo_[1], hi_[1]))
        r = streams[1]
        for (tx, ty) in cfg.tree_positions_m[:eff.trees]:
            p = np.array([tx, ty], float)
            R = tree(mb, np.array([p[0], p[1], float(ground(p)[0])]), eff, r)
            placed.append((p[0], p[1], 0.5 * R))
        r = streams[2]
        for _ in range(eff.parked_cars):
            p = free_spot(2.6)
            if p is None:
                continue
            h = r.uniform(0, 2 * math.pi)
            car_box(mb, p, np.array([math.cos(h), math.sin(h)]), float(ground(p)[0]),
                    van=r.random() < eff.van_share)
        r = streams[3]
        for _ in range(eff.containers):
            p = free_spot(3.3)
            if p is None:
                continue
            h = r.choice([0.0, math.pi / 2]) + r.normal(0, 0.05)
            f = np.array([math.cos(h), math.sin(h), 0.0])
            axes = np.array([f, np.cross(_Z, f), _Z])
            z = float(ground(p)[0])
            mb.box(np.array([p[0], p[1], z + 1.3]), axes, np.array([3.05, 1.22, 1.3]), LABEL_CLUTTER)
        r = streams[4]
        for _ in range(eff.material_stacks):
            p = free_spot(1.8)
            if p is None:
                continue
            z = float(ground(p)[0])
            for k in range(int(r.integers(2, 5))):
                hs = np.array([r.uniform(0.4, 0.9), r.uniform(0.4, 0.9), r.uniform(0.2, 0.5)])
                h = r.uniform(0, math.pi)
                f = np.array([math.cos(h), math.sin(h), 0.0])
                c = np.array([p[0] + r.normal(0, 0.4), p[1] + r.normal(0, 0.4), z + hs[2] + 0.6 * k])
                mb.box(c, np.array([f, np.cross(_Z, f), _Z]), hs, LABEL_CLUTTER)
        r = streams[5]
        for i in range(cfg.sheds):      # sheds / bicycle shelters: too small for the cadastre, not in LoD-2
            sw, sd = r.uniform(2.5, 4.0), r.uniform(2.0, 3.0)
            p = free_spot(0.5 * math.hypot(sw, sd) + 0.3)
            if p is None:
                continue
            h = r.uniform(0, math.pi)
            f = np.array([math.cos(h), math.sin(h)])
            q = np.array([-f[1], f[0]])
            corners = np.array([[-sw / 2, -sd / 2], [sw / 2, -sd / 2], [sw / 2, sd / 2], [-sw / 2, sd / 2]])
            fp = p + corners @ np.array([f, q])
            base = float(np.floor(ground(fp).min() * 100) / 100)
            ez = base + r.uniform(2.2, 2.6)
            shed = BuildingSpec(f"IC_shed{i}", fp, base, float(ez), "flat", float(ez),
                                openings=(False, False, False, False))
            for srf in model_surfaces(shed)[1:5]:
                true_wall(mb, srf.polygon, False, eff, r, label=LABEL_UNMODELLED)
            true_roof(mb, shed, eff, LABEL_UNMODELLED)
        r = streams[6]
        for _ in range(eff.bushes):
            p = free_spot(1.2)
            if p is None:
                continue
            bush(mb, np.array([p[0], p[1], float(ground(p)[0])]), r, eff)
        r = streams[8]
        for _ in range(cfg.hedges):       # hedges (x- or y-aligned), dense leaf clouds 1.2-1.8 m high
            ln, wd, ht = r.uniform(4.0, 8.0), r.uniform(0.8, 1.2), r.uniform(1.2, 1.8)
            p = free_spot(ln / 2 + 0.5)
            if p is None:
                continue
            along_x = r.random() < 0.5
            radii = np.array([ln / 2, wd / 2, ht / 2]) if along_x else np.array([wd / 2, ln / 2, ht / 2])
            leaf_cloud(mb, np.array([p[0], p[1], float(ground(p)[0]) + ht / 2]), radii,
                       3.0 * max(eff.leaf_area_density, 0.1), 0.6 * eff.leaf_size_m, r)
        r = streams[7]
        n_bikes = eff.bicycles
        while n_bikes > 0:          # bicycle stands: groups of up to 4, 0.7 m apart
            m = min(n_bikes, int(r.integers(2, 5)))
            p = free_spot(0.4 * m + 1.0)
            if p is None:
                n_bikes -= m
                continue
            h = r.uniform(0, 2 * math.pi)
            f = np.array([math.cos(h), math.sin(h)])
            side = np.array([-f[1], f[0]])
            for j in range(m):
                q = p + (j - (m - 1) / 2) * 0.7 * side
                bicycle(mb, q, f, float(ground(q)[0]))
            n_bikes -= m

    info = {"yard_size_m": [X, Y]}
    return assemble("inner_courtyard", buildings, eff, ground, rng, clutter, info=info, unmodelled=missing,
                    unmodelled_open=btowers)
