"""Batch optimisation of a whole graph (Gauss-Newton / Levenberg-Marquardt) and per-pose marginals.

Cost model (graphs of Python CustomFactors): every pass over the graph - ``graph.linearize`` or
``graph.error`` - calls Python once per factor and dominates; the elimination and the marginals run in C++.
:func:`solve` therefore makes one pass per Gauss-Newton iteration: the linearisation at a candidate gives both
its error (0.5 |b|^2 of the whitened system, exact for Gaussian noise models) and the next step, and the last
linearisation's Bayes tree gives the marginal covariances (no second linearisation as in gtsam.Marginals).

BatchProblem (the smoother's graph without robust kernels): the common factors - points on fixed planes (as
per-plane moments), Euler pose priors, constant-velocity steps - are kept as arrays and linearised vectorised
into one HessianFactor per pose and one JacobianFactor per motion step (plus gtsam's BetweenFactorVector for the
velocity rows); the same rows as the CustomFactors of graph.factors (tests/test_smoother_batch.py).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import gtsam
import numpy as np

from georef_fg._numba import use_kernels
from georef_fg.estimators.base import EstimationResult
from georef_fg.estimators.graph import batch_kernels as bk
from georef_fg.estimators.graph import factors as fac
from georef_fg.estimators.graph.builder import EpochRecord, make_result, pose_and_cov
from georef_fg.estimators.graph.keys import X


def has_robust_noise(graph: gtsam.NonlinearFactorGraph) -> bool:
    """Does any factor use a robust (M-estimator) noise model? Then 0.5 |b|^2 of its linearisation is the
    IRLS-weighted error, not rho(e), and step acceptance needs graph.error()."""
    for i in range(graph.size()):
        f = graph.at(i)
        nm = f.noiseModel() if f is not None and hasattr(f, "noiseModel") else None
        if isinstance(nm, gtsam.noiseModel.Robust):
            return True
    return False


_TWO_PI = 2.0 * np.pi
_UNIT6 = gtsam.noiseModel.Unit.Create(6)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % _TWO_PI - np.pi


@dataclass
class PoseArrays:
    """X(0..K-1) and V(0..K-1) of a Values as arrays: R (K,3,3), t (K,3), Euler theta (K,3) (as
    tangent.euler_from_matrix), B = E(theta)^-1 R (K,3,3) (d theta / d omega_body, as in the Euler factors),
    v (K,6) (None when the Values hold no V)."""

    R: np.ndarray
    t: np.ndarray
    theta: np.ndarray
    B: np.ndarray
    v: np.ndarray | None

    @staticmethod
    def of(values: gtsam.Values, K: int, with_velocity: bool) -> "PoseArrays":
        from georef_fg.estimators.graph.keys import V

        R = np.empty((K, 3, 3))
        t = np.empty((K, 3))
        for k in range(K):
            T = values.atPose3(X(k))
            R[k] = T.rotation().matrix()
            t[k] = T.translation()
        v = np.array([values.atVector(V(k)) for k in range(K)]).reshape(K, 6) if with_velocity else None
        omega = np.arctan2(R[:, 2, 1], R[:, 2, 2])
        phi = np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0))
        kappa = np.arctan2(R[:, 1, 0], R[:, 0, 0])
        cp, sp, ck, sk = np.cos(phi), np.sin(phi), np.cos(kappa), np.sin(kappa)
        Ei = np.zeros((K, 3, 3))                         # tangent.inverse_rate_matrix, vectorised
        Ei[:, 0, 0], Ei[:, 0, 1] = ck / cp, sk / cp
        Ei[:, 1, 0], Ei[:, 1, 1] = -sk, ck
        Ei[:, 2, 0], Ei[:, 2, 1], Ei[:, 2, 2] = sp * ck / cp, sp * sk / cp, 1.0
        return PoseArrays(R, t, np.column_stack([omega, phi, kappa]), Ei @ R, v)


class PointBlocks:
    """Point-to-plane rows on fixed planes (model facades, DTM cells; no robust kernel), one block per pose:
    the rows of factors.point_plane_factor, linearised into one 6x6 normal-equation block per pose
    (batch_kernels, numba or its numpy reference) instead of one Python CustomFactor call each.

    index (B,) pose numbers k of X(k); per block points_b, normals (N_b,3), offsets, sigma_m (N_b,) and,
    optionally, groups (N_b,) plane numbers in [0, n_groups_b): then a block whose planes each have one normal
    is reduced once to per-plane moments (batch_kernels.plane_moments) and a linearisation costs O(planes);
    other blocks are evaluated point by point. Arrays are kept as given (not copied when C-contiguous float64).
    """

    def __init__(self, index: Sequence[int], points_b: Sequence[np.ndarray], normals: Sequence[np.ndarray],
                 offsets: Sequence[np.ndarray], sigma_m: Sequence[np.ndarray],
                 groups: Sequence[np.ndarray] | None = None, n_groups: Sequence[int] | None = None,
                 kernels: bool | None = None) -> None:
        def arr(a):
            return np.ascontiguousarray(a, dtype=float)

        self.kernels = use_kernels(kernels)
        self.index = np.asarray(index, dtype=np.int64)
        self.blocks = [(arr(p).reshape(-1, 3), arr(n).reshape(-1, 3), arr(d).reshape(-1), arr(s).reshape(-1))
                       for p, n, d, s in zip(points_b, normals, offsets, sigma_m)]
        self.per_point = list(range(len(self.blocks)))      # blocks evaluated point by point
        self.moments: tuple | None = None                    # (pose, normal, S0, c, C2, dbar, Dd, Cqd)
        if groups is not None:
            self._reduce(groups, n_groups)

    def _reduce(self, groups, n_groups) -> None:
        fn = bk.plane_moments if self.kernels else bk.plane_moments_numpy
        ng = np.asarray(n_groups, dtype=np.int64)
        off = np.zeros(ng.size + 1, dtype=np.int64)
        np.cumsum(ng, out=off[1:])
        T = int(off[-1])
        S0, c, C2, dbar = np.zeros(T), np.zeros((T, 3)), np.zeros((T, 3, 3)), np.zeros(T)
        Dd, Cqd, normal = np.zeros(T), np.zeros((T, 3)), np.zeros((T, 3))
        rest = []
        for b, ((pb, n, d, s), gi) in enumerate(zip(self.blocks, groups)):
            sl = slice(int(off[b]), int(off[b + 1]))
            if fn(pb, n, d, s, np.ascontiguousarray(gi, dtype=np.int64), int(ng[b]), S0[sl], c[sl], C2[sl],
                  dbar[sl], Dd[sl], Cqd[sl], normal[sl]):
                rest.append(b)                               # a plane with several normals: point by point
                S0[sl] = 0.0
        self.per_point = rest
        keep = S0 > 0
        if keep.any():
            pose = np.repeat(self.index, ng)[keep]
            self.moments = (pose, normal[keep], S0[keep], c[keep], C2[keep], dbar[keep], Dd[keep], Cqd[keep])

    def __len__(self) -> int:
        return int(self.index.size)

    def accumulate(self, pa: PoseArrays, G: np.ndarray, g: np.ndarray, f: np.ndarray) -> None:
        """Adds the blocks' (G, g, f) at the poses `pa` to the per-pose G (K,6,6), g (K,6), f (K,)."""
        if self.moments is not None:
            fn = bk.moment_normal_equations if self.kernels else bk.moment_normal_equations_numpy
            fn(pa.R, pa.t, *self.moments, G, g, f)
        fn = bk.point_plane_hessian if self.kernels else bk.point_plane_hessian_numpy
        for b in self.per_point:
            k = int(self.index[b])
            pb, n, d, s = self.blocks[b]
            f[k] += fn(pa.R[k], pa.t[k], pb, n, d, s, G[k], g[k])

    def sq_error(self, pa: PoseArrays) -> float:
        return float(sum(bk.point_plane_sq_error(pa.R[k], pa.t[k], pb, n, d, s)
                         for k, (pb, n, d, s) in zip(self.index.tolist(), self.blocks)))

    def factors(self) -> gtsam.NonlinearFactorGraph:
        """The same rows as factors.point_plane_factor CustomFactors (one per block)."""
        g = gtsam.NonlinearFactorGraph()
        for k, (pb, n, d, s) in zip(self.index.tolist(), self.blocks):
            g.add(fac.point_plane_factor(X(int(k)), pb, n, d, s))
        return g


class EulerPriorBlocks:
    """Pose information as factors.euler_pose_prior_factor (diagonal sigmas, no robust kernel), vectorised:
    e = [t - t_obs, wrap(theta(R) - theta_obs)], J = [[0, R], [E^-1 R, 0]].
    index (P,) pose numbers; t_obs, theta_obs (P,3); sigmas (P,6) [m x3, rad x3]."""

    def __init__(self, index: Sequence[int], t_obs, theta_obs, sigmas) -> None:
        self.index = np.asarray(index, dtype=np.int64)
        self.t_obs = np.asarray(t_obs, dtype=float).reshape(-1, 3)
        self.theta_obs = np.asarray(theta_obs, dtype=float).reshape(-1, 3)
        self.sigmas = np.asarray(sigmas, dtype=float).reshape(-1, 6)
        self.w = 1.0 / self.sigmas

    def __len__(self) -> int:
        return int(self.index.size)

    def _rows(self, pa: PoseArrays) -> tuple[np.ndarray, np.ndarray]:
        i = self.index
        e = np.concatenate([pa.t[i] - self.t_obs, _wrap(pa.theta[i] - self.theta_obs)], axis=1) * self.w
        J = np.zeros((i.size, 6, 6))
        J[:, 0:3, 3:6] = pa.R[i]
        J[:, 3:6, 0:3] = pa.B[i]
        return e, J * self.w[:, :, None]

    def accumulate(self, pa: PoseArrays, G: np.ndarray, g: np.ndarray, f: np.ndarray) -> None:
        """Adds the priors' (G, g, f) at the poses `pa` to the per-pose arrays."""
        e, J = self._rows(pa)
        np.add.at(G, self.index, np.einsum("pri,prj->pij", J, J))
        np.add.at(g, self.index, -np.einsum("pri,pr->pi", J, e))
        np.add.at(f, self.index, np.einsum("pr,pr->p", e, e))

    def sq_error(self, pa: PoseArrays) -> float:
        return float(np.sum(self._rows(pa)[0] ** 2))

    def factors(self) -> gtsam.NonlinearFactorGraph:
        g = gtsam.NonlinearFactorGraph()
        for j, k in enumerate(self.index):
            g.add(fac.euler_pose_prior_factor(X(int(k)), self.t_obs[j], self.theta_obs[j], self.sigmas[j]))
        return g


class MotionBlocks:
    """The constant-velocity factors (factors.constant_velocity_factor) with a diagonal Sigma_ww: between
    epochs k-1 and k (index (M,) = k), dt (M,), sigmas (M,12) sqrt(diag Sigma_ww),
    e = [t_k - t_k-1 - dt v_t, wrap(theta_k - theta_k-1 - dt v_theta), v_k - v_k-1]. Rows 0-5 are linearised
    vectorised into one JacobianFactor on (X(k-1), V(k-1), X(k)) per step; rows 6-11 (linear in V) are gtsam's
    own BetweenFactorVector (`native`, linearised in C++)."""

    def __init__(self, index: Sequence[int], dt: Sequence[float], sigmas) -> None:
        from georef_fg.estimators.graph.keys import V

        self.index = np.asarray(index, dtype=np.int64)
        self.dt = np.asarray(dt, dtype=float).reshape(-1)
        self.sigmas = np.asarray(sigmas, dtype=float).reshape(-1, 12)
        self.w = 1.0 / self.sigmas[:, 0:6]
        self.native = gtsam.NonlinearFactorGraph()
        for k, s in zip(self.index.tolist(), self.sigmas):
            self.native.add(gtsam.BetweenFactorVector(V(k - 1), V(k), np.zeros(6),
                                                      gtsam.noiseModel.Diagonal.Sigmas(s[6:12].copy())))

    def __len__(self) -> int:
        return int(self.index.size)

    def _errors(self, pa: PoseArrays) -> np.ndarray:
        """Whitened rows 0-5 (M,6)."""
        k1 = self.index
        k0 = k1 - 1
        dt = self.dt[:, None]
        e = np.empty((k1.size, 6))
        e[:, 0:3] = pa.t[k1] - pa.t[k0] - dt * pa.v[k0, 0:3]
        e[:, 3:6] = _wrap(pa.theta[k1] - pa.theta[k0] - dt * pa.v[k0, 3:6])
        return e * self.w

    def sq_error(self, pa: PoseArrays) -> float:
        """Rows 0-5 only (rows 6-11 are in `native`)."""
        return float(np.sum(self._errors(pa) ** 2))

    def linearize_into(self, linear: gtsam.GaussianFactorGraph, pa: PoseArrays) -> None:
        from georef_fg.estimators.graph.keys import V

        k1 = self.index
        k0 = k1 - 1
        m = k1.size
        b = -self._errors(pa)
        w6 = self.w[:, :, None]
        A0 = np.zeros((m, 6, 6))                 # w.r.t. X(k-1) [omega, v]
        A0[:, 0:3, 3:6] = -pa.R[k0]
        A0[:, 3:6, 0:3] = -pa.B[k0]
        A0 *= w6
        A2 = np.zeros((m, 6, 6))                 # w.r.t. X(k)
        A2[:, 0:3, 3:6] = pa.R[k1]
        A2[:, 3:6, 0:3] = pa.B[k1]
        A2 *= w6
        A1 = -self.dt[:, None, None] * np.eye(6)[None] * w6     # w.r.t. V(k-1)
        for j, (a, c) in enumerate(zip(k0.tolist(), k1.tolist())):
            linear.push_back(gtsam.JacobianFactor(X(a), A0[j], V(a), A1[j], X(c), A2[j], b[j], _UNIT6))

    def factors(self) -> gtsam.NonlinearFactorGraph:
        """All 12 rows as factors.constant_velocity_factor CustomFactors (instead of the blocks AND `native`)."""
        from georef_fg.estimators.graph.keys import V

        g = gtsam.NonlinearFactorGraph()
        for j, k in enumerate(self.index.tolist()):
            g.add(fac.constant_velocity_factor(X(k - 1), V(k - 1), X(k), V(k), float(self.dt[j]),
                                               np.diag(self.sigmas[j] ** 2)))
        return g


class BatchProblem:
    """A graph for :func:`solve`: gtsam factors plus blocks of the common factors on X(0..n_poses-1) /
    V(0..n_poses-1) (PointBlocks, EulerPriorBlocks, MotionBlocks) linearised vectorised in one pass: one
    HessianFactor per pose for its points and pose information, one JacobianFactor and one native
    BetweenFactorVector per motion step."""

    def __init__(self, factors: gtsam.NonlinearFactorGraph, n_poses: int = 0, points: PointBlocks | None = None,
                 priors: EulerPriorBlocks | None = None, motion: MotionBlocks | None = None) -> None:
        self.factors = factors
        self.n_poses = int(n_poses)
        self.blocks = [b for b in (points, priors, motion) if b is not None and len(b)]
        self.points, self.priors, self.motion = points, priors, motion

    def _arrays(self, values: gtsam.Values) -> PoseArrays:
        return PoseArrays.of(values, self.n_poses, self.motion is not None and len(self.motion) > 0)

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        linear = self.factors.linearize(values)
        if not self.blocks:
            return linear
        if self.motion is not None and len(self.motion):
            linear.push_back(self.motion.native.linearize(values))
        pa = self._arrays(values)
        G = np.zeros((self.n_poses, 6, 6))
        g = np.zeros((self.n_poses, 6))
        f = np.zeros(self.n_poses)
        has = np.zeros(self.n_poses, dtype=bool)
        for blk in (self.points, self.priors):
            if blk is not None and len(blk):
                blk.accumulate(pa, G, g, f)
                has[blk.index] = True
        for k in np.flatnonzero(has):
            linear.push_back(gtsam.HessianFactor(X(int(k)), G[k], g[k], float(f[k])))
        if self.motion is not None and len(self.motion):
            self.motion.linearize_into(linear, pa)
        return linear

    def error(self, values: gtsam.Values) -> float:
        e = float(self.factors.error(values))
        if self.blocks:
            if self.motion is not None and len(self.motion):
                e += float(self.motion.native.error(values))
            pa = self._arrays(values)
            e += 0.5 * sum(blk.sq_error(pa) for blk in self.blocks)
        return e

    def has_robust_noise(self) -> bool:
        return has_robust_noise(self.factors)

    def as_factor_graph(self) -> gtsam.NonlinearFactorGraph:
        """Everything as one NonlinearFactorGraph of gtsam / CustomFactors (gtsam's optimizers, Marginals)."""
        g = gtsam.NonlinearFactorGraph(self.factors)
        for blk in self.blocks:
            g.push_back(blk.factors())
        return g


@dataclass
class BatchSolution:
    """The optimum of a graph with the Bayes tree of its last linearisation (for the marginals).

    iterations: linearisations made (the LM fallback counts as one more); passes: Python passes over the graph
    (linearize, error); method: "gauss-newton" or "levenberg-marquardt".
    """

    values: gtsam.Values
    bayes_tree: gtsam.GaussianBayesTree
    error: float
    iterations: int
    passes: int
    method: str

    def marginal(self, key: int) -> np.ndarray:
        """Marginal covariance of one variable in its tangent space (as gtsam.Marginals(graph, values))."""
        return np.asarray(self.bayes_tree.marginalCovariance(key))


class _Linearised:
    """A graph linearised at `values`: its Bayes tree, the Gauss-Newton step, the error at `values` (exact:
    graph.error(); else the linear error at delta = 0, 0.5 |b|^2 of the whitened system) and the decrease of
    the linear model's error by the step (exact for a linear problem). The linear graph itself is not kept."""

    def __init__(self, graph, values: gtsam.Values, exact_error: bool) -> None:
        self.values = values
        linear = graph.linearize(values)
        self.bayes_tree = linear.eliminateMultifrontal()
        self.delta = self.bayes_tree.optimize()
        at_zero = float(linear.error(gtsam.VectorValues.Zero(self.delta)))
        self.predicted = at_zero - float(linear.error(self.delta))
        self.exact = exact_error
        self.error = float(graph.error(values)) if exact_error else at_zero
        self.passes = 2 if exact_error else 1


def solve(graph, initial: gtsam.Values, max_iterations: int = 50, rel_tol: float = 1e-10,
          exact_error: bool | None = None) -> BatchSolution:
    """Gauss-Newton from `initial` while the steps decrease the error; Levenberg-Marquardt from the last
    accepted point if a step does not (raises gtsam's RuntimeError on an indeterminate system).

    graph: a gtsam.NonlinearFactorGraph or anything with linearize(values) -> GaussianFactorGraph and
    error(values) (and optionally has_robust_noise()). One pass over the graph per iteration: the error at a
    point is 0.5 |b|^2 of the linearisation made there (exact for Gaussian noise models; exact_error, default:
    only with robust noise models, evaluates graph.error() too). Stops when a step's error decrease - actual,
    or predicted by the linear model (then the step is made without linearising again) - is <= rel_tol x
    error. The returned Bayes tree (the marginals) is that of the last linearisation: at the returned values,
    or one such negligible step before them (measured on the urban canyon: 3e-9 m / rad; the marginals then
    differ from gtsam.Marginals at the returned values by ~1e-9 relative).
    """
    if exact_error is None:
        exact_error = (graph.has_robust_noise() if hasattr(graph, "has_robust_noise")
                       else has_robust_noise(graph))
    exact = bool(exact_error)
    cur = _Linearised(graph, gtsam.Values(initial), exact)
    passes, iterations = cur.passes, 1
    for _ in range(int(max_iterations)):
        tol = max(cur.error, 1e-300)
        if not exact and cur.predicted <= rel_tol * tol:   # converged: make the negligible last step
            return BatchSolution(cur.values.retract(cur.delta), cur.bayes_tree, cur.error - cur.predicted,
                                 iterations, passes, "gauss-newton")
        cand = _Linearised(graph, cur.values.retract(cur.delta), exact)
        passes += cand.passes
        iterations += 1
        if not np.isfinite(cand.error) or cand.error > cur.error * (1.0 + 1e-12):
            values = _levenberg_marquardt(graph, cur.values, max_iterations, rel_tol)
            fin = _Linearised(graph, values, exact)
            return BatchSolution(fin.values, fin.bayes_tree, fin.error, iterations + 1,
                                 passes + fin.passes + 1, "levenberg-marquardt")
        decrease = cur.error - cand.error
        cur = cand
        if decrease <= rel_tol * tol:
            break
    return BatchSolution(cur.values, cur.bayes_tree, cur.error, iterations, passes, "gauss-newton")


def optimize(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, max_iterations: int = 50,
             rel_tol: float = 1e-10) -> gtsam.Values:
    """The optimum's values of :func:`solve`.

    Measured: gtsam's optimizer objects spend ~0.8 s per iteration on a 500-epoch graph of Python CustomFactors
    where linearize + solve take 0.12 s, so the plain steps come first.
    """
    return solve(graph, initial, max_iterations, rel_tol).values


def _levenberg_marquardt(graph, initial, max_iterations, rel_tol) -> gtsam.Values:
    if not isinstance(graph, gtsam.NonlinearFactorGraph):
        graph = graph.as_factor_graph()
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(int(max_iterations))
    p.setRelativeErrorTol(rel_tol)
    p.setAbsoluteErrorTol(1e-12)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, p).optimize()


def pose_marginals(solution: BatchSolution, K: int) -> list[np.ndarray]:
    """Tangent marginal covariances of X(0..K-1) from the solution's Bayes tree."""
    return [solution.marginal(X(k)) for k in range(K)]


def trajectory_result(name: str, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                      records: list[EpochRecord], runtime_s: float, complete: bool, iterations=None,
                      diagnostics: dict | None = None, covariances: bool = True,
                      marginals: list[np.ndarray] | None = None) -> EstimationResult:
    """Poses X(0..K-1) of `values` with their marginals: `marginals` (tangent, per pose) when given, else
    gtsam.Marginals(graph, values)."""
    K = len(records)
    marg = None
    if covariances and marginals is None:
        marg = gtsam.Marginals(graph, values)
    ts, ths, covs = [], [], []
    for k in range(K):
        if marginals is not None:
            cov = marginals[k]
        else:
            cov = np.asarray(marg.marginalCovariance(X(k))) if marg is not None else None
        t, th, C = pose_and_cov(values.atPose3(X(k)), cov)
        ts.append(t)
        ths.append(th)
        covs.append(C)
    its = [1] * K if iterations is None else list(iterations)
    return make_result(name, records, ts, ths, covs, its, runtime_s, complete, diagnostics or {})
