"""Per-epoch count of down-weighted robust factors (the `n_downweighted` results column, issue 8).

A factor counts as down-weighted when its robust kernel acts on it at the solution: the norm r of its whitened
residual vector exceeds the kernel's threshold k_g (= graph.robust_k * sqrt(rows), factors.robust_noise), i.e.
Huber weight k_g / r < 1, Cauchy weight 1 / (1 + (r / k_g)^2) < 1/2 (a Cauchy weight is below 1 for every r > 0,
so "< 1" would count every factor). Robust factors are the point groups (one per facade, one per epoch's DTM
points), the coplanarity groups of constraint facades and, with graph.robust_pose_prior, the pose priors; each
has exactly one pose key X(k), which gives its epoch. Motion, plane-prior and relation factors are Gaussian.

Cost: one error evaluation per robust factor (vectorised over its points), nothing without robust kernels.
"""
from __future__ import annotations

from typing import Any, Callable, Iterable

import gtsam
import numpy as np

_X_CHR = ord("x")


def robust_active(graph_cfg: Any) -> bool:
    """Can any factor of a graph built with this GraphConfig be down-weighted?"""
    return graph_cfg.robust_kernel != "none" or bool(graph_cfg.robust_pose_prior)


def factor_weight(factor: Any, values: gtsam.Values) -> tuple[float, float] | None:
    """(robust weight, weight at the kernel threshold) of a factor with a Robust noise model at `values`;
    None for other factors (Gaussian, linear containers). Down-weighted: weight < weight at the threshold."""
    try:
        nm = factor.noiseModel()
    except AttributeError:
        return None
    if not isinstance(nm, gtsam.noiseModel.Robust):
        return None
    r = float(np.linalg.norm(nm.noise().whiten(np.asarray(factor.unwhitenedError(values), dtype=float))))
    est = nm.robust()
    limit = 0.5 if isinstance(est, gtsam.noiseModel.mEstimator.Cauchy) else 1.0
    return float(est.weight(r)), limit


def is_downweighted(factor: Any, values: gtsam.Values) -> bool:
    w = factor_weight(factor, values)
    return w is not None and w[0] < w[1]


def _epoch_of(factor: Any) -> int | None:
    for key in factor.keys():
        s = gtsam.Symbol(int(key))
        if s.chr() == _X_CHR:
            return int(s.index())
    return None


def count_per_epoch(factors: Iterable[Any], values: gtsam.Values, n_epochs: int) -> np.ndarray:
    """(n_epochs,) int: down-weighted robust factors per epoch (by their X(k) key) at `values`."""
    out = np.zeros(int(n_epochs), dtype=int)
    for f in factors:
        if f is None:
            continue
        k = _epoch_of(f)
        if k is not None and 0 <= k < n_epochs and is_downweighted(f, values):
            out[k] += 1
    return out


def graph_factors(graph: gtsam.NonlinearFactorGraph) -> Iterable[Any]:
    for i in range(graph.size()):
        yield graph.at(i)


def count_graph(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n_epochs: int, graph_cfg: Any
                ) -> np.ndarray:
    """count_per_epoch over a whole graph (batch smoother, isam2-smoothed); zeros without robust kernels."""
    if not robust_active(graph_cfg):
        return np.zeros(int(n_epochs), dtype=int)
    return count_per_epoch(graph_factors(graph), values, n_epochs)


def _is_robust(factor: Any) -> bool:
    try:
        return isinstance(factor.noiseModel(), gtsam.noiseModel.Robust)
    except AttributeError:
        return False


class IncrementalCounter:
    """Counts for the incremental loop (iSAM2 filter, fixed-lag smoother), at each epoch's output estimate.

    add(k, factors): the epoch's new factors; evaluate(k, pose, planes): count them with X(k) = pose (the
    output pose of epoch k: the filtered one, or the fixed-lag one when it leaves the window) and the plane
    variables P(c) from `planes()` (a gtsam.Values, called only when a factor has a plane key). No-op without
    robust kernels."""

    def __init__(self, graph_cfg: Any) -> None:
        self.active = robust_active(graph_cfg)
        self._pending: dict[int, list[Any]] = {}
        self.counts: dict[int, int] = {}

    def add(self, k: int, factors: gtsam.NonlinearFactorGraph) -> None:
        if self.active:
            self._pending[k] = [f for f in graph_factors(factors) if f is not None and _is_robust(f)]

    def evaluate(self, k: int, pose: gtsam.Pose3, planes: Callable[[], gtsam.Values] | None = None) -> None:
        if not self.active:
            return
        from georef_fg.estimators.graph.keys import X

        fs = self._pending.pop(k, [])
        xk = X(k)
        vals = gtsam.Values()
        vals.insert(xk, pose)
        others = {int(key) for f in fs for key in f.keys()} - {xk}
        if others:
            est = planes() if planes is not None else gtsam.Values()
            for key in others:
                if est.exists(key):
                    vals.insert(key, est.atOrientedPlane3(key))
        self.counts[k] = sum(1 for f in fs if all(vals.exists(int(key)) for key in f.keys())
                             and is_downweighted(f, vals))

    def result(self, n_epochs: int) -> np.ndarray:
        """(n_epochs,) int; epochs never evaluated count 0."""
        out = np.zeros(int(n_epochs), dtype=int)
        for k, n in self.counts.items():
            if 0 <= k < n_epochs:
                out[k] = n
        return out
