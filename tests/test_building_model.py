"""BuildingModel on hand-made buildings: outward normals, areas, mesh, closest facade vs brute force."""
from __future__ import annotations

import pickle

import numpy as np
import pytest

from georef_fg.objectspace.building import (BuildingModel, DegeneratePolygonError, build_model,
                                            closest_point_on_triangles, facade_from_rings)


def box_rings(x0, y0, z0, lx, ly, lz):
    """Axis-aligned box: dict name -> (kind, ring, outward normal)."""
    x1, y1, z1 = x0 + lx, y0 + ly, z0 + lz
    return {
        "south": ("wall", [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)], (0, -1, 0)),
        "east": ("wall", [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)], (1, 0, 0)),
        "north": ("wall", [(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)], (0, 1, 0)),
        "west": ("wall", [(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)], (-1, 0, 0)),
        "roof": ("roof", [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)], (0, 0, 1)),
        "ground": ("ground", [(x0, y0, z0), (x0, y1, z0), (x1, y1, z0), (x1, y0, z0)], (0, 0, -1)),
    }


def make_box_model(rng, flip_some=True, box=(0.0, 0.0, 0.0, 10.0, 6.0, 4.0), bid="B1"):
    rings = box_rings(*box)
    facades, expected = [], {}
    for name, (kind, ring, n) in rings.items():
        r = np.array(ring, float)
        if flip_some and rng.random() < 0.5:
            r = r[::-1]
        facades.append(facade_from_rings(f"{bid}_{name}", kind, bid, r))
        expected[f"{bid}_{name}"] = np.array(n, float)
    return build_model(facades, source="box"), expected


def test_box_normals_outward_areas_residuals(rng):
    for trial in range(5):
        model, expected = make_box_model(rng)
        for f in model.facades:
            np.testing.assert_allclose(f.plane.n, expected[f.id], atol=1e-12)
            # plane passes through the polygon
            assert np.max(np.abs(f.plane.signed_distance(f.polygon))) < 1e-9
            assert f.planarity_residual_m < 1e-9
        areas = {f.id.split("_")[1]: f.area_m2 for f in model.facades}
        assert areas["south"] == pytest.approx(40.0) and areas["north"] == pytest.approx(40.0)
        assert areas["east"] == pytest.approx(24.0) and areas["west"] == pytest.approx(24.0)
        assert areas["roof"] == pytest.approx(60.0) and areas["ground"] == pytest.approx(60.0)
    np.testing.assert_allclose(model.bounds(), [0, 0, 0, 10, 6, 4])


def test_l_shaped_building_parity_orientation(rng):
    """An L-shape, where the centroid rule fails for the inner corner walls: outward via ray parity."""
    # footprint (counter-clockwise): L with arms 20 x 6 and 6 x 20
    fp = np.array([(0, 0), (20, 0), (20, 6), (6, 6), (6, 20), (0, 20)], float)
    h = 5.0
    facades, expected = [], {}
    m = len(fp)
    for i in range(m):
        a, b = fp[i], fp[(i + 1) % m]
        ring = np.array([(*a, 0), (*b, 0), (*b, h), (*a, h)], float)
        edge = b - a
        n_out = np.array([edge[1], -edge[0], 0.0]) / np.linalg.norm(edge)  # right of a CCW edge
        if rng.random() < 0.5:
            ring = ring[::-1]
        facades.append(facade_from_rings(f"w{i}", "wall", "L", ring))
        expected[f"w{i}"] = n_out
    roof = np.column_stack([fp, np.full(m, h)])
    ground = np.column_stack([fp, np.zeros(m)])[::-1]
    facades.append(facade_from_rings("roof", "roof", "L", roof[::-1]))  # wrong ring sense on purpose
    facades.append(facade_from_rings("ground", "ground", "L", ground[::-1]))
    expected["roof"] = np.array([0, 0, 1.0])
    expected["ground"] = np.array([0, 0, -1.0])
    model = build_model(facades)
    for f in model.facades:
        np.testing.assert_allclose(f.plane.n, expected[f.id], atol=1e-12, err_msg=f.id)
    assert model.facade("roof").area_m2 == pytest.approx(20 * 6 + 6 * 14)
    # the inner-corner walls (w2: y=6 from x 20->6, w3: x=6) point away from the centroid side check
    assert model.facade("w2").plane.n[1] == pytest.approx(1.0)
    assert model.facade("w3").plane.n[0] == pytest.approx(1.0)


def test_gabled_house_normals():
    """Gable roof: two sloped roof faces up and out, triangular gable walls, no ground surface (open)."""
    L, W, H, R = 10.0, 8.0, 3.0, 2.0   # length (x), width (y), eaves height, ridge rise
    pts = dict(a=(0, 0, H), b=(L, 0, H), c=(L, W, H), d=(0, W, H), r0=(0, W / 2, H + R), r1=(L, W / 2, H + R))
    P = {k: np.array(v, float) for k, v in pts.items()}
    facades = [
        facade_from_rings("roofS", "roof", "G", [P["a"], P["b"], P["r1"], P["r0"]][::-1]),
        facade_from_rings("roofN", "roof", "G", [P["c"], P["d"], P["r0"], P["r1"]]),
        facade_from_rings("gableW", "wall", "G", [P["d"], P["a"], P["r0"]][::-1]),
        facade_from_rings("gableE", "wall", "G", [P["b"], P["c"], P["r1"]]),
        facade_from_rings("wallS", "wall", "G", [(0, 0, 0), (L, 0, 0), P["b"], P["a"]]),
        facade_from_rings("wallN", "wall", "G", [(L, W, 0), (0, W, 0), P["d"], P["c"]][::-1]),
    ]
    model = build_model(facades)
    s = np.hypot(W / 2, R)
    np.testing.assert_allclose(model.facade("roofS").plane.n, [0, -R / s, (W / 2) / s], atol=1e-12)
    np.testing.assert_allclose(model.facade("roofN").plane.n, [0, R / s, (W / 2) / s], atol=1e-12)
    np.testing.assert_allclose(model.facade("gableW").plane.n, [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(model.facade("gableE").plane.n, [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(model.facade("wallS").plane.n, [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(model.facade("wallN").plane.n, [0, 1, 0], atol=1e-12)
    assert model.facade("roofS").area_m2 == pytest.approx(L * s)
    assert model.facade("gableE").area_m2 == pytest.approx(0.5 * W * R)


def test_hole_area_and_mesh():
    ext = [(0, 0, 0), (10, 0, 0), (10, 0, 5), (0, 0, 5)]
    hole = [(2, 0, 1), (4, 0, 1), (4, 0, 3), (2, 0, 3)]
    f = facade_from_rings("w", "wall", "B", ext, holes=[hole])
    assert f.area_m2 == pytest.approx(50.0 - 4.0)
    model = BuildingModel([f])
    V, T, TF = model.mesh()
    a = np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1) / 2
    assert a.sum() == pytest.approx(46.0)
    assert np.all(TF == 0)
    # a point in the hole is 1 m away from the wall edge of the hole... closest point lies on the hole border
    idx, cp, d = model.closest_facade([[3.0, 0.0, 2.0]])
    assert idx[0] == 0 and d[0] == pytest.approx(1.0)


def test_degenerate_polygons_rejected():
    with pytest.raises(DegeneratePolygonError):
        facade_from_rings("x", "wall", "B", [(0, 0, 0), (1, 0, 0), (0, 0, 0), (1, 0, 0)])
    with pytest.raises(DegeneratePolygonError):
        facade_from_rings("x", "wall", "B", [(0, 0, 0), (1, 0, 0), (2, 0, 0)])
    with pytest.raises(ValueError):
        facade_from_rings("x", "wall", "B", [(0, 0, 0), (1, 0, np.nan), (2, 1, 0)])


def _box_face_closest(P, box):
    """Independent brute force for an axis-aligned box: closest point on each of the 6 faces by clamping."""
    x0, y0, z0, lx, ly, lz = box
    lo, hi = np.array([x0, y0, z0]), np.array([x0 + lx, y0 + ly, z0 + lz])
    out = {}
    names = {(0, 0): "west", (0, 1): "east", (1, 0): "south", (1, 1): "north", (2, 0): "ground", (2, 1): "roof"}
    for (ax, side), name in names.items():
        q = np.clip(P, lo, hi)
        q[:, ax] = lo[ax] if side == 0 else hi[ax]
        out[name] = q
    return out


def test_closest_facade_vs_brute_force(rng):
    box = (100.0, -50.0, 20.0, 10.0, 6.0, 4.0)
    model, _ = make_box_model(rng, box=box)
    P = rng.uniform([95, -55, 15], [115, -39, 29], size=(2000, 3))
    idx, cp, d = model.closest_facade(P)
    bf = _box_face_closest(P, box)
    names = list(bf)
    D = np.stack([np.linalg.norm(P - bf[n], axis=1) for n in names], axis=1)
    best = D.min(axis=1)
    np.testing.assert_allclose(d, best, atol=1e-9)
    # the chosen facade attains the minimum distance (ties at edges are allowed)
    chosen = np.array([names.index(model.facades[i].id.split("_")[1]) for i in idx])
    np.testing.assert_allclose(D[np.arange(len(P)), chosen], best, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(P - cp, axis=1), d, atol=1e-12)
    # kinds filter: walls only
    idx_w, _, d_w = model.closest_facade(P, kinds=("wall",))
    wall_cols = [names.index(n) for n in ("south", "east", "north", "west")]
    np.testing.assert_allclose(d_w, D[:, wall_cols].min(axis=1), atol=1e-9)
    assert {model.facades[i].kind for i in idx_w} == {"wall"}
    # non-finite query points and an empty selection
    idx2, cp2, d2 = model.closest_facade(np.array([[np.nan, 0, 0], [100, -50, 30]]))
    assert idx2[0] == -1 and np.isinf(d2[0]) and idx2[1] >= 0
    idx3, _, d3 = model.closest_facade(P[:3], kinds=("closure",))
    assert np.all(idx3 == -1) and np.all(np.isinf(d3))


def test_closest_point_on_triangles_vs_dense_sampling(rng):
    a, b, c = np.array([0.0, 0, 0]), np.array([2.0, 0.3, 0.1]), np.array([0.4, 1.7, -0.2])
    P = rng.normal(size=(60, 3)) * 2
    cp = closest_point_on_triangles(P, np.tile(a, (60, 1)), np.tile(b, (60, 1)), np.tile(c, (60, 1)))
    # dense barycentric sampling as an independent reference
    s = np.linspace(0, 1, 201)
    u, v = np.meshgrid(s, s)
    m = (u + v) <= 1
    S = a + np.outer(u[m], b - a) + np.outer(v[m], c - a)
    dmin = np.min(np.linalg.norm(P[:, None, :] - S[None, :, :], axis=2), axis=1)
    d = np.linalg.norm(P - cp, axis=1)
    assert np.all(d <= dmin + 1e-12)
    assert np.all(dmin - d < 0.015)


def test_select_facade_lookup_and_pickle(rng):
    model, _ = make_box_model(rng)
    walls = model.select(("wall",))
    assert len(walls) == 4 and all(f.kind == "wall" for f in walls)
    assert model.facade_index("B1_roof") == [f.id for f in model.facades].index("B1_roof")
    assert model.facade(0) is model.facades[0]
    with pytest.raises(KeyError):
        model.facade("nope")
    with pytest.raises(ValueError):
        model.select(("windows",))
    model.closest_facade(np.zeros((1, 3)))            # builds a scene that must not be pickled
    m2 = pickle.loads(pickle.dumps(model))
    i1, _, d1 = model.closest_facade([[5, 3, 10]])
    i2, _, d2 = m2.closest_facade([[5, 3, 10]])
    assert i1[0] == i2[0] and d1[0] == pytest.approx(d2[0]) == pytest.approx(6.0)
    with pytest.raises(ValueError):
        BuildingModel([model.facades[0], model.facades[0]])


def test_open_shell_without_ground(rng):
    """Zurich-style shells without ground surfaces: still outward (the upward-ray inside test)."""
    for trial in range(5):
        rings = box_rings(0.0, 0.0, 0.0, 8.0, 5.0, 3.0)
        facades, expected = [], {}
        for name, (kind, ring, n) in rings.items():
            if kind == "ground":
                continue
            r = np.array(ring, float)
            if rng.random() < 0.5:
                r = r[::-1]
            facades.append(facade_from_rings(name, kind, "open", r))
            expected[name] = np.array(n, float)
        model = build_model(facades)
        for f in model.facades:
            np.testing.assert_allclose(f.plane.n, expected[f.id], atol=1e-12, err_msg=f.id)


def test_closed_shell_sum_of_area_vectors_vanishes(rng):
    """Divergence theorem: for a closed shell with outward normals sum(A n) = 0 and sum(A d)/3 = volume."""
    model, _ = make_box_model(rng, box=(3.0, -2.0, 1.0, 10.0, 6.0, 4.0))
    s = sum(f.area_m2 * f.plane.n for f in model.facades)
    np.testing.assert_allclose(s, 0.0, atol=1e-9)
    vol = sum(f.area_m2 * f.plane.d for f in model.facades) / 3.0
    assert vol == pytest.approx(240.0)


def test_ray_hit_counts_chunking_matches_full(rng):
    from georef_fg.objectspace.building import _ray_hit_counts, _ray_triangle_hits

    A, B, C = (rng.normal(size=(57, 3)) for _ in range(3))
    O, D = rng.normal(size=(23, 3)) * 3, rng.normal(size=(23, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    own_t, own_r = rng.integers(0, 5, 57), rng.integers(0, 5, 23)
    full = (_ray_triangle_hits(O, D, A, B, C) & (own_t[None, :] != own_r[:, None])).sum(axis=1)
    for mp in (1, 7, 100, 10_000):
        np.testing.assert_array_equal(_ray_hit_counts(O, D, A, B, C, own_r, own_t, max_pairs=mp), full)


def test_closest_facade_far_from_origin(rng):
    """A model in raw UTM-size coordinates (no frame): the float32 scene is centred, results stay exact."""
    box = (327000.0, 5727000.0, 20.0, 10.0, 6.0, 4.0)
    model, _ = make_box_model(rng, box=box)
    P = rng.uniform([326995, 5726995, 15], [327015, 5727011, 29], size=(500, 3))
    _, _, d = model.closest_facade(P)
    bf = _box_face_closest(P, box)
    best = np.min(np.stack([np.linalg.norm(P - q, axis=1) for q in bf.values()], axis=1), axis=1)
    np.testing.assert_allclose(d, best, atol=1e-6)
