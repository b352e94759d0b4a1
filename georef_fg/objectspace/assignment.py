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
2. **Building model.** The nearest facade of every point (the closest point on the earcut mesh, as open3d's
   RaycastingScene / `BuildingModel.closest_facade` finds it), among walls, plus roofs if `use_roofs`
   (by default decided by `FacadeGrid` without a BVH query wherever the point could be kept, open3d only for
   near-ties; `nearest="open3d"` queries open3d for every point -- same results, slower) (LoD-2 roofs are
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
   (u horizontal along walls, v = n x u), over all (point, edge of its facade) pairs at once; for convex
   facades without holes (most walls) the grid path uses the equivalent test min_k (w_k.p - c_k) >= buffer
   over the facade's inward edge half-planes (`PolygonIndex.inside_fast`).
   **Ambiguity** (`reject_ambiguous`): a point is dropped if a second facade g (any facade listed for its
   `FacadeGrid` cell) passes too: |s_g| <= min(gate_k_sigma * sigma_pose,g + generalisation_allowance_m,
   max_gate_m) with sigma_pose,g the pose part of the predicted sigma along n_g (no sigma_LS: the question is
   whether the *pose* could be so wrong that the point lies on g), and the projection inside g's eroded
   polygon. Example: a transverse wall and a jutty side wall 1.15 m behind it; with the start's 0.5 m sigma
   both pass, and taking the nearer one locks the estimate a wall-distance off along the street with a
   centimetre sigma. Coincident facades (party walls modelled twice: normals within 1 deg, same plane within
   the allowance) give the same observation and do not count.
3. **DTM.** Points not taken by a facade go to their DTM cell (`DTM.cell_id`, a 1 m grid, each cell the
   least-squares plane of its four nodes, `DTM.cell_planes`) if
       |s_i| <= min(max(dtm_gate_m, gate_k_sigma * sigma_pose_i), max_gate_m)
   with sigma_pose_i from step 1 with the cell normal and without sigma_LS: dtm_gate_m (50 cm) is the DTM's
   own tolerance (terrain roughness, interpolation error at kerbs and cambers), k*sigma_pose widens it when
   the pose is uncertain. sigma_LS_DTM is left out on purpose: it is the thesis's weight of the DTM rows
   (30 cm in the canyon), and k*30 cm = 90 cm would let the bodies of parked cars (0.3-1.5 m above the
   ground, often covering whole cells) into the ground planes whatever the pose.
   **Cell-border buffer** (`dtm_cell_buffer_m`, 0 = off): a point whose plan-view distance to the border of its
   cell is below the buffer is not assigned to the DTM (the grid structure of the DTM-assigned points in the
   thesis's Fig. 5.16; near a border the cell's plane and the neighbour's differ most). The distance uses the
   affine world xy -> (col, row) map of the grid (exact for a regular world grid; for a project grid within the
   fit's deviation at the nodes, ~1e-4 cells for a 1 m grid over a few hundred metres).
4. **Robust per-plane test.** Per plane, median m and MAD of the signed distances; reject
   |s_i - m| > mad_k * max(1.4826 MAD, MAD_SCALE_FLOOR_M, sigma_rot_i). The floor (1 cm) stops a
   near-noise-free plane (MAD ~ 0) from rejecting its own points for sub-centimetre differences.
   sigma_rot_i, the orientation part of sigma_i (lever arm x attitude uncertainty, along n), covers the
   spread an attitude error of the prediction puts into one plane's distances: without it, a wall seen at
   5 m and at 30 m would keep only its larger patch (two clusters, small MAD) exactly when the far patch
   carries the attitude information. A translation error shifts a whole plane and needs no allowance. A
   linear trend across a plane (roughly uniform spread) is never cut for mad_k >= 2 (a uniform
   distribution's 1.4826 MAD is 0.74 of its half-width).
5. **Surface test** (model planes; `max_surface_angle_deg`, 90 = off). The points of one plane must lie on
   a surface parallel to it: per plane the signed distances are regressed on the in-plane coordinates along
   the principal axes of the points' spread (axes with sigma_k >= voxel/4); the plane is dropped if along some
   axis both the slope exceeds tan(max_surface_angle_deg) and the trend across the points, |slope| * 2 sqrt(3)
   sigma_k, exceeds 2 * generalisation_allowance_m (a real facade stays within +-allowance of the model),
   each widened by what a rotation of the prediction by gate_k_sigma * sigma_att can cause. A profile across
   a balcony slab, window sill or the ground in front of a transverse wall passes gate (sigma_LS = 20 cm in
   the canyon: 75 cm), polygon and MAD test (a uniform spread), but its distances grow along the profile
   (0 -> 0.7 m at 45 deg): its mean (~0.3 m) is a bias along the wall's normal, and on a transverse wall
   that is along the street, where these few points are nearly all the information. Window-reveal steps
   (15 cm) and tilted walls (small angles) are kept.
6. **Minimum support.** Planes with fewer than min_points_per_plane (model) / min_dtm_points_per_cell (DTM)
   surviving points are dropped: a handful of points cannot tell a plane from clutter and adds little.

7. **Line of sight** (`line_of_sight_test`, on by default; `objectspace/visibility.py`): a point whose ray from
   the scanner meets a model surface (not on the point's own plane) more than `line_of_sight_margin_m` before
   the point is hidden by the model (a room behind a window, a loggia, a passage) and dropped; then the
   minimum support again. Applied to the output of steps 1-6 (either path), one open3d `cast_rays` per call;
   the ray origin is `ray_origin_b` (body frame; the pipeline passes the mean lever arm of the scanners).

**Gate cap from the state's own uncertainty** (`max_state_gate_m`, 1.5 m; 0 = off): max_gate_m caps gates that
the process noise Sigma_ww widens (decision #18: the courtyard's Table 5.2 Sigma_ww puts every gate at the
cap while the real prediction error is ~5 cm). The estimators pass, per epoch, the covariance of the state
*before* the prediction (at the first epoch Sigma_xx,0; after a stretch without planes the grown posterior);
`gate_cap_for_state` turns it into the cap
    cap = min(max_state_gate_m, gate_k_sigma * sigma_state + generalisation_allowance_m),
sigma_state = sqrt(largest eigenvalue of its 3x3 position block), used where it exceeds max_gate_m (rounded
up to 0.1 m). Without it a start 1.2 m off (a 2 sigma draw of Sigma_xx,0 = 0.5 m) finds no wall or ground
inside the 0.5 m courtyard cap, and the IEKF stays a metre off for 15 epochs. A raised cap runs an assigner
built for it (the grid reach depends on the cap; built on first use, kept per cap).

Speed: with numba installed the per-point loops run in `assignment_kernels` (one pass over the points per step
instead of ~250 numpy calls per assign()); the numpy code in this module stays the reference
(`PlaneAssigner(kernels=False)`, module flag USE_KERNELS, environment GEOREF_FG_NO_NUMBA=1). With the facade
grid and all DTM cell planes cached, all of assign() is three kernel calls (`assignment_kernels.FusedAssigner`);
a configuration with a stage the fused kernels do not contain (the opt-in robust gates) takes the stage-wise
path below, so a new stage must be added there or to `FusedAssigner.applies`.

Output (`estimators.base.Assignment`): points grouped by plane (model facades by facade index, then DTM cells
by cell id; within a plane the input order), plane_kind "model" / "dtm" / "constraint" (facade ids listed in
`constraint_facades`: their model plane is used only for this assignment), sigma_m = sigma_LS of the class
(the pose part is the estimator's business), n_rejected = all input points not assigned.
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from georef_fg.config import AssignmentConfig, MeasurementNoise
from georef_fg.conventions import FloatArray, Pose, world_angular_rate_matrix
from georef_fg.errors import ConfigError
from georef_fg.estimators.base import Assignment, assign_with_cap, state_gate_cap  # noqa: F401 (re-exported)
from georef_fg._numba import use_kernels
from georef_fg.objectspace import assignment_kernels as _k

log = logging.getLogger(__name__)

__all__ = ["PlaneAssigner", "AssignmentStats", "state_gate_cap", "assign_with_cap", "pose_normal_jacobian", "predicted_sigma",
           "group_median", "robust_inliers", "PolygonIndex", "FacadeGrid", "MAD_SCALE_FLOOR_M",
           "surface_outliers", "attitude_sigma"]

# facades whose normals are within 1 deg (and offsets within the allowance) count as the same plane
_SAME_PLANE_COS = math.cos(math.radians(1.0))
#: Smallest robust scale (m) of the per-plane MAD test (see module docstring, step 4).
MAD_SCALE_FLOOR_M = 0.01
_MAD_TO_SIGMA = 1.4826
# DTMs up to this many cells get a cell-plane cache (32 bytes per cell: 128 MB at the limit).
_MAX_CACHED_CELLS = 4_000_000
# ... and DTMs up to this many cells get all of them computed in the constructor.
_PREFILL_CELLS = 250_000
#: Default of PlaneAssigner(kernels=None): run the numba kernels (assignment_kernels) when numba is importable;
#: False selects the numpy reference path everywhere.
USE_KERNELS = True
_EYE6 = np.eye(6)
# raised gate caps (max_state_gate_m) are rounded up to this step (m), so only a few assigners are ever built
_STATE_CAP_STEP_M = 0.1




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
                        sigma_ls_m: float, mats: tuple[FloatArray, FloatArray] | None = None
                        ) -> tuple[FloatArray, FloatArray]:
    """(sigma_i (N,) with sigma_LS, sigma_rot_i (N,): the orientation part alone) in metres.

    a_i = [n_i, (q_i x n_i) E] is linear in the outer product n_i q_i^T: with X_i = [n_i, vec(n_i q_i^T)] (12)
    and a fixed (12,6) K(E), a_i = X_i K, so a_i C a_i^T = X_i (K C K^T) X_i^T: two (N,12) products.
    mats: `_sigma_mats(C, E)` if already computed."""
    if C is None:
        return np.full(q.shape[0], float(sigma_ls_m)), np.zeros(q.shape[0])
    A, Ar = mats if mats is not None else _sigma_mats(C, E)
    X = np.empty((q.shape[0], 12))
    X[:, :3] = n
    np.multiply(n[:, :, None], q[:, None, :], out=X[:, 3:].reshape(-1, 3, 3))
    var = np.einsum("ij,ij->i", X @ A, X)
    Xr = X[:, 3:]
    var_rot = np.einsum("ij,ij->i", Xr @ Ar, Xr)
    var += float(sigma_ls_m) ** 2
    return np.sqrt(np.maximum(var, 0.0)), np.sqrt(np.maximum(var_rot, 0.0))


# vec(n q^T) (index 3a + b for n_a q_b) -> q x n
_CROSS_MAP = np.zeros((9, 3))
_CROSS_MAP[7, 0], _CROSS_MAP[5, 0] = 1.0, -1.0     # c0 = n2 q1 - n1 q2
_CROSS_MAP[2, 1], _CROSS_MAP[6, 1] = 1.0, -1.0     # c1 = n0 q2 - n2 q0
_CROSS_MAP[3, 2], _CROSS_MAP[1, 2] = 1.0, -1.0     # c2 = n1 q0 - n0 q1


def _sigma_mats(C: FloatArray, E: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(K C K^T (12,12), Kr C_rot Kr^T (9,9)) for _sigma_from_rotated, K (12,6) with
    [n, vec(n q^T)] K = [n, (q x n) E]."""
    Kr = _CROSS_MAP @ E
    K = np.zeros((12, 6))
    K[0, 0] = K[1, 1] = K[2, 2] = 1.0
    K[3:, 3:] = Kr
    return K @ C @ K.T, Kr @ C[3:, 3:] @ Kr.T


def _rate_matrix(theta: FloatArray) -> FloatArray:
    """conventions.world_angular_rate_matrix with scalar math (columns e_x, e_y, e_z of the Euler axes)."""
    _, p, k = (float(x) for x in theta)
    cp, sp, ck, sk = math.cos(p), math.sin(p), math.cos(k), math.sin(k)
    return np.array([[ck * cp, -sk, 0.0], [sk * cp, ck, 0.0], [-sp, 0.0, 1.0]])


def _rotation(theta: FloatArray) -> FloatArray:
    """conventions.euler_to_matrix for one pose with scalar math (R = Rz(kappa) Ry(phi) Rx(omega))."""
    o, p, k = (float(x) for x in theta)
    co, so, cp, sp, ck, sk = math.cos(o), math.sin(o), math.cos(p), math.sin(p), math.cos(k), math.sin(k)
    return np.array([[ck * cp, ck * sp * so - sk * co, ck * sp * co + sk * so],
                     [sk * cp, sk * sp * so + ck * co, sk * sp * co - ck * so],
                     [-sp, cp * so, cp * co]])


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


def _median_contiguous(x: FloatArray, grp: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> FloatArray:
    """group_median for non-empty groups in sorted order (grp non-decreasing); lo/hi: the median positions
    starts + (counts - 1) // 2 and starts + counts // 2. Same sort key, same values as group_median."""
    lo_x, hi_x = float(x.min()), float(x.max())
    if np.isfinite(lo_x) and np.isfinite(hi_x) and lo.size * (hi_x - lo_x + 1.0) < 1e6:
        w = (hi_x - lo_x) + 1.0
        xs = x[np.argsort(grp * w + (x - lo_x))]
    else:
        xs = x[np.lexsort((x, grp))]
    return 0.5 * (xs[lo] + xs[hi])


def _robust_contiguous(s: FloatArray, grp: np.ndarray, counts: np.ndarray, k: float, sigma_rot_m: FloatArray
                       ) -> np.ndarray:
    """robust_inliers for sorted groups (grp non-decreasing, counts (G,) > 0), floor MAD_SCALE_FLOOR_M."""
    starts = np.cumsum(counts) - counts
    lo = starts + (counts - 1) // 2
    hi = starts + counts // 2
    med = _median_contiguous(s, grp, lo, hi)
    dev = np.abs(s - med[grp])
    mad = _median_contiguous(dev, grp, lo, hi)
    scale = np.maximum(_MAD_TO_SIGMA * mad, MAD_SCALE_FLOOR_M)[grp]
    np.maximum(scale, sigma_rot_m, out=scale)
    return dev <= k * scale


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
# surface test per plane
# --------------------------------------------------------------------------------------------------------------
def attitude_sigma(C: FloatArray | None, E: FloatArray) -> float:
    """Largest standard deviation (rad) of the predicted attitude as a rotation vector: sqrt of the largest
    eigenvalue of E Sigma_theta E^T (E = world_angular_rate_matrix); 0 without a covariance."""
    if C is None:
        return 0.0
    return float(np.sqrt(max(np.linalg.eigvalsh(E @ C[3:, 3:] @ E.T)[-1], 0.0)))


def surface_outliers(pw: FloatArray, s: FloatArray, grp: np.ndarray, labels: np.ndarray, n_facades: int,
                     u: FloatArray, v: FloatArray, max_angle_deg: float, trend_max_m: float,
                     att_sigma_rad: float = 0.0, k: float = 3.0, min_std_m: float = 0.0625) -> np.ndarray:
    """(G,) bool: groups (planes) whose points trend away from their plane (module docstring, step 5).

    pw (M,3) world points (m), s (M,) their signed distances to the plane of their group, grp (M,) group index
    in [0, G), labels (G,) plane labels (facade index < n_facades; others, the DTM cells, are never flagged),
    u, v (n_facades,3) in-plane unit vectors of the facades. Per group the residuals are regressed on the
    in-plane coordinates along the principal axes of the points' in-plane spread (closed-form 2x2 eigen
    decomposition); along every axis with standard deviation sigma_k >= min_std_m the fitted slope g_k and
    the trend across the points, |g_k| * 2 sqrt(3) sigma_k (the full width of a uniform spread), are compared
    with tan(max_angle_deg) and trend_max_m. A group is flagged if on some axis both are exceeded, each
    widened by what a rotation of the predicted pose by k * att_sigma_rad can do (slope k*att, trend
    k*att*width). Groups with fewer than 3 points are not flagged."""
    G = labels.size
    grp = np.asarray(grp, dtype=np.int64)
    n = np.bincount(grp, minlength=G).astype(float)
    fidx = np.minimum(labels, n_facades - 1)[grp] if n_facades else np.zeros(grp.size, dtype=np.int64)
    if n_facades == 0:
        return np.zeros(G, dtype=bool)
    cu = np.einsum("ij,ij->i", pw, u[fidx])
    cv = np.einsum("ij,ij->i", pw, v[fidx])
    nn = np.maximum(n, 1.0)

    def centred(x: FloatArray) -> FloatArray:
        return x - (np.bincount(grp, x, minlength=G) / nn)[grp]

    du, dv, ds = centred(cu), centred(cv), centred(np.asarray(s, dtype=float))

    def mom(x: FloatArray, y: FloatArray) -> FloatArray:
        return np.bincount(grp, x * y, minlength=G) / nn

    a, b, c = mom(du, du), mom(du, dv), mom(dv, dv)
    su, sv = mom(du, ds), mom(dv, ds)
    phi = 0.5 * np.arctan2(2.0 * b, a - c)
    cp, sp = np.cos(phi), np.sin(phi)
    lam = (a * cp * cp + 2.0 * b * cp * sp + c * sp * sp, a * sp * sp - 2.0 * b * cp * sp + c * cp * cp)
    cov = (cp * su + sp * sv, -sp * su + cp * sv)
    tan_max = math.tan(math.radians(min(max_angle_deg, 89.9))) + k * att_sigma_rad
    bad = np.zeros(G, dtype=bool)
    for lk, ck in zip(lam, cov):
        sd = np.sqrt(np.maximum(lk, 0.0))
        use = sd >= max(min_std_m, 1e-6)
        slope = np.where(use, np.abs(ck) / np.where(use, lk, 1.0), 0.0)
        width = 2.0 * math.sqrt(3.0) * sd
        bad |= use & (slope > tan_max) & (slope * width > trend_max_m + k * att_sigma_rad * width)
    return bad & (n >= 3) & (labels < n_facades)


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
        self.edge_start64 = np.ascontiguousarray(self.edge_start, dtype=np.int64)   # the kernels' argument type
        self._build_convex(facades)

    def _build_convex(self, facades: list[Any]) -> None:
        """Half-planes of the convex facades without holes: `half_w` (F,K,3), `half_c` (F,K) with the signed
        in-plane distance of the projection of p to edge k, inward positive, = half_w[f,k].p - half_c[f,k]
        (world frame; padding rows: 0, -1e300); `convex` (F,) bool. For those facades the projection lies in
        the polygon eroded by b exactly when min_k of these distances >= b (erosion of a convex polygon is
        the intersection of its inward-shifted edge half-planes)."""
        F = len(facades)
        convex = np.zeros(F, dtype=bool)
        rows: list[tuple[np.ndarray, np.ndarray]] = []
        for i, f in enumerate(facades):
            e0, e1 = self.edge_start[i], self.edge_start[i + 1]
            if f.holes or e1 - e0 < 3:
                continue
            a, b = self.a[e0:e1], self.b[e0:e1]
            e = b - a
            ln = np.hypot(e[:, 0], e[:, 1])
            if np.any(ln <= 1e-9):
                continue
            area2 = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
            turn = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)   # edge k x edge k+1
            sgn = 1.0 if area2 > 0 else -1.0
            ang = np.arctan2(turn, e[:, 0] * np.roll(e[:, 0], -1) + e[:, 1] * np.roll(e[:, 1], -1))
            if area2 == 0 or np.any(turn * sgn < -1e-12 * ln * np.roll(ln, -1)) or \
                    abs(abs(ang.sum()) - 2 * np.pi) > 1e-6:
                continue
            w2 = sgn * np.column_stack([-e[:, 1], e[:, 0]]) / ln[:, None]        # inward unit normals (u, v)
            c2 = np.einsum("ij,ij->i", w2, a)
            w3 = w2[:, :1] * self.u[i] + w2[:, 1:] * self.v[i]
            rows.append((np.full(1, i), np.column_stack([w3, c2 + w3 @ self.origin[i]])))
            convex[i] = True
        K = max((r[1].shape[0] for r in rows), default=1)
        self.half_w = np.zeros((F, K, 3))
        self.half_c = np.full((F, K), -1e300)
        for (i,), wc in rows:
            self.half_w[i, :len(wc)] = wc[:, :3]
            self.half_c[i, :len(wc)] = wc[:, 3]
        self.convex = convex
        self.all_convex = bool(convex.all())

    def min_edge_distance(self, points_w: FloatArray, facade_idx: np.ndarray) -> FloatArray:
        """(N,) min over the edges of the signed in-plane distance (m, inward positive) of the projection of
        points_w (N,3) for convex facades facade_idx (N,) (see _build_convex); >= 0 inside the polygon,
        <= 0 outside, where its negative is a lower bound of the distance to the polygon."""
        sd = np.einsum("ij,ikj->ik", points_w, np.take(self.half_w, facade_idx, axis=0))
        sd -= np.take(self.half_c, facade_idx, axis=0)
        return sd.min(axis=1)

    def inside_fast(self, points_w: FloatArray, facade_idx: np.ndarray, buffer_m: float) -> np.ndarray:
        """`inside` by the half-planes for convex facades (the general test for the others)."""
        fi = np.asarray(facade_idx, dtype=np.int64)
        if fi.size == 0:
            return np.zeros(0, dtype=bool)
        if self.all_convex:
            return self.min_edge_distance(points_w, fi) >= buffer_m
        cv = self.convex[fi]
        out = np.zeros(fi.size, dtype=bool)
        k = np.flatnonzero(cv)
        out[k] = self.min_edge_distance(np.take(points_w, k, axis=0), fi[k]) >= buffer_m
        k = np.flatnonzero(~cv)
        if k.size:
            out[k] = self.inside(np.take(points_w, k, axis=0), fi[k], buffer_m)
        return out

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
        odd, d2min = self.edge_stats(pu, pv, fi, need_distance=buffer_m > 0)
        if buffer_m <= 0:
            return odd
        return odd & (d2min >= buffer_m * buffer_m)

    def plane_coordinates(self, points_w: FloatArray, facade_idx: np.ndarray) -> tuple[FloatArray, FloatArray]:
        """(u, v) (N,) coordinates of points_w (N,3) projected onto the planes of facade_idx (N,), metres."""
        rel = points_w - np.take(self.origin, facade_idx, axis=0)
        return (np.einsum("ij,ij->i", rel, np.take(self.u, facade_idx, axis=0)),
                np.einsum("ij,ij->i", rel, np.take(self.v, facade_idx, axis=0)))

    def edge_stats(self, pu: FloatArray, pv: FloatArray, facade_idx: np.ndarray, need_distance: bool = True
                   ) -> tuple[np.ndarray, FloatArray | None]:
        """(inside (N,) bool by the even-odd rule, squared distance (N,) m^2 to the nearest edge of the facade's
        rings, or None without need_distance) for plane coordinates pu, pv (N,) of facade_idx (N,); every
        facade must have edges."""
        fi = facade_idx
        ne = self.edge_count[fi]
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
        if not need_distance:
            return odd, None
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
        return odd, np.minimum.reduceat(dx, pair_start)


# --------------------------------------------------------------------------------------------------------------
# nearest facade without a BVH query
# --------------------------------------------------------------------------------------------------------------
#: Cell size (m) of the FacadeGrid (enlarged so that the grid has at most _MAX_GRID_CELLS cells).
GRID_CELL_M = 0.5
_MAX_GRID_CELLS = 4_000_000


class FacadeGrid:
    """The nearest-facade decision of `BuildingModel.closest_facade` where it can matter, from a 2-D grid.

    The assigner only keeps a point if the facade nearest to it (distance to the facade's mesh, open3d) passes
    the gate, |s| <= max_gate_m, and contains the point's projection (eroded polygon). Then the point is at most
    max_gate_m + r_f from that facade's mesh (r_f: largest distance of the facade's vertices from its plane),
    so only facades within the reach R = max_gate_m + 2 r_max + 2 tol of a point can be its kept nearest
    facade (tol bounds open3d's float32 error). Every cell of an (x, y) grid lists the facades that come
    within R (+ half the cell diagonal) of it:
      * none: the point can keep no facade (facade_idx -1);
      * one: it is the nearest facade whenever the point can keep it (facade_idx = that one);
      * several: per (point, candidate) pair the signed plane distance s and m = min_k (w_k.p - c_k) over the
        convex polygon's inward edge half-planes. A pair is keepable if |s| <= max_gate_m and m >= buffer;
        its distance is then |s| exactly, and sqrt(s^2 + max(0, -m)^2) is a lower bound for any pair (the
        planar distance is within r_f of the mesh distance). The point gets its best keepable facade if no
        other candidate's lower bound is within the ambiguity margin 2 r_max + 2 tol; it is rejected (-1) if it
        has no keepable candidate or a non-keepable one with its projection inside (distance |s|) that is
        certainly nearer; otherwise (near-ties: T-junctions, coincident party walls) open3d decides.
    Non-convex facades, facades with holes and those whose triangulation does not cover their polygon (earcut
    fell back to a fan) mark their cells "several" and send the points near them to open3d.
    Results are those of the open3d query for every point the assigner can keep (tests compare both paths).
    """

    def __init__(self, model: Any, poly: PolygonIndex, kinds: tuple[str, ...], max_gate_m: float,
                 buffer_m: float, cell_m: float = GRID_CELL_M) -> None:
        self.model = model
        self.buffer_m = float(buffer_m)
        self.max_gate_m = float(max_gate_m)
        self.kinds = kinds
        self.poly = poly
        facades = list(model.facades)
        F = len(facades)
        V, T, TF = model.mesh()
        kind_ok = np.array([f.kind in kinds for f in facades], dtype=bool)
        tri_ok = kind_ok[TF] if len(TF) else np.zeros(0, dtype=bool)
        T, TF = T[tri_ok], TF[tri_ok]
        has_tri = np.zeros(F, dtype=bool)
        has_tri[TF] = True
        use = np.flatnonzero(has_tri & (poly.edge_count > 0))
        n, d = poly.normals, poly.d
        # r_f from the mesh vertices; coverage: triangle areas projected on the plane vs the polygon area
        r = np.zeros(F)
        area_t = np.zeros(F)
        if len(T):
            for k in range(3):
                np.maximum.at(r, TF, np.abs(np.einsum("ij,ij->i", V[T[:, k]], n[TF]) - d[TF]))
            a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
            cr = np.cross(b - a, c - a)
            np.add.at(area_t, TF, 0.5 * np.abs(np.einsum("ij,ij->i", cr, n[TF])))
        area_f = np.array([f.area_m2 for f in facades]) if F else np.zeros(0)
        self.irregular = np.zeros(F, dtype=bool)
        self.irregular[use] = np.abs(area_t[use] - area_f[use]) > 1e-6 * np.maximum(area_f[use], 1.0)
        r_max = float(r[use].max()) if use.size else 0.0
        if use.size:
            off = np.round(0.5 * (V.min(axis=0) + V.max(axis=0)))
            ext = float(np.abs(V - off).max()) + max_gate_m
        else:
            ext = 0.0
        self.tol_m = 1e-4 + 1e-5 * ext                   # >> open3d's float32 error at |x| <= ext
        self.ambiguity_m = 2.0 * r_max + 2.0 * self.tol_m
        self.reach_m = float(max_gate_m) + self.ambiguity_m + 1e-6
        self.n_facades = F
        self.n_used = int(use.size)
        if not use.size:
            self.nx = self.ny = 1
            self.x0 = self.y0 = 0.0
            self.cell_m = float(cell_m)
            self.single = np.full(1, -1, dtype=np.int64)
            self.special = np.zeros(F, dtype=bool)
            self.start = np.zeros(2, dtype=np.int64)
            self.cell_facades = np.zeros(0, dtype=np.int64)
            self._finish()
            return
        rings = [np.asarray(facades[i].polygon, dtype=float)[:, :2] for i in use]
        allxy = np.vstack(rings)
        lo, hi = allxy.min(axis=0), allxy.max(axis=0)
        # reach of a cell centre: R + half a diagonal + the xy offset of the plane's polygon from the vertices
        margin = self.reach_m + 2.0 * r_max + 1e-6
        span = hi - lo + 2.0 * margin
        cell = max(float(cell_m), float(np.sqrt(span[0] * span[1] / _MAX_GRID_CELLS)))
        pad = margin + 2.0 * cell + cell          # an empty ring of cells: clipped far points find nothing
        self.x0, self.y0 = float(lo[0] - pad), float(lo[1] - pad)
        self.nx = int(np.ceil((hi[0] - lo[0] + 2 * pad) / cell)) + 1
        self.ny = int(np.ceil((hi[1] - lo[1] + 2 * pad) / cell)) + 1
        self.cell_m = cell
        thr = margin + cell * np.sqrt(0.5)
        cells_l, fac_l = [], []
        for i, ring in zip(use, rings):
            ix0, iy0 = np.floor((ring.min(axis=0) - thr - [self.x0, self.y0]) / cell).astype(int)
            ix1, iy1 = np.floor((ring.max(axis=0) + thr - [self.x0, self.y0]) / cell).astype(int)
            IX, IY = np.meshgrid(np.arange(ix0, ix1 + 1), np.arange(iy0, iy1 + 1))
            IX, IY = IX.ravel(), IY.ravel()
            if not self.irregular[i]:
                cx = self.x0 + (IX + 0.5) * cell
                cy = self.y0 + (IY + 0.5) * cell
                A, B = ring, np.roll(ring, -1, axis=0)
                ex, ey = (B - A)[:, 0], (B - A)[:, 1]
                l2 = ex * ex + ey * ey
                l2[l2 <= 0] = 1.0
                dx, dy = cx[:, None] - A[:, 0], cy[:, None] - A[:, 1]
                t = np.clip((dx * ex + dy * ey) / l2, 0.0, 1.0)
                dmin = np.sqrt(((dx - t * ex) ** 2 + (dy - t * ey) ** 2).min(axis=1))
                strad = (A[:, 1] > cy[:, None]) != (B[:, 1] > cy[:, None])
                xc = A[:, 0] + (cy[:, None] - A[:, 1]) * ex / np.where(strad, ey, 1.0)
                inside = ((strad & (cx[:, None] < xc)).sum(axis=1) % 2) == 1
                keep = inside | (dmin <= thr)
                IX, IY = IX[keep], IY[keep]
            cells_l.append(IY * self.nx + IX)
            fac_l.append(np.full(IX.size, i, dtype=np.int64))
        cells = np.concatenate(cells_l)
        fac = np.concatenate(fac_l)
        o = np.argsort(cells, kind="stable")
        cells, fac = cells[o], fac[o]
        n_cells = self.nx * self.ny
        cnt = np.bincount(cells, minlength=n_cells)
        self.start = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int32)   # int32: 4 bytes per cell
        self.cell_facades = fac
        single = np.full(n_cells, -1, dtype=np.int32)
        one = cnt == 1
        single[one] = fac[self.start[:-1][one]]
        single[cnt > 1] = -2
        irr_cells = np.unique(cells[self.irregular[fac]])
        single[irr_cells] = -2                     # irregular facades: always through the pair test + open3d
        self.special = self.irregular | ~poly.convex
        single[np.unique(cells[self.special[fac]])] = -2      # ... and so are non-convex ones
        self.single = single
        self._finish()
        if self.irregular.any():
            log.debug("%d facades with a triangulation that does not cover the polygon: open3d decides near them",
                      int(self.irregular.sum()))

    def _open3d_nearest(self, points_w: FloatArray) -> np.ndarray:
        """facade_idx (N,) of `BuildingModel.closest_facade` (same scene and query, without its bookkeeping)
        for finite world points (N,3)."""
        scene, _, TF, off = self.model._scene(self.kinds)
        from georef_fg._o3d import o3d

        ans = scene.compute_closest_points(o3d.core.Tensor((points_w - off).astype(np.float32)))
        return TF[ans["primitive_ids"].numpy().astype(np.int64)]

    def _finish(self) -> None:
        """Constants of `cells`."""
        self._g0 = np.array([self.x0, self.y0])
        self._inv_cell = 1.0 / self.cell_m
        self._gmax = np.array([self.nx - 1.0, self.ny - 1.0])
        self._gstride = np.array([1.0, float(self.nx)])

    def cells(self, points_w: FloatArray) -> np.ndarray:
        """(N,) grid cell of world points (N,3); far points get an (empty) border cell."""
        ij = points_w[:, :2] - self._g0
        ij *= self._inv_cell
        np.floor(ij, out=ij)
        np.maximum(ij, 0.0, out=ij)
        np.minimum(ij, self._gmax, out=ij)
        return (ij @ self._gstride).astype(np.int64)

    def candidate_pairs(self, points_w: FloatArray) -> tuple[np.ndarray, np.ndarray]:
        """(point (P,), facade (P,)): every facade listed for the cell of each point (N,3), for points in
        cells listing two or more (a facade a point could keep is always listed for its cell)."""
        c = self.cells(points_w)
        cnt = (self.start[c + 1] - self.start[c]).astype(np.int64)
        cnt[cnt < 2] = 0
        total = int(cnt.sum())
        first = np.cumsum(cnt) - cnt
        pt = np.repeat(np.arange(c.size), cnt)
        fac = self.cell_facades[np.arange(total) + np.repeat(self.start[c].astype(np.int64) - first, cnt)]
        return pt, fac.astype(np.int64)

    def nearest(self, points_w: FloatArray) -> tuple[np.ndarray, int, int]:
        """(facade_idx (N,) -- the open3d nearest facade wherever the assigner could keep the point, -1 where it
        cannot --, points through the pair test, points sent to open3d) for finite world points (N,3)."""
        cell = self.cells(points_w)
        fi = self.single[cell]
        multi = np.flatnonzero(fi == -2)
        if not multi.size:
            return fi, 0, 0
        fi[multi] = -1
        c = cell[multi]
        cnt = self.start[c + 1] - self.start[c]
        total = int(cnt.sum())
        first = np.cumsum(cnt) - cnt
        pt = np.repeat(np.arange(multi.size), cnt)
        fac = self.cell_facades[np.arange(total) + np.repeat(self.start[c] - first, cnt)]
        pp = np.take(points_w, np.take(multi, pt), axis=0)
        poly = self.poly
        s = np.einsum("ij,ij->i", pp, np.take(poly.normals, fac, axis=0)) - np.take(poly.d, fac)
        a = np.abs(s)
        k = np.flatnonzero(a <= self.reach_m)
        if not k.size:
            return fi, int(multi.size), 0
        pt, fac, pp, a = pt[k], fac[k], np.take(pp, k, axis=0), a[k]
        special = self.special[fac]
        mn = poly.min_edge_distance(pp, fac)
        # a pair the assigner could keep: projection in the eroded polygon and |s| <= max_gate_m; its distance
        # is then |s| exactly; for the others sqrt(s^2 + max(0, -mn)^2) is a lower bound of the distance
        keep = (mn >= self.buffer_m) & (a <= self.max_gate_m) & ~special
        e = np.maximum(-mn, 0.0)
        lb = np.sqrt(a * a + e * e)
        # per point (pairs are grouped by point): the best keepable pair (smallest |s|), the pairs that may be
        # as near (lower bound within the ambiguity margin), and a pair the point cannot keep but that is
        # certainly nearer (projection inside: distance |s|) -- then its nearest facade is not keepable
        n_p = pt.size
        new = np.empty(n_p, dtype=bool)
        new[0] = True
        np.not_equal(pt[1:], pt[:-1], out=new[1:])
        g0 = np.flatnonzero(new)
        gid = np.cumsum(new) - 1
        ka = np.where(keep, a, np.inf)
        best = np.minimum.reduceat(ka, g0)
        bp = best[gid]
        rivals = np.add.reduceat(lb <= bp + self.ambiguity_m, g0, dtype=np.int64)
        closer = np.minimum.reduceat(np.where(keep | (mn < 0.0), np.inf, a), g0)
        has = np.isfinite(best) & ~(closer + self.ambiguity_m < best)
        amb = (has & (rivals > 1)) | np.logical_or.reduceat(special, g0)
        bidx = np.minimum.reduceat(np.where(ka == bp, np.arange(n_p), n_p), g0)
        ok = np.flatnonzero(has & ~amb)
        gp = pt[g0]
        fi[multi[gp[ok]]] = fac[bidx[ok]]
        q = multi[gp[amb]]
        n_o3d = int(q.size)
        if n_o3d:
            fi[q] = self._open3d_nearest(np.take(points_w, q, axis=0))
        return fi, int(multi.size), n_o3d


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
    n_surface_rejected: int = 0  # points of model planes dropped by the surface test (step 5)
    n_ambiguous: int = 0         # points that passed gate and polygon of a second facade too (step 2)
    n_occluded: int = 0          # points in front of their facade's wall (robust_gates.occluder_mask, opt-in)
    n_hidden: int = 0            # points behind a model surface along their ray (step 7, visibility.py)


class PlaneAssigner:
    """Assigns body-frame points to building-model facades and DTM cells (see module docstring).

    model: BuildingModel (world frame); dtm: DTM or None; cfg: thresholds; noise: sigma_LS per class;
    constraint_facades: facade ids whose plane_kind is "constraint". Implements `estimators.base.Assigner`.
    `last_stats` holds the AssignmentStats of the most recent call.
    nearest: "grid" (default, `FacadeGrid`) or "open3d" (the open3d query for every point, the reference the
    tests compare with); both give the same assignment. The constructor does the heavy one-off work (open3d
    import, the BVH scene, the grid, the DTM look-up) so that timed assign() calls do not pay for it. With the
    grid, `last_stats.n_model_gate` counts only points within reach (max_gate_m) of a facade; the reference
    also counts points far beyond a facade's edge that lie near its plane (they fail the polygon test either
    way, so n_model_polygon and everything after it agree).
    kernels: run the per-point hot paths (nearest facade from the grid, gate + polygon test, ambiguity test,
    DTM step, grouping + robust test, surface test) in the numba kernels of `assignment_kernels` (None: the
    module default USE_KERNELS, if numba is importable; False: the numpy code here, the reference). Both give
    the same assignment (tests/test_assignment_kernels.py); the kernels are compiled / loaded from the cache in
    the constructor.
    """

    def __init__(self, model: Any, dtm: Any | None, cfg: AssignmentConfig, noise: MeasurementNoise,
                 constraint_facades: tuple[str, ...] = (), *, nearest: str = "grid",
                 kernels: bool | None = None, ray_origin_b: FloatArray | None = None) -> None:
        if nearest not in ("grid", "open3d"):
            raise ValueError(f"nearest must be 'grid' or 'open3d', got {nearest!r}")
        self.model = model
        # origin of the laser rays in the body frame (m): the line-of-sight test's ray start (visibility.py)
        self.ray_origin_b = np.zeros(3) if ray_origin_b is None else np.asarray(ray_origin_b, float).reshape(3)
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
        self._constraint_facades = tuple(constraint_facades)
        self._raised: dict[float, "PlaneAssigner"] = {}   # assigners for raised gate caps (max_state_gate_m)
        self._los: Any = None        # visibility.LineOfSight (built below when line_of_sight_test is on)
        self._facade_ids = tuple(ids)
        self._facade_kind = tuple("constraint" if i in cset else "model" for i in ids)
        self._has_facades = any(f.kind in self._kinds for f in facades)
        self._poly = PolygonIndex(facades)
        self.last_stats = AssignmentStats()
        self._cell_cache: tuple[np.ndarray, FloatArray, FloatArray] | None = None
        self.nearest = nearest
        self._grid: FacadeGrid | None = None
        self._cand_grid: FacadeGrid | None = None     # candidate facades per cell, for the ambiguity test
        if self._has_facades:
            # warm-up: open3d import and BVH now, not inside the first (timed) assign() call
            model.prepare_closest(self._kinds)
            if nearest == "grid" or cfg.reject_ambiguous:
                self._cand_grid = FacadeGrid(model, self._poly, self._kinds, cfg.max_gate_m,
                                             cfg.polygon_buffer_m)
            if nearest == "grid":
                self._grid = self._cand_grid
        self._kernels = use_kernels(USE_KERNELS if kernels is None else kernels)
        if self._kernels:                        # warm-up: JIT compile / cache load now, not in assign()
            _k.warm_up()
            if cfg.line_of_sight_test:
                from georef_fg.objectspace import visibility

                visibility.warm_up()
            pl = self._poly
            self._conv_u8 = np.ascontiguousarray(pl.convex, dtype=np.bool_)
            self._poly_args = (pl.origin, pl.u, pl.v, np.ascontiguousarray(pl.edge_start, dtype=np.int64),
                               pl._ax, pl._ay, pl._bx, pl._by)
            cg = self._cand_grid
            if cg is not None:                   # the dtypes warm_up compiled for
                self._special_b = np.ascontiguousarray(cg.special, dtype=np.bool_)
                self._gsingle = np.ascontiguousarray(cg.single, dtype=np.int32)
                self._gstart = np.ascontiguousarray(cg.start, dtype=np.int32)
                self._gfac = np.ascontiguousarray(cg.cell_facades, dtype=np.int64)
        self._dtm_quads = self._dtm_index() if self.dtm is not None else None
        self._dtm_border = self._dtm_border_map() if self.dtm is not None and cfg.dtm_cell_buffer_m > 0 else None
        n_cells = int(getattr(self.dtm, "n_cells", 0)) if self.dtm is not None else 0
        if 0 < n_cells <= _PREFILL_CELLS:        # warm-up: all cell planes now (~0.1 s), not in the first epochs
            self._cell_planes(np.arange(n_cells))
        if cfg.line_of_sight_test and model is not None and len(model):
            # warm-up: the line-of-sight test and its all-surface BVH now, not inside the first (timed) epoch
            from georef_fg.objectspace.visibility import LineOfSight

            self._los = LineOfSight(model, self.ray_origin_b, cfg.line_of_sight_margin_m, cfg.line_of_sight_buffer_m,
                                    cfg.min_points_per_plane, cfg.min_dtm_points_per_cell, kernels=self._kernels,
                                    poly=self._poly)
            self._los._parts()
        # kernels: the whole assign() in three kernel calls where the configuration allows (FusedAssigner)
        self._fused = _k.FusedAssigner(self) if _k.FusedAssigner.applies(self) else None
        # warm-up: the assigners of every raised cap gate_cap_for_state can return (~0.03-0.05 s each), now
        # and not inside the first (timed) epochs
        for cap in self._raised_caps():
            self._raised_assigner(cap)

    @classmethod
    def from_config(cls, model: Any, dtm: Any | None, config: Any) -> "PlaneAssigner":
        """From an EstimationConfig: its assignment thresholds, measurement noise and constraint facades."""
        return cls(model, dtm, config.assignment, config.measurement, tuple(config.constraints.facades))

    def _model_stage_kernel(self, Pw: FloatArray, Q: FloatArray, fi: np.ndarray, C: FloatArray | None,
                            E: FloatArray) -> tuple[np.ndarray, np.ndarray, FloatArray, FloatArray, int]:
        """Gate + polygon test of the model stage by `assignment_kernels.model_stage` (same decisions as the
        numpy path): (cand (C,) point indices, their facades f, signed distances s m, sigma_rot m, n_gate)."""
        cfg, poly = self.cfg, self._poly
        cand, s, srot, n_gate = _k.model_stage(
            Pw, Q, np.ascontiguousarray(fi, dtype=np.int64), poly.normals, poly.d,
            _EYE6 if C is None else C, E, C is not None,
            float(self.noise.sigma_ls_model_m), float(cfg.gate_k_sigma), float(cfg.generalisation_allowance_m),
            float(cfg.max_gate_m), poly.half_w, poly.half_c, self._conv_u8, float(cfg.polygon_buffer_m),
            *self._poly_args)
        return cand, fi[cand].astype(np.int64, copy=False), s, srot, int(n_gate)

    def _dtm_stage_kernel(self, Pw: FloatArray, Q: FloatArray, label: np.ndarray, s_all: FloatArray,
                          srot_all: FloatArray, C: FloatArray | None, E: FloatArray, F: int) -> int:
        """The DTM step (module docstring, step 3) by `assignment_kernels.dtm_locate` / `dtm_gate` (all cell
        planes cached): fills label, s_all, srot_all in place; returns the number of points taken."""
        cfg = self.cfg
        q = self._dtm_quads
        if q is not None:
            Mq, m0, dev, nx, ny, valid, _ = q
            rest, cid, uns = _k.dtm_locate(Pw, label, Mq, m0, float(dev), int(nx), int(ny), valid)
            if uns.size:
                cid[uns] = np.asarray(self.dtm.cell_id(np.take(Pw[:, :2], rest[uns], axis=0)), dtype=np.int64)
        else:
            rest = np.flatnonzero(label < 0)
            cid = np.asarray(self.dtm.cell_id(np.take(Pw[:, :2], rest, axis=0)), dtype=np.int64)
        self._dtm_border_drop(np.take(Pw[:, :2], rest, axis=0), cid)
        _, cn, cd = self._cell_cache
        return int(_k.dtm_gate(Pw, Q, rest, cid, cn, cd, _EYE6 if C is None else C, E, C is not None,
                               float(cfg.dtm_gate_m), float(cfg.gate_k_sigma), float(cfg.max_gate_m), F, label,
                               s_all, srot_all))

    def _grid_args(self, grid: "FacadeGrid") -> tuple:
        """FacadeGrid.cells constants for the kernels: x0, y0, 1/cell, max col, max row, ncols (floats)."""
        return (float(grid.x0), float(grid.y0), float(grid._inv_cell), float(grid._gmax[0]),
                float(grid._gmax[1]), float(grid._gstride[1]))

    def _nearest_kernel(self, Pw: FloatArray) -> np.ndarray:
        """FacadeGrid.nearest(Pw)[0] by `assignment_kernels.grid_nearest` (+ open3d for the near-ties)."""
        g, poly = self._grid, self._poly
        fi, q, _ = _k.grid_nearest(Pw, *self._grid_args(g), self._gsingle, self._gstart, self._gfac, poly.normals,
                                   poly.d, poly.half_w, poly.half_c, self._special_b, g.reach_m, g.buffer_m,
                                   g.max_gate_m, g.ambiguity_m)
        if q.size:
            fi[q] = g._open3d_nearest(np.take(Pw, q, axis=0))
        return fi

    def _ambiguous_kernel(self, pw: FloatArray, q: FloatArray, f: np.ndarray, C: FloatArray | None,
                          E: FloatArray) -> np.ndarray:
        """_ambiguous by `assignment_kernels.ambiguous` (same decisions)."""
        cfg, g, poly = self.cfg, self._cand_grid, self._poly
        A, Ar = (_EYE6, E) if C is None else (C, E)
        return _k.ambiguous(pw, q, np.ascontiguousarray(f, dtype=np.int64), *self._grid_args(g), self._gstart,
                            self._gfac, poly.normals, poly.d, A, Ar, C is not None, float(cfg.gate_k_sigma),
                            float(cfg.generalisation_allowance_m), float(cfg.max_gate_m), _SAME_PLANE_COS,
                            poly.half_w, poly.half_c, self._conv_u8, *self._poly_args,
                            float(cfg.polygon_buffer_m))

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

    # ---- DTM cells ---------------------------------------------------------------------------------------------
    def _dtm_index(self) -> tuple | None:
        """For a DTM on a project grid (nodes not the regular world grid): an affine world xy -> (col, row)
        map, its largest deviation at the nodes (cells) and the cell validity, for `_dtm_cell_id`; None for a
        regular world grid (DTM.cell_id is cheap there)."""
        nodes = getattr(self.dtm, "nodes", None)
        if nodes is None:
            return None
        ny, nx = self.dtm.shape
        XY = np.asarray(nodes, dtype=float)[..., :2].reshape(-1, 2)
        rr, cc = np.divmod(np.arange(ny * nx), nx)
        ctr = XY.mean(axis=0)
        A = np.column_stack([XY - ctr, np.ones(len(XY))])
        M, *_ = np.linalg.lstsq(A, np.column_stack([cc, rr]).astype(float), rcond=None)
        m0 = M[2] - ctr @ M[:2]
        dev = float(np.abs(XY @ M[:2] + m0 - np.column_stack([cc, rr])).max())
        ok = np.isfinite(np.asarray(self.dtm.heights, dtype=float))
        valid = (ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:]).ravel()
        return M[:2].copy(), m0, 2.0 * dev + 1e-9, nx, ny, valid, np.array([1, nx - 1], dtype=np.int64)

    def _dtm_cell_id(self, xy: FloatArray) -> np.ndarray:
        """DTM.cell_id (N,2) -> (N,) int64. On a project grid the cell edges are straight and, mapped by the
        affine fit, within `dev` (cells) of the integer lines: a point whose affine (col, row) is at least
        dev from them lies in that cell (DTM.cell_id finds the same); the others ask the DTM."""
        q = self._dtm_quads
        if q is None:
            return np.asarray(self.dtm.cell_id(xy), dtype=np.int64)
        M, m0, dev, nx, ny, valid, stride = q
        f = xy @ M
        f += m0
        fl = np.floor(f)
        f -= fl
        sure = ((f >= dev) & (f <= 1.0 - dev)).all(axis=1)
        ci = fl.astype(np.int64)
        sure &= (ci[:, 0] >= 0) & (ci[:, 0] <= nx - 2) & (ci[:, 1] >= 0) & (ci[:, 1] <= ny - 2)
        cid = np.where(sure, ci @ stride, 0)
        out = np.where(valid[cid], cid, -1)
        if not sure.all():
            other = np.flatnonzero(~sure)
            out[other] = np.asarray(self.dtm.cell_id(np.take(xy, other, axis=0)), dtype=np.int64)
        return out

    def _dtm_border_map(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(A (2,2), b (2,), step (2,)) of the affine world xy -> fractional (col, row) map of the DTM grid,
        [fc, fr] = xy @ A + b, and the world length (m) of one column / row step, for `_dtm_border_drop`
        (a regular world grid: exact; a project grid: the affine fit of `_dtm_index`, within its deviation)."""
        q = self._dtm_quads
        if q is None:
            r = float(self.dtm.resolution_m)
            A, b = np.eye(2) / r, -np.array([self.dtm.x0, self.dtm.y0], dtype=float) / r
        else:
            A, b = np.asarray(q[0], dtype=float), np.asarray(q[1], dtype=float)
        # distance (m) from a grid line fc = const is |dfc| / |grad fc| with grad fc = A[:, 0]
        step = 1.0 / np.linalg.norm(A, axis=0)
        buf = float(self.cfg.dtm_cell_buffer_m)
        if not 2.0 * buf < float(step.min()):
            raise ConfigError(f"dtm_cell_buffer_m = {buf} m leaves nothing of the DTM cells "
                              f"({float(step.min()):.3g} m wide)", "estimation.assignment.dtm_cell_buffer_m")
        return A.copy(), b.copy(), step

    def _dtm_border_drop(self, xy: FloatArray, cid: np.ndarray) -> None:
        """DTM cell-border buffer (module docstring, step 3): cid (N,) of points xy (N,2) set to -1 (no cell)
        where the point lies less than dtm_cell_buffer_m (plan view) from its cell's border; in place."""
        if self._dtm_border is None or not cid.size:
            return
        A, b, step = self._dtm_border
        f = xy @ A
        f += b
        f -= np.floor(f)
        np.minimum(f, 1.0 - f, out=f)
        f *= step
        cid[f.min(axis=1) < self.cfg.dtm_cell_buffer_m] = -1

    def _ambiguous(self, pw: FloatArray, q: FloatArray, f: np.ndarray, C: FloatArray | None, E: FloatArray,
                   mats: tuple[FloatArray, FloatArray] | None) -> np.ndarray:
        """(K,) bool: points pw (K,3) (rotated lever arms q, kept by facade f (K,)) that another facade passes
        the same way: |s_g| <= min(k sigma_pose + allowance, max_gate) (sigma_pose: the pose part of the
        predicted sigma along g's normal, without sigma_LS) and the projection inside g's eroded polygon, unless
        g is the same plane (coincident party walls: normals parallel or antiparallel within 1 deg and
        |s_f - sign(n_f.n_g) s_g| <= allowance), which gives the same observation (module docstring, step 2)."""
        cfg = self.cfg
        pt, g = self._cand_grid.candidate_pairs(pw)
        fp = np.take(f, pt)
        nf = np.take(self._poly.normals, fp, axis=0)
        ng0 = np.take(self._poly.normals, g, axis=0)
        pp0 = np.take(pw, pt, axis=0)
        cos = np.einsum("ij,ij->i", nf, ng0)
        same = np.abs(cos) >= _SAME_PLANE_COS
        same &= np.abs(np.einsum("ij,ij->i", pp0, nf) - np.take(self._poly.d, fp)
                       - np.sign(cos) * (np.einsum("ij,ij->i", pp0, ng0) - np.take(self._poly.d, g))) \
            <= cfg.generalisation_allowance_m
        k = np.flatnonzero((g != fp) & ~same)
        out = np.zeros(pw.shape[0], dtype=bool)
        if not k.size:
            return out
        pt, g = pt[k], g[k]
        ng = np.take(self._poly.normals, g, axis=0)
        pp = np.take(pw, pt, axis=0)
        sg = np.einsum("ij,ij->i", pp, ng) - np.take(self._poly.d, g)
        # pose part only (as the DTM gate): could the predicted pose be so wrong that the point is on g?
        sig, _ = _sigma_from_rotated(np.take(q, pt, axis=0), ng, C, E, 0.0, mats)
        gate = np.minimum(cfg.gate_k_sigma * sig + cfg.generalisation_allowance_m, cfg.max_gate_m)
        k = np.flatnonzero(np.abs(sg) <= gate)
        if k.size:
            k = k[self._poly.inside_fast(np.take(pp, k, axis=0), g[k], cfg.polygon_buffer_m)]
            out[pt[k]] = True
        return out

    def _off_surface(self, pw: FloatArray, s: FloatArray, grp: np.ndarray, labels: np.ndarray,
                     C: FloatArray | None, E: FloatArray) -> np.ndarray:
        """(G,) bool: model planes whose points lie on another surface (module docstring, step 5).

        pw (M,3) world points, s (M,) their signed distances, grp (M,) group index into labels (G,)."""
        if self._kernels:
            k = float(self.cfg.gate_k_sigma)
            katt = k * attitude_sigma(C, E)
            tan_max = math.tan(math.radians(min(self.cfg.max_surface_angle_deg, 89.9))) + katt
            return _k.surface_outliers(pw, np.ascontiguousarray(s, dtype=float),
                                       np.ascontiguousarray(grp, dtype=np.int64),
                                       np.ascontiguousarray(labels, dtype=np.int64), len(self._facade_ids),
                                       self._poly.u, self._poly.v, tan_max,
                                       2.0 * self.cfg.generalisation_allowance_m, katt,
                                       0.25 * self.cfg.voxel_size_m)
        return surface_outliers(pw, s, grp, labels, len(self._facade_ids), self._poly.u, self._poly.v,
                                self.cfg.max_surface_angle_deg, 2.0 * self.cfg.generalisation_allowance_m,
                                attitude_sigma(C, E), self.cfg.gate_k_sigma, 0.25 * self.cfg.voxel_size_m)

    def gate_cap_for_state(self, state_cov: FloatArray) -> float | None:
        """Raised gate cap (m) for a state covariance before the prediction (module docstring, "Gate cap"), or
        None when max_state_gate_m is off (0) or the cap it gives does not exceed max_gate_m."""
        cfg = self.cfg
        if not cfg.max_state_gate_m:
            return None
        C = np.asarray(state_cov, dtype=float)[0:3, 0:3]
        tr = float(C[0, 0] + C[1, 1] + C[2, 2])
        if not math.isfinite(tr):
            return None
        # the largest eigenvalue is at most the trace: the usual epoch needs no eigen-decomposition
        if cfg.gate_k_sigma * math.sqrt(max(tr, 0.0)) + cfg.generalisation_allowance_m <= cfg.max_gate_m + 1e-9:
            return None
        if not np.isfinite(C).all():
            return None
        sig = math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (C + C.T))[-1]), 0.0))
        cap = min(float(cfg.max_state_gate_m), cfg.gate_k_sigma * sig + cfg.generalisation_allowance_m)
        if cap <= cfg.max_gate_m + 1e-9:
            return None
        return min(float(cfg.max_state_gate_m), math.ceil(cap / _STATE_CAP_STEP_M - 1e-9) * _STATE_CAP_STEP_M)

    def _raised_caps(self) -> list[float]:
        """Every value gate_cap_for_state can return: the multiples of the step above max_gate_m, up to
        max_state_gate_m, and max_state_gate_m itself."""
        cfg = self.cfg
        if not cfg.max_state_gate_m or cfg.max_state_gate_m <= cfg.max_gate_m + 1e-9:
            return []
        top = float(cfg.max_state_gate_m)
        i = math.floor(cfg.max_gate_m / _STATE_CAP_STEP_M + 1e-9) + 1
        caps = []
        while i * _STATE_CAP_STEP_M < top - 1e-9:
            caps.append(i * _STATE_CAP_STEP_M)
            i += 1
        return caps + [top]

    def _raised_assigner(self, cap: float) -> "PlaneAssigner":
        key = round(float(cap), 6)
        a = self._raised.get(key)
        if a is None:
            cfg = self.cfg.model_copy(update={"max_gate_m": key, "max_state_gate_m": 0.0})
            a = PlaneAssigner(self.model, self.dtm, cfg, self.noise, self._constraint_facades,
                              nearest=self.nearest, kernels=self._kernels, ray_origin_b=self.ray_origin_b)
            self._raised[key] = a
        return a

    def assign(self, points_b: FloatArray, pose: Pose, pose_cov: FloatArray,
               gate_cap_m: float | None = None) -> Assignment:
        """points_b (N,3) body frame m; pose: predicted body -> world; pose_cov (6,6) [t, theta] (m, rad);
        gate_cap_m: a raised gate cap from `gate_cap_for_state` (None: max_gate_m)."""
        return self.assign_with_stats(points_b, pose, pose_cov, gate_cap_m)[0]

    def assign_with_stats(self, points_b: FloatArray, pose: Pose, pose_cov: FloatArray | None,
                          gate_cap_m: float | None = None) -> tuple[Assignment, AssignmentStats]:
        """assign() plus the counts of every stage (also kept in `last_stats`)."""
        if gate_cap_m is not None and gate_cap_m > self.cfg.max_gate_m + 1e-9:
            sub = self._raised_assigner(gate_cap_m)
            out = sub.assign_with_stats(points_b, pose, pose_cov)
            self.last_stats = sub.last_stats
            return out
        asg, stats = self._assign_stages(points_b, pose, pose_cov)
        if self._los is not None and asg.points_b.shape[0]:
            asg, stats = self._line_of_sight(asg, stats, pose, _rotation(pose.theta))
        self.last_stats = stats
        return asg, stats

    def _line_of_sight(self, asg: Assignment, stats: AssignmentStats, pose: Pose, R: FloatArray
                       ) -> tuple[Assignment, AssignmentStats]:
        """Step 7: the points hidden behind a model surface dropped (objectspace/visibility.py)."""
        out, n_hidden, n_small = self._los.drop(asg, pose, R)
        if n_hidden == 0:
            return asg, stats
        kinds = np.array(out.plane_kind, dtype=object)
        is_dtm_pt = (kinds[out.plane_index] == "dtm") if out.points_b.shape[0] else np.zeros(0, dtype=bool)
        n_dtm_pl = int((kinds == "dtm").sum()) if kinds.size else 0
        return out, dataclasses.replace(
            stats, n_hidden=n_hidden, n_small_plane_rejected=stats.n_small_plane_rejected + n_small,
            n_model_assigned=int((~is_dtm_pt).sum()), n_dtm_assigned=int(is_dtm_pt.sum()),
            n_model_planes=len(out.plane_ids) - n_dtm_pl, n_dtm_planes=n_dtm_pl)

    def _assign_stages(self, points_b: FloatArray, pose: Pose, pose_cov: FloatArray | None
                       ) -> tuple[Assignment, AssignmentStats]:
        """Steps 1-6 of the module docstring (the fused kernels or the stage-wise path)."""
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
        E = _rate_matrix(pose.theta)
        if self._fused is not None:              # kernels: the steps below in three kernel calls
            asg, self.last_stats = self._fused.assign(P, N, n_nonfinite, pose, C, E)
            return asg, self.last_stats
        mats = _sigma_mats(C, E) if C is not None and not self._kernels else None
        Q = P @ pose.R.T                   # rotated lever arms R p_b
        Pw = Q + pose.t
        M = P.shape[0]
        F = len(self._facade_ids)
        label = np.full(M, -1, dtype=np.int64)   # plane label: facade index, or F + DTM cell rank
        s_all = np.zeros(M)                      # signed distance to the candidate plane
        srot_all = np.zeros(M)                   # orientation part of its predicted sigma
        n_gate = n_poly = n_dtm = n_ambiguous = 0

        # ---- building model ------------------------------------------------------------------------------
        if self._has_facades and M:
            ins = np.zeros(0, dtype=np.int64)      # None: the kernel did gate and polygon test
            if self._kernels and self._grid is not None:
                fi = self._nearest_kernel(Pw)
            elif self._grid is not None:
                fi = self._grid.nearest(Pw)[0]
            else:
                fi = self.model.closest_facade(Pw, kinds=self._kinds)[0]
            if self._kernels and self._grid is not None:
                cand, f, s, srot, n_gate = self._model_stage_kernel(Pw, Q, fi, C, E)
                ins = None
            else:
                cand = np.flatnonzero(fi >= 0)
                f = np.take(fi, cand)
                n = np.take(self._poly.normals, f, axis=0)
                pw = np.take(Pw, cand, axis=0)
                s = np.einsum("ij,ij->i", pw, n) - np.take(self._poly.d, f)
                sig, srot = _sigma_from_rotated(np.take(Q, cand, axis=0), n, C, E, noise.sigma_ls_model_m, mats)
                gate = np.minimum(cfg.gate_k_sigma * sig + cfg.generalisation_allowance_m, cfg.max_gate_m)
            if ins is None:
                pass
            elif self._grid is not None:
                # one selection: the half-plane test is cheap enough to run on all candidates
                ok = np.abs(s) <= gate
                n_gate = int(np.count_nonzero(ok))
                ok &= self._poly.inside_fast(pw, f, cfg.polygon_buffer_m)
                ins = np.flatnonzero(ok)
            else:
                g = np.flatnonzero(np.abs(s) <= gate)
                cand, f, s, srot, pw = cand[g], f[g], s[g], srot[g], np.take(pw, g, axis=0)
                n_gate = int(cand.size)
                ins = np.flatnonzero(self._poly.inside(pw, f, cfg.polygon_buffer_m))
            if ins is not None:
                cand, f, s, srot = cand[ins], f[ins], s[ins], srot[ins]
            n_poly = int(cand.size)
            if cfg.reject_ambiguous and cand.size and self._cand_grid is not None:
                if self._kernels:
                    amb = self._ambiguous_kernel(np.take(Pw, cand, axis=0), np.take(Q, cand, axis=0), f, C, E)
                else:
                    amb = self._ambiguous(np.take(Pw, cand, axis=0), np.take(Q, cand, axis=0), f, C, E, mats)
                n_ambiguous = int(amb.sum())
                ok = np.flatnonzero(~amb)
                cand, f, s, srot = cand[ok], f[ok], s[ok], srot[ok]
            label[cand] = f
            s_all[cand] = s
            srot_all[cand] = srot

        # ---- DTM ---------------------------------------------------------------------------------------------
        cells = np.zeros(0, dtype=np.int64)
        cell_n = np.zeros((0, 3))
        cell_d = np.zeros(0)
        direct = self.dtm is not None and 0 < int(getattr(self.dtm, "n_cells", 0)) <= _MAX_CACHED_CELLS
        if self.dtm is not None and self._kernels and direct and self._cell_cache is not None \
                and self._cell_cache[0].all():
            n_dtm = self._dtm_stage_kernel(Pw, Q, label, s_all, srot_all, C, E, F)
        elif self.dtm is not None:
            rest = np.flatnonzero(label < 0)
            if rest.size:
                cid = self._dtm_cell_id(np.take(Pw[:, :2], rest, axis=0))
                self._dtm_border_drop(np.take(Pw[:, :2], rest, axis=0), cid)
                ok = np.flatnonzero(cid >= 0)
                rest, cid = rest[ok], cid[ok]
            if rest.size and direct:
                # cached cell planes: the label is F + cell id itself (same order as ranks), no np.unique
                rank = cid
                n, dd = self._cell_planes(cid)
                s = np.einsum("ij,ij->i", np.take(Pw, rest, axis=0), n) - dd
            elif rest.size:
                cells, rank = np.unique(cid, return_inverse=True)
                rank = rank.reshape(-1)
                cell_n, cell_d = self._cell_planes(cells)
                n = np.take(cell_n, rank, axis=0)
                s = np.einsum("ij,ij->i", np.take(Pw, rest, axis=0), n) - np.take(cell_d, rank)
            if rest.size:
                # pose part only: dtm_gate_m is the DTM's own tolerance (module docstring, step 3)
                if self._kernels and C is not None:
                    sig, srot = _k.sigma_rows(np.take(Q, rest, axis=0), n, C, E, 0.0)
                else:
                    sig, srot = _sigma_from_rotated(np.take(Q, rest, axis=0), n, C, E, 0.0, mats)
                gate = np.minimum(np.maximum(cfg.dtm_gate_m, cfg.gate_k_sigma * sig), cfg.max_gate_m)
                g = np.flatnonzero(np.isfinite(s) & (np.abs(s) <= gate))
                rest, rank, s, srot = rest[g], rank[g], s[g], srot[g]
                n_dtm = int(rest.size)
                label[rest] = F + rank
                s_all[rest] = s
                srot_all[rest] = srot

        # ---- occluders in front of the walls (opt-in, georef_fg.objectspace.robust_gates step 1) ----------------
        n_occluded = 0
        if cfg.occluder_test and F:
            from georef_fg.objectspace.robust_gates import occluder_mask

            occ = occluder_mask(label, s_all, srot_all, Q, self._poly.normals, F, cfg.occluder_quantile,
                                cfg.generalisation_allowance_m, cfg.mad_k, cfg.min_points_per_plane)
            n_occluded = int(occ.sum())
            label[occ] = -1

        # ---- robust test and minimum support per plane --------------------------------------------------------
        # points sorted by plane label (stable: input order within a plane); groups without further sorts
        n_mad = n_small = n_surface = 0
        planes = np.zeros(0, dtype=np.int64)
        pidx = np.zeros(0, dtype=np.int64)
        if self._kernels:                        # the same in one kernel (group_robust)
            sel, grp, labels, n_sel = _k.group_robust(label, s_all, srot_all, float(cfg.mad_k), MAD_SCALE_FLOOR_M,
                                                      _MAD_TO_SIGMA)
            n_mad = int(n_sel - sel.size)
        else:
            sel = np.flatnonzero(label >= 0)
            sel = sel[np.argsort(label[sel], kind="stable")]
        if sel.size and not self._kernels:
            lab = label[sel]
            new = np.empty(lab.size, dtype=bool)
            new[0] = True
            np.not_equal(lab[1:], lab[:-1], out=new[1:])
            grp = np.cumsum(new) - 1
            labels = lab[new]
            g_start = np.flatnonzero(new)
            g_count = np.diff(np.append(g_start, lab.size))
            keep = _robust_contiguous(s_all[sel], grp, g_count, cfg.mad_k, srot_all[sel])
            n_mad = int(sel.size - keep.sum())
            sel, grp = sel[keep], grp[keep]
        if sel.size:
            if cfg.max_surface_angle_deg < 90.0:
                ok = ~self._off_surface(np.take(Pw, sel, axis=0), s_all[sel], grp, labels, C, E)[grp]
                n_surface = int(sel.size - ok.sum())
                sel, grp = sel[ok], grp[ok]
            counts = np.bincount(grp, minlength=labels.size)
            min_pts = np.where(labels < F, cfg.min_points_per_plane, cfg.min_dtm_points_per_cell)
            big = counts >= min_pts
            ok = big[grp]
            n_small = int((~ok).sum())
            sel, grp = sel[ok], grp[ok]
            planes = labels[big]
            pidx = (np.cumsum(big) - 1)[grp]
        if sel.size == 0:
            stats = AssignmentStats(N, n_nonfinite, n_gate, n_poly, n_dtm, n_mad, n_small,
                                    n_surface_rejected=n_surface, n_ambiguous=n_ambiguous, n_occluded=n_occluded)
            self.last_stats = stats
            return Assignment(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0),
                              np.zeros(0, dtype=int), (), (), n_rejected=N), stats

        # planes: model facades by index, then DTM cells by id (labels F + rank of the sorted cell ids)
        is_model = planes < F
        fm = planes[is_model]
        cr = planes[~is_model] - F
        if direct:
            cells_used = cr
            cn, cd = self._cell_planes(cr) if cr.size else (cell_n, cell_d)
        else:
            cells_used = cells[cr]
            cn, cd = cell_n[cr], cell_d[cr]
        pn = np.vstack([self._poly.normals[fm], cn])
        pd = np.concatenate([self._poly.d[fm], cd])
        ids = tuple(self._facade_ids[i] for i in fm) + tuple(f"dtm:{c}" for c in cells_used.tolist())
        kinds = tuple(self._facade_kind[i] for i in fm) + ("dtm",) * int(cr.size)
        sigma_plane = np.where(is_model, noise.sigma_ls_model_m, noise.sigma_ls_dtm_m)
        n_assigned_model = int(is_model[pidx].sum())
        asg = Assignment(points_b=np.take(P, sel, axis=0), normals=np.take(pn, pidx, axis=0),
                         offsets=np.take(pd, pidx), sigma_m=np.take(sigma_plane, pidx),
                         plane_index=pidx.astype(np.int64), plane_ids=ids, plane_kind=kinds,
                         n_rejected=int(N - sel.size))
        stats = AssignmentStats(N, n_nonfinite, n_gate, n_poly, n_dtm, n_mad, n_small,
                                n_assigned_model, int(sel.size) - n_assigned_model,
                                int(is_model.sum()), int((~is_model).sum()), n_surface, n_ambiguous, n_occluded)
        self.last_stats = stats
        return asg, stats
