"""The iSAM2 filter: Kalman filter equivalence on a linear-Gaussian toy problem, batch equivalence, noise-free
constant-velocity data, predicted covariance handed to the assigner, failures -> incomplete results."""
from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from georef_fg.config import deg
from georef_fg.estimators.graph import factors as fac
from georef_fg.estimators.graph.builder import GraphBuilder
from georef_fg.estimators.graph.keys import X
from georef_fg.estimators.isam2_filter import ISAM2Filter
from georef_fg.estimators.registry import get_estimator
from test_graph_synthetic import constant_velocity_truth, make_config, make_ctx, make_scene


def kalman_filter(scene, cfg, ctx):
    """Plain linear KF on the Euler state [t, theta, v_t, v_theta] with pose observations (thesis LKF)."""
    dt = scene.dt
    F = np.eye(12)
    F[0:6, 6:12] = dt * np.eye(6)
    Q = fac.process_noise_covariance(cfg.process, dt)
    P = fac.initial_covariance(cfg.initial)
    x = np.r_[ctx.initial.pose.t, ctx.initial.pose.theta, ctx.initial.velocity_mps, ctx.initial.angular_velocity_radps]
    H = np.hstack([np.eye(6), np.zeros((6, 6))])
    xs, Ps, Ppred = [], [], []
    for k, ep in enumerate(scene.epochs):
        if k > 0:
            x = F @ x
            P = F @ P @ F.T + Q
        Ppred.append(P[:6, :6].copy())
        po = ep.pose_obs
        Rm = np.diag([po.sigma_position_m ** 2] * 3 + [po.sigma_orientation_rad ** 2] * 3)
        z = np.r_[po.t, po.theta]
        S = H @ P @ H.T + Rm
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (z - H @ x)
        IKH = np.eye(12) - K @ H
        P = IKH @ P @ IKH.T + K @ Rm @ K.T          # Joseph form: symmetric, positive
        xs.append(x[:6].copy())
        Ps.append(P[:6, :6].copy())
    return np.array(xs), np.array(Ps), np.array(Ppred)


def toy_problem(K=25, seed=3):
    truth = constant_velocity_truth(K, 0.1, theta0=(0.01, -0.005, 0.02), w=(0.002, 0.001, -0.003))
    scene = make_scene(K=K, dt=0.1, planes=(), pose_obs_sigma=(0.05, deg(0.5)), seed=seed, truth=truth)
    cfg = make_config(relinearize_threshold=1e-12, max_extra_updates=12, tolerance=1e-13)
    ctx = make_ctx(scene, cfg, t0=scene.truth_t[0] + [0.1, -0.1, 0.05], theta0=scene.truth_theta[0] + 0.003)
    return scene, cfg, ctx


def test_registry_builds_isam2():
    assert isinstance(get_estimator("isam2"), ISAM2Filter)


def test_linear_gaussian_toy_equals_kalman_filter():
    scene, cfg, ctx = toy_problem()
    res = ISAM2Filter().run(scene.epochs, ctx)
    xs, Ps, Ppred = kalman_filter(scene, cfg, ctx)
    assert res.complete and res.epochs == len(scene.epochs)
    np.testing.assert_allclose(res.positions, xs[:, :3], atol=1e-8)
    np.testing.assert_allclose(res.euler_rad, xs[:, 3:], atol=1e-8)
    np.testing.assert_allclose(res.covariances, Ps, rtol=1e-6, atol=1e-12)
    # the assigner got the KF's predicted pose covariance (previous marginal propagated through F, plus Q)
    got = np.array([c for _, c in scene.assigner.calls])
    np.testing.assert_allclose(got, Ppred, rtol=1e-6, atol=1e-12)


def test_isam2_final_estimate_equals_batch_optimisation():
    scene = make_scene(K=15, sigma_points=0.02, pose_obs_sigma=(0.5, deg(2.0)))
    # iSAM2 relinearises only variables whose delta exceeds the threshold: 0.01 leaves ~1e-5 m, 1e-5 ~1e-7 m
    cfg = make_config(relinearize_threshold=1e-5)
    ctx = make_ctx(scene, cfg, t0=scene.truth_t[0] + 0.2)
    filt = ISAM2Filter(full_history=True)
    res = filt.run(scene.epochs, ctx)
    isam = filt.run_data.backend.isam
    graph = isam.getFactorsUnsafe()
    init = isam.getLinearizationPoint()
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    params.setMaxIterations(100)
    batch = gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize()
    sm = res.diagnostics["smoothed"]
    assert sm.name == "isam2-smoothed" and sm.epochs == res.epochs
    for k in range(len(scene.epochs)):
        pb = batch.atPose3(X(k))
        np.testing.assert_allclose(sm.positions[k], pb.translation(), atol=1e-6)
    # last smoothed state = last filtered state
    np.testing.assert_allclose(sm.positions[-1], res.positions[-1], atol=1e-6)
    assert np.all(np.isfinite(sm.covariances))


def test_noise_free_constant_velocity_returns_truth():
    scene = make_scene(K=25, sigma_points=0.0)
    cfg = make_config()
    ctx = make_ctx(scene, cfg, t0=scene.truth_t[0] + [0.1, -0.05, 0.08], theta0=scene.truth_theta[0] + 0.003)
    res = ISAM2Filter().run(scene.epochs, ctx)
    err_t = np.abs(res.positions - scene.truth_t)
    err_th = np.abs(res.euler_rad - scene.truth_theta)
    assert np.max(err_t[-5:]) < 1e-6 and np.max(err_th[-5:]) < 1e-6
    assert err_t[0].max() < 1e-2                 # points dominate even at the first epoch
    assert np.all(res.iterations >= 1) and np.all(res.iterations <= 1 + cfg.graph.max_extra_updates)
    assert np.all(res.n_points == 60) and np.all(res.n_planes == 5)


def test_filtered_sigmas_consistent_with_noise():
    """Monte-Carlo-free check: with point noise sigma the filtered covariance covers the errors (chi2 bound)."""
    scene = make_scene(K=30, sigma_points=0.02, seed=11)
    cfg = make_config()
    ctx = make_ctx(scene, cfg)
    res = ISAM2Filter().run(scene.epochs, ctx)
    e = np.hstack([res.positions - scene.truth_t, res.euler_rad - scene.truth_theta])
    nees = np.array([ei @ np.linalg.solve(C, ei) for ei, C in zip(e, res.covariances)])
    # mean NEES of 30 correlated 6-dof errors: well inside [0.3, 3] x 6 for a consistent filter
    assert 0.3 * 6 < nees.mean() < 3.0 * 6


def test_failure_becomes_incomplete_result(monkeypatch):
    scene = make_scene(K=6, planes=())            # no points, no pose information
    cfg = make_config()
    ctx = make_ctx(scene, cfg)
    orig = GraphBuilder.motion_factor

    def broken(self, k, dt=None):
        # epoch 3: X(3) only seen through points on one plane (3 of 6 dof) and not linked to X(2)
        if k == 3:
            pb = np.random.default_rng(0).normal(0, 3, (10, 3))
            return fac.point_plane_factor(X(k), pb, np.tile([0.0, 0.0, 1.0], (10, 1)), np.zeros(10),
                                          np.full(10, 0.1))
        return orig(self, k, dt)

    monkeypatch.setattr(GraphBuilder, "motion_factor", broken)
    res = ISAM2Filter(fused=False).run(scene.epochs, ctx)          # the gtsam-based loop uses motion_factor
    assert not res.complete and res.epochs == 3
    msg = res.diagnostics["error"]
    assert "epoch 3" in msg and "x3" in msg
    assert res.diagnostics["smoothed"].epochs == 3          # the graph of the epochs done
    np.testing.assert_allclose(res.positions, scene.truth_t[:3], atol=1e-9)   # no data: pure prediction


def test_progress_called_per_epoch():
    scene = make_scene(K=4)
    calls = []
    ISAM2Filter().run(scene.epochs, make_ctx(scene, make_config()), progress=calls.append)
    assert calls == [1, 1, 1, 1]


def test_robust_kernel_downweights_offset_facade():
    """One facade offset by 30 cm in the model: the Huber kernel per facade keeps the pose closer to the truth."""
    from test_graph_synthetic import BOX_PLANES
    from georef_fg.conventions import Plane

    planes = BOX_PLANES + (("wall_x", Plane(np.array([1.0, 0.0, 0.0]), -8.0), "model"),)
    scene = make_scene(K=10, sigma_points=0.01, seed=5, planes=planes)
    # shift wall_e's plane in every assignment (the "model" is wrong, the points are right)
    for key, asg in list(scene.assigner.table.items()):
        off = asg.offsets.copy()
        off[asg.plane_index == 0] += 0.3
        scene.assigner.table[key] = type(asg)(asg.points_b, asg.normals, off, asg.sigma_m, asg.plane_index,
                                              asg.plane_ids, asg.plane_kind)
    errs = {}
    for kernel in ("none", "huber"):
        res = ISAM2Filter().run(scene.epochs, make_ctx(scene, make_config(robust_kernel=kernel)))
        errs[kernel] = np.abs(res.positions[-1, 0] - scene.truth_t[-1, 0])
    assert errs["huber"] < 0.5 * errs["none"]


def test_window_backend_equals_full_history_isam2():
    """The default "window" filter (explicit marginalisation, previous state held) and one gtsam.ISAM2 over the
    whole history with the past held (noRelinKeys) are the same filter: same linearisation points, same
    relinearisation rule, same information. Noisy points and pose information, relinearisations happen."""
    scene = make_scene(K=30, sigma_points=0.05, points_per_plane=8, seed=17, pose_obs_sigma=(0.3, deg(1.0)))
    cfg = make_config(relinearize_threshold=1e-3)
    ctx = make_ctx(scene, cfg, t0=scene.truth_t[0] + [0.3, -0.2, 0.1], theta0=scene.truth_theta[0] + 0.01)
    a = ISAM2Filter(smoothed=False).run(scene.epochs, ctx)
    b = ISAM2Filter(full_history=True, smoothed=False).run(scene.epochs, ctx)
    assert a.complete and b.complete
    assert np.max(a.iterations) > 1                          # the initial offset makes it iterate
    np.testing.assert_array_equal(a.iterations, b.iterations)
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-9)
    np.testing.assert_allclose(a.euler_rad, b.euler_rad, atol=1e-10)
    np.testing.assert_allclose(a.covariances, b.covariances, rtol=1e-7, atol=1e-14)


def test_window_backend_close_to_fixed_lag_smoother_filter():
    """gtsam.IncrementalFixedLagSmoother with a lag of 1.5 epochs (the former backend): the same filter except that
    it may relinearise the state two epochs back once more; agreement far below the noise."""
    scene = make_scene(K=30, sigma_points=0.05, points_per_plane=8, seed=17, pose_obs_sigma=(0.3, deg(1.0)))
    ctx = make_ctx(scene, make_config(), t0=scene.truth_t[0] + 0.2)
    a = ISAM2Filter(smoothed=False).run(scene.epochs, ctx)
    b = ISAM2Filter(smoothed=False, backend="ifls").run(scene.epochs, ctx)
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-6)
    np.testing.assert_allclose(a.covariances, b.covariances, rtol=1e-5, atol=1e-12)


# -- the fused window loop (graph.fast_window) against the gtsam-based reference loop ------------------------------

def _fused_and_reference(scene, ctx):
    a = ISAM2Filter(fused=False)
    b = ISAM2Filter(fused=True)
    ra, rb = a.run(scene.epochs, ctx), b.run(scene.epochs, ctx)
    return a, b, ra, rb


@pytest.mark.parametrize("graph_kw, gap", [({"relinearize_threshold": 1e-3}, False),
                                           ({"relinearize_threshold": 1e-3, "relinearize_skip": 2}, False),
                                           ({}, True)])
def test_fused_loop_equals_reference_loop(graph_kw, gap):
    """Same filter (predictions, assignments, relinearisations, iterations, covariances) to rounding: noisy
    points and pose information, an initial offset that makes it iterate; a gap in the epoch stream (dt changes);
    relinearize_skip 2."""
    from georef_fg.estimators.graph import fast_window

    scene = make_scene(K=30, sigma_points=0.05, points_per_plane=8, seed=17, pose_obs_sigma=(0.3, deg(1.0)))
    if gap:
        scene.epochs[:] = [e if e.index < 15 else replace(e, time_s=e.time_s + 0.25) for e in scene.epochs]
    cfg = make_config(**graph_kw)
    ctx = make_ctx(scene, cfg, t0=scene.truth_t[0] + [0.3, -0.2, 0.1], theta0=scene.truth_theta[0] + 0.01)
    a, b, ra, rb = _fused_and_reference(scene, ctx)
    assert isinstance(b.run_data, fast_window.FastRun) and not isinstance(a.run_data, fast_window.FastRun)
    assert ra.complete and rb.complete
    assert np.max(ra.iterations) > 1
    np.testing.assert_array_equal(ra.iterations, rb.iterations)
    np.testing.assert_allclose(rb.positions, ra.positions, atol=1e-9)
    np.testing.assert_allclose(rb.euler_rad, ra.euler_rad, atol=1e-10)
    np.testing.assert_allclose(rb.covariances, ra.covariances, rtol=1e-7, atol=1e-14)
    np.testing.assert_array_equal(rb.n_points, ra.n_points)
    sa, sb = ra.diagnostics["smoothed"], rb.diagnostics["smoothed"]
    np.testing.assert_allclose(sb.positions, sa.positions, atol=1e-9)
    np.testing.assert_allclose(sb.covariances, sa.covariances, rtol=1e-7, atol=1e-14)


def test_fused_loop_graph_and_values_equal_reference():
    """The graph and values a FastRun makes on request: the reference loop's factors (same count, same error at
    any values) and filtered values."""
    scene = make_scene(K=12, sigma_points=0.05, points_per_plane=8, seed=3, pose_obs_sigma=(0.3, deg(1.0)))
    ctx = make_ctx(scene, make_config(), t0=scene.truth_t[0] + 0.1)
    a, b, _, _ = _fused_and_reference(scene, ctx)
    ga, gb = a.run_data.graph, b.run_data.graph
    va, vb = a.run_data.values, b.run_data.values
    assert ga.size() == gb.size() and va.size() == vb.size()
    for k in range(12):
        np.testing.assert_allclose(vb.atPose3(X(k)).matrix(), va.atPose3(X(k)).matrix(), atol=1e-9)
    assert gb.error(va) == pytest.approx(ga.error(va), rel=1e-9)
    assert gb.error(vb) == pytest.approx(ga.error(vb), rel=1e-9)


def test_fused_loop_not_used_with_robust_kernel_or_constraints():
    from georef_fg.estimators.graph import fast_window

    scene = make_scene(K=3)
    assert fast_window.applies(make_ctx(scene, make_config()))
    assert not fast_window.applies(make_ctx(scene, make_config(robust_kernel="huber")))
    assert not fast_window.applies(make_ctx(scene, make_config(robust_pose_prior=True)))
    f = ISAM2Filter()
    f.run(scene.epochs, make_ctx(scene, make_config(robust_kernel="huber")))
    assert not isinstance(f.run_data, fast_window.FastRun)


def test_fused_loop_failure_becomes_incomplete_result(monkeypatch):
    """A zero pivot inside the fused update at epoch 3: EstimationError naming epoch and variable, the epochs
    before kept, complete False."""
    from georef_fg.estimators.graph import fast_window

    scene = make_scene(K=6)
    ctx = make_ctx(scene, make_config())
    orig = fast_window._k.window_epoch
    calls = []

    def broken(p, *args):
        out = orig(p, *args)
        calls.append(1)
        return (*out[:-1], 18) if len(calls) == 4 else out    # epoch 3: the first pivot of V(3)

    monkeypatch.setattr(fast_window._k, "window_epoch", broken)
    f = ISAM2Filter(fused=True)
    res = f.run(scene.epochs, ctx)
    assert isinstance(f.run_data, fast_window.FastRun)
    assert not res.complete and res.epochs == 3
    msg = res.diagnostics["error"]
    assert "epoch 3" in msg and "v3" in msg and "Indeterminant" in msg
    assert res.diagnostics["smoothed"].epochs == 3
