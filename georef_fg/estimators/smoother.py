"""The batch smoother (registry name ``smoother``): the whole graph, batch optimisation, re-assignment.

1. Run the iSAM2 filter (georef_fg.estimators.isam2_filter) for the initial trajectory and the assignments.
2. Optimise the whole graph (all epochs' factors) from the filtered states: Gauss-Newton steps while they
   decrease the error, Levenberg-Marquardt if one does not (georef_fg.estimators.graph.batch.optimize; gtsam's
   optimizer objects were measured ~6x slower per iteration on graphs of Python CustomFactors).
3. Re-assign every epoch with its smoothed pose and marginal covariance; if the share of points whose plane
   changed is >= graph.smoother_assignment_change, rebuild the graph with the new assignment and re-optimise
   (at most graph.smoother_max_rounds rounds).
4. Marginal covariances of all poses (gtsam.Marginals), Pose3 tangent -> [t, theta Euler].
``iterations`` per epoch = the number of optimisation rounds; diagnostics: assignment change per round.
"""
from __future__ import annotations

import logging
import time
from typing import Sequence

import gtsam
import numpy as np

from georef_fg.errors import EstimationError
from georef_fg.estimators.base import Assignment, Epoch, EstimationContext, EstimationResult, ProgressCallback
from georef_fg.estimators.graph.batch import optimize, trajectory_result
from georef_fg.estimators.graph.builder import GraphBuilder, describe_gtsam_error, pose_of, record_of
from georef_fg.estimators.graph.keys import X
from georef_fg.estimators.graph.tangent import tangent_cov_to_euler
from georef_fg.estimators.isam2_filter import ISAM2Filter

log = logging.getLogger(__name__)


def _rows(points: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(points, dtype=float)
    return a.view(np.dtype((np.void, a.dtype.itemsize * 3))).ravel()


def assignment_change(old: Assignment, new: Assignment) -> tuple[int, int]:
    """(points whose plane changed, was added or dropped; points assigned before) between two assignments."""
    po = dict(zip(_rows(old.points_b).tolist(), (old.plane_ids[i] for i in old.plane_index)))
    pn = dict(zip(_rows(new.points_b).tolist(), (new.plane_ids[i] for i in new.plane_index)))
    changed = sum(1 for key, pid in po.items() if pn.get(key) != pid) + sum(1 for key in pn if key not in po)
    return changed, len(po)


def build_graph(epochs: Sequence[Epoch], ctx: EstimationContext, assignments: Sequence[Assignment],
                values: gtsam.Values, builder_planes) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The whole graph for given assignments; new plane variables initialised from `values`' poses."""
    b = GraphBuilder(ctx, builder_planes)
    g = b.prior_factors()
    vals = gtsam.Values(values)
    for k, (ep, asg) in enumerate(zip(epochs, assignments)):
        if k > 0:
            g.add(b.motion_factor(k, b.step_dt(epochs[k - 1].time_s, ep.time_s)))
        ge, new = b.epoch_factors(k, ep, asg, values.atPose3(X(k)))
        g.push_back(ge)
        for key in new.keys():
            if not vals.exists(key):
                vals.insert(key, new.atOrientedPlane3(key))
    return g, vals


class BatchSmoother:
    """Batch optimisation over all epochs, started from the iSAM2 filter, with re-assignment rounds."""

    name = "smoother"

    def run(self, epochs: Sequence[Epoch], ctx: EstimationContext,
            progress: ProgressCallback | None = None) -> EstimationResult:
        t0 = time.perf_counter()
        gcfg = ctx.config.graph
        filt = ISAM2Filter(smoothed=False)
        fres = filt.run(epochs, ctx, progress)
        r = filt.run_data
        K = len(r.records)
        diagnostics: dict = {"filter_runtime_s": fres.runtime_s}
        if "error" in fres.diagnostics:
            diagnostics["error"] = fres.diagnostics["error"]
        complete = fres.complete
        if K == 0:
            return fres.__class__(**{**fres.__dict__, "name": self.name, "diagnostics": diagnostics})
        eps = list(epochs)[:K]
        graph, values, assignments = r.graph, r.values, list(r.assignments)
        changes: list[float] = []
        rounds = 0
        try:
            values = optimize(graph, values)
            rounds = 1
            while rounds < gcfg.smoother_max_rounds:
                marg = gtsam.Marginals(graph, values)
                new_asg, n_changed, n_total = [], 0, 0
                for k, ep in enumerate(eps):
                    p = values.atPose3(X(k))
                    cov = tangent_cov_to_euler(np.asarray(marg.marginalCovariance(X(k))), p.rotation().matrix())
                    a = ctx.assigner.assign(ep.points_b, pose_of(p), cov)
                    c, n = assignment_change(assignments[k], a)
                    n_changed += c
                    n_total += n
                    new_asg.append(a)
                change = n_changed / max(n_total, 1)
                changes.append(change)
                if change < gcfg.smoother_assignment_change:
                    break
                assignments = new_asg
                graph, values = build_graph(eps, ctx, assignments, values, r.builder.planes)
                values = optimize(graph, values)
                rounds += 1
            records = [record_of(ep, a) for ep, a in zip(eps, assignments)]
            diagnostics["assignment_change"] = np.array(changes)
            diagnostics["rounds"] = rounds
            res = trajectory_result(self.name, graph, values, records, time.perf_counter() - t0, complete,
                                    iterations=[rounds] * K, diagnostics=diagnostics)
        except (RuntimeError, IndexError) as exc:
            var = describe_gtsam_error(exc)
            err = EstimationError(f"smoother: optimisation failed (round {rounds + 1}, variable {var}): {exc}",
                                  source=self.name, variable=var)
            log.warning("%s", err)
            diagnostics["error"] = str(err)
            res = fres.__class__(**{**fres.__dict__, "name": self.name, "complete": False,
                                    "diagnostics": diagnostics})
        return res
