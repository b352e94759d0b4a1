"""Robust gates of the point -> plane assignment against clutter and model errors (issue 8), both opt-in.

Frames and units as in `objectspace.assignment`: world = local ENU (m), pose covariance 6x6 [t, theta]
(m, rad), signed distance s = n . p_w - d of a point to its plane (m).

1. **Occluder test** (`AssignmentConfig.occluder_test`; `occluder_mask`, called by `PlaneAssigner` after the
   gates and before the per-plane median/MAD test). An object the model lacks (sign, tree, person, parked bike)
   is always between the sensor and the facade it hides: its points lie IN FRONT of the plane, seen from the
   sensor, never behind it. Per facade the distances towards the sensor, h = s * side (side = +1 if the
   sensor is on the normal's side of the plane: -sign(n . (p_w - t))), are a mixture of the wall (h ~ its
   generalisation offset, +-15 cm) and occluders at h = wall + 0.2 .. 1 m. The median of a plane is inside the
   occluders once they are half of its points (and the MAD test then keeps the occluders and drops the wall);
   instead the wall is located from the BACK: the k-th point from the back, q, k = max(2, ceil(occluder_quantile
   * n)) (occluder_quantile 25 %: n = 8 points -> the 2nd, 40 -> the 10th), the points with
   h <= q + generalisation_allowance_m form the back cluster, its median m_b and robust scale
   sc = max(1.4826 MAD_b, MAD_SCALE_FLOOR_M, sigma_rot_i) (as step 4 of the assigner); a point with
   h > m_b + max(mad_k * sc, generalisation_allowance_m) is an occluder. Works while the wall keeps at least
   k of the plane's points (a small transverse wall behind a sign: 2 wall points among 8). Points behind are
   left to the median/MAD test (run afterwards).
2. **Facade consensus** (`AssignmentConfig.facade_consensus`; `ConsensusAssigner` wraps an assigner). A
   facade that is wrong in the model (moved, tilted) or whose points are clutter that the occluder test could
   not tell (an object covering the whole visible part of a small wall) is internally consistent: the
   per-plane tests cannot see it. It shows only against the other planes and the predicted pose. Per epoch,
   iterative data snooping on whole facades: the one-epoch least-squares correction dx of the predicted pose
   (prior: the predicted covariance C) from the assigned points, where every model facade counts as at most
   `consensus_points` points (its point weights 1/sigma_LS^2 scaled by min(1, consensus_points / N_f)), so that
   one large facade cannot outvote several small ones that agree (a 0.5 m moved wall with 300 points against
   three walls of 30 points); for every model facade f its LEAVE-ONE-OUT mean residual m_f (its points'
   mean signed distance after the correction computed without f) and
       tau_f = generalisation_allowance_m + gate_k_sigma * sqrt(a_f P_-f a_f^T + sc_f^2 / N_f),
   a_f the mean pose Jacobian row of its points (a_i = d s_i / d[t, theta]), P_-f the covariance of that
   correction, sc_f the robust scale of its residuals (1.4826 MAD, floor 1 cm): its offset is more than the
   model generalisation plus what the pose and the point scatter allow. The facade with the largest
   |m_f| / tau_f > 1 is dropped and the rest tested again, until none exceeds; a dropped facade that the final
   correction explains (|m_f| <= tau_f) is taken back. The DTM rows always take part. Leaving f out matters
   when f alone constrains a direction (a transverse wall for the along-track position): the correction
   would follow its offset, the prediction does not.
   One-sided against the prediction alone: an occluder is always IN FRONT of its wall, so a facade whose
   leave-one-out mean residual puts its points BEHIND the predicted wall (m_f * side_f < 0, side_f = +1 when
   the sensor is on the normal's side, the majority of its points) is tested with the prediction's
   translation covariance widened by generalisation_allowance_m^2 per axis: the prediction was itself made
   from model facades good to the allowance, and may be wrong by that much after it followed an undetected
   occluder, so only OTHER facades can outvote such a facade (a moved model facade: yes; the true wall against a
   drifted prediction: no, it is kept and pulls the estimate back). Without it, a filter that had followed a
   panel in front of the only transverse wall rejected the true walls behind it for seconds (decisions.md #21).
   Stateless: every epoch is decided on its own, the same for every estimator (filters give their
   prediction, the smoother its smoothed pose and marginal at re-assignment).
3. **Temporal facade test** (`AssignmentConfig.temporal_test`; `leave_facade_out_test`, called by the batch
   smoother on all epochs' new assignments in its re-assignment rounds). An occluder that hides a whole small
   wall in one epoch is, in that epoch, the same as the wall seen from a pose that is off along its normal
   (decisions.md #21). Over time it is not: a wall does not move, so its offset towards the sensor,
   h_jf = mean(s) * side per sighting (epoch j, facade f), is the same in all its sightings up to the pose
   error and the point noise, and the model's generalisation error, the same in every sighting, cancels.
   The smoothed poses cannot show it: where the facade is the only constraint along its normal (a transverse
   wall at the start, seed 1), the smoothed trajectory bends to follow the occluder (measured: panel 0.29 m in
   front of UC_E00_wall3 during 0.2-1.4 s, smoothed pose 22 cm off, the panel's sightings at the smoothed pose
   within 5 cm of the wall's). So each facade's sightings are seen from the trajectory estimated WITHOUT
   that facade: the graph linearised at the solution minus f's point-group factors of all epochs (negated
   Hessian factors), one elimination per facade: the leave-facade-out step and marginals; per sighting h at
   the retracted pose and its variance var from that marginal (the pose Jacobian of the mean residual). Then
   per facade with >= temporal_min_sightings sightings the wall is located from the BACK, as step 1 does
   within an epoch (the k-th sighting from the back, k = max(2, ceil(occluder_quantile * n)); the sightings
   within the allowance of it; their median c_f), so that an occluder seen in most of a facade's sightings
   does not move the reference, and the robust scale sc_f = max(1.4826 MAD, SCALE_FLOOR_M) of ALL its
   sightings about their median (the leave-facade-out marginals are over-confident where the remaining
   information is the tiny along-track components of the street walls, whose generalisation errors are
   systematic: at the end of seed 20201's drive the trajectory without a transverse wall drifted ~30 cm
   across its sightings with sigma 2.5 cm; that drift spreads the sightings, an occluder in a minority or a
   clear majority of them does not); a sighting with
       h_jf - c_f > max(generalisation_allowance_m, temporal_k * sqrt(sc_f^2 + var_jf))
   (IN FRONT of the facade's own wall, one-sided as steps 1 and 2: points behind a wall cannot be an occluder)
   is dropped in that epoch. With `temporal_group_deg` (30 deg by default) the leave-out removes, with f, every
   model facade whose normal is within that angle of f's (either sense) and that is seen during f's sightings:
   two contaminated facades that share the information along their normal (two transverse walls at the start,
   each with a panel in front) would otherwise mask each other (decision #28); if the group leaves the system
   singular, f alone is left out. With `temporal_relative` (default) a sighting that would be dropped with
   var_jf = 0 but not with it is compared with the facade's wall sighting (the back cluster) nearest in time
   instead: var_jf becomes Var(h_jf - h_rf) from the joint leave-out marginal of the two epochs
   (`_relative_variances`; the pose errors of nearby epochs are strongly correlated through the motion model,
   so the comparison is far more precise than either absolute offset; decision #28). The floor keeps parts
   of a generalised facade that lie up to the allowance in front of the rest. Limits: a facade hidden in all
   its sightings has no wall to compare with (only the
   consensus of step 2 can see it); the cost is one elimination of the whole graph per facade and round.
   Needs all epochs: the smoother only (filters decide epoch by epoch). `temporal_facade_mask` is the same
   test on given poses (no leave-out, no pose variance).
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from georef_fg.conventions import FloatArray, Pose
from georef_fg.estimators.base import Assignment, assign_with_cap

log = logging.getLogger(__name__)

__all__ = ["occluder_mask", "ConsensusAssigner", "ConsensusStats", "facade_consensus", "MAD_TO_SIGMA",
           "temporal_facade_mask", "temporal_facade_test", "TemporalStats"]

MAD_TO_SIGMA = 1.4826
#: smallest robust scale (m) of the occluder and consensus tests (as assignment.MAD_SCALE_FLOOR_M)
SCALE_FLOOR_M = 0.01
#: the occluder test's back anchor is at least the 2nd point from the back: one stray point behind a wall
#: (through a window) cannot make the wall points occluders
OCCLUDER_MIN_BACK = 2


# --------------------------------------------------------------------------------------------------------------
# grouped order statistics (groups = contiguous runs after a sort)
# --------------------------------------------------------------------------------------------------------------
def _grouped_median(x: FloatArray, grp: np.ndarray, n_groups: int) -> FloatArray:
    """(n_groups,) median of x per group (NaN where empty); grp (N,) int in [0, n_groups)."""
    out = np.full(n_groups, np.nan)
    if x.size == 0:
        return out
    o = np.lexsort((x, grp))
    xs, gs = x[o], grp[o]
    counts = np.bincount(gs, minlength=n_groups)
    starts = np.cumsum(counts) - counts
    ok = counts > 0
    lo = starts[ok] + (counts[ok] - 1) // 2
    hi = starts[ok] + counts[ok] // 2
    out[ok] = 0.5 * (xs[lo] + xs[hi])
    return out


# --------------------------------------------------------------------------------------------------------------
# 1. occluder test
# --------------------------------------------------------------------------------------------------------------
def occluder_mask(label: np.ndarray, s: FloatArray, srot: FloatArray, q: FloatArray, normals: FloatArray,
                  n_facades: int, quantile: float, allowance_m: float, mad_k: float,
                  min_points: int = 5) -> np.ndarray:
    """(M,) bool: points in front of their facade's wall (module docstring, step 1).

    label (M,) plane label per point (facade index < n_facades; DTM cells and -1 are never flagged), s (M,)
    signed distances to it (m), srot (M,) orientation part of the predicted sigma (m), q (M,3) the rotated
    lever arms R p_b (p_w - t), normals (n_facades,3) facade unit normals. Facades with fewer than min_points
    points are left alone."""
    M = label.size
    out = np.zeros(M, dtype=bool)
    sel = np.flatnonzero((label >= 0) & (label < n_facades))
    if sel.size == 0:
        return out
    lab = label[sel]
    n = normals[lab]
    side = -np.sign(np.einsum("ij,ij->i", q[sel], n))
    side[side == 0] = 1.0
    h = s[sel] * side
    # contiguous groups sorted by (facade, h)
    o = np.lexsort((h, lab))
    lab, h, sr, idx = lab[o], h[o], srot[sel][o], sel[o]
    new = np.empty(lab.size, dtype=bool)
    new[0] = True
    np.not_equal(lab[1:], lab[:-1], out=new[1:])
    grp = np.cumsum(new) - 1
    G = int(grp[-1]) + 1
    counts = np.bincount(grp, minlength=G)
    starts = np.flatnonzero(new)
    # the back anchor: the k-th nearest-to-the-back point, k = max(OCCLUDER_MIN_BACK, ceil(quantile * n))
    kth = np.maximum(np.minimum(OCCLUDER_MIN_BACK, counts), np.ceil(quantile * counts).astype(np.int64))
    qh = h[starts + kth - 1]
    back = h <= qh[grp] + allowance_m
    gb = np.where(back, grp, G)                         # G: a dummy group for the others
    mb = _grouped_median(h, gb, G + 1)[:G]
    dev = np.abs(h - mb[grp])
    mad = _grouped_median(dev, gb, G + 1)[:G]
    scale = np.maximum(np.maximum(MAD_TO_SIGMA * mad, SCALE_FLOOR_M)[grp], sr)
    front = h > mb[grp] + np.maximum(mad_k * scale, allowance_m)
    front &= (counts >= min_points)[grp]
    out[idx[front]] = True
    return out


# --------------------------------------------------------------------------------------------------------------
# 2. facade consensus
# --------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ConsensusStats:
    """One epoch's consensus: facades and points dropped, the correction dx [t, theta] (m, rad)."""

    dropped_facades: tuple[str, ...] = ()
    n_dropped_points: int = 0
    dx: tuple[float, ...] = (0.0,) * 6
    offsets_m: dict[str, float] = dataclasses.field(default_factory=dict)


def _jacobian(points_b: FloatArray, pose: Pose, normals: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(a (N,6) = d s / d[t, theta] of the signed distances, q (N,3) = R p_b)."""
    from georef_fg.objectspace.assignment import pose_normal_jacobian

    return pose_normal_jacobian(points_b, pose, normals), points_b @ pose.R.T


def facade_consensus(asg: Assignment, pose: Pose, pose_cov: FloatArray | None, allowance_m: float,
                     gate_k: float, consensus_points: int) -> tuple[np.ndarray, ConsensusStats]:
    """(keep (n_planes,) bool, stats): the model facades of `asg` consistent with the consensus (module
    docstring, step 2); DTM cells and constraint facades are always kept."""
    P = asg.n_planes
    keep = np.ones(P, dtype=bool)
    kinds = np.array(asg.plane_kind) if P else np.zeros(0, dtype=str)
    model = kinds == "model"
    if P == 0 or not model.any() or pose_cov is None:
        return keep, ConsensusStats()
    C = 0.5 * (np.asarray(pose_cov, float) + np.asarray(pose_cov, float).T)
    try:
        Cinv = np.linalg.inv(C)
    except np.linalg.LinAlgError:
        Cinv = np.linalg.pinv(C)
    if not np.all(np.isfinite(Cinv)):
        return keep, ConsensusStats()
    # the prediction alone may outvote a facade only where it sees the facade's points IN FRONT of the wall
    # (occluder-like); points BEHIND the predicted wall cannot be clutter: there the prediction counts as
    # uncertain by the generalisation allowance, so that other facades must outvote the facade (no lock-in of
    # a wrong prediction against the true wall)
    Cinv_w = np.linalg.inv(C + np.diag([allowance_m ** 2] * 3 + [0.0] * 3))
    pi = np.asarray(asg.plane_index, dtype=np.int64)
    a, q = _jacobian(asg.points_b, pose, asg.normals)
    s = np.einsum("ij,ij->i", q + pose.t, asg.normals) - asg.offsets
    use = ~(kinds == "constraint")[pi]                    # constraint planes: their own state, not the model's
    N = np.bincount(pi, minlength=P).astype(float)
    vote = np.where(model, np.minimum(1.0, consensus_points / np.maximum(N, 1.0)), 1.0)
    w0 = np.where(use, vote[pi] / asg.sigma_m ** 2, 0.0)
    Nm = np.maximum(N, 1.0)
    abar = np.stack([np.bincount(pi, a[:, j], minlength=P) for j in range(6)], axis=1) / Nm[:, None]
    # robust scale of each plane's residuals about its median (pose-independent up to rotation)
    med = _grouped_median(s, pi, P)
    sc = np.maximum(MAD_TO_SIGMA * _grouped_median(np.abs(s - med[pi]), pi, P), SCALE_FLOOR_M)
    # per-plane information and gradient (unit robust weight): H_f = sum w a a^T, g_f = sum w a s
    ia, ib = np.triu_indices(6)
    Hf = np.zeros((P, 6, 6))
    Hf[:, ia, ib] = np.stack([np.bincount(pi, w0 * a[:, x] * a[:, y], minlength=P) for x, y in zip(ia, ib)],
                             axis=1)
    Hf[:, ib, ia] = Hf[:, ia, ib]
    gf = np.stack([np.bincount(pi, w0 * a[:, x] * s, minlength=P) for x in range(6)], axis=1)
    sbar = np.bincount(pi, s, minlength=P) / Nm
    base = ~model                                          # DTM cells, constraint planes: always in
    # side of the sensor per plane (+1: on the normal's side), the majority of its points
    side_f = -np.sign(np.bincount(pi, np.sign(np.einsum("ij,ij->i", q, asg.normals)), minlength=P))
    side_f[side_f == 0] = 1.0

    def solve(active: np.ndarray, test: np.ndarray, prior: FloatArray = Cinv):
        """dx with the planes `active`; for the planes `test`: the leave-one-out mean residual and tau."""
        wgt = (active | base).astype(float)
        H = prior + np.einsum("p,pij->ij", wgt, Hf)
        g = wgt @ gf
        Hl = H[None] - wgt[test, None, None] * Hf[test]
        gl = g[None] - wgt[test, None] * gf[test]
        sol = np.linalg.solve(Hl, np.concatenate([-gl[..., None], abar[test][..., None]], axis=2))
        m_t = sbar[test] + np.einsum("pi,pi->p", abar[test], sol[..., 0])
        var = np.einsum("pi,pi->p", abar[test], sol[..., 1])
        tau_t = allowance_m + gate_k * np.sqrt(np.maximum(var, 0.0) + sc[test] ** 2 / Nm[test])
        return -np.linalg.solve(H, g), m_t, tau_t

    # iterative data snooping on facades: drop the facade with the largest |m| / tau while it exceeds 1
    active = model.copy()
    m = np.zeros(P)
    tau = np.full(P, np.inf)
    try:
        for _ in range(int(model.sum())):
            ti = np.flatnonzero(active)
            dx, m_t, tau_t = solve(active, ti)
            if not ti.size:
                break
            behind = m_t * side_f[ti] < 0
            if behind.any():
                _, m_w, tau_w = solve(active, ti, Cinv_w)
                m_t, tau_t = np.where(behind, m_w, m_t), np.where(behind, tau_w, tau_t)
            m[ti], tau[ti] = m_t, tau_t
            worst = int(np.argmax(np.abs(m_t) / tau_t))
            if abs(m_t[worst]) <= tau_t[worst]:
                break
            active[ti[worst]] = False
        out = np.flatnonzero(model & ~active)
        if out.size:                                       # re-admit what the final consensus explains
            _, m_o, tau_o = solve(active, out)
            back = np.abs(m_o) <= tau_o
            active[out[back]] = True
            m[out], tau[out] = m_o, tau_o
            dx = solve(active, np.zeros(0, dtype=np.int64))[0]
    except np.linalg.LinAlgError:
        return keep, ConsensusStats()
    bad = model & ~active
    keep = ~bad
    ids = tuple(asg.plane_ids[j] for j in np.flatnonzero(bad))
    stats = ConsensusStats(ids, int(N[bad].sum()), tuple(float(v) for v in dx),
                           {asg.plane_ids[j]: float(m[j]) for j in np.flatnonzero(bad)})
    return keep, stats


def select_planes(asg: Assignment, keep: np.ndarray) -> Assignment:
    """The assignment with only the planes `keep` (n_planes,) bool; dropped points count as rejected."""
    if keep.all():
        return asg
    return asg.keep_points(keep[asg.plane_index])


class ConsensusAssigner:
    """An Assigner that drops the facades inconsistent with the epoch's consensus (module docstring, step 2).

    inner: the PlaneAssigner (any Assigner); cfg: AssignmentConfig (generalisation_allowance_m, gate_k_sigma,
    consensus_points). `last_consensus` holds the ConsensusStats of the most recent call; every other attribute
    is the inner assigner's."""

    def __init__(self, inner: Any, cfg: Any) -> None:
        self.inner = inner
        self.cfg = cfg
        self.last_consensus = ConsensusStats()

    def assign(self, points_b: FloatArray, pose: Pose, pose_cov: FloatArray,
               gate_cap_m: float | None = None) -> Assignment:
        asg = assign_with_cap(self.inner, points_b, pose, pose_cov, gate_cap_m)
        keep, st = facade_consensus(asg, pose, pose_cov, self.cfg.generalisation_allowance_m,
                                    self.cfg.gate_k_sigma, self.cfg.consensus_points)
        self.last_consensus = st
        return select_planes(asg, keep)

    def __getattr__(self, name: str) -> Any:
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


# --------------------------------------------------------------------------------------------------------------
# 3. temporal facade test (the smoother's re-assignment rounds)
# --------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TemporalStats:
    """One temporal test over all epochs: sightings (epoch, facade) tested and dropped, points dropped, and per
    dropped sighting (epoch index, facade id, its offset towards the sensor above the facade's median, m)."""

    n_sightings: int = 0
    n_dropped: int = 0
    n_dropped_points: int = 0
    dropped: tuple[tuple[int, str, float], ...] = ()
    n_tested_facades: int = 0
    n_left_out: int = 0          # facades left out over all tests (= n_tested_facades without grouping)


def temporal_facade_mask(assignments: Any, poses: Any, k: float, floor_m: float, min_sightings: int,
                         quantile: float = 0.25, allowance_m: float | None = None
                         ) -> tuple[list[np.ndarray], TemporalStats]:
    """(keep per epoch: (n_planes,) bool, stats): `sighting_flags` on the sightings of the model facades seen
    from the given poses (no pose variance), e.g. the smoothed ones (module docstring, step 3, without leaving
    the facade out). assignments: one Assignment per epoch; poses: the epochs' Pose; allowance_m (default
    floor_m) the width of the back cluster. DTM cells and constraint facades are always kept."""
    allowance_m = floor_m if allowance_m is None else allowance_m
    keeps = [np.ones(a.n_planes, dtype=bool) for a in assignments]
    fac_id: dict[str, int] = {}
    ep_l, pl_l, f_l, h_l, n_l = [], [], [], [], []
    for j, (asg, pose) in enumerate(zip(assignments, poses)):
        if asg.n_planes == 0:
            continue
        sel, h, _, N, _ = _sightings(asg, pose)
        ep_l.append(np.full(sel.size, j))
        pl_l.append(sel)
        f_l.append(np.array([fac_id.setdefault(asg.plane_ids[p], len(fac_id)) for p in sel], dtype=np.int64))
        h_l.append(h)
        n_l.append(N)
    if not ep_l:
        return keeps, TemporalStats()
    ep, pl, fac, h, npts = (np.concatenate(v) for v in (ep_l, pl_l, f_l, h_l, n_l))
    bad, excess = sighting_flags(fac, h, np.zeros(h.size), len(fac_id), k, floor_m, allowance_m, quantile,
                                 min_sightings)
    names = list(fac_id)
    dropped = []
    for i in np.flatnonzero(bad):
        keeps[int(ep[i])][int(pl[i])] = False
        dropped.append((int(ep[i]), names[int(fac[i])], float(excess[i])))
    return keeps, TemporalStats(int(h.size), int(bad.sum()), int(npts[bad].sum()), tuple(dropped))


def temporal_facade_test(assignments: Any, poses: Any, cfg: Any) -> tuple[list[Assignment], TemporalStats]:
    """The assignments without the sightings temporal_facade_mask drops (cfg: AssignmentConfig:
    temporal_k, generalisation_allowance_m as the floor, temporal_min_sightings)."""
    keeps, st = temporal_facade_mask(assignments, poses, cfg.temporal_k, cfg.generalisation_allowance_m,
                                     cfg.temporal_min_sightings)
    return [select_planes(a, kp) for a, kp in zip(assignments, keeps)], st


def sighting_flags(fac: np.ndarray, h: FloatArray, var: FloatArray, n_fac: int, k: float, floor_m: float,
                   allowance_m: float, quantile: float, min_sightings: int) -> tuple[np.ndarray, FloatArray]:
    """(bad (S,) bool, excess (S,) m) of S sightings: facade index fac (S,), offset towards the sensor h (S,),
    its variance var (S,) m^2 from the pose. Per facade the wall is located from the back, as the occluder
    test does within an epoch: the k-th sighting from the back (k = max(2, ceil(quantile * n))), the sightings
    within allowance_m of it and their median c; the robust scale sc = 1.4826 MAD of all the facade's sightings
    about their median (>= SCALE_FLOOR_M); a sighting is bad when h - c > max(floor_m, k * sqrt(sc^2 + var))
    (facades with >= min_sightings sightings)."""
    S = h.size
    if S == 0:
        return np.zeros(0, dtype=bool), np.zeros(0)
    o = np.lexsort((h, fac))
    fs, hs = fac[o], h[o]
    counts = np.bincount(fac, minlength=n_fac)
    starts = np.cumsum(counts) - counts
    kth = np.maximum(np.minimum(OCCLUDER_MIN_BACK, counts), np.ceil(quantile * counts).astype(np.int64))
    qh = np.full(n_fac, np.nan)
    ok = counts > 0
    qh[ok] = hs[starts[ok] + kth[ok] - 1]
    back = h <= qh[fac] + allowance_m
    gb = np.where(back, fac, n_fac)
    c = _grouped_median(h, gb, n_fac + 1)[:n_fac]
    # the scale from ALL sightings about their median: a pose that drifts across the sightings (a trajectory
    # end without the facade) spreads them, an occluder in a minority (or a clear majority) of them does not
    med = _grouped_median(h, fac, n_fac)
    sc = np.maximum(MAD_TO_SIGMA * _grouped_median(np.abs(h - med[fac]), fac, n_fac), SCALE_FLOOR_M)
    excess = h - c[fac]
    thr = np.maximum(floor_m, k * np.sqrt(sc[fac] ** 2 + np.maximum(var, 0.0)))
    bad = (counts[fac] >= min_sightings) & (excess > thr)
    return bad, excess


def _sightings(asg: Assignment, pose: Pose) -> tuple[np.ndarray, FloatArray, FloatArray, np.ndarray, FloatArray]:
    """Model-facade sightings of one epoch at `pose`: (plane numbers j, h_j = mean signed distance towards the
    sensor, side_j, point counts, mean d s / d[omega_body, v_body] (Pose3 tangent) rows (n, 6))."""
    P = asg.n_planes
    model = np.array([kd == "model" for kd in asg.plane_kind], dtype=bool) if P else np.zeros(0, dtype=bool)
    pi = np.asarray(asg.plane_index, dtype=np.int64)
    R = pose.R
    q = asg.points_b @ R.T
    s = np.einsum("ij,ij->i", q + pose.t, asg.normals) - asg.offsets
    N = np.bincount(pi, minlength=P)
    side = -np.sign(np.bincount(pi, np.sign(np.einsum("ij,ij->i", q, asg.normals)), minlength=P))
    side[side == 0] = 1.0
    Nm = np.maximum(N, 1)
    h = side * np.bincount(pi, s, minlength=P) / Nm
    # d s / d omega_body = (p_b x u) . omega, d s / d v_body = u . v, u = R^T n
    u = asg.normals @ R
    cr = np.cross(asg.points_b, u)
    J = np.column_stack([cr, u])
    Jm = np.stack([np.bincount(pi, J[:, c], minlength=P) for c in range(6)], axis=1) / Nm[:, None]
    sel = np.flatnonzero(model & (N > 0))
    return sel, h[sel], side[sel], N[sel], Jm[sel]


def _relative_variances(bt: Any, h: FloatArray, var: FloatArray, ks: np.ndarray, J: FloatArray, first: int,
                        cfg: Any) -> dict[int, float]:
    """Var(h_i - h_r) of one facade's sightings that lie in front of its wall by more than the test would allow
    with var_i = 0, r the wall sighting (back cluster, as `sighting_flags` locates it) nearest in time, from
    the joint leave-facade-out marginal of X(k_i), X(k_r) (12x12, `jointMarginalCovariance`): the pose errors
    of nearby epochs are strongly correlated (motion model), so the comparison with the wall is much more
    precise than either sighting's absolute offset. Returns {first + i: variance} for those sightings (the
    others keep var_i; a sighting whose variance cannot be formed keeps var_i too)."""
    from georef_fg.estimators.graph.keys import X

    n = h.size
    zero = np.zeros(n, dtype=np.int64)
    bad0, excess = sighting_flags(zero, h, np.zeros(n), 1, cfg.temporal_k, cfg.generalisation_allowance_m,
                                  cfg.generalisation_allowance_m, cfg.occluder_quantile, cfg.temporal_min_sightings)
    badv, _ = sighting_flags(zero, h, var, 1, cfg.temporal_k, cfg.generalisation_allowance_m,
                             cfg.generalisation_allowance_m, cfg.occluder_quantile, cfg.temporal_min_sightings)
    todo = np.flatnonzero(bad0 & ~badv)
    if todo.size == 0:
        return {}
    back = np.flatnonzero(excess <= cfg.generalisation_allowance_m + 1e-12)   # at the wall (c +- allowance)
    if back.size == 0:
        return {}
    out: dict[int, float] = {}
    for i in todo:
        r = back[np.argmin(np.abs(ks[back] - ks[i]))]
        if ks[r] == ks[i]:
            continue
        try:
            C = np.asarray(bt.jointMarginalCovariance([X(int(ks[i])), X(int(ks[r]))]).fullMatrix())
        except RuntimeError:
            continue
        a = np.concatenate([J[i], -J[r]])
        v = float(a @ C @ a)
        if np.isfinite(v) and v >= 0.0:
            out[first + int(i)] = min(v, float(var[i]) + float(var[r]) + 2.0 * np.sqrt(var[i] * var[r]))
    return out


def leave_facade_out_test(problem: Any, values: Any, old: Any, new: Any, kernel: str, robust_k: float,
                          cfg: Any) -> tuple[list[Assignment], TemporalStats]:
    """The temporal facade test of the batch smoother (module docstring, step 3), on the NEW assignments of all
    epochs, with every facade's sightings seen from the trajectory estimated WITHOUT that facade.

    problem: the solved graph (linearize(values) -> gtsam.GaussianFactorGraph; its point factors were made from
    the assignments `old`), values: its solution (X(k) gtsam.Pose3). Per model facade f with at least
    cfg.temporal_min_sightings sightings in `new`: the graph linearised at the solution, f's point-group
    factors of every epoch (from `old`; the same group factor, kernel and threshold as the builder's with a
    robust kernel, linearised at the solution) subtracted (a negated HessianFactor each: the linear system
    without f), one elimination: the leave-facade-out step delta and marginals; each sighting's offset towards
    the sensor h at X(k) retracted by delta_k and its variance from that marginal; then `sighting_flags`
    (floor cfg.generalisation_allowance_m, k cfg.temporal_k, quantile cfg.occluder_quantile). One elimination
    of the whole graph per facade."""
    import gtsam

    from georef_fg.estimators.graph import factors as fac
    from georef_fg.estimators.graph.builder import pose_of
    from georef_fg.estimators.graph.keys import X

    K = len(new)
    stars = [pose_of(values.atPose3(X(k))) for k in range(K)]
    by_fac: dict[str, list[tuple[int, int]]] = {}
    for k, a in enumerate(new):
        sel = _sightings(a, stars[k])[0]
        for j in sel:
            by_fac.setdefault(a.plane_ids[j], []).append((k, int(j)))
    cand = [f for f, sg in by_fac.items() if len(sg) >= cfg.temporal_min_sightings]
    if not cand:
        return list(new), TemporalStats()
    grouped = cfg.temporal_group_deg > 0.0
    group_cos = np.cos(np.radians(cfg.temporal_group_deg))
    old_rows: dict[str, list[tuple[int, np.ndarray]]] = {}
    normal: dict[str, np.ndarray] = {}
    span: dict[str, tuple[int, int]] = {}
    for k, a in enumerate(old):
        pi = np.asarray(a.plane_index, dtype=np.int64)
        for j, (pid, kd) in enumerate(zip(a.plane_ids, a.plane_kind)):
            if kd == "model" and (grouped or pid in by_fac):
                rows = np.flatnonzero(pi == j)
                if rows.size:
                    old_rows.setdefault(pid, []).append((k, rows))
                    normal.setdefault(pid, a.normals[rows[0]])
                    k0, k1 = span.get(pid, (k, k))
                    span[pid] = (min(k0, k), max(k1, k))

    def group_of(f: str) -> list[str]:
        """f and, with temporal_group_deg > 0, every model facade of nearly the same normal (within that angle,
        either sense) seen during f's sightings: the facades that share f's information along its normal."""
        if not grouped or f not in normal:
            return [f]
        k0, k1 = by_fac[f][0][0], by_fac[f][-1][0]
        return [f] + [g for g in old_rows if g != f and abs(float(normal[g] @ normal[f])) >= group_cos
                      and span[g][0] <= k1 and span[g][1] >= k0]
    lin = problem.linearize(values)
    names = {f: i for i, f in enumerate(cand)}
    S_fac, S_h, S_var, S_k, S_j, S_n = [], [], [], [], [], []
    rel_var: dict[int, float] = {}     # sighting number -> Var(h_i - h_r) against the nearest wall sighting
    n_tested = n_left_total = 0
    for f in cand:
        bt = None
        group = group_of(f)
        for group in ([group, [f]] if len(group) > 1 else [group]):
            n_left = len(group)
            gf = gtsam.GaussianFactorGraph()
            gf.push_back(lin)
            for g in group:
                for k, rows in old_rows.get(g, ()):
                    a = old[k]
                    lf = fac.point_plane_group_factor(X(k), a.points_b[rows], a.normals[rows], a.offsets[rows],
                                                      a.sigma_m[rows], kernel, robust_k).linearize(values)
                    gf.push_back(gtsam.HessianFactor(lf).negate())
            try:
                bt = gf.eliminateMultifrontal()
                delta = bt.optimize()
                break
            except RuntimeError:                          # the group made the system determinate
                bt = None
        if bt is None:                                    # f alone made the system determinate: untestable
            continue
        n_tested += 1
        n_left_total += n_left
        first = len(S_h)
        rows_J = []
        for k, j in by_fac[f]:
            p3 = values.atPose3(X(k)).retract(np.asarray(delta.at(X(k))))
            sel, h, _, n, Jm = _sightings(select_planes(new[k], np.arange(new[k].n_planes) == j), pose_of(p3))
            if sel.size != 1:
                continue
            C = np.asarray(bt.marginalCovariance(X(k)))
            S_fac.append(names[f])
            S_h.append(h[0])
            S_var.append(float(Jm[0] @ C @ Jm[0]))
            S_k.append(k)
            S_j.append(j)
            S_n.append(int(n[0]))
            rows_J.append(Jm[0])
        if cfg.temporal_relative and len(S_h) - first >= cfg.temporal_min_sightings:
            rel_var.update(_relative_variances(bt, np.array(S_h[first:]), np.array(S_var[first:]),
                                               np.array(S_k[first:]), np.array(rows_J), first, cfg))
    if not S_h:
        return list(new), TemporalStats()
    fa, h, var = np.array(S_fac), np.array(S_h), np.array(S_var)
    for i, v in rel_var.items():        # the variance of the comparison with the facade's own wall
        var[i] = v
    bad, excess = sighting_flags(fa, h, var, len(cand), cfg.temporal_k, cfg.generalisation_allowance_m,
                                 cfg.generalisation_allowance_m, cfg.occluder_quantile, cfg.temporal_min_sightings)
    keeps = [np.ones(a.n_planes, dtype=bool) for a in new]
    dropped = []
    for i in np.flatnonzero(bad):
        keeps[S_k[i]][S_j[i]] = False
        dropped.append((S_k[i], cand[fa[i]], float(excess[i])))
    out = [select_planes(a, kp) for a, kp in zip(new, keeps)]
    return out, TemporalStats(int(h.size), int(bad.sum()), int(np.array(S_n)[bad].sum()), tuple(dropped),
                              n_tested, n_left_total)
