"""Time alignment of estimates to a reference: the laser tracker's reflector (CCR) and, in simulation, the truth.

All positions in the world frame (local ENU, metres), angles in radians, times in seconds.
The reference is interpolated linearly to the epoch times; epochs outside its time span (or inside a gap of
the reference longer than `max_gap_s`) are excluded from the evaluation (mask False).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from georef_fg.conventions import FloatArray, euler_rate_jacobians, euler_to_matrix, wrap_angle


@dataclass(frozen=True)
class Reference:
    """A 3-DoF reference track: times_s (M,) increasing; xyz (M,3) world m; lever_arm_b (3,) body m (the CCR)."""

    times_s: FloatArray
    xyz: FloatArray
    lever_arm_b: FloatArray

    @staticmethod
    def from_track(track) -> "Reference":
        """From an io.dataset.ReferenceTrack (or anything with times_s, xyz, lever_arm_b)."""
        t = np.asarray(track.times_s, float)
        order = np.argsort(t, kind="stable")
        return Reference(t[order], np.asarray(track.xyz, float)[order],
                         np.asarray(track.lever_arm_b, float).reshape(3))


@dataclass(frozen=True)
class Truth:
    """A 6-DoF true trajectory (simulation): times_s (K,), t (K,3) world m, theta (K,3) rad."""

    times_s: FloatArray
    t: FloatArray
    theta: FloatArray

    @staticmethod
    def from_track(track) -> "Truth":
        return Truth(np.asarray(track.times_s, float), np.asarray(track.t, float),
                     np.asarray(track.theta, float))


def reflector_positions(positions: FloatArray, euler_rad: FloatArray, lever_arm_b: FloatArray) -> FloatArray:
    """p_ccr = t + R(theta) l for every epoch: (K,3), (K,3), (3,) -> (K,3) world m."""
    R = euler_to_matrix(np.asarray(euler_rad, float).reshape(-1, 3))
    return np.asarray(positions, float).reshape(-1, 3) + R @ np.asarray(lever_arm_b, float).reshape(3)


def reflector_jacobians(euler_rad: FloatArray, lever_arm_b: FloatArray) -> FloatArray:
    """J_k = d p_ccr / d [t, theta] = [I, dR/domega l, dR/dphi l, dR/dkappa l]: (K,3) -> (K,3,6)."""
    th = np.asarray(euler_rad, float).reshape(-1, 3)
    lever = np.asarray(lever_arm_b, float).reshape(3)
    J = np.zeros((th.shape[0], 3, 6))
    J[:, :, :3] = np.eye(3)
    for k, theta in enumerate(th):
        dRo, dRp, dRk = euler_rate_jacobians(theta)
        J[k, :, 3] = dRo @ lever
        J[k, :, 4] = dRp @ lever
        J[k, :, 5] = dRk @ lever
    return J


def reflector_covariances(euler_rad: FloatArray, covariances: FloatArray, lever_arm_b: FloatArray) -> FloatArray:
    """Covariance of p_ccr: J Sigma J^T, (K,6,6) -> (K,3,3) m^2."""
    J = reflector_jacobians(euler_rad, lever_arm_b)
    return J @ np.asarray(covariances, float) @ np.transpose(J, (0, 2, 1))


def _default_gap(times_s: FloatArray) -> float:
    dt = np.diff(times_s)
    return float(5.0 * np.median(dt)) if dt.size else 0.0


def interpolate_positions(ref_times: FloatArray, ref_xyz: FloatArray, times_s: FloatArray,
                          max_gap_s: float | None = None) -> tuple[FloatArray, np.ndarray]:
    """Linear interpolation of (M,3) reference positions to (K,) times -> (xyz (K,3), valid (K,) bool).

    Invalid: outside [ref_times[0], ref_times[-1]] or between two reference samples more than max_gap_s apart
    (default 5 x the median reference interval). Invalid rows are filled with the nearest sample (finite).
    """
    rt = np.asarray(ref_times, float)
    rx = np.asarray(ref_xyz, float).reshape(-1, 3)
    t = np.asarray(times_s, float)
    out = np.column_stack([np.interp(t, rt, rx[:, i]) for i in range(3)])
    eps = 1e-9 * max(1.0, float(np.max(np.abs(rt)))) if rt.size else 0.0
    valid = (t >= rt[0] - eps) & (t <= rt[-1] + eps)
    gap = _default_gap(rt) if max_gap_s is None else max_gap_s
    if rt.size >= 2 and gap > 0:
        j = np.clip(np.searchsorted(rt, t, side="right"), 1, rt.size - 1)
        span = rt[j] - rt[j - 1]
        exact = np.isclose(t, rt[j - 1], rtol=0, atol=eps) | np.isclose(t, rt[j], rtol=0, atol=eps)
        valid &= (span <= gap) | exact
    return out, valid


def interpolate_truth(truth: Truth, times_s: FloatArray) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """Truth at (K,) times: (t (K,3), theta (K,3) rad, valid (K,)). Angles are unwrapped before interpolation."""
    t_i, valid = interpolate_positions(truth.times_s, truth.t, times_s, max_gap_s=np.inf)
    th = np.unwrap(np.asarray(truth.theta, float), axis=0)
    th_i = np.column_stack([np.interp(times_s, truth.times_s, th[:, i]) for i in range(3)])
    return t_i, np.asarray(wrap_angle(th_i)).reshape(-1, 3), valid


def travel_directions(ref_times: FloatArray, ref_xyz: FloatArray, times_s: FloatArray,
                      window_s: float = 1.0) -> FloatArray:
    """Horizontal unit direction of travel (K,2) (east, north) of the reference at the given times.

    Central difference of the reference over +-window_s/2; where the reference stands still (< 1 mm over the
    window) the overall direction first -> last sample is used.
    """
    rt = np.asarray(ref_times, float)
    rx = np.asarray(ref_xyz, float).reshape(-1, 3)[:, :2]
    t = np.asarray(times_s, float)
    lo = np.clip(t - window_s / 2, rt[0], rt[-1])
    hi = np.clip(t + window_s / 2, rt[0], rt[-1])
    a = np.column_stack([np.interp(lo, rt, rx[:, i]) for i in range(2)])
    b = np.column_stack([np.interp(hi, rt, rx[:, i]) for i in range(2)])
    d = b - a
    norm = np.linalg.norm(d, axis=1)
    overall = rx[-1] - rx[0]
    on = float(np.linalg.norm(overall))
    fallback = overall / on if on > 1e-9 else np.array([0.0, 1.0])
    out = np.tile(fallback, (t.size, 1))
    ok = norm > 1e-3
    out[ok] = d[ok] / norm[ok, None]
    return out
