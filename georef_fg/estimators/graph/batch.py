"""Batch optimisation of a whole graph (Gauss-Newton / Levenberg-Marquardt) and per-pose marginals."""
from __future__ import annotations

import gtsam
import numpy as np

from georef_fg.estimators.graph.builder import EpochRecord, make_result, pose_and_cov
from georef_fg.estimators.graph.keys import X
from georef_fg.estimators.base import EstimationResult


def optimize(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, max_iterations: int = 50,
             rel_tol: float = 1e-10) -> gtsam.Values:
    """Gauss-Newton steps (linearize + multifrontal solve) while they decrease the error, then
    Levenberg-Marquardt from there if a step failed to decrease it (raises gtsam's RuntimeError on an
    indeterminate system).

    Measured: gtsam's optimizer objects spend ~0.8 s per iteration on a 500-epoch graph of Python CustomFactors
    where linearize + solve take 0.12 s, so the plain steps come first.
    """
    values = gtsam.Values(initial)
    err = graph.error(values)
    for _ in range(int(max_iterations)):
        delta = graph.linearize(values).optimize()
        cand = values.retract(delta)
        e_new = graph.error(cand)
        if not np.isfinite(e_new) or e_new > err * (1.0 + 1e-12):
            return _levenberg_marquardt(graph, values, max_iterations, rel_tol)
        values = cand
        converged = err - e_new <= rel_tol * max(err, 1e-300)
        err = e_new
        if converged:
            break
    return values


def _levenberg_marquardt(graph, initial, max_iterations, rel_tol) -> gtsam.Values:
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(int(max_iterations))
    p.setRelativeErrorTol(rel_tol)
    p.setAbsoluteErrorTol(1e-12)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, p).optimize()


def trajectory_result(name: str, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                      records: list[EpochRecord], runtime_s: float, complete: bool, iterations=None,
                      diagnostics: dict | None = None, covariances: bool = True) -> EstimationResult:
    """Poses X(0..K-1) of `values` with their marginals from gtsam.Marginals(graph, values)."""
    K = len(records)
    marg = gtsam.Marginals(graph, values) if covariances else None
    ts, ths, covs = [], [], []
    for k in range(K):
        p = values.atPose3(X(k))
        t, th, C = pose_and_cov(p, np.asarray(marg.marginalCovariance(X(k))) if marg is not None else None)
        ts.append(t)
        ths.append(th)
        covs.append(C)
    its = [1] * K if iterations is None else list(iterations)
    return make_result(name, records, ts, ths, covs, its, runtime_s, complete, diagnostics or {})
