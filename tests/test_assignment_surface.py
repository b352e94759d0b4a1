"""Per-plane surface test of the assignment (objectspace/assignment.py, step 5): closed forms and a box building.

A profile line across a horizontal slab (balcony top) in front of a wall lies within the gate of the wall for a
canyon-sized sigma_LS (20 cm -> gate 75 cm) and inside its polygon, and the MAD test keeps a uniform spread;
its residuals grow linearly along the line (0 -> 0.7 m at 45 deg). That is the along-track bias the urban canyon
(seed 20201, 10.6-11 s) showed on a transverse jutty wall. The surface test must drop it and keep real walls.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from georef_fg.config import AssignmentConfig, MeasurementNoise
from georef_fg.conventions import Pose
from georef_fg.objectspace.assignment import PlaneAssigner, attitude_sigma, surface_outliers
from georef_fg.objectspace.building import build_model

from test_assignment import POSE0, SMALL_COV, X1, box_facades, to_body

CANYON = MeasurementNoise(sigma_ls_model_m=0.20, sigma_ls_dtm_m=0.30)
# the profiles here lie on walls that face away from POSE0 (south of the box): the line-of-sight test (step 7,
# tests/test_visibility.py) would drop them all, so it is off in these tests of the surface and ambiguity steps
LOS_OFF = {"line_of_sight_test": False}
U = np.array([[0.0, 1.0, 0.0]])    # in-plane basis of a wall with normal +x
V = np.array([[0.0, 0.0, 1.0]])


def _line(angle_deg: float, length: float, n: int = 9, noise: float = 0.0, seed: int = 0):
    """Points along u at angle_deg to the plane x = 0 (residual s = tan(angle) * u), plus N(0, noise) on s."""
    rng = np.random.default_rng(seed)
    c = np.linspace(0.0, length, n)
    s = math.tan(math.radians(angle_deg)) * c + rng.normal(0.0, noise, n)
    pw = np.column_stack([s, c, np.full(n, 5.0)])
    return pw, s


def _flag(pw, s, **kw) -> bool:
    args = dict(max_angle_deg=20.0, trend_max_m=0.3, att_sigma_rad=0.0, k=3.0, min_std_m=0.0625)
    args.update(kw)
    return bool(surface_outliers(pw, s, np.zeros(len(s), dtype=np.int64), np.array([0]), 1, U, V, **args)[0])


@pytest.mark.parametrize("angle,length,expected", [
    (45.0, 0.7, True),     # the slab line: slope 1, trend 0.7 m
    (30.0, 1.0, True),     # slope 0.58 > tan 20 deg, trend 0.58 m > 0.3 m
    (30.0, 0.4, False),    # steep but short: trend 0.23 m lies within +-allowance of the facade
    (10.0, 5.0, False),    # long, trend 0.88 m but only 10 deg (a generalised, tilted facade)
    (0.0, 3.0, False),     # a real wall profile
])
def test_surface_outliers_closed_form(angle, length, expected):
    pw, s = _line(angle, length)
    assert _flag(pw, s) is expected


def test_surface_outliers_noise_step_and_attitude():
    # a wall profile with 5 mm noise over 2 m is never flagged
    pw, s = _line(0.0, 2.0, n=12, noise=0.005, seed=3)
    assert not _flag(pw, s)
    # a 15 cm window-reveal step across 1 m (two clusters): fitted trend sqrt(3) * 0.15 = 0.26 m < 0.3 m
    c = np.r_[np.linspace(0, 0.4, 5), np.linspace(0.6, 1.0, 5)]
    s = np.r_[np.zeros(5), np.full(5, -0.15)]
    assert not _flag(np.column_stack([s, c, np.full(10, 5.0)]), s)
    # 30 deg over 1 m is flagged, unless a rotation of the prediction by 3 sigma_att could explain it:
    # tan 30 - tan 20 = 0.213 -> sigma_att >= 0.071 rad
    pw, s = _line(30.0, 1.0)
    assert _flag(pw, s, att_sigma_rad=0.06) and not _flag(pw, s, att_sigma_rad=0.08)
    # fewer than 3 points, or a DTM label (>= n_facades): never flagged
    assert not _flag(pw[:2], s[:2])
    assert not surface_outliers(pw, s, np.zeros(len(s), dtype=np.int64), np.array([1]), 1, U, V, 20.0, 0.3)[0]


def test_attitude_sigma_closed_form():
    E = np.eye(3)
    C = np.diag([1.0, 1.0, 1.0, 0.01**2, 0.03**2, 0.02**2])
    assert attitude_sigma(C, E) == pytest.approx(0.03)
    assert attitude_sigma(None, E) == 0.0


def _slab_and_wall_points():
    """East wall x = 20 (normal +x): a slab line in front of it at z = 5 (x 20 -> 20.7, y 3 -> 3.7, 45 deg),
    and a real profile on the north wall y = 10 (normal +y), x 4 -> 12 at z 2 -> 6."""
    t = np.linspace(0.0, 0.7, 8)
    slab = np.column_stack([20.0 + t, 3.0 + t, np.full(t.size, 5.0)])
    q = np.linspace(0.0, 1.0, 20)
    wall = np.column_stack([4.0 + 8.0 * q, np.full(q.size, 10.0), 2.0 + 4.0 * q])
    return slab, wall


def test_assigner_drops_slab_line_keeps_wall():
    model = build_model(box_facades())
    slab, wall = _slab_and_wall_points()
    pb = to_body(POSE0, np.vstack([slab, wall]))
    old = PlaneAssigner(model, None, AssignmentConfig(max_surface_angle_deg=90.0, **LOS_OFF), CANYON)
    a_old = old.assign(pb, POSE0, SMALL_COV)
    assert set(a_old.plane_ids) == {"b_w1", "b_w2"}       # without the test the slab line is assigned
    m = a_old.plane_index == a_old.plane_ids.index("b_w1")
    r = np.einsum("ij,ij->i", POSE0.transform(a_old.points_b[m]), a_old.normals[m]) - a_old.offsets[m]
    assert r.mean() == pytest.approx(0.35, abs=1e-6)      # the bias it would put into the estimate
    new = PlaneAssigner(model, None, AssignmentConfig(**LOS_OFF), CANYON)
    a_new = new.assign(pb, POSE0, SMALL_COV)
    assert a_new.plane_ids == ("b_w2",) and a_new.n_points == len(wall)
    assert new.last_stats.n_surface_rejected == len(slab)


def test_assigner_surface_test_tolerates_attitude_uncertainty():
    """A wall profile seen with a 1 deg attitude error of the prediction (trend 0.017 * 10 m) stays."""
    model = build_model(box_facades())
    _, wall = _slab_and_wall_points()
    truth = POSE0
    pb = to_body(truth, wall)
    pred = Pose(truth.t, truth.theta + np.radians([0.0, 0.0, 1.0]))
    cov = np.diag([0.02**2] * 3 + [np.radians(0.5) ** 2] * 3)
    a = PlaneAssigner(model, None, AssignmentConfig(**LOS_OFF), CANYON)
    asg = a.assign(pb, pred, cov)
    assert asg.plane_ids == ("b_w2",) and asg.n_points == len(wall)


# ---- ambiguity: two facing walls 1.15 m apart (a transverse wall and its neighbour) ----------------------------
GAP = 1.15


def _two_buildings():
    return build_model(box_facades() + box_facades(x0=X1 + GAP, x1=X1 + GAP + 10.0, bid="c"))


def _east_wall_points():
    """A vertical profile on b's east wall x = 20 (y 4 -> 6, z 3 -> 7), exactly on it."""
    q = np.linspace(0.0, 1.0, 12)
    return np.column_stack([np.full(q.size, X1), 4.0 + 2.0 * q, 3.0 + 4.0 * q])


def test_ambiguous_between_facing_walls_depends_on_pose_sigma():
    model = _two_buildings()
    pw = _east_wall_points()
    truth = POSE0
    pb = to_body(truth, pw)
    pred = Pose(truth.t + np.array([0.9, 0.0, 0.0]), truth.theta)   # 0.9 m off towards c: 0.25 m from c_w3
    wide = np.diag([0.44**2] * 3 + [np.radians(0.2) ** 2] * 3)
    # pose sigma 0.44 m: both walls are within k sigma_pose + allowance (>= 1 m cap): neither is trusted
    a = PlaneAssigner(model, None, AssignmentConfig(**LOS_OFF), CANYON)
    asg = a.assign(pb, pred, wide)
    assert asg.n_points == 0 and a.last_stats.n_ambiguous == len(pw)
    # without the test the points go to the wrong wall (0.25 m away), which locks the estimate 1.15 m off
    off = PlaneAssigner(model, None, AssignmentConfig(reject_ambiguous=False, **LOS_OFF), CANYON).assign(pb, pred, wide)
    assert off.plane_ids == ("c_w3",) and off.n_points == len(pw)
    # a confident prediction at the truth: c_w3 is 1.15 m away (beyond 3 * 0.02 + 0.15): b_w1 keeps them
    ok = a.assign(pb, truth, SMALL_COV)
    assert ok.plane_ids == ("b_w1",) and ok.n_points == len(pw) and a.last_stats.n_ambiguous == 0


def test_ambiguity_rival_gate_closed_form():
    """Rival gate = min(k * sigma_pose + allowance, max_gate), sigma_pose the x-sigma (the walls' normals are +-x):
    a prediction 0.60 m off puts the points 0.55 m from c_w3 (nearest, kept) and 0.60 m from the rival b_w1;
    ambiguous iff 3 sigma_x + 0.15 >= 0.60."""
    model = _two_buildings()
    pw = _east_wall_points()
    pb = to_body(POSE0, pw)
    pred = Pose(POSE0.t + np.array([0.60, 0.0, 0.0]), POSE0.theta)
    a = PlaneAssigner(model, None, AssignmentConfig(**LOS_OFF), CANYON)
    for sx, expected in ((0.14, 0), (0.16, len(pw))):             # 3 * 0.14 + 0.15 = 0.57; 3 * 0.16 + 0.15 = 0.63
        cov = np.diag([sx**2, 1e-8, 1e-8, 1e-12, 1e-12, 1e-12])
        a.assign(pb, pred, cov)
        assert a.last_stats.n_ambiguous == expected
