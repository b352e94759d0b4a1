"""The incremental epoch loop shared by the iSAM2 filter and the fixed-lag smoother.

Per epoch k: predict X(k), V(k) with the constant-velocity model and propagate the joint marginal of
(X(k-1), V(k-1)) (P^- = F P F^T + Sigma_ww, in [t, theta, v_t, v_theta]); assign the points with the predicted
pose and the pose block of P^-; add ONLY the new factors and variables; update; then extra updates while the
newest pose is not converged (IEKF-like iterations, see :func:`_iterate`).

Two backends (ECOSYSTEM.md: iSAM2 update cost grows on long chains):
- ``lag_s=None``: one gtsam.ISAM2 over the whole history; past poses are held at their filtered linearisation
  point (noRelinKeys, as the IEKF never revisits them) and the iSAM2 holds the full smoothed solution at the end;
- ``lag_s`` given: gtsam.IncrementalFixedLagSmoother; variables older than the lag are marginalised (their
  linearisation frozen in the marginal, as in the IEKF); constant cost and memory per epoch. With lag < dt
  this is the pure filter: only the newest epoch's variables are kept.
"""
from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Sequence

import gtsam
import numpy as np

from georef_fg.errors import EstimationError
from georef_fg.estimators.base import Assignment, Epoch, EstimationContext, ProgressCallback
from georef_fg.estimators.graph.builder import (EpochRecord, GraphBuilder, describe_gtsam_error, isam2_params,
                                                needs_relinearization, pose_and_cov, pose_of, record_of,
                                                state_change)
from georef_fg.estimators.graph.keys import V, X, key_name
from georef_fg.estimators.graph.robust_weights import IncrementalCounter

log = logging.getLogger(__name__)


class _Backend:
    """Uniform access to ISAM2 (full history) or IncrementalFixedLagSmoother."""

    def __init__(self, params: gtsam.ISAM2Params, lag_s: float | None) -> None:
        self.lag_s = lag_s
        if lag_s is None:
            self.isam = gtsam.ISAM2(params)
            self.fls = None
            self.frozen = gtsam.KeyList()
        else:
            params.findUnusedFactorSlots = True           # reuse the slots of marginalised factors
            self.fls = gtsam.IncrementalFixedLagSmoother(float(lag_s), params)
            self.isam = None

    def update(self, g: gtsam.NonlinearFactorGraph | None = None, values: gtsam.Values | None = None,
               stamps: dict[int, float] | None = None) -> None:
        g = gtsam.NonlinearFactorGraph() if g is None else g
        values = gtsam.Values() if values is None else values
        if self.fls is None:
            self.isam.update(g, values, [], None, self.frozen)
        else:
            self.fls.update(g, values, stamps or {})

    def freeze(self, *keys: int) -> None:
        if self.fls is None:
            for k in keys:
                self.frozen.push_back(k)

    def _solver(self) -> gtsam.ISAM2:
        return self.isam if self.fls is None else self.fls.getISAM2()

    def pose(self, key: int) -> gtsam.Pose3:
        return (self.isam if self.fls is None else self.fls).calculateEstimatePose3(key)

    def vector(self, key: int) -> np.ndarray:
        return (self.isam if self.fls is None else self.fls).calculateEstimateVector(key)

    def marginal(self, key: int) -> np.ndarray:
        return np.asarray((self.isam if self.fls is None else self.fls).marginalCovariance(key))

    def joint(self, keys: list[int]) -> np.ndarray:
        return self._solver().jointMarginalCovariance(keys).fullMatrix()


@dataclass
class IncrementalRun:
    """Outputs of the loop; per-epoch lists of length K (epochs done)."""

    records: list[EpochRecord] = field(default_factory=list)
    assignments: list[Assignment] = field(default_factory=list)
    filtered: list[tuple] = field(default_factory=list)      # (t, theta, cov) newest after its update
    iterations: list[int] = field(default_factory=list)
    leaving: dict[int, tuple] = field(default_factory=dict)  # k -> (t, theta, cov) when leaving the lag window
    error: EstimationError | None = None
    runtime_s: float = 0.0
    backend: _Backend | None = None
    builder: GraphBuilder | None = None
    graph: gtsam.NonlinearFactorGraph | None = None          # all factors (keep_factors=True)
    values: gtsam.Values | None = None                       # filtered X, V and the planes' first values
    downweighted: np.ndarray | None = None                   # (K,) robust factors down-weighted at the output
                                                             # estimate per epoch (graph.robust_weights)


def _iterate(be: _Backend, k: int, lin: gtsam.Pose3, gcfg) -> tuple[gtsam.Pose3, int]:
    """Extra updates while the newest pose's correction is >= tolerance and iSAM2 would relinearise it
    (an update without relinearisation changes nothing, so it is not made). Returns (estimate, updates)."""
    est = be.pose(X(k))
    n_upd = 1
    thr = float(gcfg.relinearize_threshold)
    while (n_upd <= gcfg.max_extra_updates and state_change(lin, est) >= gcfg.tolerance
           and needs_relinearization(lin, est, thr)):
        be.update()
        n_upd += 1
        lin = est                      # X(k) was relinearised at the previous estimate
        est = be.pose(X(k))
    return est, n_upd


def run_incremental(epochs: Sequence[Epoch], ctx: EstimationContext, lag_s: float | None, name: str,
                    progress: ProgressCallback | None = None, keep_factors: bool = False,
                    record_leaving: bool = False) -> IncrementalRun:
    """The loop; keep_factors also collects every factor, the filtered values and the assignments (for a batch
    pass); without it the memory per epoch is a small record and the outputs (constant for the fixed lag)."""
    t_start = time.perf_counter()
    gcfg = ctx.config.graph
    b = GraphBuilder(ctx)
    be = _Backend(isam2_params(gcfg), lag_s)
    out = IncrementalRun(backend=be, builder=b)
    dw = IncrementalCounter(gcfg)                  # n_downweighted per epoch; a no-op without robust kernels

    def planes() -> gtsam.Values:
        return (be.isam if be.fls is None else be.fls).calculateEstimate()
    if keep_factors:
        out.graph, out.values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    window: deque[tuple[int, float]] = deque()
    pose_prev = vel_prev = None
    t_prev = 0.0
    stage = "start"
    for k, ep in enumerate(epochs):
        tk = float(ep.time_s)
        try:
            stage = "prediction"
            if k == 0:
                pose_p, vel_p = b.initial_values()
                P_pred = b.P0
                g = b.prior_factors()
            else:
                dt = b.step_dt(t_prev, tk)
                cov12 = be.joint([X(k - 1), V(k - 1)])
                pose_p, vel_p, P_pred = b.predict(pose_prev, vel_prev, cov12, dt)
                g = gtsam.NonlinearFactorGraph()
                g.add(b.motion_factor(k, dt))
            stage = "assignment"
            asg = ctx.assigner.assign(ep.points_b, pose_of(pose_p), P_pred[0:6, 0:6])
            ge, new_planes = b.epoch_factors(k, ep, asg, pose_p)
            g.push_back(ge)
            vals = gtsam.Values()
            vals.insert(X(k), pose_p)
            vals.insert(V(k), vel_p)
            vals.insert(new_planes)
            stamps = None
            if lag_s is not None:
                stage = "marginalisation"
                while window and window[0][1] < tk - lag_s:      # these leave the window in this update
                    j, _ = window.popleft()
                    if record_leaving:
                        out.leaving[j] = pose_and_cov(be.pose(X(j)), be.marginal(X(j)))
                        dw.evaluate(j, be.pose(X(j)), planes)
                stamps = {X(k): tk, V(k): tk}
                for kp in b.plane_keys_in_graph():                  # plane states stay for the whole run,
                    stamps[kp] = tk                                 # as in the IEKF (also while unobserved)
            stage = "update"
            be.update(g, vals, stamps)
            est, n_upd = _iterate(be, k, pose_p, gcfg)
            dw.add(k, ge)
            if not record_leaving:
                dw.evaluate(k, est, planes)
            stage = "marginal"
            t, th, C = pose_and_cov(est, be.marginal(X(k)))
            vel_prev = be.vector(V(k))
            pose_prev = est
            be.freeze(X(k), V(k))
        except (RuntimeError, IndexError) as exc:   # gtsam: IndeterminantLinearSystemException, missing keys
            var = describe_gtsam_error(exc) or key_name(X(k - 1) if stage == "prediction" else X(k))
            out.error = EstimationError(f"{stage} failed at epoch {ep.index} (variable {var}): {str(exc).strip()}",
                                        source=name, epoch=ep.index, variable=var)
            log.warning("%s", out.error)
            break
        window.append((k, tk))
        t_prev = tk
        if keep_factors:
            out.graph.push_back(g)
            out.values.insert(X(k), est)
            out.values.insert(V(k), vel_prev)
            out.values.insert(new_planes)
        out.records.append(record_of(ep, asg))
        if keep_factors:                                   # (the smoother re-assigns from these)
            out.assignments.append(asg)
        out.filtered.append((t, th, C))
        out.iterations.append(n_upd)
        if progress is not None:
            progress(1)
    if lag_s is not None and record_leaving and out.error is None:
        for j, _ in window:                                       # the final window's estimates
            out.leaving[j] = pose_and_cov(be.pose(X(j)), be.marginal(X(j)))
            dw.evaluate(j, be.pose(X(j)), planes)
    out.downweighted = dw.result(len(out.records))
    out.runtime_s = time.perf_counter() - t_start
    return out
