"""numba kernels of the per-point hot paths of `georef_fg.objectspace.assignment` (the numpy code there is the
reference; tests/test_assignment_kernels.py checks that both give the same assignments).

Frames and units as in assignment.py: world points p_w (local ENU, m), rotated lever arms q = R p_b (m),
Hesse planes n.p - d (world), pose covariance in [e, n, u, omega, phi, kappa] (m, rad).
Without numba (`georef_fg._numba.NUMBA_AVAILABLE` False) these are plain (slow) Python functions; the assigner
does not call them then.
"""
from __future__ import annotations

import math

import numpy as np

from georef_fg._numba import njit

__all__ = ["sigma_rows", "model_stage", "robust_contiguous", "grid_nearest", "ambiguous", "inside_general",
           "surface_outliers", "group_robust", "dtm_locate", "dtm_gate",
           "warm_up"]


@njit
def _sigma_one(q0: float, q1: float, q2: float, n0: float, n1: float, n2: float, C: np.ndarray,
               E: np.ndarray, x: np.ndarray) -> tuple[float, float]:
    """(var, var_rot) m^2 of one point: a = [n, (q x n) E] (6), var = a C a^T, var_rot = a_rot C_rot a_rot^T
    (C (6,6) pose covariance, E (3,3) = conventions.world_angular_rate_matrix; x (>= 6,) scratch)."""
    c0 = q1 * n2 - q2 * n1
    c1 = q2 * n0 - q0 * n2
    c2 = q0 * n1 - q1 * n0
    x[0], x[1], x[2] = n0, n1, n2
    for j in range(3):
        x[3 + j] = c0 * E[0, j] + c1 * E[1, j] + c2 * E[2, j]
    var_rot = 0.0
    for j in range(3, 6):
        acc = 0.0
        for k in range(3, 6):
            acc += x[k] * C[k, j]
        var_rot += acc * x[j]
    var = 0.0
    for j in range(6):
        acc = 0.0
        for k in range(6):
            acc += x[k] * C[k, j]
        var += acc * x[j]
    return var, var_rot


@njit
def sigma_rows(Q: np.ndarray, N: np.ndarray, A: np.ndarray, Ar: np.ndarray, sigma_ls: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """assignment._sigma_from_rotated with a covariance: (sigma (M,), sigma_rot (M,)) m for rotated lever
    arms Q (M,3) and normals N (M,3); A = the pose covariance C (6,6), Ar = E (3,3) (see _sigma_one)."""
    M = Q.shape[0]
    sig = np.empty(M)
    srot = np.empty(M)
    x = np.empty(6)
    ls2 = sigma_ls * sigma_ls
    for i in range(M):
        var, vr = _sigma_one(Q[i, 0], Q[i, 1], Q[i, 2], N[i, 0], N[i, 1], N[i, 2], A, Ar, x)
        var += ls2
        sig[i] = math.sqrt(var) if var > 0.0 else 0.0
        srot[i] = math.sqrt(vr) if vr > 0.0 else 0.0
    return sig, srot


@njit
def _min_edge(p0: float, p1: float, p2: float, f: int, half_w: np.ndarray, half_c: np.ndarray) -> float:
    """PolygonIndex.min_edge_distance of one point for facade f (m)."""
    mn = np.inf
    for k in range(half_w.shape[1]):
        v = p0 * half_w[f, k, 0] + p1 * half_w[f, k, 1] + p2 * half_w[f, k, 2] - half_c[f, k]
        if v < mn:
            mn = v
    return mn


@njit
def _inside_general(p0: float, p1: float, p2: float, f: int, origin: np.ndarray, u: np.ndarray, v: np.ndarray,
                    edge_start: np.ndarray, ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray,
                    buffer_m: float) -> bool:
    """PolygonIndex.inside of one point for facade f: even-odd rule in (u, v) and, for buffer_m > 0, squared
    distance to the nearest ring edge >= buffer_m^2 (same arithmetic as PolygonIndex.edge_stats)."""
    e0, e1 = edge_start[f], edge_start[f + 1]
    if e1 <= e0:
        return False
    r0, r1, r2 = p0 - origin[f, 0], p1 - origin[f, 1], p2 - origin[f, 2]
    x = r0 * u[f, 0] + r1 * u[f, 1] + r2 * u[f, 2]
    y = r0 * v[f, 0] + r1 * v[f, 1] + r2 * v[f, 2]
    cross = 0
    d2min = np.inf
    for e in range(e0, e1):
        eax, eay, ebx, eby = ax[e], ay[e], bx[e], by[e]
        ex, ey = ebx - eax, eby - eay
        if (eay > y) != (eby > y):
            if x < eax + (y - eay) * ex / ey:
                cross += 1
        if buffer_m > 0:
            len2 = ex * ex + ey * ey
            if len2 <= 0:
                len2 = 1.0
            dx, dy = x - eax, y - eay
            tt = (dx * ex + dy * ey) / len2
            if tt < 0.0:
                tt = 0.0
            elif tt > 1.0:
                tt = 1.0
            dx = dx - ex * tt
            dy = dy - ey * tt
            d2 = dx * dx + dy * dy
            if d2 < d2min:
                d2min = d2
    odd = (cross & 1) == 1
    if buffer_m <= 0:
        return odd
    return odd and d2min >= buffer_m * buffer_m


@njit
def model_stage(Pw: np.ndarray, Q: np.ndarray, fi: np.ndarray, normals: np.ndarray, d: np.ndarray,
                A: np.ndarray, Ar: np.ndarray, has_cov: bool, sigma_ls: float, gate_k: float,
                allowance: float, max_gate: float, half_w: np.ndarray, half_c: np.ndarray,
                convex: np.ndarray, buffer_m: float, origin: np.ndarray, u: np.ndarray, v: np.ndarray,
                edge_start: np.ndarray, ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Gate and convex polygon test of every point against its nearest facade fi (M,) (-1: none).

    Returns (cand (C,) int64 indices of the points with fi >= 0 that pass the gate and the polygon test
    (convex facades: the half-plane test min_k (w_k.p - c_k) >= buffer_m, PolygonIndex.inside_fast; others:
    the even-odd test with the edge distance, PolygonIndex.inside), s (C,) m, srot (C,) m,
    n_gate: points with fi >= 0 within the gate)."""
    M = Pw.shape[0]
    cand = np.empty(M, dtype=np.int64)
    s_out = np.empty(M)
    r_out = np.empty(M)
    x = np.empty(6)
    ls2 = sigma_ls * sigma_ls
    c = 0
    n_gate = 0
    for i in range(M):
        f = fi[i]
        if f < 0:
            continue
        p0, p1, p2 = Pw[i, 0], Pw[i, 1], Pw[i, 2]
        n0, n1, n2 = normals[f, 0], normals[f, 1], normals[f, 2]
        s = p0 * n0 + p1 * n1 + p2 * n2 - d[f]
        if has_cov:
            var, vr = _sigma_one(Q[i, 0], Q[i, 1], Q[i, 2], n0, n1, n2, A, Ar, x)
            var += ls2
            sig = math.sqrt(var) if var > 0.0 else 0.0
            srot = math.sqrt(vr) if vr > 0.0 else 0.0
        else:
            sig = sigma_ls
            srot = 0.0
        gate = gate_k * sig + allowance
        if gate > max_gate:
            gate = max_gate
        if not abs(s) <= gate:
            continue
        n_gate += 1
        if convex[f]:
            if not _min_edge(p0, p1, p2, f, half_w, half_c) >= buffer_m:
                continue
        elif not _inside_general(p0, p1, p2, f, origin, u, v, edge_start, ax, ay, bx, by, buffer_m):
            continue
        cand[c] = i
        s_out[c] = s
        r_out[c] = srot
        c += 1
    return cand[:c], s_out[:c], r_out[:c], n_gate


@njit
def _median_sorted(v: np.ndarray) -> float:
    n = v.size
    return 0.5 * (v[(n - 1) // 2] + v[n // 2])


@njit
def robust_contiguous(s: np.ndarray, counts: np.ndarray, k: float, floor_m: float, mad_to_sigma: float,
                      sigma_rot: np.ndarray) -> np.ndarray:
    """assignment._robust_contiguous: (M,) bool |s_i - median_g| <= k max(1.4826 MAD_g, floor_m, sigma_rot_i)
    for points s (M,) m grouped contiguously, group sizes counts (G,) > 0."""
    M = s.size
    keep = np.empty(M, dtype=np.bool_)
    dev = np.empty(M)
    buf = np.empty(M)
    start = 0
    for g in range(counts.size):
        m = counts[g]
        b = buf[:m]
        b[:] = s[start:start + m]
        b.sort()
        med = _median_sorted(b)
        for j in range(m):
            dev[start + j] = abs(s[start + j] - med)
        b[:] = dev[start:start + m]
        b.sort()
        mad = _median_sorted(b)
        scale = mad_to_sigma * mad
        if scale < floor_m:
            scale = floor_m
        for j in range(m):
            sc = scale
            if sigma_rot[start + j] > sc:
                sc = sigma_rot[start + j]
            keep[start + j] = dev[start + j] <= k * sc
        start += m
    return keep



@njit
def inside_general(P: np.ndarray, fi: np.ndarray, origin: np.ndarray, u: np.ndarray, v: np.ndarray,
                   edge_start: np.ndarray, ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray,
                   buffer_m: float) -> np.ndarray:
    """(M,) PolygonIndex.inside for world points P (M,3) and facades fi (M,)."""
    out = np.empty(P.shape[0], dtype=np.bool_)
    for i in range(P.shape[0]):
        out[i] = _inside_general(P[i, 0], P[i, 1], P[i, 2], fi[i], origin, u, v, edge_start, ax, ay, bx, by,
                                 buffer_m)
    return out


@njit
def _cell(p0: float, p1: float, x0: float, y0: float, inv_cell: float, gx: float, gy: float, nx: float) -> int:
    """FacadeGrid.cells of one point."""
    cx = math.floor((p0 - x0) * inv_cell)
    cy = math.floor((p1 - y0) * inv_cell)
    cx = min(max(cx, 0.0), gx)
    cy = min(max(cy, 0.0), gy)
    return int(cx * 1.0 + cy * nx)


@njit
def grid_nearest(Pw: np.ndarray, x0: float, y0: float, inv_cell: float, gx: float, gy: float, nx: float,
                 single: np.ndarray, start: np.ndarray, cell_facades: np.ndarray, normals: np.ndarray,
                 d: np.ndarray, half_w: np.ndarray, half_c: np.ndarray, special: np.ndarray, reach_m: float,
                 buffer_m: float, max_gate_m: float, ambiguity_m: float
                 ) -> tuple[np.ndarray, np.ndarray, int]:
    """FacadeGrid.nearest without the open3d part: (facade_idx (N,) int64 (-1: none), the points (Q,) whose
    nearest facade open3d must decide (their facade_idx is -1 here), number of points through the pair test).
    Per point in a multi-facade cell, over its candidates within reach: best keepable pair (smallest |s|,
    first on ties), rivals (lower bound within the ambiguity margin), certainly-closer unkeepable pairs and
    special facades, exactly as the numpy code."""
    N = Pw.shape[0]
    fi = np.empty(N, dtype=np.int64)
    o3d = np.empty(N, dtype=np.int64)
    n_o3d = 0
    n_multi = 0
    for i in range(N):
        p0, p1, p2 = Pw[i, 0], Pw[i, 1], Pw[i, 2]
        c = _cell(p0, p1, x0, y0, inv_cell, gx, gy, nx)
        f0 = single[c]
        if f0 != -2:
            fi[i] = f0
            continue
        n_multi += 1
        fi[i] = -1
        any_pair = False
        best = np.inf
        bfac = -1
        closer = np.inf
        spec = False
        j0, j1 = start[c], start[c + 1]
        # first pass: best keepable, closer, special
        for j in range(j0, j1):
            g = cell_facades[j]
            s = p0 * normals[g, 0] + p1 * normals[g, 1] + p2 * normals[g, 2] - d[g]
            a = abs(s)
            if not a <= reach_m:
                continue
            any_pair = True
            sp = special[g]
            spec = spec or sp
            mn = _min_edge(p0, p1, p2, g, half_w, half_c)
            keep = (mn >= buffer_m) and (a <= max_gate_m) and not sp
            if keep:
                if a < best:
                    best = a
                    bfac = g
            elif not (mn < 0.0):
                if a < closer:
                    closer = a
        if not any_pair:
            continue
        has = best < np.inf and not (closer + ambiguity_m < best)
        rivals = 0
        if has:
            lim = best + ambiguity_m
            for j in range(j0, j1):
                g = cell_facades[j]
                s = p0 * normals[g, 0] + p1 * normals[g, 1] + p2 * normals[g, 2] - d[g]
                a = abs(s)
                if not a <= reach_m:
                    continue
                mn = _min_edge(p0, p1, p2, g, half_w, half_c)
                e = -mn if -mn > 0.0 else 0.0
                if math.sqrt(a * a + e * e) <= lim:
                    rivals += 1
        amb = (has and rivals > 1) or spec
        if amb:
            o3d[n_o3d] = i
            n_o3d += 1
        elif has:
            fi[i] = bfac
    return fi, o3d[:n_o3d], n_multi


@njit
def ambiguous(pw: np.ndarray, q: np.ndarray, f: np.ndarray, x0: float, y0: float, inv_cell: float, gx: float,
              gy: float, nx: float, start: np.ndarray, cell_facades: np.ndarray, normals: np.ndarray,
              d: np.ndarray, A: np.ndarray, Ar: np.ndarray, has_cov: bool, gate_k: float, allowance: float,
              max_gate: float, same_cos: float, half_w: np.ndarray, half_c: np.ndarray, convex: np.ndarray,
              origin: np.ndarray, u: np.ndarray, v: np.ndarray, edge_start: np.ndarray, ax: np.ndarray,
              ay: np.ndarray, bx: np.ndarray, by: np.ndarray, buffer_m: float) -> np.ndarray:
    """PlaneAssigner._ambiguous: (K,) bool, points pw (K,3) (rotated lever arms q, kept by facade f) that a
    second, not coincident facade of their grid cell passes too (gate with the pose part of sigma, polygon)."""
    K = pw.shape[0]
    out = np.zeros(K, dtype=np.bool_)
    x = np.empty(6)
    for i in range(K):
        p0, p1, p2 = pw[i, 0], pw[i, 1], pw[i, 2]
        c = _cell(p0, p1, x0, y0, inv_cell, gx, gy, nx)
        j0, j1 = start[c], start[c + 1]
        if j1 - j0 < 2:
            continue
        fp = f[i]
        nf0, nf1, nf2 = normals[fp, 0], normals[fp, 1], normals[fp, 2]
        sf = p0 * nf0 + p1 * nf1 + p2 * nf2 - d[fp]
        for j in range(j0, j1):
            g = cell_facades[j]
            if g == fp:
                continue
            ng0, ng1, ng2 = normals[g, 0], normals[g, 1], normals[g, 2]
            cos = nf0 * ng0 + nf1 * ng1 + nf2 * ng2
            sg = p0 * ng0 + p1 * ng1 + p2 * ng2 - d[g]
            if abs(cos) >= same_cos:
                sgn = 1.0 if cos > 0 else (-1.0 if cos < 0 else 0.0)
                if abs(sf - sgn * sg) <= allowance:
                    continue
            if has_cov:
                var, vr = _sigma_one(q[i, 0], q[i, 1], q[i, 2], ng0, ng1, ng2, A, Ar, x)
                sig = math.sqrt(var) if var > 0.0 else 0.0
            else:
                sig = 0.0
            gate = gate_k * sig + allowance
            if gate > max_gate:
                gate = max_gate
            if not abs(sg) <= gate:
                continue
            if convex[g]:
                ok = _min_edge(p0, p1, p2, g, half_w, half_c) >= buffer_m
            else:
                ok = _inside_general(p0, p1, p2, g, origin, u, v, edge_start, ax, ay, bx, by, buffer_m)
            if ok:
                out[i] = True
                break
    return out


@njit
def surface_outliers(pw: np.ndarray, s: np.ndarray, grp: np.ndarray, labels: np.ndarray, n_facades: int,
                     u: np.ndarray, v: np.ndarray, tan_max: float, trend_max_m: float, katt: float,
                     min_std_m: float) -> np.ndarray:
    """assignment.surface_outliers (same sums in the same order as its bincounts): (G,) bool planes whose
    points pw (M,3) m, signed distances s (M,) m, group grp (M,) in [0, G) trend away from the plane;
    tan_max = tan(max angle) + k att_sigma, katt = k att_sigma (rad), labels (G,) (DTM labels >= n_facades)."""
    G = labels.size
    bad = np.zeros(G, dtype=np.bool_)
    if n_facades == 0:
        return bad
    M = grp.size
    n = np.zeros(G)
    mu = np.zeros(G)
    mv = np.zeros(G)
    ms = np.zeros(G)
    cu = np.empty(M)
    cv = np.empty(M)
    for i in range(M):
        g = grp[i]
        f = labels[g]
        if f > n_facades - 1:
            f = n_facades - 1
        cu[i] = pw[i, 0] * u[f, 0] + pw[i, 1] * u[f, 1] + pw[i, 2] * u[f, 2]
        cv[i] = pw[i, 0] * v[f, 0] + pw[i, 1] * v[f, 1] + pw[i, 2] * v[f, 2]
        n[g] += 1.0
        mu[g] += cu[i]
        mv[g] += cv[i]
        ms[g] += s[i]
    for g in range(G):
        nn = n[g] if n[g] > 1.0 else 1.0
        mu[g] /= nn
        mv[g] /= nn
        ms[g] /= nn
    a = np.zeros(G)
    b = np.zeros(G)
    c = np.zeros(G)
    su = np.zeros(G)
    sv = np.zeros(G)
    for i in range(M):
        g = grp[i]
        du = cu[i] - mu[g]
        dv = cv[i] - mv[g]
        ds = s[i] - ms[g]
        a[g] += du * du
        b[g] += du * dv
        c[g] += dv * dv
        su[g] += du * ds
        sv[g] += dv * ds
    lim = max(min_std_m, 1e-6)
    w2 = 2.0 * math.sqrt(3.0)
    for g in range(G):
        if n[g] < 3 or labels[g] >= n_facades:
            continue
        nn = n[g] if n[g] > 1.0 else 1.0
        ag, bg, cg, sug, svg = a[g] / nn, b[g] / nn, c[g] / nn, su[g] / nn, sv[g] / nn
        phi = 0.5 * math.atan2(2.0 * bg, ag - cg)
        cp, sp = math.cos(phi), math.sin(phi)
        lam0 = ag * cp * cp + 2.0 * bg * cp * sp + cg * sp * sp
        lam1 = ag * sp * sp - 2.0 * bg * cp * sp + cg * cp * cp
        cov0 = cp * sug + sp * svg
        cov1 = -sp * sug + cp * svg
        for k in range(2):
            lk = lam0 if k == 0 else lam1
            ck = cov0 if k == 0 else cov1
            sd = math.sqrt(lk if lk > 0.0 else 0.0)
            if not sd >= lim:
                continue
            slope = abs(ck) / lk
            width = w2 * sd
            if slope > tan_max and slope * width > trend_max_m + katt * width:
                bad[g] = True
    return bad


@njit
def group_robust(label: np.ndarray, s_all: np.ndarray, srot_all: np.ndarray, k: float, floor_m: float,
                 mad_to_sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The grouping and robust test of PlaneAssigner.assign_with_stats: points with label >= 0 sorted stably
    by label, grouped, and robust_contiguous applied. Returns (sel (K,) point indices kept, grp (K,) their
    group, labels (G,) the group labels, number of points before the test)."""
    M = label.size
    n_sel = 0
    for i in range(M):
        if label[i] >= 0:
            n_sel += 1
    idx = np.empty(n_sel, dtype=np.int64)
    lab0 = np.empty(n_sel, dtype=np.int64)
    j = 0
    for i in range(M):
        if label[i] >= 0:
            idx[j] = i
            lab0[j] = label[i]
            j += 1
    if n_sel == 0:
        return idx, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), 0
    # stable order by label: sort the unique keys label * M + index
    key = lab0 * M + idx
    key.sort()
    sel = np.empty(n_sel, dtype=np.int64)
    lab = np.empty(n_sel, dtype=np.int64)
    for i in range(n_sel):
        lab[i] = key[i] // M
        sel[i] = key[i] - lab[i] * M
    G = 1
    for i in range(1, n_sel):
        if lab[i] != lab[i - 1]:
            G += 1
    labels = np.empty(G, dtype=np.int64)
    counts = np.zeros(G, dtype=np.int64)
    grp = np.empty(n_sel, dtype=np.int64)
    g = -1
    for i in range(n_sel):
        if i == 0 or lab[i] != lab[i - 1]:
            g += 1
            labels[g] = lab[i]
        counts[g] += 1
        grp[i] = g
    ss = np.empty(n_sel)
    sr = np.empty(n_sel)
    for i in range(n_sel):
        ss[i] = s_all[sel[i]]
        sr[i] = srot_all[sel[i]]
    keep = robust_contiguous(ss, counts, k, floor_m, mad_to_sigma, sr)
    n_keep = 0
    for i in range(n_sel):
        if keep[i]:
            n_keep += 1
    sel2 = np.empty(n_keep, dtype=np.int64)
    grp2 = np.empty(n_keep, dtype=np.int64)
    j = 0
    for i in range(n_sel):
        if keep[i]:
            sel2[j] = sel[i]
            grp2[j] = grp[i]
            j += 1
    return sel2, grp2, labels, n_sel


@njit
def dtm_locate(Pw: np.ndarray, label: np.ndarray, M: np.ndarray, m0: np.ndarray, dev: float, nx: int, ny: int,
               valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PlaneAssigner._dtm_cell_id (project grid) for the points not taken by a facade (label < 0): (rest (R,)
    their indices, cid (R,) int64 cell id or -1, unsure (U,) positions into rest whose cell the DTM must
    decide, cid -1 there). A point at least dev (cells) from the affine cell edges lies in that cell."""
    n = 0
    for i in range(label.size):
        if label[i] < 0:
            n += 1
    rest = np.empty(n, dtype=np.int64)
    cid = np.empty(n, dtype=np.int64)
    uns = np.empty(n, dtype=np.int64)
    j = 0
    u = 0
    for i in range(label.size):
        if label[i] >= 0:
            continue
        rest[j] = i
        x, y = Pw[i, 0], Pw[i, 1]
        fc = x * M[0, 0] + y * M[1, 0] + m0[0]
        fr = x * M[0, 1] + y * M[1, 1] + m0[1]
        c0, r0 = math.floor(fc), math.floor(fr)
        ac, ar = fc - c0, fr - r0
        sure = ac >= dev and ac <= 1.0 - dev and ar >= dev and ar <= 1.0 - dev
        if sure:
            ci, ri = int(c0), int(r0)
            sure = ci >= 0 and ci <= nx - 2 and ri >= 0 and ri <= ny - 2
        if sure:
            c = ci * 1 + ri * (nx - 1)
            cid[j] = c if valid[c] else -1
        else:
            cid[j] = -1
            uns[u] = j
            u += 1
        j += 1
    return rest, cid, uns[:u]


@njit
def dtm_gate(Pw: np.ndarray, Q: np.ndarray, rest: np.ndarray, cid: np.ndarray, cn: np.ndarray, cd: np.ndarray,
             C: np.ndarray, E: np.ndarray, has_cov: bool, dtm_gate_m: float, gate_k: float, max_gate: float,
             F: int, label: np.ndarray, s_all: np.ndarray, srot_all: np.ndarray) -> int:
    """DTM step of PlaneAssigner.assign_with_stats with all cell planes cached (cn (n_cells,3), cd (n_cells,)):
    points rest (R,) in cells cid (R,) (-1: none) are given label F + cell, their signed distance and
    sigma_rot (in label, s_all, srot_all, in place) if |s| <= min(max(dtm_gate_m, k sigma_pose), max_gate).
    Returns the number of points taken."""
    x = np.empty(6)
    n_dtm = 0
    for j in range(rest.size):
        c = cid[j]
        if c < 0:
            continue
        i = rest[j]
        n0, n1, n2 = cn[c, 0], cn[c, 1], cn[c, 2]
        s = Pw[i, 0] * n0 + Pw[i, 1] * n1 + Pw[i, 2] * n2 - cd[c]
        if has_cov:
            var, vr = _sigma_one(Q[i, 0], Q[i, 1], Q[i, 2], n0, n1, n2, C, E, x)
            sig = math.sqrt(var) if var > 0.0 else 0.0
            srot = math.sqrt(vr) if vr > 0.0 else 0.0
        else:
            sig = 0.0
            srot = 0.0
        gate = gate_k * sig
        if gate < dtm_gate_m:
            gate = dtm_gate_m
        if gate > max_gate:
            gate = max_gate
        if not (np.isfinite(s) and abs(s) <= gate):
            continue
        label[i] = F + c
        s_all[i] = s
        srot_all[i] = srot
        n_dtm += 1
    return n_dtm

def warm_up() -> None:
    """Compile (or load from the cache) every kernel with the argument types the assigner uses (float64,
    int64 and bool arrays, C order; the grid's start/single arrays are int32)."""
    Q = np.zeros((2, 3))
    fi = np.array([0, -1], dtype=np.int64)
    A = np.eye(12)
    Ar = np.eye(9)
    nrm = np.array([[1.0, 0.0, 0.0]])
    hw, hc = np.zeros((1, 1, 3)), np.zeros((1, 1))
    conv = np.ones(1, dtype=np.bool_)
    es = np.array([0, 3], dtype=np.int64)
    e = np.zeros(3)
    sigma_rows(Q, Q, A, Ar, 0.1)
    model_stage(Q, Q, fi, nrm, np.zeros(1), A, Ar, True, 0.1, 3.0, 0.15, 1.0, hw, hc, conv, 0.2,
                Q[:1], nrm, nrm, es, e, e, e, e)
    robust_contiguous(np.zeros(2), np.array([2], dtype=np.int64), 3.0, 0.01, 1.4826, np.zeros(2))
    group_robust(np.array([3, -1], dtype=np.int64), np.zeros(2), np.zeros(2), 3.0, 0.01, 1.4826)
    lab = np.array([-1, -1], dtype=np.int64)
    rest, cid, _ = dtm_locate(Q, lab, np.eye(2), np.zeros(2), 0.01, 3, 3, np.ones(4, dtype=np.bool_))
    dtm_gate(Q, Q, rest, cid, np.zeros((4, 3)), np.zeros(4), A, Ar, True, 0.5, 3.0, 1.0, 1, lab, np.zeros(2),
             np.zeros(2))
    inside_general(Q, np.zeros(2, dtype=np.int64), Q[:1], nrm, nrm, es, e, e, e, e, 0.2)
    i32 = np.zeros(2, dtype=np.int32)
    grid_nearest(Q, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, np.full(1, -1, dtype=np.int32), i32, np.zeros(0, np.int64),
                 nrm, np.zeros(1), hw, hc, np.zeros(1, dtype=np.bool_), 1.0, 0.2, 1.0, 0.01)
    ambiguous(Q, Q, np.zeros(2, dtype=np.int64), 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, i32, np.zeros(0, np.int64),
              nrm, np.zeros(1), A, Ar, True, 3.0, 0.15, 1.0, 0.9998, hw, hc, conv, Q[:1], nrm, nrm, es,
              e, e, e, e, 0.2)
    surface_outliers(Q, np.zeros(2), np.zeros(2, dtype=np.int64), np.zeros(1, dtype=np.int64), 1, nrm, nrm,
                     1.0, 0.3, 0.0, 0.06)
