"""The batch smoother (registry name ``smoother``): the whole graph, batch optimisation, re-assignment.

1. The iSAM2 filter (georef_fg.estimators.isam2_filter) for the initial trajectory and the assignments: run here,
   or reused from a finished ISAM2Filter of the same pipeline run (:meth:`BatchSmoother.reuse_filter`: same
   epochs, settings, assigner, start state - checked; otherwise the filter is run again).
2. Optimise the whole graph (all epochs' factors) from the filtered states: Gauss-Newton steps while they
   decrease the error, Levenberg-Marquardt if one does not (georef_fg.estimators.graph.batch.solve; gtsam's
   optimizer objects were measured ~6x slower per iteration on graphs of Python CustomFactors). One pass over
   the graph per iteration; the last linearisation's Bayes tree gives the marginals. Without a robust kernel
   the graph is a BatchProblem (build_problem): the point, pose-information and motion rows are linearised
   vectorised (one 6x6 block per pose), the same rows as the builder's CustomFactors (tested).
3. Re-assign every epoch with its smoothed pose and marginal covariance (from that Bayes tree); if the share of
   points whose plane changed is >= graph.smoother_assignment_change, rebuild the graph with the new assignment
   and re-optimise (at most graph.smoother_max_rounds rounds). The epochs are re-assigned on two threads
   (assign_threads: the fused-kernel PlaneAssigner only; its kernels release the GIL), change counts included:
   the same calls as one after the other, the same result (tested). With assignment.temporal_test the new
   assignments of all epochs then pass the temporal facade test (objectspace/robust_gates.py step 3: each
   facade's sightings seen from the solution without that facade; occluder sightings dropped) before the change
   is counted; diagnostics temporal_dropped_sightings / temporal_dropped_points per round, temporal_s (its
   time, part of assign_s).
4. Marginal covariances of all poses (the same Bayes tree when the last round kept the graph), Pose3 tangent ->
   [t, theta Euler].

``iterations`` per epoch = the number of optimisation rounds. runtime_s includes the filter pass, also a reused
one. diagnostics: assignment_change per round, rounds, filter_runtime_s, filter_reused (and
filter_not_reused: why, when a filter was offered but not usable), gn_iterations, graph_passes, smoothing_s
(all after the filter pass) and its split: optimise_s (with building the first round's graph), marginals_s,
assign_s (re-assignment and assignment change), rebuild_s (the graphs of later rounds); assign_threads.
"""
from __future__ import annotations

import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from typing import Any, Sequence

import gtsam
import numpy as np

from georef_fg._numba import use_kernels
from georef_fg.errors import EstimationError
from georef_fg.estimators.base import Assignment, Epoch, EstimationContext, EstimationResult, ProgressCallback
from georef_fg.estimators.graph import batch_kernels as bk
from georef_fg.estimators.graph.batch import (BatchProblem, BatchSolution, EulerPriorBlocks, MotionBlocks,
                                              PointBlocks, solve, trajectory_result)
from georef_fg.estimators.graph.builder import (GraphBuilder, describe_gtsam_error, make_result, pose_of,
                                                record_of)
from georef_fg.estimators.graph.incremental import IncrementalRun
from georef_fg.estimators.graph.keys import X
from georef_fg.estimators.graph.plane_output import constraint_plane_diagnostics
from georef_fg.estimators.graph.tangent import tangent_cov_to_euler
from georef_fg.estimators.graph.robust_weights import count_graph
from georef_fg.estimators.isam2_filter import ISAM2Filter

log = logging.getLogger(__name__)


def _point_keys(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(hash (M,) uint64, exact bit patterns (M,3) uint64) of body-frame points (batch_kernels.POINT_HASH)."""
    bits = np.ascontiguousarray(points, dtype=float).reshape(-1, 3).view(np.uint64)
    H = bk.POINT_HASH                     # array x uint64 wraps around silently (no errstate: it is slow)
    return (bits[:, 0] * H[0]) ^ (bits[:, 1] * H[1]) ^ (bits[:, 2] * H[2]), bits


def _unique_last(h: np.ndarray, bits: np.ndarray, labels: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Distinct points (sorted by hash) with the label of each point's LAST occurrence, as a dict built in
    order would keep; None if two different points share a hash (the caller then compares bytes)."""
    h, bits, labels = h[::-1], bits[::-1], labels[::-1]
    order = np.argsort(h, kind="stable")
    hs, bs = h[order], bits[order]
    same = hs[1:] == hs[:-1]
    if same.any():
        if np.any(bs[1:][same] != bs[:-1][same]):
            return None                                   # a hash collision of different points
        keep = np.r_[True, ~same]
        order, hs, bs = order[keep], hs[keep], bs[keep]
    return hs, bs, labels[order]


def _change_bytes(ko: np.ndarray, lo: np.ndarray, kn: np.ndarray, ln: np.ndarray) -> tuple[int, int]:
    """assignment_change on exact byte keys (dicts): the reference for a hash collision."""
    po = dict(zip(ko.view(np.dtype((np.void, 24))).ravel().tolist(), lo.tolist()))
    pn = dict(zip(kn.view(np.dtype((np.void, 24))).ravel().tolist(), ln.tolist()))
    changed = sum(1 for key, pid in po.items() if pn.get(key) != pid) + sum(1 for key in pn if key not in po)
    return changed, len(po)


def _labels(asg: Assignment, ids: dict[str, int]) -> np.ndarray:
    """Plane number (in `ids`) of every point of an assignment."""
    per_plane = np.array([ids[p] for p in asg.plane_ids], dtype=np.int64)
    return per_plane[np.asarray(asg.plane_index, dtype=np.int64)]


def assignment_change(old: Assignment, new: Assignment) -> tuple[int, int]:
    """(points whose plane changed, was added or dropped; points assigned before) between two assignments.

    Points are identified by their exact body-frame coordinates (bit patterns), planes by their id; vectorised
    (sorted 64-bit hashes of the coordinates, matches confirmed bit by bit; a collision falls back to dicts)."""
    ids = {pid: j for j, pid in enumerate(dict.fromkeys((*old.plane_ids, *new.plane_ids)))}
    lo_all, ln_all = _labels(old, ids), _labels(new, ids)
    ho, bo_all = _point_keys(old.points_b)
    hn, bn_all = _point_keys(new.points_b)
    uo, un = _unique_last(ho, bo_all, lo_all), _unique_last(hn, bn_all, ln_all)
    if uo is None or un is None:
        return _change_bytes(bo_all, lo_all, bn_all, ln_all)
    (ho, bo, lo), (hn, bn, ln) = uo, un
    if ho.size == 0 or hn.size == 0:
        return int(ho.size + hn.size), int(ho.size)
    j = np.minimum(np.searchsorted(hn, ho), hn.size - 1)
    common = hn[j] == ho
    jc = j[common]
    if np.any(bn[jc] != bo[common]):
        return _change_bytes(bo_all, lo_all, bn_all, ln_all)   # equal hashes of different points
    moved = int(np.count_nonzero(ln[jc] != lo[common]))
    return (ho.size - jc.size) + moved + (hn.size - jc.size), int(ho.size)


class AssignmentTracker:
    """assignment_change over the rounds of one run, cheaper: each epoch's points are indexed once (numba: a
    hash table; numpy: sorted 64-bit hashes); an assignment becomes a dense plane label per point of the epoch
    (-1: not assigned), kept for the next round (whose `old` is this round's `new`), so a round costs one
    look-up per assigned point. Falls back to assignment_change when an assigned point is not one of the
    epoch's or occurs twice (or, numpy path, two of the epoch's points share a hash). Thread-safe for calls on
    distinct epochs (the plane numbering is shared, under a lock)."""

    def __init__(self, epochs: Sequence[Epoch], kernels: bool | None = None) -> None:
        self._epochs = list(epochs)
        self._index: list[tuple | None] = [None] * len(self._epochs)
        self._labels: list[np.ndarray | None] = [None] * len(self._epochs)
        self._ids: dict[str, int] = {}
        self._ids_lock = threading.Lock()
        self._kernels = use_kernels(kernels)

    def _points(self, k: int) -> tuple:
        """Epoch k's point index: ("table", table, log2 size, bits) or ("sorted", hashes, bits) of the distinct
        points, or None (a hash collision on the numpy path)."""
        if self._index[k] is None:
            bits = np.ascontiguousarray(self._epochs[k].points_b, dtype=float).reshape(-1, 3).view(np.uint64)
            if self._kernels:
                table, lg = bk.point_table(bits, bk.POINT_HASH)
                self._index[k] = ("table", table, lg, bits)
            else:
                h, _ = _point_keys(self._epochs[k].points_b)
                uniq = _unique_last(h, bits, np.zeros(h.size, dtype=np.int64))
                self._index[k] = ("none",) if uniq is None else ("sorted", uniq[0], uniq[1])
        return self._index[k]

    def _dense(self, k: int, asg: Assignment) -> np.ndarray | None:
        idx = self._points(k)
        if idx[0] == "none":
            return None
        ids = self._ids
        with self._ids_lock:
            per_plane = np.array([ids.setdefault(p, len(ids)) for p in asg.plane_ids], dtype=np.int64)
        labels = per_plane[np.asarray(asg.plane_index, dtype=np.int64)] if per_plane.size else \
            np.zeros(asg.n_points, dtype=np.int64)
        bits = np.ascontiguousarray(asg.points_b, dtype=float).reshape(-1, 3).view(np.uint64)
        if idx[0] == "table":
            lab = np.full(idx[3].shape[0], -1, dtype=np.int64)
            bad = bk.table_labels(idx[1], idx[2], idx[3], bits, labels, bk.POINT_HASH, lab)
        else:
            lab = np.full(idx[1].size, -1, dtype=np.int64)
            bad = bk.dense_labels_numpy(idx[1], idx[2], bits, labels, bk.POINT_HASH, lab)
        return None if bad else lab

    def change(self, k: int, old: Assignment, new: Assignment) -> tuple[int, int]:
        """assignment_change(old, new) of epoch k; `old` is the `new` of the previous call for k (or, at the
        first call, the assignment the run started from)."""
        lo = self._labels[k]
        if lo is None:
            lo = self._dense(k, old)
        ln = self._dense(k, new)
        self._labels[k] = ln
        if lo is None or ln is None:
            return assignment_change(old, new)
        return int(np.count_nonzero(lo != ln)), int(np.count_nonzero(lo >= 0))


def build_graph(epochs: Sequence[Epoch], ctx: EstimationContext, assignments: Sequence[Assignment],
                values: gtsam.Values, builder_planes) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The whole graph for given assignments (all factors as the builder makes them); new plane variables
    initialised from `values`' poses."""
    problem, vals = build_problem(epochs, ctx, assignments, values, builder_planes, vectorise=False)
    return problem.factors, vals


def _rows_of(asg: Assignment, rows: np.ndarray) -> Assignment:
    return Assignment(asg.points_b[rows], asg.normals[rows], asg.offsets[rows], asg.sigma_m[rows],
                      np.asarray(asg.plane_index)[rows], asg.plane_ids, asg.plane_kind, asg.n_rejected)


def build_problem(epochs: Sequence[Epoch], ctx: EstimationContext, assignments: Sequence[Assignment],
                  values: gtsam.Values, builder_planes, vectorise: bool | None = None
                  ) -> tuple[BatchProblem, gtsam.Values]:
    """The whole graph for given assignments as a BatchProblem; new plane variables initialised from `values`'
    poses. vectorise (default: when the graph has no robust kernel): the common factors become vectorised
    blocks with the same rows (graph.batch): each epoch's points on fixed planes (model facades, DTM cells),
    the pose information (unless graph.robust_pose_prior) and the motion steps whose Sigma_ww is diagonal;
    constraint facades, priors and the rest are the builder's factors."""
    b = GraphBuilder(ctx, builder_planes)
    if vectorise is None:
        vectorise = b.kernel == "none"
    g = b.prior_factors()
    vals = gtsam.Values(values)
    keys, pts, nrm, off, sig, grp, ngr = [], [], [], [], [], [], []
    prior_k, prior_t, prior_th, prior_s = [], [], [], []
    motion_k, motion_dt, motion_s = [], [], []
    q_diag: dict[float, np.ndarray | None] = {}
    for k, (ep, asg) in enumerate(zip(epochs, assignments)):
        if k > 0:
            dt = b.step_dt(epochs[k - 1].time_s, ep.time_s)
            sq = q_diag.get(dt, False) if vectorise else None
            if sq is False:                               # sqrt(diag Sigma_ww), None if not diagonal
                Q = b.process_noise(dt)
                sq = q_diag[dt] = None if np.count_nonzero(Q - np.diag(np.diagonal(Q))) else np.sqrt(np.diagonal(Q))
            if sq is not None:
                motion_k.append(k)
                motion_dt.append(dt)
                motion_s.append(sq)
            else:
                g.add(b.motion_factor(k, dt))
        rest, ep_rest = asg, ep
        if vectorise and asg.n_points:
            if not b.has_plane_variables(asg):
                fixed = None                                  # every plane is fixed (no plane variable)
            else:
                fixed_plane = np.array([not b.is_plane_variable(pid, kind)
                                        for pid, kind in zip(asg.plane_ids, asg.plane_kind)])
                fixed = fixed_plane[np.asarray(asg.plane_index, dtype=np.int64)]
            if fixed is None or fixed.all():
                rows, rest = slice(None), _rows_of(asg, np.zeros(0, dtype=np.int64))
            else:
                rows, rest = np.flatnonzero(fixed), _rows_of(asg, np.flatnonzero(~fixed))
            if fixed is None or fixed.any():
                keys.append(k)
                pts.append(asg.points_b[rows])
                nrm.append(asg.normals[rows])
                off.append(asg.offsets[rows])
                sig.append(asg.sigma_m[rows])
                grp.append(np.asarray(asg.plane_index)[rows])
                ngr.append(asg.n_planes)
        po = ep.pose_obs
        if vectorise and po is not None and b.use_pose and not b.robust_pose:
            prior_k.append(k)
            prior_t.append(po.t)
            prior_th.append(po.theta)
            prior_s.append([po.sigma_position_m] * 3 + [po.sigma_orientation_rad] * 3)
            ep_rest = replace(ep, pose_obs=None)          # the builder must not add it a second time
        ge, new = b.epoch_factors(k, ep_rest, rest, values.atPose3(X(k)))
        g.push_back(ge)
        for key in new.keys():
            if not vals.exists(key):
                vals.insert(key, new.atOrientedPlane3(key))
    points = PointBlocks(keys, pts, nrm, off, sig, grp, ngr) if keys else None
    priors = EulerPriorBlocks(prior_k, prior_t, prior_th, prior_s) if prior_k else None
    motion = MotionBlocks(motion_k, motion_dt, motion_s) if motion_k else None
    return BatchProblem(g, len(assignments), points, priors, motion), vals


def solve_filter_run(r: IncrementalRun, epochs: Sequence[Epoch], ctx: EstimationContext):
    """The whole graph of a finished filter run (its assignments, started from its filtered values) as a
    BatchProblem, optimised once: (BatchSolution, problem). The smoother's first round; usable for
    isam2-smoothed (same factors and assignment; a constraint plane's weak gauge prior is re-fitted at the
    filtered instead of the predicted pose of its first epoch)."""
    eps = list(epochs)[:len(r.records)]
    if ctx.config.graph.robust_kernel == "none":
        problem, values = build_problem(eps, ctx, r.assignments, r.values, r.builder.planes)
    else:
        problem, values = BatchProblem(r.graph), r.values
    return solve(problem, values), problem


def _inner_assigner(a: Any) -> Any:
    """The assigner behind wrappers that forward to `.inner` (the pipeline's RecordingAssigner)."""
    seen = 0
    while getattr(a, "inner", None) is not None and seen < 8:
        a, seen = a.inner, seen + 1
    return a


#: threads of the re-assignment rounds (at most the usable cores; 1: in the calling thread)
ASSIGN_THREADS = 2
#: threads only pay when an epoch's assignment is heavy (the courtyard's ~6000 subsampled VLP-16 points per epoch;
#: measured: 2 threads cut the courtyard re-assignment 4.67 -> 3.05 s, but made the canyon's ~1000-point epochs
#: slower, 1.73 -> 2.21 s, from thread hand-over and GIL contention with the marginals)
THREAD_MIN_MEDIAN_POINTS = 3000


def assign_threads(assigner: Any, epochs: Sequence[Epoch] | None = None) -> int:
    """How many threads may re-assign epochs at the same time with `assigner`: ASSIGN_THREADS (capped by the
    usable cores) when it is the fused-kernel PlaneAssigner (FusedAssigner.assign is thread-safe and its kernels
    release the GIL), seen through the pipeline's RecordingAssigner only (per-epoch records, no shared
    result); 1 for any other assigner (stage-wise path, consensus or other wrappers: not known to be
    thread-safe). With `epochs`: 1 when their median number of points is below THREAD_MIN_MEDIAN_POINTS."""
    from georef_fg.objectspace.assignment import PlaneAssigner
    from georef_fg.pipeline import RecordingAssigner

    a = assigner
    while type(a) is RecordingAssigner:
        a = a.inner
    if type(a) is not PlaneAssigner or getattr(a, "_fused", None) is None:
        return 1
    if epochs is not None and len(epochs) and \
            float(np.median([len(ep.points_b) for ep in epochs])) < THREAD_MIN_MEDIAN_POINTS:
        return 1
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):            # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(ASSIGN_THREADS, cores))


def reassign(epochs: Sequence[Epoch], assigner: Any, sol: BatchSolution, old: Sequence[Assignment],
             tracker: "AssignmentTracker", pool: ThreadPoolExecutor | None, marginals: list[np.ndarray],
             tm: dict[str, float], post: Any = None):
    """Iterator over (new Assignment, tracker.change(k, old[k], new)) of every epoch k, in epoch order: the
    assignment with its smoothed pose X(k) in sol.values and marginal covariance sol.marginal(X(k)) (Pose3
    tangent, converted to [t, theta Euler]; appended to `marginals`, their time added to tm["marginals_s"]).
    With `pool`, the assigner calls and change counts run on its threads (the same calls, hence the same
    results: each is a deterministic function of its inputs; the tracker is thread-safe for distinct epochs);
    the marginals and poses are computed before (overlapping them with the workers measured no faster: both
    need the GIL). post: None, or a function (assignments of all epochs, their smoothed Poses) -> assignments
    applied to all epochs' new assignments before the change counts (the temporal facade test); the result is
    then a list."""
    def inputs():
        for k, ep in enumerate(epochs):
            t = time.perf_counter()
            m = sol.marginal(X(k))
            tm["marginals_s"] += time.perf_counter() - t
            marginals.append(m)
            p = sol.values.atPose3(X(k))
            yield k, ep.points_b, pose_of(p), tangent_cov_to_euler(m, p.rotation().matrix())

    def one(inp):
        a = assigner.assign(*inp[1:])
        return a, tracker.change(inp[0], old[inp[0]], a)

    if post is None:
        return map(one, inputs()) if pool is None else pool.map(one, list(inputs()))
    inp = list(inputs())
    run_map = map if pool is None else pool.map
    new = post(list(run_map(lambda i: assigner.assign(*i[1:]), inp)), [i[2] for i in inp])
    return list(zip(new, run_map(lambda k: tracker.change(k, old[k], new[k]), range(len(new)))))


def _same_initial(a, b) -> bool:
    return all(np.array_equal(np.asarray(x, float), np.asarray(y, float)) for x, y in (
        (a.pose.t, b.pose.t), (a.pose.theta, b.pose.theta), (a.velocity_mps, b.velocity_mps),
        (a.angular_velocity_radps, b.angular_velocity_radps)))


def filter_run_mismatch(r: IncrementalRun | None, epochs: Sequence[Epoch], ctx: EstimationContext) -> str | None:
    """Why a finished iSAM2 filter run cannot stand for this smoother's own filter pass (None: it can)."""
    if r is None:
        return "the filter has not run"
    if not r.kept_factors() or r.builder is None or len(r.assignments) != len(r.records):
        return "the filter kept no graph (full-history backend)"
    K = len(r.records)
    if K > len(epochs) or (K < len(epochs) and r.error is None):
        return f"the filter ran {K} epochs, the smoother got {len(epochs)}"
    if any(abs(rec.time_s - float(ep.time_s)) > 1e-9 for rec, ep in zip(r.records, epochs)):
        return "the filter ran on other epochs"
    c0 = r.builder.ctx
    if c0.config != ctx.config:
        return "the filter ran with other settings"
    if float(c0.dt_s) != float(ctx.dt_s) or c0.model is not ctx.model or not _same_initial(c0.initial, ctx.initial):
        return "the filter ran with another epoch interval, model or start state"
    if _inner_assigner(c0.assigner) is not _inner_assigner(ctx.assigner):
        return "the filter ran with another assigner"
    return None


class BatchSmoother:
    """Batch optimisation over all epochs, started from the iSAM2 filter, with re-assignment rounds."""

    name = "smoother"

    def __init__(self) -> None:
        self._offered: ISAM2Filter | None = None

    def reuse_filter(self, filt: ISAM2Filter | None) -> None:
        """Offer a finished ISAM2Filter (its run_data) to stand for the filter pass of the next run(); it is used
        only if it ran the same epochs with the same context (filter_run_mismatch), else the filter runs again.
        Its filter time counts in this smoother's runtime_s (diagnostics filter_reused, filter_runtime_s)."""
        self._offered = filt

    def _filter_pass(self, epochs: Sequence[Epoch], ctx: EstimationContext, progress: ProgressCallback | None
                     ) -> tuple[IncrementalRun, EstimationResult, dict]:
        diag: dict = {}
        offered, self._offered = self._offered, None
        if offered is not None:
            r = offered.run_data
            why = filter_run_mismatch(r, epochs, ctx)
            own = getattr(ISAM2Filter(smoothed=False), "backend", None)
            if why is None and getattr(offered, "backend", None) != own:
                why = f"the filter ran with backend {getattr(offered, 'backend', None)!r}, the smoother's is {own!r}"
            if why is None:
                complete = r.error is None and len(r.records) == len(epochs)
                t, th, C = zip(*r.filtered) if r.filtered else ((), (), ())
                fres = make_result("isam2", r.records, list(t), list(th), list(C), r.iterations, r.runtime_s,
                                   complete, {"error": str(r.error)} if r.error is not None else {})
                if progress is not None:
                    progress(len(r.records))
                diag.update(filter_reused=True, filter_runtime_s=float(r.runtime_s))
                return r, fres, diag
            log.info("smoother: not reusing the iSAM2 filter run (%s)", why)
            diag["filter_not_reused"] = why
        filt = ISAM2Filter(smoothed=False)
        fres = filt.run(epochs, ctx, progress)
        diag.update(filter_reused=False, filter_runtime_s=float(fres.runtime_s))
        return filt.run_data, fres, diag

    def run(self, epochs: Sequence[Epoch], ctx: EstimationContext,
            progress: ProgressCallback | None = None) -> EstimationResult:
        t0 = time.perf_counter()
        gcfg = ctx.config.graph
        r, fres, diagnostics = self._filter_pass(epochs, ctx, progress)
        t_own = time.perf_counter()
        # a reused filter ran before this call: its time is added (the honest cost of the smoother alone)
        t_filter_outside = diagnostics["filter_runtime_s"] if diagnostics["filter_reused"] else 0.0
        K = len(r.records)
        if "error" in fres.diagnostics:
            diagnostics["error"] = fres.diagnostics["error"]
        complete = fres.complete

        def elapsed() -> float:
            return time.perf_counter() - t0 + t_filter_outside

        if K == 0:
            return fres.__class__(**{**fres.__dict__, "name": self.name, "runtime_s": elapsed(),
                                     "diagnostics": diagnostics})
        eps = list(epochs)[:K]
        assignments = list(r.assignments)
        changes: list[float] = []
        rounds = 0
        tm = {"optimise_s": 0.0, "marginals_s": 0.0, "assign_s": 0.0, "rebuild_s": 0.0}
        gn_its, passes = [], 0
        pool: ThreadPoolExecutor | None = None
        try:
            t = time.perf_counter()
            sol, graph = solve_filter_run(r, eps, ctx)       # round 1: the filter's graph and assignment
            tm["optimise_s"] += time.perf_counter() - t
            gn_its.append(sol.iterations)
            passes += sol.passes
            rounds = 1
            marg: list[np.ndarray] | None = None
            tracker: AssignmentTracker | None = None
            n_threads = assign_threads(ctx.assigner, epochs) if gcfg.smoother_max_rounds > 1 else 1
            pool = ThreadPoolExecutor(n_threads, thread_name_prefix="reassign") if n_threads > 1 else None
            diagnostics["assign_threads"] = n_threads
            post, temporal = None, []
            if ctx.config.assignment.temporal_test:      # robust_gates.py step 3 (issue 8)
                from georef_fg.objectspace import robust_gates

                def post(asgs, poses):          # the current graph, solution and its assignments
                    t1 = time.perf_counter()
                    out, st = robust_gates.leave_facade_out_test(graph, sol.values, assignments, asgs,
                                                                 gcfg.robust_kernel, gcfg.robust_k,
                                                                 ctx.config.assignment)
                    temporal.append((st, time.perf_counter() - t1))
                    return out
            while rounds < gcfg.smoother_max_rounds:
                t = time.perf_counter()
                m0 = tm["marginals_s"]
                new_asg, n_changed, n_total, marg = [], 0, 0, []
                if tracker is None:
                    tracker = AssignmentTracker(eps)
                for a, (c, n) in reassign(eps, ctx.assigner, sol, assignments, tracker, pool, marg, tm, post):
                    n_changed += c
                    n_total += n
                    new_asg.append(a)
                tm["assign_s"] += time.perf_counter() - t - (tm["marginals_s"] - m0)
                change = n_changed / max(n_total, 1)
                changes.append(change)
                if change < gcfg.smoother_assignment_change:
                    break                     # graph and solution unchanged: `marg` are the output marginals
                assignments = new_asg
                t = time.perf_counter()
                graph, values = build_problem(eps, ctx, assignments, sol.values, r.builder.planes)
                tm["rebuild_s"] += time.perf_counter() - t
                t = time.perf_counter()
                sol = solve(graph, values)
                tm["optimise_s"] += time.perf_counter() - t
                gn_its.append(sol.iterations)
                passes += sol.passes
                marg = None
                rounds += 1
            if pool is not None:
                pool.shutdown()
                pool = None
            if marg is None:
                t = time.perf_counter()
                marg = [sol.marginal(X(k)) for k in range(K)]
                tm["marginals_s"] += time.perf_counter() - t
            records = [record_of(ep, a) for ep, a in zip(eps, assignments)]
            diagnostics["n_rejected"] = np.array([rec.n_rejected for rec in records], dtype=int)
            diagnostics["n_downweighted"] = count_graph(graph.factors, sol.values, K, gcfg)   # at the solution
            diagnostics["assignment_change"] = np.array(changes)
            if temporal:                                 # per re-assignment round
                diagnostics["temporal_dropped_sightings"] = np.array([st.n_dropped for st, _ in temporal])
                diagnostics["temporal_dropped_points"] = np.array([st.n_dropped_points for st, _ in temporal])
                diagnostics["temporal_s"] = float(sum(dt for _, dt in temporal))      # included in assign_s
            diagnostics["rounds"] = rounds
            diagnostics["gn_iterations"] = int(sum(gn_its))
            diagnostics["graph_passes"] = int(passes)
            diagnostics["smoothing_s"] = time.perf_counter() - t_own
            diagnostics.update(tm)
            diagnostics.update(constraint_plane_diagnostics(r.builder.planes, sol.values, sol.marginal,
                                                           r.builder.model_plane_priors))
            res = trajectory_result(self.name, graph.factors, sol.values, records, elapsed(), complete,
                                    iterations=[rounds] * K, diagnostics=diagnostics, marginals=marg)
        except (RuntimeError, IndexError) as exc:
            var = describe_gtsam_error(exc)
            err = EstimationError(f"smoother: optimisation failed (round {rounds + 1}, variable {var}): {exc}",
                                  source=self.name, variable=var)
            log.warning("%s", err)
            diagnostics["error"] = str(err)
            res = fres.__class__(**{**fres.__dict__, "name": self.name, "complete": False, "runtime_s": elapsed(),
                                    "diagnostics": diagnostics})
        finally:
            if pool is not None:
                pool.shutdown(cancel_futures=True)
        return res
