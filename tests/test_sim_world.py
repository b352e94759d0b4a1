"""Procedural worlds: LoD-2 model geometry and the documented differences of the true world."""
from __future__ import annotations

import math

import numpy as np
import pytest

from georef_fg._o3d import o3d
from georef_fg.sim import world as W
from georef_fg.sim.config import InnerCourtyardWorld, UrbanCanyonWorld, WorldEffects

NO_EFFECTS = WorldEffects(facade_offset_sigma_m=0.0, facade_tilt_sigma_deg=0.0, window_recess_m=0.0,
                          balcony_probability=0.0, roof_overhang_m=0.0, terrain_roughness_sigma_m=0.0,
                          parked_cars=0, clutter_objects=0, containers=0, material_stacks=0)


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
        cfg = InnerCourtyardWorld(effects=eff, buildings_per_side=(6, 5))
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
    c = W.inner_courtyard(InnerCourtyardWorld(), np.random.default_rng(5))
    assert c.kind == "inner_courtyard" and len(c.buildings) == 14
