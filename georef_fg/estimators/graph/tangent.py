"""The Pose3 tangent vs. the thesis's Euler-angle state: Jacobians and covariance transforms.

GTSAM's Pose3 retraction (4.3 default) is ``retract(T, xi) = T * Exp(xi)`` with ``xi = [omega_body (3), v_body (3)]``
(rad, m). To first order ``t(T Exp(xi)) = t + R v`` and ``R(T Exp(xi)) = R Exp(omega) = Exp(R omega) R``. The
thesis state is ``s = [t (3) world m, theta (3) Euler rad]`` and ``R(theta + d) ~= Exp(E(theta) d) R(theta)``
(``E`` = georef_fg.conventions.world_angular_rate_matrix), hence

    ds = J xi,   J = [[0, R], [E^-1 R, 0]]   (rows [t, theta], columns [omega, v])
    J^-1 = [[0, R^T E], [R^T, 0]]             (rows [omega, v], columns [t, theta])

so a covariance transforms as ``Sigma_s = J Sigma_xi J^T`` and ``Sigma_xi = J^-1 Sigma_s J^-T``.
"""
from __future__ import annotations

import math

import numpy as np

from georef_fg.conventions import FloatArray


def euler_from_matrix(R: FloatArray) -> tuple[float, float, float]:
    """(omega, phi, kappa) rad of one rotation matrix (scalar fast path of conventions.matrix_to_euler)."""
    s = -R[2, 0]
    phi = math.asin(1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))
    return math.atan2(R[2, 1], R[2, 2]), phi, math.atan2(R[1, 0], R[0, 0])


def inverse_rate_matrix(theta: FloatArray | tuple[float, float, float]) -> FloatArray:
    """E(theta)^-1: world rotation vector -> Euler-angle change (closed form; singular at phi = +-90 deg)."""
    _, p, k = theta
    cp, sp, ck, sk = math.cos(p), math.sin(p), math.cos(k), math.sin(k)
    return np.array([[ck / cp, sk / cp, 0.0],
                     [-sk, ck, 0.0],
                     [sp * ck / cp, sp * sk / cp, 1.0]])


def euler_from_tangent_jacobian(R: FloatArray, theta: FloatArray) -> FloatArray:
    """J (6,6): [dt, dtheta] = J [omega_body, v_body] at the pose (R, theta(R))."""
    J = np.zeros((6, 6))
    J[0:3, 3:6] = R
    J[3:6, 0:3] = inverse_rate_matrix(theta) @ R
    return J


def tangent_from_euler_jacobian(R: FloatArray, theta: FloatArray) -> FloatArray:
    """J^-1 (6,6): [omega_body, v_body] = J^-1 [dt, dtheta]."""
    from georef_fg.conventions import world_angular_rate_matrix

    Ji = np.zeros((6, 6))
    Ji[0:3, 3:6] = R.T @ world_angular_rate_matrix(theta)
    Ji[3:6, 0:3] = R.T
    return Ji


def euler_cov_to_tangent(cov_s: FloatArray, theta: FloatArray) -> FloatArray:
    """6x6 covariance in [t world, theta Euler] -> Pose3 tangent [omega_body, v_body] at R(theta)."""
    from georef_fg.conventions import euler_to_matrix

    Ji = tangent_from_euler_jacobian(euler_to_matrix(theta), np.asarray(theta, dtype=float))
    C = Ji @ cov_s @ Ji.T
    return 0.5 * (C + C.T)


def tangent_cov_to_euler(cov_xi: FloatArray, R: FloatArray) -> FloatArray:
    """6x6 Pose3 tangent covariance [omega_body, v_body] at rotation R -> [t world, theta Euler]."""
    theta = np.array(euler_from_matrix(R))
    J = euler_from_tangent_jacobian(R, theta)
    C = J @ cov_xi @ J.T
    return 0.5 * (C + C.T)


def joint_tangent_cov_to_euler(cov12: FloatArray, R: FloatArray) -> FloatArray:
    """12x12 joint covariance of (X Pose3 tangent, V) -> [t, theta, v_t, v_theta] (V is already Euler-rate)."""
    theta = np.array(euler_from_matrix(R))
    J = np.eye(12)
    J[0:6, 0:6] = euler_from_tangent_jacobian(R, theta)
    C = J @ cov12 @ J.T
    return 0.5 * (C + C.T)
