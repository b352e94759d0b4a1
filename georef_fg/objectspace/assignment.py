"""Assignment of one epoch's laser points to planes (METHOD.md section 5), given a predicted pose.

Frames and units: body-frame points p_b (metres) are moved to the world frame (local ENU) with the predicted
pose, p_w = t + R(theta) p_b; planes are Hesse planes n.p - d = 0 in the world frame; the pose covariance is
6x6 in the order [east, north, up, omega, phi, kappa] (m, rad).

The steps, all vectorised over points (Python loops run only over the facades, once in the constructor,
and over the assigned planes to name them):

1. **Predicted point uncertainty along the plane normal.** For point i and candidate plane normal n_i the
   signed distance s_i = n_i.(t + R p_b,i) - d has the pose Jacobian a_i = J_i^T n_i with
   J_i = [I_3, dR/domega p_b, dR/dphi p_b, dR/dkappa p_b] (3x6), so
   sigma_i^2 = a_i^T Sigma_pose a_i + sigma_LS^2 (sigma_LS of the plane class, MeasurementNoise).
   Only the normal component matters: an error along the plane does not move a point off it.
2. **Building model.** The nearest facade of every point (open3d RaycastingScene closest point on the
   earcut mesh, `BuildingModel.closest_facade`), among walls, plus roofs if `use_roofs` (LoD-2 roofs are
   coarse: ridge heights and pitches are generalised more than wall positions, and a UAV sees roofs at
   grazing angles, so they are off by default). Accept if
       |s_i| <= min(gate_k_sigma * sigma_i + generalisation_allowance_m, max_gate_m)
   - k*sigma_i: the predicted point's own uncertainty (3 sigma by default: 0.27 % of good points lost
     if the pose covariance is right);
   - generalisation_allowance_m (15 cm): real facades deviate from the LoD-2 plane (recesses, plaster,
     window reveals, modelling tolerance of the cadastre) independent of the pose;
   - max_gate_m (1 m): with a poor prediction (artificial pose, sigma 1 m) the k*sigma gate would reach
     metres and swallow parked cars, balconies and the neighbour facade; above ~1 m a point is more likely
     clutter than a model plane.
   and if the point's orthogonal projection onto the facade plane lies inside the facade polygon (holes
   respected) at least polygon_buffer_m (20 cm) from its boundary: near edges, corners, eaves and the wall
   foot the nearest-plane decision is ambiguous (adjacent facades, roof overhang, ground) and the model edge
   itself is generalised. Point-in-polygon uses the even-odd crossing rule in the plane's 2-D basis
   (u horizontal along walls, v = n x u), over all (point, edge of its facade) pairs at once.
3. **DTM.** Points not taken by a facade go to their DTM cell (`DTM.cell_id`, a 1 m grid, each cell the
   least-squares plane of its four nodes, `DTM.cell_planes`) if
       |s_i| <= min(max(dtm_gate_m, gate_k_sigma * sigma_pose_i), max_gate_m)
   with sigma_pose_i from step 1 with the cell normal and without sigma_LS: dtm_gate_m (50 cm) is the DTM's
   own tolerance (terrain roughness, interpolation error at kerbs and cambers), k*sigma_pose widens it when
   the pose is uncertain. sigma_LS_DTM is left out on purpose: it is the thesis's weight of the DTM rows
   (30 cm in the canyon), and k*30 cm = 90 cm would let the bodies of parked cars (0.3-1.5 m above the
   ground, often covering whole cells) into the ground planes whatever the pose.
4. **Robust per-plane test.** Per plane, median m and MAD of the signed distances; reject
   |s_i - m| > mad_k * max(1.4826 MAD, MAD_SCALE_FLOOR_M, sigma_rot_i). The floor (1 cm) stops a
   near-noise-free plane (MAD ~ 0) from rejecting its own points for sub-centimetre differences.
   sigma_rot_i, the orientation part of sigma_i (lever arm x attitude uncertainty, along n), covers the
   spread an attitude error of the prediction puts into one plane's distances: without it, a wall seen at
   5 m and at 30 m would keep only its larger patch (two clusters, small MAD) exactly when the far patch
   carries the attitude information. A translation error shifts a whole plane and needs no allowance. A
   linear trend across a plane (roughly uniform spread) is never cut for mad_k >= 2 (a uniform
   distribution's 1.4826 MAD is 0.74 of its half-width).
5. **Minimum support.** Planes with fewer than min_points_per_plane (model) / min_dtm_points_per_cell (DTM)
   surviving points are dropped: a handful of points cannot tell a plane from clutter and adds little.

Output (`estimators.base.Assignment`): points grouped by plane (model facades by facade index, then DTM cells
by cell id; within a plane the input order), plane_kind "model" / "dtm" / "constraint" (facade ids listed in
`constraint_facades`: their model plane is used only for this assignment), sigma_m = sigma_LS of the class
(the pose part is the estimator's business), n_rejected = all input points not assigned.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from georef_fg.config import AssignmentConfig, MeasurementNoise
from georef_fg.conventions import FloatArray, Pose, world_angular_rate_matrix
from georef_fg.errors import ConfigError
from georef_fg.estimators.base import Assignment

log = logging.getLogger(__name__)

__all__ = ["PlaneAssigner", "AssignmentStats", "pose_normal_jacobian", "predicted_sigma",
           "group_median", "robust_inliers", "PolygonIndex", "MAD_SCALE_FLOOR_M"]

#: Smallest robust scale (m) of the per-plane MAD test (see module docstring, step 4).
MAD_SCALE_FLOOR_M = 0.01
_MAD_TO_SIGMA = 1.4826
# DTMs up to this many cells get a cell-plane cache (32 bytes per cell: 128 MB at the limit).
_MAX_CACHED_CELLS = 4_000_000


# --------------------------------------------------------------------------------------------------------------
# uncertainty of the predicted point along a normal
# --------------------------------------------------------------------------------------------------------------
def _jacobian_from_rotated(q: FloatArray, n: FloatArray, E: FloatArray) -> FloatArray:
    """(N,6) a_i from q_i = R p_b,i (N,3), normals n (N,3) and E = world_angular_rate_matrix(theta)."""
    a = np.empty((q.shape[0], 6))
    a[:, :3] = n
    c = np.empty_like(q)
    c[:, 0] = q[:, 1] * n[:, 2] - q[:, 2] * n[:, 1]
    c[:, 1] = q[:, 2] * n[:, 0] - q[:, 0] * n[:, 2]
    c[:, 2] = q[:, 0] * n[:, 1] - q[:, 1] * n[:, 0]
    a[:, 3:] = c @ E
    return a


def _sigma_from_rotated(q: FloatArray, n: FloatArray, C: FloatArray | None, E: FloatArray,
                        sigma_ls_m: float) -> tuple[FloatArray, FloatArray]:
    """(sigma_i (N,) with sigma_LS, sigma_rot_i (N,): the orientation part alone) in metres."""
    var = np.full(q.shape[0], float(sigma_ls_m) ** 2)
    if C is None:
        return np.sqrt(var), np.zeros(q.shape[0])
    a = _jacobian_from_rotated(q, n, E)
    var += np.einsum("ij,ij->i", a @ C, a)           # einsum: axis-1 sums over 6 columns are slow
    ar = np.ascontiguousarray(a[:, 3:])
    var_rot = np.einsum("ij,ij->i", ar @ C[3:, 3:], ar)
    return np.sqrt(np.maximum(var, 0.0)), np.sqrt(np.maximum(var_rot, 0.0))


def _check_cov(pose_cov: FloatArray | None) -> FloatArray | None:
    """Symmetrised 6x6 covariance, or None if absent / all zero."""
    if pose_cov is None:
        return None
    C = np.asarray(pose_cov, dtype=float)
    if C.shape != (6, 6):
        raise ValueError(f"pose_cov must be 6x6, got {C.shape}")
    return 0.5 * (C + C.T) if np.any(C) else None


def pose_normal_jacobian(points_b: FloatArray, pose: Pose, normals: FloatArray) -> FloatArray:
    """a_i = J_i^T n_i: derivative of the signed distance n_i.(t + R p_b,i) - d w.r.t. [t, theta].

    points_b: (N,3) body frame m; normals: (N,3) or (3,) world unit normals. Returns (N,6).
    Uses dR/dtheta_k p = e_k x (R p) with e_k the columns of E(theta) (conventions.world_angular_rate_matrix),
    so n . (dR/dtheta_k p) = e_k . ((R p) x n): one cross product and a 3x3 product for all points."""
    P = np.asarray(points_b, dtype=float).reshape(-1, 3)
    n = np.broadcast_to(np.asarray(normals, dtype=float), P.shape)
    return _jacobian_from_rotated(P @ pose.R.T, n, world_angular_rate_matrix(pose.theta))


def predicted_sigma(points_b: FloatArray, pose: Pose, pose_cov: FloatArray | None, normals: FloatArray,
                    sigma_ls_m: float = 0.0) -> FloatArray:
    """(N,) sigma_i = sqrt(a_i^T Sigma_pose a_i + sigma_LS^2) in metres (see module docstring, step 1)."""
    P = np.asarray(points_b, dtype=float).reshape(-1, 3)
    n = np.broadcast_to(np.asarray(normals, dtype=float), P.shape)
    return _sigma_from_rotated(P @ pose.R.T, n, _check_cov(pose_cov), world_angular_rate_matrix(pose.theta),
                               sigma_ls_m)[0]


# --------------------------------------------------------------------------------------------------------------
# robust statistics per group
# --------------------------------------------------------------------------------------------------------------
def group_median(x: FloatArray, group: np.ndarray, n_groups: int) -> FloatArray:
    """(n_groups,) median of x per group (NaN for empty groups); group (N,) int in [0, n_groups)."""
    x = np.asarray(x, dtype=float)
    g = np.asarray(group, dtype=np.int64)
    counts = np.bincount(g, minlength=n_groups)
    med = np.full(n_groups, np.nan)
    if x.size == 0:
        return med
    lo_x, hi_x = float(x.min()), float(x.max())
    if np.isfinite(lo_x) and np.isfinite(hi_x) and n_groups * (hi_x - lo_x + 1.0) < 1e6:
        # one float sort on group * W + x (W > range of x), faster than lexsort; keys < 1e6 resolve
        # differences of 1e-10 (m), far below anything a median of laser distances could notice
        w = (hi_x - lo_x) + 1.0
        xs = x[np.argsort(g * w + (x - lo_x))]
    else:
        xs = x[np.lexsort((x, g))]
    starts = np.cumsum(counts) - counts
    ok = counts > 0
    lo = starts[ok] + (counts[ok] - 1) // 2
    hi = starts[ok] + counts[ok] // 2
    med[ok] = 0.5 * (xs[lo] + xs[hi])
    return med


def robust_inliers(s: FloatArray, group: np.ndarray, n_groups: int, k: float,
                   floor_m: float = MAD_SCALE_FLOOR_M, sigma_rot_m: FloatArray | None = None) -> np.ndarray:
    """(N,) bool: |s_i - median_g| <= k * max(1.4826 MAD_g, floor_m, sigma_rot_i), per group g.

    sigma_rot_m (N,): the part of each point's predicted sigma due to the orientation uncertainty; a tilt of
    the predicted pose spreads the distances of one plane by up to that much (module docstring, step 4)."""
    med = group_median(s, group, n_groups)
    dev = np.abs(s - med[group])
    mad = group_median(dev, group, n_groups)
    scale = np.maximum(_MAD_TO_SIGMA * mad, floor_m)[group]
    if sigma_rot_m is not None:
        scale = np.maximum(scale, sigma_rot_m)
    return dev <= k * scale


# --------------------------------------------------------------------------------------------------------------
# point in (buffered) facade polygon
# --------------------------------------------------------------------------------------------------------------
def _plane_basis(n: FloatArray) -> tuple[FloatArray, FloatArray]:
    """u, v with (u, v, n) right-handed; u horizontal whenever n is not vertical (walls: u along the wall)."""
    u = np.cross(np.array([0.0, 0.0, 1.0]), n)
    if np.linalg.norm(u) < 1e-6:  # horizontal plane
        u = np.cross(np.array([0.0, 1.0, 0.0]), n)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


class PolygonIndex:
    """Facade polygons in their own plane coordinates, for vectorised point-in-polygon tests.

    normals (F,3), d (F,), origin (F,3), u (F,3), v (F,3); edges of all rings (exterior and holes) as
    a (E,2) start and b (E,2) end points in (u, v) coordinates, facade f owning edges
    edge_start[f]:edge_start[f+1].
    """

    def __init__(self, facades: list[Any]) -> None:
        F = len(facades)
        self.normals = np.zeros((F, 3))
        self.d = np.zeros(F)
        self.origin = np.zeros((F, 3))
        self.u = np.zeros((F, 3))
        self.v = np.zeros((F, 3))
        A, B, counts = [], [], np.zeros(F, dtype=np.int64)
        for i, f in enumerate(facades):
            n = np.asarray(f.plane.n, dtype=float)
            u, v = _plane_basis(n)
            o = np.asarray(f.polygon, dtype=float).mean(axis=0)
            self.normals[i], self.d[i], self.origin[i], self.u[i], self.v[i] = n, f.plane.d, o, u, v
            for ring in (f.polygon, *f.holes):
                R = np.asarray(ring, dtype=float) - o
                uv = np.column_stack([R @ u, R @ v])
                A.append(uv)
                B.append(np.roll(uv, -1, axis=0))
                counts[i] += len(uv)
        self.a = np.vstack(A) if A else np.zeros((0, 2))
        self.b = np.vstack(B) if B else np.zeros((0, 2))
        self.edge_count = counts
        self._ax, self._ay = self.a[:, 0].copy(), self.a[:, 1].copy()
        self._bx, self._by = self.b[:, 0].copy(), self.b[:, 1].copy()
        self.edge_start = np.concatenate([[0], np.cumsum(counts)])

    def inside(self, points_w: FloatArray, facade_idx: np.ndarray, buffer_m: float) -> np.ndarray:
        """(N,) bool: projection of points_w (N,3) onto the plane of facade_idx (N,) lies inside that
        polygon and at least buffer_m from its boundary (i.e. inside the polygon eroded by buffer_m)."""
        P = np.asarray(points_w, dtype=float)
        fi = np.asarray(facade_idx, dtype=np.int64)
        m = fi.size
        if m == 0:
            return np.zeros(0, dtype=bool)
        rel = P - np.take(self.origin, fi, axis=0)
        pu = np.einsum("ij,ij->i", rel, np.take(self.u, fi, axis=0))
        pv = np.einsum("ij,ij->i", rel, np.take(self.v, fi, axis=0))
        ne = self.edge_count[fi]
        if np.any(ne == 0):  # a facade without edges contains nothing (not produced by the readers)
            out = np.zeros(m, dtype=bool)
            has = np.flatnonzero(ne > 0)
            out[has] = self.inside(P[has], fi[has], buffer_m)
            return out
        total = int(ne.sum())
        pair_start = np.cumsum(ne) - ne
        pe = np.arange(total) + np.repeat(self.edge_start[fi] - pair_start, ne)
        ax, ay, bx, by = (np.take(c, pe) for c in (self._ax, self._ay, self._bx, self._by))
        x, y = np.repeat(pu, ne), np.repeat(pv, ne)
        # even-odd crossings of a ray towards +u
        straddle = (ay > y) != (by > y)
        ex, ey = bx - ax, by - ay
        x_cross = ax + (y - ay) * ex / np.where(straddle, ey, 1.0)
        crossing = straddle & (x < x_cross)
        odd = (np.add.reduceat(crossing.astype(np.int32), pair_start) & 1) == 1
        if buffer_m <= 0:
            return odd
        # squared distance to the nearest edge; in-place arithmetic: fresh large temporaries cost page faults
        len2 = ex * ex
        len2 += ey * ey
        len2[len2 <= 0] = 1.0
        dx = np.subtract(x, ax, out=x)
        dy = np.subtract(y, ay, out=y)
        tt = dx * ex
        tt += dy * ey
        tt /= len2
        np.clip(tt, 0.0, 1.0, out=tt)
        ex *= tt
        ey *= tt
        dx -= ex
        dy -= ey
        dx *= dx
        dy *= dy
        dx += dy
        d2min = np.minimum.reduceat(dx, pair_start)
        return odd & (d2min >= buffer_m * buffer_m)


# --------------------------------------------------------------------------------------------------------------
# the assigner
# --------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AssignmentStats:
    """Counts of one assign() call, for diagnostics and `georef-fg inspect`."""

    n_input: int = 0
    n_nonfinite: int = 0
    n_model_gate: int = 0        # passed the signed-distance gate of their nearest facade
    n_model_polygon: int = 0     # ... and the buffered polygon test
    n_dtm_gate: int = 0          # remaining points that passed the DTM gate
    n_mad_rejected: int = 0
    n_small_plane_rejected: int = 0
    n_model_assigned: int = 0
    n_dtm_assigned: int = 0
    n_model_planes: int = 0
    n_dtm_planes: int = 0


class PlaneAssigner:
    """Assigns body-frame points to building-model facades and DTM cells (see module docstring).

    model: BuildingModel (world frame); dtm: DTM or None; cfg: thresholds; noise: sigma_LS per class;
    constraint_facades: facade ids whose plane_kind is "constraint". Implements `estimators.base.Assigner`.
    `last_stats` holds the AssignmentStats of the most recent call.
    """

    def __init__(self, model: Any, dtm: Any | None, cfg: AssignmentConfig, noise: MeasurementNoise,
                 constraint_facades: tuple[str, ...] = ()) -> None:
        self.model = model
        self.dtm = dtm if cfg.use_dtm else None
        self.cfg = cfg
        self.noise = noise
        facades = list(model.facades) if model is not None else []
        self._kinds: tuple[str, ...] = ("wall", "roof") if cfg.use_roofs else ("wall",)
        ids = [f.id for f in facades]
        id_set = set(ids)
        for c in constraint_facades:
            if c not in id_set:
                raise ConfigError(f"constraint facade {c!r} is not in the building model",
                                  "estimation.constraints.facades")
        cset = set(constraint_facades)
        for f in facades:
            if f.id in cset and f.kind not in self._kinds:
                log.warning("constraint facade %s is a %s, which the assignment does not use", f.id, f.kind)
        self._facade_ids = tuple(ids)
        self._facade_kind = tuple("constraint" if i in cset else "model" for i in ids)
        self._has_facades = any(f.kind in self._kinds for f in facades)
        self._poly = PolygonIndex(facades)
        self.last_stats = AssignmentStats()
        self._cell_cache: tuple[np.ndarray, FloatArray, FloatArray] | None = None

    @classmethod
    def from_config(cls, model: Any, dtm: Any | None, config: Any) -> "PlaneAssigner":
        """From an EstimationConfig: its assignment thresholds, measurement noise and constraint facades."""
        return cls(model, dtm, config.assignment, config.measurement, tuple(config.constraints.facades))

    def _cell_planes(self, cells: np.ndarray) -> tuple[FloatArray, FloatArray]:
        """DTM.cell_planes with a lazy per-cell cache (the DTM does not change; saves the 3x3 eigen-solves)."""
        n_cells = int(getattr(self.dtm, "n_cells", 0))
        if not 0 < n_cells <= _MAX_CACHED_CELLS:
            cn, cd = self.dtm.cell_planes(cells)
            return np.asarray(cn, dtype=float).reshape(-1, 3), np.asarray(cd, dtype=float).reshape(-1)
        if self._cell_cache is None:
            self._cell_cache = (np.zeros(n_cells, dtype=bool), np.zeros((n_cells, 3)), np.zeros(n_cells))
        done, cn_all, cd_all = self._cell_cache
        todo = cells[~done[cells]]
        if todo.size:
            cn, cd = self.dtm.cell_planes(todo)
            cn_all[todo] = np.asarray(cn, dtype=float).reshape(-1, 3)
            cd_all[todo] = np.asarray(cd, dtype=float).reshape(-1)
            done[todo] = True
        return cn_all[cells], cd_all[cells]

    def assign(self, points_b: FloatArray, pose: Pose, pose_cov: FloatArray) -> Assignment:
        """points_b (N,3) body frame m; pose: predicted body -> world; pose_cov (6,6) [t, theta] (m, rad)."""
        return self.assign_with_stats(points_b, pose, pose_cov)[0]

    def assign_with_stats(self, points_b: FloatArray, pose: Pose, pose_cov: FloatArray | None
                          ) -> tuple[Assignment, AssignmentStats]:
        """assign() plus the counts of every stage (also kept in `last_stats`)."""
        cfg, noise = self.cfg, self.noise
        P = np.asarray(points_b, dtype=float).reshape(-1, 3)
        N = P.shape[0]
        if N == 0:
            self.last_stats = AssignmentStats()
            return Assignment.empty(), self.last_stats
        n_nonfinite = 0
        if not np.isfinite(P[:, 0] + P[:, 1] + P[:, 2]).all():
            finite = np.isfinite(P).all(axis=1)
            n_nonfinite = int(N - finite.sum())
            P = P[finite]
        C = _check_cov(pose_cov)
        E = world_angular_rate_matrix(pose.theta)
        Q = P @ pose.R.T                   # rotated lever arms R p_b
        Pw = Q + pose.t
        M = P.shape[0]
        F = len(self._facade_ids)
        label = np.full(M, -1, dtype=np.int64)   # plane label: facade index, or F + DTM cell rank
        s_all = np.zeros(M)                      # signed distance to the candidate plane
        srot_all = np.zeros(M)                   # orientation part of its predicted sigma
        n_gate = n_poly = n_dtm = 0

        # ---- building model ------------------------------------------------------------------------------
        if self._has_facades and M:
            fi, _, _ = self.model.closest_facade(Pw, kinds=self._kinds)
            cand = np.flatnonzero(fi >= 0)
            f = np.take(fi, cand)
            n = np.take(self._poly.normals, f, axis=0)
            pw = np.take(Pw, cand, axis=0)
            s = np.einsum("ij,ij->i", pw, n) - np.take(self._poly.d, f)
            sig, srot = _sigma_from_rotated(np.take(Q, cand, axis=0), n, C, E, noise.sigma_ls_model_m)
            gate = np.minimum(cfg.gate_k_sigma * sig + cfg.generalisation_allowance_m, cfg.max_gate_m)
            g = np.flatnonzero(np.abs(s) <= gate)
            cand, f, s, srot, pw = cand[g], f[g], s[g], srot[g], np.take(pw, g, axis=0)
            n_gate = int(cand.size)
            ins = np.flatnonzero(self._poly.inside(pw, f, cfg.polygon_buffer_m))
            cand, f, s, srot = cand[ins], f[ins], s[ins], srot[ins]
            n_poly = int(cand.size)
            label[cand] = f
            s_all[cand] = s
            srot_all[cand] = srot

        # ---- DTM ---------------------------------------------------------------------------------------------
        cells = np.zeros(0, dtype=np.int64)
        cell_n = np.zeros((0, 3))
        cell_d = np.zeros(0)
        if self.dtm is not None:
            rest = np.flatnonzero(label < 0)
            if rest.size:
                cid = np.asarray(self.dtm.cell_id(np.take(Pw[:, :2], rest, axis=0)), dtype=np.int64)
                ok = np.flatnonzero(cid >= 0)
                rest, cid = rest[ok], cid[ok]
            if rest.size:
                cells, rank = np.unique(cid, return_inverse=True)
                rank = rank.reshape(-1)
                cell_n, cell_d = self._cell_planes(cells)
                n = np.take(cell_n, rank, axis=0)
                s = np.einsum("ij,ij->i", np.take(Pw, rest, axis=0), n) - np.take(cell_d, rank)
                # pose part only: dtm_gate_m is the DTM's own tolerance (module docstring, step 3)
                sig, srot = _sigma_from_rotated(np.take(Q, rest, axis=0), n, C, E, 0.0)
                gate = np.minimum(np.maximum(cfg.dtm_gate_m, cfg.gate_k_sigma * sig), cfg.max_gate_m)
                g = np.flatnonzero(np.isfinite(s) & (np.abs(s) <= gate))
                rest, rank, s, srot = rest[g], rank[g], s[g], srot[g]
                n_dtm = int(rest.size)
                label[rest] = F + rank
                s_all[rest] = s
                srot_all[rest] = srot

        # ---- robust test and minimum support per plane --------------------------------------------------------
        # points sorted by plane label (stable: input order within a plane); groups without further sorts
        sel = np.flatnonzero(label >= 0)
        sel = sel[np.argsort(label[sel], kind="stable")]
        n_mad = n_small = 0
        planes = np.zeros(0, dtype=np.int64)
        pidx = np.zeros(0, dtype=np.int64)
        if sel.size:
            lab = label[sel]
            new = np.empty(lab.size, dtype=bool)
            new[0] = True
            np.not_equal(lab[1:], lab[:-1], out=new[1:])
            grp = np.cumsum(new) - 1
            labels = lab[new]
            keep = robust_inliers(s_all[sel], grp, labels.size, cfg.mad_k, sigma_rot_m=srot_all[sel])
            n_mad = int(sel.size - keep.sum())
            sel, grp = sel[keep], grp[keep]
            counts = np.bincount(grp, minlength=labels.size)
            min_pts = np.where(labels < F, cfg.min_points_per_plane, cfg.min_dtm_points_per_cell)
            big = counts >= min_pts
            ok = big[grp]
            n_small = int((~ok).sum())
            sel, grp = sel[ok], grp[ok]
            planes = labels[big]
            pidx = (np.cumsum(big) - 1)[grp]
        if sel.size == 0:
            stats = AssignmentStats(N, n_nonfinite, n_gate, n_poly, n_dtm, n_mad, n_small)
            self.last_stats = stats
            return Assignment(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0),
                              np.zeros(0, dtype=int), (), (), n_rejected=N), stats

        # planes: model facades by index, then DTM cells by id (labels F + rank of the sorted cell ids)
        is_model = planes < F
        fm = planes[is_model]
        cr = planes[~is_model] - F
        pn = np.vstack([self._poly.normals[fm], cell_n[cr]])
        pd = np.concatenate([self._poly.d[fm], cell_d[cr]])
        ids = tuple(self._facade_ids[i] for i in fm) + tuple(f"dtm:{int(c)}" for c in cells[cr])
        kinds = tuple(self._facade_kind[i] for i in fm) + ("dtm",) * int(cr.size)
        sigma_plane = np.where(is_model, noise.sigma_ls_model_m, noise.sigma_ls_dtm_m)
        n_assigned_model = int(is_model[pidx].sum())
        asg = Assignment(points_b=np.take(P, sel, axis=0), normals=np.take(pn, pidx, axis=0),
                         offsets=np.take(pd, pidx), sigma_m=np.take(sigma_plane, pidx),
                         plane_index=pidx.astype(np.int64), plane_ids=ids, plane_kind=kinds,
                         n_rejected=int(N - sel.size))
        stats = AssignmentStats(N, n_nonfinite, n_gate, n_poly, n_dtm, n_mad, n_small,
                                n_assigned_model, int(sel.size) - n_assigned_model,
                                int(is_model.sum()), int((~is_model).sum()))
        self.last_stats = stats
        return asg, stats
