"""The grid nearest-facade path of PlaneAssigner (default) against the open3d reference path: the same
assignment, point for point, on a street with the cases that make the nearest facade ambiguous (coincident
party walls, bays meeting a facade in a T, gable walls, a wall with a window hole, an L-shaped wall, a slightly
non-planar wall) and a DTM on a rotated (project) grid."""
from __future__ import annotations

import numpy as np
import pytest

from georef_fg.config import AssignmentConfig, MeasurementNoise
from georef_fg.conventions import Pose
from georef_fg.objectspace.assignment import FacadeGrid, PlaneAssigner
from georef_fg.objectspace.building import build_model, facade_from_rings
from georef_fg.objectspace.dtm import DTM


def _box(x0, y0, x1, y1, h, bid, gable=0.0):
    """Walls of a box building (optionally gabled along x: the two x-end walls become pentagons) + roof."""
    c = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    out = []
    for i in range(4):
        (ax, ay), (bx, by) = c[i], c[(i + 1) % 4]
        ring = [(ax, ay, 0), (bx, by, 0), (bx, by, h), (ax, ay, h)]
        if gable and i in (1, 3):                      # walls at x = x1 and x = x0, along y
            ring = [(ax, ay, 0), (bx, by, 0), (bx, by, h), (ax, 0.5 * (ay + by), h + gable), (ax, ay, h)]
        out.append(facade_from_rings(f"{bid}_w{i}", "wall", bid, ring))
    out.append(facade_from_rings(f"{bid}_r", "roof", bid, [(x, y, h) for x, y in c]))
    return out


def street_model():
    f = []
    # north row: adjacent houses sharing (coincident) party walls, one gabled, one with a bay towards the street
    f += _box(0.0, 8.0, 12.0, 18.0, 10.0, "n0")
    f += _box(12.0, 8.0, 22.0, 18.0, 12.0, "n1", gable=3.0)
    f += _box(22.0, 8.0, 35.0, 18.0, 9.0, "n2")
    f += [facade_from_rings("n2_bay_w0", "wall", "n2", [(26, 6.5, 0), (30, 6.5, 0), (30, 6.5, 8), (26, 6.5, 8)]),
          facade_from_rings("n2_bay_w1", "wall", "n2", [(30, 6.5, 0), (30, 8, 0), (30, 8, 8), (30, 6.5, 8)]),
          facade_from_rings("n2_bay_w2", "wall", "n2", [(26, 8, 0), (26, 6.5, 0), (26, 6.5, 8), (26, 8, 8)])]
    # south row: a wall with a window hole, an L-shaped (non-convex) wall, a slightly non-planar wall
    f += [facade_from_rings("s0_w", "wall", "s0", [(0, -2, 0), (15, -2, 0), (15, -2, 11), (0, -2, 11)],
                            holes=[[(5, -2, 3), (5, -2, 5), (8, -2, 5), (8, -2, 3)]]),
          facade_from_rings("s1_w", "wall", "s1", [(15, -2, 0), (28, -2, 0), (28, -2, 6), (22, -2, 6),
                                                   (22, -2, 12), (15, -2, 12)]),
          facade_from_rings("s2_w", "wall", "s2", [(28, -2, 0), (35, -2.0, 0), (35, -2.03, 9), (28, -1.98, 9)]),
          facade_from_rings("s2_side", "wall", "s2", [(35, -2.0, 0), (35, -12, 0), (35, -12, 9), (35, -2.03, 9)])]
    return build_model(f)


def rotated_dtm():
    """A DTM whose nodes are a grid rotated by 3 degrees (a project grid in the local frame), gently sloped."""
    a = np.radians(3.0)
    ny, nx = 40, 60
    r, c = np.mgrid[0:ny, 0:nx].astype(float)
    x, y = -10.0 + c * np.cos(a) - r * np.sin(a), -15.0 + c * np.sin(a) + r * np.cos(a)
    h = 0.02 * x - 0.01 * y + 0.05 * np.sin(x)
    h[5, 7] = np.nan
    return DTM(-10.0, -15.0, 1.0, h, nodes=np.stack([x, y, h], axis=-1))


def near_facade_points(model, rng, n=120):
    """Points around every wall: its polygon's plane region grown by 1.5 m, up to +-1.3 m off the plane."""
    out = []
    for f in model.facades:
        if f.kind != "wall":
            continue
        P = np.asarray(f.polygon)
        u = P[1] - P[0]
        u[2] = 0.0
        u /= np.linalg.norm(u)
        t = P @ u
        z = P[:, 2]
        a = rng.uniform(t.min() - 1.5, t.max() + 1.5, n)
        h = rng.uniform(z.min() - 1.0, z.max() + 1.5, n)
        p = P[0] + np.outer(a - t[0], u)
        p[:, 2] = h
        out.append(p + np.outer(rng.normal(0.0, 0.45, n), f.plane.n))
    out.append(rng.uniform([-5, -8, -0.5], [40, 22, 2.0], (600, 3)))           # street, ground, anywhere
    return np.vstack(out)


@pytest.fixture(scope="module")
def scene():
    return street_model(), rotated_dtm()


def _same(a, b):
    np.testing.assert_array_equal(a.points_b, b.points_b)
    np.testing.assert_array_equal(a.plane_index, b.plane_index)
    np.testing.assert_array_equal(a.normals, b.normals)
    np.testing.assert_array_equal(a.offsets, b.offsets)
    np.testing.assert_array_equal(a.sigma_m, b.sigma_m)
    assert a.plane_ids == b.plane_ids and a.plane_kind == b.plane_kind and a.n_rejected == b.n_rejected


@pytest.mark.parametrize("use_roofs", [False, True])
def test_grid_path_equals_open3d_path(scene, use_roofs):
    model, dtm = scene
    rng = np.random.default_rng(11)
    pw = near_facade_points(model, rng)
    noise = MeasurementNoise(sigma_ls_model_m=0.05, sigma_ls_dtm_m=0.1)
    cfg = AssignmentConfig(use_roofs=use_roofs, min_points_per_plane=3, min_dtm_points_per_cell=2)
    ref = PlaneAssigner(model, dtm, cfg, noise, nearest="open3d")
    fast = PlaneAssigner(model, dtm, cfg, noise)
    n_model = 0
    for k, (sd_t, sd_r) in enumerate([(0.0, 0.0), (0.02, 0.05), (0.3, 0.5), (1.0, 5.0)]):
        truth = Pose(np.array([17.0, 3.0, 1.6]), np.array([0.01, -0.02, 0.3 + k]))
        pb = (pw - truth.t) @ truth.R
        pred = Pose(truth.t + rng.normal(0, sd_t, 3), truth.theta + rng.normal(0, np.radians(sd_r), 3))
        cov = np.diag([sd_t**2] * 3 + [np.radians(sd_r) ** 2] * 3)
        a, b = ref.assign(pb, pred, cov), fast.assign(pb, pred, cov)
        _same(a, b)
        n_model += sum(kk == "model" for kk in a.plane_kind)
        assert fast.last_stats.n_model_polygon == ref.last_stats.n_model_polygon
    assert n_model > 20                                         # the comparison is not vacuous


def test_grid_nearest_is_open3d_nearest_wherever_a_point_can_be_kept(scene):
    """Independent of the gate: every point whose open3d nearest wall contains its projection (eroded) within
    max_gate_m gets that wall from the grid; points the grid rejects have a nearest wall they cannot keep."""
    model, _ = scene
    rng = np.random.default_rng(5)
    pw = near_facade_points(model, rng, n=300)
    a = PlaneAssigner(model, None, AssignmentConfig(), MeasurementNoise())
    grid: FacadeGrid = a._grid
    fi, n_multi, n_o3d = grid.nearest(pw)
    ref = model.closest_facade(pw, kinds=("wall",))[0]
    poly = a._poly
    s = np.abs(np.einsum("ij,ij->i", pw, poly.normals[ref]) - poly.d[ref])
    keepable = (s <= 1.0) & poly.inside(pw, ref, 0.2)
    assert keepable.sum() > 1000 and n_multi > 100
    np.testing.assert_array_equal(fi[keepable], ref[keepable])
    # where the grid names another facade than open3d, the assigner cannot keep the point with either
    diff = np.flatnonzero(fi != ref)
    got = fi[diff]
    has = got >= 0
    s_got = np.abs(np.einsum("ij,ij->i", pw[diff][has], poly.normals[got[has]]) - poly.d[got[has]])
    assert not np.any((s_got <= 1.0) & poly.inside(pw[diff][has], got[has], 0.2))
    # party walls, T-junctions, the holed / L-shaped walls and the 3 cm non-planar wall (which widens the
    # ambiguity margin everywhere) send a part of the points to open3d -- by design of this scene, not all
    assert 0 < n_o3d < 0.4 * len(pw)


def test_convex_half_planes_match_the_even_odd_test(scene, rng):
    model, _ = scene
    a = PlaneAssigner(model, None, AssignmentConfig(), MeasurementNoise())
    poly = a._poly
    walls = [i for i, f in enumerate(model.facades) if f.kind == "wall"]
    assert not poly.convex[model.facade_index("s0_w")] and not poly.convex[model.facade_index("s1_w")]
    assert poly.convex[model.facade_index("n1_w1")]             # the gable pentagon
    pw = near_facade_points(model, rng, n=200)
    fi = np.asarray(rng.choice(walls, len(pw)))
    for buf in (0.0, 0.2, 0.5):
        np.testing.assert_array_equal(poly.inside_fast(pw, fi, buf), poly.inside(pw, fi, buf))


def test_dtm_cell_id_on_a_project_grid_matches_the_dtm(scene, rng):
    model, dtm = scene
    a = PlaneAssigner(model, dtm, AssignmentConfig(), MeasurementNoise())
    xy = rng.uniform([-15, -20], [60, 45], (20000, 2))
    xy[:50] = dtm.nodes[10, 10:60, :2]                                 # exactly on nodes: cell edges
    np.testing.assert_array_equal(a._dtm_cell_id(xy), dtm.cell_id(xy))


def test_unknown_nearest_mode_is_rejected(scene):
    model, dtm = scene
    with pytest.raises(ValueError, match="nearest"):
        PlaneAssigner(model, dtm, AssignmentConfig(), MeasurementNoise(), nearest="kdtree")


@pytest.mark.data
@pytest.mark.slow
def test_grid_path_equals_open3d_path_on_the_real_nrw_tile(data_dir):
    """~3 s: the NRW LoD-2 tile (party walls, gables, irregular polygons, cm-level non-planarity)."""
    from georef_fg.io.citygml import read_citygml

    model = read_citygml(data_dir / "citygml/LoD2_32_327_5727_1_NW.gml")
    rng = np.random.default_rng(17)
    centre = np.median(np.vstack([f.polygon for f in model.facades]), axis=0)
    walls = [f for f in model.facades if f.kind == "wall" and np.linalg.norm(f.polygon[0, :2] - centre[:2]) < 80]
    sub = type(model)(walls)
    pw = near_facade_points(sub, rng, n=40)
    pose = Pose(centre + [0.0, 0.0, 2.0], np.array([0.01, -0.02, 1.1]))
    pb = (pw - pose.t) @ pose.R
    noise = MeasurementNoise(sigma_ls_model_m=0.05)
    cfg = AssignmentConfig(min_points_per_plane=3)
    ref = PlaneAssigner(model, None, cfg, noise, nearest="open3d")
    fast = PlaneAssigner(model, None, cfg, noise)
    for sd in (0.02, 0.5):
        cov = np.diag([sd**2] * 3 + [np.radians(sd) ** 2] * 3)
        a, b = ref.assign(pb, pose, cov), fast.assign(pb, pose, cov)
        _same(a, b)
        assert a.n_planes > 20
