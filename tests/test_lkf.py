"""LKF on pose information only: closed-form Kalman recursion, pure predictions, NEES Monte Carlo."""
from __future__ import annotations

import math

import numpy as np
from scipy import stats

from georef_fg.config import EstimationConfig, ProcessNoise
from georef_fg.conventions import Pose
from georef_fg.estimators.base import Epoch, EstimationContext, InitialState, PoseObservation
from georef_fg.estimators.lkf import LKF
from georef_fg.estimators.registry import get_estimator
from georef_fg.estimators.state import (StateLayout, initial_covariance, process_noise, transition_matrix)


class _NoAssigner:
    def assign(self, points_b, pose, pose_cov):  # pragma: no cover - the LKF never assigns
        raise AssertionError("the LKF must not assign points")


def _epochs(truth_t, truth_th, dt, sp, so, rng, every=1):
    K = truth_t.shape[0]
    out = []
    for k in range(K):
        obs = None
        if k % every == 0:
            obs = PoseObservation(truth_t[k] + rng.normal(0, sp, 3), truth_th[k] + rng.normal(0, so, 3), sp, so)
        out.append(Epoch(k, k * dt, np.zeros((0, 3)), np.zeros(0, dtype=int), obs))
    return out


def _kf_reference(x0, P0, F, Q, epochs):
    """Textbook KF (simple covariance update, no wrapping: angles stay small), independent of the code."""
    H = np.zeros((6, 12))
    H[:, :6] = np.eye(6)
    x, P = x0.copy(), P0.copy()
    out = []
    for k, ep in enumerate(epochs):
        if k:
            x, P = F @ x, F @ P @ F.T + Q
        if ep.pose_obs is not None:
            o = ep.pose_obs
            R = np.diag([o.sigma_position_m**2] * 3 + [o.sigma_orientation_rad**2] * 3)
            S = H @ P @ H.T + R
            Kg = P @ H.T @ np.linalg.inv(S)
            x = x + Kg @ (np.concatenate([o.t, o.theta]) - H @ x)
            P = (np.eye(12) - Kg @ H) @ P
        out.append((x.copy(), P.copy()))
    return out


def test_registry_constructs_lkf():
    assert isinstance(get_estimator("lkf"), LKF)


def test_lkf_equals_textbook_kalman_filter(rng):
    dt, K = 0.01, 40
    cfg = EstimationConfig()
    t = np.column_stack([np.linspace(0, 0.4, K), np.zeros(K), np.ones(K)])
    th = np.column_stack([np.zeros(K), np.zeros(K), np.linspace(0.1, 0.2, K)])
    eps = _epochs(t, th, dt, 1.0, math.radians(5.0), rng, every=3)
    init = InitialState(Pose(np.array([0.1, 0, 1]), np.array([0, 0, 0.1])), np.array([1.0, 0, 0]))
    ctx = EstimationContext(cfg, _NoAssigner(), init, dt)
    res = LKF().run(eps, ctx)
    lay = StateLayout()
    x0 = np.zeros(12)
    x0[lay.pos], x0[lay.rot], x0[lay.vel] = [0.1, 0, 1], [0, 0, 0.1], [1, 0, 0]
    ref = _kf_reference(x0, initial_covariance(lay, cfg.initial), transition_matrix(lay, dt),
                        process_noise(lay, cfg.process, dt, dt), eps)
    for k, (x, P) in enumerate(ref):
        np.testing.assert_allclose(res.positions[k], x[:3], atol=1e-10)
        np.testing.assert_allclose(res.euler_rad[k], x[3:6], atol=1e-12)
        np.testing.assert_allclose(res.covariances[k], P[:6, :6], atol=1e-12)
    assert res.iterations.tolist() == [1] * K and res.n_points.sum() == 0 and res.n_planes.sum() == 0
    assert res.diagnostics["pose_information_used"].sum() == len(range(0, K, 3))


def test_epochs_without_pose_information_are_predictions():
    dt = 0.1
    cfg = EstimationConfig()
    eps = [Epoch(k, k * dt, np.zeros((0, 3)), np.zeros(0, dtype=int)) for k in range(5)]
    init = InitialState(Pose(np.zeros(3), np.zeros(3)), np.array([2.0, 0, 0]), np.array([0, 0, 0.1]))
    res = LKF().run(eps, EstimationContext(cfg, _NoAssigner(), init, dt))
    np.testing.assert_allclose(res.positions[:, 0], 2.0 * dt * np.arange(5), atol=1e-14)
    np.testing.assert_allclose(res.euler_rad[:, 2], 0.1 * dt * np.arange(5), atol=1e-15)
    lay = StateLayout()
    F, Q = transition_matrix(lay, dt), process_noise(lay, cfg.process, dt, dt)
    P = initial_covariance(lay, cfg.initial)
    for k in range(1, 5):
        P = F @ P @ F.T + Q
        np.testing.assert_allclose(res.covariances[k], P[:6, :6], atol=1e-14)


def test_angle_residual_is_wrapped_across_pi():
    dt = 0.1
    cfg = EstimationConfig()
    yaw0 = math.pi - 0.001
    obs = PoseObservation(np.zeros(3), np.array([0, 0, -math.pi + 0.001]), 1.0, math.radians(0.2))
    eps = [Epoch(0, 0.0, np.zeros((0, 3)), np.zeros(0, dtype=int), obs)]
    init = InitialState(Pose(np.zeros(3), np.array([0, 0, yaw0])))
    res = LKF().run(eps, EstimationContext(cfg, _NoAssigner(), init, dt))
    # equal prior and observation sigma: the estimate is half-way, i.e. at +-pi, not near 0
    assert abs(abs(res.euler_rad[0, 2]) - math.pi) < 1e-9


def test_nees_monte_carlo_is_consistent():
    """Seeded Monte Carlo: M = 120 runs of 25 epochs with truth drawn from the filter's own model.

    For each epoch the average pose NEES times M is chi^2(6 M); we require at least 90 % of the epochs inside
    the two-sided 95 % interval (expected 95 %), and the grand mean NEES within the 99 % interval of
    chi^2(6 M K) / (M K) widened by 20 % for the correlation between epochs of a run.
    """
    rng = np.random.default_rng(7)
    M, K, dt = 120, 25, 0.1
    cfg = EstimationConfig(process=ProcessNoise(position_m=0.05, orientation_deg=0.5, velocity_mps=0.1,
                                                angular_velocity_degps=0.5))
    lay = StateLayout()
    F, Q = transition_matrix(lay, dt), process_noise(lay, cfg.process, dt, dt)
    P0 = initial_covariance(lay, cfg.initial)
    sp, so = 0.3, math.radians(2.0)
    LQ, L0 = np.linalg.cholesky(Q), np.linalg.cholesky(P0)
    nees = np.empty((M, K))
    est = LKF()
    for m in range(M):
        x0_hat = np.zeros(12)
        xt = x0_hat + L0 @ rng.normal(size=12)
        truth = []
        for k in range(K):
            if k:
                xt = F @ xt + LQ @ rng.normal(size=12)
            truth.append(xt.copy())
        truth = np.array(truth)
        eps = _epochs(truth[:, :3], truth[:, 3:6], dt, sp, so, rng, every=2)
        res = est.run(eps, EstimationContext(cfg, _NoAssigner(), InitialState(Pose(np.zeros(3), np.zeros(3))),
                                             dt))
        err = np.concatenate([res.positions - truth[:, :3], res.euler_rad - truth[:, 3:6]], axis=1)
        nees[m] = np.einsum("ki,kij,kj->k", err, np.linalg.inv(res.covariances), err)
    lo, hi = stats.chi2.ppf([0.025, 0.975], 6 * M) / M
    inside = np.mean((nees.mean(axis=0) >= lo) & (nees.mean(axis=0) <= hi))
    assert inside >= 0.90
    glo, ghi = stats.chi2.ppf([0.005, 0.995], 6 * M * K) / (M * K)
    mid = 6.0
    assert mid - 1.2 * (mid - glo) <= nees.mean() <= mid + 1.2 * (ghi - mid)
