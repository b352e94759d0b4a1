"""numba kernels of the graph factors (georef_fg.estimators.graph.factors), each with its numpy reference.

- :func:`sufficient_matrix`: the (N, 13) row matrix of a point-to-plane group, a_i = [p_i0 n_i, p_i1 n_i,
  p_i2 n_i, n_i, d_i] / sigma_i (factors.point_plane_sufficient_rows reduces it by QR).
- :func:`constant_velocity_rows`, :func:`euler_prior_rows`, :func:`point_plane_group_rows`: residual and
  Jacobian blocks of the constant-velocity, Euler pose-prior and compressed point-group factors from the 4x4
  pose matrices (the factors' numpy callbacks are the references).
- :func:`gram_root`: upper-triangular R with R^T R = A^T A (Cholesky of the Gram matrix, zero pivots give zero
  rows, which are dropped): the compression of a point group to its sufficient statistics.
- :func:`pose_euler_jacobian`: (t, theta, J) of a 4x4 pose matrix, J = tangent.euler_from_tangent_jacobian
  (the covariance maps of the incremental loop).
- :func:`spd_solve`, :func:`schur_solve`: x = G^-1 g and G^-1 of a small symmetric positive definite matrix by
  Cholesky, the latter with the first p variables marginalised (Schur complement: the window filter's dense
  step, graph.incremental.WindowFilter), with the index of the first pivot that fails. Written out rather
  than LAPACK's dpotri: OpenBLAS runs that (even for 12 x 12) on worker threads whose spinning slowed the
  filter down 2-10x on a loaded machine.

tests/test_graph_factors.py checks each kernel against its reference. Without numba (or with
GEOREF_FG_NO_NUMBA=1) the references run (georef_fg._numba.use_kernels).
"""
from __future__ import annotations

import math

import numpy as np

from georef_fg._numba import njit, use_kernels

__all__ = ["sufficient_matrix", "sufficient_matrix_kernel", "sufficient_matrix_numpy", "spd_solve",
           "spd_solve_kernel", "schur_solve", "schur_solve_kernel", "PIVOT_TOLERANCE", "constant_velocity_rows", "euler_prior_rows",
           "point_plane_group_rows", "pose_euler_jacobian", "gram_root", "gram_root_kernel",
           "GRAM_TOLERANCE"]


@njit
def sufficient_matrix_kernel(pb: np.ndarray, n: np.ndarray, d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """pb, n (N,3), d, w (N,) -> A (N,13), A[i] = [p_i0 n_i, p_i1 n_i, p_i2 n_i, n_i, d_i] w_i."""
    N = pb.shape[0]
    A = np.empty((N, 13))
    for i in range(N):
        wi = w[i]
        n0, n1, n2 = n[i, 0] * wi, n[i, 1] * wi, n[i, 2] * wi
        for j in range(3):
            p = pb[i, j]
            A[i, 3 * j] = p * n0
            A[i, 3 * j + 1] = p * n1
            A[i, 3 * j + 2] = p * n2
        A[i, 9] = n0
        A[i, 10] = n1
        A[i, 11] = n2
        A[i, 12] = d[i] * wi
    return A


def sufficient_matrix_numpy(pb: np.ndarray, n: np.ndarray, d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The numpy reference of sufficient_matrix_kernel."""
    N = pb.shape[0]
    nw = n * w[:, None]
    A = np.empty((N, 13))
    A[:, 0:9] = (pb[:, :, None] * nw[:, None, :]).reshape(N, 9)
    A[:, 9:12] = nw
    A[:, 12] = d * w
    return A


def sufficient_matrix(pb: np.ndarray, n: np.ndarray, d: np.ndarray, w: np.ndarray,
                      kernels: bool | None = None) -> np.ndarray:
    """(N, 13) rows of a point-to-plane group (float64, C-contiguous inputs for the kernel)."""
    pb = np.ascontiguousarray(pb, dtype=float)
    n = np.ascontiguousarray(n, dtype=float)
    d = np.ascontiguousarray(d, dtype=float)
    w = np.ascontiguousarray(w, dtype=float)
    if use_kernels(kernels):
        return sufficient_matrix_kernel(pb, n, d, w)
    return sufficient_matrix_numpy(pb, n, d, w)


#: a Cholesky pivot <= PIVOT_TOLERANCE * max(diag G) counts as zero (the system is indeterminate)
PIVOT_TOLERANCE = 1e-13


@njit
def _cholesky(G: np.ndarray, tol: float) -> tuple[np.ndarray, int]:
    """(L lower, bad): G = L L^T; bad = -1 or the first pivot <= tol * max(diag G)."""
    n = G.shape[0]
    L = np.zeros((n, n))
    dmax = 0.0
    for i in range(n):
        if G[i, i] > dmax:
            dmax = G[i, i]
    lim = tol * dmax
    for j in range(n):
        s = G[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > lim):
            return L, j
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            t = G[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
    return L, -1


@njit
def _forward(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """L^-1 B (L lower triangular (n,n), B (n,m))."""
    n, m = B.shape
    Y = np.empty((n, m))
    for c in range(m):
        for i in range(n):
            t = B[i, c]
            for k in range(i):
                t -= L[i, k] * Y[k, c]
            Y[i, c] = t / L[i, i]
    return Y


@njit
def _backward(L: np.ndarray, y: np.ndarray) -> np.ndarray:
    """L^-T y (L lower triangular (n,n), y (n,))."""
    n = y.shape[0]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        t = y[i]
        for k in range(i + 1, n):
            t -= L[k, i] * x[k]
        x[i] = t / L[i, i]
    return x


@njit
def _inverse(L: np.ndarray) -> np.ndarray:
    """(L L^T)^-1 from its Cholesky factor."""
    n = L.shape[0]
    Li = _forward(L, np.eye(n))
    C = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            t = 0.0
            for k in range(j, n):
                t += Li[k, i] * Li[k, j]
            C[i, j] = t
            C[j, i] = t
    return C


@njit
def spd_solve_kernel(G: np.ndarray, g: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, int]:
    """(x, G^-1, bad) for G (n,n) symmetric positive definite, g (n,); bad = -1, or the index of the first
    pivot <= tol * max(diag G) (then x and G^-1 are undefined)."""
    n = G.shape[0]
    L, bad = _cholesky(G, tol)
    if bad >= 0:
        return np.zeros(n), np.zeros((n, n)), bad
    y = _forward(L, g.reshape(n, 1))[:, 0]
    return _backward(L, y), _inverse(L), -1


@njit
def schur_solve_kernel(A: np.ndarray, b: np.ndarray, p: int, tol: float
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Solve A x = b (A (n,n) SPD) with the first p variables eliminated first (marginalised).

    Returns (x (n,), C (m,m) = the marginal covariance of the last m = n - p variables, Am (m,m), bm (m,) = their
    marginal information (Schur complement A_rr - A_rp A_pp^-1 A_pr, b_r - A_rp A_pp^-1 b_p), bad): bad = -1 or
    the index (in 0..n-1) of the first Cholesky pivot <= tol * max(diag) of its block."""
    n = A.shape[0]
    m = n - p
    Am = np.empty((m, m))
    bm = np.empty(m)
    if p > 0:
        Lp, bad = _cholesky(np.ascontiguousarray(A[0:p, 0:p]), tol)
        if bad >= 0:
            return np.zeros(n), np.zeros((m, m)), Am, bm, bad
        W = _forward(Lp, np.ascontiguousarray(A[0:p, p:n]))
        u = _forward(Lp, np.ascontiguousarray(b[0:p]).reshape(p, 1))[:, 0]
        for i in range(m):
            for j in range(i, m):
                t = A[p + i, p + j]
                for k in range(p):
                    t -= W[k, i] * W[k, j]
                Am[i, j] = t
                Am[j, i] = t
            t = b[p + i]
            for k in range(p):
                t -= W[k, i] * u[k]
            bm[i] = t
    else:
        for i in range(m):
            for j in range(m):
                Am[i, j] = A[i, j]
            bm[i] = b[i]
    xr, C, bad = spd_solve_kernel(Am, bm, tol)
    x = np.zeros(n)
    if bad >= 0:
        return x, C, Am, bm, p + bad
    for i in range(m):
        x[p + i] = xr[i]
    if p > 0:
        r = np.empty(p)                                   # x_p = Lp^-T (u - W x_r)
        for k in range(p):
            t = u[k]
            for i in range(m):
                t -= W[k, i] * xr[i]
            r[k] = t
        xp = _backward(Lp, r)
        for k in range(p):
            x[k] = xp[k]
    return x, C, Am, bm, -1


def spd_solve_numpy(G: np.ndarray, g: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray, int]:
    """The numpy reference of spd_solve_kernel (same pivot rule)."""
    from scipy.linalg import solve_triangular

    n = G.shape[0]
    lim = tol * float(np.max(np.diagonal(G))) if n else 0.0
    L = np.zeros((n, n))
    for j in range(n):
        s = G[j, j] - L[j, :j] @ L[j, :j]
        if not s > lim:
            return np.zeros(n), np.zeros((n, n)), j
        L[j, j] = np.sqrt(s)
        L[j + 1:, j] = (G[j + 1:, j] - L[j + 1:, :j] @ L[j, :j]) / L[j, j]
    Li = solve_triangular(L, np.eye(n), lower=True) if n else L
    C = Li.T @ Li
    C = 0.5 * (C + C.T)
    x = solve_triangular(L, solve_triangular(L, g, lower=True), lower=True, trans="T") if n else g
    return x, C, -1


def schur_solve_numpy(A: np.ndarray, b: np.ndarray, p: int, tol: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """The numpy reference of schur_solve_kernel."""
    n = A.shape[0]
    m = n - p
    if p > 0:
        x0, Cp, bad = spd_solve_numpy(A[:p, :p], np.zeros(p), tol)
        if bad >= 0:
            return np.zeros(n), np.zeros((m, m)), np.empty((m, m)), np.empty(m), bad
        K = Cp @ A[:p, p:]
        Am = A[p:, p:] - A[p:, :p] @ K
        Am = 0.5 * (Am + Am.T)
        bm = b[p:] - K.T @ b[:p]
    else:
        Am, bm = A.copy(), b.copy()
    xr, C, bad = spd_solve_numpy(Am, bm, tol)
    if bad >= 0:
        return np.zeros(n), C, Am, bm, p + bad
    x = np.zeros(n)
    x[p:] = xr
    if p > 0:
        x[:p] = Cp @ (b[:p] - A[:p, p:] @ xr)
    return x, C, Am, bm, -1


def spd_solve(G: np.ndarray, g: np.ndarray, kernels: bool | None = None,
              tol: float = PIVOT_TOLERANCE) -> tuple[np.ndarray, np.ndarray, int]:
    """(x = G^-1 g, G^-1, bad) (see spd_solve_kernel)."""
    G = np.ascontiguousarray(G, dtype=float)
    g = np.ascontiguousarray(g, dtype=float).reshape(-1)
    if use_kernels(kernels):
        return spd_solve_kernel(G, g, float(tol))
    return spd_solve_numpy(G, g, float(tol))


def schur_solve(A: np.ndarray, b: np.ndarray, p: int, kernels: bool | None = None,
                tol: float = PIVOT_TOLERANCE) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """(x, C, Am, bm, bad) of A x = b with the first p variables marginalised (see schur_solve_kernel)."""
    A = np.ascontiguousarray(A, dtype=float)
    b = np.ascontiguousarray(b, dtype=float).reshape(-1)
    if use_kernels(kernels):
        return schur_solve_kernel(A, b, int(p), float(tol))
    return schur_solve_numpy(A, b, int(p), float(tol))


# ------------------------------------------------------------------------------------------- factor callbacks

@njit
def _euler(M: np.ndarray) -> tuple[float, float, float]:
    """(omega, phi, kappa) of the rotation block of a 4x4 pose matrix (tangent.euler_from_matrix)."""
    s = -M[2, 0]
    if s > 1.0:
        s = 1.0
    elif s < -1.0:
        s = -1.0
    return math.atan2(M[2, 1], M[2, 2]), math.asin(s), math.atan2(M[1, 0], M[0, 0])


@njit
def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit
def _rate_block(M: np.ndarray, phi: float, kappa: float, sign: float, out: np.ndarray, r0: int, c0: int) -> None:
    """out[r0:r0+3, c0:c0+3] = sign * E(theta)^-1 R (tangent.inverse_rate_matrix(theta) @ R)."""
    cp, sp, ck, sk = math.cos(phi), math.sin(phi), math.cos(kappa), math.sin(kappa)
    e00, e01 = ck / cp, sk / cp
    e10, e11 = -sk, ck
    e20, e21 = sp * ck / cp, sp * sk / cp
    for c in range(3):
        r0c, r1c, r2c = M[0, c], M[1, c], M[2, c]
        out[r0, c0 + c] = sign * (e00 * r0c + e01 * r1c)
        out[r0 + 1, c0 + c] = sign * (e10 * r0c + e11 * r1c)
        out[r0 + 2, c0 + c] = sign * (e20 * r0c + e21 * r1c + r2c)


@njit
def constant_velocity_rows(M0: np.ndarray, M1: np.ndarray, v0: np.ndarray, v1: np.ndarray, dt: float
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e (12,), H wrt X(k-1) (12,6), H wrt X(k) (12,6)) of factors.constant_velocity_factor."""
    o0, p0, k0 = _euler(M0)
    o1, p1, k1 = _euler(M1)
    e = np.empty(12)
    for i in range(3):
        e[i] = M1[i, 3] - M0[i, 3] - dt * v0[i]
    e[3] = _wrap(o1 - o0 - dt * v0[3])
    e[4] = _wrap(p1 - p0 - dt * v0[4])
    e[5] = _wrap(k1 - k0 - dt * v0[5])
    for i in range(6):
        e[6 + i] = v1[i] - v0[i]
    H0 = np.zeros((12, 6))
    H1 = np.zeros((12, 6))
    for r in range(3):
        for c in range(3):
            H0[r, 3 + c] = -M0[r, c]
            H1[r, 3 + c] = M1[r, c]
    _rate_block(M0, p0, k0, -1.0, H0, 3, 0)
    _rate_block(M1, p1, k1, 1.0, H1, 3, 0)
    return e, H0, H1


@njit
def euler_prior_rows(M: np.ndarray, t_obs: np.ndarray, theta_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(e (6,), H (6,6)) of factors.euler_pose_prior_factor (unwhitened)."""
    o, p, k = _euler(M)
    e = np.empty(6)
    for i in range(3):
        e[i] = M[i, 3] - t_obs[i]
    e[3] = _wrap(o - theta_obs[0])
    e[4] = _wrap(p - theta_obs[1])
    e[5] = _wrap(k - theta_obs[2])
    H = np.zeros((6, 6))
    for r in range(3):
        for c in range(3):
            H[r, 3 + c] = M[r, c]
    _rate_block(M, p, k, 1.0, H, 3, 0)
    return e, H


@njit
def point_plane_group_rows(M: np.ndarray, L9: np.ndarray, L3: np.ndarray, c: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
    """(e (r,), H (r,6)) of factors.point_plane_group_factor: e = L9 vec(R) + L3 t - c,
    H = [-sum_j L_j R [e_j]x, L3 R] (L_j = L9[:, 3j:3j+3])."""
    r = c.shape[0]
    e = np.empty(r)
    H = np.zeros((r, 6))
    for i in range(r):
        s = -c[i]
        for j in range(3):
            for m in range(3):
                s += L9[i, 3 * j + m] * M[m, j]
            s += L3[i, j] * M[j, 3]
        e[i] = s
        # Q_j = L_j R (row i): q[j][a] = sum_m L9[i, 3j+m] R[m, a]
        q00 = L9[i, 0] * M[0, 0] + L9[i, 1] * M[1, 0] + L9[i, 2] * M[2, 0]
        q01 = L9[i, 0] * M[0, 1] + L9[i, 1] * M[1, 1] + L9[i, 2] * M[2, 1]
        q02 = L9[i, 0] * M[0, 2] + L9[i, 1] * M[1, 2] + L9[i, 2] * M[2, 2]
        q10 = L9[i, 3] * M[0, 0] + L9[i, 4] * M[1, 0] + L9[i, 5] * M[2, 0]
        q11 = L9[i, 3] * M[0, 1] + L9[i, 4] * M[1, 1] + L9[i, 5] * M[2, 1]
        q12 = L9[i, 3] * M[0, 2] + L9[i, 4] * M[1, 2] + L9[i, 5] * M[2, 2]
        q20 = L9[i, 6] * M[0, 0] + L9[i, 7] * M[1, 0] + L9[i, 8] * M[2, 0]
        q21 = L9[i, 6] * M[0, 1] + L9[i, 7] * M[1, 1] + L9[i, 8] * M[2, 1]
        q22 = L9[i, 6] * M[0, 2] + L9[i, 7] * M[1, 2] + L9[i, 8] * M[2, 2]
        # -(q_0 [e_0]x + q_1 [e_1]x + q_2 [e_2]x) written out (factors._SKEW_E)
        H[i, 0] = q12 - q21
        H[i, 1] = q20 - q02
        H[i, 2] = q01 - q10
        for a in range(3):
            H[i, 3 + a] = L3[i, 0] * M[0, a] + L3[i, 1] * M[1, a] + L3[i, 2] * M[2, a]
    return e, H


@njit
def pose_euler_jacobian(M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (3,), theta (3,), J (6,6)) of a 4x4 pose matrix: J = [[0, R], [E(theta)^-1 R, 0]], the map from the
    Pose3 tangent [omega, v] to [t, theta] (tangent.euler_from_tangent_jacobian)."""
    o, p, k = _euler(M)
    t = np.empty(3)
    th = np.empty(3)
    for i in range(3):
        t[i] = M[i, 3]
    th[0], th[1], th[2] = o, p, k
    J = np.zeros((6, 6))
    for r in range(3):
        for c in range(3):
            J[r, 3 + c] = M[r, c]
    _rate_block(M, p, k, 1.0, J, 3, 0)
    return t, th, J


#: gram_root: a pivot <= GRAM_TOLERANCE * (its diagonal entry of A^T A) is zero (that row is dropped)
GRAM_TOLERANCE = 1e-14


@njit
def gram_root_kernel(G: np.ndarray, tol: float) -> np.ndarray:
    """Rows (r, n) of the upper Cholesky factor of the PSD matrix G (n, n), rows of zero pivots dropped:
    R^T R = G (up to rounding; a zero pivot's column of the Schur complement is zero for a PSD G)."""
    n = G.shape[0]
    R = np.zeros((n, n))
    keep = np.zeros(n, dtype=np.bool_)
    for j in range(n):
        s = G[j, j]
        for i in range(j):
            s -= R[i, j] * R[i, j]
        if not (s > tol * G[j, j]) or s <= 0.0:
            continue
        d = np.sqrt(s)
        R[j, j] = d
        keep[j] = True
        for c in range(j + 1, n):
            t = G[j, c]
            for i in range(j):
                t -= R[i, j] * R[i, c]
            R[j, c] = t / d
    r = 0
    for j in range(n):
        if keep[j]:
            r += 1
    out = np.empty((r, n))
    q = 0
    for j in range(n):
        if keep[j]:
            for c in range(n):
                out[q, c] = R[j, c]
            q += 1
    return out


def gram_root_numpy(G: np.ndarray, tol: float) -> np.ndarray:
    """The numpy reference of gram_root_kernel."""
    n = G.shape[0]
    R = np.zeros((n, n))
    keep = np.zeros(n, dtype=bool)
    for j in range(n):
        s = G[j, j] - R[:j, j] @ R[:j, j]
        if not (s > tol * G[j, j]) or s <= 0.0:
            continue
        R[j, j] = np.sqrt(s)
        keep[j] = True
        R[j, j + 1:] = (G[j, j + 1:] - R[:j, j] @ R[:j, j + 1:]) / R[j, j]
    return R[keep]


def gram_root(A: np.ndarray, kernels: bool | None = None, tol: float = GRAM_TOLERANCE) -> np.ndarray:
    """Rows (r, n), r <= n, with |R x|^2 = |A x|^2 for all x (A (N, n)): Cholesky of A^T A."""
    G = np.ascontiguousarray(A.T @ A)
    if use_kernels(kernels):
        return gram_root_kernel(G, float(tol))
    return gram_root_numpy(G, float(tol))
