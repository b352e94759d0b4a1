"""The iSAM2 filter (registry name ``isam2``): the thesis IEKF expressed as an incremental factor graph.

Per epoch k (METHOD.md section 6):
1. predict X(k), V(k) with the constant-velocity model from the current estimate of X(k-1), V(k-1) and
   propagate their joint marginal (iSAM2 jointMarginalCovariance, mapped to [t, theta, v_t, v_theta]):
   P^- = F P F^T + Sigma_ww;
2. assign the epoch's points with the predicted pose and the pose block of P^-;
3. add only the new factors (motion, points, pose information, constraint planes) and the new variables;
   ``update()``; then extra ``update()`` calls (relinearisation steps, like the IEKF's iterations) until the newest
   pose changes by less than graph.tolerance (m, rad), at most graph.max_extra_updates; count the updates;
4. the newest pose's estimate and marginal (Pose3 tangent -> [t, theta Euler]) are the filtered solution.
At the end the same iSAM2 holds the smoothed solution, returned in diagnostics["smoothed"] ("isam2-smoothed").
A GTSAM failure ends the run: the result holds the epochs done, complete=False, diagnostics["error"] the
EstimationError text (epoch and variable).
"""
from __future__ import annotations

import logging
import time
from typing import Sequence

import gtsam
import numpy as np

from georef_fg.errors import EstimationError
from georef_fg.estimators.base import Epoch, EstimationContext, EstimationResult, ProgressCallback
from georef_fg.estimators.graph.builder import (EpochRecord, GraphBuilder, describe_gtsam_error, isam2_params,
                                                needs_relinearization,
                                                make_result, pose_and_cov, pose_of, record_of, state_change)
from georef_fg.estimators.graph.keys import V, X, key_name

log = logging.getLogger(__name__)


def _cov(isam, key) -> np.ndarray:
    return np.asarray(isam.marginalCovariance(key))


class ISAM2Filter:
    """iSAM2 filter; settings from ctx.config.graph (relinearisation, extra updates, tolerance, robust kernel)."""

    name = "isam2"

    def __init__(self) -> None:
        self.isam: gtsam.ISAM2 | None = None     # kept after run() (tests, the smoother)
        self.builder: GraphBuilder | None = None
        self.assignments: list = []               # per epoch Assignment (the smoother starts from them)

    def run(self, epochs: Sequence[Epoch], ctx: EstimationContext,
            progress: ProgressCallback | None = None) -> EstimationResult:
        t_start = time.perf_counter()
        gcfg = ctx.config.graph
        b = self.builder = GraphBuilder(ctx)
        isam = self.isam = gtsam.ISAM2(isam2_params(gcfg))
        self.assignments = []
        records: list[EpochRecord] = []
        ts, ths, covs, iters, n_rej, upd_s = [], [], [], [], [], []
        error: EstimationError | None = None
        pose_prev = vel_prev = None
        thr = float(gcfg.relinearize_threshold)
        frozen = gtsam.KeyList()
        stage, ep = "start", None
        for k, ep in enumerate(epochs):
            try:
                stage = "prediction"
                if k == 0:
                    pose_p, vel_p = b.initial_values()
                    P_pred = b.P0
                    g = b.prior_factors()
                else:
                    cov12 = isam.jointMarginalCovariance([X(k - 1), V(k - 1)]).fullMatrix()
                    pose_p, vel_p, P_pred = b.predict(pose_prev, vel_prev, cov12)
                    g = gtsam.NonlinearFactorGraph()
                    g.add(b.motion_factor(k))
                stage = "assignment"
                asg = ctx.assigner.assign(ep.points_b, pose_of(pose_p), P_pred[0:6, 0:6])
                ge, new_planes = b.epoch_factors(k, ep, asg, pose_p)
                g.push_back(ge)
                vals = gtsam.Values()
                vals.insert(X(k), pose_p)
                vals.insert(V(k), vel_p)
                vals.insert(new_planes)
                stage = "update"
                tu = time.perf_counter()
                isam.update(g, vals, [], None, frozen)
                est = isam.calculateEstimatePose3(X(k))
                n_upd = 1
                lin = pose_p
                # IEKF-like iterations: relinearise the newest pose while its correction is not converged;
                # an update without relinearisation would change nothing, so it is skipped
                while (n_upd <= gcfg.max_extra_updates and state_change(lin, est) >= gcfg.tolerance
                       and needs_relinearization(lin, est, thr)):
                    isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], None, frozen)
                    n_upd += 1
                    lin = est                      # X(k) was relinearised at the previous estimate
                    est = isam.calculateEstimatePose3(X(k))
                upd_s.append(time.perf_counter() - tu)
                stage = "marginal"
                t, th, C = pose_and_cov(est, _cov(isam, X(k)))
                vel_prev = isam.calculateEstimateVector(V(k))
                pose_prev = est
                frozen.push_back(X(k))             # from now on held at its filtered linearisation point
                frozen.push_back(V(k))
            except (RuntimeError, IndexError) as exc:  # gtsam exceptions (IndeterminantLinearSystemException, ...)
                var = describe_gtsam_error(exc) or key_name(X(k - 1) if stage == "prediction" else X(k))
                error = EstimationError(f"iSAM2 {stage} failed at epoch {ep.index} (variable {var}): {exc}",
                                        source=self.name, epoch=ep.index, variable=var)
                log.warning("%s", error)
                break
            records.append(record_of(ep, asg))
            self.assignments.append(asg)
            ts.append(t)
            ths.append(th)
            covs.append(C)
            iters.append(n_upd)
            n_rej.append(asg.n_rejected)
            if progress is not None:
                progress(1)
        K = len(ts)
        complete = error is None and K == len(epochs)
        diagnostics: dict = {"n_rejected": np.array(n_rej, dtype=int), "update_s": np.array(upd_s)}
        if error is not None:
            diagnostics["error"] = str(error)
        runtime = time.perf_counter() - t_start
        if K:
            try:
                diagnostics["smoothed"] = self.smoothed(records, runtime, complete)
            except (RuntimeError, IndexError) as exc:
                log.warning("isam2: smoothed solution unavailable: %s", exc)
        return make_result(self.name, records, ts, ths, covs, iters, runtime, complete, diagnostics)

    def smoothed(self, records: list[EpochRecord], runtime_s: float, complete: bool,
                 covariances: bool = True) -> EstimationResult:
        """The trajectory the iSAM2 holds now (all epochs, smoothed), with marginals from gtsam.Marginals."""
        isam = self.isam
        est = isam.calculateBestEstimate()
        K = len(records)
        marg = gtsam.Marginals(isam.getFactorsUnsafe(), est) if covariances else None
        ts, ths, covs = [], [], []
        for k in range(K):
            p = est.atPose3(X(k))
            t, th, C = pose_and_cov(p, np.asarray(marg.marginalCovariance(X(k))) if marg is not None else None)
            ts.append(t)
            ths.append(th)
            covs.append(C)
        return make_result("isam2-smoothed", records, ts, ths, covs, [1] * K, runtime_s, complete, {})
