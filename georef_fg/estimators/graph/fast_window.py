"""The iSAM2 filter's window loop fused into numba kernels (graph.filter_kernels): no gtsam object per epoch.

The same filter as graph.incremental.run_incremental with backend "window" (the reference; tests compare both to
1e-9 m): per epoch predict (filter_kernels.predict), assign (the shared assigner), reduce the point group to its
Gram matrix (filter_kernels.gram13) and run the update with its extra updates (filter_kernels.window_epoch:
the same factors - prior on the previous state, constant-velocity motion, Euler pose priors, velocity prior,
point group - the same relinearisation and iteration rules, the same dense elimination). Used where every
factor is one of those: no robust kernel (graph.robust_kernel "none", no robust pose prior) and no constraint
facades (:func:`applies`); otherwise the filter runs the reference loop.

The factor graph and the filtered values of the run (IncrementalRun.graph / .values, for the batch smoother and
the tests) are made from the kept assignments and predictions only when asked for (:class:`FastRun`): the same
factors in the same order as the reference loop builds them (GraphBuilder).
"""
from __future__ import annotations

import logging
import time
from typing import Sequence

import gtsam
import numpy as np

from georef_fg.conventions import Pose
from georef_fg.errors import EstimationError
from georef_fg.estimators.base import Epoch, EstimationContext, ProgressCallback, assign_with_cap, state_gate_cap
from georef_fg.estimators.graph import filter_kernels as _k
from georef_fg.estimators.graph.builder import (TRANSLATION_RELINEARIZE_FACTOR, GraphBuilder, record_of)
from georef_fg.estimators.graph.factor_kernels import PIVOT_TOLERANCE, pose_euler_jacobian
from georef_fg.estimators.graph.incremental import IncrementalRun
from georef_fg.estimators.graph.keys import V, X, key_name
from georef_fg.estimators.innovation_gate import gate_epoch

log = logging.getLogger(__name__)

_warm = False


def warm_up() -> None:
    """Compile (or load from numba's cache) the loop's kernels once per process."""
    global _warm
    if not _warm:
        _k.warm_up()
        _warm = True


def applies(ctx: EstimationContext) -> bool:
    """Whether the fused loop has every factor the configuration can make (see the module docstring)."""
    cfg = ctx.config
    return (cfg.graph.robust_kernel == "none" and not cfg.graph.robust_pose_prior
            and not cfg.constraints.facades and cfg.graph.model_plane_sigma_m is None)


class _WindowState:
    """The window after the run (IncrementalRun.backend): the newest state and its joint covariance."""

    isam = None
    fls = None

    def __init__(self) -> None:
        self.k = -1
        self.M = np.eye(4)
        self.v = np.zeros(6)
        self.C = np.full((12, 12), np.nan)

    def pose(self, key: int) -> gtsam.Pose3:
        self._check(key, X(self.k))
        return gtsam.Pose3(self.M)

    def vector(self, key: int) -> np.ndarray:
        self._check(key, V(self.k))
        return self.v.copy()

    def estimate(self) -> gtsam.Values:
        out = gtsam.Values()
        if self.k >= 0:
            out.insert(X(self.k), gtsam.Pose3(self.M))
            out.insert(V(self.k), self.v.copy())
        return out

    def marginal(self, key: int) -> np.ndarray:
        if key == X(self.k):
            return self.C[0:6, 0:6].copy()
        self._check(key, V(self.k))
        return self.C[6:12, 6:12].copy()

    def joint(self, keys: list[int]) -> np.ndarray:
        if [int(k) for k in keys] != [X(self.k), V(self.k)]:
            raise IndexError(f"the window holds only {key_name(X(self.k))}, {key_name(V(self.k))}")
        return self.C.copy()

    def _check(self, key: int, want: int) -> None:
        if int(key) != want:
            raise IndexError(f"variable {key_name(int(key))} is not in the window")


class FastRun(IncrementalRun):
    """IncrementalRun whose graph and values are built on first access (module docstring)."""

    def __init__(self, **kw) -> None:
        self._graph_cache: gtsam.NonlinearFactorGraph | None = None
        self._values_cache: gtsam.Values | None = None
        self._recipe: dict | None = None
        super().__init__(**kw)

    @property
    def graph(self) -> gtsam.NonlinearFactorGraph | None:      # type: ignore[override]
        if self._graph_cache is None and self._recipe is not None:
            self._graph_cache = self._build_graph()
        return self._graph_cache

    @graph.setter
    def graph(self, g) -> None:
        self._graph_cache = g

    @property
    def values(self) -> gtsam.Values | None:                   # type: ignore[override]
        if self._values_cache is None and self._recipe is not None:
            rc = self._recipe
            vals = gtsam.Values()
            for k in range(len(self.records)):
                vals.insert(X(k), gtsam.Pose3(rc["est"][k]))
                vals.insert(V(k), rc["vel"][k].copy())
            self._values_cache = vals
        return self._values_cache

    @values.setter
    def values(self, v) -> None:
        self._values_cache = v

    def kept_factors(self) -> bool:
        return self._recipe is not None or (self._graph_cache is not None and self._values_cache is not None)

    def _build_graph(self) -> gtsam.NonlinearFactorGraph:
        """The factors of the reference loop, in its order: per epoch the priors (k = 0) or the motion factor,
        then GraphBuilder.epoch_factors at the predicted pose."""
        rc = self._recipe
        b = GraphBuilder(self.builder.ctx, self.builder.planes)
        g = gtsam.NonlinearFactorGraph()
        for k in range(len(self.records)):
            if k == 0:
                g.push_back(b.prior_factors())
            else:
                g.add(b.motion_factor(k, rc["dt"][k]))
            ge, _ = b.epoch_factors(k, rc["epochs"][k], self.assignments[k], gtsam.Pose3(rc["pred"][k]))
            g.push_back(ge)
        return g


class _Indeterminant(RuntimeError):
    """A zero pivot: the text of gtsam's IndeterminantLinearSystemException (incremental._indeterminant)."""

    def __init__(self, key: int) -> None:
        super().__init__(f"Indeterminant linear system detected near variable {int(key)} ({key_name(key)}): "
                         "the system is not positive definite")
        self.key = int(key)


def _var_of(bad: int, p: int, k: int) -> int:
    """The key of the zero pivot's variable (window_epoch order: X(k-1), V(k-1), X(k), V(k))."""
    if p and bad < 6:
        return X(k - 1)
    if p and bad < 12:
        return V(k - 1)
    return X(k) if bad - p < 6 else V(k)


def run_window(epochs: Sequence[Epoch], ctx: EstimationContext, name: str,
               progress: ProgressCallback | None = None, keep_factors: bool = True) -> FastRun:
    """The fused window loop (module docstring); the outputs of run_incremental(backend="window")."""
    t_start = time.perf_counter()
    warm_up()
    gcfg = ctx.config.graph
    b = GraphBuilder(ctx)
    state = _WindowState()
    out = FastRun(backend=state, builder=b)
    thr = float(gcfg.relinearize_threshold)
    thr_t = TRANSLATION_RELINEARIZE_FACTOR * thr
    tol = float(gcfg.tolerance)
    max_extra, skip = int(gcfg.max_extra_updates), int(gcfg.relinearize_skip)
    n_updates = 0
    P0 = b.P0
    d0 = np.diagonal(P0)
    ini = ctx.initial
    x0_t = np.asarray(ini.pose.t, dtype=float).reshape(1, 3)
    x0_th = np.asarray(ini.pose.theta, dtype=float).reshape(1, 3)
    x0_w = (1.0 / np.sqrt(d0[0:6]) ** 2).reshape(1, 6)
    v0_obs = np.concatenate([ini.velocity_mps, ini.angular_velocity_radps]).astype(float)
    v0_w = 1.0 / np.sqrt(d0[6:12]) ** 2
    use_pose = bool(b.use_pose)
    no_pt, no_w = np.zeros((0, 3)), np.zeros((0, 6))
    empty_G = np.zeros((13, 13))
    Ap, bp = np.zeros((12, 12)), np.zeros(12)
    M0, v0 = np.eye(4), np.zeros(6)                 # linearisation point of the previous state
    est, vel, C = np.eye(4), np.zeros(6), None      # its estimate and joint covariance
    q_cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
    recipe: dict = {"est": [], "vel": [], "pred": [], "dt": [], "epochs": []}
    assigner = ctx.assigner
    gate_k = ctx.config.graph.innovation_gate_k
    pose_rule = ctx.config.graph.pose_gate
    gated: list[int] = []
    n_gated = 0
    t_prev = 0.0
    stage = "start"
    for k, ep in enumerate(epochs):
        tk = float(ep.time_s)
        try:
            stage = "prediction"
            if k == 0:
                pose_p, vp = b.initial_values()
                Mp = np.ascontiguousarray(pose_p.matrix())
                vp = np.ascontiguousarray(vp, dtype=float)
                P_pred = P0
                th_p = pose_euler_jacobian(Mp)[1]
                dt, Q, Wq = b.dt, P0, np.eye(12)
                p = 0
            else:
                dt = b.step_dt(t_prev, tk)
                qw = q_cache.get(dt)
                if qw is None:
                    Q = np.ascontiguousarray(b.process_noise(dt), dtype=float)
                    if np.count_nonzero(Q - np.diag(np.diagonal(Q))) == 0:
                        Wq = np.diag(1.0 / np.diagonal(Q))
                    else:
                        Wq = np.linalg.inv(Q)
                        Wq = 0.5 * (Wq + Wq.T)
                    qw = q_cache[dt] = (Q, np.ascontiguousarray(Wq))
                Q, Wq = qw
                Mp, P_pred, th_p = _k.predict(est, vel, C, dt, Q)
                vp = vel.copy()
                p = 12
            stage = "assignment"
            cap = state_gate_cap(assigner, b.state_position_cov(est, C))   # C is None at k = 0: Sigma_xx,0
            pp = Pose(Mp[0:3, 3].copy(), th_p)
            asg = assign_with_cap(assigner, ep.points_b, pp, P_pred[0:6, 0:6], cap)
            if gate_k is not None:
                asg, ep, n_gated = gate_epoch(asg, ep, pp, P_pred[0:6, 0:6], gate_k, use_pose, pose_rule)
            kinds = asg.plane_kind
            if "constraint" in kinds:
                raise EstimationError("the fused iSAM2 window loop got a constraint facade (graph.fast_window"
                                      ".applies must exclude it)", source=name, epoch=ep.index)
            if asg.n_points:
                G = _k.gram13(np.ascontiguousarray(asg.points_b, dtype=float),
                              np.ascontiguousarray(asg.normals, dtype=float),
                              np.ascontiguousarray(asg.offsets, dtype=float),
                              np.ascontiguousarray(asg.sigma_m, dtype=float))
            else:
                G = empty_G
            po = ep.pose_obs
            if po is not None and use_pose:
                w = np.array([po.sigma_position_m] * 3 + [po.sigma_orientation_rad] * 3, dtype=float)
                w = (1.0 / w ** 2).reshape(1, 6)
                pt = np.asarray(po.t, dtype=float).reshape(1, 3)
                pth = np.asarray(po.theta, dtype=float).reshape(1, 3)
                if k == 0:
                    pt, pth, w = np.vstack([x0_t, pt]), np.vstack([x0_th, pth]), np.vstack([x0_w, w])
            elif k == 0:
                pt, pth, w = x0_t, x0_th, x0_w
            else:
                pt, pth, w = no_pt, no_pt, no_w
            stage = "update"
            Mk, est_k, vel_k, C_k, Am, bm, n_upd, n_updates, bad = _k.window_epoch(
                p, Ap, bp, M0, v0, Mp, vp, float(dt), Wq, G, asg.n_points > 0, pt, pth, w, v0_obs, v0_w, k == 0,
                thr, thr_t, tol, max_extra, skip, n_updates, PIVOT_TOLERANCE)
            if bad >= 0:                                  # the reference loop's gtsam error, same text
                key = _var_of(int(bad), p, k)
                raise _Indeterminant(key)
            stage = "marginal"
            t, th, Ce = _k.output_pose(est_k, C_k)
        except EstimationError as exc:
            out.error = exc
            log.warning("%s", exc)
            break
        except (RuntimeError, IndexError, ValueError, np.linalg.LinAlgError) as exc:
            key = exc.key if isinstance(exc, _Indeterminant) else (X(k - 1) if stage == "prediction" and k
                                                                    else X(k))
            var = key_name(key)
            out.error = EstimationError(f"{stage} failed at epoch {ep.index} (variable {var}): {str(exc).strip()}",
                                        source=name, epoch=ep.index, variable=var)
            log.warning("%s", out.error)
            break
        M0, v0, Ap, bp = Mk, vp, Am, bm
        est, vel, C = est_k, vel_k, C_k
        t_prev = tk
        out.records.append(record_of(ep, asg))
        if keep_factors:
            out.assignments.append(asg)
            recipe["est"].append(est_k)
            recipe["vel"].append(vel_k)
            recipe["pred"].append(Mp)
            recipe["dt"].append(dt)
            recipe["epochs"].append(ep)
        out.filtered.append((t, th, Ce))
        out.iterations.append(int(n_upd))
        gated.append(n_gated)
        if progress is not None:
            progress(1)
    state.k = len(out.records) - 1
    if state.k >= 0:
        state.M, state.v, state.C = est, vel, C
    if keep_factors:
        out._recipe = recipe
    out.gated = gated
    out.downweighted = np.asarray(gated, dtype=int).reshape(-1)      # no robust kernels here: the gate's drops
    out.runtime_s = time.perf_counter() - t_start
    return out
