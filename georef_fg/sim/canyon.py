"""The urban canyon world (thesis section 5.5.2): two rows of row houses along a straight street.

World frame: local ENU at the project origin (metres); s along the street, l to its left (west-ish).
"""
from __future__ import annotations

import math

import numpy as np

from georef_fg.conventions import FloatArray
from georef_fg.sim.config import UrbanCanyonWorld
from georef_fg.sim.mesh import LABEL_CLUTTER, MeshBuilder
from georef_fg.sim.objects import bicycle, car_box, tree
from georef_fg.sim.world import World, _streams, assemble, jutty, row_buildings


def urban_canyon(cfg: UrbanCanyonWorld, rng: np.random.Generator) -> World:
    """Street along azimuth `street_azimuth_deg`; s along the street, l to the left (west-ish) of it.

    The west row's first building (id UC_W00, street facade UC_W00_wall0) is long: it is the constraint
    facade, parallel to the street and seen for roughly the first 19 s of the car's drive. The other houses
    are 5-9.5 m wide row houses, each its own building. Not in the model: street trees in the parking lanes
    (street_tree_sides; crowns over the lanes, 4.5 m clearance), parked cars and vans in both parking lanes,
    bicycles against the facades, posts, signs, bins, cabinets and bollards on the sidewalks.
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
        cand = [b for b in east if np.linalg.norm(b.footprint[1] - b.footprint[0]) >= 6.0]
        picks = rng.choice(len(cand), size=min(cfg.east_jutties, len(cand)), replace=False)
        for k, i in enumerate(sorted(picks)):
            b = cand[i]
            L = float(np.linalg.norm(b.footprint[1] - b.footprint[0]))
            w = rng.uniform(2.5, min(4.0, L - 2.0))
            bays.append(jutty(b, rng.uniform(1.0, L - w - 1.0), w, rng.uniform(0.8, 1.4), k, ground))
    buildings = west + east + bays
    row_end = cfg.row_start_m + max(sum(cfg.west_building_lengths_m), sum(cfg.east_building_lengths_m))
    park_l = curb_l - 1.1
    axes_st = np.array([[u[0], u[1], 0], [lv[0], lv[1], 0], [0, 0, 1]])

    def clutter(mb: MeshBuilder, r: np.random.Generator) -> None:
        streams = _streams(r, 4)        # one random stream per kind of object
        r = streams[0]
        # street trees in the parking lanes (tree pits between the parking bays), at least 8 m apart per side
        sides = {"east": (-1.0,), "west": (1.0,), "both": (1.0, -1.0)}[cfg.street_tree_sides]
        trees_at: list[tuple[float, float]] = []     # (s, side)
        tries = 0
        while len(trees_at) < eff.trees and tries < 400:
            tries += 1
            side = sides[int(r.integers(0, len(sides)))]
            s = r.uniform(cfg.row_start_m + 4, row_end - 4)
            if any(abs(s - s2) < 8.0 and side == sd for s2, sd in trees_at):
                continue
            trees_at.append((s, side))
            xy = s * u + side * park_l * lv
            tree(mb, np.array([xy[0], xy[1], float(ground(xy)[0])]), eff, r)
        r = streams[1]
        # parking lanes: the slots (cars / vans one behind the other, 0.6-2.5 m apart, none at a tree pit);
        # parked_cars of them are taken
        slots: list[tuple[float, float, bool]] = []
        for side in (1.0, -1.0):
            s = cfg.row_start_m + 2.0 + r.uniform(0.0, 2.0)
            while True:
                van = r.random() < eff.van_share
                hl = 2.6 if van else 2.2
                c = s + hl
                if c + hl > row_end - 2.0:
                    break
                # (the 1e-9: after s = tree + 1.5 the next car's centre is exactly hl + 1.5 from that tree, and
                # rounding must not make it clash again -- an endless loop on the long canyon)
                clash = [st for st, sd in trees_at if sd == side and abs(c - st) < hl + 1.5 - 1e-9]
                if clash:
                    s = max(clash) + 1.5
                    continue
                slots.append((c, side, van))
                s = c + hl + r.uniform(0.6, 2.5)
        for i in sorted(r.choice(len(slots), size=min(eff.parked_cars, len(slots)), replace=False)):
            c, side, van = slots[i]
            xy = c * u + side * park_l * lv
            car_box(mb, xy, u, float(ground(xy)[0]), van=van)
        r = streams[2]
        for _ in range(eff.clutter_objects):
            side = 1.0 if r.random() < 0.5 else -1.0
            s = r.uniform(cfg.row_start_m + 1, row_end - 1)
            kind = r.integers(0, 5)
            if kind == 0:    # post / lamp post at the curb
                xy = s * u + side * (curb_l + 0.3) * lv
                half_size = np.array([0.08, 0.08, r.uniform(2.0, 3.0)])
            elif kind == 1:  # waste bin on the sidewalk
                xy = s * u + side * (curb_l + r.uniform(0.6, max(0.7, eff.sidewalk_width_m - 0.5))) * lv
                half_size = np.array([0.35, 0.3, 0.55])
            elif kind == 2:  # box / electrical cabinet
                xy = s * u + side * (curb_l + r.uniform(0.5, max(0.6, eff.sidewalk_width_m - 0.5))) * lv
                half_size = np.array([0.5, 0.3, r.uniform(0.5, 0.8)])
            elif kind == 3:  # traffic sign: pole and plate
                xy = s * u + side * (curb_l + 0.4) * lv
                z = float(ground(xy)[0])
                mb.box(np.array([xy[0], xy[1], z + 1.2]), axes_st, np.array([0.04, 0.04, 1.2]), LABEL_CLUTTER)
                mb.box(np.array([xy[0], xy[1], z + 2.1]), axes_st, np.array([0.03, 0.32, 0.32]), LABEL_CLUTTER)
                continue
            else:            # bollard at the curb
                xy = s * u + side * (curb_l + 0.25) * lv
                half_size = np.array([0.07, 0.07, 0.45])
            z = float(ground(xy)[0])
            mb.box(np.array([xy[0], xy[1], z + half_size[2]]), axes_st, half_size, LABEL_CLUTTER)
        r = streams[3]
        for _ in range(eff.bicycles):   # parked against the facades
            side = 1.0 if r.random() < 0.5 else -1.0
            s = r.uniform(cfg.row_start_m + 2, row_end - 2)
            xy = s * u + side * (half - 0.45) * lv
            bicycle(mb, xy, u, float(ground(xy)[0]))

    info = {"street_origin": [0.0, 0.0], "street_dir": u.tolist(), "street_left": lv.tolist(),
            "street_width_m": cfg.street_width_m, "row_start_m": cfg.row_start_m, "row_end_m": row_end}
    return assemble("urban_canyon", buildings, eff, ground, rng, clutter, info=info,
                    constraint=(f"{west[0].id}_wall0",))
