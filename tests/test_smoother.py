"""Batch smoother: KF/filter equivalence of the last state, noise-free truth, re-assignment, accuracy."""
from __future__ import annotations

import numpy as np

from georef_fg.estimators.base import Assignment
from georef_fg.estimators.isam2_filter import ISAM2Filter
from georef_fg.estimators.registry import get_estimator
from georef_fg.estimators.smoother import BatchSmoother, assignment_change
from test_graph_synthetic import make_config, make_ctx, make_scene
from test_isam2_filter import kalman_filter, toy_problem


def test_registry_builds_smoother():
    assert isinstance(get_estimator("smoother"), BatchSmoother)


def test_linear_gaussian_toy_last_state_equals_kf_and_filter():
    scene, cfg, ctx = toy_problem()
    sm = BatchSmoother().run(scene.epochs, ctx)
    fi = ISAM2Filter(smoothed=False).run(scene.epochs, ctx)
    xs, Ps, _ = kalman_filter(scene, cfg, ctx)
    assert sm.complete and sm.epochs == len(scene.epochs)
    np.testing.assert_allclose(sm.positions[-1], xs[-1, :3], atol=1e-8)
    np.testing.assert_allclose(sm.euler_rad[-1], xs[-1, 3:], atol=1e-8)
    np.testing.assert_allclose(sm.positions[-1], fi.positions[-1], atol=1e-8)
    np.testing.assert_allclose(sm.covariances[-1], Ps[-1], rtol=1e-6, atol=1e-12)
    # smoothed covariances are never larger than the filtered ones
    assert np.all(np.diagonal(sm.covariances, axis1=1, axis2=2) <= np.diagonal(fi.covariances, axis1=1, axis2=2)
                  * (1 + 1e-9))


def test_noise_free_returns_truth_everywhere():
    scene = make_scene(K=20, sigma_points=0.0)
    ctx = make_ctx(scene, make_config())
    sm = BatchSmoother().run(scene.epochs, ctx)
    assert np.max(np.abs(sm.positions - scene.truth_t)) < 1e-6
    assert np.max(np.abs(sm.euler_rad - scene.truth_theta)) < 1e-6
    assert sm.diagnostics["assignment_change"][0] == 0.0 and sm.diagnostics["rounds"] == 1


def test_smoother_no_worse_than_filter_on_noisy_data():
    scene = make_scene(K=40, sigma_points=0.05, points_per_plane=6, seed=21, pose_obs_sigma=(0.3, 0.01))
    ctx = make_ctx(scene, make_config(), t0=scene.truth_t[0] + 0.3)
    fi = ISAM2Filter().run(scene.epochs, ctx)
    sm = BatchSmoother().run(scene.epochs, ctx)
    rmse = lambda r: np.sqrt(np.mean((r.positions - scene.truth_t) ** 2, axis=0))   # noqa: E731
    assert np.all(rmse(sm) <= rmse(fi) * 1.02 + 2e-3)
    # the filter's own smoothed trajectory is the same graph optimised once: equal to the smoother here
    np.testing.assert_allclose(fi.diagnostics["smoothed"].positions, sm.positions, atol=1e-6)


def test_assignment_change_counts_moved_added_dropped():
    pts = np.arange(12.0).reshape(4, 3)
    a = Assignment(pts[:3], np.zeros((3, 3)), np.zeros(3), np.ones(3), np.array([0, 0, 1]), ("a", "b"), ("model",) * 2)
    b = Assignment(pts[1:], np.zeros((3, 3)), np.zeros(3), np.ones(3), np.array([1, 0, 0]), ("a", "b"), ("model",) * 2)
    # point 0 dropped, point 1 moved a->b, point 2 stays b? (b index 0 -> "a": moved), point 3 added
    changed, total = assignment_change(a, b)
    assert total == 3 and changed == 4


def test_reassignment_round_when_assignment_changes():
    """An assigner that adds a plane after the first call forces a second round."""
    scene = make_scene(K=6, sigma_points=0.0)
    calls = {"n": 0}
    base = scene.assigner.assign

    def assign(points_b, pose, cov):
        calls["n"] += 1
        a = base(points_b, pose, cov)
        if calls["n"] <= len(scene.epochs):          # first pass (the filter): drop the DTM
            keep = a.plane_index < 4
            return Assignment(a.points_b[keep], a.normals[keep], a.offsets[keep], a.sigma_m[keep],
                              a.plane_index[keep], a.plane_ids, a.plane_kind)
        return a

    scene.assigner.assign = assign
    sm = BatchSmoother().run(scene.epochs, make_ctx(scene, make_config()))
    assert sm.diagnostics["rounds"] == 2 and sm.diagnostics["assignment_change"][0] > 0.01
    assert np.all(sm.n_points == 60)
    assert np.max(np.abs(sm.positions - scene.truth_t)) < 1e-6


def test_batch_optimize_equals_levenberg_marquardt():
    import gtsam

    from georef_fg.estimators.graph.batch import optimize
    from georef_fg.estimators.graph.keys import X

    scene = make_scene(K=12, sigma_points=0.03, seed=8, pose_obs_sigma=(0.5, 0.02))
    filt = ISAM2Filter(smoothed=False)
    filt.run(scene.epochs, make_ctx(scene, make_config(), t0=scene.truth_t[0] + 0.2))
    g, v0 = filt.run_data.graph, filt.run_data.values
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-14)
    p.setAbsoluteErrorTol(1e-14)
    lm = gtsam.LevenbergMarquardtOptimizer(g, v0, p).optimize()
    ours = optimize(g, v0, rel_tol=1e-14)
    assert g.error(ours) <= g.error(lm) * (1 + 1e-9)
    for k in range(12):
        np.testing.assert_allclose(ours.atPose3(X(k)).translation(), lm.atPose3(X(k)).translation(), atol=1e-6)
