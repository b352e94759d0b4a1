"""Frames, rotation order, units and the plane type: the only place they are defined.

Frames (see docs/conventions.md):
- world (WCS): local topocentric east-north-up frame at the project origin, metres. Models, DTMs,
  trajectories and references are converted into it once at load (georef_fg.crs) and results are
  given back in the project CRS.
- body (PCS): the platform frame, x forward, y left, z up, metres.
- scanner: one frame per scanner; calibration p_b = R_bs @ p_s + t_bs (boresight R_bs, lever arm t_bs).

Rotation body -> world: R(theta) = Rz(kappa) @ Ry(phi) @ Rx(omega), theta = (omega roll, phi pitch,
kappa yaw), radians internally, degrees only in files and reports. A world point is
p_w = t + R(theta) @ p_b.

Planes: Hesse normal form n . p - d = 0 with |n| = 1; signed distance of p is n . p - d.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Order of the 6-vector pose parameters used in every state, covariance and CSV: [t (3), theta (3)].
POSE_PARAMETER_NAMES = ("east", "north", "up", "omega", "phi", "kappa")


def wrap_angle(angle: ArrayLike) -> FloatArray | float:
    """Wrap angles (rad) into [-pi, pi)."""
    a = np.asarray(angle, dtype=float)
    w = (a + np.pi) % (2.0 * np.pi) - np.pi
    return float(w) if w.ndim == 0 else w


def rot_x(a: float) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> FloatArray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def euler_to_matrix(theta: ArrayLike) -> FloatArray:
    """R = Rz(kappa) Ry(phi) Rx(omega) for theta = (omega, phi, kappa) in rad; (3,) -> (3,3), (N,3) -> (N,3,3)."""
    th = np.asarray(theta, dtype=float)
    single = th.ndim == 1
    th = np.atleast_2d(th)
    o, p, k = th[:, 0], th[:, 1], th[:, 2]
    co, so, cp, sp, ck, sk = np.cos(o), np.sin(o), np.cos(p), np.sin(p), np.cos(k), np.sin(k)
    R = np.empty((th.shape[0], 3, 3))
    R[:, 0, 0] = ck * cp
    R[:, 0, 1] = ck * sp * so - sk * co
    R[:, 0, 2] = ck * sp * co + sk * so
    R[:, 1, 0] = sk * cp
    R[:, 1, 1] = sk * sp * so + ck * co
    R[:, 1, 2] = sk * sp * co - ck * so
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * so
    R[:, 2, 2] = cp * co
    return R[0] if single else R


def matrix_to_euler(R: ArrayLike) -> FloatArray:
    """Inverse of euler_to_matrix: (3,3) -> (omega, phi, kappa) rad, phi in [-pi/2, pi/2]; batched (N,3,3)."""
    M = np.asarray(R, dtype=float)
    single = M.ndim == 2
    M = M.reshape(-1, 3, 3)
    phi = -np.arcsin(np.clip(M[:, 2, 0], -1.0, 1.0))
    omega = np.arctan2(M[:, 2, 1], M[:, 2, 2])
    kappa = np.arctan2(M[:, 1, 0], M[:, 0, 0])
    out = np.stack([omega, phi, kappa], axis=1)
    return out[0] if single else out


def euler_rate_jacobians(theta: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Partial derivatives dR/domega, dR/dphi, dR/dkappa of R(theta), each (3,3)."""
    o, p, k = np.asarray(theta, dtype=float)
    Rx, Ry, Rz = rot_x(o), rot_y(p), rot_z(k)
    Gx = np.array([[0.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    Gy = np.array([[0.0, 0, 1], [0, 0, 0], [-1, 0, 0]])
    Gz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 0]])
    return Rz @ Ry @ Rx @ Gx, Rz @ Ry @ Gy @ Rx, Rz @ Gz @ Ry @ Rx


def world_angular_rate_matrix(theta: ArrayLike) -> FloatArray:
    """E(theta) with delta_w = E @ delta_theta: a small Euler change as a rotation vector in the world frame
    (R(theta + d) ~= Exp(E d) R(theta)). Used to map Euler covariances to/from the Pose3 tangent."""
    o, p, k = np.asarray(theta, dtype=float)
    ez = np.array([0.0, 0.0, 1.0])
    ey = rot_z(k) @ np.array([0.0, 1.0, 0.0])
    ex = rot_z(k) @ rot_y(p) @ np.array([1.0, 0.0, 0.0])
    return np.column_stack([ex, ey, ez])


# quaternions: Hamilton convention, scalar last (x, y, z, w) as in TUM files, w >= 0
def matrix_to_quaternion(R: ArrayLike) -> FloatArray:
    """(N,3,3) or (3,3) rotation matrices -> (N,4)/(4,) unit quaternions (x, y, z, w), w >= 0."""
    M = np.asarray(R, dtype=float)
    single = M.ndim == 2
    M = M.reshape(-1, 3, 3)
    tr = np.trace(M, axis1=1, axis2=2)
    cand = np.stack([tr, M[:, 0, 0], M[:, 1, 1], M[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((len(M), 4))
    for case in range(4):
        s = k == case
        if not s.any():
            continue
        m = M[s]
        if case == 0:
            r = np.sqrt(1.0 + tr[s]) * 2
            q[s] = np.column_stack([(m[:, 2, 1] - m[:, 1, 2]) / r, (m[:, 0, 2] - m[:, 2, 0]) / r,
                                    (m[:, 1, 0] - m[:, 0, 1]) / r, 0.25 * r])
        elif case == 1:
            r = np.sqrt(1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2]) * 2
            q[s] = np.column_stack([0.25 * r, (m[:, 0, 1] + m[:, 1, 0]) / r, (m[:, 0, 2] + m[:, 2, 0]) / r,
                                    (m[:, 2, 1] - m[:, 1, 2]) / r])
        elif case == 2:
            r = np.sqrt(1.0 + m[:, 1, 1] - m[:, 0, 0] - m[:, 2, 2]) * 2
            q[s] = np.column_stack([(m[:, 0, 1] + m[:, 1, 0]) / r, 0.25 * r, (m[:, 1, 2] + m[:, 2, 1]) / r,
                                    (m[:, 0, 2] - m[:, 2, 0]) / r])
        else:
            r = np.sqrt(1.0 + m[:, 2, 2] - m[:, 0, 0] - m[:, 1, 1]) * 2
            q[s] = np.column_stack([(m[:, 0, 2] + m[:, 2, 0]) / r, (m[:, 1, 2] + m[:, 2, 1]) / r, 0.25 * r,
                                    (m[:, 1, 0] - m[:, 0, 1]) / r])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, 3] < 0, -1.0, 1.0)[:, None]
    return q[0] if single else q


def quaternion_to_matrix(q: ArrayLike) -> FloatArray:
    """(N,4)/(4,) quaternions (x, y, z, w), normalised here -> (N,3,3)/(3,3)."""
    Q = np.asarray(q, dtype=float)
    single = Q.ndim == 1
    Q = Q.reshape(-1, 4)
    Q = Q / np.linalg.norm(Q, axis=1, keepdims=True)
    x, y, z, w = Q.T
    R = np.empty((len(Q), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R[0] if single else R


def orthonormalize(R: ArrayLike) -> FloatArray:
    """Closest rotation matrix (SVD, det +1). gtsam.Rot3 from a non-orthonormal matrix crashes: use this first."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=float))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def to_gtsam_pose(t: ArrayLike, theta: ArrayLike):
    """(t world m, theta rad) -> gtsam.Pose3 body -> world."""
    import gtsam

    return gtsam.Pose3(gtsam.Rot3(orthonormalize(euler_to_matrix(theta))), np.asarray(t, dtype=float))


def from_gtsam_pose(pose) -> tuple[FloatArray, FloatArray]:
    """gtsam.Pose3 body -> world -> (t world m (3,), theta rad (3,))."""
    return np.asarray(pose.translation(), dtype=float), matrix_to_euler(pose.rotation().matrix())


def skew(v: ArrayLike) -> FloatArray:
    x, y, z = np.asarray(v, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


@dataclass(frozen=True)
class Plane:
    """A plane n . p - d = 0 in the world frame, |n| = 1 (normalised on construction), d in metres."""

    n: FloatArray
    d: float

    def __post_init__(self) -> None:
        n = np.asarray(self.n, dtype=float).reshape(3)
        norm = float(np.linalg.norm(n))
        if not np.isfinite(norm) or norm < 1e-12:
            raise ValueError("plane normal must be finite and non-zero")
        object.__setattr__(self, "n", n / norm)
        object.__setattr__(self, "d", float(self.d) / norm)

    def signed_distance(self, points: ArrayLike) -> FloatArray:
        """(N,3) world points -> (N,) signed distances, metres."""
        return np.asarray(points, dtype=float) @ self.n - self.d

    def flipped(self) -> "Plane":
        return Plane(-self.n, -self.d)

    @staticmethod
    def fit(points: ArrayLike) -> tuple["Plane", float]:
        """Least-squares plane through (N>=3, 3) points; returns (plane, RMS residual m)."""
        P = np.asarray(points, dtype=float)
        c = P.mean(axis=0)
        _, s, Vt = np.linalg.svd(P - c, full_matrices=False)
        n = Vt[-1]
        rms = float(s[-1] / np.sqrt(len(P))) if len(P) else 0.0
        return Plane(n, float(n @ c)), rms


@dataclass(frozen=True)
class Pose:
    """Body -> world pose: position t (3,) m in world ENU, Euler angles theta (3,) rad (omega, phi, kappa)."""

    t: FloatArray
    theta: FloatArray

    @property
    def R(self) -> FloatArray:
        return euler_to_matrix(self.theta)

    def transform(self, points_b: ArrayLike) -> FloatArray:
        """(N,3) body points -> (N,3) world points."""
        return np.asarray(points_b, dtype=float) @ self.R.T + self.t
