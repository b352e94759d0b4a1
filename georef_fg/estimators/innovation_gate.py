"""Innovation gate at the prediction (docs/method.md section 4 step 6): the IEKF's and the graph filters' one rule.

Before an epoch's update, with the predicted pose x^- = [t, theta] (world m, rad; R = Rz(kappa) Ry(phi) Rx(omega),
georef_fg.conventions) and the pose block P^- (6x6, m^2 / rad^2) of its covariance:

- point i on a fixed (model or DTM) plane is dropped when |h_i(x^-)| > k sqrt(A_i P^- A_i^T + sigma_i^2), with
  h_i = n_i^T (t + R p_b,i) - d_i (m) and A_i = dh_i/d[t, theta] (estimators.iekf.point_plane_rows);
- the pose information is gated per block (position, orientation; angles wrapped), rule "components": the block
  is dropped when a component's |z_j - x^-_j| > k sqrt(P^-_jj + sigma^2); rule "chi2": when its normalised
  innovation squared r^T (P^-_bb + sigma^2 I)^-1 r exceeds the chi-square quantile (3 dof) of the probability
  that |N(0,1)| <= k (k = 3: 14.16), the textbook NIS gate, which uses the block's correlations and does not drop
  a block for one large component of a poorly known axis; a dropped block gets sigma = inf (zero weight).

The IEKF (iekf.innovation_gate_k) applies it in its numpy reference path and, with the same decisions, in its
fused numba kernel (iekf_kernels.fixed_epoch); the iSAM2 filter and the fixed-lag smoother
(graph.innovation_gate_k) apply it in their epoch loops, so that the iSAM2 filter reproduces the gated IEKF
(decisions.md #29). Constraint-facade points are not gated here: their residual needs the plane state (the IEKF
gates them with its plane rows; the graph leaves them to the robust kernel of their coplanarity group).
"""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from georef_fg.conventions import FloatArray, Pose
from georef_fg.estimators.base import Assignment, Epoch, PoseObservation
from georef_fg.estimators.state import wrap_fast


def point_innovations(points_b: FloatArray, normals: FloatArray, offsets: FloatArray, sigma_m: FloatArray,
                      t: FloatArray, theta: FloatArray, P_pose: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(h (N,) m, s (N,) m^2): the point-to-plane innovations at the prediction and their variances
    A P^- A^T + sigma^2 (body points (N,3), world normals (N,3), offsets (N,), sigmas (N,) m)."""
    from georef_fg.estimators.iekf import point_plane_rows

    h, A, _ = point_plane_rows(np.asarray(points_b, dtype=float), np.asarray(normals, dtype=float),
                               np.asarray(offsets, dtype=float), np.asarray(t, dtype=float),
                               np.asarray(theta, dtype=float))
    s = np.einsum("ij,ij->i", A @ np.asarray(P_pose, dtype=float), A) + np.asarray(sigma_m, dtype=float) ** 2
    return h, s


def gate_points(asg: Assignment, t: FloatArray, theta: FloatArray, P_pose: FloatArray, k: float
                ) -> tuple[Assignment, int]:
    """The assignment without its fixed-plane points outside the gate (and without the planes that leaves
    without points), and how many points were dropped; constraint-facade points are kept."""
    n = asg.n_points
    if n == 0:
        return asg, 0
    fixed_plane = np.array([kind != "constraint" for kind in asg.plane_kind], dtype=bool)
    fixed = fixed_plane[np.asarray(asg.plane_index)]
    keep = np.ones(n, dtype=bool)
    if fixed.any():
        sel = np.flatnonzero(fixed)
        h, s = point_innovations(asg.points_b[sel], asg.normals[sel], asg.offsets[sel], asg.sigma_m[sel], t,
                                 theta, P_pose)
        keep[sel] = np.abs(h) <= k * np.sqrt(s)
    n_out = int(n - np.count_nonzero(keep))
    if n_out == 0:
        return asg, 0
    return asg.keep_points(keep, count_rejected=False), n_out      # gated points are counted apart


@functools.lru_cache(maxsize=16)
def chi2_threshold(k: float, dof: int = 3) -> float:
    """The chi-square quantile (dof) of the probability P(|N(0,1)| <= k): the NIS bound equivalent to k sigma."""
    from scipy.stats import chi2

    return float(chi2.ppf(math.erf(k / math.sqrt(2.0)), dof))


def _block_ok(r: FloatArray, P_bb: FloatArray, sigma: float, k: float, rule: str) -> bool:
    if rule == "chi2":
        S = P_bb + sigma ** 2 * np.eye(3)
        return bool(r @ np.linalg.solve(S, r) <= chi2_threshold(float(k)))
    return bool(np.all(np.abs(r) <= k * np.sqrt(np.diagonal(P_bb) + sigma ** 2)))


def gate_pose(obs: PoseObservation | None, t: FloatArray, theta: FloatArray, P_pose: FloatArray, k: float,
              rule: str = "components") -> tuple[PoseObservation | None, int]:
    """(the gated pose information, dropped blocks 0-2): None when both blocks are dropped, a block with
    sigma = inf when one is. rule: "components" or "chi2" (module docstring)."""
    if obs is None:
        return None, 0
    if rule not in ("components", "chi2"):
        raise ValueError(f"unknown pose gate rule {rule!r}")
    P = np.asarray(P_pose, dtype=float)
    r_t = np.asarray(obs.t, dtype=float) - np.asarray(t, dtype=float)
    r_th = wrap_fast(np.asarray(obs.theta, dtype=float) - np.asarray(theta, dtype=float))
    ok_t = _block_ok(r_t, P[0:3, 0:3], obs.sigma_position_m, k, rule)
    ok_th = _block_ok(r_th, P[3:6, 3:6], obs.sigma_orientation_rad, k, rule)
    n_out = int(not ok_t) + int(not ok_th)
    if n_out == 0:
        return obs, 0
    if n_out == 2:
        return None, 2
    return PoseObservation(obs.t, obs.theta, obs.sigma_position_m if ok_t else math.inf,
                           obs.sigma_orientation_rad if ok_th else math.inf), 1


def gate_epoch(asg: Assignment, epoch: Epoch, pose: Pose, P_pose: FloatArray, k: float, use_pose: bool = True,
               pose_rule: str = "components") -> tuple[Assignment, Epoch, int]:
    """Both gates for one epoch of a graph loop at the predicted pose: (assignment, the epoch with its gated pose
    information, points + pose blocks dropped). use_pose False: the pose information is not used, not gated."""
    asg, n_points = gate_points(asg, pose.t, pose.theta, P_pose, k)
    if not use_pose or epoch.pose_obs is None:
        return asg, epoch, n_points
    obs, n_blocks = gate_pose(epoch.pose_obs, pose.t, pose.theta, P_pose, k, pose_rule)
    if n_blocks:
        epoch = dataclasses.replace(epoch, pose_obs=obs)
    return asg, epoch, n_points + n_blocks
