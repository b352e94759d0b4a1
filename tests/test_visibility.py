"""Line-of-sight test (objectspace/visibility.py, assignment step 7) on box buildings: closed-form ray distances,
hidden interior points, visible facades kept, and the PlaneAssigner with the test on and off."""
from __future__ import annotations

import math

import numpy as np
import pytest

from georef_fg.config import AssignmentConfig, MeasurementNoise
from georef_fg.conventions import Pose
from georef_fg.objectspace.assignment import PlaneAssigner
from georef_fg.objectspace.building import build_model
from georef_fg.objectspace.visibility import drop_hidden_points, hidden_points
from test_assignment import box_facades, to_body

# building b: x 0..20, y 0..10 (street facade b_w0 at y = 0, normal -y); building c east of it, set back 2 m
# (x 20..30, y 2..12): b's east wall b_w1 (x = 20, normal +x) is exposed for y in 0..2 (a transverse wall)
ORIGIN = np.array([10.0, -8.0, 1.5])
NOISE = MeasurementNoise(sigma_ls_model_m=0.02, sigma_ls_dtm_m=0.05)
WIDE = np.diag([0.5 ** 2] * 3 + [np.radians(0.01) ** 2] * 3)   # the start's sigma: 0.5 m


@pytest.fixture(scope="module")
def street():
    return build_model(box_facades() + box_facades(20.0, 2.0, 30.0, 12.0, bid="c"))


def test_first_hit_closed_form(street):
    d = np.array([[0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 5.0, 0.0]])
    t = street.first_hit(ORIGIN, d)
    assert t[0] == pytest.approx(8.0, abs=1e-4)                 # b_w0 at y = 0
    assert t[1] == pytest.approx(8.0 * math.sqrt(2.0), abs=1e-4)  # hits y = 0 at x = 18 (on b_w0)
    assert np.isinf(t[2])                                       # away from every building
    assert t[3] == pytest.approx(8.0, abs=1e-4)                 # direction length does not matter


def test_hidden_points_rule(street):
    e_x, e_y = np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])
    pts = np.array([
        [18.8, 3.0, 2.0],    # room behind b_w0, on a plane parallel to b_w1 (x = 20) 1.2 m inside: hidden
        [10.0, 0.0, 2.0],    # on b_w0 itself: visible
        [10.0, 0.15, 2.0],   # a window reveal 15 cm behind b_w0 (within the margin): visible
        [10.0, 0.5, 2.0],    # 0.5 m behind b_w0 but assigned to b_w0: the hit is on its own plane -> visible
        [10.0, 0.5, 2.0],    # the same point on a plane parallel to b_w1: hidden
    ])
    normals = np.array([e_x, e_y, e_y, e_y, e_x])
    offsets = np.array([20.0, 0.0, 0.0, 0.0, 20.0])
    got = hidden_points(pts, ORIGIN, normals, offsets, street, margin_m=0.3)
    assert got.tolist() == [True, False, False, False, True]


def test_exposed_transverse_wall_is_visible(street):
    # from (25, -8) the exposed part of b_w1 (x = 20, y in 0..2) is in plain view; from (10, -8) the same
    # points lie behind b's street facade
    p = np.array([[20.0, 1.0, 2.0], [20.0, 1.5, 3.0]])
    n = np.tile([1.0, 0.0, 0.0], (2, 1))
    d = np.full(2, 20.0)
    assert not hidden_points(p, np.array([25.0, -8.0, 1.5]), n, d, street, 0.3).any()
    assert hidden_points(p, ORIGIN, n, d, street, 0.3).all()


def _room_scene(street, rng):
    """Body points (pose: identity attitude at ORIGIN): 40 on b's street facade, 8 on a room wall 1.2 m behind
    the east wall b_w1 (seen through a window of b_w0), all noise-free."""
    f = street.facade("b_w0")
    x = rng.uniform(2.0, 18.0, 40)
    z = rng.uniform(1.0, 9.0, 40)
    facade = np.c_[x, np.zeros(40), z]
    room = np.c_[np.full(8, 18.8), rng.uniform(2.5, 4.0, 8), rng.uniform(1.0, 2.5, 8)]
    assert np.allclose(f.plane.n, [0.0, -1.0, 0.0], atol=1e-9)
    pose = Pose(ORIGIN.copy(), np.zeros(3))
    return pose, to_body(pose, facade), to_body(pose, room)


@pytest.mark.parametrize("kernels", [False, None])
def test_assigner_drops_room_points(street, kernels):
    rng = np.random.default_rng(27)
    pose, facade_b, room_b = _room_scene(street, rng)
    pb = np.vstack([facade_b, room_b])
    cfg = dict(max_gate_m=1.5, max_state_gate_m=0.0, mad_k=1e6)
    off = PlaneAssigner(street, None, AssignmentConfig(line_of_sight_test=False, **cfg), NOISE, kernels=kernels)
    on = PlaneAssigner(street, None, AssignmentConfig(**cfg), NOISE, kernels=kernels)
    a_off, s_off = off.assign_with_stats(pb, pose, WIDE)
    a_on, s_on = on.assign_with_stats(pb, pose, WIDE)
    # without the test the room points sit inside b_w1's gate (1.2 m <= 1.5 m) and polygon: assigned to it
    # (or to its party-wall twin c_w3, the same plane)
    assert len(a_off.plane_ids) == 2 and a_off.plane_ids[0] == "b_w0" and a_off.plane_ids[1] in ("b_w1", "c_w3")
    assert s_off.n_hidden == 0
    assert a_off.n_points == 48
    # with it they are hidden behind b_w0 and b_w1 is gone; the street facade keeps all its 40 points
    assert a_on.plane_ids == ("b_w0",)
    assert a_on.n_points == 40 and s_on.n_hidden == 8
    assert s_on.n_model_assigned == 40 and s_on.n_model_planes == 1
    assert a_on.n_rejected == a_off.n_rejected + 8
    kept = {tuple(p) for p in np.round(a_on.points_b, 9)}
    assert kept == {tuple(p) for p in np.round(facade_b, 9)}


def test_ray_origin_is_used(street):
    # a ray origin inside building b's street facade plane region: the room points are then seen from a point
    # 9 m ahead (inside b), where no surface lies between it and them -> not hidden
    rng = np.random.default_rng(3)
    pose, facade_b, room_b = _room_scene(street, rng)
    cfg = AssignmentConfig(max_gate_m=1.5, max_state_gate_m=0.0, mad_k=1e6)
    a = PlaneAssigner(street, None, cfg, NOISE)
    asg = a.assign(room_b, pose, WIDE)
    assert asg.n_points == 0
    inside = PlaneAssigner(street, None, cfg, NOISE, ray_origin_b=np.array([8.0, 9.0, 1.0]))
    assert inside.assign(room_b, pose, WIDE).n_points == 8


def test_min_support_after_hiding(street):
    # 6 points on a plane, 2 of them hidden: 4 < 5 -> the whole plane goes, counted separately
    from georef_fg.estimators.base import Assignment

    pose = Pose(ORIGIN.copy(), np.zeros(3))
    vis = np.c_[np.full(4, 10.0), np.zeros(4), np.linspace(1, 4, 4)]      # on b_w0
    hid = np.array([[18.8, 3.0, 2.0], [18.8, 3.5, 2.0]])                   # behind b_w0
    pw = np.vstack([vis, hid])
    asg = Assignment(points_b=to_body(pose, pw), normals=np.tile([0.0, -1.0, 0.0], (6, 1)),
                     offsets=np.r_[np.zeros(4), np.full(2, -3.0)], sigma_m=np.full(6, 0.02),
                     plane_index=np.zeros(6, dtype=np.int64), plane_ids=("b_w0",), plane_kind=("model",),
                     n_rejected=1)
    out, n_hidden, n_small = drop_hidden_points(asg, pose, street, np.zeros(3), 0.3, 0.3, 5, 3)
    assert (n_hidden, n_small) == (2, 4)
    assert out.n_points == 0 and out.plane_ids == () and out.n_rejected == 7
    out, n_hidden, n_small = drop_hidden_points(asg, pose, street, np.zeros(3), 0.3, 0.3, 4, 3)
    assert (n_hidden, n_small, out.n_points, out.plane_ids) == (2, 0, 4, ("b_w0",))


def test_scalar_rotation_matches_conventions():
    from georef_fg.conventions import euler_to_matrix
    from georef_fg.objectspace.assignment import _rotation

    th = np.array([0.3, -0.7, 2.5])
    np.testing.assert_allclose(_rotation(th), euler_to_matrix(th), atol=1e-15)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernels_equal_reference(street, seed):
    """The numba path of drop_hidden_points gives the numpy reference's result (random points around b and c,
    random plane labels, some planes falling below their minimum)."""
    from georef_fg._numba import NUMBA_AVAILABLE
    from georef_fg.estimators.base import Assignment

    if not NUMBA_AVAILABLE:
        pytest.skip("numba not importable: only the reference path exists")
    rng = np.random.default_rng(seed)
    M, n_planes = 300, 12
    pose = Pose(np.array([10.0, -8.0, 1.5]), rng.normal(0.0, 0.05, 3))
    pw = np.c_[rng.uniform(-2, 32, M), rng.uniform(-1, 13, M), rng.uniform(0, 11, M)]
    n = rng.normal(size=(n_planes, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    lab = np.sort(rng.integers(0, n_planes, M))
    d = np.einsum("ij,ij->i", pw, n[lab]) + rng.normal(0, 0.2, M)
    kinds = tuple("dtm" if k % 3 == 0 else "model" for k in range(n_planes))
    asg = Assignment(points_b=to_body(pose, pw), normals=n[lab], offsets=d, sigma_m=np.full(M, 0.02),
                     plane_index=lab.astype(np.int64), plane_ids=tuple(f"p{k}" for k in range(n_planes)),
                     plane_kind=kinds, n_rejected=5)
    ob = np.array([-0.8, 0.0, 1.2])
    ref = drop_hidden_points(asg, pose, street, ob, 0.3, 0.3, 20, 25, kernels=False)
    got = drop_hidden_points(asg, pose, street, ob, 0.3, 0.3, 20, 25, kernels=True)
    assert ref[1] > 0 and ref[1:] == got[1:]
    a, b = ref[0], got[0]
    assert a.plane_ids == b.plane_ids and a.plane_kind == b.plane_kind and a.n_rejected == b.n_rejected
    for f in ("points_b", "normals", "offsets", "sigma_m", "plane_index"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


@pytest.mark.parametrize("buffer_m, hidden", [(0.0, True), (0.5, True), (0.6, False), (2.0, False)])
def test_hits_near_an_edge_do_not_hide(street, buffer_m, hidden):
    # the ray from ORIGIN to (18.8, 3, 0.2) crosses b_w0 (y = 0) at x = 16.4, z = 1.5 - 1.3 * 8 / 11 = 0.555 m:
    # 0.555 m above its bottom edge, 3.6 m from its east edge
    p = np.array([[18.8, 3.0, 0.2]])
    got = hidden_points(p, ORIGIN, np.array([[1.0, 0.0, 0.0]]), np.array([20.0]), street, 0.3, buffer_m)
    assert bool(got[0]) is hidden
