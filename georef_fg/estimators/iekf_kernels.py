"""numba kernels of the IEKF iteration (georef_fg.estimators.iekf; its numpy code is the reference, see
tests/test_iekf_kernels.py).

`fixed_normal_equations` accumulates, for the point rows on fixed (model / DTM) planes, the 7x7 matrix E^T E of
the whitened rows E_i = [A_pose,i | h_i] / sigma_i without forming E: A_pose,i = [n_i^T, n_i^T dR_j p_b,i]
(dimensionless for t, metres per radian for theta), h_i = n_i^T (t + R p_b,i) - d_i (m), world frame.

`fixed_epoch` is the whole measurement update of one epoch whose state has no constraint planes (the state is
the 12 kinematic components x = [t, theta, v_t, v_theta]) and whose assignment has only fixed planes: the
innovation gates (pose information per block, points), the iterated implicit update in the push-through form
and the posterior P+ = L (I + L_o^T J L_o)^-1 L^T, in one call (iekf._Run._update and _gate / _gate_pose are
the reference; the same formulas, the same order of decisions).
"""
from __future__ import annotations

import math

import numpy as np

from georef_fg._numba import njit

__all__ = ["fixed_normal_equations", "fixed_epoch", "predict", "rotation_and_rates", "warm_up",
           "STATUS_OK", "STATUS_CHOLESKY", "STATUS_SINGULAR"]

#: fixed_epoch status: done; P^- not numerically positive definite (the caller forms the posterior with its
#: jitter-lifted Cholesky from the returned information J); the iteration matrix was singular (LinAlgError)
STATUS_OK, STATUS_CHOLESKY, STATUS_SINGULAR = 0, 1, 2
_TWO_PI = 2.0 * math.pi


@njit
def fixed_normal_equations(np9w: np.ndarray, nw: np.ndarray, offw: np.ndarray, t: np.ndarray, M9: np.ndarray
                           ) -> np.ndarray:
    """JJ7 (7,7) = E^T E with E (N,7) = _FixedRows.whitened(t, M9): np9w (N,9) = whitened n (x) p_b rows,
    nw (N,>=3) whitened normals in its first three columns (the _FixedRows.E buffer), offw (N,) whitened
    offsets (m), t (3,) m, M9 (9,4) = iekf.rotation_jacobian9."""
    N = np9w.shape[0]
    JJ = np.zeros((7, 7))
    e = np.empty(7)
    for i in range(N):
        for k in range(4):
            acc = 0.0
            for a in range(9):
                acc += np9w[i, a] * M9[a, k]
            if k == 0:
                g0 = acc
            else:
                e[2 + k] = acc
        e[0], e[1], e[2] = nw[i, 0], nw[i, 1], nw[i, 2]
        e[6] = e[0] * t[0] + e[1] * t[1] + e[2] * t[2] + g0 - offw[i]
        for r in range(7):
            er = e[r]
            for c in range(r, 7):
                JJ[r, c] += er * e[c]
    for r in range(7):
        for c in range(r):
            JJ[r, c] = JJ[c, r]
    return JJ


@njit
def rotation_and_rates(o: float, p: float, k: float, Rk: np.ndarray) -> None:
    """Rk (4,3,3) <- [R, dR/domega, dR/dphi, dR/dkappa] of R(theta) = Rz(kappa) Ry(phi) Rx(omega), the values
    (and arithmetic) of iekf.rotation_jacobian9, whose column j is Rk[j] in row-major order."""
    co, so, cp, sp, ck, sk = math.cos(o), math.sin(o), math.cos(p), math.sin(p), math.cos(k), math.sin(k)
    spso, spco = sp * so, sp * co
    Rk[0, 0, 0], Rk[1, 0, 0], Rk[2, 0, 0], Rk[3, 0, 0] = ck * cp, 0.0, -ck * sp, -sk * cp
    Rk[0, 0, 1], Rk[1, 0, 1], Rk[2, 0, 1], Rk[3, 0, 1] = (ck * spso - sk * co, ck * spco + sk * so, ck * cp * so,
                                                          -sk * spso - ck * co)
    Rk[0, 0, 2], Rk[1, 0, 2], Rk[2, 0, 2], Rk[3, 0, 2] = (ck * spco + sk * so, -ck * spso + sk * co, ck * cp * co,
                                                          -sk * spco + ck * so)
    Rk[0, 1, 0], Rk[1, 1, 0], Rk[2, 1, 0], Rk[3, 1, 0] = sk * cp, 0.0, -sk * sp, ck * cp
    Rk[0, 1, 1], Rk[1, 1, 1], Rk[2, 1, 1], Rk[3, 1, 1] = (sk * spso + ck * co, sk * spco - ck * so, sk * cp * so,
                                                          ck * spso - sk * co)
    Rk[0, 1, 2], Rk[1, 1, 2], Rk[2, 1, 2], Rk[3, 1, 2] = (sk * spco - ck * so, -sk * spso - ck * co, sk * cp * co,
                                                          ck * spco + sk * so)
    Rk[0, 2, 0], Rk[1, 2, 0], Rk[2, 2, 0], Rk[3, 2, 0] = -sp, 0.0, -cp, 0.0
    Rk[0, 2, 1], Rk[1, 2, 1], Rk[2, 2, 1], Rk[3, 2, 1] = cp * so, cp * co, -sp * so, 0.0
    Rk[0, 2, 2], Rk[1, 2, 2], Rk[2, 2, 2], Rk[3, 2, 2] = cp * co, -cp * so, -sp * co, 0.0


@njit
def _wrap(a: float) -> float:
    """state.wrap_fast of one angle (rad) into [-pi, pi)."""
    return (a + math.pi) % _TWO_PI - math.pi


@njit
def _row(pb: np.ndarray, nrm: np.ndarray, off: np.ndarray, i: int, w: float, t: np.ndarray, Rk: np.ndarray,
         e: np.ndarray) -> None:
    """e (7,) <- [A_pose,i | h_i] * w (w = 1/sigma_i whitens, 1 gives the raw row)."""
    p0, p1, p2 = pb[i, 0], pb[i, 1], pb[i, 2]
    n0, n1, n2 = nrm[i, 0] * w, nrm[i, 1] * w, nrm[i, 2] * w
    e[0], e[1], e[2] = n0, n1, n2
    for k in range(4):
        q0 = Rk[k, 0, 0] * p0 + Rk[k, 0, 1] * p1 + Rk[k, 0, 2] * p2
        q1 = Rk[k, 1, 0] * p0 + Rk[k, 1, 1] * p1 + Rk[k, 1, 2] * p2
        q2 = Rk[k, 2, 0] * p0 + Rk[k, 2, 1] * p1 + Rk[k, 2, 2] * p2
        g = n0 * q0 + n1 * q1 + n2 * q2
        if k == 0:
            e[6] = n0 * t[0] + n1 * t[1] + n2 * t[2] + g - off[i] * w
        else:
            e[2 + k] = g


@njit
def _cholesky(A: np.ndarray, L: np.ndarray) -> bool:
    """L (n,n) lower <- Cholesky factor of the symmetric A (lower triangle read); False if not positive
    definite."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit
def _solve(S: np.ndarray, b: np.ndarray, y: np.ndarray) -> bool:
    """y <- S^-1 b by Gaussian elimination with partial pivoting (S, b overwritten); False if singular."""
    n = S.shape[0]
    for c in range(n):
        piv = c
        big = abs(S[c, c])
        for r in range(c + 1, n):
            if abs(S[r, c]) > big:
                big = abs(S[r, c])
                piv = r
        if big == 0.0:
            return False
        if piv != c:
            for k in range(n):
                S[c, k], S[piv, k] = S[piv, k], S[c, k]
            b[c], b[piv] = b[piv], b[c]
        inv = 1.0 / S[c, c]
        for r in range(c + 1, n):
            f = S[r, c] * inv
            if f != 0.0:
                for k in range(c + 1, n):
                    S[r, k] -= f * S[c, k]
                b[r] -= f * b[c]
    for r in range(n - 1, -1, -1):
        s = b[r]
        for k in range(r + 1, n):
            s -= S[r, k] * y[k]
        y[r] = s / S[r, r]
    return True


@njit
def _posterior(L: np.ndarray, J: np.ndarray, no: int, Pp: np.ndarray) -> bool:
    """Pp (u,u) <- L (I + L_o^T J L_o)^-1 L^T with P^- = L L^T and the observed components o = 0..no-1:
    with I + L_o^T J L_o = C C^T (Cholesky) and Y = L C^-T, Pp = Y Y^T (symmetric by construction)."""
    u = L.shape[0]
    JL = np.zeros((no, u))                       # J L_o
    for a in range(no):
        for c in range(u):
            s = 0.0
            for b in range(no):
                s += J[a, b] * L[b, c]
            JL[a, c] = s
    M = np.empty((u, u))
    for r in range(u):
        for c in range(r + 1):
            s = 0.0
            for a in range(no):
                s += L[a, r] * JL[a, c]
            M[r, c] = s
            M[c, r] = s
        M[r, r] += 1.0
    C = np.empty((u, u))
    if not _cholesky(M, C):
        return False
    Y = np.empty((u, u))                          # rows y_i of Y solve C y_i^T = l_i^T (forward)
    for i in range(u):
        for r in range(u):
            s = L[i, r]
            for k in range(r):
                s -= C[r, k] * Y[i, k]
            Y[i, r] = s / C[r, r]
    for i in range(u):
        for j in range(i + 1):
            s = 0.0
            for k in range(u):
                s += Y[i, k] * Y[j, k]
            Pp[i, j] = s
            Pp[j, i] = s
    return True


@njit
def fixed_epoch(pb: np.ndarray, nrm: np.ndarray, off: np.ndarray, sigma: np.ndarray, pidx: np.ndarray,
                n_planes: int, x_minus: np.ndarray, P_minus: np.ndarray, has_obs: bool, z_t: np.ndarray,
                z_th: np.ndarray, sigma_pos: float, sigma_ori: float, gate_k: float, max_iter: int, tol: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, int, int, int, int, int]:
    """One IEKF measurement update on fixed planes, state without constraint planes (u = x_minus.size).

    pb (N,3) body points m, nrm (N,3) world unit normals, off (N,) plane offsets m, sigma (N,) point sigmas m,
    pidx (N,) int64 plane of each point in [0, n_planes); x_minus (u,), P_minus (u,u) the prediction; the pose
    information z = [z_t, z_th] (m, rad) with sigmas sigma_pos m, sigma_ori rad if has_obs; gate_k > 0: the
    innovation gates of iekf._Run._gate_pose / _gate at x^- (<= 0: none); max_iter, tol as IEKFConfig.

    Returns (x+ (u,), P+ (u,u), J (6,6) the information of the last iteration, used (n_planes,) bool the
    planes with a point not gated, iterations, points not gated, planes used, pose blocks gated (0-2), status
    STATUS_*, 1 if there was nothing to update (no rows after the pose gate and no pose information: x+, P+
    are the prediction) else 0).
    """
    N = pb.shape[0]
    u = x_minus.shape[0]
    keep = np.ones(N, dtype=np.bool_)
    J = np.zeros((6, 6))
    w_obs = np.zeros(6)
    pose_gated = 0
    if has_obs:
        ok_t = True
        ok_th = True
        if gate_k > 0.0:
            for j in range(3):
                if not abs(z_t[j] - x_minus[j]) <= gate_k * math.sqrt(P_minus[j, j] + sigma_pos * sigma_pos):
                    ok_t = False
                if not abs(_wrap(z_th[j] - x_minus[3 + j])) <= gate_k * math.sqrt(P_minus[3 + j, 3 + j]
                                                                                  + sigma_ori * sigma_ori):
                    ok_th = False
            pose_gated = (0 if ok_t else 1) + (0 if ok_th else 1)
            if not ok_t and not ok_th:
                has_obs = False
        if has_obs:
            wt = 1.0 / (sigma_pos * sigma_pos) if ok_t else 0.0
            wr = 1.0 / (sigma_ori * sigma_ori) if ok_th else 0.0
            for j in range(3):
                w_obs[j] = wt
                w_obs[3 + j] = wr
    used = np.zeros(n_planes, dtype=np.bool_)
    if N == 0 and not has_obs:
        return x_minus.copy(), P_minus.copy(), J, used, 0, 0, 0, pose_gated, STATUS_OK, 1
    Rk = np.empty((4, 3, 3))
    e = np.empty(7)
    n_rows = N
    if gate_k > 0.0 and N > 0:                   # |h(x^-)| <= k sqrt(a P^-_pose a^T + sigma^2)
        rotation_and_rates(x_minus[3], x_minus[4], x_minus[5], Rk)
        n_rows = 0
        for i in range(N):
            _row(pb, nrm, off, i, 1.0, x_minus, Rk, e)
            s = sigma[i] * sigma[i]
            for a in range(6):
                acc = 0.0
                for b in range(6):
                    acc += e[b] * P_minus[b, a]
                s += acc * e[a]
            keep[i] = abs(e[6]) <= gate_k * math.sqrt(s)
            if keep[i]:
                n_rows += 1
    n_used = 0
    for i in range(N):
        if keep[i] and not used[pidx[i]]:
            used[pidx[i]] = True
            n_used += 1
    # The whitened row of point i at x_m is linear in z_i = [n_i / sigma_i, vec(n_i p_b,i^T) / sigma_i,
    # d_i / sigma_i] (13): e_i = T(x_m) z_i (see _row: n^T dR p = vec(dR) . vec(n p^T)), so the normal
    # equations of every iteration are T (sum_i z_i z_i^T) T^T: one pass over the points per epoch.
    Z = np.zeros((13, 13))
    if n_rows:
        z = np.empty(13)
        for i in range(N):
            if not keep[i]:
                continue
            w = 1.0 / sigma[i]
            p0, p1, p2 = pb[i, 0], pb[i, 1], pb[i, 2]
            for a in range(3):
                na = nrm[i, a] * w
                z[a] = na
                z[3 + 3 * a] = na * p0
                z[4 + 3 * a] = na * p1
                z[5 + 3 * a] = na * p2
            z[12] = off[i] * w
            for r in range(13):
                zr = z[r]
                for c in range(r, 13):
                    Z[r, c] += zr * z[c]
        for r in range(13):
            for c in range(r):
                Z[r, c] = Z[c, r]
    T = np.zeros((7, 13))
    for a in range(3):
        T[a, a] = 1.0
    T[6, 12] = -1.0
    TZ = np.empty((7, 13))
    n_iter = 1 if n_rows == 0 else max_iter
    xm = x_minus.copy()
    x_new = np.empty(u)
    JJ = np.zeros((7, 7))
    S = np.empty((6, 6))
    b = np.empty(6)
    y = np.empty(6)
    iterations = 0
    for it in range(n_iter):
        iterations = it + 1
        if n_rows:                                # JJ[:6] = T Z T^T (rows of J and the gradient)
            rotation_and_rates(xm[3], xm[4], xm[5], Rk)
            for a in range(9):
                ia, ja = a // 3, a % 3
                for k in range(1, 4):
                    T[2 + k, 3 + a] = Rk[k, ia, ja]
                T[6, 3 + a] = Rk[0, ia, ja]
            for a in range(3):
                T[6, a] = xm[a]
            for r in range(7):
                for c in range(13):
                    acc = 0.0
                    for k in range(13):
                        acc += T[r, k] * Z[k, c]
                    TZ[r, c] = acc
            for r in range(6):
                for c in range(r, 7):
                    acc = 0.0
                    for k in range(13):
                        acc += TZ[r, k] * T[c, k]
                    JJ[r, c] = acc
                    if c < 6:
                        JJ[c, r] = acc
        for r in range(6):
            for c in range(6):
                J[r, c] = JJ[r, c]
            b[r] = JJ[r, 6]
        if has_obs:                               # h_pose(x_m) = [t, theta] - z, angle wrapped
            for j in range(3):
                J[j, j] += w_obs[j]
                J[3 + j, 3 + j] += w_obs[3 + j]
                b[j] += w_obs[j] * (xm[j] - z_t[j])
                b[3 + j] += w_obs[3 + j] * _wrap(xm[3 + j] - z_th[j])
        for r in range(6):                        # b = grad + J (x^- - x_m)_o; S = I + J P^-_oo
            acc = b[r]
            for c in range(6):
                acc += J[r, c] * (x_minus[c] - xm[c])
            b[r] = acc
            for c in range(6):
                s = 0.0
                for k in range(6):
                    s += J[r, k] * P_minus[k, c]
                S[r, c] = s
            S[r, r] += 1.0
        if not _solve(S, b, y):
            return xm, P_minus.copy(), J, used, iterations, n_rows, n_used, pose_gated, STATUS_SINGULAR, 0
        change = 0.0
        for r in range(u):                        # x_{m+1} = x^- - P^-_{:,o} S^-1 b
            acc = 0.0
            for c in range(6):
                acc += P_minus[r, c] * y[c]
            x_new[r] = x_minus[r] - acc
            d = abs(x_new[r] - xm[r])
            if d > change:
                change = d
        xm[:] = x_new
        if change < tol:
            break
    for j in range(3, 6):
        xm[j] = _wrap(xm[j])
    L = np.empty((u, u))
    Pp = np.empty((u, u))
    if not _cholesky(P_minus, L) or not _posterior(L, J, 6, Pp):
        return xm, P_minus.copy(), J, used, iterations, n_rows, n_used, pose_gated, STATUS_CHOLESKY, 0
    return xm, Pp, J, used, iterations, n_rows, n_used, pose_gated, STATUS_OK, 0


@njit
def predict(x: np.ndarray, P: np.ndarray, F: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """state.SystemModel.predict with its F, Q: x^- = F x (Euler angles x[3:6] wrapped), P^- = F P F^T + Q."""
    u = x.shape[0]
    xp = np.empty(u)
    for r in range(u):
        acc = 0.0
        for c in range(u):
            acc += F[r, c] * x[c]
        xp[r] = acc
    for j in range(3, 6):
        xp[j] = _wrap(xp[j])
    FP = np.empty((u, u))
    for r in range(u):
        for c in range(u):
            acc = 0.0
            for k in range(u):
                acc += F[r, k] * P[k, c]
            FP[r, c] = acc
    Pp = np.empty((u, u))
    for r in range(u):
        for c in range(u):
            acc = 0.0
            for k in range(u):
                acc += FP[r, k] * F[c, k]
            Pp[r, c] = acc + Q[r, c]
    return xp, Pp


def warm_up() -> None:
    """Compile (or load from the cache) the kernels with the argument types the IEKF uses."""
    fixed_normal_equations(np.zeros((2, 9)), np.zeros((2, 7)), np.zeros(2), np.zeros(3), np.zeros((9, 4)))
    predict(np.zeros(12), np.eye(12), np.eye(12), np.eye(12))
    z = np.zeros(3)
    fixed_epoch(np.zeros((2, 3)), np.ones((2, 3)), np.zeros(2), np.ones(2), np.zeros(2, dtype=np.int64), 1,
                np.zeros(12), np.eye(12), True, z, z, 1.0, 0.1, 3.0, 2, 1e-4)
