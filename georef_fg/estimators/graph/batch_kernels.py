"""Normal equations of point-to-plane rows on fixed planes, per pose, for the batch smoother's linearisation
(georef_fg.estimators.graph.batch.PointBlocks; tests/test_smoother_batch.py checks the numba kernel against the
numpy reference and both against gtsam's linearisation of factors.point_plane_factor).

Rows of a block (one pose X, its points i): e_i = n_i . (R p_i + t) - d_i, whitened by
w_i = 1 / sigma_i; Jacobian w.r.t. the Pose3 tangent [omega, v] (factors._pose_rows): J_i = [p_i x a_i, a_i]
with a_i = R^T n_i. Output: G = sum J_w^T J_w (6,6), g = -sum J_w^T e_w (6,), f = sum e_w^2, the
gtsam.HessianFactor (G, g, f) of the block's linearised JacobianFactor ([A | b] = [J_w | -e_w]). One call per
block (a few microseconds of call overhead): the blocks stay the assignments' own arrays, nothing is
concatenated.
"""
from __future__ import annotations

import numpy as np

from georef_fg._numba import njit

__all__ = ["point_plane_hessian", "point_plane_hessian_numpy", "point_plane_sq_error", "warm_up"]


@njit
def point_plane_hessian(R: np.ndarray, t: np.ndarray, pb: np.ndarray, n: np.ndarray, d: np.ndarray,
                        sigma: np.ndarray, G: np.ndarray, g: np.ndarray) -> float:
    """One block: R (3,3), t (3,), pb, n (N,3), d, sigma (N,); adds to G (6,6) and g (6,) in place (pass
    zeros); returns f."""
    R00, R01, R02 = R[0, 0], R[0, 1], R[0, 2]
    R10, R11, R12 = R[1, 0], R[1, 1], R[1, 2]
    R20, R21, R22 = R[2, 0], R[2, 1], R[2, 2]
    t0, t1, t2 = t[0], t[1], t[2]
    J = np.empty(6)
    ff = 0.0
    for i in range(pb.shape[0]):
        n0, n1, n2 = n[i, 0], n[i, 1], n[i, 2]
        p0, p1, p2 = pb[i, 0], pb[i, 1], pb[i, 2]
        ax = R00 * n0 + R10 * n1 + R20 * n2
        ay = R01 * n0 + R11 * n1 + R21 * n2
        az = R02 * n0 + R12 * n1 + R22 * n2
        wi = 1.0 / sigma[i]
        e = (p0 * ax + p1 * ay + p2 * az + n0 * t0 + n1 * t1 + n2 * t2 - d[i]) * wi
        J[0] = (p1 * az - p2 * ay) * wi
        J[1] = (p2 * ax - p0 * az) * wi
        J[2] = (p0 * ay - p1 * ax) * wi
        J[3] = ax * wi
        J[4] = ay * wi
        J[5] = az * wi
        for r in range(6):
            Jr = J[r]
            g[r] -= Jr * e
            for c in range(r, 6):
                G[r, c] += Jr * J[c]
        ff += e * e
    for r in range(6):
        for c in range(r):
            G[r, c] = G[c, r]
    return ff


def _block_rows(R: np.ndarray, t: np.ndarray, pb: np.ndarray, n: np.ndarray, d: np.ndarray, sigma: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Whitened errors (N,) and Jacobian rows (N,6) of one block (numpy, as factors._point_plane_error)."""
    w = 1.0 / sigma
    a = n @ R                                   # rows R^T n_i
    e = ((pb * a).sum(axis=1) + (n @ t - d)) * w
    J = np.empty((pb.shape[0], 6))
    J[:, 0:3] = np.cross(pb, a)
    J[:, 3:6] = a
    return e, J * w[:, None]


def point_plane_hessian_numpy(R: np.ndarray, t: np.ndarray, pb: np.ndarray, n: np.ndarray, d: np.ndarray,
                              sigma: np.ndarray, G: np.ndarray, g: np.ndarray) -> float:
    """The numpy reference of point_plane_hessian (same arguments and in-place outputs)."""
    e, J = _block_rows(R, t, pb, n, d, sigma)
    G += J.T @ J
    g -= J.T @ e
    return float(e @ e)


def point_plane_sq_error(R: np.ndarray, t: np.ndarray, pb: np.ndarray, n: np.ndarray, d: np.ndarray,
                         sigma: np.ndarray) -> float:
    """Sum of squared whitened errors of one block (the nonlinear error is half of it)."""
    a = n @ R
    e = ((pb * a).sum(axis=1) + (n @ t - d)) / sigma
    return float(e @ e)


def warm_up() -> None:
    """Compile (or load from the cache) the kernel with the argument types the smoother uses."""
    point_plane_hessian(np.eye(3), np.zeros(3), np.zeros((1, 3)), np.ones((1, 3)), np.zeros(1), np.ones(1),
                        np.zeros((6, 6)), np.zeros(6))


# ---------------------------------------------------------------------------------------------------------------
# the smoother's assignment-change bookkeeping (georef_fg.estimators.smoother.AssignmentTracker)

#: multipliers of the 64-bit point hash h = b0 * H0 ^ b1 * H1 ^ b2 * H2 over the coordinates' bit patterns
POINT_HASH = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], dtype=np.uint64)


@njit
def dense_labels(hu: np.ndarray, bu: np.ndarray, bits: np.ndarray, labels: np.ndarray, hmul: np.ndarray,
                 out: np.ndarray) -> int:
    """Plane label per distinct epoch point: hu (U,) sorted hashes and bu (U,3) bit patterns of the epoch's
    distinct points; bits (M,3) uint64 of an assignment's points, labels (M,); out (U,) filled with -1 by the
    caller. Returns 0, or 1 when a point is not among the epoch's or occurs twice (the caller falls back)."""
    U = hu.shape[0]
    for i in range(bits.shape[0]):
        h = (bits[i, 0] * hmul[0]) ^ (bits[i, 1] * hmul[1]) ^ (bits[i, 2] * hmul[2])
        lo, hi = 0, U
        while lo < hi:
            mid = (lo + hi) >> 1
            if hu[mid] < h:
                lo = mid + 1
            else:
                hi = mid
        if lo >= U or hu[lo] != h or bu[lo, 0] != bits[i, 0] or bu[lo, 1] != bits[i, 1] or bu[lo, 2] != bits[i, 2]:
            return 1
        if out[lo] != -1:
            return 1
        out[lo] = labels[i]
    return 0


def dense_labels_numpy(hu: np.ndarray, bu: np.ndarray, bits: np.ndarray, labels: np.ndarray, hmul: np.ndarray,
                       out: np.ndarray) -> int:
    """The numpy reference of dense_labels (same arguments and result)."""
    if bits.shape[0] == 0:
        return 0
    if hu.size == 0:
        return 1
    h = (bits[:, 0] * hmul[0]) ^ (bits[:, 1] * hmul[1]) ^ (bits[:, 2] * hmul[2])   # wraps around, no warning
    j = np.minimum(np.searchsorted(hu, h), hu.size - 1)
    if np.any(hu[j] != h) or np.any(bu[j] != bits) or np.bincount(j, minlength=hu.size).max() > 1:
        return 1
    out[j] = labels
    return 0
