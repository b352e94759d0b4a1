"""Compressed point groups (sufficient statistics) and the numba kernels of the graph factors.

The compressed factors must give the SAME least-squares problem as the per-point factors: equal error, equal
Gauss-Newton Hessian and gradient at any pose (the linearisation iSAM2 / the window filter eliminates), the same
robust group weight; their Jacobians are checked against central differences on the manifold. Each numba kernel
is compared with its numpy reference (the factors' numpy callbacks, numpy / LAPACK linear algebra).
"""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from georef_fg.config import ProcessNoise
from georef_fg.conventions import Plane, to_gtsam_pose
from georef_fg.estimators.graph import factor_kernels as fk
from georef_fg.estimators.graph import factors as fac
from georef_fg.estimators.graph.keys import P, V, X
from georef_fg.estimators.graph.tangent import euler_from_matrix, euler_from_tangent_jacobian
from test_graph_factors import _check_jacobians, _pose


def _points(rng, n, normals=None):
    pb = rng.normal(0, 8, (n, 3))
    if normals is None:
        normals = rng.normal(size=(n, 3))
    normals = np.asarray(normals, dtype=float).reshape(-1, 3) * np.ones((n, 1))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return pb, normals, rng.normal(0, 10, n), rng.uniform(0.1, 0.3, n)


def _hessian(factor, values):
    """(A^T A, A^T b, 0.5 |b|^2) of a factor's whitened linearisation (what elimination sees)."""
    A, b = factor.linearize(values).jacobian()
    return A.T @ A, A.T @ b, 0.5 * float(b @ b)


def _values(*items):
    v = gtsam.Values()
    for key, value in items:
        v.insert(key, value)
    return v


def _assert_same_problem(full, group, v) -> None:
    """The compressed factor poses the same least-squares problem at v: error, Gauss-Newton Hessian and gradient;
    its Jacobians against central differences."""
    assert group.error(v) == pytest.approx(full.error(v), rel=1e-10)
    Hf, gf, _ = _hessian(full, v)
    Hg, gg, _ = _hessian(group, v)
    np.testing.assert_allclose(Hg, Hf, rtol=0, atol=1e-10 * np.max(np.abs(Hf)))
    np.testing.assert_allclose(gg, gf, rtol=0, atol=1e-10 * max(1.0, np.max(np.abs(gf))))
    _check_jacobians(group, v)


@pytest.mark.parametrize("n, normals", [(40, None), (600, None), (7, None),            # N < 13: rank <= N
                                        (30, [0.0, 1.0, 0.0]),                          # one wall: rank 4
                                        (50, [[0.0, 1.0, 0.0]] * 25 + [[0.0, 0.0, 1.0]] * 25)])   # wall + ground
def test_point_plane_group_equals_point_rows(rng, n, normals):
    pb, nrm, d, sig = _points(rng, n, normals)
    full = fac.point_plane_factor(X(0), pb, nrm, d, sig)
    group = fac.point_plane_group_factor(X(0), pb, nrm, d, sig)
    assert group.dim() <= 13
    for _ in range(3):
        v = _values((X(0), _pose(rng)))
        _assert_same_problem(full, group, v)


def test_point_plane_group_numpy_path_equals_kernel(rng, monkeypatch):
    pb, nrm, d, sig = _points(rng, 60)
    group = fac.point_plane_group_factor(X(0), pb, nrm, d, sig)
    v = _values((X(0), _pose(rng)))
    e1, (A1, b1) = group.unwhitenedError(v), group.linearize(v).jacobian()
    monkeypatch.setattr(fac, "_KERNELS", False)
    e2, (A2, b2) = group.unwhitenedError(v), group.linearize(v).jacobian()
    np.testing.assert_allclose(e1, e2, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(A1, A2, rtol=1e-12, atol=1e-9)
    _check_jacobians(group, v)


@pytest.mark.parametrize("kernel", ["huber", "cauchy"])
def test_point_plane_group_robust_weight_equals_point_rows(rng, kernel):
    """The group kernel acts on |whitened residuals|, which compression preserves: same rho, same weight."""
    pb, nrm, d, sig = _points(rng, 80)
    for shift in (0.0, 0.5, 5.0):                               # inlier group ... far-off facade
        v = _values((X(0), _pose(rng)))
        pw = pb @ v.atPose3(X(0)).rotation().matrix().T + v.atPose3(X(0)).translation()
        dd = np.einsum("ij,ij->i", pw, nrm) + shift + rng.normal(0, 0.05, len(pb))
        full = fac.point_plane_factor(X(0), pb, nrm, dd, sig, kernel, 1.345)
        group = fac.point_plane_group_factor(X(0), pb, nrm, dd, sig, kernel, 1.345)
        assert group.error(v) == pytest.approx(full.error(v), rel=1e-9)
        Hf, gf, _ = _hessian(full, v)
        Hg, gg, _ = _hessian(group, v)
        np.testing.assert_allclose(Hg, Hf, rtol=0, atol=1e-9 * np.max(np.abs(Hf)))
        np.testing.assert_allclose(gg, gf, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(gf))))


@pytest.mark.parametrize("n", [3, 25, 300])
def test_coplanarity_group_equals_point_rows(rng, n):
    pb, _, _, sig = _points(rng, n)
    full = fac.coplanarity_factor(X(2), P(0), pb, sig)
    group = fac.coplanarity_group_factor(X(2), P(0), pb, sig)
    assert group.dim() <= 4
    for _ in range(3):
        v = _values((X(2), _pose(rng)), (P(0), fac.plane_value(Plane(rng.normal(size=3), rng.normal(0, 10)))))
        _assert_same_problem(full, group, v)


def test_coplanarity_group_robust(rng):
    pb, _, _, sig = _points(rng, 40)
    v = _values((X(2), _pose(rng)), (P(0), fac.plane_value(Plane(np.array([0.0, 1.0, 0.0]), 3.0))))
    full = fac.coplanarity_factor(X(2), P(0), pb, sig, "huber", 1.345)
    group = fac.coplanarity_group_factor(X(2), P(0), pb, sig, "huber", 1.345)
    assert group.error(v) == pytest.approx(full.error(v), rel=1e-9)
    np.testing.assert_allclose(_hessian(group, v)[0], _hessian(full, v)[0], rtol=1e-9, atol=1e-9)


def test_sufficient_rows_qr_and_gram_agree(rng):
    """gram_root (Cholesky of A^T A) and the QR factor give the same rows up to sign; zero pivots are dropped."""
    pb, nrm, d, sig = _points(rng, 200, [0.0, 0.0, 1.0])
    A = fk.sufficient_matrix(pb, nrm, d, 1.0 / sig)
    np.testing.assert_allclose(fk.sufficient_matrix(pb, nrm, d, 1.0 / sig, kernels=False), A, rtol=1e-15)
    R = fk.gram_root(A)
    np.testing.assert_allclose(fk.gram_root(A, kernels=False), R, rtol=1e-12, atol=1e-9)
    assert R.shape[0] == 5                 # normals (0,0,1): p_x n, p_y n, p_z n, n, d -> 4 + the constant
    np.testing.assert_allclose(R.T @ R, A.T @ A, rtol=0, atol=1e-11 * np.max(np.abs(A.T @ A)))
    Q = fac._qr_r(A)
    np.testing.assert_allclose(Q.T @ Q, A.T @ A, rtol=0, atol=1e-11 * np.max(np.abs(A.T @ A)))


def test_factor_callbacks_kernels_equal_numpy(rng, monkeypatch):
    """constant velocity, Euler prior: the numba kernels against the numpy callbacks (values and Jacobians)."""
    dt = 0.01
    T0, T1 = _pose(rng, 0.5), _pose(rng, 0.5)
    v = _values((X(0), T0), (X(1), T1), (V(0), rng.normal(size=6)), (V(1), rng.normal(size=6)))
    cv = fac.constant_velocity_factor(X(0), V(0), X(1), V(1), dt, fac.process_noise_covariance(ProcessNoise(), dt))
    pr = fac.euler_pose_prior_factor(X(1), rng.normal(0, 5, 3), rng.uniform(-3, 3, 3), np.r_[[0.5] * 3, [0.01] * 3])
    out = {}
    for flag in (True, False):
        monkeypatch.setattr(fac, "_KERNELS", flag)
        out[flag] = [(f.unwhitenedError(v), f.linearize(v).jacobian()[0]) for f in (cv, pr)]
        _check_jacobians(cv, v)
        _check_jacobians(pr, v)
    for (e1, A1), (e2, A2) in zip(out[True], out[False]):
        np.testing.assert_allclose(e1, e2, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(A1, A2, rtol=1e-12, atol=1e-9)


def test_pose_euler_jacobian_kernel(rng):
    for _ in range(5):
        T = _pose(rng)
        t, th, J = fk.pose_euler_jacobian(T.matrix())
        R = T.rotation().matrix()
        np.testing.assert_allclose(t, T.translation(), atol=1e-15)
        np.testing.assert_allclose(th, euler_from_matrix(R), atol=1e-15)
        np.testing.assert_allclose(J, euler_from_tangent_jacobian(R, np.array(euler_from_matrix(R))), atol=1e-14)


@pytest.mark.parametrize("p", [0, 12])
@pytest.mark.parametrize("kernels", [True, False])
def test_schur_solve_against_dense_inverse(rng, p, kernels):
    B = rng.normal(size=(40, 21))
    A = B.T @ B + np.eye(21)
    b = rng.normal(size=21)
    x, C, Am, bm, bad = fk.schur_solve(A, b, p, kernels=kernels)
    assert bad == -1
    np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-10, atol=1e-12)
    Ainv = np.linalg.inv(A)
    np.testing.assert_allclose(C, Ainv[p:, p:], rtol=1e-10, atol=1e-12)        # marginal covariance of the rest
    np.testing.assert_allclose(np.linalg.inv(Am), Ainv[p:, p:], rtol=1e-9, atol=1e-12)  # Schur = marginal info
    np.testing.assert_allclose(np.linalg.solve(Am, bm), x[p:], rtol=1e-10, atol=1e-12)
    x2, C2, bad2 = fk.spd_solve(A, b, kernels=kernels)
    assert bad2 == -1
    np.testing.assert_allclose(x2, x, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(C2, Ainv, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("kernels", [True, False])
def test_schur_solve_reports_the_singular_variable(rng, kernels):
    B = rng.normal(size=(40, 21))
    A = B.T @ B
    A[15, :] = 0.0
    A[:, 15] = 0.0                                       # variable 15 (in the rest) unobserved
    assert fk.schur_solve(A, rng.normal(size=21), 12, kernels=kernels)[4] == 15
    A2 = B.T @ B
    A2[3, :] = A2[:, 3] = 0.0                            # variable 3 (eliminated first)
    assert fk.schur_solve(A2, rng.normal(size=21), 12, kernels=kernels)[4] == 3
