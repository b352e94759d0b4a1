"""IEKF: the thesis's iterated extended Kalman filter with implicit point-to-plane equations (METHOD.md section 4).

Per epoch: constant-velocity prediction (georef_fg.estimators.state); assignment of the epoch's body-frame points
with the predicted pose and its 6x6 covariance (ctx.assigner); then the iterated implicit update
    h_i(x, l_i) = n_i^T (t + R(theta) p_b,i) - d_i = 0,   p_b,i = R_bs l_i + t_bs (already in the body frame),
    A_i = [n_i^T, n_i^T dR/domega p_b,i, n_i^T dR/dphi p_b,i, n_i^T dR/dkappa p_b,i] (+ plane columns),
    S = B Sigma_ll B^T = sigma_i^2 (isotropic point noise, |n| = 1),
    w_m = h(x_m, l) + A_m (x^- - x_m)          (h is affine in l, so h(x_m, l_m) + B (l - l_m) = h(x_m, l)),
    x_{m+1} = x^- - P+ A^T S^-1 w_m,  P+ = (P^-^-1 + A^T S^-1 A)^-1   (information form, Woodbury),
with the pose information stacked as explicit rows z = [t, theta] + e (wrapped angle residual). The iterates use
the push-through form x_{m+1} = x^- - P^-_{:,o} (I + J_oo P^-_oo)^-1 (...) over the observed components o (a 6x6
solve without planes); the posterior is formed once per epoch as P+ = L (I + L^T J L)^-1 L^T with P^- = L L^T and
J = A^T S^-1 A: P^- is never inverted (it is nearly singular once constraint planes are projected), and the cost
is O(n u^2) for n points, u states.

Constraint facades (Assignment.plane_kind == "constraint"): a plane state [n_c, d_c] is appended when first seen,
initialised by a least-squares plane through that epoch's points in the world frame (predicted pose); its
covariance is the fit's plus the propagated pose uncertainty, with the cross-covariance to the pose. The points
of that first epoch initialise the plane and are not used again in the update (no double counting). Afterwards
h_i = n_c^T (t + R p_b,i) - d_c with Jacobians on pose and plane. Constraints g_1 = n_c^T n_c - 1 = 0 and g_2
(vertical n_c,z = 0, or parallel / orthogonal to a reference model facade) are enforced by estimate projection
x~ = x+ - P+ D^T (D P+ D^T)^-1 g (iterated for the nonlinear g, covariance projected) or, option
"perfect_measurement", as zero-noise rows linearised at each IEKF iterate.
"""
from __future__ import annotations

import logging
import math
import time
from typing import Mapping, Sequence

import numpy as np

from georef_fg.checkpoint import checkpoint_of
from georef_fg.config import EstimationConfig
from georef_fg.conventions import FloatArray, Pose, euler_rate_jacobians, euler_to_matrix
from georef_fg.errors import ConfigError, EstimationError
from georef_fg.estimators.base import (Assignment, Epoch, EstimationContext, EstimationResult, PoseObservation,
                                       ProgressCallback, assign_with_cap, state_gate_cap)
from georef_fg._numba import kernel_array, use_kernels
from georef_fg.estimators import iekf_kernels as _k
from georef_fg.estimators.innovation_gate import gate_pose
from georef_fg.estimators.state import (KINEMATIC_DIM, PLANE_DIM, StateLayout, SystemModel, effective_dt, grow,
                                        initial_covariance, initial_state, wrap_fast)

log = logging.getLogger(__name__)

#: a constraint plane is initialised only from >= this many points ...
MIN_PLANE_INIT_POINTS = 4
#: ... whose RMS spread along the second principal axis is at least this (m) ...
MIN_PLANE_INIT_SPREAD_M = 0.05
#: ... and this many times their RMS distance from the fitted plane (else: one scan line, not a plane)
MIN_PLANE_INIT_ASPECT = 3.0
#: iterations and tolerance of the nonlinear constraint projection
_PROJ_MAX_ITER = 20
_PROJ_TOL = 1e-13
#: Default of IEKF(kernels=None): accumulate the fixed-plane normal equations with the numba kernel
#: (iekf_kernels) when numba is importable; False selects the numpy reference path (E^T E).
USE_KERNELS = True
#: With kernels: an epoch whose state and assignment have no constraint planes is updated by one kernel call
#: (iekf_kernels.fixed_epoch: gates, iterations, posterior); False keeps the per-iteration kernel (benchmarks).
FUSED_STEP = True


# ------------------------------------------------------------------------------------------ measurement rows

def point_plane_rows(points_b: FloatArray, normals: FloatArray, offsets: FloatArray, t: FloatArray,
                     theta: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Implicit point-on-plane rows for (N,3) body points on planes (normals (N,3) world, offsets (N,) m).

    Returns h (N,) = n^T (t + R p_b) - d in m, A_pose (N, 6) = dh/d[t, theta], A_plane (N, 4) = dh/d[n, d]
    = [t + R p_b, -1] (the plane columns, used for constraint-facade states).
    """
    R = euler_to_matrix(theta)
    dR = euler_rate_jacobians(theta)
    q = points_b @ R.T + t
    h = np.einsum("ij,ij->i", normals, q) - offsets
    A_pose = np.empty((points_b.shape[0], 6))
    A_pose[:, :3] = normals
    for j in range(3):
        A_pose[:, 3 + j] = np.einsum("ij,ij->i", normals, points_b @ dR[j].T)
    A_plane = np.empty((points_b.shape[0], 4))
    A_plane[:, :3] = q
    A_plane[:, 3] = -1.0
    return h, A_pose, A_plane


def rotation_jacobian9(theta: FloatArray) -> FloatArray:
    """M9 (9, 4) = [vec R, vec dR/domega, vec dR/dphi, vec dR/dkappa] (row-major vec) of R(theta) =
    Rz(kappa) Ry(phi) Rx(omega); scalar arithmetic, the same values as conventions.euler_to_matrix and
    conventions.euler_rate_jacobians (tested), at a fraction of the per-call cost."""
    o, p, k = float(theta[0]), float(theta[1]), float(theta[2])
    co, so, cp, sp, ck, sk = math.cos(o), math.sin(o), math.cos(p), math.sin(p), math.cos(k), math.sin(k)
    spso, spco = sp * so, sp * co
    return np.array([
        # R                          dR/domega                      dR/dphi          dR/dkappa
        [ck * cp,                    0.0,                           -ck * sp,        -sk * cp],
        [ck * spso - sk * co,        ck * spco + sk * so,           ck * cp * so,    -sk * spso - ck * co],
        [ck * spco + sk * so,        -ck * spso + sk * co,          ck * cp * co,    -sk * spco + ck * so],
        [sk * cp,                    0.0,                           -sk * sp,        ck * cp],
        [sk * spso + ck * co,        sk * spco - ck * so,           sk * cp * so,    ck * spso - sk * co],
        [sk * spco - ck * so,        -sk * spso - ck * co,          sk * cp * co,    ck * spco + sk * so],
        [-sp,                        0.0,                           -cp,             0.0],
        [cp * so,                    cp * co,                       -sp * so,        0.0],
        [cp * co,                    -cp * so,                      -sp * co,        0.0],
    ])


_ZERO3 = np.zeros(3)
_I9N = np.repeat(np.arange(3), 3)
_I9P = np.tile(np.arange(3), 3)


class _FixedRows:
    """Point rows on fixed (model / DTM) planes, pre-whitened by 1/sigma_i.

    With n_i (x) p_b,i precomputed once per epoch, each iteration costs one (N, 9) @ (9, 4) product:
    [n^T R p, n^T dR_j p] = (n (x) p) . vec([R, dR_j]); the whitened rows E = [A | h] / sigma (N, 7) then give
    the information J = A^T S^-1 A and the gradient A^T S^-1 h in one product E^T E.
    """

    __slots__ = ("sw", "np9w", "offw", "E", "n")

    def normal_equations(self, t: FloatArray, M9: FloatArray, kernels: bool) -> FloatArray:
        """E^T E (7, 7) of the whitened rows at (t, theta): by the numba kernel or by numpy (reference)."""
        if kernels and self.n:
            return _k.fixed_normal_equations(self.np9w, self.E, self.offw, np.ascontiguousarray(t, dtype=float),
                                             M9)
        E = self.whitened(t, M9)
        return E.T @ E

    def __init__(self, points_b: FloatArray, normals: FloatArray, offsets: FloatArray, sigma: FloatArray):
        self.sw = 1.0 / sigma
        nw = normals * self.sw[:, None]
        self.np9w = nw[:, _I9N] * points_b[:, _I9P]          # (N, 9): n_a p_b, row-major over (a, b)
        self.offw = offsets * self.sw
        self.n = int(points_b.shape[0])
        self.E = np.empty((self.n, 7))
        self.E[:, :3] = nw

    def whitened(self, t: FloatArray, M9: FloatArray) -> FloatArray:
        """E (N, 7) = [A_pose | h] / sigma at (t, theta) (theta through M9)."""
        G = self.np9w @ M9
        E = self.E
        E[:, 3:6] = G[:, 1:]
        E[:, 6] = E[:, :3] @ t + G[:, 0] - self.offw
        return E

    def rows(self, t: FloatArray, M9: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Unwhitened h (N,) m and A_pose (N, 6)."""
        E = self.whitened(t, M9) / self.sw[:, None]
        return E[:, 6].copy(), E[:, :6].copy()

    def subset(self, keep: np.ndarray) -> None:
        self.sw, self.np9w, self.offw, self.E = self.sw[keep], self.np9w[keep], self.offw[keep], self.E[keep]
        self.n = int(self.sw.shape[0])


_OBS_INDEX: dict[int, np.ndarray] = {}


def _observed_index(dim: int) -> np.ndarray:
    """State indices of the components that observations touch: pose (0:6) and the planes (12:dim)."""
    idx = _OBS_INDEX.get(dim)
    if idx is None:
        idx = _OBS_INDEX[dim] = np.concatenate([np.arange(6), np.arange(KINEMATIC_DIM, dim)])
    return idx


class _PlaneRows:
    """Point rows on constraint-plane states (state plane index per point), Jacobian on pose and plane.

    Rows are built directly in the observed-component space o = [pose (6), plane 0 (4), plane 1 (4), ...]:
    E = [A_o | h] / sigma, A = [n_c^T, n_c^T dR_j p_b, ..., (t + R p_b)^T, -1, ...].
    """

    __slots__ = ("points_b", "cidx", "sw", "n", "_rows", "_cols", "con")

    def __init__(self, points_b: FloatArray, cidx: np.ndarray, sigma: FloatArray):
        self.points_b, self.cidx, self.sw = points_b, np.asarray(cidx, dtype=int), 1.0 / sigma
        self.n = int(points_b.shape[0])
        self.con: np.ndarray | None = None        # per row: a constraint facade's (None: all are)
        self._index()

    def _index(self) -> None:
        self._rows = np.arange(self.n)[:, None]
        self._cols = 6 + PLANE_DIM * self.cidx[:, None] + np.arange(PLANE_DIM)

    def _build(self, layout: StateLayout, x: FloatArray, M9: FloatArray) -> FloatArray:
        """Unwhitened [A_o | h] (m, no + 1)."""
        starts = KINEMATIC_DIM + PLANE_DIM * self.cidx
        nd = x[starts[:, None] + np.arange(PLANE_DIM)]
        n = nd[:, :3]
        K12 = M9.reshape(3, 3, 4).transpose(1, 2, 0).reshape(3, 12)
        Y = (self.points_b @ K12).reshape(-1, 4, 3)          # [R p, dR_w p, dR_p p, dR_k p]
        G = np.einsum("ikj,ij->ik", Y, n)                     # [n^T R p, n^T dR_j p]
        no = 6 + PLANE_DIM * layout.n_planes
        E = np.zeros((self.n, no + 1))
        E[:, :3] = n
        E[:, 3:6] = G[:, 1:]
        q = Y[:, 0, :] + x[layout.pos]
        pl = np.empty((self.n, PLANE_DIM))
        pl[:, :3] = q
        pl[:, 3] = -1.0
        E[self._rows, self._cols] = pl
        E[:, no] = n @ x[layout.pos] + G[:, 0] - nd[:, 3]
        return E

    def rows(self, layout: StateLayout, x: FloatArray, M9: FloatArray) -> tuple[FloatArray, FloatArray]:
        """h (m,) m and A (m, dim) dense over the whole state (tests, gating)."""
        E = self._build(layout, x, M9)
        A = np.zeros((self.n, layout.dim))
        A[:, :6] = E[:, :6]
        A[:, KINEMATIC_DIM:] = E[:, 6:-1]
        return E[:, -1].copy(), A

    def whitened(self, layout: StateLayout, x: FloatArray, M9: FloatArray) -> FloatArray:
        """E (m, no + 1) = [A_o | h] / sigma in the observed-component space."""
        E = self._build(layout, x, M9)
        E *= self.sw[:, None]
        return E

    def subset(self, keep: np.ndarray) -> None:
        self.points_b, self.cidx, self.sw = self.points_b[keep], self.cidx[keep], self.sw[keep]
        if self.con is not None:
            self.con = self.con[keep]
        self.n = int(self.points_b.shape[0])
        self._index()


# ------------------------------------------------------------------------------------------ constraints

class Constraints:
    """g(x) = 0 and D = dg/dx for all constraint planes: |n_c|^2 - 1 and the relation (vertical, parallel,
    orthogonal to the reference normal m). `free`: plane ids of the layout without constraint rows (the IEKF's
    model plane states, held by their prior; a live mapping the run grows)."""

    def __init__(self, relation: str, reference_normal: FloatArray | None = None,
                 free: "Mapping[str, object] | frozenset" = frozenset()) -> None:
        self.relation = relation
        self.free = free
        m = None if reference_normal is None else np.asarray(reference_normal, dtype=float)
        if relation in ("parallel", "orthogonal"):
            if m is None:
                raise ValueError(f"relation '{relation}' needs a reference facade normal")
            m = m / np.linalg.norm(m)
        self.m = m
        if relation == "vertical":
            self.rel_rows = np.array([[0.0, 0.0, 1.0]])
        elif relation == "orthogonal":
            self.rel_rows = m[None, :]
        elif relation == "parallel":
            # two unit vectors orthogonal to m: with |n| = 1 they force n = +-m
            _, _, Vt = np.linalg.svd(m[None, :])
            self.rel_rows = Vt[1:3]
        elif relation == "none":
            self.rel_rows = np.zeros((0, 3))      # |n| = 1 only: the plane may lean
        else:
            raise ValueError(f"unknown relation {relation!r}")

    @property
    def per_plane(self) -> int:
        return 1 + self.rel_rows.shape[0]

    def constrained(self, layout: StateLayout) -> list[int]:
        """Indices of the layout's planes that carry the constraints (all but the free ones)."""
        return [c for c, pid in enumerate(layout.plane_ids) if pid not in self.free]

    def evaluate(self, layout: StateLayout, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """g (p,), D (p, dim) over the constrained planes of the layout."""
        k = self.per_plane
        cs = self.constrained(layout)
        g = np.empty(k * len(cs))
        D = np.zeros((k * len(cs), layout.dim))
        for r, c in enumerate(cs):
            sl = layout.normal(c)
            n = x[sl]
            g[k * r] = n @ n - 1.0
            D[k * r, sl] = 2.0 * n
            g[k * r + 1:k * r + k] = self.rel_rows @ n
            D[k * r + 1:k * r + k, sl] = self.rel_rows
        return g, D


def _solve_spd(S: FloatArray, B: FloatArray) -> FloatArray:
    """S^-1 B for a small symmetric S that may be (nearly) singular (least squares then)."""
    try:
        return np.linalg.solve(S, B)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(S, B, rcond=None)[0]


def project_constraints(layout: StateLayout, x: FloatArray, P: FloatArray, cons: Constraints
                        ) -> tuple[FloatArray, FloatArray]:
    """Estimate projection x~ = x - P D^T (D P D^T)^-1 g, iterated for the nonlinear g (relinearised at the
    current iterate: x_{j+1} = x - P D_j^T (D_j P D_j^T)^-1 (g(x_j) + D_j (x - x_j))), covariance projected
    P~ = P - P D^T (D P D^T)^-1 D P with D at the result."""
    xj = x
    for _ in range(_PROJ_MAX_ITER):
        g, D = cons.evaluate(layout, xj)
        if np.max(np.abs(g)) < _PROJ_TOL:
            break
        PDt = P @ D.T
        xj = x - PDt @ _solve_spd(D @ PDt, g + D @ (x - xj))
    g, D = cons.evaluate(layout, xj)
    PDt = P @ D.T
    Pn = P - PDt @ _solve_spd(D @ PDt, PDt.T)
    return xj, 0.5 * (Pn + Pn.T)


def perfect_measurement(layout: StateLayout, x_lin: FloatArray, x: FloatArray, P: FloatArray, cons: Constraints
                        ) -> tuple[FloatArray, FloatArray]:
    """Zero-noise measurement rows 0 = g(x_lin) + D (x - x_lin) applied to (x, P), Joseph form with R = 0."""
    g, D = cons.evaluate(layout, x_lin)
    PDt = P @ D.T
    K = _solve_spd(D @ PDt, PDt.T).T
    xn = x - K @ (g + D @ (x - x_lin))
    IKD = np.eye(layout.dim) - K @ D
    Pn = IKD @ P @ IKD.T
    return xn, 0.5 * (Pn + Pn.T)


def init_plane(points_b: FloatArray, sigma: FloatArray, layout: StateLayout, x: FloatArray, P: FloatArray,
               n_hint: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray] | None:
    """Least-squares plane of body points placed in the world with the pose in x.

    Returns (plane (4,) [n, d] with n . n_hint > 0, cross-covariance (4, dim) to x, covariance (4, 4)) or None
    when the points do not span a plane (fewer than MIN_PLANE_INIT_POINTS, second principal RMS spread below
    MIN_PLANE_INIT_SPREAD_M or below MIN_PLANE_INIT_ASPECT times the third, i.e. points along one scan line).
    Covariance: fit part sigma^2 (G^T W G)^-1 in the tangent (u1, u2, d) of the normal, mapped to [n, d], plus
    the pose part J_x P J_x^T with n = R n_b, d = d_b + n^T t.
    """
    m = points_b.shape[0]
    if m < MIN_PLANE_INIT_POINTS:
        return None
    t, theta = x[layout.pos], x[layout.rot]
    R = euler_to_matrix(theta)
    pw = points_b @ R.T + t
    c = pw.mean(axis=0)
    _, s, Vt = np.linalg.svd(pw - c, full_matrices=False)
    if s[1] / np.sqrt(m) < MIN_PLANE_INIT_SPREAD_M or s[1] < MIN_PLANE_INIT_ASPECT * s[2]:
        return None
    n = Vt[2]
    if n @ n_hint < 0:
        n = -n
    d = float(n @ c)
    u1, u2 = Vt[0], Vt[1]
    G = np.column_stack([pw @ u1, pw @ u2, -np.ones(m)])
    W = 1.0 / sigma**2
    C = np.linalg.inv((G * W[:, None]).T @ G)
    Jfit = np.zeros((4, 3))
    Jfit[:3, 0], Jfit[:3, 1], Jfit[3, 2] = u1, u2, 1.0
    n_b = R.T @ n
    Jx = np.zeros((4, layout.dim))
    Jx[3, layout.pos] = n
    for j, dRj in enumerate(euler_rate_jacobians(theta)):
        dn = dRj @ n_b
        Jx[:3, 3 + j] = dn
        Jx[3, 3 + j] = dn @ t
    cross = Jx @ P
    cov = cross @ Jx.T + Jfit @ C @ Jfit.T
    return np.append(n, d), cross, cov


# ------------------------------------------------------------------------------------------ the filter

def _chol(P: FloatArray) -> FloatArray:
    """Cholesky factor of a covariance; tiny negative eigenvalues from rounding are lifted (jitter)."""
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(0.5 * (P + P.T))
        floor = max(float(w.max()), 1e-30) * 1e-15
        return np.linalg.cholesky((V * np.maximum(w, floor)) @ V.T)


class _Run:
    """The state of one IEKF run (one object per run() call)."""

    def __init__(self, ctx: EstimationContext, kernels: bool | None = None) -> None:
        cfg: EstimationConfig = ctx.config
        self.ctx, self.cfg = ctx, cfg
        self.kernels = use_kernels(USE_KERNELS if kernels is None else kernels)
        self.fused = self.kernels and FUSED_STEP
        self.layout = StateLayout()
        self.system = SystemModel(cfg.process, ctx.dt_s)
        self.x = initial_state(self.layout, ctx.initial)
        self.P = initial_covariance(self.layout, cfg.initial)
        self.max_iter = cfg.iekf.max_iterations
        self.tol = cfg.iekf.tolerance
        self.gate_k = cfg.iekf.innovation_gate_k
        self.pose_gate_rule = cfg.iekf.pose_gate
        if self.gate_k is not None and self.pose_gate_rule != "components":
            self.fused = False          # the fused kernel has the "components" pose gate only: the numpy path
        self.constraint_ids = set(cfg.constraints.facades)
        self.method = cfg.constraints.method
        # model planes as states (iekf.model_plane_sigma_m): facade id -> its model plane [n, d] (the prior);
        # the constraints leave them out (their prior holds n)
        self.model_sigma = cfg.iekf.model_plane_sigma_m
        self.model_sigma_n = math.radians(cfg.iekf.model_plane_sigma_normal_deg)
        self.model_planes: dict[str, FloatArray] = {}
        self.cons = self._make_constraints(ctx)
        self.init_epoch: dict[str, int] = {}
        self.t_prev: float | None = None
        if self.model_sigma is not None:
            self.fused = False                            # the fused kernel has fixed planes only

    def _make_constraints(self, ctx: EstimationContext) -> Constraints:
        cc = self.cfg.constraints
        ref = None
        if cc.relation in ("parallel", "orthogonal"):
            if cc.reference_facade is None:
                raise ConfigError(f"relation '{cc.relation}' needs constraints.reference_facade",
                                  "constraints.reference_facade")
            if ctx.model is None:
                raise ConfigError("a reference facade needs the building model in the context",
                                  "constraints.reference_facade")
            try:
                ref = ctx.model.facade(cc.reference_facade).plane.n
            except (KeyError, ValueError, IndexError):
                raise ConfigError(f"reference facade '{cc.reference_facade}' not in the building model",
                                  "constraints.reference_facade") from None
        return Constraints(cc.relation, ref, free=self.model_planes)

    # -------------------------------------------------------------------------------------------- one epoch
    def step(self, ep: Epoch) -> dict:
        lay = self.layout
        # the state's own uncertainty before the prediction may raise the gate cap (assignment, "Gate cap")
        cap = state_gate_cap(self.ctx.assigner, self.P[lay.pos, lay.pos]) if ep.points_b.shape[0] else None
        if self.t_prev is not None:
            dt = effective_dt(self.t_prev, ep.time_s, self.ctx.dt_s)
            if self.fused:                          # the same F, Q in one kernel call
                self.x, self.P = _k.predict(kernel_array(self.x), kernel_array(self.P),
                                            *self.system.matrices(lay, dt))
            else:
                self.x, self.P = self.system.predict(lay, self.x, self.P, dt)
        self.t_prev = ep.time_s
        info = {"iterations": 0, "n_points": 0, "n_planes": 0, "active": False, "gated": 0, "rejected": 0,
                "pose_gated": 0, "plane_ids": frozenset()}
        if ep.points_b.shape[0]:
            pose = Pose(self.x[lay.pos].copy(), self.x[lay.rot].copy())
            asg = assign_with_cap(self.ctx.assigner, ep.points_b, pose, self.P[lay.pose, lay.pose].copy(), cap)
        else:
            asg = Assignment.empty()
        info["rejected"] = int(asg.n_rejected)
        if self.fused and not lay.n_planes and "constraint" not in asg.plane_kind:
            self._step_fused(ep, asg, info)        # the common case: no constraint planes, one kernel call
            return info
        fixed, plane_rows, point_plane = self._blocks(asg, ep, info)
        obs = ep.pose_obs if self.cfg.use_pose_information else None
        if self.gate_k is not None and obs is not None:
            obs = self._gate_pose(obs, info)
        n_rows = (fixed.n if fixed else 0) + (plane_rows.n if plane_rows else 0)
        if n_rows == 0 and obs is None:
            if info["active"]:          # a plane was just initialised: hold the constraints
                self._enforce()
            return info
        if self.gate_k is not None and n_rows:
            fixed, plane_rows, point_plane = self._gate(fixed, plane_rows, point_plane, info)
            n_rows = (fixed.n if fixed else 0) + (plane_rows.n if plane_rows else 0)
        info["iterations"] = self._update(fixed, plane_rows, obs, linear=(n_rows == 0))
        if self.layout.n_planes and self.method == "projection":
            self._enforce()
        used = np.flatnonzero(np.bincount(point_plane, minlength=asg.n_planes))
        info["n_points"] = int(point_plane.shape[0])
        info["n_planes"] = int(used.shape[0])
        ids = asg.plane_ids
        info["plane_ids"] = frozenset(ids) if used.shape[0] == len(ids) else frozenset(map(ids.__getitem__,
                                                                                          used.tolist()))
        if plane_rows is not None and plane_rows.n and (plane_rows.con is None or plane_rows.con.any()):
            info["active"] = True                           # a constraint facade's points were used
        return info

    def _step_fused(self, ep: Epoch, asg: Assignment, info: dict) -> None:
        """The rest of step() in one kernel call (iekf_kernels.fixed_epoch) when neither the state nor the
        assignment has constraint planes: pose and point innovation gates, the iterated update and the
        posterior. The numpy code (_gate_pose, _gate, _update) is the reference: same decisions, same values
        to rounding (tests/test_iekf_kernels.py)."""
        obs = ep.pose_obs if self.cfg.use_pose_information else None
        if obs is None:
            z_t = z_th = _ZERO3
            s_t = s_th = 1.0
        else:
            z_t, z_th = kernel_array(obs.t), kernel_array(obs.theta)
            s_t, s_th = float(obs.sigma_position_m), float(obs.sigma_orientation_rad)
        x, P, J, used, iters, n_kept, n_used, pose_gated, status, idle = _k.fixed_epoch(
            kernel_array(asg.points_b), kernel_array(asg.normals), kernel_array(asg.offsets),
            kernel_array(asg.sigma_m), kernel_array(asg.plane_index, np.int64), asg.n_planes, kernel_array(self.x),
            kernel_array(self.P), obs is not None, z_t, z_th, s_t, s_th,
            -1.0 if self.gate_k is None else float(self.gate_k), self.max_iter, self.tol)
        info["pose_gated"] = pose_gated
        if idle:                                   # no rows and no pose information: the prediction stands
            return
        if status == _k.STATUS_SINGULAR:
            raise np.linalg.LinAlgError("Singular matrix")
        if status == _k.STATUS_CHOLESKY:           # P^- not numerically positive definite: jitter-lifted factor
            P = self._posterior(self.P, J, self.layout.pose)
        self.x, self.P = x, P
        info["iterations"] = iters
        n = asg.n_points
        if self.gate_k is not None and n:
            info["gated"] = n - n_kept
        info["n_points"] = n_kept
        info["n_planes"] = n_used
        ids = asg.plane_ids
        info["plane_ids"] = frozenset(ids) if n_used == len(ids) else frozenset(map(ids.__getitem__,
                                                                                  np.flatnonzero(used).tolist()))

    def _blocks(self, asg: Assignment, ep: Epoch, info: dict):
        """Split the assignment into fixed-plane rows and constraint-plane rows (initialising new planes)."""
        if asg.n_points == 0:
            return None, None, np.zeros(0, dtype=int)
        kinds = asg.plane_kind
        model_states = self.model_sigma is not None
        con_planes = [i for i, k in enumerate(kinds) if k == "constraint" or (model_states and k == "model")]
        pidx = asg.plane_index
        if not con_planes:
            return (_FixedRows(asg.points_b, asg.normals, asg.offsets, asg.sigma_m), None, pidx)
        is_con = np.zeros(len(kinds), dtype=bool)
        is_con[con_planes] = True
        pt_con = is_con[pidx]
        fixed_mask = ~pt_con
        fixed = _FixedRows(asg.points_b[fixed_mask], asg.normals[fixed_mask], asg.offsets[fixed_mask],
                           asg.sigma_m[fixed_mask])
        state_idx = np.full(len(kinds), -1)
        for i in con_planes:
            pid = asg.plane_ids[i]
            if kinds[i] == "model":                         # a model plane state: prior at the model plane
                if not self.layout.has_plane(pid):
                    self._grow_model_plane(pid, asg.normals[pidx == i][0], float(asg.offsets[pidx == i][0]))
                state_idx[i] = self.layout.plane_index(pid)
                continue
            if pid not in self.constraint_ids:
                log.warning("plane %s of kind 'constraint' is not in constraints.facades; used anyway", pid)
            if self.layout.has_plane(pid):
                state_idx[i] = self.layout.plane_index(pid)
                continue
            sel = pidx == i
            res = init_plane(asg.points_b[sel], asg.sigma_m[sel], self.layout, self.x, self.P,
                             asg.normals[sel][0])
            if res is None:
                log.debug("epoch %d: constraint facade %s not initialised (points do not span a plane)",
                          ep.index, pid)
                continue
            plane, cross, cov = res
            cov = cov + self.cfg.process.plane**2 * np.eye(4)   # no state is exactly known: radial variance
            self.layout, self.x, self.P = grow(self.layout, self.x, self.P, pid, plane, cross, cov)
            self.init_epoch[pid] = ep.index
            info["active"] = True
        con_pts = pt_con & (state_idx[pidx] >= 0)
        plane_rows = None
        if np.any(con_pts):
            plane_rows = _PlaneRows(asg.points_b[con_pts], state_idx[pidx[con_pts]], asg.sigma_m[con_pts])
            if model_states:                                # which rows are a constraint facade's (the flag)
                plane_rows.con = (np.asarray(kinds, dtype=object) == "constraint")[pidx[con_pts]]
        point_plane = np.concatenate([pidx[fixed_mask], pidx[con_pts]])
        return fixed, plane_rows, point_plane

    def _grow_model_plane(self, pid: str, n: FloatArray, d: float) -> None:
        """Append a model facade's plane state [n, d] at its model plane, uncorrelated with the rest, covariance
        sigma_n^2 (I - n n^T) (the normal's tangent) and sigma_d^2 (iekf.model_plane_sigma_m)."""
        n = np.asarray(n, dtype=float)
        cov = np.zeros((4, 4))
        cov[:3, :3] = self.model_sigma_n ** 2 * (np.eye(3) - np.outer(n, n))
        cov[3, 3] = self.model_sigma ** 2
        cov += self.cfg.process.plane ** 2 * np.eye(4)     # no state is exactly known (as constraint planes)
        self.layout, self.x, self.P = grow(self.layout, self.x, self.P, pid, np.append(n, d),
                                           np.zeros((4, self.layout.dim)), cov)
        self.model_planes[pid] = np.append(n, d)

    def _gate_pose(self, obs: PoseObservation, info: dict) -> PoseObservation | None:
        """Innovation gate on the pose information, per block (innovation_gate.gate_pose at x^-, P^-): a dropped
        block gets zero weight (sigma = inf); info["pose_gated"] counts dropped blocks (0, 1 or 2)."""
        lay = self.layout
        gated, info["pose_gated"] = gate_pose(obs, self.x[lay.pos], self.x[lay.rot], self.P[lay.pose, lay.pose],
                                              self.gate_k, self.pose_gate_rule)
        return gated

    def _gate(self, fixed, plane_rows, point_plane, info):
        """Drop points whose innovation |h(x^-)| exceeds k sqrt(a P^- a^T + sigma^2)."""
        lay, x, P = self.layout, self.x, self.P
        M9 = rotation_jacobian9(x[lay.rot])
        keeps = []
        if fixed is not None and fixed.n:
            h, A = fixed.rows(x[lay.pos], M9)
            s = np.einsum("ij,ij->i", A @ P[lay.pose, lay.pose], A) + 1.0 / fixed.sw**2
            keep = np.abs(h) <= self.gate_k * np.sqrt(s)
            fixed.subset(keep)
            keeps.append(keep)
        if plane_rows is not None and plane_rows.n:
            h, A = plane_rows.rows(lay, x, M9)
            s = np.einsum("ij,ij->i", A @ P, A) + 1.0 / plane_rows.sw**2
            keep = np.abs(h) <= self.gate_k * np.sqrt(s)
            plane_rows.subset(keep)
            keeps.append(keep)
        if keeps:
            keep_all = np.concatenate(keeps)
            info["gated"] = int((~keep_all).sum())
            point_plane = point_plane[keep_all]
        return fixed, plane_rows, point_plane

    def _update(self, fixed, plane_rows, obs, linear: bool) -> int:
        """The iterated implicit update in information form; returns the number of iterations.

        Only the observed components o (pose, and the plane states if any) carry information J_oo, so with
        S = I + J_oo P^-_oo every iterate is x_{m+1} = x^- - P^-_{:,o} S^-1 (g_o + J_oo (x^- - x_m)_o)
        (push-through identity, 6x6 without planes); the final covariance is formed once per epoch as
        P+ = L (I + L_o^T J_oo L_o)^-1 L^T with P^- = L L^T, which has no cancellation for precise points.
        """
        lay = self.layout
        u = lay.dim
        x_minus, P_minus = self.x, self.P
        has_planes = lay.n_planes > 0
        o = _observed_index(u) if has_planes else lay.pose    # observed components: pose, planes
        P_oo = P_minus[np.ix_(o, o)] if has_planes else P_minus[lay.pose, lay.pose]
        P_xo = P_minus[:, o]
        no = 6 + (u - KINEMATIC_DIM)
        I_o = np.eye(no)
        if obs is not None:
            w_obs = np.empty(6)
            w_obs[:3] = 1.0 / obs.sigma_position_m**2
            w_obs[3:] = 1.0 / obs.sigma_orientation_rad**2
            J_obs = np.diag(w_obs)
            z_t = np.asarray(obs.t, dtype=float)
            z_th = np.asarray(obs.theta, dtype=float)
        perfect = self.method == "perfect_measurement" and has_planes and bool(self.cons.constrained(lay))
        have_fixed = fixed is not None and fixed.n > 0
        have_planes_rows = plane_rows is not None and plane_rows.n > 0
        xm = x_minus
        iterations = 0
        max_iter = 1 if linear and not perfect else self.max_iter
        P_plus = None
        for it in range(max_iter):
            iterations = it + 1
            JJ = np.zeros((no + 1, no + 1))      # [[J_oo, g_o], [g_o^T, h^T S^-1 h]]
            if have_fixed or have_planes_rows:
                M9 = rotation_jacobian9(xm[lay.rot])
                if have_fixed:
                    JJ7 = fixed.normal_equations(xm[lay.pos], M9, self.kernels)
                    JJ[:6, :6] += JJ7[:6, :6]
                    JJ[:6, no] += JJ7[:6, 6]
                if have_planes_rows:
                    E = plane_rows.whitened(lay, xm, M9)
                    JJ += E.T @ E
            J = JJ[:no, :no]
            grad = JJ[:no, no]
            if obs is not None:                   # h_pose(x_m) = [t, theta] - z, angle wrapped
                J[:6, :6] += J_obs
                grad[:3] += w_obs[:3] * (xm[lay.pos] - z_t)
                grad[3:6] += w_obs[3:] * wrap_fast(xm[lay.rot] - z_th)
            b = grad + J @ (x_minus[o] - xm[o])   # iterates stay continuous with x^- (no wrap needed)
            x_new = x_minus - P_xo @ np.linalg.solve(I_o + J @ P_oo, b)
            if perfect:
                P_plus = self._posterior(P_minus, J, o)
                x_new, P_plus = perfect_measurement(lay, xm, x_new, P_plus, self.cons)
            change = np.max(np.abs(x_new - xm))
            xm = x_new
            if change < self.tol:
                break
        if perfect:   # polish: the zero-noise rows relinearised at the result until g = 0
            for _ in range(_PROJ_MAX_ITER):
                g, _ = self.cons.evaluate(lay, xm)
                if np.max(np.abs(g)) < _PROJ_TOL:
                    break
                xm, P_plus = perfect_measurement(lay, xm, xm, P_plus, self.cons)
        else:
            P_plus = self._posterior(P_minus, J, o)
        xm[lay.rot] = wrap_fast(xm[lay.rot])
        self.x, self.P = xm, P_plus
        return iterations

    @staticmethod
    def _posterior(P_minus: FloatArray, J_oo: FloatArray, o) -> FloatArray:
        """P+ = (P^-^-1 + E_o^T J_oo E_o)^-1 = L (I + L_o^T J_oo L_o)^-1 L^T, symmetric."""
        L = _chol(P_minus)
        L_o = L[o]
        M = L_o.T @ J_oo @ L_o
        M.flat[::M.shape[0] + 1] += 1.0
        X = L @ np.linalg.inv(M)
        Pp = X @ L.T
        return 0.5 * (Pp + Pp.T)

    def _enforce(self) -> None:
        if self.layout.n_planes == 0 or not self.cons.constrained(self.layout):
            return
        if self.method == "projection":
            self.x, self.P = project_constraints(self.layout, self.x, self.P, self.cons)
        else:
            for _ in range(_PROJ_MAX_ITER):
                g, _ = self.cons.evaluate(self.layout, self.x)
                if np.max(np.abs(g)) < _PROJ_TOL:
                    break
                self.x, self.P = perfect_measurement(self.layout, self.x, self.x, self.P, self.cons)

    def get_state(self) -> dict:
        """Everything a later epoch depends on (epoch checkpoints, georef_fg.checkpoint): x, P, the constraint
        planes in the state (in layout order), their initialisation epochs, the previous epoch time."""
        return {"x": self.x, "P": self.P, "plane_ids": list(self.layout.plane_ids),
                "init_epoch": dict(self.init_epoch), "t_prev": self.t_prev,
                "model_planes": {k: v.tolist() for k, v in self.model_planes.items()}}

    def set_state(self, state: dict) -> None:
        """Restore a get_state() result exactly (the run continues as if never interrupted)."""
        self.layout = StateLayout(tuple(state["plane_ids"]))
        self.x = np.array(state["x"], dtype=float)
        self.P = np.array(state["P"], dtype=float)
        self.init_epoch = {str(k): int(v) for k, v in state["init_epoch"].items()}
        self.t_prev = None if state["t_prev"] is None else float(state["t_prev"])
        self.model_planes.clear()                         # the same dict as self.cons.free
        self.model_planes.update({str(k): np.asarray(v, dtype=float)
                                  for k, v in (state.get("model_planes") or {}).items()})

    def planes(self) -> tuple[dict, dict]:
        """The constraint planes' estimates [n, d] and their sigmas (model plane states: model_plane_shifts)."""
        lay = self.layout
        cs = [(c, pid) for c, pid in enumerate(lay.plane_ids) if pid not in self.model_planes]
        est = {pid: self.x[lay.plane(c)].tolist() for c, pid in cs}
        sig = {pid: np.sqrt(np.clip(np.diag(self.P[lay.plane(c), lay.plane(c)]), 0, None)).tolist()
               for c, pid in cs}
        return est, sig

    def model_plane_shifts(self) -> dict[str, list[float]]:
        """Model plane states: facade id -> [estimated d - model d (m), its sigma (m)] (as the graph's)."""
        lay = self.layout
        out = {}
        for pid, prior in self.model_planes.items():
            c = lay.plane_index(pid)
            j = lay.plane(c).start + 3
            out[pid] = [float(self.x[j] - prior[3]), float(np.sqrt(max(self.P[j, j], 0.0)))]
        return out


class IEKF:
    """The thesis IEKF (registry name `iekf`); settings from ctx.config (iekf, process, constraints)."""

    name = "iekf"

    def __init__(self, kernels: bool | None = None) -> None:
        """kernels: numba kernels (None: module default USE_KERNELS, if numba is importable): an epoch without
        constraint planes is one iekf_kernels.fixed_epoch call (gates, iterated update, posterior), otherwise
        the normal equations of the fixed planes are a kernel; compiled / loaded from the cache here, not inside
        the timed run()."""
        self.kernels = kernels
        if use_kernels(USE_KERNELS if kernels is None else kernels):
            _k.warm_up()

    def run(self, epochs: Sequence[Epoch], ctx: EstimationContext,
            progress: ProgressCallback | None = None) -> EstimationResult:
        """Filter the epochs in order; progress(1) is called after each epoch (tqdm.update style)."""
        K = len(epochs)
        times = np.empty(K)
        pos = np.empty((K, 3))
        eul = np.empty((K, 3))
        covs = np.empty((K, 6, 6))
        iters = np.zeros(K, dtype=int)
        npts = np.zeros(K, dtype=int)
        npl = np.zeros(K, dtype=int)
        active = np.zeros(K, dtype=bool)
        gated = np.zeros(K, dtype=int)
        pose_gated = np.zeros(K, dtype=int)
        rejected = np.zeros(K, dtype=int)
        plane_ids: list[frozenset[str]] = []
        ck = checkpoint_of(ctx)                  # epoch checkpoints (georef_fg.checkpoint); no-op object if none
        start = time.perf_counter() - ck.runtime_before_s
        run = _Run(ctx, self.kernels)
        out = {"times": times, "pos": pos, "eul": eul, "covs": covs, "iters": iters, "npts": npts, "npl": npl,
               "active": active, "gated": gated, "pose_gated": pose_gated, "rejected": rejected,
               "plane_ids": plane_ids}
        k0 = ck.restore(out)                     # resumed: outputs [0, k0) and the state after epoch k0
        if k0:
            run.set_state(ck.state)
        lay = run.layout
        for k, ep in enumerate(epochs):
            if k < k0:
                continue
            try:
                info = run.step(ep)
            except np.linalg.LinAlgError as e:
                raise EstimationError(f"update failed ({e})", "iekf", epoch=ep.index, variable="P") from None
            lay = run.layout
            x = run.x
            if not np.all(np.isfinite(x)):
                raise EstimationError("state is not finite (divergence)", "iekf", epoch=ep.index, variable="x")
            times[k] = ep.time_s
            pos[k] = x[lay.pos]
            eul[k] = x[lay.rot]
            covs[k] = run.P[lay.pose, lay.pose]
            iters[k], npts[k], npl[k] = info["iterations"], info["n_points"], info["n_planes"]
            active[k], gated[k], rejected[k] = info["active"], info["gated"], info["rejected"]
            pose_gated[k] = info["pose_gated"]
            plane_ids.append(info["plane_ids"])
            if ck.due(k + 1):
                ck.save(k + 1, out, run.get_state())
            if progress is not None:
                progress(1)
        runtime = time.perf_counter() - start - getattr(ck, "save_s", 0.0)   # checkpoint writes: not estimator time
        est, sig = run.planes()
        diagnostics = {
            "constraint_active": active,
            "constraint_planes": est,
            "constraint_plane_sigmas": sig,
            "constraint_init_epoch": dict(run.init_epoch),
            **({"model_plane_shifts": run.model_plane_shifts()} if run.model_planes else {}),
            "n_gated": gated,
            "n_pose_blocks_gated": pose_gated,
            "n_rejected": rejected,
        }
        log.debug("iekf: %d epochs, %.3f s, mean %.1f iterations", K, runtime, float(iters.mean()) if K else 0.0)
        return EstimationResult(
            name=self.name, times_s=times, positions=pos, euler_rad=eul, covariances=covs, n_points=npts,
            n_planes=npl, iterations=iters, runtime_s=runtime, complete=True, diagnostics=diagnostics,
            assigned_plane_ids=tuple(plane_ids))
