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
import math
import re
import sys
from array import array
from collections.abc import Iterable, Iterator, Sequence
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
    """What the estimators keep per epoch (besides the graph): for outputs and re-assignment. The incremental
    loops keep them in an :class:`EpochRecords` (compact columns), which gives them back as EpochRecords."""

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
        self._state_gate_off = not cfg.assignment.max_state_gate_m
        self.kernel = cfg.graph.robust_kernel
        self.k = cfg.graph.robust_k
        self.use_pose = cfg.use_pose_information
        self.robust_pose = cfg.graph.robust_pose_prior
        self.constraint_ids = frozenset(cfg.constraints.facades)
        self.relation = cfg.constraints.relation
        self.reference_normal = None
        if self.relation in ("parallel", "orthogonal") and self.constraint_ids:
            ref = cfg.constraints.reference_facade
            if ref is None or ctx.model is None:
                raise ValueError(f"constraint relation {self.relation!r} needs constraints.reference_facade "
                                 "and the model")
            self.reference_normal = np.asarray(ctx.model.facade(ref).plane.n, dtype=float)
        self.planes = PlaneKeys() if planes is None else planes    # shared when a graph is rebuilt
        self._planes_in_graph: set[str] = set()
        self.sigma_model = cfg.measurement.sigma_ls_model_m
        # LoD-2 model planes as variables with a prior at the model plane (graph.model_plane_sigma_m; None: fixed)
        self.model_plane_sigma_m = cfg.graph.model_plane_sigma_m
        self.model_plane_sigma_normal_rad = math.radians(cfg.graph.model_plane_sigma_normal_deg)
        self.model_planes = self.model_plane_sigma_m is not None
        self.model_plane_priors: dict[str, Plane] = self.planes.model_priors   # id -> model plane (the prior)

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

    def state_position_cov(self, pose: "gtsam.Pose3 | FloatArray | None", cov12_tangent: FloatArray | None
                           ) -> FloatArray | None:
        """World position covariance (3,3) m^2 of the state before the prediction (the previous epoch's
        marginal; Sigma_xx,0 at the first epoch, pose None), for the assignment's raised gate cap
        (objectspace.assignment, "Gate cap"); None when that feature is off. pose: gtsam.Pose3 or its (4,4)
        matrix (converted only when the feature is on)."""
        if self._state_gate_off:
            return None
        if pose is None or cov12_tangent is None:
            return self.P0[0:3, 0:3].copy()
        M = pose.matrix() if hasattr(pose, "matrix") else pose
        J = _fk.pose_euler_jacobian(np.asarray(M, dtype=float))[2]
        return (J @ np.asarray(cov12_tangent, dtype=float)[0:6, 0:6] @ J.T)[0:3, 0:3]

    # -- measurements -------------------------------------------------------------------------------------------
    def is_constraint(self, plane_id: str, kind: str) -> bool:
        return kind == "constraint" or plane_id in self.constraint_ids

    def has_plane_variables(self, asg: Assignment) -> bool:
        """Whether any plane of the assignment is (or may be) a plane variable: model planes are variables,
        or a constraint facade is configured or marked in it."""
        return self.model_planes or "constraint" in asg.plane_kind or (
            bool(self.constraint_ids) and not self.constraint_ids.isdisjoint(asg.plane_ids))

    def is_plane_variable(self, plane_id: str, kind: str) -> bool:
        """A plane variable in the graph: a constraint facade, or (graph.model_plane_sigma_m) a model facade;
        the rest (DTM cells; model facades without the option) are fixed planes."""
        return self.is_constraint(plane_id, kind) or (self.model_planes and kind == "model")

    def plane_keys_in_graph(self) -> list[int]:
        """Keys P(c) of every plane variable added to the graph so far, constraint facades and model planes
        (the IEKF keeps constraint-plane states for the whole run, so a windowed backend keeps them too)."""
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
            pidx = np.asarray(asg.plane_index)
            if self.kernel == "none" and not self.has_plane_variables(asg):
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
                    elif self.model_planes and kind == "model":
                        self._model_plane(g, new, xk, pid, asg, rows)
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

    def _coplanarity(self, g, xk, pid, asg, rows) -> tuple[int, bool]:
        """The coplanarity factor of the rows' points with the plane variable P(pid) on (X(k), P); returns
        (its key, whether the plane is new to this graph: then the caller adds its value and priors)."""
        first = pid not in self._planes_in_graph
        self._planes_in_graph.add(pid)
        kp = self.planes.key(pid)
        g.add(fac.coplanarity_group_factor(xk, kp, asg.points_b[rows], asg.sigma_m[rows], self.kernel, self.k))
        return kp, first

    def _constraint(self, g, new, xk, pid, asg, rows, pose_guess) -> None:
        kp, first = self._coplanarity(g, xk, pid, asg, rows)
        if first:
            R, t = pose_guess.rotation().matrix(), pose_guess.translation()
            plane = fit_plane(asg.points_b[rows] @ R.T + t, asg.normals[rows[0]])
            new.insert(kp, fac.plane_value(plane))
            g.add(fac.plane_prior_factor(kp, plane, PLANE_PRIOR_SIGMA_NORMAL_RAD, PLANE_PRIOR_SIGMA_D_M))
            if self.relation != "none":                  # none: the unit normal only (OrientedPlane3)
                g.add(fac.plane_relation_factor(kp, self.relation, self.reference_normal))

    def _model_plane(self, g, new, xk, pid, asg, rows) -> None:
        """A model facade as a plane variable: its points' coplanarity factor on (X(k), P(f)) and, the first time,
        the variable at the model plane with the prior N(model plane, sigma_normal^2 (2), sigma_m^2) -- the
        LoD-2 model's accuracy; no relation factor (true walls lean)."""
        kp, first = self._coplanarity(g, xk, pid, asg, rows)
        if first:
            plane = self.model_plane_priors.get(pid)
            if plane is None:
                plane = self.model_plane_priors[pid] = Plane(np.asarray(asg.normals[rows[0]], dtype=float),
                                                             float(asg.offsets[rows[0]]))
            new.insert(kp, fac.plane_value(plane))
            g.add(fac.plane_prior_factor(kp, plane, self.model_plane_sigma_normal_rad, self.model_plane_sigma_m))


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


def make_result(name: str, records: Sequence[EpochRecord], t, th, cov, iterations: Sequence[int],
                runtime_s: float, complete: bool, diagnostics: dict) -> EstimationResult:
    """The EstimationResult of the first K = len(t) epochs: t, th (K,3) and cov (K,6,6) as arrays or per-epoch
    lists; records an EpochRecords (its columns, no per-epoch objects) or a list of EpochRecord. The plane-id
    sets become a :class:`PlaneIdSets` (int codes, not one frozenset per epoch)."""
    K = len(t)
    if isinstance(records, EpochRecords):
        cols = records.columns(K)
        times, n_points, n_planes = cols["time_s"], cols["n_points"], cols["n_planes"]
        plane_ids = records.plane_id_sets(K)
    else:
        recs = records[:K]
        times = np.array([r.time_s for r in recs], dtype=float)
        n_points = np.array([r.n_points for r in recs], dtype=int)
        n_planes = np.array([r.n_planes for r in recs], dtype=int)
        plane_ids = PlaneIdSets.from_sets(r.plane_ids for r in recs)
    return EstimationResult(
        name=name,
        times_s=np.asarray(times, dtype=float).reshape(K),
        positions=np.array(t, dtype=float).reshape(K, 3),
        euler_rad=np.array(th, dtype=float).reshape(K, 3),
        covariances=np.array(cov, dtype=float).reshape(K, 6, 6),
        n_points=np.asarray(n_points, dtype=int).reshape(K),
        n_planes=np.asarray(n_planes, dtype=int).reshape(K),
        iterations=np.array(iterations[:K], dtype=int),
        runtime_s=float(runtime_s),
        complete=complete,
        diagnostics=diagnostics,
        assigned_plane_ids=plane_ids,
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


# -- compact per-epoch outputs --------------------------------------------------------------------------------------
# The incremental loops (iSAM2 filter, fixed-lag smoother) keep per epoch a record (time, counts, plane ids) and
# one or two estimates (t, theta, 6x6 covariance). As Python objects that is ~3.9 KB per epoch on the canyon
# (a frozenset of ~50 plane ids, ~2 KB, is rarely shared: the DTM cells change every epoch; six small numpy
# arrays and their tuples), the fixed-lag smoother's whole memory growth on the 24 820-epoch canyon. Stored as
# below: 8 float64 + 4 int64 per record and estimate row plus 4 bytes per assigned plane id (~0.6 KB per epoch).

#: rows per chunk of the per-epoch stores: memory grows chunk by chunk with the epochs done (no reallocation
#: copies; a chunk is calloc'ed, so its pages become resident only as rows are written)
OUTPUT_CHUNK_EPOCHS = 1024


class _Chunked:
    """Rows of fixed-shape numpy columns, allocated OUTPUT_CHUNK_EPOCHS rows at a time; rows are 0..len-1."""

    def __init__(self, spec: dict[str, tuple[tuple[int, ...], str]], chunk: int | None = None) -> None:
        chunk = OUTPUT_CHUNK_EPOCHS if chunk is None else chunk
        if int(chunk) < 1:
            raise ValueError("chunk must be >= 1")
        self._spec = spec
        self._chunk = int(chunk)
        self._chunks: list[dict[str, np.ndarray] | None] = []
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def _row(self, k: int, create: bool = False) -> tuple[dict[str, np.ndarray], int]:
        if k < 0:
            raise IndexError(f"row {k} < 0")
        c, i = divmod(k, self._chunk)
        if c >= len(self._chunks):
            if not create:
                raise IndexError(f"row {k} not written (rows 0..{self._n - 1})")
            while len(self._chunks) <= c:
                self._chunks.append({name: np.zeros((self._chunk, *shape), dtype=dt)
                                     for name, (shape, dt) in self._spec.items()})
        ch = self._chunks[c]
        if ch is None:
            raise IndexError(f"row {k} was released (release_below)")
        return ch, i

    def _index(self, k) -> int:
        k = int(k)
        if k < 0:
            k += self._n
        if not 0 <= k < self._n:
            raise IndexError(f"index {k} out of range (0..{self._n - 1})")
        return k

    def columns(self, n: int | None = None) -> dict[str, np.ndarray]:
        """Each column's first n rows (default all) as one contiguous array (a copy)."""
        n = self._n if n is None else min(int(n), self._n)
        out = {}
        for name, (shape, dt) in self._spec.items():
            a = np.empty((n, *shape), dtype=dt)
            for c in range(-(-n // self._chunk)):
                lo, hi = c * self._chunk, min((c + 1) * self._chunk, n)
                ch = self._chunks[c]
                if ch is None:
                    raise IndexError(f"rows {lo}..{hi - 1} were released (release_below)")
                a[lo:hi] = ch[name][:hi - lo]
            out[name] = a
        return out

    def release_below(self, k: int) -> None:
        """Free the chunks whose rows are all < k; reading them afterwards raises IndexError."""
        for c in range(min(int(k) // self._chunk, len(self._chunks))):
            self._chunks[c] = None

    @property
    def nbytes(self) -> int:
        """Bytes of the rows held (written and not released); the chunks are calloc'ed, so the rest of the last
        chunk is not resident until written (allocated_nbytes counts it)."""
        row = sum(np.dtype(dt).itemsize * int(np.prod(shape)) for shape, dt in self._spec.values())
        held = sum(max(0, min(self._chunk, self._n - c * self._chunk))
                   for c, ch in enumerate(self._chunks) if ch is not None)
        return held * row

    @property
    def allocated_nbytes(self) -> int:
        return sum(a.nbytes for ch in self._chunks if ch is not None for a in ch.values())


class PoseEstimates(_Chunked):
    """Per-epoch estimates (t (3,), theta (3,), 6x6 covariance [t, theta]), the loops' `filtered` (a list:
    append, iteration in epoch order) and `leaving` (a dict by epoch: [k] = ..., k in, setdefault) outputs,
    stored as chunked float64 columns. [k] returns copies (t, theta, cov); a row never set raises KeyError."""

    def __init__(self, chunk: int | None = None) -> None:
        super().__init__({"t": ((3,), "f8"), "theta": ((3,), "f8"), "cov": ((6, 6), "f8"), "set": ((), "?")},
                         chunk)

    def __setitem__(self, k: int, value) -> None:
        t, th, C = value
        k = int(k)
        ch, i = self._row(k, create=True)
        ch["t"][i], ch["theta"][i], ch["cov"][i], ch["set"][i] = t, th, C, True
        self._n = max(self._n, k + 1)

    def append(self, value) -> None:
        self[self._n] = value

    def __contains__(self, k) -> bool:
        try:
            ch, i = self._row(int(k))
        except (IndexError, TypeError, ValueError):
            return False
        return bool(ch["set"][i])

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[j] for j in range(*k.indices(self._n))]
        ch, i = self._row(self._index(k))
        if not ch["set"][i]:
            raise KeyError(int(k))
        return ch["t"][i].copy(), ch["theta"][i].copy(), ch["cov"][i].copy()

    def setdefault(self, k: int, value):
        if k not in self:
            self[k] = value
        return self[k]

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        for k in range(self._n):
            yield self[k]

    def missing(self, n: int | None = None) -> np.ndarray:
        """Indices < n (default len) of rows never set (released rows count as set)."""
        n = self._n if n is None else int(n)
        out = []
        for k in range(n):
            c, i = divmod(k, self._chunk)
            if c >= len(self._chunks) or (self._chunks[c] is not None and not self._chunks[c]["set"][i]):
                out.append(k)
        return np.array(out, dtype=int)

    def arrays(self, n: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t (n,3), theta (n,3), cov (n,6,6)) of the first n rows (default all); every row must be set."""
        n = self._n if n is None else int(n)
        if n > self._n or not (cols := self.columns(n))["set"].all():
            raise KeyError(f"estimates missing for epochs {self.missing(n)[:10].tolist()}")
        return cols["t"], cols["theta"], cols["cov"]


class EpochRecords(_Chunked):
    """The run's EpochRecords (a list: append, len, [k] -> EpochRecord, iteration, slices as lists), stored as
    chunked columns; plane ids as int32 codes into the run's vocabulary (each distinct id once)."""

    def __init__(self, chunk: int | None = None) -> None:
        super().__init__({"time_s": ((), "f8"), "n_points": ((), "i8"), "n_planes": ((), "i8"),
                          "n_rejected": ((), "i8"), "ids_end": ((), "i8")}, chunk)
        self._vocab: list[str] = []
        self._code: dict[str, int] = {}
        self._codes = array("i")

    def _code_of(self, pid: str) -> int:
        c = self._code.get(pid)
        if c is None:
            c = self._code[pid] = len(self._vocab)
            self._vocab.append(sys.intern(pid))
        return c

    def append(self, rec: EpochRecord) -> None:
        self._codes.extend(sorted(map(self._code_of, rec.plane_ids)))
        ch, i = self._row(self._n, create=True)
        ch["time_s"][i], ch["n_points"][i], ch["n_planes"][i] = rec.time_s, rec.n_points, rec.n_planes
        ch["n_rejected"][i], ch["ids_end"][i] = rec.n_rejected, len(self._codes)
        self._n += 1

    def _ids_end(self, k: int) -> int:
        if k < 0:
            return 0
        ch, i = self._row(k)
        return int(ch["ids_end"][i])

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[j] for j in range(*k.indices(self._n))]
        k = self._index(k)
        ch, i = self._row(k)
        v = self._vocab
        ids = frozenset([v[c] for c in self._codes[self._ids_end(k - 1):int(ch["ids_end"][i])]])
        return EpochRecord(float(ch["time_s"][i]), int(ch["n_points"][i]), int(ch["n_planes"][i]), ids,
                           int(ch["n_rejected"][i]))

    def __iter__(self) -> Iterator[EpochRecord]:
        for k in range(self._n):
            yield self[k]

    def column(self, name: str, n: int | None = None) -> np.ndarray:
        """One column (time_s, n_points, n_planes, n_rejected) of the first n records (default all)."""
        return self.columns(n)[name]

    def plane_id_sets(self, n: int | None = None) -> "PlaneIdSets":
        """The first n records' plane-id sets (default all), a PlaneIdSets (its own copy of the codes)."""
        n = self._n if n is None else min(int(n), self._n)
        ends = self.columns(n)["ids_end"]
        end = int(ends[-1]) if n else 0
        return PlaneIdSets(tuple(self._vocab), np.array(self._codes[:end], dtype=np.int32), ends)

    @property
    def nbytes(self) -> int:
        return (super().nbytes + self._codes.itemsize * len(self._codes)
                + sum(sys.getsizeof(x) for x in self._vocab) + sys.getsizeof(self._code))


class PlaneIdSets(Sequence):
    """Per-epoch sets of assigned plane ids (EstimationResult.assigned_plane_ids), compact: int32 codes into a
    vocabulary of the distinct ids, epoch k's codes ending at ends[k]. Reads like the tuple of frozensets it
    stands for: len, [k] -> frozenset[str], iteration, == with any sequence of sets, pickling; union() gives all
    ids without making the per-epoch sets."""

    def __init__(self, vocab: Sequence[str], codes: np.ndarray, ends: np.ndarray) -> None:
        self._vocab = tuple(vocab)
        self._codes = np.asarray(codes, dtype=np.int32).reshape(-1)
        self._ends = np.asarray(ends, dtype=np.int64).reshape(-1)
        if self._ends.size and (int(self._ends[-1]) != self._codes.size or np.any(np.diff(self._ends) < 0)
                                or self._ends[0] < 0):
            raise ValueError("PlaneIdSets: ends must be non-decreasing and end at len(codes)")

    @classmethod
    def from_sets(cls, sets: Iterable[Iterable[str]]) -> "PlaneIdSets":
        code: dict[str, int] = {}
        codes: list[int] = []
        ends: list[int] = []
        for s in sets:
            codes.extend(sorted(code.setdefault(sys.intern(p), len(code)) for p in s))
            ends.append(len(codes))
        return cls(tuple(code), np.array(codes, dtype=np.int32), np.array(ends, dtype=np.int64))

    def __len__(self) -> int:
        return int(self._ends.size)

    def _set(self, k: int) -> frozenset[str]:
        lo = int(self._ends[k - 1]) if k else 0
        v = self._vocab
        return frozenset([v[c] for c in self._codes[lo:int(self._ends[k])].tolist()])

    def __getitem__(self, k):
        if isinstance(k, slice):
            return PlaneIdSets.from_sets(self._set(j) for j in range(*k.indices(len(self))))
        k = int(k)
        if k < 0:
            k += len(self)
        if not 0 <= k < len(self):
            raise IndexError(f"index {k} out of range (0..{len(self) - 1})")
        return self._set(k)

    def __iter__(self) -> Iterator[frozenset[str]]:
        v, codes, lo = self._vocab, self._codes.tolist(), 0
        for hi in self._ends.tolist():
            yield frozenset([v[c] for c in codes[lo:hi]])
            lo = hi

    def union(self) -> frozenset[str]:
        """Every id assigned in some epoch."""
        return frozenset(self._vocab[c] for c in np.unique(self._codes).tolist())

    def __eq__(self, other) -> bool:
        if not isinstance(other, Sequence) or isinstance(other, (str, bytes)):
            return NotImplemented
        return len(self) == len(other) and all(a == b for a, b in zip(self, other))

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"PlaneIdSets({len(self)} epochs, {len(self._vocab)} distinct ids)"

    @property
    def nbytes(self) -> int:
        return self._codes.nbytes + self._ends.nbytes + sum(sys.getsizeof(x) for x in self._vocab)


def pose_of(p: gtsam.Pose3) -> Pose:
    t, th = _t_theta(p)
    return Pose(t, th)


