"""Factors: Jacobians against central differences on the manifold, residuals against closed forms,
the Euler pose prior against gtsam.PriorFactorPose3, the covariance maps, keys."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from georef_fg.config import ProcessNoise
from georef_fg.conventions import Plane, euler_to_matrix, matrix_to_euler, to_gtsam_pose, world_angular_rate_matrix
from georef_fg.estimators.graph import factors as fac
from georef_fg.estimators.graph.keys import P, PlaneKeys, V, X, key_epoch, key_name
from georef_fg.estimators.graph.tangent import (euler_cov_to_tangent, euler_from_tangent_jacobian,
                                                 inverse_rate_matrix, tangent_cov_to_euler,
                                                 tangent_from_euler_jacobian)
from test_graph_synthetic import analytic_jacobians, numerical_jacobians


def _pose(rng, scale=1.0):
    return to_gtsam_pose(rng.normal(0, 5, 3), scale * rng.uniform(-0.6, 0.6, 3))


def _check_jacobians(factor, values, tol=1e-6):
    num = numerical_jacobians(factor, values)
    ana = analytic_jacobians(factor, values)
    for a, n in zip(ana, num):
        assert a.shape == n.shape
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(a, n, atol=tol * max(1.0, np.max(np.abs(n))), rtol=0)


def test_keys_distinct_and_named():
    assert len({X(3), V(3), P(3), X(4)}) == 4
    assert key_name(X(12)) == "x12" and key_name(P(0)) == "p0" and key_epoch(V(7)) == 7
    pk = PlaneKeys()
    assert pk.key("a") == P(0) and pk.key("b") == P(1) and pk.key("a") == P(0)
    assert "a" in pk and len(pk) == 2 and pk.ids() == ("a", "b")


def test_point_plane_residual_and_jacobian(rng):
    T = _pose(rng)
    pb = rng.normal(0, 8, (15, 3))
    n = rng.normal(size=(15, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = rng.normal(0, 10, 15)
    f = fac.point_plane_factor(X(0), pb, n, d, np.full(15, 0.2))
    v = gtsam.Values()
    v.insert(X(0), T)
    pw = pb @ T.rotation().matrix().T + T.translation()
    np.testing.assert_allclose(f.unwhitenedError(v), np.einsum("ij,ij->i", pw, n) - d, atol=1e-12)
    _check_jacobians(f, v)
    # whitening by sigma
    np.testing.assert_allclose(f.whitenedError(v), f.unwhitenedError(v) / 0.2, atol=1e-12)


def test_point_plane_per_point_sigmas_and_group_robust(rng):
    T = _pose(rng)
    pb = rng.normal(0, 8, (10, 3))
    n = np.tile([0.0, 1.0, 0.0], (10, 1))
    sig = np.r_[np.full(5, 0.2), np.full(5, 0.3)]
    v = gtsam.Values()
    v.insert(X(0), T)
    f = fac.point_plane_factor(X(0), pb, n, np.zeros(10), sig)
    np.testing.assert_allclose(f.whitenedError(v), f.unwhitenedError(v) / sig, atol=1e-12)
    fr = fac.point_plane_factor(X(0), pb, n, np.zeros(10), sig, kernel="huber", k=1.345)
    u = np.linalg.norm(f.whitenedError(v))
    kg = 1.345 * np.sqrt(10)
    rho = 0.5 * u * u if u <= kg else kg * u - 0.5 * kg * kg     # Huber loss of the group norm
    assert fr.error(v) == pytest.approx(rho, rel=1e-9)
    # the linearised group is the Gaussian one scaled by the Huber weight sqrt(k/u)
    A, _ = f.linearize(v).jacobian()
    Ar, _ = fr.linearize(v).jacobian()
    w = 1.0 if u <= kg else np.sqrt(kg / u)
    np.testing.assert_allclose(Ar, w * A, rtol=1e-9, atol=1e-12)


def test_point_plane_per_residual_irls_weights(rng):
    T = _pose(rng)
    pb = rng.normal(0, 8, (6, 3))
    n = np.tile([1.0, 0.0, 0.0], (6, 1))
    v = gtsam.Values()
    v.insert(X(0), T)
    d = np.r_[np.zeros(5), 3.0] + (pb @ T.rotation().matrix().T + T.translation())[:, 0]   # last point 3 m off
    f = fac.point_plane_factor(X(0), pb, n, d, np.full(6, 0.2), kernel="huber", k=1.0, per_residual=True)
    e = f.unwhitenedError(v)
    assert np.max(np.abs(e[:5])) < 1e-9
    u = 3.0 / 0.2
    assert e[5] == pytest.approx(-3.0 * np.sqrt(1.0 / u), rel=1e-9)
    assert np.allclose(fac.irls_weights(np.array([0.5, 4.0]), "cauchy", 2.0), [1 / 1.0625, 0.2])


def test_coplanarity_residual_and_jacobians(rng):
    T = _pose(rng)
    pb = rng.normal(0, 8, (9, 3))
    plane = Plane(rng.normal(size=3), 4.0)
    f = fac.coplanarity_factor(X(2), P(0), pb, np.full(9, 0.05))
    v = gtsam.Values()
    v.insert(X(2), T)
    v.insert(P(0), fac.plane_value(plane))
    pw = pb @ T.rotation().matrix().T + T.translation()
    np.testing.assert_allclose(f.unwhitenedError(v), plane.signed_distance(pw), atol=1e-12)
    _check_jacobians(f, v)
    back = fac.plane_from_value(fac.plane_value(plane))
    np.testing.assert_allclose(back.n, plane.n, atol=1e-15)
    assert back.d == pytest.approx(plane.d)


@pytest.mark.parametrize("relation", ["vertical", "orthogonal", "parallel"])
def test_plane_relation_factor(rng, relation):
    ref = np.array([0.6, 0.8, 0.0])
    plane = Plane(np.array([0.3, -0.9, 0.2]), 2.0)
    f = fac.plane_relation_factor(P(1), relation, ref)
    v = gtsam.Values()
    v.insert(P(1), fac.plane_value(plane))
    e = f.unwhitenedError(v)
    if relation == "vertical":
        np.testing.assert_allclose(e, [plane.n[2]], atol=1e-15)
    elif relation == "orthogonal":
        np.testing.assert_allclose(e, [plane.n @ ref], atol=1e-15)
    else:
        assert e.shape == (2,)
        # |e| = |n x ref| (components of n orthogonal to ref)
        assert np.linalg.norm(e) == pytest.approx(np.linalg.norm(np.cross(plane.n, ref)), rel=1e-12)
    _check_jacobians(f, v)


def test_euler_pose_prior_residual_and_jacobian(rng):
    T = _pose(rng)
    t_obs, th_obs = rng.normal(0, 5, 3), np.array([0.1, -0.2, 3.1])
    f = fac.euler_pose_prior_factor(X(0), t_obs, th_obs, np.array([0.1] * 3 + [0.01] * 3))
    v = gtsam.Values()
    v.insert(X(0), T)
    e = f.unwhitenedError(v)
    th = matrix_to_euler(T.rotation().matrix())
    np.testing.assert_allclose(e[:3], T.translation() - t_obs, atol=1e-12)
    np.testing.assert_allclose(e[3:], (th - th_obs + np.pi) % (2 * np.pi) - np.pi, atol=1e-12)
    assert np.all(np.abs(e[3:]) <= np.pi)
    _check_jacobians(f, v)


def test_euler_pose_prior_matches_prior_factor_pose3(rng):
    """At the observation the Euler prior's information equals PriorFactorPose3 with the mapped covariance;
    nearby their errors agree to second order."""
    t_obs, th_obs = np.array([3.0, -1.0, 2.0]), np.array([0.05, -0.1, 1.2])
    sig = np.array([0.075, 0.075, 0.075, 0.0087, 0.0087, 0.0087])
    cov = np.diag(sig ** 2)
    fe = fac.euler_pose_prior_factor(X(0), t_obs, th_obs, sig)
    fp = fac.tangent_pose_prior_factor(X(0), t_obs, th_obs, cov)
    assert isinstance(fp, gtsam.PriorFactorPose3)
    v = gtsam.Values()
    v.insert(X(0), to_gtsam_pose(t_obs, th_obs))
    Ie = fe.linearize(v).information()
    Ip = fp.linearize(v).information()
    np.testing.assert_allclose(Ie, Ip, rtol=1e-9, atol=1e-9 * np.max(np.abs(Ip)))
    for _ in range(5):
        xi = rng.normal(0, 1, 6) * np.r_[sig[3:], sig[:3]] * 0.01
        v2 = gtsam.Values()
        v2.insert(X(0), to_gtsam_pose(t_obs, th_obs).retract(xi))
        assert fe.error(v2) == pytest.approx(fp.error(v2), rel=1e-3)


def test_constant_velocity_residual_and_jacobians(rng):
    T0, T1 = _pose(rng, 0.5), _pose(rng, 0.5)
    v0, v1 = rng.normal(size=6), rng.normal(size=6)
    dt = 0.01
    f = fac.constant_velocity_factor(X(0), V(0), X(1), V(1), dt, fac.process_noise_covariance(ProcessNoise(), dt))
    v = gtsam.Values()
    v.insert(X(0), T0)
    v.insert(V(0), v0)
    v.insert(X(1), T1)
    v.insert(V(1), v1)
    e = f.unwhitenedError(v)
    th0, th1 = matrix_to_euler(T0.rotation().matrix()), matrix_to_euler(T1.rotation().matrix())
    np.testing.assert_allclose(e[:3], T1.translation() - T0.translation() - dt * v0[:3], atol=1e-12)
    np.testing.assert_allclose(e[3:6], (th1 - th0 - dt * v0[3:] + np.pi) % (2 * np.pi) - np.pi, atol=1e-12)
    np.testing.assert_allclose(e[6:], v1 - v0, atol=1e-12)
    _check_jacobians(f, v)


def test_constant_velocity_factor_zero_on_prediction(rng):
    T0 = _pose(rng, 0.3)
    vel = np.r_[1.0, 2.0, 0.1, 0.01, -0.02, 0.05]
    T1, vel1 = fac.predict_state(T0, vel, 0.1)
    f = fac.constant_velocity_factor(X(0), V(0), X(1), V(1), 0.1, np.eye(12))
    v = gtsam.Values()
    v.insert(X(0), T0)
    v.insert(V(0), vel)
    v.insert(X(1), T1)
    v.insert(V(1), vel1)
    assert np.max(np.abs(f.unwhitenedError(v))) < 1e-12


def test_process_noise_forms():
    pn = ProcessNoise(position_m=0.002, orientation_deg=0.002, velocity_mps=0.005, angular_velocity_degps=0.005)
    Q = fac.process_noise_covariance(pn, 0.01)
    np.testing.assert_allclose(np.sqrt(np.diagonal(Q))[[0, 3, 6, 9]],
                               [0.002, np.deg2rad(0.002), 0.005, np.deg2rad(0.005)], rtol=1e-12)
    assert np.count_nonzero(Q - np.diag(np.diagonal(Q))) == 0
    Qw = fac.process_noise_covariance(pn.model_copy(update={"form": "white_acceleration"}), 0.01)
    assert Qw[0, 6] == pytest.approx(0.005 ** 2 / 0.01 * 0.01 ** 2 / 2)       # q dt^2 / 2, q = sigma_v^2 / dt
    assert np.all(np.linalg.eigvalsh(Qw) > 0)


def test_inverse_rate_matrix_and_tangent_maps(rng):
    for _ in range(5):
        th = rng.uniform(-1.0, 1.0, 3)
        E = world_angular_rate_matrix(th)
        np.testing.assert_allclose(inverse_rate_matrix(th) @ E, np.eye(3), atol=1e-12)
        R = euler_to_matrix(th)
        J, Ji = euler_from_tangent_jacobian(R, th), tangent_from_euler_jacobian(R, th)
        np.testing.assert_allclose(J @ Ji, np.eye(6), atol=1e-12)
        # J against central differences of [t, theta](T Exp(xi))
        T = to_gtsam_pose(rng.normal(size=3), th)
        h = 1e-6
        Jn = np.zeros((6, 6))
        for i in range(6):
            d = np.zeros(6)
            d[i] = h
            a, b = T.retract(d), T.retract(-d)
            sa = np.r_[a.translation(), matrix_to_euler(a.rotation().matrix())]
            sb = np.r_[b.translation(), matrix_to_euler(b.rotation().matrix())]
            Jn[:, i] = (sa - sb) / (2 * h)
        np.testing.assert_allclose(J, Jn, atol=1e-7)
        C = np.cov(rng.normal(size=(6, 20)))
        np.testing.assert_allclose(tangent_cov_to_euler(euler_cov_to_tangent(C, th), R), C, atol=1e-12)


def test_group_rows():
    idx = np.array([2, 0, 2, 1, 0])
    g = fac.group_rows(idx, 4)
    assert [list(x) for x in g] == [[1, 4], [3], [0, 2], []]


def test_plane_prior_factor_residual_and_jacobian():
    prior = Plane(np.array([0.0, 1.0, 0.1]), 15.0)
    f = fac.plane_prior_factor(P(0), prior, 0.1, 1.0)
    v = gtsam.Values()
    v.insert(P(0), fac.plane_value(prior))
    assert np.max(np.abs(f.unwhitenedError(v))) < 1e-15
    other = Plane(np.array([0.2, 1.0, 0.0]), 14.0)
    v.update(P(0), fac.plane_value(other))
    e = f.unwhitenedError(v)
    assert e[2] == pytest.approx(prior.d - other.d) and np.linalg.norm(e[:2]) > 0.1
    _check_jacobians(f, v)
