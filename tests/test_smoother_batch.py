"""The batch smoother's fast paths against their references: the vectorised point linearisation (numba kernel,
numpy, gtsam's linearisation of the CustomFactors), the one-pass Gauss-Newton solve and its Bayes-tree marginals
(gtsam's Levenberg-Marquardt and gtsam.Marginals), the assignment-change tracker (the dict reference), and the
reuse of a finished iSAM2 filter run (identical results, honest time accounting, refused for another context).
"""
from __future__ import annotations

import json
from dataclasses import replace

import gtsam
import numpy as np
import pytest

from georef_fg.config import ConstraintConfig
from georef_fg.estimators.base import Assignment, Epoch
from georef_fg.estimators.graph import batch_kernels as bk
from georef_fg.estimators.graph import factors as fac
from georef_fg.estimators.graph.batch import BatchProblem, solve
from georef_fg.estimators.graph.keys import X
from georef_fg.estimators.isam2_filter import ISAM2Filter
from georef_fg.estimators.smoother import (AssignmentTracker, BatchSmoother, assignment_change, build_problem,
                                           filter_run_mismatch)
from test_graph_synthetic import BOX_PLANES, make_config, make_ctx, make_scene

def bk_available() -> bool:
    from georef_fg._numba import NUMBA_AVAILABLE

    return NUMBA_AVAILABLE


CONSTRAINT_PLANES = BOX_PLANES[:2] + (("wall_n", BOX_PLANES[2][1], "constraint"),) + BOX_PLANES[3:]


def _random_blocks(rng, sizes):
    B = len(sizes)
    R = np.stack([gtsam.Rot3.RzRyRx(*rng.normal(0, 0.5, 3)).matrix() for _ in range(B)])
    t = rng.normal(0, 5, (B, 3))
    M = int(sum(sizes))
    n = rng.normal(size=(M, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    pb = rng.normal(0, 8, (M, 3))
    d = rng.normal(0, 10, M)
    sig = rng.uniform(0.01, 0.3, M)
    starts = np.r_[0, np.cumsum(sizes)].astype(np.int64)
    return R, t, pb, n, d, sig, starts


def test_point_hessian_kernel_numpy_and_gtsam_agree():
    rng = np.random.default_rng(11)
    sizes = [7, 0, 1, 40, 3]
    R, t, pb, n, d, sig, starts = _random_blocks(rng, sizes)
    for b, m in enumerate(sizes):
        s = slice(starts[b], starts[b + 1])
        args = (R[b], t[b], np.ascontiguousarray(pb[s]), np.ascontiguousarray(n[s]), d[s].copy(), sig[s].copy())
        G1, g1, G2, g2 = np.zeros((6, 6)), np.zeros(6), np.zeros((6, 6)), np.zeros(6)
        f1 = bk.point_plane_hessian(*args, G1, g1)
        f2 = bk.point_plane_hessian_numpy(*args, G2, g2)
        np.testing.assert_allclose(G1, G2, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(g1, g2, rtol=1e-12, atol=1e-9)
        assert f1 == pytest.approx(f2, rel=1e-12, abs=1e-12)
        assert f1 == pytest.approx(bk.point_plane_sq_error(*args), rel=1e-12, abs=1e-12)
        if m == 0:
            assert f1 == 0.0 and not G1.any()
            continue
        values = gtsam.Values()
        values.insert(X(b), gtsam.Pose3(gtsam.Rot3(R[b]), t[b]))
        factor = fac.point_plane_factor(X(b), pb[s], n[s], d[s], sig[s])
        info = np.asarray(factor.linearize(values).augmentedInformation())   # [A b]^T [A b], whitened
        mine = np.asarray(gtsam.HessianFactor(X(b), G1, g1, float(f1)).augmentedInformation())
        np.testing.assert_allclose(mine, info, rtol=1e-10, atol=1e-8 * np.abs(info).max())
        assert 0.5 * f1 == pytest.approx(factor.error(values), rel=1e-12)   # 0.5 f: the error there


@pytest.mark.parametrize("kernels", [True, False], ids=["numba", "numpy"])
def test_plane_moments_give_the_point_by_point_normal_equations(kernels):
    """Per-plane moments (centred sums) reproduce the per-point normal equations; a block whose plane has two
    normals is evaluated point by point."""
    from georef_fg.estimators.graph.batch import PointBlocks, PoseArrays

    rng = np.random.default_rng(5)
    K, blocks = 4, []
    for k in range(K):
        ng, N = 6, 200
        gi = rng.integers(0, ng, N)
        gi[gi == 2] = 3                                       # an empty plane group
        nrm = rng.normal(size=(ng, 3))
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        n = nrm[gi].copy()
        if k == 2:
            n[7] = -n[7]                                      # one plane with two normals: point by point
        pb = rng.normal(0, 15, (N, 3)) + [40.0, 3.0, 1.0]     # far from the body origin (cancellation test)
        d = rng.normal(0, 20, ng)[gi] + rng.normal(0, 0.02, N)
        blocks.append((k, pb, n, d, rng.uniform(0.02, 0.3, N), gi, ng))
    vals = gtsam.Values()
    for k in range(K):
        vals.insert(X(k), gtsam.Pose3(gtsam.Rot3.RzRyRx(*rng.normal(0, 0.4, 3)), rng.normal(0, 10, 3)))
    pa = PoseArrays.of(vals, K, with_velocity=False)
    cols = list(zip(*blocks))
    grouped = PointBlocks(cols[0], cols[1], cols[2], cols[3], cols[4], cols[5], cols[6], kernels=kernels)
    plain = PointBlocks(cols[0], cols[1], cols[2], cols[3], cols[4], kernels=kernels)
    assert grouped.per_point == [2] and grouped.moments is not None and plain.moments is None
    out1 = (np.zeros((K, 6, 6)), np.zeros((K, 6)), np.zeros(K))
    out2 = (np.zeros((K, 6, 6)), np.zeros((K, 6)), np.zeros(K))
    grouped.accumulate(pa, *out1)
    plain.accumulate(pa, *out2)
    for a, b in zip(out1, out2):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11 * np.abs(b).max())
    assert 0.5 * out1[2].sum() == pytest.approx(plain.factors().error(vals), rel=1e-11)


def _filtered(scene, cfg, t0_offset=0.2):
    ctx = make_ctx(scene, cfg, t0=scene.truth_t[0] + t0_offset)
    filt = ISAM2Filter(smoothed=False)
    filt.run(scene.epochs, ctx)
    return filt, ctx


@pytest.mark.parametrize("case", ["fixed", "constraint", "gap_and_wrap", "white_acceleration", "numpy"])
def test_vectorised_problem_linearises_like_the_custom_factor_graph(case, monkeypatch):
    """Every vectorised block against the builder's CustomFactors: constraint facades (not vectorised, mixed
    in), a gap in the epochs (another dt and Sigma_ww) with kappa crossing +-pi (angle wrapping), a
    non-diagonal Sigma_ww (motion stays CustomFactors), and the numpy reference of the point kernel."""
    planes = CONSTRAINT_PLANES if case == "constraint" else BOX_PLANES
    truth = None
    if case == "gap_and_wrap":
        from test_graph_synthetic import constant_velocity_truth

        truth = constant_velocity_truth(11, 0.1, theta0=(0.02, -0.01, np.pi - 0.12), w=(0.01, -0.005, 0.4))
    scene = make_scene(K=11 if truth is not None else 10, sigma_points=0.03, seed=4, planes=planes,
                       pose_obs_sigma=(0.5, 0.02), truth=truth)
    if case == "gap_and_wrap":
        del scene.epochs[4]                                   # a 0.2 s gap
        scene.truth_t = np.delete(scene.truth_t, 4, axis=0)
        scene.truth_theta = np.delete(scene.truth_theta, 4, axis=0)
    cfg = make_config()
    if case == "constraint":
        cfg = cfg.model_copy(update={"constraints": ConstraintConfig(facades=("wall_n",))})
    if case == "white_acceleration":
        cfg = cfg.model_copy(update={"process": cfg.process.model_copy(update={"form": "white_acceleration"})})
    if case == "numpy":
        import georef_fg.estimators.graph.batch as batch_mod

        monkeypatch.setattr(batch_mod, "use_kernels", lambda requested: False)
    filt, ctx = _filtered(scene, cfg)
    r = filt.run_data
    vec, v1 = build_problem(scene.epochs, ctx, r.assignments, r.values, r.builder.planes, vectorise=True)
    ref, v2 = build_problem(scene.epochs, ctx, r.assignments, r.values, r.builder.planes, vectorise=False)
    K = len(scene.epochs)
    assert vec.points is not None and len(vec.points) == K and not ref.blocks and len(vec.priors) == K
    assert vec.points.moments is not None and not vec.points.per_point     # the per-plane moments path
    assert vec.points.kernels is (case != "numpy" and bk_available())
    if case == "white_acceleration":
        assert vec.motion is None
    else:
        assert len(vec.motion) == K - 1
    if case == "gap_and_wrap":
        assert np.ptp(vec.motion.dt) > 0.05 and np.ptp(np.unwrap(scene.truth_theta[:, 2])) > 0.3
    assert vec.factors.size() < ref.factors.size()
    la, lb = vec.linearize(v1), ref.linearize(v2)
    rng = np.random.default_rng(2)
    da = la.eliminateMultifrontal().optimize()
    for trial in range(4):                     # the same quadratic form: equal errors at random steps
        delta = da
        if trial:
            delta = gtsam.VectorValues()
            for key in v1.keys():
                delta.insert(key, rng.normal(0, 1e-2, da.at(key).shape))
        assert la.error(delta) == pytest.approx(lb.error(delta), rel=1e-10)
    # the reference graph's point factors may themselves be compressed (sufficient statistics, A1): both sides
    # then sum squares through different cancellations, so the same 1e-10 as the quadratic forms above
    assert vec.error(v1) == pytest.approx(ref.factors.error(v2), rel=1e-10)
    assert vec.error(v1) == pytest.approx(vec.as_factor_graph().error(v1), rel=1e-12)
    s1, s2 = solve(vec, v1), solve(ref, v2)
    for k in range(K):
        np.testing.assert_allclose(s1.values.atPose3(X(k)).translation(), s2.values.atPose3(X(k)).translation(),
                                   atol=1e-9)
        np.testing.assert_allclose(s1.marginal(X(k)), s2.marginal(X(k)), rtol=1e-8, atol=1e-14)


def test_solve_equals_levenberg_marquardt_and_marginals_equal_gtsam():
    scene = make_scene(K=12, sigma_points=0.03, seed=8, pose_obs_sigma=(0.5, 0.02))
    filt, ctx = _filtered(scene, make_config())
    r = filt.run_data
    prob, v0 = build_problem(scene.epochs, ctx, r.assignments, r.values, r.builder.planes)
    g = prob.as_factor_graph()
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-14)
    p.setAbsoluteErrorTol(1e-14)
    lm = gtsam.LevenbergMarquardtOptimizer(g, v0, p).optimize()
    sol = solve(prob, v0, rel_tol=1e-14)
    assert sol.method == "gauss-newton" and sol.passes == sol.iterations   # one pass over the graph each
    assert g.error(sol.values) <= g.error(lm) * (1 + 1e-9)
    assert sol.error == pytest.approx(g.error(sol.values), rel=1e-9)
    marg = gtsam.Marginals(g, sol.values)
    for k in range(12):
        np.testing.assert_allclose(sol.values.atPose3(X(k)).translation(), lm.atPose3(X(k)).translation(),
                                   atol=1e-6)
        ref = marg.marginalCovariance(X(k))     # (the Bayes tree may be one negligible step before)
        np.testing.assert_allclose(sol.marginal(X(k)), ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())


def test_solve_with_robust_noise_uses_the_exact_error():
    scene = make_scene(K=8, sigma_points=0.03, seed=5, pose_obs_sigma=(0.5, 0.02))
    filt, ctx = _filtered(scene, make_config(robust_kernel="huber"))
    r = filt.run_data
    prob = BatchProblem(r.graph)
    assert prob.has_robust_noise()
    sol = solve(prob, r.values, rel_tol=1e-14)
    assert sol.passes == 2 * sol.iterations                          # linearize + error per iteration
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-14)
    p.setAbsoluteErrorTol(1e-14)
    lm = gtsam.LevenbergMarquardtOptimizer(r.graph, r.values, p).optimize()
    assert r.graph.error(sol.values) <= r.graph.error(lm) * (1 + 1e-9)
    for k in range(8):
        np.testing.assert_allclose(sol.values.atPose3(X(k)).translation(), lm.atPose3(X(k)).translation(),
                                   atol=1e-6)


def _reference_change(old, new):
    def rows(p):
        return np.ascontiguousarray(p, float).view(np.dtype((np.void, 24))).ravel().tolist()
    po = dict(zip(rows(old.points_b), (old.plane_ids[i] for i in old.plane_index)))
    pn = dict(zip(rows(new.points_b), (new.plane_ids[i] for i in new.plane_index)))
    return sum(1 for k, p in po.items() if pn.get(k) != p) + sum(1 for k in pn if k not in po), len(po)


@pytest.mark.parametrize("kernels", [True, False], ids=["numba", "numpy"])
def test_assignment_change_and_tracker_equal_the_dict_reference(kernels):
    rng = np.random.default_rng(3)
    for trial in range(150):
        P = np.round(rng.normal(size=(int(rng.integers(0, 50)), 3)), 1)   # rounding makes repeated points
        P[rng.random(len(P)) < 0.1] = 0.0
        ep = Epoch(0, 0.0, P, np.zeros(len(P), dtype=int))

        def draw():
            pts = P[rng.random(len(P)) < 0.7]
            if len(pts) and rng.random() < 0.2:
                pts = np.vstack([pts, pts[:2]])                     # a point twice
            if rng.random() < 0.1:
                pts = np.vstack([pts, [[9.9, 9.9, 9.9]]])           # not one of the epoch's points
            ids = tuple(rng.choice(list("abcdef"), size=int(rng.integers(1, 5)), replace=False))
            idx = rng.integers(0, len(ids), len(pts))
            return Assignment(pts, np.zeros_like(pts), np.zeros(len(pts)), np.ones(len(pts)), idx, ids,
                              ("model",) * len(ids))

        seq = [draw() for _ in range(4)]
        tracker = AssignmentTracker([ep], kernels=kernels)
        for a, b in zip(seq, seq[1:]):
            expected = _reference_change(a, b)
            assert assignment_change(a, b) == expected, trial
            assert tracker.change(0, a, b) == expected, trial


def test_reused_filter_gives_the_same_result_and_counts_its_time():
    scene = make_scene(K=15, sigma_points=0.03, seed=9, pose_obs_sigma=(0.5, 0.02))
    ctx = make_ctx(scene, make_config(), t0=scene.truth_t[0] + 0.2)
    own = BatchSmoother().run(scene.epochs, ctx)
    filt = ISAM2Filter()                               # as the pipeline runs it (with its smoothed solution)
    filt.run(scene.epochs, ctx)
    sm = BatchSmoother()
    sm.reuse_filter(filt)
    calls = []
    reused = sm.run(scene.epochs, ctx, progress=calls.append)
    assert own.diagnostics["filter_reused"] is False and reused.diagnostics["filter_reused"] is True
    assert sum(calls) == len(scene.epochs)             # the progress bar still reaches the end
    np.testing.assert_array_equal(reused.positions, own.positions)
    np.testing.assert_array_equal(reused.covariances, own.covariances)
    f_s = reused.diagnostics["filter_runtime_s"]
    assert f_s == filt.run_data.runtime_s and reused.runtime_s >= f_s
    # the offer is used once; the next run computes its own filter pass
    again = sm.run(scene.epochs, ctx)
    assert again.diagnostics["filter_reused"] is False


def test_filter_run_of_another_context_is_not_reused():
    scene = make_scene(K=6, sigma_points=0.03, seed=9, pose_obs_sigma=(0.5, 0.02))
    ctx = make_ctx(scene, make_config(), t0=scene.truth_t[0] + 0.2)
    filt = ISAM2Filter(smoothed=False)
    filt.run(scene.epochs, ctx)
    r = filt.run_data
    assert filter_run_mismatch(r, scene.epochs, ctx) is None
    other_cfg = replace(ctx, config=make_config(relinearize_threshold=0.05))
    assert "settings" in filter_run_mismatch(r, scene.epochs, other_cfg)
    assert "epochs" in filter_run_mismatch(r, scene.epochs[:4], ctx)
    moved = replace(ctx, initial=replace(ctx.initial, velocity_mps=ctx.initial.velocity_mps + 0.1))
    assert "start state" in filter_run_mismatch(r, scene.epochs, moved)
    sm = BatchSmoother()
    sm.reuse_filter(filt)
    res = sm.run(scene.epochs, other_cfg)
    assert res.diagnostics["filter_reused"] is False and "settings" in res.diagnostics["filter_not_reused"]
    full = ISAM2Filter(full_history=True, smoothed=False)
    full.run(scene.epochs, ctx)
    assert "graph" in filter_run_mismatch(full.run_data, scene.epochs, ctx)
    sm.reuse_filter(full)
    assert sm.run(scene.epochs, ctx).diagnostics["filter_reused"] is False


def test_pipeline_reuses_the_isam2_pass_and_adds_its_time(tmp_path):
    from georef_fg.config import EstimationConfig
    from georef_fg.pipeline import run
    from test_pipeline_run import FakeAssigner, make_dataset

    ds = make_dataset(tmp_path)
    both = run(ds, EstimationConfig(), ["isam2", "smoother"], tmp_path / "both", assigner=FakeAssigner())
    alone = run(ds, EstimationConfig(), ["smoother"], tmp_path / "alone", assigner=FakeAssigner())
    sb = json.loads((tmp_path / "both" / "summary.json").read_text())["estimators"]["smoother"]
    sa = json.loads((tmp_path / "alone" / "summary.json").read_text())["estimators"]["smoother"]
    assert sb["diagnostics"]["filter_reused"] is True and sa["diagnostics"]["filter_reused"] is False
    assert sb["runtime_s"] >= sb["diagnostics"]["filter_runtime_s"] + sb["diagnostics"]["smoothing_s"]
    np.testing.assert_allclose(both.results["smoother"].positions, alone.results["smoother"].positions,
                               atol=1e-12)
