"""Per-epoch graph construction shared by the iSAM2 filter, the batch smoother and the fixed-lag smoother.

The builder turns (epoch, assignment) into new factors and new variable values; it never holds the accumulated
graph (iSAM2 must only ever get the new factors). Settings come from EstimationConfig:
process noise per epoch (dt = ctx.dt_s), initial sigmas, measurement sigmas, robust kernel, constraint facades.

Grouping of point residuals: with no robust kernel all points of an epoch on fixed planes (model facades and DTM
cells) form one factor (identical maths, least Python overhead); with a robust kernel one factor per (epoch,
facade), so the kernel acts per facade (LoD-2 generalisation offsets are per facade), and one per (epoch, DTM).
Each group is compressed to its sufficient statistics (<= 13 rows, factors.point_plane_group_factor; constraint
facades <= 4 rows, factors.coplanarity_group_factor): the same cost, gradient and Gauss-Newton Hessian.
"""
from __future__ import annotations

import logging
import re
import sys
from dataclasses import dataclass

import gtsam
import numpy as np

from georef_fg.conventions import FloatArray, Plane, Pose
from georef_fg.estimators.base import Assignment, Epoch, EstimationContext, EstimationResult
from georef_fg.estimators.graph import factors as fac
from georef_fg.estimators.graph.keys import PlaneKeys, V, X, key_name
from georef_fg.estimators.graph import factor_kernels as _fk
from georef_fg.estimators.graph.tangent import euler_from_matrix
from georef_fg.estimators.state import StateLayout, effective_dt, process_noise

log = logging.getLogger(__name__)

#: weak gauge prior of a new constraint plane around its first-epoch fit: normal (rad), distance (m) [choice]
PLANE_PRIOR_SIGMA_NORMAL_RAD = 0.1
PLANE_PRIOR_SIGMA_D_M = 1.0


def fit_plane(points_w: FloatArray, model_normal: FloatArray) -> Plane:
    """Plane through world points (first epoch of a constraint facade), normal oriented like the model's.

    Profile scanners give nearly collinear points in one epoch: then the normal is the model normal made
    orthogonal to the points' main direction (the fit cannot fix the rotation about that line).
    """
    P = np.asarray(points_w, dtype=float)
    m = np.asarray(model_normal, dtype=float)
    c = P.mean(axis=0)
    if len(P) >= 3:
        _, s, Vt = np.linalg.svd(P - c, full_matrices=False)
        if s[1] > 0.2 * s[0]:
            n = Vt[2]
        else:
            u = Vt[0]
            n = m - (m @ u) * u
    else:
        n = m
    n = n / np.linalg.norm(n)
    if n @ m < 0:
        n = -n
    return Plane(n, float(n @ c))


@dataclass(slots=True)
class EpochRecord:
    """What the estimators keep per epoch (besides the graph): for outputs and re-assignment."""

    time_s: float
    n_points: int
    n_planes: int
    plane_ids: frozenset[str]
    n_rejected: int


class GraphBuilder:
    """Factories for the factors of one run; holds the constraint-plane key map (facade id -> P(c))."""

    def __init__(self, ctx: EstimationContext, planes: PlaneKeys | None = None) -> None:
        cfg = ctx.config
        self.ctx = ctx
        self.dt = float(ctx.dt_s)
        self._process = cfg.process
        self._Q: dict[float, FloatArray] = {}
        self._motion_parts: dict[float, tuple] = {}
        self._F: dict[float, FloatArray] = {}
        self.Q = self.process_noise(self.dt)
        self.P0 = fac.initial_covariance(cfg.initial)
        self.kernel = cfg.graph.robust_kernel
        self.k = cfg.graph.robust_k
        self.use_pose = cfg.use_pose_information
        self.robust_pose = cfg.graph.robust_pose_prior
        self.constraint_ids = frozenset(cfg.constraints.facades)
        self.relation = cfg.constraints.relation
        self.reference_normal = None
        if self.relation != "vertical" and self.constraint_ids:
            ref = cfg.constraints.reference_facade
            if ref is None or ctx.model is None:
                raise ValueError(f"constraint relation {self.relation!r} needs constraints.reference_facade "
                                 "and the model")
            self.reference_normal = np.asarray(ctx.model.facade(ref).plane.n, dtype=float)
        self.planes = PlaneKeys() if planes is None else planes    # shared when a graph is rebuilt
        self._planes_in_graph: set[str] = set()
        self.sigma_model = cfg.measurement.sigma_ls_model_m

    # -- initial state ------------------------------------------------------------------------------------------
    def initial_values(self) -> tuple[gtsam.Pose3, FloatArray]:
        ini = self.ctx.initial
        v = np.concatenate([np.asarray(ini.velocity_mps, float), np.asarray(ini.angular_velocity_radps, float)])
        return fac.pose_from_euler(ini.pose.t, ini.pose.theta), v

    def prior_factors(self) -> gtsam.NonlinearFactorGraph:
        """Priors on X(0) (Euler-form, Sigma_xx,0 pose block) and V(0)."""
        ini = self.ctx.initial
        s = np.sqrt(np.diagonal(self.P0))
        g = gtsam.NonlinearFactorGraph()
        g.add(fac.euler_pose_prior_factor(X(0), ini.pose.t, ini.pose.theta, s[0:6]))
        g.add(fac.velocity_prior_factor(V(0), np.concatenate([ini.velocity_mps, ini.angular_velocity_radps]), s[6:12]))
        return g

    # -- motion -------------------------------------------------------------------------------------------------
    def process_noise(self, dt: float) -> FloatArray:
        """Sigma_ww (12,12) of one prediction over dt: the IEKF's (georef_fg.estimators.state.process_noise)."""
        Q = self._Q.get(dt)
        if Q is None:
            Q = self._Q[dt] = process_noise(StateLayout(), self._process, dt, self.dt)
        return Q

    def step_dt(self, t_prev: float, t_now: float) -> float:
        """Prediction interval: nominal dt unless the epoch stream has a gap (as the IEKF)."""
        return effective_dt(t_prev, t_now, self.dt)

    def motion_factor(self, k: int, dt: float | None = None) -> gtsam.CustomFactor:
        dt = self.dt if dt is None else dt
        parts = self._motion_parts.get(dt)
        if parts is None:
            parts = self._motion_parts[dt] = fac.constant_velocity_parts(dt, self.process_noise(dt))
        return fac.constant_velocity_factor(X(k - 1), V(k - 1), X(k), V(k), dt, self.process_noise(dt), parts)

    def predict(self, pose: gtsam.Pose3, vel: FloatArray, cov12_tangent: FloatArray | None,
                dt: float | None = None) -> tuple[gtsam.Pose3, FloatArray, FloatArray]:
        """x^- = F x, P^- = F P F^T + Q with P the joint (X, V) marginal mapped to [t, theta, v_t, v_theta];
        returns (pose^-, velocity^-, P^- (12,12) Euler)."""
        dt = self.dt if dt is None else dt
        t, th, J = _fk.pose_euler_jacobian(pose.matrix())
        v = np.asarray(vel, dtype=float)
        pose_p = fac.pose_from_euler(t + dt * v[0:3], th + dt * v[3:6])
        vel_p = v.copy()
        if cov12_tangent is None:
            return pose_p, vel_p, self.P0.copy()
        T = self._F.get(dt)
        if T is None:
            T = self._F[dt] = fac.transition_matrix(dt)
        T = T.copy()                                   # F J: the tangent -> Euler map, then the transition
        T[0:6, 0:6] = J
        Pp = T @ np.asarray(cov12_tangent, dtype=float) @ T.T + self.process_noise(dt)
        return pose_p, vel_p, 0.5 * (Pp + Pp.T)

    # -- measurements -------------------------------------------------------------------------------------------
    def is_constraint(self, plane_id: str, kind: str) -> bool:
        return kind == "constraint" or plane_id in self.constraint_ids

    def plane_keys_in_graph(self) -> list[int]:
        """Keys P(c) of every constraint-facade plane added to the graph so far (the IEKF keeps these states
        for the whole run, so a windowed backend must keep them too)."""
        return [self.planes.key(pid) for pid in sorted(self._planes_in_graph)]

    def epoch_factors(self, k: int, epoch: Epoch, asg: Assignment, pose_guess: gtsam.Pose3
                      ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """Factors of epoch k on X(k) (points, pose information) and on (X(k), P(c)) / P(c) for constraint
        facades; returns (factors, values of planes seen for the first time, initialised from pose_guess).

        Point groups are compressed to their sufficient statistics (factors.point_plane_group_factor,
        coplanarity_group_factor: the same cost, gradient and Hessian in <= 13 / 4 rows). Without a robust kernel
        all points on fixed planes (model facades and DTM cells) form one group; with one, each facade is a
        group and the epoch's DTM points another (the kernel acts per group)."""
        g = gtsam.NonlinearFactorGraph()
        new = gtsam.Values()
        xk = X(k)
        if asg.n_points:
            kinds = asg.plane_kind
            has_constraint = "constraint" in kinds or (
                bool(self.constraint_ids) and not self.constraint_ids.isdisjoint(asg.plane_ids))
            pidx = np.asarray(asg.plane_index)
            if self.kernel == "none" and not has_constraint:
                g.add(fac.point_plane_group_factor(xk, asg.points_b, asg.normals, asg.offsets, asg.sigma_m))
            else:
                groups = fac.group_rows(pidx, asg.n_planes)
                fixed_rows, dtm_rows = [], []
                for j, (pid, kind) in enumerate(zip(asg.plane_ids, kinds)):
                    rows = groups[j]
                    if rows.size == 0:
                        continue
                    if self.is_constraint(pid, kind):
                        self._constraint(g, new, xk, pid, asg, rows, pose_guess)
                    elif self.kernel == "none":
                        fixed_rows.append(rows)
                    elif kind == "dtm":
                        dtm_rows.append(rows)
                    else:
                        g.add(fac.point_plane_group_factor(xk, asg.points_b[rows], asg.normals[rows],
                                                           asg.offsets[rows], asg.sigma_m[rows], self.kernel,
                                                           self.k))
                for rows_list in (fixed_rows, dtm_rows):
                    if rows_list:
                        rows = np.concatenate(rows_list)
                        g.add(fac.point_plane_group_factor(xk, asg.points_b[rows], asg.normals[rows],
                                                           asg.offsets[rows], asg.sigma_m[rows], self.kernel,
                                                           self.k))
        po = epoch.pose_obs
        if po is not None and self.use_pose:
            s = np.array([po.sigma_position_m] * 3 + [po.sigma_orientation_rad] * 3)
            kernel = (self.kernel if self.kernel != "none" else "huber") if self.robust_pose else "none"
            g.add(fac.euler_pose_prior_factor(xk, po.t, po.theta, s, kernel, self.k))
        return g, new

    def _constraint(self, g, new, xk, pid, asg, rows, pose_guess) -> None:
        first = pid not in self._planes_in_graph
        self._planes_in_graph.add(pid)
        kp = self.planes.key(pid)
        pb = asg.points_b[rows]
        g.add(fac.coplanarity_group_factor(xk, kp, pb, asg.sigma_m[rows], self.kernel, self.k))
        if first:
            R, t = pose_guess.rotation().matrix(), pose_guess.translation()
            plane = fit_plane(pb @ R.T + t, asg.normals[rows[0]])
            new.insert(kp, fac.plane_value(plane))
            g.add(fac.plane_prior_factor(kp, plane, PLANE_PRIOR_SIGMA_NORMAL_RAD, PLANE_PRIOR_SIGMA_D_M))
            g.add(fac.plane_relation_factor(kp, self.relation, self.reference_normal))


# -- outputs ------------------------------------------------------------------------------------------------------

def _t_theta(pose: gtsam.Pose3) -> tuple[FloatArray, FloatArray]:
    return np.asarray(pose.translation(), dtype=float), np.array(euler_from_matrix(pose.rotation().matrix()))


def pose_and_cov(pose: gtsam.Pose3, cov_tangent: FloatArray | None) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Pose3 + tangent marginal -> (t (3,), theta (3,), 6x6 covariance [t, theta]); NaN covariance if None."""
    t, th, J = _fk.pose_euler_jacobian(pose.matrix())
    if cov_tangent is None:
        return t, th, np.full((6, 6), np.nan)
    C = J @ np.asarray(cov_tangent, dtype=float) @ J.T           # tangent.tangent_cov_to_euler
    return t, th, 0.5 * (C + C.T)


def make_result(name: str, records: list[EpochRecord], t: list, th: list, cov: list, iterations: list,
                runtime_s: float, complete: bool, diagnostics: dict) -> EstimationResult:
    K = len(t)
    recs = records[:K]
    return EstimationResult(
        name=name,
        times_s=np.array([r.time_s for r in recs], dtype=float),
        positions=np.array(t, dtype=float).reshape(K, 3),
        euler_rad=np.array(th, dtype=float).reshape(K, 3),
        covariances=np.array(cov, dtype=float).reshape(K, 6, 6),
        n_points=np.array([r.n_points for r in recs], dtype=int),
        n_planes=np.array([r.n_planes for r in recs], dtype=int),
        iterations=np.array(iterations[:K], dtype=int),
        runtime_s=float(runtime_s),
        complete=complete,
        diagnostics=diagnostics,
        assigned_plane_ids=tuple(r.plane_ids for r in recs),
    )


_KEY_RE = re.compile(r"variable (\d+)")


def describe_gtsam_error(exc: BaseException) -> str | None:
    """The variable named in a GTSAM exception message ('near variable 8646911284551352320'), as 'x12'."""
    m = _KEY_RE.search(str(exc))
    if m is None:
        return None
    try:
        return key_name(int(m.group(1)))
    except Exception:  # noqa: BLE001 - a malformed key in a message must not hide the original error
        return m.group(1)


#: relinearisation threshold of the Pose3 translation part, as a multiple of the rotation threshold (m per rad).
#: The Jacobians of the point, pose-prior and motion factors w.r.t. the Pose3 tangent depend on R only
#: (d(R p + t) = R(-[p]x omega + v)); translation deltas matter only through the coupling of omega and v in
#: Pose3 Exp (error <= |omega| |v| / 2 <= 10 thr^2 m). V enters the motion factor linearly: never relinearised.
TRANSLATION_RELINEARIZE_FACTOR = 20.0
_NEVER = 1e12


def relinearize_thresholds(threshold: float) -> gtsam.ISAM2ThresholdMap:
    """Per-type thresholds: X [rotation `threshold` rad, translation 20 x threshold m], V never,
    P (plane normal rad, distance m) `threshold`."""
    m = gtsam.ISAM2ThresholdMap()
    m.insert(("x", np.array([threshold] * 3 + [TRANSLATION_RELINEARIZE_FACTOR * threshold] * 3)))
    m.insert(("v", np.full(6, _NEVER)))
    m.insert(("p", np.full(3, threshold)))
    return m


def needs_relinearization(linpoint: gtsam.Pose3, estimate: gtsam.Pose3, threshold: float) -> bool:
    """Would iSAM2 relinearise this pose (its delta above the per-type thresholds)?"""
    d = np.abs(linpoint.localCoordinates(estimate))
    return bool(np.max(d[0:3]) > threshold or np.max(d[3:6]) > TRANSLATION_RELINEARIZE_FACTOR * threshold)


def isam2_params(graph_cfg) -> gtsam.ISAM2Params:
    """ISAM2Params from GraphConfig (relinearize threshold per type, skip, factorisation)."""
    p = gtsam.ISAM2Params()
    p.setRelinearizeThreshold(relinearize_thresholds(float(graph_cfg.relinearize_threshold)))
    p.relinearizeSkip = int(graph_cfg.relinearize_skip)
    p.setFactorization(graph_cfg.factorization)
    return p


def state_change(a: gtsam.Pose3, b: gtsam.Pose3) -> float:
    """max |change| of [t (m), theta (rad)] between two poses."""
    ta, tha = _t_theta(a)
    tb, thb = _t_theta(b)
    dth = (thb - tha + np.pi) % (2 * np.pi) - np.pi
    return float(max(np.max(np.abs(tb - ta)), np.max(np.abs(dth))))


#: recently seen per-epoch plane-id sets (bounded): consecutive epochs mostly see the same planes, so their records
#: share one frozenset of interned ids instead of each holding its own (~3.9 -> ~0.3 KB per epoch on the canyon:
#: the fixed-lag smoother's memory on long runs; frozensets are immutable, so sharing is safe)
_PLANE_SETS: dict[frozenset, frozenset] = {}
_PLANE_SETS_MAX = 256


def canonical_plane_ids(ids) -> frozenset[str]:
    """frozenset(ids), the same object as an equal set seen recently (ids interned)."""
    fs = frozenset(map(sys.intern, ids))
    c = _PLANE_SETS.get(fs)
    if c is not None:
        return c
    if len(_PLANE_SETS) >= _PLANE_SETS_MAX:
        _PLANE_SETS.pop(next(iter(_PLANE_SETS)), None)
    _PLANE_SETS[fs] = fs
    return fs


def record_of(epoch: Epoch, asg: Assignment) -> EpochRecord:
    return EpochRecord(float(epoch.time_s), asg.n_points, asg.n_planes, canonical_plane_ids(asg.plane_ids),
                       int(asg.n_rejected))


def pose_of(p: gtsam.Pose3) -> Pose:
    t, th = _t_theta(p)
    return Pose(t, th)


