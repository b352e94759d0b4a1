"""The incremental epoch loop shared by the iSAM2 filter and the fixed-lag smoother.

Per epoch k: predict X(k), V(k) with the constant-velocity model and propagate the joint marginal of
(X(k-1), V(k-1)) (P^- = F P F^T + Sigma_ww, in [t, theta, v_t, v_theta]); assign the points with the predicted
pose and the pose block of P^-; add ONLY the new factors and variables; update; then extra updates while the
newest pose is not converged (IEKF-like iterations, see :func:`_iterate`). The joint marginal of (X(k), V(k)) is
computed once per epoch: its pose block is the output covariance, the whole is the next epoch's prediction input.

Backends (``backend=``; every update follows iSAM2's rules: new variables start at delta = 0, a variable is
relinearised at the start of an update (every relinearize_skip-th) when its delta exceeds the per-type
threshold (builder.relinearize_thresholds: V never), variables in a marginal factor keep their linearisation
point from then on):

- ``"window"`` (the iSAM2 filter's default, :class:`WindowFilter`): only the previous and the newest state
  (and the constraint planes) are variables; everything older is ONE Gaussian factor on the previous state (the
  marginal, explicitly: eliminate the older state, keep the remaining factor as a LinearContainerFactor), the
  previous state held at its linearisation point as in the IEKF. Each update linearises only new or
  relinearised factors and eliminates a 24 (+3 per plane) dof system. gtsam.ISAM2 on such a window takes its
  batch path every update (more than 65 % of the variables affected), relinearising every factor each time.
  The iSAM2 filter runs the same window as numba kernels where every factor allows it (graph.fast_window: no
  robust kernel, no constraint facades); this loop is its reference.
- ``"isam2"``: one gtsam.ISAM2 over the whole history, past poses held at their filtered linearisation point
  (noRelinKeys); the iSAM2 holds the full smoothed solution at the end. The reference for "window" (same
  linearisation, same filtered states); its update cost grows with the chain (ECOSYSTEM.md).
- ``"lag"`` (the fixed-lag smoother's default, :class:`LagSmoother`): gtsam.ISAM2 with the variables older than
  the lag marginalised (ISAM2.marginalizeLeaves) and each update's elimination ordering constrained
  chronologically (constrainedKeys over the keys it re-eliminates: epoch by epoch, the planes last), so the
  Bayes tree is a chain with the oldest state a leaf and an update re-eliminates only the newest cliques;
  constant cost and memory per epoch.
- ``"ifls"``: gtsam.IncrementalFixedLagSmoother (same graph and marginalisation as "lag"; its two-group ordering
  constraint - marginalisable / rest - lets CCOLAMD interleave the window, and the marginalised variables'
  children are re-eliminated every update: cost ~ window length). Kept as the reference for "lag".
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
from georef_fg.estimators.base import (Assignment, Epoch, EstimationContext, ProgressCallback, assign_with_cap,
                                       state_gate_cap)
from georef_fg.estimators.graph.builder import (TRANSLATION_RELINEARIZE_FACTOR, EpochRecords, GraphBuilder,
                                                PoseEstimates,
                                                describe_gtsam_error, isam2_params, needs_relinearization,
                                                pose_and_cov, pose_of, record_of, state_change)
from georef_fg.estimators.graph.factor_kernels import schur_solve
from georef_fg.estimators.graph.keys import V, X, key_name
from georef_fg.estimators.graph.robust_weights import IncrementalCounter
from georef_fg.estimators.innovation_gate import gate_epoch

log = logging.getLogger(__name__)

BACKENDS = ("window", "isam2", "lag", "ifls")
_X_CHR, _V_CHR = ord("x"), ord("v")


def _indeterminant(key: int) -> RuntimeError:
    """The error gtsam raises for a singular system, naming the variable (builder.describe_gtsam_error)."""
    return RuntimeError(f"Indeterminant linear system detected near variable {int(key)} "
                        f"({key_name(key)}): the system is not positive definite")


class WindowFilter:
    """The filter's window: previous state (held), newest state, constraint planes; older information as one
    marginal factor on the previous state and the planes. See the module docstring ("window").

    Per update: relinearise (iSAM2's rules), linearise the epoch's factors (gtsam, one pass), assemble their
    Hessian (gtsam GaussianFactorGraph.hessian) plus the marginal prior, eliminate the previous state (Schur
    complement) and solve (factor_kernels.schur_solve, Cholesky; a zero pivot raises gtsam's "Indeterminant
    linear system ... near variable" error for that variable). The Schur complement is the marginal
    information of (X(k), V(k), planes) at their linearisation points: its inverse is the joint covariance, and
    at :meth:`freeze` it becomes the prior of the next epoch (those linearisation points fixed from then on, as
    gtsam.ISAM2.marginalizeLeaves fixes the variables of a marginal factor).

    Variable order of the dense system: the prior's keys (previous state first, then the planes it holds), then
    the new keys in the order they were added. The prior is stored in that order, so it is added as one block.
    """

    isam = None
    fls = None

    def __init__(self, graph_cfg) -> None:
        thr = float(graph_cfg.relinearize_threshold)
        self._thr_x = np.array([thr] * 3 + [TRANSLATION_RELINEARIZE_FACTOR * thr] * 3)
        self._thr_p = thr
        self._skip = int(graph_cfg.relinearize_skip)
        self._n_updates = 0
        self.theta = gtsam.Values()                 # linearisation points of the window's variables
        self.delta: dict[int, np.ndarray] = {}      # latest solution (tangent at theta)
        self.fixed: set[int] = set()                # never relinearised (previous state, planes in the prior)
        self.prev: list[int] = []                   # the previous state's keys (eliminated first)
        self._prior: tuple[list[int], np.ndarray, np.ndarray] | None = None   # keys, information, vector
        self._graph = gtsam.NonlinearFactorGraph()  # the epoch's factors
        self._present: set[int] = set()             # the keys they involve
        self._keys: list[int] = []                  # the window's keys (order of the dense system)
        self._kind: dict[int, int] = {}             # key -> Symbol chr
        self._offs: dict[int, int] = {}             # offset of each key in the dense system
        self._p = 0                                 # dimension of the previous state
        self._cov: np.ndarray | None = None         # joint covariance of keys[len(prev):]
        self._marginal: tuple[np.ndarray, np.ndarray] | None = None

    def _dim(self, key: int) -> int:
        return 6 if self._kind[key] in (_X_CHR, _V_CHR) else 3

    # -- updates ------------------------------------------------------------------------------------------------
    def update(self, g: gtsam.NonlinearFactorGraph | None = None, values: gtsam.Values | None = None,
               stamps=None) -> None:
        if values is not None and values.size():
            self.theta.insert(values)
            new = [int(key) for key in values.keys()]
            for key in new:
                self._kind[key] = gtsam.Symbol(key).chr()
                self.delta[key] = np.zeros(self._dim(key))
            rank = {_X_CHR: 0, _V_CHR: 1}
            self._keys.extend(sorted(new, key=lambda k: (rank.get(self._kind[k], 2), k)))   # X, V, planes
            self._layout()
        if g is not None and g.size():
            self._graph.push_back(g)
            for i in range(g.size()):
                f = g.at(i)
                if f is not None:
                    self._present.update(int(k) for k in f.keys())
        self._n_updates += 1
        if self._n_updates % self._skip == 0:
            self._relinearize()
        self._solve()

    def _layout(self) -> None:
        offs, o = {}, 0
        for key in self._keys:
            offs[key] = o
            o += self._dim(key)
        self._offs, self._n = offs, o

    def _relinearize(self) -> None:
        for key, d in self.delta.items():
            if key in self.fixed:
                continue
            c = self._kind[key]
            if c == _V_CHR:
                continue                             # V enters linearly: never relinearised (as in iSAM2)
            if c == _X_CHR:
                if np.any(np.abs(d) > self._thr_x):
                    self.theta.update(key, self.theta.atPose3(key).retract(d))
                    self.delta[key] = np.zeros(6)
            elif np.max(np.abs(d)) > self._thr_p:
                self.theta.update(key, self.theta.atOrientedPlane3(key).retract(d))
                self.delta[key] = np.zeros(3)

    def _solve(self) -> None:
        n, p, offs = self._n, self._p, self._offs
        linear = self._graph.linearize(self.theta)
        A = np.zeros((n, n))
        b = np.zeros(n)
        if linear.size():
            ordering = gtsam.Ordering()
            present = self._present
            idx = []
            for key in self._keys:
                if key in present:
                    ordering.push_back(key)
                    if len(present) < len(self._keys):
                        idx.extend(range(offs[key], offs[key] + self._dim(key)))
            H, eta = linear.hessian(ordering)
            if len(present) == len(self._keys):
                A += H
                b += eta
            else:
                ix = np.asarray(idx)
                A[np.ix_(ix, ix)] += H
                b[ix] += eta
        if self._prior is not None:
            q = self._prior[1].shape[0]
            A[0:q, 0:q] += self._prior[1]
            b[0:q] += self._prior[2]
        x, cov, Am, bm, bad = schur_solve(A, b, p)
        if bad >= 0:
            raise _indeterminant(next(k for k in self._keys if offs[k] <= bad < offs[k] + self._dim(k)))
        for key in self._keys:
            o = offs[key]
            self.delta[key] = x[o:o + self._dim(key)]
        self._cov, self._marginal = cov, (Am, bm)

    def freeze(self, *keys: int) -> None:
        """End of an epoch: `keys` (X(k), V(k)) become the previous state; the previous one is marginalised
        (its information is in the marginal of the last solve, the prior from now on, reordered to
        [keys, planes])."""
        for key in self.prev:
            self.theta.erase(key)
            self.delta.pop(key, None)
            self._kind.pop(key, None)
        rest = [k for k in self._keys if k not in self.prev]
        first = [int(k) for k in keys]
        new_order = first + [k for k in rest if k not in first]
        Am, bm = self._marginal
        if new_order == rest:
            self._prior = (new_order, Am, bm)
        else:
            base = {k: self._offs[k] - self._p for k in rest}
            perm = np.concatenate([np.arange(base[k], base[k] + self._dim(k)) for k in new_order])
            self._prior = (new_order, Am[np.ix_(perm, perm)], bm[perm])
            self._cov = self._cov[np.ix_(perm, perm)]
        self._graph = gtsam.NonlinearFactorGraph()
        self._present = set()
        self.prev = first
        self.fixed = set(new_order)
        self._keys = list(new_order)
        self._p = sum(self._dim(k) for k in first)
        self._layout()

    # -- results ------------------------------------------------------------------------------------------------
    def _block(self, key: int) -> slice:
        """The block of a key in the covariance (which holds the keys after the previous state)."""
        if self._cov is None:
            raise RuntimeError("the window has no solution yet (no successful update)")
        o = self._offs[key] - (self._p if self._cov.shape[0] < self._n else 0)
        return slice(o, o + self._dim(key))

    def pose(self, key: int) -> gtsam.Pose3:
        return self.theta.atPose3(key).retract(self.delta[key])

    def vector(self, key: int) -> np.ndarray:
        return np.asarray(self.theta.atVector(key), dtype=float) + self.delta[key]

    def estimate(self) -> gtsam.Values:
        """Estimates of the window's variables (the previous state one-step smoothed)."""
        out = gtsam.Values()
        for key in self._keys:
            c = self._kind[key]
            if c == _X_CHR:
                out.insert(key, self.pose(key))
            elif c == _V_CHR:
                out.insert(key, self.vector(key))
            else:
                out.insert(key, self.theta.atOrientedPlane3(key).retract(self.delta[key]))
        return out

    def joint(self, keys: list[int]) -> np.ndarray:
        """Joint marginal covariance (tangent spaces) of keys solved in the last update, not the previous state
        (after :meth:`freeze`: of the new previous state and the planes)."""
        sl = [self._block(k) for k in keys]
        if len(sl) == 2 and sl[0].stop == sl[1].start:
            s = slice(sl[0].start, sl[1].stop)
            return self._cov[s, s].copy()
        idx = np.concatenate([np.arange(x.start, x.stop) for x in sl])
        return self._cov[np.ix_(idx, idx)].copy()

    def marginal(self, key: int) -> np.ndarray:
        s = self._block(key)
        return self._cov[s, s].copy()


class _ISAM2Backend:
    """Common accessors of the gtsam.ISAM2-based backends."""

    isam: gtsam.ISAM2 | None = None
    fls = None

    def _solver(self) -> gtsam.ISAM2:
        return self.isam

    def pose(self, key: int) -> gtsam.Pose3:
        return self._solver().calculateEstimatePose3(key)

    def vector(self, key: int) -> np.ndarray:
        return self._solver().calculateEstimateVector(key)

    def estimate(self) -> gtsam.Values:
        return self._solver().calculateEstimate()

    def marginal(self, key: int) -> np.ndarray:
        return np.asarray(self._solver().marginalCovariance(key))

    def joint(self, keys: list[int]) -> np.ndarray:
        return self._solver().jointMarginalCovariance(keys).fullMatrix()

    def freeze(self, *keys: int) -> None:
        pass


class FullISAM2(_ISAM2Backend):
    """One gtsam.ISAM2 over the whole history; past states held at their linearisation point (noRelinKeys)."""

    def __init__(self, params: gtsam.ISAM2Params) -> None:
        self.isam = gtsam.ISAM2(params)
        self.frozen = gtsam.KeyList()

    def update(self, g=None, values=None, stamps=None) -> None:
        g = gtsam.NonlinearFactorGraph() if g is None else g
        values = gtsam.Values() if values is None else values
        self.isam.update(g, values, [], None, self.frozen)

    def freeze(self, *keys: int) -> None:
        for k in keys:
            self.frozen.push_back(k)


class LagSmoother(_ISAM2Backend):
    """Fixed-lag smoothing on a plain gtsam.ISAM2 (module docstring, "lag"): timestamps as in
    gtsam.IncrementalFixedLagSmoother (keys older than newest - lag are marginalised after the update that
    makes them old, ISAM2.marginalizeLeaves).

    Ordering: every update passes ISAM2UpdateParams.constrainedKeys for exactly the keys it will re-eliminate
    (ISAM2.predictUpdateInfo), grouped chronologically: one group per epoch (X, V), oldest first, the
    constraint planes last. The Bayes tree is then a chain, oldest epoch at the bottom, planes in the root: the
    keys that leave the window are always leaves, and an update re-eliminates only the newest cliques (or, when
    a variable is relinearised, the path from its clique to the root). iSAM2's default ordering (only the keys
    of the new factors constrained last) lets CCOLAMD interleave the re-eliminated keys; a constraint plane
    that is no longer observed then sinks below window states, and marginalizeLeaves on a key that is no longer
    a leaf crashed gtsam (segmentation fault, urban_canyon_artificial_constraint epoch 2020: the facade leaves
    view at ~19 s). Group numbers are dense over the re-eliminated keys (CCOLAMD rejects a group number above
    the number of variables it orders). When the update takes iSAM2's batch path (predictUpdateInfo's flag)
    every variable is re-ordered, so every variable is constrained: predictUpdateInfo's affected set does not
    hold the whole system then, and the keys left out fell into group 0 with the oldest window state, CCOLAMD
    put a newer state below an older one, and marginalizeLeaves of non-leaves dropped a window state from the
    tree ("Requested the BayesTree clique for a key that is not in the BayesTree", constraint-facade study)."""

    def __init__(self, params: gtsam.ISAM2Params, lag_s: float) -> None:
        params.findUnusedFactorSlots = True               # reuse the slots of marginalised factors
        self.isam = gtsam.ISAM2(params)
        self.lag_s = float(lag_s)
        self.stamps: dict[int, float] = {}
        self._epoch_of: dict[int, int] = {}               # X / V key -> epoch number (planes: none = last)
        self._n_epochs = 0

    def _update_params(self, g: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.ISAM2UpdateParams:
        """The update's ordering constraint: chronological groups over the keys it re-eliminates."""
        up = gtsam.ISAM2UpdateParams()
        affected, batch = self.isam.predictUpdateInfo(g, values, up)
        keys = {int(k) for k in affected} | {int(k) for k in values.keys()}
        if batch:              # the batch path re-orders EVERY variable; keys left out of constrainedKeys get
            keys |= {int(k) for k in self.isam.getLinearizationPoint().keys()}   # group 0 and interleave
        last = self._n_epochs                              # planes after every epoch
        rank = {k: self._epoch_of.get(k, last) for k in keys}
        level = {r: i for i, r in enumerate(sorted(set(rank.values())))}
        groups = gtsam.KeyGroupMap()
        for k, r in rank.items():
            groups.insert2(k, level[r])
        up.constrainedKeys = groups
        return up

    def update(self, g=None, values=None, stamps=None) -> None:
        g = gtsam.NonlinearFactorGraph() if g is None else g
        values = gtsam.Values() if values is None else values
        if values.size():
            new_states = [int(k) for k in values.keys() if gtsam.Symbol(k).chr() in (_X_CHR, _V_CHR)]
            if new_states:
                for k in new_states:
                    self._epoch_of[k] = self._n_epochs
                self._n_epochs += 1
        if stamps:
            self.stamps.update({int(k): float(t) for k, t in stamps.items()})
        now = max(self.stamps.values()) if self.stamps else 0.0
        old = [k for k, t in self.stamps.items() if t < now - self.lag_s]
        self.isam.update(g, values, self._update_params(g, values))
        if old:
            leaves = gtsam.KeyList()
            for k in old:
                leaves.push_back(k)
                del self.stamps[k]
                self._epoch_of.pop(k, None)
            self.isam.marginalizeLeaves(leaves)


class IFLSBackend(_ISAM2Backend):
    """gtsam.IncrementalFixedLagSmoother (the reference of LagSmoother)."""

    def __init__(self, params: gtsam.ISAM2Params, lag_s: float) -> None:
        params.findUnusedFactorSlots = True
        self.fls = gtsam.IncrementalFixedLagSmoother(float(lag_s), params)

    def _solver(self) -> gtsam.ISAM2:
        return self.fls.getISAM2()

    def pose(self, key: int) -> gtsam.Pose3:
        return self.fls.calculateEstimatePose3(key)

    def vector(self, key: int) -> np.ndarray:
        return self.fls.calculateEstimateVector(key)

    def estimate(self) -> gtsam.Values:
        return self.fls.calculateEstimate()

    def marginal(self, key: int) -> np.ndarray:
        return np.asarray(self.fls.marginalCovariance(key))

    def update(self, g=None, values=None, stamps=None) -> None:
        g = gtsam.NonlinearFactorGraph() if g is None else g
        values = gtsam.Values() if values is None else values
        self.fls.update(g, values, stamps or {})


def make_backend(kind: str, graph_cfg, lag_s: float | None):
    """A backend by name (BACKENDS); "lag" and "ifls" need lag_s."""
    if kind == "window":
        return WindowFilter(graph_cfg)
    if kind == "isam2":
        return FullISAM2(isam2_params(graph_cfg))
    if kind in ("lag", "ifls"):
        if lag_s is None:
            raise ValueError(f"backend {kind!r} needs a lag")
        return (LagSmoother if kind == "lag" else IFLSBackend)(isam2_params(graph_cfg), lag_s)
    raise ValueError(f"unknown backend {kind!r} (one of {', '.join(BACKENDS)})")


_Backend = WindowFilter | FullISAM2 | LagSmoother | IFLSBackend


@dataclass
class IncrementalRun:
    """Outputs of the loop; per-epoch lists of length K (epochs done)."""

    records: EpochRecords = field(default_factory=EpochRecords)   # compact (builder.EpochRecords), list-like
    assignments: list[Assignment] = field(default_factory=list)
    filtered: PoseEstimates = field(default_factory=PoseEstimates)   # (t, theta, cov) newest after its update
    iterations: list[int] = field(default_factory=list)
    leaving: PoseEstimates = field(default_factory=PoseEstimates)    # k -> (t, theta, cov) leaving the window
    error: EstimationError | None = None
    runtime_s: float = 0.0
    backend: _Backend | None = None
    builder: GraphBuilder | None = None
    graph: gtsam.NonlinearFactorGraph | None = None          # all factors (keep_factors=True)
    values: gtsam.Values | None = None                       # filtered X, V and the planes' first values
    downweighted: np.ndarray | None = None                   # (K,) robust factors down-weighted at the output
                                                             # estimate per epoch (graph.robust_weights) plus
                                                             # the innovation gate's drops
    gated: list[int] = field(default_factory=list)           # per epoch: points + pose blocks the innovation
                                                             # gate dropped (graph.innovation_gate_k)

    def kept_factors(self) -> bool:
        """Whether the run kept its factors and filtered values (graph, values; a subclass may make them only
        when they are first asked for, so ask this instead of `graph is not None`)."""
        return self.graph is not None and self.values is not None


def _iterate(be: _Backend, k: int, lin: gtsam.Pose3, gcfg) -> tuple[gtsam.Pose3, int]:
    """Extra updates while the newest pose's correction is >= tolerance and iSAM2 would relinearise it
    (an update without relinearisation changes nothing, so it is not made). Returns (estimate, updates)."""
    est = be.pose(X(k))
    n_upd = 1
    thr = float(gcfg.relinearize_threshold)
    while (n_upd <= gcfg.max_extra_updates and needs_relinearization(lin, est, thr)
           and state_change(lin, est) >= gcfg.tolerance):
        be.update()
        n_upd += 1
        lin = est                      # X(k) was relinearised at the previous estimate
        est = be.pose(X(k))
    return est, n_upd


def run_incremental(epochs: Sequence[Epoch], ctx: EstimationContext, lag_s: float | None, name: str,
                    progress: ProgressCallback | None = None, keep_factors: bool = False,
                    record_leaving: bool = False, backend: str | None = None) -> IncrementalRun:
    """The loop; keep_factors also collects every factor, the filtered values and the assignments (for a batch
    pass); without it the memory per epoch is a small record and the outputs (constant for the fixed lag).
    backend: one of BACKENDS (default "isam2" without a lag, "lag" with one); lag_s: the window (s) of the lag
    backends, None for "window" / "isam2"."""
    t_start = time.perf_counter()
    gcfg = ctx.config.graph
    b = GraphBuilder(ctx)
    kind = backend or ("isam2" if lag_s is None else "lag")
    if kind in ("window", "isam2"):
        lag_s = None
    be = make_backend(kind, gcfg, lag_s)
    out = IncrementalRun(backend=be, builder=b)
    dw = IncrementalCounter(gcfg)                  # n_downweighted per epoch; a no-op without robust kernels
    gate_k = gcfg.innovation_gate_k

    def planes() -> gtsam.Values:
        return be.estimate()
    if keep_factors:
        out.graph, out.values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    window: deque[tuple[int, float]] = deque()
    pose_prev = vel_prev = cov12 = None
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
                pose_p, vel_p, P_pred = b.predict(pose_prev, vel_prev, cov12, dt)
                g = gtsam.NonlinearFactorGraph()
                g.add(b.motion_factor(k, dt))
            stage = "assignment"
            cap = state_gate_cap(ctx.assigner, b.state_position_cov(pose_prev, cov12))
            pp = pose_of(pose_p)
            asg = assign_with_cap(ctx.assigner, ep.points_b, pp, P_pred[0:6, 0:6], cap)
            n_gated = 0
            if gate_k is not None:
                asg, ep, n_gated = gate_epoch(asg, ep, pp, P_pred[0:6, 0:6], gate_k, b.use_pose,
                                              gcfg.pose_gate)
            ge, new_planes = b.epoch_factors(k, ep, asg, pose_p)
            g.push_back(ge)
            vals = gtsam.Values()
            vals.insert(X(k), pose_p)
            vals.insert(V(k), vel_p)
            if new_planes.size():
                vals.insert(new_planes)
            stamps = None
            if lag_s is not None:
                stage = "marginalisation"
                while window and window[0][1] < tk - lag_s:      # these leave the window in this update
                    j, _, _ = window.popleft()
                    if record_leaving:
                        out.leaving[j] = pose_and_cov(be.pose(X(j)), be.marginal(X(j)))
                        dw.evaluate(j, be.pose(X(j)), planes)
                if record_leaving:      # the filtered estimates of epochs that left are no longer needed
                    out.filtered.release_below(window[0][0] if window else k)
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
            cov12 = be.joint([X(k), V(k)])                     # also the next epoch's prediction input
            t, th, C = pose_and_cov(est, cov12[0:6, 0:6])
            vel_prev = be.vector(V(k))
            pose_prev = est
            be.freeze(X(k), V(k))
        except (RuntimeError, IndexError) as exc:   # gtsam: IndeterminantLinearSystemException, missing keys
            var = describe_gtsam_error(exc) or key_name(X(k - 1) if stage == "prediction" else X(k))
            out.error = EstimationError(f"{stage} failed at epoch {ep.index} (variable {var}): {str(exc).strip()}",
                                        source=name, epoch=ep.index, variable=var)
            log.warning("%s", out.error)
            break
        window.append((k, tk, ep.index))
        t_prev = tk
        if keep_factors:
            out.graph.push_back(g)
            out.values.insert(X(k), est)
            out.values.insert(V(k), vel_prev)
            if new_planes.size():
                out.values.insert(new_planes)
        out.records.append(record_of(ep, asg))
        if keep_factors:                                   # (the smoother re-assigns from these)
            out.assignments.append(asg)
        out.filtered.append((t, th, C))
        out.iterations.append(n_upd)
        out.gated.append(n_gated)
        if progress is not None:
            progress(1)
    if lag_s is not None and record_leaving and out.error is None:
        for j, _, index in window:                                # the final window's estimates
            try:
                out.leaving[j] = pose_and_cov(be.pose(X(j)), be.marginal(X(j)))
                dw.evaluate(j, be.pose(X(j)), planes)
            except (RuntimeError, IndexError) as exc:   # as in the loop: the epochs left keep their filtered value
                var = describe_gtsam_error(exc) or key_name(X(j))
                out.error = EstimationError(f"final-window output failed at epoch {index} (variable {var}): "
                                            f"{str(exc).strip()}", source=name, epoch=index, variable=var)
                log.warning("%s", out.error)
                break
    out.downweighted = dw.result(len(out.records)) + np.asarray(out.gated, dtype=int)
    out.runtime_s = time.perf_counter() - t_start
    return out
