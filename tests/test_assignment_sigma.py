"""sigma_i of the predicted point along the plane normal: analytic Jacobian vs central differences and
Monte Carlo."""
from __future__ import annotations

import numpy as np

from georef_fg.conventions import Pose, euler_to_matrix
from georef_fg.objectspace.assignment import pose_normal_jacobian, predicted_sigma


def _signed_distance(x6: np.ndarray, pb: np.ndarray, n: np.ndarray, d: float = 0.0) -> np.ndarray:
    return np.einsum("ij,ij->i", pb @ euler_to_matrix(x6[3:]).T + x6[:3], n) - d


def _random_case(rng, N=50):
    pose = Pose(rng.normal(0, 30, 3), rng.uniform([-0.5, -0.5, -np.pi], [0.5, 0.5, np.pi]))
    pb = rng.normal(0, 15, (N, 3))
    n = rng.normal(0, 1, (N, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    A = rng.normal(0, 1, (6, 6))
    S = np.diag(np.r_[[0.05] * 3, [np.radians(0.3)] * 3])
    cov = S @ (A @ A.T / 6.0) @ S + 1e-10 * np.eye(6)           # SPD with correlations
    return pose, pb, n, cov


def test_pose_normal_jacobian_matches_central_differences(rng):
    for _ in range(5):
        pose, pb, n, _ = _random_case(rng)
        a = pose_normal_jacobian(pb, pose, n)
        x0 = np.r_[pose.t, pose.theta]
        h = 1e-6
        num = np.empty_like(a)
        for j in range(6):
            e = np.zeros(6)
            e[j] = h
            num[:, j] = (_signed_distance(x0 + e, pb, n) - _signed_distance(x0 - e, pb, n)) / (2 * h)
        np.testing.assert_allclose(a, num, rtol=1e-6, atol=1e-6)


def test_predicted_sigma_closed_form_and_monte_carlo(rng):
    pose, pb, n, cov = _random_case(rng, N=20)
    sig = predicted_sigma(pb, pose, cov, n, 0.02)
    a = pose_normal_jacobian(pb, pose, n)
    np.testing.assert_allclose(sig**2, np.array([ai @ cov @ ai for ai in a]) + 0.02**2, rtol=1e-12)
    # Monte Carlo over pose errors (small: linearisation exact to << the sampling error)
    K = 20000
    x0 = np.r_[pose.t, pose.theta]
    L = np.linalg.cholesky(cov)
    samples = x0 + rng.standard_normal((K, 6)) @ L.T
    R = euler_to_matrix(samples[:, 3:])                                   # (K, 3, 3)
    s = np.einsum("kij,nj,ni->kn", R, pb, n) + samples[:, :3] @ n.T      # (K, N) signed distances
    mc = np.sqrt(s.var(axis=0) + 0.02**2)
    # std error of a sample std is sigma / sqrt(2K) = 0.5 %; 4 of those, plus nonlinearity
    np.testing.assert_allclose(mc, sig, rtol=0.025)


def test_predicted_sigma_without_covariance_is_sigma_ls(rng):
    pose, pb, n, _ = _random_case(rng, N=5)
    np.testing.assert_allclose(predicted_sigma(pb, pose, None, n, 0.3), 0.3)
    np.testing.assert_allclose(predicted_sigma(pb, pose, np.zeros((6, 6)), n, 0.3), 0.3)
