"""The innovation gate at the prediction (estimators.innovation_gate): closed-form decisions, the innovation
variance against a numerical Jacobian, the pose blocks, and the iSAM2 filter with graph.innovation_gate_k
reproducing the gated IEKF (same decisions per epoch), fused loop = reference loop."""
from __future__ import annotations

import math

import numpy as np
import pytest

from georef_fg.config import deg
from georef_fg.conventions import Plane, Pose, euler_to_matrix
from georef_fg.estimators.base import Assignment, Epoch, PoseObservation
from georef_fg.estimators.innovation_gate import (chi2_threshold, gate_epoch, gate_points, gate_pose,
                                                  point_innovations)
from georef_fg.estimators.isam2_filter import ISAM2Filter
from test_graph_synthetic import BOX_PLANES, make_config, make_ctx, make_scene


def test_innovation_variance_matches_numerical_jacobian():
    rng = np.random.default_rng(11)
    n = 40
    pb = rng.uniform(-15, 15, size=(n, 3))
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    off = rng.uniform(-20, 20, size=n)
    sig = rng.uniform(0.01, 0.3, size=n)
    t, th = np.array([3.0, -1.0, 2.0]), np.array([0.1, -0.2, 1.3])
    L = rng.normal(size=(6, 6)) * 0.05
    P = L @ L.T + 1e-4 * np.eye(6)

    def h_of(x):
        q = pb @ euler_to_matrix(x[3:6]).T + x[0:3]
        return np.einsum("ij,ij->i", nrm, q) - off

    x0 = np.r_[t, th]
    A = np.empty((n, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = 1e-6
        A[:, j] = (h_of(x0 + e) - h_of(x0 - e)) / 2e-6
    h, s = point_innovations(pb, nrm, off, sig, t, th, P)
    np.testing.assert_allclose(h, h_of(x0), atol=1e-12)
    np.testing.assert_allclose(s, np.einsum("ij,jk,ik->i", A, P, A) + sig ** 2, rtol=1e-7, atol=1e-12)


def _one_plane_assignment(residuals, kinds=("model",)) -> Assignment:
    r = np.asarray(residuals, dtype=float)
    pts = np.c_[5.0 + r, np.linspace(-2, 2, r.size), np.full(r.size, 3.0)]   # body = world (identity pose)
    idx = np.zeros(r.size, dtype=int)
    if len(kinds) == 2:
        idx[r.size // 2:] = 1
    return Assignment(pts, np.tile([1.0, 0.0, 0.0], (r.size, 1)), np.full(r.size, 5.0), np.full(r.size, 0.02),
                      idx, tuple(f"p{j}" for j in range(len(kinds))), tuple(kinds))


def test_gate_points_closed_form_bound():
    """Plane x = 5 seen from the identity pose, P^- = 0.04 m^2 in x only: bound k sqrt(0.04 + 0.02^2)."""
    P = np.zeros((6, 6))
    P[0, 0] = 0.04
    bound = 3.0 * math.sqrt(0.04 + 0.02 ** 2)
    res = [0.0, bound - 1e-6, bound + 1e-6, -(bound - 1e-6), -(bound + 1e-6), 5.0]
    out, n = gate_points(_one_plane_assignment(res), np.zeros(3), np.zeros(3), P, 3.0)
    assert n == 3
    np.testing.assert_allclose(out.points_b[:, 0] - 5.0, [0.0, bound - 1e-6, -(bound - 1e-6)], atol=1e-12)
    assert out.plane_ids == ("p0",) and out.n_planes == 1
    # nothing outside: the same object back
    asg = _one_plane_assignment([0.0, 0.1])
    assert gate_points(asg, np.zeros(3), np.zeros(3), P, 3.0) == (asg, 0)


def test_gate_points_keeps_constraint_facade_points():
    P = np.diag([0.01] * 3 + [1e-6] * 3)
    asg = _one_plane_assignment([0.0, 2.0, 0.0, 2.0], kinds=("model", "constraint"))
    out, n = gate_points(asg, np.zeros(3), np.zeros(3), P, 3.0)
    assert n == 1
    np.testing.assert_array_equal(out.plane_index, [0, 1, 1])
    np.testing.assert_allclose(out.points_b[:, 0] - 5.0, [0.0, 0.0, 2.0])


def test_gate_points_drops_planes_left_without_points():
    """Plane p0 loses all its points: p1 becomes plane 0 (ids, kinds and indices consistent)."""
    P = np.diag([0.01] * 3 + [1e-6] * 3)
    asg = _one_plane_assignment([2.0, 2.0, 0.0, 0.1], kinds=("model", "dtm"))
    out, n = gate_points(asg, np.zeros(3), np.zeros(3), P, 3.0)
    assert n == 2 and out.plane_ids == ("p1",) and out.plane_kind == ("dtm",)
    np.testing.assert_array_equal(out.plane_index, [0, 0])
    np.testing.assert_allclose(out.points_b[:, 0] - 5.0, [0.0, 0.1])


def test_gate_pose_blocks():
    P = np.diag([0.09] * 3 + [deg(0.5) ** 2] * 3)
    s_t, s_th = 1.0, deg(2.0)
    lim_t = 3.0 * math.sqrt(0.09 + s_t ** 2)
    lim_th = 3.0 * math.sqrt(deg(0.5) ** 2 + s_th ** 2)
    t0, th0 = np.array([10.0, 20.0, 1.0]), np.array([0.0, 0.0, math.pi - 0.001])
    ok = PoseObservation(t0 + [lim_t - 1e-6, 0, 0], th0 + [0, 0, lim_th - 1e-6], s_t, s_th)
    assert gate_pose(ok, t0, th0, P, 3.0) == (ok, 0)          # kappa across +-pi: wrapped, still inside
    bad_t = PoseObservation(t0 + [0, -(lim_t + 1e-6), 0], th0, s_t, s_th)
    g, n = gate_pose(bad_t, t0, th0, P, 3.0)
    assert n == 1 and math.isinf(g.sigma_position_m) and g.sigma_orientation_rad == s_th
    bad_th = PoseObservation(t0, th0 + [lim_th + 1e-6, 0, 0], s_t, s_th)
    g, n = gate_pose(bad_th, t0, th0, P, 3.0)
    assert n == 1 and g.sigma_position_m == s_t and math.isinf(g.sigma_orientation_rad)
    both = PoseObservation(t0 + 10.0, th0 + 1.0, s_t, s_th)
    assert gate_pose(both, t0, th0, P, 3.0) == (None, 2)
    assert gate_pose(None, t0, th0, P, 3.0) == (None, 0)


def test_chi2_threshold_is_the_k_sigma_probability():
    assert chi2_threshold(3.0) == pytest.approx(14.1564, abs=1e-3)
    assert chi2_threshold(1.0, dof=1) == pytest.approx(1.0, rel=1e-9)      # P(|N| <= 1) = P(chi2_1 <= 1)
    assert chi2_threshold(2.0, dof=1) == pytest.approx(4.0, rel=1e-9)


def test_gate_pose_chi2_rule_closed_form():
    """S = P_bb + sigma^2 I = 1.09 I: one component 3.5 m off passes chi2 (3.5^2 / 1.09 = 11.2 <= 14.16) but not
    the component rule (bound 3 sqrt(1.09) = 3.13); 2.5 m on every axis passes the component rule but not chi2
    (18.75 / 1.09 = 17.2). With a correlated P the statistic uses the full inverse."""
    P = np.diag([0.09] * 3 + [1e-6] * 3)
    t0, th0 = np.zeros(3), np.zeros(3)
    one = PoseObservation(np.array([3.5, 0.0, 0.0]), th0, 1.0, 0.01)
    assert gate_pose(one, t0, th0, P, 3.0, "chi2") == (one, 0)
    assert gate_pose(one, t0, th0, P, 3.0, "components")[1] == 1
    every = PoseObservation(np.full(3, 2.5), th0, 1.0, 0.01)
    g, n = gate_pose(every, t0, th0, P, 3.0, "chi2")
    assert n == 1 and math.isinf(g.sigma_position_m)
    assert gate_pose(every, t0, th0, P, 3.0, "components") == (every, 0)
    Pc = P.copy()
    Pc[0:3, 0:3] = [[4.0, 3.9, 0.0], [3.9, 4.0, 0.0], [0.0, 0.0, 0.09]]   # east and north strongly correlated
    along = PoseObservation(np.array([6.0, 6.0, 0.0]), th0, 1.0, 0.01)     # along the correlation: small NIS
    across = PoseObservation(np.array([3.0, -3.0, 0.0]), th0, 1.0, 0.01)   # across it: large NIS
    S = Pc[0:3, 0:3] + np.eye(3)
    for obs in (along, across):
        nis = obs.t @ np.linalg.inv(S) @ obs.t
        assert (gate_pose(obs, t0, th0, Pc, 3.0, "chi2")[1] == 0) == (nis <= chi2_threshold(3.0))
    assert gate_pose(along, t0, th0, Pc, 3.0, "chi2")[1] == 0
    assert gate_pose(across, t0, th0, Pc, 3.0, "chi2")[1] == 1
    with pytest.raises(ValueError):
        gate_pose(one, t0, th0, P, 3.0, "mahalanobis")


def test_gate_epoch_replaces_pose_information_only_when_used():
    P = np.diag([0.01] * 3 + [1e-6] * 3)
    asg = _one_plane_assignment([0.0, 2.0])
    obs = PoseObservation(np.array([50.0, 0.0, 0.0]), np.zeros(3), 1.0, 0.01)
    ep = Epoch(index=0, time_s=0.0, points_b=asg.points_b, scanner_id=np.zeros(2, dtype=int), pose_obs=obs)
    pose = Pose(np.zeros(3), np.zeros(3))
    a, e, n = gate_epoch(asg, ep, pose, P, 3.0)
    assert n == 2 and a.n_points == 1 and math.isinf(e.pose_obs.sigma_position_m)
    a, e, n = gate_epoch(asg, ep, pose, P, 3.0, use_pose=False)
    assert n == 1 and e is ep


def _offset_facade_scene(offset_m: float, pose_obs):
    """Box scene whose wall_e is `offset_m` off in the model (points right, plane wrong) in every epoch."""
    scene = make_scene(K=30, sigma_points=0.02, points_per_plane=8, seed=23, pose_obs_sigma=pose_obs)
    for key, asg in list(scene.assigner.table.items()):
        off = asg.offsets.copy()
        off[asg.plane_index == 0] += offset_m
        scene.assigner.table[key] = Assignment(asg.points_b, asg.normals, off, asg.sigma_m, asg.plane_index,
                                               asg.plane_ids, asg.plane_kind)
    return scene


@pytest.mark.parametrize("pose_obs, rule", [(None, "components"), ((0.3, 0.01), "components"),
                                           ((0.3, 0.01), "chi2")])
def test_isam2_filter_with_gate_reproduces_gated_iekf(pose_obs, rule):
    """A facade 2 m off in the model: both filters gate its points in every epoch (2 m > 3 sigma of the
    prediction from epoch 0 on: Sigma_xx,0 0.5 m), with the same per-epoch counts, and agree as the ungated
    filters do (tests/test_isam2_vs_iekf.py); the gated estimate stays at the truth, the ungated one does not."""
    from georef_fg.config import IEKFConfig
    from georef_fg.estimators.iekf import IEKF

    scene = _offset_facade_scene(2.0, pose_obs)
    if pose_obs is not None:                  # a 5 m pose outlier burst in epochs 10-12: both gates drop it
        from dataclasses import replace
        scene.epochs[10:13] = [replace(e, pose_obs=replace(e.pose_obs, t=e.pose_obs.t + [5.0, 0.0, 0.0]))
                               for e in scene.epochs[10:13]]
    cfg = make_config(innovation_gate_k=3.0, pose_gate=rule)
    cfg = cfg.model_copy(update={"iekf": IEKFConfig(innovation_gate_k=3.0, pose_gate=rule)})
    ctx = make_ctx(scene, cfg, t0=scene.truth_t[0] + 0.1)
    a = IEKF().run(scene.epochs, ctx)
    b = ISAM2Filter(smoothed=False).run(scene.epochs, ctx)
    assert a.complete and b.complete
    n_iekf = a.diagnostics["n_gated"] + a.diagnostics["n_pose_blocks_gated"]
    np.testing.assert_array_equal(b.diagnostics["n_downweighted"], n_iekf)
    assert np.all(a.diagnostics["n_gated"] == 8)                  # wall_e's 8 points, every epoch
    if pose_obs is not None:
        assert np.all(a.diagnostics["n_pose_blocks_gated"][10:13] >= 1)
    np.testing.assert_array_equal(b.n_points, a.n_points)
    np.testing.assert_array_equal(b.n_planes, a.n_planes)         # wall_e is not counted as used
    d = np.linalg.norm(a.positions - b.positions, axis=1)
    err = np.linalg.norm(a.positions - scene.truth_t, axis=1)
    assert np.median(d) < 0.05 * np.sqrt(np.mean(err ** 2))
    assert np.max(err) < 0.05
    ungated = ISAM2Filter(smoothed=False).run(scene.epochs, make_ctx(scene, make_config(),
                                                                     t0=scene.truth_t[0] + 0.1))
    assert np.max(np.abs(ungated.positions[:, 0] - scene.truth_t[:, 0])) > 0.2


def test_fused_loop_equals_reference_loop_with_gate():
    """graph.fast_window applies the same gate: same decisions, same estimates to rounding."""
    from georef_fg.estimators.graph import fast_window

    scene = _offset_facade_scene(0.25, (0.3, deg(1.0)))
    ctx = make_ctx(scene, make_config(innovation_gate_k=2.5, relinearize_threshold=1e-3),
                   t0=scene.truth_t[0] + [0.3, -0.2, 0.1])
    a, b = ISAM2Filter(fused=False), ISAM2Filter(fused=True)
    ra, rb = a.run(scene.epochs, ctx), b.run(scene.epochs, ctx)
    assert isinstance(b.run_data, fast_window.FastRun) and not isinstance(a.run_data, fast_window.FastRun)
    assert ra.diagnostics["n_downweighted"].sum() > 0
    np.testing.assert_array_equal(rb.diagnostics["n_downweighted"], ra.diagnostics["n_downweighted"])
    np.testing.assert_array_equal(rb.n_points, ra.n_points)
    np.testing.assert_allclose(rb.positions, ra.positions, atol=1e-9)
    np.testing.assert_allclose(rb.covariances, ra.covariances, rtol=1e-7, atol=1e-14)
