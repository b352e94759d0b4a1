"""numba kernels of the per-point hot paths of `georef_fg.objectspace.assignment` (the numpy code there is the
reference; tests/test_assignment_kernels.py checks that both give the same assignments).

Frames and units as in assignment.py: world points p_w (local ENU, m), rotated lever arms q = R p_b (m),
Hesse planes n.p - d (world), pose covariance in [e, n, u, omega, phi, kappa] (m, rad).
Without numba (`georef_fg._numba.NUMBA_AVAILABLE` False) these are plain (slow) Python functions; the assigner
does not call them then.
"""
from __future__ import annotations

import math
import threading

import numpy as np

from georef_fg._numba import kernel_array, njit

__all__ = ["sigma_rows", "model_stage", "robust_contiguous", "grid_nearest", "ambiguous", "inside_general",
           "surface_outliers", "group_robust", "dtm_locate", "dtm_gate", "fused_front", "fused_model_dtm",
           "fused_tail", "group_robust_slots", "FusedAssigner", "warm_up"]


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

# ---------------------------------------------------------------------------------------------- fused path
# PlaneAssigner.assign_with_stats in three kernel calls (FusedAssigner below): fused_front (rotation, world
# points, nearest facade from the grid), open3d for the near-ties, fused_model_dtm (gate + polygon test,
# ambiguity test, DTM cell of the rest), DTM.cell_id for points near a cell edge, fused_tail (DTM gate,
# grouping + robust test, surface test, minimum support, the output arrays). The per-stage kernels above and
# the numpy code in assignment.py are the references.

@njit
def _rotation(o: float, p: float, k: float, R: np.ndarray) -> None:
    """R (3,3) <- conventions.euler_to_matrix((o, p, k)) (same arithmetic)."""
    co, so, cp, sp, ck, sk = math.cos(o), math.sin(o), math.cos(p), math.sin(p), math.cos(k), math.sin(k)
    R[0, 0] = ck * cp
    R[0, 1] = ck * sp * so - sk * co
    R[0, 2] = ck * sp * co + sk * so
    R[1, 0] = sk * cp
    R[1, 1] = sk * sp * so + ck * co
    R[1, 2] = sk * sp * co - ck * so
    R[2, 0] = -sp
    R[2, 1] = cp * so
    R[2, 2] = cp * co


@njit
def fused_front(P: np.ndarray, theta: np.ndarray, t: np.ndarray, x0: float, y0: float, inv_cell: float,
                gx: float, gy: float, nx: float, single: np.ndarray, start: np.ndarray, cell_facades: np.ndarray,
                normals: np.ndarray, d: np.ndarray, half_w: np.ndarray, half_c: np.ndarray, special: np.ndarray,
                reach_m: float, buffer_m: float, max_gate_m: float, ambiguity_m: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rotated lever arms Q = P R(theta)^T (M,3), world points Pw = Q + t (M,3) for finite body points P (M,3),
    and grid_nearest(Pw): (Q, Pw, facade_idx (M,), the points open3d must decide)."""
    M = P.shape[0]
    R = np.empty((3, 3))
    _rotation(theta[0], theta[1], theta[2], R)
    Q = np.empty((M, 3))
    Pw = np.empty((M, 3))
    for i in range(M):
        p0, p1, p2 = P[i, 0], P[i, 1], P[i, 2]
        for j in range(3):
            q = p0 * R[j, 0] + p1 * R[j, 1] + p2 * R[j, 2]
            Q[i, j] = q
            Pw[i, j] = q + t[j]
    fi, o3d, _ = grid_nearest(Pw, x0, y0, inv_cell, gx, gy, nx, single, start, cell_facades, normals, d, half_w,
                              half_c, special, reach_m, buffer_m, max_gate_m, ambiguity_m)
    return Q, Pw, fi, o3d


@njit
def fused_model_dtm(Pw: np.ndarray, Q: np.ndarray, fi: np.ndarray, normals: np.ndarray, d: np.ndarray,
                    C: np.ndarray, E: np.ndarray, has_cov: bool, sigma_ls: float, gate_k: float, allowance: float,
                    max_gate: float, half_w: np.ndarray, half_c: np.ndarray, convex: np.ndarray, buffer_m: float,
                    origin: np.ndarray, u: np.ndarray, v: np.ndarray, edge_start: np.ndarray, ax: np.ndarray,
                    ay: np.ndarray, bx: np.ndarray, by: np.ndarray, reject_ambiguous: bool, x0: float, y0: float,
                    inv_cell: float, gx: float, gy: float, nx: float, start: np.ndarray, cell_facades: np.ndarray,
                    same_cos: float, dtm_mode: int, Mq: np.ndarray, m0: np.ndarray, dev: float, dnx: int, dny: int,
                    valid: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, int,
                               int]:
    """Building-model step (model_stage, then ambiguous) and the DTM cells of the points left (dtm_locate).

    dtm_mode: 0 no DTM, 1 project grid (dtm_locate with Mq, m0, dev, dnx, dny, valid), 2 other grid (every
    point left is returned as unsure, the caller asks DTM.cell_id). Returns (label (M,) facade or -1, s_all (M,)
    signed distances m, srot_all (M,) m, rest (R,) points without a facade, cid (R,) their cells (-1: none or
    unsure), unsure (U,) positions into rest, n_gate, n_poly, n_ambiguous)."""
    M = Pw.shape[0]
    cand, s, srot, n_gate = model_stage(Pw, Q, fi, normals, d, C, E, has_cov, sigma_ls, gate_k, allowance,
                                        max_gate, half_w, half_c, convex, buffer_m, origin, u, v, edge_start, ax,
                                        ay, bx, by)
    n_poly = cand.size
    label = np.full(M, -1, dtype=np.int64)
    s_all = np.zeros(M)
    srot_all = np.zeros(M)
    amb = np.zeros(n_poly, dtype=np.bool_)
    if reject_ambiguous and n_poly:
        pw = np.empty((n_poly, 3))
        q = np.empty((n_poly, 3))
        f = np.empty(n_poly, dtype=np.int64)
        for j in range(n_poly):
            i = cand[j]
            for a in range(3):
                pw[j, a] = Pw[i, a]
                q[j, a] = Q[i, a]
            f[j] = fi[i]
        amb = ambiguous(pw, q, f, x0, y0, inv_cell, gx, gy, nx, start, cell_facades, normals, d, C, E, has_cov,
                        gate_k, allowance, max_gate, same_cos, half_w, half_c, convex, origin, u, v, edge_start,
                        ax, ay, bx, by, buffer_m)
    n_amb = 0
    for j in range(n_poly):
        if amb[j]:
            n_amb += 1
            continue
        i = cand[j]
        label[i] = fi[i]
        s_all[i] = s[j]
        srot_all[i] = srot[j]
    if dtm_mode == 1:
        rest, cid, uns = dtm_locate(Pw, label, Mq, m0, dev, dnx, dny, valid)
    elif dtm_mode == 2:
        rest = np.flatnonzero(label < 0)
        cid = np.full(rest.size, -1, dtype=np.int64)
        uns = np.arange(rest.size)
    else:
        rest = np.zeros(0, dtype=np.int64)
        cid = np.zeros(0, dtype=np.int64)
        uns = np.zeros(0, dtype=np.int64)
    return label, s_all, srot_all, rest, cid, uns, n_gate, n_poly, n_amb


@njit
def _kth(b: np.ndarray, lo: int, hi: int, k: int) -> float:
    """The value of rank k (0-based) among b[lo:hi], which is reordered (quickselect: Hoare partition around
    a median-of-3 pivot, insertion sort below 17 elements). Exact: the same value sorting would give."""
    while hi - lo > 16:
        mid = (lo + hi - 1) // 2
        a0, a1, a2 = b[lo], b[mid], b[hi - 1]
        if a0 > a1:
            a0, a1 = a1, a0
        if a1 > a2:
            a1 = a2
        if a0 > a1:
            a1 = a0
        p = a1
        i, j = lo, hi - 1
        while i <= j:
            while b[i] < p:
                i += 1
            while b[j] > p:
                j -= 1
            if i <= j:
                b[i], b[j] = b[j], b[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j + 1
        elif k >= i:
            lo = i
        else:
            return b[k]
    for i in range(lo + 1, hi):
        x = b[i]
        j = i - 1
        while j >= lo and b[j] > x:
            b[j + 1] = b[j]
            j -= 1
        b[j + 1] = x
    return b[k]


@njit
def _median(b: np.ndarray, m: int) -> float:
    """Median of b[:m] (reordered), 0.5 (b_(m-1)//2 + b_m//2) of the sorted values as _median_sorted."""
    lo = (m - 1) // 2
    v = _kth(b, 0, m, lo)
    if m % 2 == 1:
        return v                                     # = 0.5 * (v + v) exactly
    w = b[lo + 1]                                    # the next rank: the smallest above position lo
    for j in range(lo + 2, m):
        if b[j] < w:
            w = b[j]
    return 0.5 * (v + w)


@njit
def group_robust_slots(label: np.ndarray, s_all: np.ndarray, srot_all: np.ndarray, k: float, floor_m: float,
                       mad_to_sigma: float, slot: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """group_robust (same result) without sorting the points: the distinct labels are found through `slot`
    (an int64 array over all labels, -1 everywhere, restored before returning), sorted, and the points placed
    into their groups in input order (a counting sort, stable); medians by selection (_median)."""
    M = label.size
    n_sel = 0
    G = 0
    uniq = np.empty(M, dtype=np.int64)
    cnt = np.zeros(M, dtype=np.int64)
    for i in range(M):
        lb = label[i]
        if lb < 0:
            continue
        n_sel += 1
        g = slot[lb]
        if g < 0:
            g = G
            slot[lb] = g
            uniq[g] = lb
            G += 1
        cnt[g] += 1
    if n_sel == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), 0
    labels = np.sort(uniq[:G])
    first = np.empty(G, dtype=np.int64)              # first position of each (sorted) group
    counts = np.empty(G, dtype=np.int64)
    pos = 0
    for r in range(G):
        g = slot[labels[r]]
        counts[r] = cnt[g]
        first[r] = pos
        pos += cnt[g]
        slot[labels[r]] = r                          # slot now maps label -> sorted group
    sel = np.empty(n_sel, dtype=np.int64)
    fill = first.copy()
    for i in range(M):
        lb = label[i]
        if lb < 0:
            continue
        r = slot[lb]
        sel[fill[r]] = i
        fill[r] += 1
    for r in range(G):
        slot[labels[r]] = -1
    keep = np.empty(n_sel, dtype=np.bool_)
    buf = np.empty(n_sel)
    dev = np.empty(n_sel)
    n_keep = 0
    for r in range(G):
        m = counts[r]
        a0 = first[r]
        for j in range(m):
            buf[j] = s_all[sel[a0 + j]]
        med = _median(buf, m)
        for j in range(m):
            dv = abs(s_all[sel[a0 + j]] - med)
            dev[a0 + j] = dv
            buf[j] = dv
        scale = mad_to_sigma * _median(buf, m)
        if scale < floor_m:
            scale = floor_m
        for j in range(m):
            sc = scale
            sr = srot_all[sel[a0 + j]]
            if sr > sc:
                sc = sr
            ok = dev[a0 + j] <= k * sc
            keep[a0 + j] = ok
            if ok:
                n_keep += 1
    sel2 = np.empty(n_keep, dtype=np.int64)
    grp2 = np.empty(n_keep, dtype=np.int64)
    j = 0
    for r in range(G):
        for a in range(first[r], first[r] + counts[r]):
            if keep[a]:
                sel2[j] = sel[a]
                grp2[j] = r
                j += 1
    return sel2, grp2, labels, n_sel


@njit
def _attitude_sigma(C: np.ndarray, E: np.ndarray) -> float:
    """assignment.attitude_sigma: sqrt of the largest eigenvalue of E C_theta E^T (rad)."""
    A = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for a in range(3):
                ea = E[i, a]
                for b in range(3):
                    acc += ea * C[3 + a, 3 + b] * E[j, b]
            A[i, j] = acc
    for i in range(3):
        for j in range(i):
            A[i, j] = A[j, i] = 0.5 * (A[i, j] + A[j, i])
    lam = np.linalg.eigvalsh(A)[2]
    return math.sqrt(lam if lam > 0.0 else 0.0)


@njit
def fused_tail(P: np.ndarray, Pw: np.ndarray, Q: np.ndarray, label: np.ndarray, s_all: np.ndarray,
               srot_all: np.ndarray, rest: np.ndarray, cid: np.ndarray, has_dtm: bool, cn: np.ndarray,
               cd: np.ndarray, C: np.ndarray, E: np.ndarray, has_cov: bool, dtm_gate_m: float, gate_k: float,
               max_gate: float, F: int, mad_k: float, floor_m: float, mad_to_sigma: float, slot: np.ndarray,
               surface: bool, u: np.ndarray, v: np.ndarray, tan_base: float, trend_max_m: float,
               min_std_m: float, min_pts_model: int, min_pts_dtm: int, normals: np.ndarray, d: np.ndarray,
               sigma_model: float, sigma_dtm: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, int, int,
                          int, int, int]:
    """DTM gate (dtm_gate), grouping and robust test (group_robust_slots), surface test (surface_outliers with
    tan_max = tan_base + k att_sigma), minimum support, and the assignment arrays.

    Returns (points_b (K,3) of P, normals (K,3), offsets (K,), sigma_m (K,), plane_index (K,), planes (G,) the
    plane labels (facade index, or F + DTM cell; ascending), n_dtm, n_mad, n_surface, n_small, points on model
    planes, model planes)."""
    n_dtm = 0
    if has_dtm:
        n_dtm = dtm_gate(Pw, Q, rest, cid, cn, cd, C, E, has_cov, dtm_gate_m, gate_k, max_gate, F, label, s_all,
                         srot_all)
    sel, grp, labels, n_sel = group_robust_slots(label, s_all, srot_all, mad_k, floor_m, mad_to_sigma, slot)
    n_mad = n_sel - sel.size
    n_surface = 0
    if sel.size and surface:
        katt = gate_k * _attitude_sigma(C, E) if has_cov else 0.0
        K0 = sel.size
        pw = np.empty((K0, 3))
        ss = np.empty(K0)
        for j in range(K0):
            i = sel[j]
            pw[j, 0], pw[j, 1], pw[j, 2] = Pw[i, 0], Pw[i, 1], Pw[i, 2]
            ss[j] = s_all[i]
        bad = surface_outliers(pw, ss, grp, labels, F, u, v, tan_base + katt, trend_max_m, katt, min_std_m)
        n = 0
        for j in range(K0):
            if not bad[grp[j]]:
                sel[n] = sel[j]
                grp[n] = grp[j]
                n += 1
        n_surface = K0 - n
        sel, grp = sel[:n], grp[:n]
    G = labels.size
    counts = np.zeros(G, dtype=np.int64)
    for j in range(sel.size):
        counts[grp[j]] += 1
    newg = np.empty(G, dtype=np.int64)
    n_planes = 0
    n_model_planes = 0
    for g in range(G):
        if counts[g] >= (min_pts_model if labels[g] < F else min_pts_dtm):
            newg[g] = n_planes
            n_planes += 1
            if labels[g] < F:
                n_model_planes += 1
        else:
            newg[g] = -1
    planes = np.empty(n_planes, dtype=np.int64)
    for g in range(G):
        if newg[g] >= 0:
            planes[newg[g]] = labels[g]
    K = 0
    for j in range(sel.size):
        if newg[grp[j]] >= 0:
            K += 1
    n_small = sel.size - K
    pts = np.empty((K, 3))
    nrm = np.empty((K, 3))
    off = np.empty(K)
    sig = np.empty(K)
    pidx = np.empty(K, dtype=np.int64)
    n_model = 0
    j2 = 0
    for j in range(sel.size):
        r = newg[grp[j]]
        if r < 0:
            continue
        i = sel[j]
        pts[j2, 0], pts[j2, 1], pts[j2, 2] = P[i, 0], P[i, 1], P[i, 2]
        lb = planes[r]
        if lb < F:
            nrm[j2, 0], nrm[j2, 1], nrm[j2, 2] = normals[lb, 0], normals[lb, 1], normals[lb, 2]
            off[j2] = d[lb]
            sig[j2] = sigma_model
            n_model += 1
        else:
            c = lb - F
            nrm[j2, 0], nrm[j2, 1], nrm[j2, 2] = cn[c, 0], cn[c, 1], cn[c, 2]
            off[j2] = cd[c]
            sig[j2] = sigma_dtm
        pidx[j2] = r
        j2 += 1
    return pts, nrm, off, sig, pidx, planes, n_dtm, n_mad, n_surface, n_small, n_model, n_model_planes


class _DtmIds(dict):
    """plane label F + cell -> "dtm:<cell>" (the plane id of a DTM cell), made once per cell."""

    def __init__(self, n_facades: int) -> None:
        super().__init__()
        self.F = n_facades

    def __missing__(self, label: int) -> str:
        s = self[label] = f"dtm:{label - self.F}"
        return s


class FusedAssigner:
    """PlaneAssigner.assign_with_stats (kernel path) in three kernel calls, for an assigner with the facade
    grid (nearest="grid"), and a DTM whose cell planes are all cached (or none); see `applies`.

    Built from a constructed PlaneAssigner (its prepared arrays; the assigner's numpy code and its stage-wise
    kernel path are the references, tests/test_assignment_kernels.py). `assign` returns the same Assignment
    and AssignmentStats.
    """

    @staticmethod
    def applies(a) -> bool:
        """Whether the fused path covers this PlaneAssigner's configuration (else: the stage-wise path). Any
        opt-in stage of assign_with_stats the fused kernels do not contain (the occluder test of
        robust_gates) keeps the stage-wise path (the facade consensus wraps the assigner: no stage of its own).
        The DTM cell-border buffer (dtm_cell_buffer_m) is in the fused path: a numpy step on the located cells
        between fused_model_dtm and fused_tail (PlaneAssigner._dtm_border_drop, as in the other paths)."""
        cfg = a.cfg
        if not (a._kernels and a._has_facades and a._grid is not None):
            return False
        if getattr(cfg, "occluder_test", False):
            return False
        if a.dtm is not None:
            n_cells = int(getattr(a.dtm, "n_cells", 0))
            cache = a._cell_cache
            if not (0 < n_cells and cache is not None and bool(cache[0].all())):
                return False
        return True

    def __init__(self, a) -> None:
        from georef_fg.objectspace import assignment as am   # the caller's module (loaded): its constants

        self.a = a
        self._stats, self._asg = am.AssignmentStats, am.Assignment
        self._eye6 = np.eye(6)
        cfg, noise, poly, g = a.cfg, a.noise, a._poly, a._grid
        self._normals, self._d = poly.normals, poly.d
        self._grid = g
        self._front_args = (*a._grid_args(g), a._gsingle, a._gstart, a._gfac, poly.normals, poly.d, poly.half_w,
                            poly.half_c, a._special_b, float(g.reach_m), float(g.buffer_m), float(g.max_gate_m),
                            float(g.ambiguity_m))
        self._model_args = (float(noise.sigma_ls_model_m), float(cfg.gate_k_sigma),
                            float(cfg.generalisation_allowance_m), float(cfg.max_gate_m), poly.half_w, poly.half_c,
                            a._conv_u8, float(cfg.polygon_buffer_m), *a._poly_args)
        cg = a._cand_grid
        self._amb_args = (bool(cfg.reject_ambiguous), *a._grid_args(cg), a._gstart, a._gfac,
                          float(am._SAME_PLANE_COS))
        F = len(a._facade_ids)
        self.F = F
        if a.dtm is None:
            self._dtm_args = (0, np.eye(2), np.zeros(2), 0.0, 0, 0, np.zeros(0, dtype=np.bool_))
            cn, cd = np.zeros((0, 3)), np.zeros(0)
            n_cells = 0
        else:
            q = a._dtm_quads
            if q is None:
                self._dtm_args = (2, np.eye(2), np.zeros(2), 0.0, 0, 0, np.zeros(0, dtype=np.bool_))
            else:
                Mq, m0, dev, nx, ny, valid, _ = q
                self._dtm_args = (1, np.ascontiguousarray(Mq, dtype=float), np.ascontiguousarray(m0, dtype=float),
                                  float(dev), int(nx), int(ny), np.ascontiguousarray(valid, dtype=np.bool_))
            _, cn, cd = a._cell_cache
            n_cells = int(cn.shape[0])
        self._slot = np.full(F + n_cells + 1, -1, dtype=np.int64)   # scratch of group_robust_slots ...
        self._tls = threading.local()                                  # ... one per thread (_thread_tail_args)
        surface = cfg.max_surface_angle_deg < 90.0
        self._tail_args = (float(cfg.dtm_gate_m), float(cfg.gate_k_sigma), float(cfg.max_gate_m), F,
                           float(cfg.mad_k), float(am.MAD_SCALE_FLOOR_M), float(am._MAD_TO_SIGMA), self._slot,
                           surface,
                           poly.u, poly.v, math.tan(math.radians(min(cfg.max_surface_angle_deg, 89.9))),
                           2.0 * float(cfg.generalisation_allowance_m), 0.25 * float(cfg.voxel_size_m),
                           int(cfg.min_points_per_plane), int(cfg.min_dtm_points_per_cell), poly.normals, poly.d,
                           float(noise.sigma_ls_model_m), float(noise.sigma_ls_dtm_m))
        self._cn, self._cd = cn, cd
        self._fid = a._facade_ids
        self._fkind = a._facade_kind
        self._dtm_ids = _DtmIds(F)

    def assign(self, P: np.ndarray, N: int, n_nonfinite: int, pose, C: np.ndarray | None, E: np.ndarray):
        """(Assignment, AssignmentStats) for finite body points P (M,3) of N input points (n_nonfinite
        dropped), the predicted pose, C the symmetrised pose covariance or None, E = _rate_matrix(theta).
        Thread-safe: the kernels release the GIL, so threads may assign epochs in parallel (the batch smoother's
        re-assignment); the one array a call writes, the group_robust_slots scratch, is per thread."""
        return self._assign(P, N, n_nonfinite, pose, C, E)

    def _thread_tail_args(self) -> tuple:
        """_tail_args with this thread's own scratch `slot` (group_robust_slots leaves it all -1 again)."""
        t = getattr(self._tls, "tail_args", None)
        if t is None:
            a, i = self._tail_args, 7                   # _tail_args[7] is self._slot
            t = self._tls.tail_args = (*a[:i], np.full_like(self._slot, -1), *a[i + 1:])
        return t

    def _assign(self, P: np.ndarray, N: int, n_nonfinite: int, pose, C: np.ndarray | None, E: np.ndarray):
        a = self.a
        P = kernel_array(P)
        Q, Pw, fi, o3d = fused_front(P, kernel_array(pose.theta), kernel_array(pose.t), *self._front_args)
        if o3d.size:
            fi[o3d] = self._grid._open3d_nearest(np.take(Pw, o3d, axis=0))
        has_cov = C is not None
        Cc = kernel_array(C) if has_cov else self._eye6
        E = kernel_array(E)
        label, s_all, srot_all, rest, cid, uns, n_gate, n_poly, n_amb = fused_model_dtm(
            Pw, Q, fi, self._normals, self._d, Cc, E, has_cov, *self._model_args, *self._amb_args, *self._dtm_args)
        if uns.size:
            cid[uns] = np.asarray(a.dtm.cell_id(np.take(Pw[:, :2], rest[uns], axis=0)), dtype=np.int64)
        if a._dtm_border is not None:                 # DTM cell-border buffer (numpy, ~R points)
            a._dtm_border_drop(np.take(Pw[:, :2], rest, axis=0), cid)
        pts, nrm, off, sig, pidx, planes, n_dtm, n_mad, n_surface, n_small, n_model, n_mpl = fused_tail(
            P, Pw, Q, label, s_all, srot_all, rest, cid, a.dtm is not None, self._cn, self._cd, Cc, E, has_cov,
            *self._thread_tail_args())
        K = pts.shape[0]
        G = planes.shape[0]
        counts = {"n_input": N, "n_nonfinite": n_nonfinite, "n_model_gate": n_gate, "n_model_polygon": n_poly,
                  "n_dtm_gate": n_dtm, "n_mad_rejected": n_mad, "n_small_plane_rejected": n_small,
                  "n_surface_rejected": n_surface, "n_ambiguous": n_amb}
        if K == 0:
            return self._asg(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0),
                             np.zeros(0, dtype=int), (), (), n_rejected=N), self._stats(**counts)
        pl = planes.tolist()
        ids = tuple(map(self._fid.__getitem__, pl[:n_mpl])) + tuple(map(self._dtm_ids.__getitem__, pl[n_mpl:]))
        kinds = tuple(map(self._fkind.__getitem__, pl[:n_mpl])) + ("dtm",) * (G - n_mpl)
        asg = self._asg(points_b=pts, normals=nrm, offsets=off, sigma_m=sig, plane_index=pidx, plane_ids=ids,
                        plane_kind=kinds, n_rejected=int(N - K))
        stats = self._stats(n_model_assigned=n_model, n_dtm_assigned=K - n_model, n_model_planes=n_mpl,
                            n_dtm_planes=G - n_mpl, **counts)
        return asg, stats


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
    # the fused path, with the argument types FusedAssigner passes
    i64 = np.zeros(2, dtype=np.int64)
    fr = (0.0, 0.0, 1.0, 0.0, 0.0, 1.0, np.full(1, -1, dtype=np.int32), i32, np.zeros(0, np.int64), nrm,
          np.zeros(1), hw, hc, np.zeros(1, dtype=np.bool_), 1.0, 0.2, 1.0, 0.01)
    Qf, Pw, fi2, _ = fused_front(Q, e, e, *fr)
    C6 = np.eye(6)
    label, s_all, srot_all, rest, cid, _, _, _, _ = fused_model_dtm(
        Pw, Qf, fi2, nrm, np.zeros(1), C6, np.eye(3), True, 0.1, 3.0, 0.15, 1.0, hw, hc, conv, 0.2, Q[:1], nrm,
        nrm, es, e, e, e, e, True, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, i32, np.zeros(0, np.int64), 0.9998, 1,
        np.eye(2), np.zeros(2), 0.01, 3, 3, np.ones(4, dtype=np.bool_))
    fused_tail(Q, Pw, Qf, label, s_all, srot_all, rest, cid, True, np.zeros((4, 3)), np.zeros(4), C6, np.eye(3),
               True, 0.5, 3.0, 1.0, 1, 3.0, 0.01, 1.4826, np.full(8, -1, dtype=np.int64), True, nrm, nrm, 0.36,
               0.3, 0.06, 5, 3, nrm, np.zeros(1), 0.2, 0.3)
    group_robust_slots(i64, np.zeros(2), np.zeros(2), 3.0, 0.01, 1.4826, np.full(1, -1, dtype=np.int64))
