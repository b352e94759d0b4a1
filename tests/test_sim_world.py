"""Procedural worlds: LoD-2 model geometry and the documented differences of the true world."""
from __future__ import annotations

import math

import numpy as np
import pytest

from georef_fg._o3d import o3d
from georef_fg.sim import world as W
from georef_fg.sim.config import InnerCourtyardWorld, UrbanCanyonWorld, WorldEffects

NO_EFFECTS = WorldEffects.none()
# a courtyard of plain row houses: no annexes (stair towers, balcony towers), garages, sheds or parked cars
PLAIN_YARD = dict(annex_probability=0.0, garages=0, sheds=0, yard_parking=0, hedges=0)


def _scene(V, T):
    s = o3d.t.geometry.RaycastingScene()
    s.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(T.astype(np.uint32)))
    return s


def _street_walls(w: W.World):
    return [s for s in w.surfaces if s.kind == "wall" and s.id.endswith("_wall0")]


def _cast_at_walls(w: W.World, walls, depth=2.0):
    """Cast one ray per wall from `depth` m in front of its centre (at 60 % height) towards it."""
    scene = _scene(w.true_vertices, w.true_triangles)
    o, d, n, c = [], [], [], []
    for s in walls:
        nn = W.polygon_normal(s.polygon)
        p = s.polygon[:4].mean(axis=0)
        p[2] = s.polygon[0, 2] + 0.6 * (s.polygon[2, 2] - s.polygon[1, 2])
        o.append(p + depth * nn), d.append(-nn), n.append(nn), c.append(p)
    rays = np.hstack([np.array(o), np.array(d)]).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return depth - t   # signed: + = true surface in front of the model plane


def test_canyon_model_facades_parallel_to_street():
    cfg = UrbanCanyonWorld()
    w = W.urban_canyon(cfg, np.random.default_rng(0))
    u = np.array([math.sin(math.radians(cfg.street_azimuth_deg)), math.cos(math.radians(cfg.street_azimuth_deg)), 0])
    lv = np.array([-u[1], u[0], 0.0])
    fronts = _street_walls(w)
    assert len(fronts) == len(cfg.west_building_lengths_m) + len(cfg.east_building_lengths_m) + cfg.east_jutties
    for s in fronts:
        n = W.polygon_normal(s.polygon)
        assert abs(n @ u) < 1e-9                       # parallel to the street
        side = s.polygon[:, :2].mean(axis=0) @ lv[:2]
        assert np.sign(n @ lv) == -np.sign(side)       # outward = towards the street
    # transverse facades facing the street space exist only on the east side (house edges, jutties)
    bays = [b for b in w.buildings if b.parent_id is not None]
    assert len(bays) == cfg.east_jutties and all(b.parent_id.startswith("UC_E") for b in bays)
    kinds = {s.kind for s in w.surfaces}
    assert {"wall", "roof", "ground", "closure"} <= kinds
    assert w.constraint_facades == ("UC_W00_wall0",)
    c = next(s for s in w.surfaces if s.id == "UC_W00_wall0")
    assert np.linalg.norm(c.polygon[1] - c.polygon[0]) == pytest.approx(cfg.west_building_lengths_m[0])


def test_true_world_equals_model_without_effects():
    w = W.urban_canyon(UrbanCanyonWorld(effects=NO_EFFECTS), np.random.default_rng(1))
    parents = {b.parent_id for b in w.buildings if b.parent_id}
    delta = _cast_at_walls(w, [s for s in _street_walls(w) if s.building_id not in parents])
    np.testing.assert_allclose(delta, 0.0, atol=2e-4)
    # the model DTM samples the true terrain: node heights agree
    xy = np.column_stack([w.dtm_x0 + 10 + np.arange(5), w.dtm_y0 + 20 + np.zeros(5)])
    np.testing.assert_allclose(w.ground_height(xy), w.dtm_heights[20, 10:15], atol=1e-12)


def test_facade_offsets_have_configured_sigma():
    eff = NO_EFFECTS.model_copy(update={"facade_offset_sigma_m": 0.05})
    deltas = []
    for seed in range(4):
        cfg = InnerCourtyardWorld(effects=eff, buildings_per_side=(6, 5), **PLAIN_YARD)
        w = W.inner_courtyard(cfg, np.random.default_rng(seed))
        deltas.append(_cast_at_walls(w, _street_walls(w), depth=1.0))
    d = np.concatenate(deltas)
    n = len(d)
    assert abs(d.mean()) < 4 * 0.05 / math.sqrt(n)
    assert d.std() == pytest.approx(0.05, rel=4 / math.sqrt(2 * n))


def test_window_recesses_and_balconies_present():
    eff = NO_EFFECTS.model_copy(update={"window_recess_m": 0.15, "balcony_probability": 0.5})
    w = W.urban_canyon(UrbanCanyonWorld(effects=eff), np.random.default_rng(2))
    assert (w.true_labels == W.LABEL_DETAIL).sum() > 500
    # rays along a window row (1.5 m above floor 1 sill) hit either the wall plane, a recess (-15 cm) or a
    # balcony (in front)
    s = next(s for s in w.surfaces if s.id == "UC_W00_wall0")
    n = W.polygon_normal(s.polygon)
    e = (s.polygon[1] - s.polygon[0]) / np.linalg.norm(s.polygon[1] - s.polygon[0])
    z = s.polygon[0, 2] + 3.0 + 0.9 + 0.75
    us = np.linspace(1, np.linalg.norm(s.polygon[1] - s.polygon[0]) - 1, 400)
    o = s.polygon[0] + us[:, None] * e + 3.0 * n
    o[:, 2] = z
    rays = np.hstack([o, np.broadcast_to(-n, o.shape)]).astype(np.float32)
    t = _scene(w.true_vertices, w.true_triangles).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    delta = 3.0 - t
    assert np.mean(np.isclose(delta, -0.15, atol=1e-3)) > 0.2      # windows: recessed reveals
    assert np.mean(np.isclose(delta, 0.0, atol=1e-3)) > 0.2        # plain wall between them


def test_clutter_is_absent_from_the_model():
    w = W.urban_canyon(UrbanCanyonWorld(), np.random.default_rng(3))
    assert (w.true_labels == W.LABEL_CLUTTER).sum() >= 12 * 6       # cars (2 boxes) + objects
    ids = {s.id for s in w.surfaces}
    assert not any("car" in i for i in ids)


def test_world_is_seeded():
    a = W.urban_canyon(UrbanCanyonWorld(), np.random.default_rng(5))
    b = W.urban_canyon(UrbanCanyonWorld(), np.random.default_rng(5))
    np.testing.assert_array_equal(a.true_vertices, b.true_vertices)
    cfg = InnerCourtyardWorld()
    c = W.inner_courtyard(cfg, np.random.default_rng(5))
    d = W.inner_courtyard(cfg, np.random.default_rng(5))
    np.testing.assert_array_equal(c.true_vertices, d.true_vertices)
    ring = [b for b in c.buildings if b.parent_id is None and not b.id.startswith("IC_G")]
    assert c.kind == "inner_courtyard" and len(ring) == 2 * sum(cfg.buildings_per_side)
    assert sum(b.id.startswith("IC_G") for b in c.buildings) == cfg.garages


def test_effects_none_leaves_only_walls_roofs_terrain():
    for w in (W.urban_canyon(UrbanCanyonWorld(effects=NO_EFFECTS), np.random.default_rng(6)),
              W.inner_courtyard(InnerCourtyardWorld(effects=NO_EFFECTS, **PLAIN_YARD), np.random.default_rng(6))):
        assert set(np.unique(w.true_labels)) <= {W.LABEL_TERRAIN, W.LABEL_WALL, W.LABEL_ROOF}
        assert w.unmodelled == []


def test_row_houses_are_separate_buildings():
    """Each house of a row is its own LoD-2 building with its own four walls (as in the NRW tiles)."""
    cfg = UrbanCanyonWorld()
    w = W.urban_canyon(cfg, np.random.default_rng(7))
    houses = [b for b in w.buildings if b.parent_id is None]
    assert len(houses) == len(cfg.west_building_lengths_m) + len(cfg.east_building_lengths_m)
    for b in houses:
        walls = [s for s in w.surfaces if s.building_id == b.id and s.kind == "wall"]
        assert len(walls) == 4
    east = sorted((b for b in houses if b.id.startswith("UC_E")), key=lambda b: b.id)
    lengths = [float(np.linalg.norm(b.footprint[1] - b.footprint[0])) for b in east]
    np.testing.assert_allclose(lengths, cfg.east_building_lengths_m, atol=1e-9)


def test_tree_crown_transmission_follows_beer_lambert():
    """A beam crossing a leaf cloud of leaf area density LAD along a path l passes with probability
    exp(-G LAD l), G = 1/2 for randomly oriented flat leaves (a closed-form property of the Poisson leaf
    model); checked on rays through a sphere of radius 3 m."""
    R = 3.0
    for lad in (0.5, 1.0):
        mb = W.MeshBuilder()
        n = W.leaf_cloud(mb, np.zeros(3), np.array([R, R, R]), lad, 0.3, np.random.default_rng(11))
        assert n == round(lad * 4 / 3 * math.pi * R ** 3 / (math.sqrt(3) / 4 * 0.09))
        V, T, _ = mb.build()
        rng = np.random.default_rng(12)
        N = 4000
        y, z = rng.uniform(-1.0, 1.0, N), rng.uniform(-1.0, 1.0, N)
        o = np.column_stack([np.full(N, -10.0), y, z])
        rays = np.hstack([o, np.tile([1.0, 0.0, 0.0], (N, 1))]).astype(np.float32)
        t = _scene(V, T).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        path = 2 * np.sqrt(R ** 2 - y ** 2 - z ** 2)
        p_expected = float(np.mean(np.exp(-0.5 * lad * path)))
        p = float(np.isinf(t).mean())
        # binomial noise (4 sigma) + 0.05 for the finite leaves at the crown's edge
        assert abs(p - p_expected) < 4 * math.sqrt(p_expected * (1 - p_expected) / N) + 0.05, (lad, p, p_expected)


def test_interior_returns_behind_windows_and_away_from_side_walls():
    eff = NO_EFFECTS.model_copy(update={"window_recess_m": 0.15, "window_interior_probability": 1.0})
    w = W.urban_canyon(UrbanCanyonWorld(effects=eff), np.random.default_rng(2))
    s = next(s for s in w.surfaces if s.id == "UC_W00_wall0")
    n = W.polygon_normal(s.polygon)
    e = (s.polygon[1] - s.polygon[0]) / np.linalg.norm(s.polygon[1] - s.polygon[0])
    L = float(np.linalg.norm(s.polygon[1] - s.polygon[0]))
    us = np.linspace(2, L - 2, 400)
    o = s.polygon[0] + us[:, None] * e + 3.0 * n
    o[:, 2] = s.polygon[0, 2] + 3.0 + 0.9 + 0.85          # through the floor-1 windows
    rays = np.hstack([o, np.broadcast_to(-n, o.shape)]).astype(np.float32)
    ans = _scene(w.true_vertices, w.true_triangles).cast_rays(o3d.core.Tensor(rays))
    delta = 3.0 - ans["t_hit"].numpy()
    lab = w.true_labels[ans["primitive_ids"].numpy().astype(np.int64)]
    lo, hi = eff.room_depth_m
    inside = lab == W.LABEL_INTERIOR
    assert inside.mean() > 0.2                                   # the windows show the rooms behind them
    assert np.all((delta[inside] <= -lo + 1e-3) & (delta[inside] >= -hi - 1e-3))
    assert np.mean(np.isclose(delta, 0.0, atol=1e-3)) > 0.2      # plain wall between the windows
    # no room comes closer than ROOM_END_MARGIN_M to the plane of a wall's end (a side or party wall)
    tri = w.true_triangles[w.true_labels == W.LABEL_INTERIOR]
    for b in w.buildings:
        c = b.footprint
        a0 = (c[1] - c[0]) / np.linalg.norm(c[1] - c[0])
        L0 = float(np.linalg.norm(c[1] - c[0]))
        V = w.true_vertices[tri.ravel()][:, :2]
        q = V - c[0]
        u, v = q @ a0, q @ np.array([-a0[1], a0[0]])
        mine = (u > -0.01) & (u < L0 + 0.01) & (v > 0.05) & (v < np.linalg.norm(c[3] - c[0]) - 0.05)
        if mine.any():
            assert u[mine].min() >= W.ROOM_END_MARGIN_M - 1e-6 and u[mine].max() <= L0 - W.ROOM_END_MARGIN_M + 1e-6


def test_switching_one_effect_off_keeps_the_rest():
    """Every wall and kind of object draws from its own random stream: without trees the walls are the same."""
    a = W.urban_canyon(UrbanCanyonWorld(), np.random.default_rng(8))
    b = W.urban_canyon(UrbanCanyonWorld(effects=WorldEffects(trees=0)), np.random.default_rng(8))
    for lab in (W.LABEL_WALL, W.LABEL_DETAIL, W.LABEL_INTERIOR):
        ta, tb = a.true_triangles[a.true_labels == lab], b.true_triangles[b.true_labels == lab]
        np.testing.assert_array_equal(a.true_vertices[ta], b.true_vertices[tb])
    assert (b.true_labels == W.LABEL_VEGETATION).sum() == 0 < (a.true_labels == W.LABEL_VEGETATION).sum()


def test_parked_cars_fill_the_lanes():
    """parked_cars cars / vans (two boxes, 24 triangles each) in the parking lanes, none overlapping."""
    eff = NO_EFFECTS.model_copy(update={"parked_cars": 20, "van_share": 0.3})
    w = W.urban_canyon(UrbanCanyonWorld(effects=eff), np.random.default_rng(9))
    assert (w.true_labels == W.LABEL_CLUTTER).sum() == 24 * 20
    V = w.true_vertices[w.true_triangles[w.true_labels == W.LABEL_CLUTTER]].reshape(20, 24 * 3, 3)
    u = np.array(w.info["street_dir"] + [0.0])
    s = V @ u
    order = np.argsort(s.min(axis=1))
    side = np.sign((V[:, :, :2] @ np.array(w.info["street_left"])).mean(axis=1))
    for sd in (-1.0, 1.0):
        idx = [i for i in order if side[i] == sd]
        for i, j in zip(idx, idx[1:]):
            assert s[j].min() > s[i].max()                       # one behind the other


def test_unmodelled_annexes_are_in_the_true_world_only():
    """Balcony towers added after the survey: scanned (rays at a balcony hit them), absent from the model."""
    cfg = InnerCourtyardWorld(annex_probability=1.0, annex_unmodelled_probability=0.5)
    w = W.inner_courtyard(cfg, np.random.default_rng(10))
    assert len(w.unmodelled) >= 3
    assert not {s.building_id for s in w.surfaces} & {b.id for b in w.unmodelled}
    scene = _scene(w.true_vertices, w.true_triangles)
    for b in w.unmodelled:
        c = b.footprint
        a = (c[1] - c[0]) / np.linalg.norm(c[1] - c[0])
        out = np.array([a[1], -a[0]])
        mid = 0.5 * (c[0] + c[1])                       # front edge centre, first-floor balcony height
        z = b.base_z + cfg.effects.floor_height_m + 0.5 * cfg.effects.balcony_height_m
        o = np.array([[*(mid + 2.0 * out), z]])
        ans = scene.cast_rays(o3d.core.Tensor(np.hstack([o, [[-out[0], -out[1], 0.0]]]).astype(np.float32)))
        assert ans["t_hit"].numpy()[0] == pytest.approx(2.0, abs=1e-3)
        assert w.true_labels[int(ans["primitive_ids"].numpy()[0])] == W.LABEL_UNMODELLED
    parts = [b for b in w.buildings if b.parent_id is not None]
    assert parts and all(any(s.building_id == p.id and s.kind == "closure" for s in w.surfaces) for p in parts)


@pytest.mark.parametrize("world", ["urban_canyon", "inner_courtyard"])
def test_platform_keeps_clear_of_the_world(world):
    """The car / drone never comes closer than 1.2 m to anything but the ground (no collisions)."""
    from pathlib import Path

    from georef_fg.crs import make_local_frame
    from georef_fg.sim import scenarios as S
    from georef_fg.sim.config import load_scenario

    path = Path(__file__).resolve().parents[1] / "scenarios" / (
        "urban_canyon_riegl.toml" if world == "urban_canyon" else "inner_courtyard.toml")
    cfg = load_scenario(path)
    frame = make_local_frame(cfg.simulation.frame.crs, cfg.simulation.frame.origin)
    w = S.build_world(cfg, cfg.seed, path, frame)
    tr = S.build_trajectory(cfg, cfg.seed, w, frame, path)
    keep = w.true_labels != W.LABEL_TERRAIN
    scene = _scene(w.true_vertices, w.true_triangles[keep])
    d = scene.compute_distance(o3d.core.Tensor(np.asarray(tr.t[::10], np.float32))).numpy()
    assert d.min() > 1.2
