"""The kernels of the fused iSAM2 window loop (graph.filter_kernels) against gtsam and independent computations:
Pose3 retract / local coordinates, Rot3.Ypr, the point group's Gram matrix and its Gauss-Newton system (the
analytic Jacobian against central differences on the manifold), the prediction, one epoch's update against the
gtsam-linearised factors of the builder."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from georef_fg.config import deg
from georef_fg.estimators.graph import factor_kernels as fk
from georef_fg.estimators.graph import factors as fac
from georef_fg.estimators.graph import filter_kernels as k
from georef_fg.estimators.graph.keys import V, X

RNG_SEED = 20240613


def random_pose(rng) -> gtsam.Pose3:
    th = rng.uniform(-0.6, 0.6, 3)
    return gtsam.Pose3(gtsam.Rot3.Ypr(th[2], th[1], th[0]), rng.normal(0, 5, 3))


def test_retract_and_local_equal_gtsam():
    rng = np.random.default_rng(RNG_SEED)
    for scale in (1e-9, 1e-4, 0.05, 0.8):
        for _ in range(20):
            T = random_pose(rng)
            xi = rng.normal(0, scale, 6)
            M = np.ascontiguousarray(T.matrix())
            np.testing.assert_allclose(k.pose_retract(M, xi), T.retract(xi).matrix(), atol=1e-13)
            T2 = T.retract(xi)
            np.testing.assert_allclose(k.pose_local(M, np.ascontiguousarray(T2.matrix())),
                                       T.localCoordinates(T2), atol=1e-11, rtol=1e-9)


def test_ypr_matrix_equals_gtsam():
    rng = np.random.default_rng(RNG_SEED + 1)
    for _ in range(20):
        o, p, kk = rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)
        np.testing.assert_allclose(k.ypr_matrix(o, p, kk), gtsam.Rot3.Ypr(kk, p, o).matrix(), atol=1e-15)


def group_data(rng, N=40):
    pb = rng.normal(0, 4, (N, 3))
    n = rng.normal(0, 1, (N, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    d = rng.normal(0, 3, N)
    s = rng.uniform(0.01, 0.3, N)
    return pb, n, d, s


def test_gram13_equals_sufficient_matrix_gram():
    rng = np.random.default_rng(RNG_SEED + 2)
    pb, n, d, s = group_data(rng)
    A = fk.sufficient_matrix_numpy(pb, n, d, 1.0 / s)
    np.testing.assert_allclose(k.gram13(pb, n, d, s), A.T @ A, rtol=1e-12, atol=1e-9)


def test_group_normal_equations_against_central_differences():
    """H = J^T J and eta = -J^T e with J the numerical Jacobian (central differences of the residual
    e(xi) = per-point n . (R p + t) - d over sigma at T Exp(xi)); cost = |e|^2."""
    rng = np.random.default_rng(RNG_SEED + 3)
    pb, n, d, s = group_data(rng)
    G = k.gram13(pb, n, d, s)
    T = random_pose(rng)

    def resid(xi):
        M = T.retract(xi).matrix()
        return (np.einsum("ij,ij->i", n, pb @ M[0:3, 0:3].T + M[0:3, 3]) - d) / s

    h = 1e-6
    J = np.column_stack([(resid(h * e) - resid(-h * e)) / (2 * h) for e in np.eye(6)])
    e0 = resid(np.zeros(6))
    H, eta, cost = k.group_normal_equations(np.ascontiguousarray(T.matrix()), G)
    np.testing.assert_allclose(H, J.T @ J, rtol=1e-6, atol=1e-6 * np.abs(J.T @ J).max())
    np.testing.assert_allclose(eta, -J.T @ e0, rtol=1e-6, atol=1e-6 * np.abs(J.T @ e0).max())
    assert cost == pytest.approx(e0 @ e0, rel=1e-9)


def test_group_normal_equations_equal_the_gtsam_factor():
    """The compressed gtsam factor (factors.point_plane_group_factor) linearised by gtsam: same H and eta."""
    rng = np.random.default_rng(RNG_SEED + 4)
    pb, n, d, s = group_data(rng)
    T = random_pose(rng)
    f = fac.point_plane_group_factor(X(0), pb, n, d, s)
    vals = gtsam.Values()
    vals.insert(X(0), T)
    g = gtsam.NonlinearFactorGraph()
    g.add(f)
    ordering = gtsam.Ordering()
    ordering.push_back(X(0))
    Hg, etag = g.linearize(vals).hessian(ordering)
    H, eta, cost = k.group_normal_equations(np.ascontiguousarray(T.matrix()), k.gram13(pb, n, d, s))
    np.testing.assert_allclose(H, Hg, rtol=1e-9, atol=1e-9 * np.abs(Hg).max())
    np.testing.assert_allclose(eta, etag, rtol=1e-9, atol=1e-9 * np.abs(etag).max())
    assert cost == pytest.approx(2.0 * g.error(vals), rel=1e-9)


def test_predict_equals_builder_predict():
    from test_graph_synthetic import make_config, make_ctx, make_scene
    from georef_fg.estimators.graph.builder import GraphBuilder

    scene = make_scene(K=3)
    b = GraphBuilder(make_ctx(scene, make_config()))
    rng = np.random.default_rng(RNG_SEED + 5)
    T = random_pose(rng)
    v = rng.normal(0, 1, 6)
    A = rng.normal(0, 0.1, (12, 12))
    C = A @ A.T + 1e-4 * np.eye(12)
    dt = 0.1
    pose_p, vel_p, P_ref = b.predict(T, v, C, dt)
    Mp, P, th = k.predict(np.ascontiguousarray(T.matrix()), v, C, dt, np.ascontiguousarray(b.process_noise(dt)))
    np.testing.assert_allclose(Mp, pose_p.matrix(), atol=1e-14)
    np.testing.assert_allclose(P, P_ref, rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(th, fk.pose_euler_jacobian(pose_p.matrix())[1], atol=1e-14)


def test_one_update_equals_the_gtsam_linearised_factors():
    """window_epoch's first solve (no extra update: threshold huge) against the Gauss-Newton step of the same
    factors made by the builder and linearised by gtsam, plus the prior, eliminated densely."""
    from test_graph_synthetic import make_config, make_ctx, make_scene
    from georef_fg.estimators.graph.builder import GraphBuilder

    scene = make_scene(K=3, pose_obs_sigma=(0.3, deg(1.0)))
    cfg = make_config()
    b = GraphBuilder(make_ctx(scene, cfg))
    rng = np.random.default_rng(RNG_SEED + 6)
    T0, T1 = random_pose(rng), random_pose(rng)
    v0, v1 = rng.normal(0, 1, 6), rng.normal(0, 1, 6)
    A = rng.normal(0, 1, (12, 12))
    Ap, bp = A @ A.T + np.eye(12), rng.normal(0, 1, 12)
    pb, n, d, s = group_data(rng)
    t_obs, th_obs = rng.normal(0, 1, 3), rng.uniform(-0.5, 0.5, 3)
    sig = np.array([0.3] * 3 + [deg(1.0)] * 3)
    dt = 0.1
    g = gtsam.NonlinearFactorGraph()
    g.add(b.motion_factor(1, dt))
    g.add(fac.point_plane_group_factor(X(1), pb, n, d, s))
    g.add(fac.euler_pose_prior_factor(X(1), t_obs, th_obs, sig))
    vals = gtsam.Values()
    for key, val in ((X(0), T0), (X(1), T1)):
        vals.insert(key, val)
    vals.insert(V(0), v0)
    vals.insert(V(1), v1)
    ordering = gtsam.Ordering()
    for key in (X(0), V(0), X(1), V(1)):
        ordering.push_back(key)
    H, eta = g.linearize(vals).hessian(ordering)
    H[0:12, 0:12] += Ap
    eta[0:12] += bp
    x_ref = np.linalg.solve(H, eta)
    C_ref = np.linalg.inv(H)[12:24, 12:24]
    Q = b.process_noise(dt)
    Wq = np.linalg.inv(Q)
    Mk, est, v_est, C, Am, bm, n_upd, n_updates, bad = k.window_epoch(
        12, Ap, bp, np.ascontiguousarray(T0.matrix()), v0, np.ascontiguousarray(T1.matrix()), v1, dt,
        0.5 * (Wq + Wq.T), k.gram13(pb, n, d, s), True, t_obs.reshape(1, 3), th_obs.reshape(1, 3),
        (1.0 / sig ** 2).reshape(1, 6), np.zeros(6), np.ones(6), False, 1e9, 1e9, 1e-4, 5, 1, 0, 1e-13)
    assert bad == -1 and n_upd == 1 and n_updates == 1
    np.testing.assert_allclose(est, T1.retract(x_ref[12:18]).matrix(), atol=1e-9)
    np.testing.assert_allclose(v_est, v1 + x_ref[18:24], atol=1e-9)
    np.testing.assert_allclose(C, C_ref, rtol=1e-8, atol=1e-12 * np.abs(C_ref).max())
    np.testing.assert_allclose(np.linalg.inv(Am), C_ref, rtol=1e-8, atol=1e-12 * np.abs(C_ref).max())


def test_zero_pivot_names_the_variable_position():
    """A singular system (no information on V(k): no motion factor, no velocity prior) gives the first pivot
    of V(k) (index 6 in a first-epoch system)."""
    M = np.eye(4)
    out = k.window_epoch(0, np.eye(12), np.zeros(12), M, np.zeros(6), M, np.zeros(6), 0.1, np.eye(12),
                         np.zeros((13, 13)), False, np.zeros((1, 3)), np.zeros((1, 3)), np.ones((1, 6)),
                         np.zeros(6), np.ones(6), False, 0.01, 0.2, 1e-4, 5, 1, 0, 1e-13)
    assert out[-1] == 6


def test_gram13_with_points_grouped_by_plane():
    """Runs of points on one plane (as an assignment lists them), planes repeated out of order: the same Gram
    matrix as the per-point rows."""
    rng = np.random.default_rng(RNG_SEED + 7)
    planes = [(v / np.linalg.norm(v), rng.normal(0, 3)) for v in rng.normal(0, 1, (5, 3))]
    idx = np.array([0] * 7 + [1] * 3 + [2] * 1 + [0] * 4 + [4] * 9 + [3] * 2)
    pb = rng.normal(0, 4, (idx.size, 3))
    n = np.array([planes[i][0] for i in idx])
    d = np.array([planes[i][1] for i in idx])
    s = rng.uniform(0.01, 0.3, idx.size)
    A = fk.sufficient_matrix_numpy(pb, n, d, 1.0 / s)
    np.testing.assert_allclose(k.gram13(pb, n, d, s), A.T @ A, rtol=1e-12, atol=1e-12 * np.abs(A.T @ A).max())
    assert np.all(k.gram13(pb[:0], n[:0], d[:0], s[:0]) == 0.0)
