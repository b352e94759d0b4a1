"""numba kernels of the fused iSAM2 window filter (graph.fast_window; the reference is the gtsam-based
graph.incremental.WindowFilter loop, tests/test_isam2_filter.py compares both).

One epoch of the window filter without constraint planes and robust kernels is three calls:

- :func:`predict`: x^- = F x, P^- = F J P J^T F^T + Sigma_ww (builder.GraphBuilder.predict);
- :func:`gram13`: G = A^T A (13, 13) of the point rows a_i = [p_i0 n_i, p_i1 n_i, p_i2 n_i, n_i, d_i] / sigma_i
  (factors.point_plane_sufficient_rows reduces the same rows to the Cholesky factor of G; the cost of the group
  is |L v - c|^2 = v^T G12 v - 2 v^T g + const, v = [vec(R), t], so G holds the group's cost, gradient and
  Gauss-Newton Hessian);
- :func:`window_epoch`: the update and the extra updates of graph.incremental (iSAM2's relinearisation rule for
  the newest pose, V never; the previous state and the prior held at their linearisation point), each update the
  Gauss-Newton system of the epoch's factors (prior on the previous state, constant-velocity motion, Euler pose
  priors, velocity prior, point group) eliminated with the previous state first (factor_kernels.schur_solve);
  returns the estimate, the joint covariance of (X(k), V(k)) and their marginal information (the next prior).

Pose3 retract / local coordinates are gtsam's (this gtsam is built with the exponential map: retract =
T Exp(xi), local = Log(T1^-1 T2)); written out here (Rodrigues, the SO(3) left Jacobian) so no gtsam object is
made inside the loop. Jacobians are w.r.t. the Pose3 tangent [omega, v] (factors module docstring):
d vec(R Exp(omega)) = -blockdiag(R, R, R) [e_j]x omega, d t = R v.
"""
from __future__ import annotations

import math

import numpy as np

from georef_fg._numba import njit
from georef_fg.estimators.graph.factor_kernels import (_euler, _wrap, constant_velocity_rows, euler_prior_rows,
                                                        pose_euler_jacobian, schur_solve_kernel)

__all__ = ["rot_exp", "pose_retract", "pose_local", "ypr_matrix", "predict", "gram13", "group_normal_equations",
           "window_epoch", "output_pose", "warm_up"]


@njit
def rot_exp(w: np.ndarray) -> np.ndarray:
    """Rot3::Expmap(w) (3,3), Rodrigues."""
    th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    if th2 > 1e-12:
        th = math.sqrt(th2)
        A = math.sin(th) / th
        B = (1.0 - math.cos(th)) / th2
    else:
        A = 1.0 - th2 / 6.0
        B = 0.5 - th2 / 24.0
    x, y, z = w[0], w[1], w[2]
    R = np.empty((3, 3))                              # I + A [w]x + B [w]x^2, [w]x^2 = w w^T - |w|^2 I
    R[0, 0] = 1.0 + B * (x * x - th2)
    R[1, 1] = 1.0 + B * (y * y - th2)
    R[2, 2] = 1.0 + B * (z * z - th2)
    R[0, 1] = -A * z + B * x * y
    R[1, 0] = A * z + B * x * y
    R[0, 2] = A * y + B * x * z
    R[2, 0] = -A * y + B * x * z
    R[1, 2] = -A * x + B * y * z
    R[2, 1] = A * x + B * y * z
    return R


@njit
def pose_retract(M: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """M Exp(xi) (4,4) for the Pose3 tangent xi = [omega, v] (gtsam Pose3.retract = Expmap composition)."""
    w = xi[0:3]
    v = xi[3:6]
    th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    if th2 > 1e-12:
        th = math.sqrt(th2)
        B = (1.0 - math.cos(th)) / th2
        C = (1.0 - math.sin(th) / th) / th2
    else:
        B = 0.5 - th2 / 24.0
        C = 1.0 / 6.0 - th2 / 120.0
    wxv = np.array([w[1] * v[2] - w[2] * v[1], w[2] * v[0] - w[0] * v[2], w[0] * v[1] - w[1] * v[0]])
    wwv = np.array([w[1] * wxv[2] - w[2] * wxv[1], w[2] * wxv[0] - w[0] * wxv[2], w[0] * wxv[1] - w[1] * wxv[0]])
    dt = v + B * wxv + C * wwv                        # left Jacobian of SO(3) times v
    dR = rot_exp(w)
    out = np.zeros((4, 4))
    for i in range(3):
        for j in range(3):
            s = 0.0
            for m in range(3):
                s += M[i, m] * dR[m, j]
            out[i, j] = s
        s = M[i, 3]
        for m in range(3):
            s += M[i, m] * dt[m]
        out[i, 3] = s
    out[3, 3] = 1.0
    return out


@njit
def pose_local(M1: np.ndarray, M2: np.ndarray) -> np.ndarray:
    """Log(M1^-1 M2) (6,) = gtsam Pose3.localCoordinates (Pose3::Logmap, Rot3::Logmap away from pi)."""
    R = np.empty((3, 3))
    t = np.empty(3)
    for i in range(3):
        for j in range(3):
            s = 0.0
            for m in range(3):
                s += M1[m, i] * M2[m, j]
            R[i, j] = s
        s = 0.0
        for m in range(3):
            s += M1[m, i] * (M2[m, 3] - M1[m, 3])
        t[i] = s
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    tr3 = tr - 3.0
    if tr3 < -1e-6:
        c = 0.5 * (tr - 1.0)
        if c < -1.0:
            c = -1.0
        th = math.acos(c)
        mag = th / (2.0 * math.sin(th)) if math.sin(th) > 1e-12 else 0.5
    else:
        mag = 0.5 - tr3 / 12.0 + tr3 * tr3 / 60.0
    w = np.array([mag * (R[2, 1] - R[1, 2]), mag * (R[0, 2] - R[2, 0]), mag * (R[1, 0] - R[0, 1])])
    out = np.empty(6)
    out[0:3] = w
    th = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if th < 1e-10:
        out[3:6] = t
        return out
    u = w / th
    Wt = np.array([u[1] * t[2] - u[2] * t[1], u[2] * t[0] - u[0] * t[2], u[0] * t[1] - u[1] * t[0]])
    WWt = np.array([u[1] * Wt[2] - u[2] * Wt[1], u[2] * Wt[0] - u[0] * Wt[2], u[0] * Wt[1] - u[1] * Wt[0]])
    f = 1.0 - th / (2.0 * math.tan(0.5 * th))
    for i in range(3):
        out[3 + i] = t[i] - 0.5 * th * Wt[i] + f * WWt[i]
    return out


@njit
def ypr_matrix(o: float, p: float, k: float) -> np.ndarray:
    """Rz(k) Ry(p) Rx(o) (3,3) = gtsam Rot3.Ypr(k, p, o) (factors.pose_from_euler)."""
    co, so, cp, sp, ck, sk = math.cos(o), math.sin(o), math.cos(p), math.sin(p), math.cos(k), math.sin(k)
    R = np.empty((3, 3))
    R[0, 0], R[0, 1], R[0, 2] = ck * cp, ck * sp * so - sk * co, ck * sp * co + sk * so
    R[1, 0], R[1, 1], R[1, 2] = sk * cp, sk * sp * so + ck * co, sk * sp * co - ck * so
    R[2, 0], R[2, 1], R[2, 2] = -sp, cp * so, cp * co
    return R


@njit
def predict(M: np.ndarray, v: np.ndarray, C: np.ndarray, dt: float, Q: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M^- (4,4), P^- (12,12) Euler [t, theta, v_t, v_theta], theta^- (3,) = the Euler angles of M^-'s rotation)
    of builder.GraphBuilder.predict: t + dt v_t, theta + dt v_theta, P^- = T C T^T + Q with
    T = [[J, dt I], [0, I]], J the tangent -> [t, theta] map at M, C the joint (X, V) covariance (tangent)."""
    t, th, J = pose_euler_jacobian(M)
    Mp = np.zeros((4, 4))
    Mp[0:3, 0:3] = ypr_matrix(th[0] + dt * v[3], th[1] + dt * v[4], th[2] + dt * v[5])
    for i in range(3):
        Mp[i, 3] = t[i] + dt * v[i]
    Mp[3, 3] = 1.0
    T = np.zeros((12, 12))
    T[0:6, 0:6] = J
    for i in range(6):
        T[i, 6 + i] = dt
        T[6 + i, 6 + i] = 1.0
    TC = _matmul(T, C)
    Pp = _matmul_bt(TC, T)
    P = np.empty((12, 12))
    for i in range(12):
        for j in range(12):
            P[i, j] = 0.5 * ((Pp[i, j] + Q[i, j]) + (Pp[j, i] + Q[j, i]))
    o, p, k = _euler(Mp)
    return Mp, P, np.array([o, p, k])


@njit
def _flush(G: np.ndarray, S: np.ndarray, n: np.ndarray, d: float) -> None:
    """G += the rows of points with moment S = sum r r^T, r = [p w, w] (4,4), on the plane (n, d)."""
    for j in range(4):
        for m in range(3):
            r = 3 * j + m
            for j2 in range(j, 4):
                sjj = S[j, j2]
                for m2 in range(3):
                    c = 3 * j2 + m2
                    if c < r:
                        continue
                    G[r, c] += sjj * n[m] * n[m2]
            G[r, 12] += S[j, 3] * n[m] * d
    G[12, 12] += S[3, 3] * d * d


@njit
def gram13(pb: np.ndarray, n: np.ndarray, d: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """G = A^T A (13, 13), rows a_i = [p_i0 n_i, p_i1 n_i, p_i2 n_i, n_i, d_i] / sigma_i (factor_kernels.
    sufficient_matrix), without forming A: a_i = [r_i (x) n_i, d_i w_i] with r_i = [p_i, 1] w_i, w_i = 1/sigma_i,
    so a run of points on the same plane (n, d) (an assignment lists each plane's points together) contributes
    kron(sum r r^T, n n^T) and its d terms: 10 products per point, one 13 x 13 update per run."""
    G = np.zeros((13, 13))
    S = np.zeros((4, 4))
    nc = np.zeros(3)
    dc = 0.0
    N = pb.shape[0]
    for i in range(N):
        if i == 0 or n[i, 0] != nc[0] or n[i, 1] != nc[1] or n[i, 2] != nc[2] or d[i] != dc:
            if i > 0:
                _flush(G, S, nc, dc)
                S[:, :] = 0.0
            nc[0], nc[1], nc[2] = n[i, 0], n[i, 1], n[i, 2]
            dc = d[i]
        w = 1.0 / sigma[i]
        r0, r1, r2 = pb[i, 0] * w, pb[i, 1] * w, pb[i, 2] * w
        S[0, 0] += r0 * r0
        S[0, 1] += r0 * r1
        S[0, 2] += r0 * r2
        S[0, 3] += r0 * w
        S[1, 1] += r1 * r1
        S[1, 2] += r1 * r2
        S[1, 3] += r1 * w
        S[2, 2] += r2 * r2
        S[2, 3] += r2 * w
        S[3, 3] += w * w
    if N > 0:
        _flush(G, S, nc, dc)
    for r in range(13):
        for c in range(r):
            G[r, c] = G[c, r]
    return G


@njit
def group_normal_equations(M: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(H (6,6), eta (6,), cost) of a point group with Gram matrix G at pose M: the residual is e = L v - c with
    L^T L = G[0:12, 0:12], L^T c = G[0:12, 12], v = [vec(R), t]; J = L D, D = dv/d[omega, v] (12,6)
    (-R [e_j]x for the columns of R, R for t): H = D^T G12 D = J^T J, eta = -D^T (G12 v - g) = -J^T e,
    cost = |e|^2 = v^T G12 v - 2 g^T v + G[12, 12]."""
    D = np.zeros((12, 6))
    for j in range(3):
        for c in range(3):
            # column c of -R [e_j]x: -R (e_j x e_c) = -eps_{jcm} R[:, m]
            if c == j:
                continue
            m = 3 - j - c
            sgn = 1.0 if (c - j) % 3 == 1 else -1.0
            for i in range(3):
                D[3 * j + i, c] = -sgn * M[i, m]
    for i in range(3):
        for c in range(3):
            D[9 + i, 3 + c] = M[i, c]
    v = np.empty(12)
    for j in range(3):
        for i in range(3):
            v[3 * j + i] = M[i, j]
        v[9 + j] = M[j, 3]
    r = np.empty(12)                                  # G12 v - g
    cost = G[12, 12]
    for i in range(12):
        s = -G[i, 12]
        for j in range(12):
            s += G[i, j] * v[j]
        r[i] = s
        cost += v[i] * (s - G[i, 12])
    H = np.zeros((6, 6))
    eta = np.zeros(6)
    GD = np.zeros((12, 6))
    for i in range(12):
        for c in range(6):
            s = 0.0
            for j in range(12):
                s += G[i, j] * D[j, c]
            GD[i, c] = s
    for a in range(6):
        s = 0.0
        for i in range(12):
            s += D[i, a] * r[i]
        eta[a] = -s
        for c in range(a, 6):
            s = 0.0
            for i in range(12):
                s += D[i, a] * GD[i, c]
            H[a, c] = s
            H[c, a] = s
    return H, eta, cost


@njit
def _matmul(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A @ B written out (small matrices: numba's @ calls BLAS, whose threads cost more than the product)."""
    n, m = A.shape
    q = B.shape[1]
    out = np.zeros((n, q))
    for i in range(n):
        for k in range(m):
            a = A[i, k]
            if a != 0.0:
                for j in range(q):
                    out[i, j] += a * B[k, j]
    return out


@njit
def _matmul_bt(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A @ B.T written out."""
    n, m = A.shape
    q = B.shape[0]
    out = np.empty((n, q))
    for i in range(n):
        for j in range(q):
            s = 0.0
            for k in range(m):
                s += A[i, k] * B[j, k]
            out[i, j] = s
    return out


@njit
def _add_weighted(A: np.ndarray, b: np.ndarray, J: np.ndarray, cols: np.ndarray, W: np.ndarray, e: np.ndarray
                  ) -> None:
    """A[cols, cols] += J^T W J, b[cols] -= J^T W e (J (r, len(cols)), W (r, r)); columns of J that are zero
    are skipped."""
    r, n = J.shape
    WJ = _matmul(W, J)
    nz = np.zeros(n, dtype=np.bool_)
    for j in range(n):
        for i in range(r):
            if J[i, j] != 0.0:
                nz[j] = True
                break
    for a in range(n):
        if not nz[a]:
            continue
        ca = cols[a]
        s = 0.0
        for i in range(r):
            s += WJ[i, a] * e[i]
        b[ca] -= s
        for c in range(a, n):
            if not nz[c]:
                continue
            s = 0.0
            for i in range(r):
                s += J[i, a] * WJ[i, c]
            A[ca, cols[c]] += s
            if c != a:
                A[cols[c], ca] += s


@njit
def _solve(p: int, Ap: np.ndarray, bp: np.ndarray, M0: np.ndarray, v0: np.ndarray, Mk: np.ndarray, vk: np.ndarray,
           dt: float, Wq: np.ndarray, G: np.ndarray, has_pts: bool, pt: np.ndarray, pth: np.ndarray,
           pw: np.ndarray, vp_obs: np.ndarray, vp_w: np.ndarray, has_vprior: bool, tol: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    n = p + 12
    A = np.zeros((n, n))
    b = np.zeros(n)
    if p > 0:
        for i in range(12):
            b[i] += bp[i]
            for j in range(12):
                A[i, j] += Ap[i, j]
        e, H0, H1 = constant_velocity_rows(M0, Mk, v0, vk, dt)
        J = np.zeros((12, 24))
        J[:, 0:6] = H0
        J[:, 12:18] = H1
        for i in range(6):
            J[i, 6 + i] = -dt                           # d e / d V(k-1): [-dt I; -I], d e / d V(k): [0; I]
            J[6 + i, 6 + i] = -1.0
            J[6 + i, 18 + i] = 1.0
        _add_weighted(A, b, J, np.arange(24), Wq, e)
    xs = np.arange(p, p + 6)
    for q in range(pt.shape[0]):
        e, J = euler_prior_rows(Mk, pt[q], pth[q])
        _add_weighted(A, b, J, xs, np.diag(pw[q]), e)
    if has_vprior:
        for i in range(6):
            A[p + 6 + i, p + 6 + i] += vp_w[i]
            b[p + 6 + i] -= vp_w[i] * (vk[i] - vp_obs[i])
    if has_pts:
        H, eta, _ = group_normal_equations(Mk, G)
        for i in range(6):
            b[p + i] += eta[i]
            for j in range(6):
                A[p + i, p + j] += H[i, j]
    return schur_solve_kernel(A, b, p, tol)


@njit
def window_epoch(p: int, Ap: np.ndarray, bp: np.ndarray, M0: np.ndarray, v0: np.ndarray, Mp: np.ndarray,
                 vp: np.ndarray, dt: float, Wq: np.ndarray, G: np.ndarray, has_pts: bool, pt: np.ndarray,
                 pth: np.ndarray, pw: np.ndarray, vp_obs: np.ndarray, vp_w: np.ndarray, has_vprior: bool,
                 thr: float, thr_t: float, tol: float, max_extra: int, skip: int, n_updates: int, piv_tol: float):
    """The update and extra updates of epoch k (graph.incremental: WindowFilter.update + _iterate).

    p: 12 (previous state X(k-1), V(k-1) with prior information Ap, bp on its tangent delta at M0, v0) or 0
    (first epoch); Mp, vp: the prediction (the linearisation point of X(k), V(k)); Wq = Sigma_ww^-1; G: the point
    group's Gram matrix (has_pts); pt, pth, pw (m, 3/3/6): Euler pose priors on X(k) (t, theta, 1/sigma^2);
    vp_obs, vp_w: prior on V(k) (has_vprior); thr, thr_t: relinearisation thresholds (rotation rad, translation m);
    tol, max_extra: the iteration rule; skip, n_updates: relinearize_skip and the update counter before this epoch.

    Returns (Mk (4,4) linearisation point of X(k), est (4,4), v_est (6,), C (12,12) joint covariance of
    (X(k), V(k)), Am (12,12), bm (12,) their marginal information at (Mk, vp), updates, n_updates, bad):
    bad >= 0 is the index of the zero pivot (0..p+11: X(k-1), V(k-1), X(k), V(k) in that order)."""
    Mk = Mp.copy()
    dx = np.zeros(6)
    n_updates += 1                       # first update: X(k) new (delta 0), nothing to relinearise
    x, C, Am, bm, bad = _solve(p, Ap, bp, M0, v0, Mk, vp, dt, Wq, G, has_pts, pt, pth, pw, vp_obs, vp_w,
                               has_vprior, piv_tol)
    if bad >= 0:
        return Mk, Mk, vp, C, Am, bm, 1, n_updates, bad
    dx[:] = x[p:p + 6]
    lin = Mp.copy()
    est = pose_retract(Mk, dx)
    n_upd = 1
    while n_upd <= max_extra:
        d = pose_local(lin, est)                       # builder.needs_relinearization
        big = False
        for i in range(3):
            if abs(d[i]) > thr or abs(d[3 + i]) > thr_t:
                big = True
        if not big:
            break
        o1, p1, k1 = _euler(lin)                       # builder.state_change
        o2, p2, k2 = _euler(est)
        ch = max(abs(_wrap(o2 - o1)), abs(_wrap(p2 - p1)), abs(_wrap(k2 - k1)))
        for i in range(3):
            ch = max(ch, abs(est[i, 3] - lin[i, 3]))
        if not ch >= tol:
            break
        n_updates += 1                                 # WindowFilter.update(): relinearise, solve
        if n_updates % skip == 0:
            big = False
            for i in range(3):
                if abs(dx[i]) > thr or abs(dx[3 + i]) > thr_t:
                    big = True
            if big:
                Mk = pose_retract(Mk, dx)
                dx[:] = 0.0
        x, C, Am, bm, bad = _solve(p, Ap, bp, M0, v0, Mk, vp, dt, Wq, G, has_pts, pt, pth, pw, vp_obs, vp_w,
                                   has_vprior, piv_tol)
        n_upd += 1
        if bad >= 0:
            return Mk, est, vp, C, Am, bm, n_upd, n_updates, bad
        dx[:] = x[p:p + 6]
        lin = est
        est = pose_retract(Mk, dx)
    v_est = vp + x[p + 6:p + 12]
    return Mk, est, v_est, C, Am, bm, n_upd, n_updates, -1


@njit
def output_pose(M: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """builder.pose_and_cov: (t, theta, J C[0:6, 0:6] J^T symmetrised) with J the tangent -> [t, theta] map."""
    t, th, J = pose_euler_jacobian(M)
    JC = _matmul(J, np.ascontiguousarray(C[0:6, 0:6]))
    Ce = _matmul_bt(JC, J)
    out = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            out[i, j] = 0.5 * (Ce[i, j] + Ce[j, i])
    return t, th, out


def warm_up() -> None:
    """Compile (or load from the cache) the kernels with the argument types graph.fast_window passes."""
    M = np.eye(4)
    v = np.zeros(6)
    C = np.eye(12)
    predict(M, v, C, 0.01, np.eye(12))
    G = gram13(np.zeros((2, 3)), np.ones((2, 3)), np.zeros(2), np.ones(2))
    pose_local(M, M)
    output_pose(M, C)
    for p in (0, 12):
        window_epoch(p, np.eye(12), np.zeros(12), M, v, M, v, 0.01, np.eye(12), G + np.eye(13), True,
                     np.zeros((1, 3)), np.zeros((1, 3)), np.ones((1, 6)), np.zeros(6), np.ones(6), True,
                     0.01, 0.2, 1e-4, 5, 1, 0, 1e-13)
