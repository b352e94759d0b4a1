"""Temporal facade test (issue 8, georef_fg/objectspace/robust_gates.py step 3): a facade seen in many epochs
with an occluder 0.3 m in front of it in a few of them -- those sightings and only those are dropped; a clean
facade, a facade with a recess BEHIND it in some sightings and a facade seen too rarely are kept. Synthetic
epochs built here (planes, poses, points in closed form), independent of the assigner."""
from __future__ import annotations

import numpy as np
import pytest

from georef_fg.config import AssignmentConfig
from georef_fg.conventions import Pose
from georef_fg.estimators.base import Assignment
from georef_fg.objectspace.robust_gates import temporal_facade_mask, temporal_facade_test

K = 30
OCCLUDED = (10, 11, 12, 13)          # "north": a panel 0.3 m in front of the wall in these epochs
RECESSED = (20, 21, 22)              # "south": only a recess 0.3 m behind the wall seen in these epochs
RARE = (5, 6, 7)                     # "east": seen in 3 epochs only, one of them 0.4 m in front


def _epochs(seed: int = 3):
    """K epochs of a car driving +x along y = 0 (rotations about z up to 5 deg, so the body frame differs from
    the world frame), with the wall planes y = +10 ("north", normal +y: the sensor on its back side), y = -8
    ("south", normal +y: the sensor on its normal's side), x = 60 ("east", normal -x) and a DTM plane z = 0.
    Every sighting's points carry the point noise (1 cm) and a common pose-like offset (1.5 cm) per epoch."""
    rng = np.random.default_rng(seed)
    planes = {"north": (np.array([0.0, 1.0, 0.0]), 10.0), "south": (np.array([0.0, 1.0, 0.0]), -8.0),
              "east": (np.array([-1.0, 0.0, 0.0]), -60.0), "dtm:0": (np.array([0.0, 0.0, 1.0]), 0.0)}
    asgs, poses = [], []
    for k in range(K):
        pose = Pose(np.array([0.5 * k, 0.0, 1.5]), np.array([0.0, 0.0, np.radians(5.0 * np.sin(k))]))
        pts, nrm, off, idx, ids, kinds = [], [], [], [], [], []
        for pid, (n, d) in planes.items():
            if pid == "east" and k not in RARE:
                continue
            m = 20
            # towards the sensor: h = -(s) for north (sensor at y < 10 on the back side), +s for south
            shift = rng.normal(0.0, 0.015) + rng.normal(0.0, 0.01, m)
            if pid == "north" and k in OCCLUDED:
                shift = shift - 0.3                       # in front: towards the sensor at y = 0
            if pid == "south" and k in RECESSED:
                shift = shift - 0.3                       # behind: away from the sensor at y = 0
            if pid == "east" and k == RARE[0]:
                shift = shift + 0.4
            u, v = rng.uniform(-4, 4, m), rng.uniform(0.5, 6, m)
            if pid in ("north", "south"):
                pw = np.column_stack([pose.t[0] + u, np.full(m, d) + shift, v])
            elif pid == "east":
                pw = np.column_stack([np.full(m, 60.0) - shift, u, v])
            else:
                pw = np.column_stack([pose.t[0] + u, u, np.zeros(m) + rng.normal(0, 0.01, m)])
            pts.append((pw - pose.t) @ pose.R)            # body frame: p_w = R p_b + t
            nrm.append(np.tile(n, (m, 1)))
            off.append(np.full(m, d))
            idx.append(np.full(m, len(ids)))
            ids.append(pid)
            kinds.append("dtm" if pid.startswith("dtm") else "model")
        P = np.vstack(pts)
        asgs.append(Assignment(P, np.vstack(nrm), np.concatenate(off), np.full(len(P), 0.2),
                               np.concatenate(idx), tuple(ids), tuple(kinds)))
        poses.append(pose)
    return asgs, poses


def test_occluded_sightings_are_dropped_and_only_they():
    asgs, poses = _epochs()
    keeps, st = temporal_facade_mask(asgs, poses, 3.0, 0.15, 5)
    dropped = {(k, a.plane_ids[j]) for k, (a, kp) in enumerate(zip(asgs, keeps)) for j in np.flatnonzero(~kp)}
    assert dropped == {(k, "north") for k in OCCLUDED}
    assert st.n_dropped == len(OCCLUDED) and st.n_dropped_points == 20 * len(OCCLUDED)
    assert st.n_sightings == 2 * K + len(RARE)            # north, south each epoch, east 3 times; DTM not
    for k, pid, excess in st.dropped:
        assert pid == "north" and k in OCCLUDED
        # 0.3 m in front of the facade's median (the noise of a 20-point mean and the per-epoch offset: ~2 cm)
        assert excess == pytest.approx(0.3, abs=0.08)


def test_clean_facades_are_kept():
    """Without the panel nothing is dropped: per-sighting offsets of 1.5 cm (pose) and the 0.2 cm noise of the
    means are far below the floor of 0.15 m and 3 robust sigma."""
    asgs, poses = _epochs()
    clean = []
    for k, a in enumerate(asgs):
        if k in OCCLUDED:                                 # move the panel points back onto the wall
            pb = a.points_b.copy()
            j = a.plane_ids.index("north")
            rows = a.plane_index == j
            pw = pb[rows] @ poses[k].R.T + poses[k].t
            pw[:, 1] += 0.3
            pb[rows] = (pw - poses[k].t) @ poses[k].R
            a = Assignment(pb, a.normals, a.offsets, a.sigma_m, a.plane_index, a.plane_ids, a.plane_kind)
        clean.append(a)
    keeps, st = temporal_facade_mask(clean, poses, 3.0, 0.15, 5)
    assert all(kp.all() for kp in keeps) and st.n_dropped == 0


def test_one_sided_floor_and_min_sightings():
    asgs, poses = _epochs()
    # the floor: a 0.3 m step is not above a 0.35 m floor
    assert temporal_facade_mask(asgs, poses, 3.0, 0.35, 5)[1].n_dropped == 0
    # min_sightings: "east" (3 sightings, one 0.4 m in front) is tested once 3 sightings suffice
    keeps, st = temporal_facade_mask(asgs, poses, 3.0, 0.15, 3)
    assert {(k, p) for k, p, _ in st.dropped} == {(k, "north") for k in OCCLUDED} | {(RARE[0], "east")}
    # the wrapper drops the points and counts them as rejected
    cfg = AssignmentConfig(temporal_test=True)
    out, st = temporal_facade_test(asgs, poses, cfg)
    for k, (a, b) in enumerate(zip(asgs, out)):
        if k in OCCLUDED:
            assert "north" not in b.plane_ids and b.n_points == a.n_points - 20 and b.n_rejected == 20
        else:
            assert b is a
    assert temporal_facade_mask([Assignment.empty()] * 3, poses[:3], 3.0, 0.15, 2)[1].n_sightings == 0


@pytest.mark.parametrize("group_deg", [0.0, 30.0])
def test_smoother_drops_the_occluded_sightings(monkeypatch, group_deg):
    """Wiring in the batch smoother (re-assignment rounds): simulated canyon epochs (40, tests/
    test_assignment_kernels) in which the points of the street wall W1_street are moved 0.3 m towards the
    sensor in epochs 15-19 (a panel in front of it). With assignment.temporal_test the smoother's re-assignment
    drops exactly those sightings, in every round; without it they stay; with nothing to drop (the clean
    epochs) the result is the same as without the test, bit for bit."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from test_assignment_kernels import _canyon_epochs

    import dataclasses

    from georef_fg.config import EstimationConfig
    from georef_fg.estimators.base import EstimationContext
    from georef_fg.estimators.smoother import BatchSmoother
    from georef_fg.objectspace import robust_gates as rg
    from georef_fg.objectspace.assignment import PlaneAssigner

    model, dtm, eps, init, dt = _canyon_epochs(40, 4)
    probe = PlaneAssigner(model, dtm, EstimationConfig().assignment, EstimationConfig().measurement)
    panel = []
    for k in range(15, 20):                       # move W1_street's points (assigned at the true pose) 0.3 m
        t = init.pose.t + k * dt * init.velocity_mps
        truth = Pose(t, init.pose.theta)
        asg = probe.assign(eps[k].points_b, truth, np.diag([1e-4] * 3 + [1e-8] * 3))
        rows = asg.plane_index == asg.plane_ids.index("W1_street")
        n = asg.normals[rows][0]
        pb = eps[k].points_b.copy()
        hit = np.flatnonzero((pb[:, None, :] == asg.points_b[rows][None]).all(axis=2).any(axis=1))
        pb[hit] += truth.R.T @ (0.3 * n)          # towards the street (the sensor is on the normal's side)
        eps[k] = dataclasses.replace(eps[k], points_b=pb)
        panel.append(hit.size)
    assert min(panel) >= 5

    seen = []
    real = rg.leave_facade_out_test

    def spy(*args):
        out, st = real(*args)
        seen.append(st)
        return out, st

    monkeypatch.setattr(rg, "leave_facade_out_test", spy)
    res = {}
    for tt in (False, True):
        cfg = EstimationConfig(assignment=AssignmentConfig(temporal_test=tt, temporal_group_deg=group_deg))
        asg = PlaneAssigner(model, dtm, cfg.assignment, cfg.measurement)
        res[tt] = BatchSmoother().run(eps, EstimationContext(cfg, asg, init, dt, model))
    assert "temporal_dropped_sightings" not in res[False].diagnostics
    assert len(seen) >= 1 and len(seen) == len(res[True].diagnostics["temporal_dropped_sightings"])
    for st in seen:
        assert {(k, pid) for k, pid, _ in st.dropped} == {(k, "W1_street") for k in range(15, 20)}
        assert all(0.2 < e < 0.4 for _, _, e in st.dropped)
        # grouped: each street wall is left out with the street walls of both sides seen meanwhile
        assert st.n_tested_facades >= 2
        assert (st.n_left_out > st.n_tested_facades) if group_deg else (st.n_left_out == st.n_tested_facades)
    assert res[True].n_points[15:20].sum() < res[False].n_points[15:20].sum()
    # the clean epochs: nothing to drop, the same result as without the test
    _, _, clean, _, _ = _canyon_epochs(40, 4)
    seen.clear()
    out = {}
    for tt in (False, True):
        cfg = EstimationConfig(assignment=AssignmentConfig(temporal_test=tt, temporal_group_deg=group_deg))
        asg = PlaneAssigner(model, dtm, cfg.assignment, cfg.measurement)
        out[tt] = BatchSmoother().run(clean, EstimationContext(cfg, asg, init, dt, model))
    assert seen and all(st.n_dropped == 0 and st.n_sightings > 200 for st in seen)
    np.testing.assert_array_equal(out[True].positions, out[False].positions)
    np.testing.assert_array_equal(out[True].covariances, out[False].covariances)


def test_sighting_flags_wall_from_the_back_and_pose_variance():
    """The wall is located from the back: an occluder 0.3 m in front in 60 % of a facade's 50 sightings (more
    than half: the median is in it) is still flagged, the wall sightings are not; a sighting whose pose
    variance allows the offset (sigma 0.12 m: 3 sigma = 0.36 m > 0.3 m) is kept."""
    from georef_fg.objectspace.robust_gates import sighting_flags

    rng = np.random.default_rng(5)
    n = 50
    occ = np.zeros(n, dtype=bool)
    occ[rng.permutation(n)[:30]] = True
    h = rng.normal(0.0, 0.01, n) + np.where(occ, 0.3, 0.0) - 0.06    # the model generalisation: -6 cm
    fac = np.zeros(n, dtype=np.int64)
    var = np.zeros(n)
    bad, excess = sighting_flags(fac, h, var, 1, 3.0, 0.15, 0.15, 0.25, 5)
    assert bad.tolist() == occ.tolist()
    assert np.all(np.abs(excess[occ] - 0.3) < 0.05)
    var[np.flatnonzero(occ)[0]] = 0.12 ** 2
    bad2, _ = sighting_flags(fac, h, var, 1, 3.0, 0.15, 0.15, 0.25, 5)
    assert bad2.sum() == occ.sum() - 1 and not bad2[np.flatnonzero(occ)[0]]
    # fewer sightings than min_sightings: nothing is tested
    assert not sighting_flags(fac, h, var, 1, 3.0, 0.15, 0.15, 0.25, n + 1)[0].any()


def _chain_tree(n: int, sigma_abs: float, sigma_step: float):
    """A GaussianBayesTree over X(0..n-1) (6-vectors): prior sigma_abs on X(0), X(k+1) - X(k) with sigma_step
    per component -- the absolute marginal of every epoch is >= sigma_abs^2, the difference of two epochs
    k apart has variance k * sigma_step^2 (a random walk), whatever sigma_abs is."""
    import gtsam

    from georef_fg.estimators.graph.keys import X

    g = gtsam.GaussianFactorGraph()
    I6 = np.eye(6)
    g.add(X(0), I6 / sigma_abs, np.zeros(6), gtsam.noiseModel.Unit.Create(6))
    for k in range(n - 1):
        g.add(X(k), -I6 / sigma_step, X(k + 1), I6 / sigma_step, np.zeros(6), gtsam.noiseModel.Unit.Create(6))
    return g.eliminateMultifrontal()


def test_relative_variance_of_sightings_near_their_wall():
    """12 sightings of one facade, the first 4 a panel 0.3 m in front of the wall: with the absolute variance
    (sigma 0.2 m) they pass (3 sqrt(0.2^2) = 0.6 m > 0.3 m), compared with the nearest wall sighting (the
    random walk between them, a few mm) they are flagged; the variance is the closed form (k_i - k_r) *
    sigma_step^2 along the Jacobian, which picks the first translation component here."""
    from georef_fg.estimators.graph.keys import X
    from georef_fg.objectspace.robust_gates import _relative_variances, sighting_flags

    cfg = AssignmentConfig(temporal_test=True)
    n = 12
    bt = _chain_tree(n, sigma_abs=0.2, sigma_step=0.001)
    ks = np.arange(n)
    h = np.r_[np.full(4, 0.3), np.zeros(8)]
    J = np.zeros((n, 6))
    J[:, 3] = 1.0                                      # d h / d (translation x)
    var = np.array([float(J[i] @ np.asarray(bt.marginalCovariance(X(int(k)))) @ J[i]) for i, k in enumerate(ks)])
    assert np.all(var >= 0.2 ** 2 * (1 - 1e-9))
    zero = np.zeros(n, dtype=np.int64)
    bad_abs, _ = sighting_flags(zero, h, var, 1, cfg.temporal_k, cfg.generalisation_allowance_m,
                                cfg.generalisation_allowance_m, cfg.occluder_quantile, cfg.temporal_min_sightings)
    assert not bad_abs.any()
    rel = _relative_variances(bt, h, var, ks, J, 100, cfg)
    assert sorted(rel) == [100, 101, 102, 103]          # only the panel sightings, numbered from `first`
    for i in range(4):                                  # nearest wall sighting: epoch 4
        assert rel[100 + i] == pytest.approx((4 - i) * 0.001 ** 2, rel=1e-6)
    var2 = var.copy()
    for i, v in rel.items():
        var2[i - 100] = v
    bad_rel, _ = sighting_flags(zero, h, var2, 1, cfg.temporal_k, cfg.generalisation_allowance_m,
                                cfg.generalisation_allowance_m, cfg.occluder_quantile, cfg.temporal_min_sightings)
    assert bad_rel.tolist() == [True] * 4 + [False] * 8
    # a facade without sightings in front keeps every variance
    assert _relative_variances(bt, np.zeros(n), var, ks, J, 0, cfg) == {}
