"""The fixed-lag smoother (registry name ``fixed-lag``): iSAM2 fixed-lag smoothing, lag graph.fixed_lag_s.

Backend (graph.incremental): "lag", gtsam.ISAM2 with the variables older than the lag marginalised
(marginalizeLeaves) and a chronological elimination ordering (constrainedKeys per update, planes last:
graph.incremental.LagSmoother); "ifls", gtsam.IncrementalFixedLagSmoother (same graph and marginalisation, the
same results to round-off, kept as the reference; its ordering makes an update cost ~ the window length, and
with a constraint plane, which is linked to every state of the window, it re-eliminates the whole window every
update: docs/decisions.md #20).

The same epoch loop as the iSAM2 filter (georef_fg.estimators.graph.incremental), with variables older than the
lag marginalised. Output per epoch: its pose and marginal just before it leaves the lag window (it has then
seen the data up to lag seconds later), or the final window's estimate for the last epochs. Cost and memory per
epoch are constant (the window holds lag/dt epochs); the outputs are kept as compact columns
(graph.builder.PoseEstimates / EpochRecords, ~0.6 KB per epoch) and the filtered estimates only for the epochs
still in the window (tools/bench_fixed_lag_long.py measures the memory).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from georef_fg.estimators.base import Epoch, EstimationContext, EstimationResult, ProgressCallback
from georef_fg.estimators.graph.builder import make_result
from georef_fg.estimators.graph.incremental import run_incremental
from georef_fg.estimators.graph.plane_output import incremental_plane_diagnostics


class FixedLagSmoother:
    name = "fixed-lag"

    def __init__(self, backend: str = "lag") -> None:
        self.backend = backend       # graph.incremental: "lag" (plain gtsam.ISAM2) or "ifls" (the reference)

    def run(self, epochs: Sequence[Epoch], ctx: EstimationContext,
            progress: ProgressCallback | None = None) -> EstimationResult:
        lag = float(ctx.config.graph.fixed_lag_s)
        r = run_incremental(epochs, ctx, lag, self.name, progress, record_leaving=True, backend=self.backend)
        K = len(r.records)
        if r.error is not None:                       # epochs still in the window: their filtered estimate
            for k in r.leaving.missing(K).tolist():   # (the loop keeps the filtered rows of the window epochs)
                r.leaving[k] = r.filtered[k]
        t, th, C = r.leaving.arrays(K)
        diagnostics: dict = {"n_rejected": r.records.column("n_rejected", K).astype(int), "lag_s": lag,
                             "n_downweighted": r.downweighted}
        if r.error is not None:
            diagnostics["error"] = str(r.error)
        diagnostics.update(incremental_plane_diagnostics(r))      # constraint-facade planes (if any)
        complete = r.error is None and K == len(epochs)
        return make_result(self.name, r.records, t, th, C, r.iterations, r.runtime_s, complete, diagnostics)
