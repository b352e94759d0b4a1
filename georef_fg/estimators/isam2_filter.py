"""The iSAM2 filter (registry name ``isam2``): the thesis IEKF expressed as an incremental factor graph.

Per epoch (georef_fg.estimators.graph.incremental): predict X(k), V(k) and the covariance (joint marginal of the
previous state through F, plus Sigma_ww), assign, add only the new factors, update, extra updates while the newest
pose is not converged (counted in ``iterations``); the newest pose's estimate and marginal (Pose3 tangent ->
[t, theta Euler]) are the filtered solution.

Backend (graph.incremental): by default the "window" filter - the previous and the newest state are the variables,
all older information is one marginal factor on the previous state (explicit marginalisation; the previous state
held at its filtered linearisation point, the IEKF's information flow; iSAM2's relinearisation rules) - constant
cost per epoch. Without robust kernels and constraint facades (the common case) the window runs as the fused
numba loop of graph.fast_window (no gtsam object per epoch; the same numbers as the gtsam-based loop of
graph.incremental to ~1e-12 m, which runs otherwise and with ``fused=False``); its factor graph is made only when
asked for (IncrementalRun.graph). ``ISAM2Filter(full_history=True)`` keeps every epoch in one gtsam.ISAM2 (past
poses held at their filtered linearisation point, the same filtered states): its update cost grows with the
chain (ECOSYSTEM.md). ``backend="ifls"``: gtsam.IncrementalFixedLagSmoother with a lag of 1.5 epoch intervals (the
previous state is marginalised one epoch after the motion factor linked it to the new one).

diagnostics["smoothed"] ("isam2-smoothed"): the full-history iSAM2's own solution (calculateBestEstimate) or,
by default, the whole graph the filter built, optimised once from the filtered states (the batch smoother's
first round, smoother.solve_filter_run: vectorised Gauss-Newton with a Levenberg-Marquardt fallback, marginals
from the last linearisation's Bayes tree) - same factors, same assignment, no re-assignment.
A GTSAM failure ends the run early: the epochs done, complete=False, diagnostics["error"] the EstimationError
text (epoch and variable).
"""
from __future__ import annotations

import logging
import time
from typing import Sequence

import numpy as np

from georef_fg._numba import use_kernels
from georef_fg.estimators.base import Epoch, EstimationContext, EstimationResult, ProgressCallback
from georef_fg.estimators.graph import fast_window
from georef_fg.estimators.graph.batch import optimize, trajectory_result
from georef_fg.estimators.graph.builder import make_result
from georef_fg.estimators.graph.incremental import FullISAM2, IncrementalRun, run_incremental
from georef_fg.estimators.graph.keys import X
from georef_fg.estimators.graph.plane_output import constraint_plane_diagnostics, incremental_plane_diagnostics
from georef_fg.estimators.graph.robust_weights import count_graph

log = logging.getLogger(__name__)

#: the "window" backend runs the fused numba loop (graph.fast_window) when the configuration allows it (no
#: robust kernel, no constraint facades) and numba is importable; False: the gtsam-based reference loop
#: (graph.incremental) always
FUSED_WINDOW = True

#: lag of the "ifls" / "lag" backends in epoch intervals: the previous state stays while the new epoch is iterated
#: (marginalising it in the same update breaks the iterations; measured against the Kalman filter)
FILTER_LAG_EPOCHS = 1.5


class ISAM2Filter:
    """iSAM2 filter; settings from ctx.config.graph (relinearisation, extra updates, tolerance, robust kernel)."""

    name = "isam2"

    def __init__(self, full_history: bool = False, smoothed: bool = True, backend: str | None = None,
                 fused: bool | None = None) -> None:
        self.full_history = full_history
        self.backend = backend or ("isam2" if full_history else "window")   # graph.incremental.BACKENDS
        self.want_smoothed = smoothed
        # "window": the fused loop (graph.fast_window) where it applies; False: always the reference loop
        self.fused = (FUSED_WINDOW and use_kernels(None)) if fused is None else bool(fused)
        if self.fused and self.backend == "window" and use_kernels(None):
            fast_window.warm_up()           # JIT compile / cache load here, not inside the timed run()
        self.final_relinearizations = 3
        self.run_data: IncrementalRun | None = None   # kept after run() (tests, the batch smoother)

    def run(self, epochs: Sequence[Epoch], ctx: EstimationContext,
            progress: ProgressCallback | None = None) -> EstimationResult:
        lag = FILTER_LAG_EPOCHS * float(ctx.dt_s) if self.backend in ("lag", "ifls") else None
        if self.backend == "window" and self.fused and fast_window.applies(ctx):
            r = self.run_data = fast_window.run_window(epochs, ctx, self.name, progress, keep_factors=True)
        else:
            r = self.run_data = run_incremental(epochs, ctx, lag, self.name, progress,
                                                keep_factors=self.backend != "isam2", backend=self.backend)
        K = len(r.filtered)
        complete = r.error is None and K == len(epochs)
        diagnostics: dict = {"n_rejected": np.array([x.n_rejected for x in r.records], dtype=int),
                             "n_downweighted": r.downweighted}
        if r.error is not None:
            diagnostics["error"] = str(r.error)
        diagnostics.update(incremental_plane_diagnostics(r))      # constraint-facade planes (if any)
        if K and self.want_smoothed:
            t0 = time.perf_counter()
            try:
                diagnostics["smoothed"] = self.smoothed(r, complete, epochs, ctx)
            except (RuntimeError, IndexError) as exc:
                log.warning("isam2: smoothed solution unavailable: %s", exc)
            diagnostics["smoothing_s"] = time.perf_counter() - t0
        t, th, C = zip(*r.filtered) if K else ((), (), ())
        return make_result(self.name, r.records, list(t), list(th), list(C), r.iterations, r.runtime_s, complete,
                           diagnostics)

    def smoothed(self, r: IncrementalRun, complete: bool, epochs: Sequence[Epoch] | None = None,
                 ctx: EstimationContext | None = None) -> EstimationResult:
        """The smoothed trajectory of the graph the filter built (see the module docstring)."""
        if isinstance(r.backend, FullISAM2):
            isam = r.backend.isam
            for _ in range(max(1, self.final_relinearizations)):   # release the filter's frozen linearisation
                isam.update()
            est = isam.calculateBestEstimate()
            return trajectory_result("isam2-smoothed", isam.getFactorsUnsafe(), est, r.records, r.runtime_s,
                                     complete, diagnostics=self._counts(isam.getFactorsUnsafe(), est, r))
        if epochs is not None and ctx is not None:
            from georef_fg.estimators.smoother import solve_filter_run   # (smoother imports this module)

            sol, _ = solve_filter_run(r, epochs, ctx)      # the batch smoother's vectorised first round
            K = len(r.records)
            # (the fused loop's graph is made only on request: not needed here, no robust factors to count)
            graph = None if isinstance(r, fast_window.FastRun) else r.graph
            return trajectory_result("isam2-smoothed", graph, sol.values, r.records, r.runtime_s, complete,
                                     diagnostics=self._counts(graph, sol.values, r),
                                     marginals=[sol.marginal(X(k)) for k in range(K)])
        values = optimize(r.graph, r.values)
        return trajectory_result("isam2-smoothed", r.graph, values, r.records, r.runtime_s, complete,
                                 diagnostics=self._counts(r.graph, values, r))

    @staticmethod
    def _counts(graph, values, r: IncrementalRun) -> dict:
        """Per-epoch diagnostics of the smoothed solution: assignment rejections, down-weighted factors."""
        K = len(r.records)
        return {"n_rejected": np.array([x.n_rejected for x in r.records], dtype=int),
                "n_downweighted": count_graph(graph, values, K, r.builder.ctx.config.graph),
                **constraint_plane_diagnostics(r.builder.planes, values, None, r.builder.model_plane_priors)}   # planes without sigmas
