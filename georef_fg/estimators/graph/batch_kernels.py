"""Kernels of the batch smoother (georef_fg.estimators.graph.batch, georef_fg.estimators.smoother), each with a
numpy reference; tests/test_smoother_batch.py checks kernels against references and against gtsam's
linearisation of factors.point_plane_factor.

Point-to-plane rows of one pose X on fixed planes: e_i = n_i . (R p_i + t) - d_i, whitened by w_i = 1 / sigma_i;
Jacobian w.r.t. the Pose3 tangent [omega, v] (factors._pose_rows): J_i = [p_i x a_i, a_i] with a_i = R^T n_i.
Their normal equations G = sum J_w^T J_w (6,6), g = -sum J_w^T e_w (6,), f = sum e_w^2 are the gtsam.HessianFactor
(G, g, f) of the rows' linearised JacobianFactor ([A | b] = [J_w | -e_w]):
- point_plane_hessian: point by point (one call per pose; the arrays stay the assignments' own);
- plane_moments + moment_normal_equations: the rows reduced once per assignment to centred moments per plane,
  then every linearisation costs O(planes) for all poses in one call (formulas below);
- point_table + table_labels: the assignment-change bookkeeping (points -> plane label through a hash table of
  the epoch's points; dense_labels_numpy: the same through sorted 64-bit hashes).
"""
from __future__ import annotations

import numpy as np

from georef_fg._numba import njit

__all__ = ["point_plane_hessian", "point_plane_hessian_numpy", "point_plane_sq_error", "plane_moments",
           "plane_moments_numpy", "moment_normal_equations", "moment_normal_equations_numpy",
           "dense_labels_numpy", "point_table", "table_labels", "POINT_HASH", "warm_up"]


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



# ---------------------------------------------------------------------------------------------------------------
# the smoother's assignment-change bookkeeping (georef_fg.estimators.smoother.AssignmentTracker)

#: multipliers of the 64-bit point hash h = b0 * H0 ^ b1 * H1 ^ b2 * H2 over the coordinates' bit patterns
POINT_HASH = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], dtype=np.uint64)


@njit
def point_table(bits: np.ndarray, hmul: np.ndarray) -> tuple[np.ndarray, int]:
    """Open-addressing hash table of points (bits (N,3) uint64 bit patterns): (table (T,) int64 with the row
    of each distinct point (its first occurrence) or -1, log2 T); T = the power of two >= 2N (>= 8)."""
    N = bits.shape[0]
    lg = 3
    while (1 << lg) < 2 * N:
        lg += 1
    T = 1 << lg
    table = np.full(T, -1, dtype=np.int64)
    mask = np.uint64(T - 1)
    shift = np.uint64(64 - lg)
    for i in range(N):
        h = (bits[i, 0] * hmul[0]) ^ (bits[i, 1] * hmul[1]) ^ (bits[i, 2] * hmul[2])
        slot = (h >> shift) & mask
        while True:
            j = table[slot]
            if j == -1:
                table[slot] = i
                break
            if bits[j, 0] == bits[i, 0] and bits[j, 1] == bits[i, 1] and bits[j, 2] == bits[i, 2]:
                break                                     # the same point again: keep its first row
            slot = (slot + np.uint64(1)) & mask
    return table, lg


@njit
def table_labels(table: np.ndarray, lg: int, ubits: np.ndarray, bits: np.ndarray, labels: np.ndarray,
                 hmul: np.ndarray, out: np.ndarray) -> int:
    """Plane label per epoch point through the point_table of the epoch's points ubits (N,3): bits (M,3) and
    labels (M,) of an assignment's points; out (N,) (filled with -1 by the caller) gets each label at the row of
    its point's first occurrence. Returns 0, or 1 when a point is not among the epoch's or occurs twice."""
    T = table.shape[0]
    mask = np.uint64(T - 1)
    shift = np.uint64(64 - lg)
    for i in range(bits.shape[0]):
        h = (bits[i, 0] * hmul[0]) ^ (bits[i, 1] * hmul[1]) ^ (bits[i, 2] * hmul[2])
        slot = (h >> shift) & mask
        while True:
            j = table[slot]
            if j == -1:
                return 1
            if ubits[j, 0] == bits[i, 0] and ubits[j, 1] == bits[i, 1] and ubits[j, 2] == bits[i, 2]:
                break
            slot = (slot + np.uint64(1)) & mask
        if out[j] != -1:
            return 1
        out[j] = labels[i]
    return 0


def dense_labels_numpy(hu: np.ndarray, bu: np.ndarray, bits: np.ndarray, labels: np.ndarray, hmul: np.ndarray,
                       out: np.ndarray) -> int:
    """Plane label per distinct epoch point (the numpy counterpart of table_labels): hu (U,) sorted hashes and
    bu (U,3) bit patterns of the epoch's distinct points; bits (M,3) uint64 of an assignment's points, labels
    (M,); out (U,) filled with -1 by the caller. Returns 0, or 1 when a point is not among the epoch's or occurs
    twice (the caller falls back)."""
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


# ---------------------------------------------------------------------------------------------------------------
# point rows reduced to per-plane moments (georef_fg.estimators.graph.batch.PlaneMoments)
#
# For the points i of one plane group (one pose, one normal n, weights W_i = 1 / sigma_i^2), with a = R^T n,
# s = n . t, the centroid c = sum W p / S0, q_i = p_i - c, the mean offset dbar and m = a . c + s - dbar:
#   f   = a^T C2 a - 2 a . Cqd + S0 m^2 + Dd
#   g_w = a x (C2 a - Cqd + S0 m c),           g_v = -S0 m a
#   G_ww = [a]x (C2 + S0 c c^T) [a]x^T,        G_wv = -(a x S0 c) a^T,     G_vv = S0 a a^T
# with S0 = sum W, C2 = sum W q q^T, Cqd = sum W q (d - dbar), Dd = sum W (d - dbar)^2: exactly the sums over the
# group's rows of point_plane_hessian (J_i = [p_i x a, a], e_i = a . p_i + s - d_i), in centred form (no
# cancellation of large terms), so a pass costs O(planes) instead of O(points).

@njit
def plane_moments(pb: np.ndarray, n: np.ndarray, d: np.ndarray, sigma: np.ndarray, gidx: np.ndarray,
                  n_groups: int, S0: np.ndarray, c: np.ndarray, C2: np.ndarray, dbar: np.ndarray, Dd: np.ndarray,
                  Cqd: np.ndarray, normal: np.ndarray) -> int:
    """Moments of the rows of one pose by plane group gidx (M,) in [0, n_groups): fills the outputs (zeros
    given; C2 (n_groups,3,3)); returns 1 (outputs unusable) if the normals of a group are not all equal."""
    seen = np.zeros(n_groups, dtype=np.bool_)
    S1 = np.zeros((n_groups, 3))
    Sd = np.zeros(n_groups)
    for i in range(pb.shape[0]):
        j = gidx[i]
        if not seen[j]:
            seen[j] = True
            normal[j, 0], normal[j, 1], normal[j, 2] = n[i, 0], n[i, 1], n[i, 2]
        elif normal[j, 0] != n[i, 0] or normal[j, 1] != n[i, 1] or normal[j, 2] != n[i, 2]:
            return 1
        W = 1.0 / (sigma[i] * sigma[i])
        S0[j] += W
        S1[j, 0] += W * pb[i, 0]
        S1[j, 1] += W * pb[i, 1]
        S1[j, 2] += W * pb[i, 2]
        Sd[j] += W * d[i]
    for j in range(n_groups):
        if S0[j] > 0.0:
            c[j, 0], c[j, 1], c[j, 2] = S1[j, 0] / S0[j], S1[j, 1] / S0[j], S1[j, 2] / S0[j]
            dbar[j] = Sd[j] / S0[j]
    for i in range(pb.shape[0]):
        j = gidx[i]
        W = 1.0 / (sigma[i] * sigma[i])
        q0, q1, q2 = pb[i, 0] - c[j, 0], pb[i, 1] - c[j, 1], pb[i, 2] - c[j, 2]
        dd = d[i] - dbar[j]
        C2[j, 0, 0] += W * q0 * q0
        C2[j, 0, 1] += W * q0 * q1
        C2[j, 0, 2] += W * q0 * q2
        C2[j, 1, 1] += W * q1 * q1
        C2[j, 1, 2] += W * q1 * q2
        C2[j, 2, 2] += W * q2 * q2
        Cqd[j, 0] += W * q0 * dd
        Cqd[j, 1] += W * q1 * dd
        Cqd[j, 2] += W * q2 * dd
        Dd[j] += W * dd * dd
    for j in range(n_groups):
        C2[j, 1, 0], C2[j, 2, 0], C2[j, 2, 1] = C2[j, 0, 1], C2[j, 0, 2], C2[j, 1, 2]
    return 0


def plane_moments_numpy(pb, n, d, sigma, gidx, n_groups, S0, c, C2, dbar, Dd, Cqd, normal) -> int:
    """The numpy reference of plane_moments (same arguments and result)."""
    gidx = np.asarray(gidx, dtype=np.int64)
    if gidx.size == 0:
        return 0
    first = np.full(n_groups, -1, dtype=np.int64)
    first[gidx[::-1]] = np.arange(gidx.size)[::-1]           # the first row of each group
    present = first >= 0
    normal[present] = n[first[present]]
    if np.any(n != normal[gidx]):
        return 1
    W = 1.0 / sigma ** 2
    S0[:] = np.bincount(gidx, W, n_groups)
    ok = S0 > 0
    for a in range(3):
        c[ok, a] = np.bincount(gidx, W * pb[:, a], n_groups)[ok] / S0[ok]
    dbar[ok] = np.bincount(gidx, W * d, n_groups)[ok] / S0[ok]
    q = pb - c[gidx]
    dd = d - dbar[gidx]
    for a in range(3):
        for b in range(3):
            C2[:, a, b] = np.bincount(gidx, W * q[:, a] * q[:, b], n_groups)
        Cqd[:, a] = np.bincount(gidx, W * q[:, a] * dd, n_groups)
    Dd[:] = np.bincount(gidx, W * dd * dd, n_groups)
    return 0


@njit
def moment_normal_equations(R: np.ndarray, t: np.ndarray, pose: np.ndarray, normal: np.ndarray, S0: np.ndarray,
                            c: np.ndarray, C2: np.ndarray, dbar: np.ndarray, Dd: np.ndarray, Cqd: np.ndarray,
                            G: np.ndarray, g: np.ndarray, f: np.ndarray) -> None:
    """Adds every group's (G, g, f) (see above) to its pose's G (K,6,6), g (K,6), f (K,); pose (Ng,) indices
    into R (K,3,3), t (K,3)."""
    A = np.empty((3, 3))
    M = np.empty((3, 3))
    AM = np.empty((3, 3))
    for j in range(pose.shape[0]):
        w0 = S0[j]
        if w0 <= 0.0:
            continue
        k = pose[j]
        n0, n1, n2 = normal[j, 0], normal[j, 1], normal[j, 2]
        ax = R[k, 0, 0] * n0 + R[k, 1, 0] * n1 + R[k, 2, 0] * n2
        ay = R[k, 0, 1] * n0 + R[k, 1, 1] * n1 + R[k, 2, 1] * n2
        az = R[k, 0, 2] * n0 + R[k, 1, 2] * n1 + R[k, 2, 2] * n2
        c0, c1, c2 = c[j, 0], c[j, 1], c[j, 2]
        m = ax * c0 + ay * c1 + az * c2 + n0 * t[k, 0] + n1 * t[k, 1] + n2 * t[k, 2] - dbar[j]
        C2a0 = C2[j, 0, 0] * ax + C2[j, 0, 1] * ay + C2[j, 0, 2] * az
        C2a1 = C2[j, 1, 0] * ax + C2[j, 1, 1] * ay + C2[j, 1, 2] * az
        C2a2 = C2[j, 2, 0] * ax + C2[j, 2, 1] * ay + C2[j, 2, 2] * az
        f[k] += (ax * C2a0 + ay * C2a1 + az * C2a2) - 2.0 * (ax * Cqd[j, 0] + ay * Cqd[j, 1] + az * Cqd[j, 2]) \
            + w0 * m * m + Dd[j]
        u0 = C2a0 - Cqd[j, 0] + w0 * m * c0
        u1 = C2a1 - Cqd[j, 1] + w0 * m * c1
        u2 = C2a2 - Cqd[j, 2] + w0 * m * c2
        g[k, 0] += ay * u2 - az * u1
        g[k, 1] += az * u0 - ax * u2
        g[k, 2] += ax * u1 - ay * u0
        g[k, 3] -= w0 * m * ax
        g[k, 4] -= w0 * m * ay
        g[k, 5] -= w0 * m * az
        # [a]x and M = C2 + S0 c c^T
        A[0, 0], A[0, 1], A[0, 2] = 0.0, -az, ay
        A[1, 0], A[1, 1], A[1, 2] = az, 0.0, -ax
        A[2, 0], A[2, 1], A[2, 2] = -ay, ax, 0.0
        for r in range(3):
            for s in range(3):
                M[r, s] = C2[j, r, s] + w0 * c[j, r] * c[j, s]
        for r in range(3):
            for s in range(3):
                AM[r, s] = A[r, 0] * M[0, s] + A[r, 1] * M[1, s] + A[r, 2] * M[2, s]
        for r in range(3):
            for s in range(3):
                G[k, r, s] += AM[r, 0] * A[s, 0] + AM[r, 1] * A[s, 1] + AM[r, 2] * A[s, 2]
        # G_wv = -(a x S0 c) a^T, G_vv = S0 a a^T
        b0 = -w0 * (ay * c2 - az * c1)
        b1 = -w0 * (az * c0 - ax * c2)
        b2 = -w0 * (ax * c1 - ay * c0)
        av = (ax, ay, az)
        bv = (b0, b1, b2)
        for r in range(3):
            for s in range(3):
                G[k, r, 3 + s] += bv[r] * av[s]
                G[k, 3 + s, r] += bv[r] * av[s]
                G[k, 3 + r, 3 + s] += w0 * av[r] * av[s]


def moment_normal_equations_numpy(R, t, pose, normal, S0, c, C2, dbar, Dd, Cqd, G, g, f) -> None:
    """The numpy reference of moment_normal_equations (vectorised over the groups)."""
    use = S0 > 0
    k = pose[use]
    nn, w0, cc, C, Cq = normal[use], S0[use], c[use], C2[use], Cqd[use]
    a = np.einsum("gij,gi->gj", R[k], nn)                       # R^T n
    m = np.einsum("gi,gi->g", a, cc) + np.einsum("gi,gi->g", nn, t[k]) - dbar[use]
    C2a = np.einsum("gij,gj->gi", C, a)
    np.add.at(f, k, np.einsum("gi,gi->g", a, C2a) - 2.0 * np.einsum("gi,gi->g", a, Cq) + w0 * m * m + Dd[use])
    u = C2a - Cq + (w0 * m)[:, None] * cc
    gg = np.concatenate([np.cross(a, u), -(w0 * m)[:, None] * a], axis=1)
    np.add.at(g, k, gg)
    A = np.zeros((k.size, 3, 3))
    A[:, 0, 1], A[:, 0, 2], A[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
    A[:, 1, 0], A[:, 2, 0], A[:, 2, 1] = a[:, 2], -a[:, 1], a[:, 0]
    M = C + w0[:, None, None] * np.einsum("gi,gj->gij", cc, cc)
    Gb = np.zeros((k.size, 6, 6))
    Gb[:, 0:3, 0:3] = A @ M @ np.transpose(A, (0, 2, 1))
    b = -w0[:, None] * np.cross(a, cc)
    Gb[:, 0:3, 3:6] = np.einsum("gi,gj->gij", b, a)
    Gb[:, 3:6, 0:3] = np.transpose(Gb[:, 0:3, 3:6], (0, 2, 1))
    Gb[:, 3:6, 3:6] = w0[:, None, None] * np.einsum("gi,gj->gij", a, a)
    np.add.at(G, k, Gb)


def warm_up() -> None:
    """Compile (or load from the cache) the kernels with the argument types the smoother uses."""
    z3, z = np.zeros((1, 3)), np.zeros(1)
    point_plane_hessian(np.eye(3), np.zeros(3), z3, np.ones((1, 3)), z, np.ones(1), np.zeros((6, 6)), np.zeros(6))
    gi = np.zeros(1, dtype=np.int64)
    plane_moments(z3, np.ones((1, 3)), z, np.ones(1), gi, 1, np.zeros(1), np.zeros((1, 3)), np.zeros((1, 3, 3)),
                  np.zeros(1), np.zeros(1), np.zeros((1, 3)), np.zeros((1, 3)))
    moment_normal_equations(np.eye(3)[None], z3, gi, np.ones((1, 3)), np.ones(1), z3, np.zeros((1, 3, 3)), z, z,
                            z3, np.zeros((1, 6, 6)), np.zeros((1, 6)), np.zeros(1))
    bits = np.zeros((1, 3), dtype=np.uint64)
    table, lg = point_table(bits, POINT_HASH)
    table_labels(table, lg, bits, bits, gi, POINT_HASH, np.full(1, -1, dtype=np.int64))
