"""The named state layout of the thesis filters (LKF, IEKF) and the constant-velocity system model.

State x = [t (3), theta (3), v_t (3), v_theta (3), (n_c (3), d_c (1)) per constraint facade c]
(thesis Eq. 5.8): t world ENU position of the body origin (m), theta = (omega, phi, kappa) Euler angles of
R(theta) body -> world (rad), v_t (m/s), v_theta (rad/s), constraint planes n_c . p - d_c = 0 in the world frame.
Every slice of the state is taken through a `StateLayout` accessor, never by literal indices.

System model (thesis Eq. 5.10a): t_k = t_{k-1} + dtau v_t, theta_k = theta_{k-1} + dtau v_theta, velocities
and planes constant; process noise Sigma_ww per Table 5.2 (`ProcessNoise`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from georef_fg.config import InitialSigmas, ProcessNoise, deg
from georef_fg.conventions import FloatArray, Pose, wrap_angle
from georef_fg.estimators.base import InitialState

#: size of the kinematic (pose + velocity) part of the state
KINEMATIC_DIM = 12
#: parameters per constraint plane: n (3), d (1)
PLANE_DIM = 4


@dataclass(frozen=True)
class StateLayout:
    """Named slices of the state vector. `plane_ids`: constraint facades in the order they were appended."""

    plane_ids: tuple[str, ...] = ()

    pos = slice(0, 3)
    rot = slice(3, 6)
    vel = slice(6, 9)
    angvel = slice(9, 12)
    pose = slice(0, 6)
    kinematic = slice(0, KINEMATIC_DIM)

    @property
    def dim(self) -> int:
        return KINEMATIC_DIM + PLANE_DIM * len(self.plane_ids)

    @property
    def n_planes(self) -> int:
        return len(self.plane_ids)

    def plane(self, c: int) -> slice:
        """[n_c (3), d_c] of the c-th constraint plane."""
        if not 0 <= c < len(self.plane_ids):
            raise IndexError(f"no constraint plane {c} (have {len(self.plane_ids)})")
        s = KINEMATIC_DIM + PLANE_DIM * c
        return slice(s, s + PLANE_DIM)

    def normal(self, c: int) -> slice:
        s = self.plane(c).start
        return slice(s, s + 3)

    def offset(self, c: int) -> int:
        return self.plane(c).start + 3

    def plane_index(self, plane_id: str) -> int:
        return self.plane_ids.index(plane_id)

    def has_plane(self, plane_id: str) -> bool:
        return plane_id in self.plane_ids

    def with_plane(self, plane_id: str) -> "StateLayout":
        """A layout with one more constraint plane appended at the end."""
        if plane_id in self.plane_ids:
            raise ValueError(f"plane {plane_id!r} already in the state")
        return StateLayout(self.plane_ids + (plane_id,))

    def angle_mask(self) -> np.ndarray:
        """(dim,) bool, True for the Euler-angle components (the ones to wrap)."""
        m = np.zeros(self.dim, dtype=bool)
        m[self.rot] = True
        return m


# ---------------------------------------------------------------------------------------------- system model

def transition_matrix(layout: StateLayout, dt_s: float) -> FloatArray:
    """F(dtau): (dim, dim) constant-velocity transition; planes are constant."""
    F = np.eye(layout.dim)
    F[layout.pos, layout.vel] = dt_s * np.eye(3)
    F[layout.rot, layout.angvel] = dt_s * np.eye(3)
    return F


def process_noise(layout: StateLayout, cfg: ProcessNoise, dt_s: float, nominal_dt_s: float | None = None
                  ) -> FloatArray:
    """Sigma_ww: (dim, dim) process noise of one prediction over dt_s (SI units, rad).

    form "diagonal" [thesis, Table 5.2]: the table's sigmas are per epoch at the nominal rate, so
    Q = diag(sigma_t^2, sigma_theta^2, sigma_v^2, sigma_vtheta^2, sigma_plane^2) * (dt_s / nominal_dt_s)
    (the factor is 1 at the nominal rate and scales a gap of several epochs like a random walk).
    form "white_acceleration" [choice]: continuous white acceleration with spectral density
    q = sigma_v^2 / nominal_dt_s per axis (so the velocity random walk per nominal epoch is sigma_v), discretised
    exactly: [[q dt^3/3, q dt^2/2], [q dt^2/2, q dt]] for (t, v_t) and likewise (theta, v_theta) with
    sigma_vtheta; the position/orientation sigmas of the table are not used in this form.
    Planes: sigma_plane^2 per nominal epoch on n_c and d_c (the table's 1e-5 as a standard deviation).
    """
    nominal = dt_s if nominal_dt_s is None else nominal_dt_s
    scale = dt_s / nominal
    diag = np.empty(layout.dim)
    sv, svt = cfg.velocity_mps, deg(cfg.angular_velocity_degps)
    diag[layout.vel] = sv**2 * scale
    diag[layout.angvel] = svt**2 * scale
    diag[KINEMATIC_DIM:] = cfg.plane**2 * scale
    if cfg.form == "diagonal":
        diag[layout.pos] = cfg.position_m**2 * scale
        diag[layout.rot] = deg(cfg.orientation_deg) ** 2 * scale
        return np.diag(diag)
    qt, qr = sv**2 / nominal, svt**2 / nominal
    diag[layout.pos] = qt * dt_s**3 / 3.0
    diag[layout.rot] = qr * dt_s**3 / 3.0
    Q = np.diag(diag)
    Q[layout.pos, layout.vel] = Q[layout.vel, layout.pos] = qt * dt_s**2 / 2.0 * np.eye(3)
    Q[layout.rot, layout.angvel] = Q[layout.angvel, layout.rot] = qr * dt_s**2 / 2.0 * np.eye(3)
    return Q


def initial_state(layout: StateLayout, initial: InitialState) -> FloatArray:
    """x_0 (dim,) from the given pose and velocities (planes, if any, are zero: they are set when first seen)."""
    x = np.zeros(layout.dim)
    x[layout.pos] = np.asarray(initial.pose.t, dtype=float)
    x[layout.rot] = wrap_angle(np.asarray(initial.pose.theta, dtype=float))
    x[layout.vel] = np.asarray(initial.velocity_mps, dtype=float)
    x[layout.angvel] = np.asarray(initial.angular_velocity_radps, dtype=float)
    return x


def initial_covariance(layout: StateLayout, cfg: InitialSigmas) -> FloatArray:
    """Sigma_xx,0 (12, 12) diagonal from Table 5.2 sigmas (degrees in the config -> radians)."""
    if layout.n_planes:
        raise ValueError("the initial covariance covers the kinematic state only")
    d = np.empty(KINEMATIC_DIM)
    d[layout.pos] = cfg.position_m**2
    d[layout.rot] = deg(cfg.orientation_deg) ** 2
    d[layout.vel] = cfg.velocity_mps**2
    d[layout.angvel] = deg(cfg.angular_velocity_degps) ** 2
    return np.diag(d)


def effective_dt(t_prev: float, t_now: float, nominal_dt_s: float) -> float:
    """The prediction interval: the nominal dt when the epoch spacing matches it (to 1e-6 relative), else the
    actual spacing (gaps in the epoch stream)."""
    dt = float(t_now) - float(t_prev)
    if not math.isfinite(dt) or dt <= 0.0 or abs(dt - nominal_dt_s) <= 1e-6 * nominal_dt_s:
        return float(nominal_dt_s)
    return dt


class SystemModel:
    """Caches F and Q per (layout dim, dt) so that a run with a regular rate builds them once."""

    def __init__(self, cfg: ProcessNoise, nominal_dt_s: float) -> None:
        if not nominal_dt_s > 0:
            raise ValueError("the epoch interval dt_s must be positive")
        self.cfg = cfg
        self.nominal_dt_s = float(nominal_dt_s)
        self._cache: dict[tuple[int, float], tuple[FloatArray, FloatArray]] = {}

    def matrices(self, layout: StateLayout, dt_s: float) -> tuple[FloatArray, FloatArray]:
        key = (layout.dim, dt_s)
        hit = self._cache.get(key)
        if hit is None:
            hit = (transition_matrix(layout, dt_s), process_noise(layout, self.cfg, dt_s, self.nominal_dt_s))
            self._cache[key] = hit
        return hit

    def predict(self, layout: StateLayout, x: FloatArray, P: FloatArray, dt_s: float
                ) -> tuple[FloatArray, FloatArray]:
        """x^- = F x, P^- = F P F^T + Q (theta wrapped; P^- symmetric up to rounding, the updates symmetrise)."""
        F, Q = self.matrices(layout, dt_s)
        xp = F @ x
        xp[layout.rot] = wrap_fast(xp[layout.rot])
        return xp, F @ P @ F.T + Q


# ---------------------------------------------------------------------------------------------- helpers

_TAU = 2.0 * math.pi


def wrap_fast(a: FloatArray) -> FloatArray:
    """Angles (rad) into [-pi, pi), arrays only (conventions.wrap_angle without its scalar handling)."""
    return np.remainder(a + math.pi, _TAU) - math.pi


def pose_of(layout: StateLayout, x: FloatArray) -> Pose:
    """The Pose (t, theta) held in a state vector (copies)."""
    return Pose(x[layout.pos].copy(), x[layout.rot].copy())


def pose_residual(z_t: FloatArray, z_theta: FloatArray, t: FloatArray, theta: FloatArray) -> FloatArray:
    """(6,) residual z - [t, theta] of a pose observation with the angle part wrapped into [-pi, pi)."""
    r = np.empty(6)
    r[:3] = np.asarray(z_t, dtype=float) - t
    r[3:] = wrap_angle(np.asarray(z_theta, dtype=float) - theta)
    return r


def pose_observation_matrix(layout: StateLayout) -> FloatArray:
    """H (6, dim) of the explicit pose observation z = [t, theta] + e (thesis Eq. 5.16)."""
    H = np.zeros((6, layout.dim))
    H[0:3, layout.pos] = np.eye(3)
    H[3:6, layout.rot] = np.eye(3)
    return H


def grow(layout: StateLayout, x: FloatArray, P: FloatArray, plane_id: str, x_plane: FloatArray,
         cross: FloatArray, cov_plane: FloatArray) -> tuple[StateLayout, FloatArray, FloatArray]:
    """Append a constraint plane: x_plane (4,), cross = Cov(plane, x_old) (4, dim_old), cov_plane (4, 4)."""
    new = layout.with_plane(plane_id)
    xn = np.concatenate([x, np.asarray(x_plane, dtype=float)])
    Pn = np.zeros((new.dim, new.dim))
    d = layout.dim
    Pn[:d, :d] = P
    Pn[d:, :d] = cross
    Pn[:d, d:] = cross.T
    Pn[d:, d:] = 0.5 * (cov_plane + cov_plane.T)
    return new, xn, Pn
