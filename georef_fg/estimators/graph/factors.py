"""Factors of the georeferencing graph, vectorised in numpy, each with an analytic Jacobian.

Variables (georef_fg.estimators.graph.keys): X(k) gtsam.Pose3 body -> world; V(k) 6-vector
``[v_t world m/s, theta rates rad/s]``; P(c) gtsam.OrientedPlane3.

Jacobians are w.r.t. the GTSAM tangents: Pose3 ``xi = [omega_body, v_body]`` (retract = T * Exp(xi)), so
``d(R p + t) = R(-[p]x omega + v)``; OrientedPlane3 ``[delta (2) in Unit3.basis(), delta_d]`` with
``n(delta) ~= n + B delta``; Vector6 additive.

Plane variable: gtsam.OrientedPlane3 stores (Unit3 n, distance g) and we use ``n . x + g = 0``, i.e. g = -d of the
project's Hesse form ``n . x - d = 0`` (conversion only in :func:`plane_value` / :func:`plane_from_value`). The
unit norm is then exact by construction (the thesis's g1 constraint needs no factor).

Velocity: Euler-rate velocity, the thesis's constant-velocity model (Eq. 5.10a) verbatim:
``t_k = t_{k-1} + dt v_t``, ``theta_k = theta_{k-1} + dt v_theta``, ``V_k = V_{k-1}``, each row with Sigma_ww.
With Euler-angle pose priors this makes the graph's linearisation equal the IEKF's state-space model.

Every data array is bound with functools.partial (closures in loops capture the last value).
"""
from __future__ import annotations

import math
from functools import partial
from typing import Sequence

import gtsam
import numpy as np
from scipy.linalg import lapack as _lapack

from georef_fg._numba import use_kernels
from georef_fg.config import InitialSigmas, ProcessNoise, deg
from georef_fg.conventions import FloatArray, Plane, Pose
from georef_fg.estimators.graph import factor_kernels as _fk
from georef_fg.estimators.graph.tangent import (euler_cov_to_tangent, euler_from_matrix,
                                                 inverse_rate_matrix)

_TWO_PI = 2.0 * math.pi

#: the callbacks of the constant-velocity, Euler pose-prior and point-group factors run the numba kernels of
#: graph.factor_kernels (False: their numpy code, the reference; tests compare both)
_KERNELS = use_kernels(None)

#: sigma of the perfect-measurement rows of the plane relations (verticality etc.), unitless (normal components).
RELATION_SIGMA = 1e-6


def _wrap(a: FloatArray) -> FloatArray:
    return (a + math.pi) % _TWO_PI - math.pi


# ---------------------------------------------------------------------------------------------------------------
# noise models

_ISOTROPIC: dict[tuple[int, float], gtsam.noiseModel.Base] = {}


_DIAGONAL: dict[tuple[float, ...], gtsam.noiseModel.Base] = {}


def diagonal_noise(sigmas: FloatArray) -> gtsam.noiseModel.Base:
    """Diagonal noise model; isotropic (cached, immutable) when all sigmas are equal; short diagonal ones (<= 12
    sigmas, e.g. the pose information's) cached by value too (gtsam noise models are immutable)."""
    s = np.asarray(sigmas, dtype=float)
    if s.size and s.min() == s.max():
        key = (int(s.size), float(s[0]))
        m = _ISOTROPIC.get(key)
        if m is None:
            if len(_ISOTROPIC) > 4096:
                _ISOTROPIC.clear()
            m = _ISOTROPIC[key] = gtsam.noiseModel.Isotropic.Sigma(*key)
        return m
    if s.size <= 12:
        dkey = tuple(s.tolist())
        m = _DIAGONAL.get(dkey)
        if m is None:
            if len(_DIAGONAL) > 4096:
                _DIAGONAL.clear()
            m = _DIAGONAL[dkey] = gtsam.noiseModel.Diagonal.Sigmas(s)
        return m
    return gtsam.noiseModel.Diagonal.Sigmas(s)


def robust_noise(base: gtsam.noiseModel.Base, kernel: str, k: float, dim: int) -> gtsam.noiseModel.Base:
    """Wrap `base` in a Huber/Cauchy kernel acting on the whole group of `dim` residuals.

    GTSAM weights a factor by the norm of its whitened error vector; a group of `dim` inlier residuals has a norm
    of about sqrt(dim), so the threshold is k * sqrt(dim): the kernel acts when the RMS whitened residual of the
    group exceeds k (an offset facade), not merely because the group is large.
    """
    if kernel == "none":
        return base
    kg = float(k) * math.sqrt(max(dim, 1))
    if kernel == "huber":
        m = gtsam.noiseModel.mEstimator.Huber.Create(kg)
    elif kernel == "cauchy":
        m = gtsam.noiseModel.mEstimator.Cauchy.Create(kg)
    else:
        raise ValueError(f"unknown robust kernel {kernel!r}")
    return gtsam.noiseModel.Robust.Create(m, base)


def irls_weights(u: FloatArray, kernel: str, k: float) -> FloatArray:
    """Per-residual weights w(u) of whitened residuals u (Huber: min(1, k/|u|); Cauchy: 1/(1+(u/k)^2))."""
    a = np.abs(u)
    if kernel == "huber":
        return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))
    if kernel == "cauchy":
        return 1.0 / (1.0 + (a / k) ** 2)
    return np.ones_like(a)


def process_noise_covariance(process: ProcessNoise, dt_s: float) -> FloatArray:
    """Sigma_ww (12,12) per epoch in [t, theta, v_t, v_theta]: the IEKF's (georef_fg.estimators.state)."""
    from georef_fg.estimators.state import StateLayout, process_noise

    return process_noise(StateLayout(), process, dt_s, dt_s)


def initial_covariance(initial: InitialSigmas) -> FloatArray:
    """Sigma_xx,0 (12,12) diagonal in [t, theta, v_t, v_theta]."""
    return np.diag(np.array([initial.position_m] * 3 + [deg(initial.orientation_deg)] * 3
                            + [initial.velocity_mps] * 3 + [deg(initial.angular_velocity_degps)] * 3) ** 2)


# ---------------------------------------------------------------------------------------------------------------
# values

def pose_value(pose: Pose) -> gtsam.Pose3:
    from georef_fg.conventions import to_gtsam_pose

    return to_gtsam_pose(pose.t, pose.theta)


def plane_value(plane: Plane) -> gtsam.OrientedPlane3:
    """Project plane (n . x - d = 0) -> OrientedPlane3 (n, -d)."""
    return gtsam.OrientedPlane3(gtsam.Unit3(np.asarray(plane.n, dtype=float)), -float(plane.d))


def plane_from_value(p: gtsam.OrientedPlane3) -> Plane:
    return Plane(np.asarray(p.normal().point3(), dtype=float), -float(p.distance()))


# ---------------------------------------------------------------------------------------------------------------
# error functions (module level, data bound by functools.partial)

def _pose_rows(a: FloatArray, pb: FloatArray) -> FloatArray:
    """d(n . (R p + t))/d[omega, v] rows for a = R^T n (N,3), p (N,3) -> (N,6) = [p x a, a]."""
    J = np.empty((pb.shape[0], 6))
    px, py, pz = pb[:, 0], pb[:, 1], pb[:, 2]
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    J[:, 0] = py * az - pz * ay
    J[:, 1] = pz * ax - px * az
    J[:, 2] = px * ay - py * ax
    J[:, 3:6] = a
    return J


def _point_plane_error(pb: FloatArray, n: FloatArray, d: FloatArray, key: int,
                       robust: tuple[str, float, FloatArray] | None,
                       this: gtsam.CustomFactor, values: gtsam.Values, H) -> FloatArray:
    T = values.atPose3(key)
    R = T.rotation().matrix()
    a = n @ R                                   # rows R^T n_i
    e = (pb * a).sum(axis=1) + (n @ T.translation() - d)
    J = _pose_rows(a, pb) if H is not None else None
    if robust is not None:                      # per-residual IRLS: weights from the current residuals
        kernel, k, sigma = robust
        sw = np.sqrt(irls_weights(e / sigma, kernel, k))
        e = e * sw
        if J is not None:
            J = J * sw[:, None]
    if H is not None:
        H[0] = J
    return e


def _coplanarity_error(pb: FloatArray, kx: int, kp: int, this, values: gtsam.Values, H) -> FloatArray:
    T = values.atPose3(kx)
    pl = values.atOrientedPlane3(kp)
    u = pl.normal()
    n = u.point3()
    R = T.rotation().matrix()
    t = T.translation()
    pw = pb @ R.T + t
    e = pw @ n + pl.distance()
    if H is not None:
        H[0] = _pose_rows(np.broadcast_to(R.T @ n, pb.shape), pb)
        H[1] = np.hstack([pw @ u.basis(), np.ones((pb.shape[0], 1))])
    return e


def _plane_relation_error(U: FloatArray, kp: int, this, values: gtsam.Values, H) -> FloatArray:
    u = values.atOrientedPlane3(kp).normal()
    e = U @ u.point3()
    if H is not None:
        H[0] = np.hstack([U @ u.basis(), np.zeros((U.shape[0], 1))])
    return e


def _wrap1(a: float) -> float:
    return (a + math.pi) % _TWO_PI - math.pi


def _rate_rows(R: FloatArray, th: tuple[float, float, float]) -> FloatArray:
    """E(theta)^-1 R (3,3) for the rotation R with Euler angles th (tangent.inverse_rate_matrix(th) @ R)."""
    return inverse_rate_matrix(th) @ R


def _euler_pose_prior_error(t_obs: FloatArray, theta_obs: FloatArray, key: int, this, values: gtsam.Values,
                            H) -> FloatArray:
    M = values.atPose3(key).matrix()
    if _KERNELS:
        e, J = _fk.euler_prior_rows(M, t_obs, theta_obs)
        if H is not None:
            H[0] = J
        return e
    R = M[0:3, 0:3]
    th = euler_from_matrix(R)
    e = np.empty(6)
    e[0:3] = M[0:3, 3] - t_obs
    e[3] = _wrap1(th[0] - theta_obs[0])
    e[4] = _wrap1(th[1] - theta_obs[1])
    e[5] = _wrap1(th[2] - theta_obs[2])
    if H is not None:
        J = np.zeros((6, 6))
        J[0:3, 3:6] = R
        J[3:6, 0:3] = _rate_rows(R, th)
        H[0] = J
    return e


def _constant_velocity_error(dt: float, kx0: int, kv0: int, kx1: int, kv1: int, Hv0: FloatArray, Hv1: FloatArray,
                             this, values: gtsam.Values, H) -> FloatArray:
    M0, M1 = values.atPose3(kx0).matrix(), values.atPose3(kx1).matrix()
    v0, v1 = values.atVector(kv0), values.atVector(kv1)
    if _KERNELS:
        e, Hx0, Hx1 = _fk.constant_velocity_rows(M0, M1, v0, v1, dt)
        if H is not None:
            H[0], H[1], H[2], H[3] = Hx0, Hv0, Hx1, Hv1
        return e
    R0, R1 = M0[0:3, 0:3], M1[0:3, 0:3]
    th0, th1 = euler_from_matrix(R0), euler_from_matrix(R1)
    e = np.empty(12)
    e[0:3] = M1[0:3, 3] - M0[0:3, 3] - dt * v0[0:3]
    e[3] = _wrap1(th1[0] - th0[0] - dt * v0[3])
    e[4] = _wrap1(th1[1] - th0[1] - dt * v0[4])
    e[5] = _wrap1(th1[2] - th0[2] - dt * v0[5])
    e[6:12] = v1 - v0
    if H is not None:
        Hx0 = np.zeros((12, 6))
        Hx0[0:3, 3:6] = -R0
        Hx0[3:6, 0:3] = -_rate_rows(R0, th0)
        Hx1 = np.zeros((12, 6))
        Hx1[0:3, 3:6] = R1
        Hx1[3:6, 0:3] = _rate_rows(R1, th1)
        H[0], H[1], H[2], H[3] = Hx0, Hv0, Hx1, Hv1
    return e


# ---------------------------------------------------------------------------------------------------------------
# compressed point groups (sufficient statistics; see point_plane_group_factor)

#: d vec(R Exp(omega)) / d omega = -blockdiag(R, R, R) @ _SKEW_E (9,3): column j of R moves by -R [e_j]x omega
_SKEW_E = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0],
                    [0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0],
                    [0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])

_UNIT: dict[int, gtsam.noiseModel.Base] = {}


def unit_noise(dim: int) -> gtsam.noiseModel.Base:
    m = _UNIT.get(dim)
    if m is None:
        m = _UNIT[dim] = gtsam.noiseModel.Unit.Create(dim)
    return m


def _qr_r(A: FloatArray) -> FloatArray:
    """R (min(N, n), n) of the QR decomposition of A (N, n) (LAPACK dgeqrf; numpy.linalg.qr(A, "r"))."""
    N, n = A.shape
    if N == 0:
        return np.zeros((0, n))
    qr, _, _, info = _lapack.dgeqrf(np.asfortranarray(A), overwrite_a=1)
    if info != 0:                                 # pragma: no cover - only for invalid arguments
        return np.linalg.qr(A, mode="r")
    return np.triu(qr[:min(N, n)])


def point_plane_sufficient_rows(points_b: FloatArray, normals: FloatArray, offsets: FloatArray,
                                sigma_m: FloatArray) -> FloatArray:
    """[L | c] (r, 13), r <= 13, upper triangular, with

        sum_i ((n_i . (R p_i + t) - d_i) / sigma_i)^2 = |L v - c|^2 for every pose,  v = [vec(R), t] (12,)

    (vec column-major: n . R p = sum_j p_j n . R e_j). Rows a_i = [p_i0 n_i, p_i1 n_i, p_i2 n_i, n_i, d_i] / sigma_i
    are reduced to the Cholesky factor of their Gram matrix (factor_kernels.gram_root: |[L|c] x|^2 = |A x|^2 for
    every x; rows of zero pivots dropped, so rank-deficient groups give fewer rows), so the cost, its gradient and
    its Gauss-Newton Hessian are those of the N rows - exactly what gtsam's Cholesky elimination forms from them
    (A^T A). The last column carries the part of d that no pose can explain (a constant row, zero Jacobian).
    :func:`_qr_r` (QR of the N rows) gives the same rows up to signs; tests compare both."""
    A = _fk.sufficient_matrix(points_b, normals, offsets, 1.0 / np.asarray(sigma_m, dtype=float))
    return _fk.gram_root(A)


def _point_plane_group_error(L9: FloatArray, L3: FloatArray, c: FloatArray, key: int,
                             this: gtsam.CustomFactor, values: gtsam.Values, H) -> FloatArray:
    M = values.atPose3(key).matrix()
    if _KERNELS:
        e, J = _fk.point_plane_group_rows(M, L9, L3, c)
        if H is not None:
            H[0] = J
        return e
    R = M[0:3, 0:3]
    e = L9 @ M[0:3, 0:3].T.ravel() + L3 @ M[0:3, 3] - c
    if H is not None:
        r = c.shape[0]
        J = np.empty((r, 6))
        J[:, 0:3] = -((L9.reshape(r, 3, 3) @ R).reshape(r, 9) @ _SKEW_E)
        J[:, 3:6] = L3 @ R
        H[0] = J
    return e


def coplanarity_sufficient_rows(points_b: FloatArray, sigma_m: FloatArray) -> FloatArray:
    """S (r, 4), r <= 4, upper triangular, with sum_i ((n . (R p_i + t) + g) / sigma_i)^2 = |S z|^2,
    z = [R^T n, n . t + g] (4,): e_i = [p_i, 1] . z / sigma_i, reduced as in point_plane_sufficient_rows."""
    pb = np.asarray(points_b, dtype=float)
    w = 1.0 / np.asarray(sigma_m, dtype=float)
    A = np.empty((pb.shape[0], 4))
    A[:, 0:3] = pb * w[:, None]
    A[:, 3] = w
    return _fk.gram_root(A)


def _coplanarity_group_error(S: FloatArray, kx: int, kp: int, this, values: gtsam.Values, H) -> FloatArray:
    M = values.atPose3(kx).matrix()
    R, t = M[0:3, 0:3], M[0:3, 3]
    pl = values.atOrientedPlane3(kp)
    un = pl.normal()
    n = un.point3()
    z = np.empty(4)
    z[0:3] = n @ R                                     # u = R^T n
    z[3] = n @ t + pl.distance()
    e = S @ z
    if H is not None:
        u = z[0:3]
        Dx = np.zeros((4, 6))                          # d z / d [omega, v]: du = [u]x omega, ds = u . v
        Dx[0, 1], Dx[0, 2] = -u[2], u[1]
        Dx[1, 0], Dx[1, 2] = u[2], -u[0]
        Dx[2, 0], Dx[2, 1] = -u[1], u[0]
        Dx[3, 3:6] = u
        B = un.basis()
        Dp = np.zeros((4, 3))                          # d z / d [delta (2), delta_distance]
        Dp[0:3, 0:2] = R.T @ B
        Dp[3, 0:2] = t @ B
        Dp[3, 2] = 1.0
        H[0] = S @ Dx
        H[1] = S @ Dp
    return e


# ---------------------------------------------------------------------------------------------------------------
# factor constructors

def point_plane_factor(key: int, points_b: FloatArray, normals: FloatArray, offsets: FloatArray,
                       sigma_m: FloatArray, kernel: str = "none", k: float = 1.345,
                       per_residual: bool = False) -> gtsam.CustomFactor:
    """Points on known planes: e_i = n_i . (R p_b,i + t) - d_i, sigma_i, one factor on X(k) for the group.

    points_b (N,3) body m; normals (N,3) world unit; offsets (N,) m; sigma_m (N,) m. `kernel` "huber"/"cauchy":
    on the whole group (threshold k sqrt(N), see :func:`robust_noise`) or, with per_residual=True, as IRLS
    weights per residual.
    """
    pb = np.ascontiguousarray(points_b, dtype=float)
    n = np.ascontiguousarray(normals, dtype=float)
    d = np.ascontiguousarray(offsets, dtype=float)
    sig = np.asarray(sigma_m, dtype=float)
    noise = diagonal_noise(sig)
    robust = None
    if kernel != "none":
        if per_residual:
            robust = (kernel, float(k), sig)
        else:
            noise = robust_noise(noise, kernel, k, pb.shape[0])
    return gtsam.CustomFactor(noise, [key], partial(_point_plane_error, pb, n, d, key, robust))


def coplanarity_factor(pose_key: int, plane_key: int, points_b: FloatArray, sigma_m: FloatArray,
                       kernel: str = "none", k: float = 1.345) -> gtsam.CustomFactor:
    """Points of a constraint facade on its plane variable: e_i = n . (R p_b,i + t) + g, on (X(k), P(c))."""
    pb = np.ascontiguousarray(points_b, dtype=float)
    noise = robust_noise(diagonal_noise(sigma_m), kernel, k, pb.shape[0])
    return gtsam.CustomFactor(noise, [pose_key, plane_key], partial(_coplanarity_error, pb, pose_key, plane_key))


def point_plane_group_factor(key: int, points_b: FloatArray, normals: FloatArray, offsets: FloatArray,
                             sigma_m: FloatArray, kernel: str = "none", k: float = 1.345) -> gtsam.CustomFactor:
    """The group of :func:`point_plane_factor` (same cost, gradient, Gauss-Newton Hessian, error; the group-robust
    kernel acts on the same whitened norm with the same threshold k sqrt(N)) in at most 13 rows instead of N:
    e = L vec([R, t]) - c (:func:`point_plane_sufficient_rows`), pre-whitened (unit noise). Jacobian w.r.t. the
    Pose3 tangent: d vec(R) = -blockdiag(R, R, R) [e_j]x omega, dt = R v. Not for per-residual reweighting."""
    Lc = point_plane_sufficient_rows(points_b, normals, offsets, sigma_m)
    r = Lc.shape[0]
    noise = robust_noise(unit_noise(r), kernel, k, int(np.asarray(points_b).shape[0]))
    return gtsam.CustomFactor(noise, [key], partial(_point_plane_group_error, np.ascontiguousarray(Lc[:, 0:9]),
                                                    np.ascontiguousarray(Lc[:, 9:12]),
                                                    np.ascontiguousarray(Lc[:, 12]), key))


def coplanarity_group_factor(pose_key: int, plane_key: int, points_b: FloatArray, sigma_m: FloatArray,
                             kernel: str = "none", k: float = 1.345) -> gtsam.CustomFactor:
    """:func:`coplanarity_factor` (same cost, gradient, Gauss-Newton Hessian; robust kernel on the same norm and
    threshold) in at most 4 rows: e = S [R^T n, n . t + g] (:func:`coplanarity_sufficient_rows`), unit noise."""
    S = coplanarity_sufficient_rows(points_b, sigma_m)
    noise = robust_noise(unit_noise(S.shape[0]), kernel, k, int(np.asarray(points_b).shape[0]))
    return gtsam.CustomFactor(noise, [pose_key, plane_key],
                              partial(_coplanarity_group_error, np.ascontiguousarray(S), pose_key, plane_key))


def plane_relation_factor(plane_key: int, relation: str, reference_normal: FloatArray | None = None,
                          sigma: float = RELATION_SIGMA) -> gtsam.CustomFactor:
    """Geometric relation of a plane variable (thesis g2), as near-perfect measurement rows.

    "vertical": n_z = 0; "orthogonal": n . n_ref = 0; "parallel": n x n_ref = 0 (two rows, the components of n
    orthogonal to n_ref).
    """
    if relation == "vertical":
        U = np.array([[0.0, 0.0, 1.0]])
    else:
        if reference_normal is None:
            raise ValueError(f"relation {relation!r} needs a reference normal")
        r = np.asarray(reference_normal, dtype=float)
        r = r / np.linalg.norm(r)
        if relation == "orthogonal":
            U = r[None, :]
        elif relation == "parallel":
            _, _, Vt = np.linalg.svd(r[None, :])
            U = Vt[1:3]
        else:
            raise ValueError(f"unknown plane relation {relation!r}")
    noise = gtsam.noiseModel.Isotropic.Sigma(U.shape[0], float(sigma))
    return gtsam.CustomFactor(noise, [plane_key], partial(_plane_relation_error, np.ascontiguousarray(U), plane_key))


def _plane_prior_error(B0: FloatArray, n0: FloatArray, g0: float, kp: int, this, values: gtsam.Values,
                       H) -> FloatArray:
    pl = values.atOrientedPlane3(kp)
    u = pl.normal()
    e = np.empty(3)
    e[0:2] = B0.T @ (u.point3() - n0)
    e[2] = pl.distance() - g0
    if H is not None:
        J = np.zeros((3, 3))
        J[0:2, 0:2] = B0.T @ u.basis()
        J[2, 2] = 1.0
        H[0] = J
    return e


def plane_prior_factor(plane_key: int, plane: Plane, sigma_normal_rad: float, sigma_d_m: float):
    """Weak prior (gauge) on a plane variable: e = [B0^T (n - n0), g - g0] (B0 the Unit3 basis at the prior
    normal n0, g = -d), sigmas [normal (2) rad, distance m]."""
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_normal_rad, sigma_normal_rad, sigma_d_m]))
    v = plane_value(plane)
    u = v.normal()
    return gtsam.CustomFactor(noise, [plane_key], partial(_plane_prior_error, np.asarray(u.basis()).copy(),
                                                          np.asarray(u.point3()).copy(), float(v.distance()),
                                                          plane_key))


def euler_pose_prior_factor(key: int, t: FloatArray, theta: FloatArray, sigmas: FloatArray,
                            kernel: str = "none", k: float = 1.345) -> gtsam.CustomFactor:
    """Pose information as in the thesis (Eq. 5.16): e = [t - t_obs, wrap(theta(R) - theta_obs)], sigmas (6,)
    in [m x3, rad x3] (or a full 6x6 covariance). Its linearisation equals PriorFactorPose3 with the covariance
    mapped to the tangent (:func:`tangent_pose_prior_factor`). `kernel`: optional Huber/Cauchy on the 6 rows."""
    s = np.asarray(sigmas, dtype=float)
    noise = gtsam.noiseModel.Gaussian.Covariance(s) if s.ndim == 2 else diagonal_noise(s)
    noise = robust_noise(noise, kernel, k, 6)
    return gtsam.CustomFactor(noise, [key], partial(_euler_pose_prior_error, np.asarray(t, dtype=float).copy(),
                                                    np.asarray(theta, dtype=float).copy(), key))


def tangent_pose_prior_factor(key: int, t: FloatArray, theta: FloatArray, cov_euler: FloatArray):
    """gtsam.PriorFactorPose3 with the [t, theta] covariance mapped to the Pose3 tangent at the observation."""
    from georef_fg.conventions import to_gtsam_pose

    cov = euler_cov_to_tangent(np.asarray(cov_euler, dtype=float), np.asarray(theta, dtype=float))
    return gtsam.PriorFactorPose3(key, to_gtsam_pose(t, theta), gtsam.noiseModel.Gaussian.Covariance(cov))


def constant_velocity_parts(dt_s: float, cov_ww: FloatArray) -> tuple[gtsam.noiseModel.Base, FloatArray,
                                                                       FloatArray]:
    """(noise model of Sigma_ww, d e / d V(k-1), d e / d V(k)) of a constant-velocity step (constant per dt;
    the builder caches them)."""
    C = np.asarray(cov_ww, dtype=float)
    if np.count_nonzero(C - np.diag(np.diagonal(C))) == 0:
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(np.diagonal(C)))
    else:
        noise = gtsam.noiseModel.Gaussian.Covariance(C)
    Hv0 = np.zeros((12, 6))
    Hv0[0:6, 0:6] = -float(dt_s) * np.eye(6)
    Hv0[6:12, 0:6] = -np.eye(6)
    Hv1 = np.zeros((12, 6))
    Hv1[6:12, 0:6] = np.eye(6)
    return noise, Hv0, Hv1


def constant_velocity_factor(kx0: int, kv0: int, kx1: int, kv1: int, dt_s: float,
                             cov_ww: FloatArray, parts: tuple | None = None) -> gtsam.CustomFactor:
    """x_k - F x_{k-1} ~ N(0, Sigma_ww) in [t, theta, v_t, v_theta] (thesis Eq. 5.10a), on (X, V, X', V').
    parts: constant_velocity_parts(dt_s, cov_ww), if already made."""
    noise, Hv0, Hv1 = constant_velocity_parts(dt_s, cov_ww) if parts is None else parts
    return gtsam.CustomFactor(noise, [kx0, kv0, kx1, kv1],
                              partial(_constant_velocity_error, float(dt_s), kx0, kv0, kx1, kv1, Hv0, Hv1))


def velocity_prior_factor(key: int, velocity: FloatArray, sigmas: FloatArray):
    """Prior on V(k) = [v_t, v_theta] with sigmas (6,) [m/s x3, rad/s x3]."""
    return gtsam.PriorFactorVector(key, np.asarray(velocity, dtype=float),
                                   gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=float)))


# ---------------------------------------------------------------------------------------------------------------
# constant-velocity prediction (values and covariance), the same F as the factor

def pose_from_euler(t: FloatArray, theta) -> gtsam.Pose3:
    """Pose3 from (t, theta): Rot3.Ypr(kappa, phi, omega) = Rz Ry Rx, exactly orthonormal (no SVD needed)."""
    return gtsam.Pose3(gtsam.Rot3.Ypr(float(theta[2]), float(theta[1]), float(theta[0])), np.asarray(t, dtype=float))


def predict_state(pose: gtsam.Pose3, velocity: FloatArray, dt_s: float) -> tuple[gtsam.Pose3, FloatArray]:
    """x_k^- = F x_{k-1}: t + dt v_t, theta + dt v_theta (Euler), velocity unchanged."""
    v = np.asarray(velocity, dtype=float)
    th = np.asarray(euler_from_matrix(pose.rotation().matrix()))
    return pose_from_euler(pose.translation() + dt_s * v[0:3], th + dt_s * v[3:6]), v.copy()


def transition_matrix(dt_s: float) -> FloatArray:
    """F (12,12) of the constant-velocity model in [t, theta, v_t, v_theta]."""
    F = np.eye(12)
    F[0:6, 6:12] = dt_s * np.eye(6)
    return F


def group_rows(plane_index: np.ndarray, n_groups: int) -> list[np.ndarray]:
    """Row indices of each group (stable), from a group index per row."""
    order = np.argsort(plane_index, kind="stable")
    bounds = np.searchsorted(plane_index[order], np.arange(n_groups + 1))
    return [order[bounds[g]:bounds[g + 1]] for g in range(n_groups)]


def as_keys(keys: Sequence[int]) -> list[int]:
    return [int(k) for k in keys]
