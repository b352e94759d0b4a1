"""Evaluation metrics against closed forms, numerical derivatives and seeded Monte Carlo bounds."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from georef_fg.evaluation.metrics import (along_cross_track, chi2_interval, cumulative_rmse, evaluate_estimate,
                                          nees, nees_summary, orientation_errors, rmse_per_axis)
from georef_fg.evaluation.reference import (Reference, Truth, interpolate_positions, interpolate_truth,
                                            reflector_covariances, reflector_jacobians, reflector_positions,
                                            travel_directions)


def test_rmse_of_constant_offsets_is_the_offset():
    e = np.tile([0.03, -0.04, 0.12], (57, 1))
    r = rmse_per_axis(e)
    assert r["east"] == pytest.approx(0.03, abs=1e-15)
    assert r["north"] == pytest.approx(0.04, abs=1e-15)
    assert r["up"] == pytest.approx(0.12, abs=1e-15)
    assert r["horizontal"] == pytest.approx(0.05, abs=1e-15)
    assert r["3d"] == pytest.approx(0.13, abs=1e-15)


def test_rmse_known_values():
    e = np.array([[1.0, 0.0, 2.0], [-1.0, 2.0, 0.0], [3.0, 0.0, 0.0], [-3.0, 0.0, 0.0]])
    r = rmse_per_axis(e)
    assert r["east"] == pytest.approx(np.sqrt(20 / 4))
    assert r["north"] == pytest.approx(1.0)
    assert r["up"] == pytest.approx(1.0)
    assert r["3d"] == pytest.approx(np.sqrt((20 + 4 + 4) / 4))


def test_cumulative_rmse_by_hand():
    e = np.array([[1.0, 0.0, 0.0], [3.0, 4.0, 0.0], [0.0, 0.0, 6.0]])
    c = cumulative_rmse(e)
    assert c.shape == (3, 5)
    np.testing.assert_allclose(c[:, 0], [1.0, np.sqrt(5.0), np.sqrt(10 / 3)], rtol=1e-14)
    np.testing.assert_allclose(c[:, 1], [0.0, np.sqrt(8.0), np.sqrt(16 / 3)], rtol=1e-14)
    np.testing.assert_allclose(c[:, 2], [0.0, 0.0, np.sqrt(12.0)], rtol=1e-14)
    np.testing.assert_allclose(c[:, 4], [1.0, np.sqrt(13.0), np.sqrt(62 / 3)], rtol=1e-14)
    # the last value equals the RMSE over all epochs
    assert c[-1, 3] == pytest.approx(rmse_per_axis(e)["horizontal"])


def test_along_cross_track_split():
    d = np.array([[0.0, 1.0], [1.0, 0.0], [np.sqrt(0.5), np.sqrt(0.5)]])  # north, east, north-east
    e = np.array([[1.0, 2.0, 9.0], [1.0, 2.0, 9.0], [1.0, 1.0, 0.0]])
    ac = along_cross_track(e, d)
    np.testing.assert_allclose(ac[0], [2.0, -1.0])   # driving north: east error is to the right
    np.testing.assert_allclose(ac[1], [1.0, 2.0])    # driving east: north error is to the left
    np.testing.assert_allclose(ac[2], [np.sqrt(2.0), 0.0], atol=1e-15)
    # the split keeps the horizontal error norm
    np.testing.assert_allclose(np.linalg.norm(ac, axis=1), np.linalg.norm(e[:, :2], axis=1))


def test_travel_directions_of_a_straight_track():
    t = np.linspace(0, 10, 101)
    xyz = np.column_stack([3.0 * t, 4.0 * t, np.zeros_like(t)])
    d = travel_directions(t, xyz, np.array([0.0, 5.0, 10.0]))
    np.testing.assert_allclose(d, np.tile([0.6, 0.8], (3, 1)), atol=1e-12)
    still = travel_directions(t, np.zeros((101, 3)), np.array([5.0]))
    assert np.allclose(np.linalg.norm(still, axis=1), 1.0)


def test_reflector_jacobian_matches_central_differences(rng):
    lever = np.array([-0.8, 0.35, 1.6])
    for _ in range(5):
        th = rng.uniform(-1.2, 1.2, 3)
        J = reflector_jacobians(th[None], lever)[0]
        num = np.zeros((3, 6))
        h = 1e-6
        for i in range(6):
            x = np.zeros(6)
            x[i] = h
            p = reflector_positions((x[:3])[None], (th + x[3:])[None], lever)[0]
            m = reflector_positions((-x[:3])[None], (th - x[3:])[None], lever)[0]
            num[:, i] = (p - m) / (2 * h)
        np.testing.assert_allclose(J, num, atol=1e-9)


def test_reflector_covariance_of_pure_position_covariance_is_unchanged():
    C = np.zeros((2, 6, 6))
    C[:, :3, :3] = np.diag([1e-4, 4e-4, 9e-4])
    Cr = reflector_covariances(np.array([[0.1, -0.2, 1.0], [0.0, 0.0, 0.0]]), C, np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(Cr, C[:, :3, :3], atol=1e-18)


def test_interpolation_excludes_outside_span_and_gaps():
    rt = np.array([0.0, 0.1, 0.2, 0.3, 5.0, 5.1])
    rx = np.column_stack([rt, 2 * rt, -rt])
    xyz, valid = interpolate_positions(rt, rx, np.array([-0.05, 0.0, 0.15, 2.0, 5.05, 5.1, 5.2]))
    np.testing.assert_array_equal(valid, [False, True, True, False, True, True, False])
    np.testing.assert_allclose(xyz[2], [0.15, 0.3, -0.15], atol=1e-15)
    assert np.all(np.isfinite(xyz))


def test_orientation_errors_are_wrapped():
    est = np.radians([[179.0, 0.0, -179.0]])
    tru = np.radians([[-179.0, 0.0, 179.0]])
    np.testing.assert_allclose(np.degrees(orientation_errors(est, tru)), [[-2.0, 0.0, 2.0]], atol=1e-10)


def test_interpolate_truth_across_the_angle_wrap():
    t = np.array([0.0, 1.0])
    th = np.radians([[0.0, 0.0, 179.0], [0.0, 0.0, -179.0]])
    _, ang, valid = interpolate_truth(Truth(t, np.zeros((2, 3)), th), np.array([0.5]))
    assert valid[0]
    assert abs(abs(np.degrees(ang[0, 2])) - 180.0) < 1e-9


def test_nees_of_correctly_simulated_gaussian_errors_is_chi_square(rng):
    """Seeded Monte Carlo: K = 4000 errors drawn from their own covariances.

    Bound 1: sum of the NEES ~ chi2(3K): the mean lies inside the 99.9 % interval of chi2(3K)/K.
    Bound 2: the share inside the 95 % interval is binomial(K, 0.95): within 4 sigma (sigma = sqrt(.95*.05/K)).
    """
    K = 4000
    A = rng.normal(size=(K, 3, 3)) * 0.05
    C = A @ np.transpose(A, (0, 2, 1)) + 1e-4 * np.eye(3)
    L = np.linalg.cholesky(C)
    e = (L @ rng.normal(size=(K, 3, 1)))[..., 0]
    v = nees(e, C)
    lo, hi = chi2.ppf([0.0005, 0.9995], 3 * K) / K
    assert lo < v.mean() < hi
    s = nees_summary(v, dof=3)
    assert abs(s["share_inside"] - 0.95) < 4 * np.sqrt(0.95 * 0.05 / K)
    # an over-optimistic covariance (sigmas 1/3) is detected: the share drops far below 95 %
    s_bad = nees_summary(nees(e, C / 9.0), dof=3)
    assert s_bad["share_inside"] < 0.6 and s_bad["share_above"] > 0.4


def test_nees_closed_form_and_singular():
    C = np.array([np.diag([4.0, 1.0, 0.25]), np.zeros((3, 3))])
    e = np.array([[2.0, 1.0, 0.5], [1.0, 0.0, 0.0]])
    v = nees(e, C)
    assert v[0] == pytest.approx(3.0)
    assert np.isnan(v[1])
    lo, hi = chi2_interval(3)
    assert lo == pytest.approx(0.2158, abs=1e-4) and hi == pytest.approx(9.3484, abs=1e-4)


def test_evaluate_estimate_reference_and_truth_closed_form():
    K = 200
    t = np.arange(K) * 0.01
    pos_true = np.column_stack([0.1 * t, 1.8 * t, np.full(K, 2.0)])
    th_true = np.column_stack([np.full(K, 0.01), np.full(K, -0.02), np.full(K, 1.3)])
    lever = np.array([0.5, -0.2, 1.4])
    ref = Reference(t, reflector_positions(pos_true, th_true, lever), lever)
    offset = np.array([0.02, -0.01, 0.05])
    cov = np.tile(np.diag([1e-4, 1e-4, 1e-4, 1e-8, 1e-8, 1e-8]), (K, 1, 1))
    th_est = th_true + np.radians([0.0, 0.0, 0.1])
    m = evaluate_estimate(t, pos_true + offset, th_true, cov, ref, Truth(t, pos_true, th_true))
    assert m["reference_epochs"] == K
    assert m["rmse_m"]["east"] == pytest.approx(0.02, abs=1e-12)
    assert m["rmse_m"]["north"] == pytest.approx(0.01, abs=1e-12)
    assert m["rmse_m"]["up"] == pytest.approx(0.05, abs=1e-12)
    assert m["truth_rmse_m"]["3d"] == pytest.approx(np.linalg.norm(offset), abs=1e-12)
    assert m["orientation_rmse_deg"]["kappa"] == pytest.approx(0.0, abs=1e-12)
    # NEES: constant error e with covariance 1e-4 I (angles give ~1e-8 m^2 contributions)
    assert m["nees"]["mean"] == pytest.approx(offset @ offset / 1e-4, rel=1e-3)
    # a yaw error moves the reflector by R l: the reflector errors follow exactly
    m2 = evaluate_estimate(t, pos_true, th_est, cov, ref, Truth(t, pos_true, th_true))
    d = reflector_positions(pos_true, th_est, lever) - ref.xyz
    assert m2["rmse_m"]["3d"] == pytest.approx(np.sqrt(np.mean(np.sum(d ** 2, axis=1))), rel=1e-12)
    assert m2["orientation_rmse_deg"]["kappa"] == pytest.approx(0.1, rel=1e-9)
    # epochs outside the reference span are excluded
    m3 = evaluate_estimate(t + 1.0, pos_true + offset, th_true, cov, ref)
    assert m3["reference_epochs"] == int(np.sum(t + 1.0 <= t[-1] + 1e-12))


def test_evaluate_estimate_along_cross_on_a_diagonal_track():
    K = 300
    t = np.arange(K) * 0.01
    d = np.array([0.6, 0.8])
    pos = np.column_stack([d[0] * 2 * t, d[1] * 2 * t, np.zeros(K)])
    th = np.zeros((K, 3))
    ref = Reference(t, pos.copy(), np.zeros(3))
    left = np.array([-d[1], d[0], 0.0])  # to the left of the direction of travel
    m = evaluate_estimate(t, pos + 0.03 * left + 0.01 * np.r_[d, 0.0], th, None, ref)
    assert m["along_cross_rmse_m"]["cross"] == pytest.approx(0.03, abs=1e-12)
    assert m["along_cross_rmse_m"]["along"] == pytest.approx(0.01, abs=1e-12)
    assert "nees" not in m  # no covariance given


def test_summary_table_columns_and_fallbacks():
    from georef_fg.evaluation.summary import format_summary_table

    s = {"preprocess_s": 1.5, "estimators": {
        "iekf": {"rmse_m": {"east": 0.0123, "north": 0.02, "up": 0.03, "3d": 0.04}, "runtime_s": 2.0,
                 "realtime_factor": 12.4, "mean_assigned_points": 350.2, "mean_assigned_planes": 41.0,
                 "nees_share_95": 0.9},
        "big": {"truth_rmse_m": {"east": 387.0, "north": 1.0, "up": 2.0, "3d": 400.0}, "runtime_s": 1.0},
        "smoother": {"error": "not available"}}}
    lines = format_summary_table(s).splitlines()
    assert lines[0].split() == ["estimator", "E", "cm", "N", "cm", "U", "cm", "3D", "cm", "runtime", "s",
                                "RT", "x", "points", "planes", "NEES95"]
    assert lines[2].split() == ["iekf", "1.23", "2.00", "3.00", "4.00", "2.00", "12.4", "350", "41.0", "0.90"]
    assert lines[3].split()[:3] == ["big*", "3.9e+04", "100.00"] and len(lines[3]) == len(lines[0])
    assert lines[4] == "smoother       failed: not available"
    assert lines[-1].endswith("1.50 s") and lines[-2].startswith("* no reference")
