"""Robust gates (issue 8, georef_fg/objectspace/robust_gates.py): occluder test and facade consensus, on
synthetic planes with closed-form expectations (which points are occluders, which facade is the moved one)."""
from __future__ import annotations

import numpy as np
import pytest

from georef_fg.config import AssignmentConfig, EstimationConfig, MeasurementNoise
from georef_fg.conventions import Pose
from georef_fg.estimators.base import Assignment
from georef_fg.objectspace.assignment import PlaneAssigner, robust_inliers
from georef_fg.objectspace.building import build_model, facade_from_rings
from georef_fg.objectspace.robust_gates import (ConsensusAssigner, facade_consensus, occluder_mask,
                                                select_planes)

ALLOW, MADK = 0.15, 3.0


def _one_plane(h: np.ndarray, sensor_side: float = 1.0):
    """Points on the plane x = 0 (normal +x) at signed distances s; the sensor at x = 10 * sensor_side, so the
    distance towards the sensor is h = s * sensor_side."""
    n = len(h)
    s = h * sensor_side
    rng = np.random.default_rng(0)
    pw = np.column_stack([s, rng.uniform(-5, 5, n), rng.uniform(0, 8, n)])
    t = np.array([10.0 * sensor_side, 0.0, 1.5])
    return np.zeros(n, np.int64), s, np.zeros(n), pw - t, np.array([[1.0, 0.0, 0.0]])


@pytest.mark.parametrize("sensor_side", [1.0, -1.0])
def test_occluder_mask_majority_in_front(sensor_side):
    """40 wall points (h ~ N(0, 1 cm)) and 60 occluder points 0.3 .. 0.9 m in front: exactly the 60 are
    flagged, whichever side of the plane the sensor is on; the median/MAD test keeps the occluders (their
    spread inflates the MAD)."""
    rng = np.random.default_rng(1)
    h = np.concatenate([rng.normal(0, 0.01, 40), 0.6 + rng.uniform(-0.3, 0.3, 60)])
    lab, s, srot, q, n = _one_plane(h, sensor_side)
    occ = occluder_mask(lab, s, srot, q, n, 1, 0.25, ALLOW, MADK)
    assert occ.tolist() == [False] * 40 + [True] * 60
    kept_by_mad = robust_inliers(s, lab, 1, MADK)
    assert kept_by_mad[40:].sum() >= 50


def test_occluder_mask_keeps_behind_and_generalisation():
    """Points behind the wall (a recess 0.5 m deep) and a +-10 cm generalisation spread are not occluders; a
    plane below min_points, DTM labels (>= n_facades) and unassigned points (-1) are never flagged."""
    rng = np.random.default_rng(2)
    h = np.concatenate([rng.uniform(-0.1, 0.1, 50), np.full(10, -0.5)])
    lab, s, srot, q, n = _one_plane(h)
    assert not occluder_mask(lab, s, srot, q, n, 1, 0.25, ALLOW, MADK).any()
    h = np.array([0.0, 0.0, 0.0, 0.8])
    lab, s, srot, q, n = _one_plane(h)
    assert not occluder_mask(lab, s, srot, q, n, 1, 0.25, ALLOW, MADK, min_points=5).any()
    assert occluder_mask(lab, s, srot, q, n, 1, 0.25, ALLOW, MADK, min_points=4).tolist() == [0, 0, 0, 1]
    for other in (1, -1):
        assert not occluder_mask(np.full(4, other), s, srot, q, n, 1, 0.25, ALLOW, MADK, min_points=1).any()


def test_occluder_small_wall_behind_a_sign_and_a_stray_point():
    """A small transverse wall: 2 wall points and 6 points of a sign 0.2 m in front -- the back anchor is the
    2nd point (k = max(2, ceil(0.25 * 8))), the wall, so the 6 are occluders; the median/MAD test alone keeps
    the sign and drops the wall. One stray point 0.5 m behind 10 wall points (quantile 0.1: the anchor is the
    2nd point, a wall point) does not turn the wall into occluders."""
    q25 = AssignmentConfig().occluder_quantile
    h = np.array([0.01, 0.02, 0.2, 0.2, 0.2, 0.21, 0.21, 0.21])
    lab, s, srot, q, n = _one_plane(h)
    assert occluder_mask(lab, s, srot, q, n, 1, q25, ALLOW, MADK).tolist() == [0, 0] + [1] * 6
    assert robust_inliers(s, lab, 1, MADK).tolist() == [0, 0] + [1] * 6
    h = np.concatenate([[-0.5], np.random.default_rng(3).normal(0, 0.01, 10)])
    lab, s, srot, q, n = _one_plane(h)
    assert not occluder_mask(lab, s, srot, q, n, 1, 0.1, ALLOW, MADK).any()


def test_occluder_threshold_closed_form():
    """Wall points exactly at 0 (MAD 0, floor 1 cm): the threshold is max(3 * 1 cm, allowance) = 15 cm; with
    sigma_rot = 10 cm it is 3 * 10 cm = 30 cm."""
    h = np.concatenate([np.zeros(20), [0.14, 0.16, 0.29, 0.31]])
    lab, s, srot, q, n = _one_plane(h)
    assert occluder_mask(lab, s, srot, q, n, 1, 0.25, ALLOW, MADK)[20:].tolist() == [0, 1, 1, 1]
    assert occluder_mask(lab, s, np.full(24, 0.1), q, n, 1, 0.25, ALLOW, MADK)[20:].tolist() == [0, 0, 0, 1]


# ---------------------------------------------------------------------------------------------------------
# the occluder test inside PlaneAssigner
# ---------------------------------------------------------------------------------------------------------
def _box(x0, y0, x1, y1, h, bid):
    c = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    out = []
    for i in range(4):
        (ax, ay), (bx, by) = c[i], c[(i + 1) % 4]
        out.append(facade_from_rings(f"{bid}_w{i}", "wall", bid, [(ax, ay, 0), (bx, by, 0), (bx, by, h), (ax, ay, h)]))
    out.append(facade_from_rings(f"{bid}_r", "roof", bid, [(x, y, h) for x, y in c]))
    return out


@pytest.mark.parametrize("kernels", [False, True])
def test_plane_assigner_occluder_test_keeps_wall_not_occluders(kernels):
    """South wall y = 0 of a 20 x 10 m box seen from y = -8: 40 wall points, 60 points of an object 0.4 m in
    front. Default: the median/MAD test keeps the object and drops the wall; occluder_test: the reverse (numpy
    reference and numba kernel paths)."""
    model = build_model(_box(0, 0, 20, 10, 10, "b"))
    rng = np.random.default_rng(3)
    wall = np.column_stack([rng.uniform(2, 18, 40), rng.normal(0, 0.005, 40), rng.uniform(1, 9, 40)])
    obj = np.column_stack([rng.uniform(2, 18, 60), -0.4 + rng.normal(0, 0.005, 60), rng.uniform(1, 9, 60)])
    pose = Pose(np.array([10.0, -8.0, 1.5]), np.zeros(3))
    pb = np.vstack([wall, obj]) - pose.t
    cov = np.diag([0.05 ** 2] * 3 + [np.radians(0.01) ** 2] * 3)
    noise = MeasurementNoise()
    for test, expect_y in ((False, -0.4), (True, 0.0)):
        cfg = AssignmentConfig(use_dtm=False, occluder_test=test)
        asg, st = PlaneAssigner(model, None, cfg, noise, kernels=kernels).assign_with_stats(pb, pose, cov)
        y = (asg.points_b + pose.t)[:, 1]
        assert asg.plane_ids == ("b_w0",)
        assert np.allclose(y, expect_y, atol=0.03)
        assert len(y) == (40 if test else 60)
        assert st.n_occluded == (60 if test else 0)


# ---------------------------------------------------------------------------------------------------------
# facade consensus
# ---------------------------------------------------------------------------------------------------------
def _street_assignment(moved_m: float, n_big: int = 300, n_small: int = 30, rng_seed: int = 4):
    """A street along y: west wall x = -5 (normal +x, n_big points, its model plane moved by moved_m towards
    the street), three east walls x = +5 (normal -x, n_small points each), two transverse walls y = 20 / -20
    (normals -y / +y, 15 points each) and the ground z = 0 (DTM kind, 100 points); the true pose is the
    identity at the origin, the prediction is the truth."""
    rng = np.random.default_rng(rng_seed)
    pts, nrm, off, idx, ids, kinds = [], [], [], [], [], []

    def add(p, n, d, pid, kind="model"):
        j = len(ids)
        ids.append(pid)
        kinds.append(kind)
        pts.append(p)
        nrm.append(np.broadcast_to(n, p.shape))
        off.append(np.full(len(p), d))
        idx.append(np.full(len(p), j))

    add(np.column_stack([np.full(n_big, -5.0), rng.uniform(-15, 15, n_big), rng.uniform(0, 9, n_big)]),
        [1.0, 0, 0], -5.0 + moved_m, "west")
    for k, y0 in enumerate((-12.0, 0.0, 12.0)):
        add(np.column_stack([np.full(n_small, 5.0), rng.uniform(y0 - 3, y0 + 3, n_small),
                             rng.uniform(0, 9, n_small)]), [-1.0, 0, 0], -5.0, f"east{k}")
    add(np.column_stack([rng.uniform(-4, 4, 15), np.full(15, 20.0), rng.uniform(0, 9, 15)]), [0, -1.0, 0], -20.0,
        "north")
    add(np.column_stack([rng.uniform(-4, 4, 15), np.full(15, -20.0), rng.uniform(0, 9, 15)]), [0, 1.0, 0], -20.0,
        "south")
    add(np.column_stack([rng.uniform(-4, 4, 100), rng.uniform(-15, 15, 100), np.zeros(100)]), [0, 0, 1.0], 0.0,
        "dtm:1", "dtm")
    P = np.vstack(pts)
    P = P + rng.normal(0, 0.005, P.shape)
    asg = Assignment(P, np.vstack(nrm), np.concatenate(off), np.full(len(P), 0.2), np.concatenate(idx),
                     tuple(ids), tuple(kinds))
    return asg, Pose(np.zeros(3), np.zeros(3))


COV0 = np.diag([0.5 ** 2] * 3 + [np.radians(0.2) ** 2] * 3)


def test_consensus_drops_the_moved_big_facade():
    """The west wall (300 points) moved 0.5 m in the model against three east walls (30 points each): with
    every facade counting as at most 10 points the east walls win, the west wall is dropped and the correction
    is ~0 (a plain least-squares fit would move 0.5 * 300 / 390 = 0.38 m towards the west wall)."""
    asg, pose = _street_assignment(0.5)
    keep, st = facade_consensus(asg, pose, COV0, ALLOW, 3.0, 10)
    assert st.dropped_facades == ("west",)
    assert keep.tolist() == [False, True, True, True, True, True, True]
    assert abs(st.dx[0]) < 0.02
    assert st.offsets_m["west"] == pytest.approx(-0.5, abs=0.03)
    assert st.n_dropped_points == 300
    # without the vote cap the big facade outvotes the others: the east walls are the ones dropped
    keep_ls, st_ls = facade_consensus(asg, pose, COV0, ALLOW, 3.0, 10 ** 6)
    assert set(st_ls.dropped_facades) == {"east0", "east1", "east2"}


def test_consensus_keeps_consistent_facades_and_needs_a_covariance():
    asg, pose = _street_assignment(0.0)
    keep, st = facade_consensus(asg, pose, COV0, ALLOW, 3.0, 10)
    assert keep.all() and st.dropped_facades == ()
    assert np.max(np.abs(st.dx[:3])) < 0.01
    keep, st = facade_consensus(asg, pose, None, ALLOW, 3.0, 10)
    assert keep.all()
    # a precise prediction alone (sigma 1 cm) rejects the 0.5 m moved wall, too
    asg, pose = _street_assignment(0.5)
    small = np.diag([0.01 ** 2] * 3 + [np.radians(0.01) ** 2] * 3)
    assert facade_consensus(asg, pose, small, ALLOW, 3.0, 10)[1].dropped_facades == ("west",)


def test_consensus_prediction_alone_drops_a_facade_only_in_front():
    """One transverse wall ("north", y = 20, facing the sensor) is the only facade along y; the prediction is
    precise (1 cm) but 0.4 m off along y. Wall points IN FRONT of the predicted wall (prediction 0.4 m south)
    may be an occluder: the prediction wins, the wall is dropped. Points BEHIND it (prediction 0.4 m north)
    cannot be an occluder: with the prediction uncertain by the generalisation allowance (0.15 m) and no other
    facade along y the wall is kept and the correction follows it (dx_y = -0.4 m: the one-facade least squares
    with the inflated prior gives at most 0.4 (1 - w), w the prior's share, here < 2 %)."""
    asg, _ = _street_assignment(0.0)
    asg = select_planes(asg, np.array([pid != "south" for pid in asg.plane_ids]))
    small = np.diag([0.01 ** 2] * 3 + [np.radians(0.01) ** 2] * 3)
    keep, st = facade_consensus(asg, Pose(np.array([0.0, -0.4, 0.0]), np.zeros(3)), small, ALLOW, 3.0, 10)
    assert st.dropped_facades == ("north",)
    assert st.offsets_m["north"] == pytest.approx(0.4, abs=0.02)      # in front: towards the sensor
    keep, st = facade_consensus(asg, Pose(np.array([0.0, 0.4, 0.0]), np.zeros(3)), small, ALLOW, 3.0, 10)
    assert keep.all() and st.dropped_facades == ()
    # the final correction (with the precise prior) is the information-weighted compromise; the kept wall
    # pulls it towards -0.4 m: 15 points of sigma 0.2 m capped to 10 (information 250 m^-2) vs 1e4 m^-2
    w = 250.0 / (250.0 + 1e4)
    assert st.dx[1] == pytest.approx(-0.4 * w, abs=0.003)
    # the moved big facade with the wall points BEHIND its model plane is still outvoted by the east walls
    asg2, pose2 = _street_assignment(0.5)
    assert facade_consensus(asg2, pose2, small, ALLOW, 3.0, 10)[1].dropped_facades == ("west",)


def test_select_planes_and_wrapper():
    asg, pose = _street_assignment(0.5)
    keep = np.array([False, True, False, True, True, True, True])
    out = select_planes(asg, keep)
    assert out.plane_ids == ("east0", "east2", "north", "south", "dtm:1")
    assert out.n_points == asg.n_points - 300 - 30 and out.n_rejected == 330
    for j, pid in enumerate(out.plane_ids):
        src = asg.plane_ids.index(pid)
        assert np.array_equal(out.points_b[out.plane_index == j], asg.points_b[asg.plane_index == src])

    class Fixed:
        n_calls = 0

        def assign(self, p, pose, cov):
            self.n_calls += 1
            return asg

    cfg = AssignmentConfig(facade_consensus=True)
    wrapped = ConsensusAssigner(Fixed(), cfg)
    got = wrapped.assign(asg.points_b, pose, COV0)
    assert "west" not in got.plane_ids and wrapped.last_consensus.dropped_facades == ("west",)
    assert wrapped.n_calls == 1                     # other attributes: the inner assigner's


def test_get_assigner_wraps_only_when_enabled():
    from georef_fg.pipeline import get_assigner

    class DS:
        model = build_model(_box(0, 0, 20, 10, 10, "b"))
        dtm = None

    plain = get_assigner(DS, EstimationConfig())
    assert isinstance(plain, PlaneAssigner)
    cfg = EstimationConfig(assignment=AssignmentConfig(facade_consensus=True))
    w = get_assigner(DS, cfg)
    assert isinstance(w, ConsensusAssigner) and isinstance(w.inner, PlaneAssigner)
