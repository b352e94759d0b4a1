"""The numba kernels of the IEKF (georef_fg.estimators.iekf_kernels) against the numpy reference path of
georef_fg.estimators.iekf (_FixedRows, _Run._update / _gate / _gate_pose / _posterior) and against
independent formulas: the normal equations, the rotation and its rates, the posterior, and whole runs (gates,
pose information outliers, empty epochs, a P^- that is not positive definite, a singular iteration matrix)."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from georef_fg._numba import NUMBA_AVAILABLE
from georef_fg.config import EstimationConfig, IEKFConfig
from georef_fg.conventions import euler_rate_jacobians, euler_to_matrix
from georef_fg.estimators import iekf as iekf_mod
from georef_fg.estimators import iekf_kernels as ik
from georef_fg.estimators.base import Epoch, PoseObservation
from georef_fg.estimators.iekf import IEKF, _FixedRows, _Run, rotation_jacobian9
from georef_fg.estimators.iekf_kernels import fixed_normal_equations
from test_iekf import (BOX, NearestPlaneAssigner, ctx_for, cv_truth, make_epochs, truth_initial)

pytestmark = pytest.mark.skipif(not NUMBA_AVAILABLE, reason="numba not importable (not installed, or GEOREF_FG_NO_NUMBA=1): only the numpy path runs")


def test_normal_equations_kernel_equals_explicit_rows():
    rng = np.random.default_rng(4)
    N = 300
    pb = rng.normal(size=(N, 3)) * 8
    n = rng.normal(size=(N, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    d = rng.normal(size=N) * 5
    sig = rng.uniform(0.01, 0.3, N)
    fr = _FixedRows(pb, n, d, sig)
    t, theta = np.array([3.0, -2.0, 1.5]), np.array([0.05, -0.1, 2.0])
    M9 = rotation_jacobian9(theta)
    got = fixed_normal_equations(fr.np9w, fr.E, fr.offw, t, M9)
    # independent: the rows from iekf.point_plane_rows (euler_to_matrix / euler_rate_jacobians)
    h, A, _ = iekf_mod.point_plane_rows(pb, n, d, t, theta)
    E = np.column_stack([A, h]) / sig[:, None]
    np.testing.assert_allclose(got, E.T @ E, rtol=1e-11, atol=1e-9)
    np.testing.assert_allclose(fr.normal_equations(t, M9, True), fr.normal_equations(t, M9, False),
                               rtol=1e-12, atol=1e-9)
    assert np.array_equal(got, got.T)


def test_rotation_and_rates_equal_the_conventions():
    Rk = np.empty((4, 3, 3))
    for theta in ([0.0, 0.0, 0.0], [0.3, -1.2, 2.9], [-2.0, 0.7, -0.4]):
        ik.rotation_and_rates(*theta, Rk)
        np.testing.assert_allclose(Rk[0], euler_to_matrix(np.array(theta)), rtol=0, atol=1e-15)
        for j, dR in enumerate(euler_rate_jacobians(np.array(theta))):
            np.testing.assert_allclose(Rk[1 + j], dR, rtol=0, atol=1e-15)
        M9 = rotation_jacobian9(np.array(theta))
        for j in range(4):
            np.testing.assert_array_equal(Rk[j].ravel(), M9[:, j])     # the same arithmetic


def test_posterior_kernel_equals_the_information_form():
    """P+ = L (I + L_o^T J L_o)^-1 L^T against the plain information form (P^-1 + E_o^T J E_o)^-1 and the
    numpy reference _Run._posterior."""
    rng = np.random.default_rng(11)
    u = 12
    A = rng.normal(size=(u, u))
    P = A @ A.T + 0.1 * np.eye(u)
    B = rng.normal(size=(6, 6))
    J = B @ B.T * 50.0
    L = np.empty((u, u))
    assert ik._cholesky(P, L)
    np.testing.assert_allclose(L, np.linalg.cholesky(P), rtol=1e-12, atol=1e-12)
    Pp = np.empty((u, u))
    assert ik._posterior(L, J, 6, Pp)
    Eo = np.zeros((6, u))
    Eo[:, :6] = np.eye(6)
    ref = np.linalg.inv(np.linalg.inv(P) + Eo.T @ J @ Eo)
    np.testing.assert_allclose(Pp, ref, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(Pp, _Run._posterior(P, J, slice(0, 6)), rtol=1e-10, atol=1e-13)
    assert np.array_equal(Pp, Pp.T)
    assert not ik._cholesky(-P, L)
    S, b, y = rng.normal(size=(6, 6)), rng.normal(size=6), np.empty(6)
    x_ref = np.linalg.solve(S, b)
    assert ik._solve(S.copy(), b.copy(), y)
    np.testing.assert_allclose(y, x_ref, rtol=1e-10, atol=1e-12)
    assert not ik._solve(np.zeros((6, 6)), b.copy(), y)


def _runs(eps, cfg, init, dt, **asg_kw):
    out = {}
    for kern in (False, True):
        out[kern] = IEKF(kernels=kern).run(eps, ctx_for(cfg, NearestPlaneAssigner(**asg_kw), init, dt))
    return out[False], out[True]


def _assert_same_run(r0, r1, pos_tol=1e-9):
    assert np.max(np.abs(r0.positions - r1.positions)) <= pos_tol
    assert np.max(np.abs(r0.euler_rad - r1.euler_rad)) <= pos_tol
    np.testing.assert_allclose(r0.covariances, r1.covariances, rtol=1e-7, atol=1e-15)
    np.testing.assert_array_equal(r0.iterations, r1.iterations)
    np.testing.assert_array_equal(r0.n_points, r1.n_points)
    np.testing.assert_array_equal(r0.n_planes, r1.n_planes)
    assert r0.assigned_plane_ids == r1.assigned_plane_ids
    for key in ("n_gated", "n_pose_blocks_gated", "n_rejected"):
        np.testing.assert_array_equal(r0.diagnostics[key], r1.diagnostics[key])


@pytest.mark.parametrize("gate", [None, 5.0])
def test_fused_epoch_equals_numpy_path_with_gates_outliers_and_empty_epochs(gate):
    """Whole runs, numpy path vs fused kernel: point outliers (30 cm off wall_w, gated once the pose has
    settled; a 5-sigma gate), pose information with a 50 m position outlier and a 40 deg orientation outlier
    (each gated as a block) and one with both (the whole observation dropped), epochs without points (pose
    information only: one linear update), an epoch without points and pose information (pure prediction)."""
    rng = np.random.default_rng(21)
    dt, K = 0.05, 30
    tr = cv_truth(K, dt)
    sp, so = 0.05, math.radians(0.5)
    eps = make_epochs(tr, dt, rng, n_per_plane=25, sigma=0.01, pose_sigma=(sp, so), empty=(7, 8, 20))
    out = []
    for k, e in enumerate(eps):
        pb = e.points_b.copy()
        if pb.shape[0]:
            pb[:8] += 0.3 * euler_to_matrix(tr.theta[k]).T @ BOX["wall_w"].n
        obs = e.pose_obs
        if k == 12:
            obs = PoseObservation(obs.t + np.array([50.0, 0, 0]), obs.theta, sp, so)
        elif k == 15:
            obs = PoseObservation(obs.t, obs.theta + np.radians([0, 0, 40.0]), sp, so)
        elif k == 17:
            obs = PoseObservation(obs.t + 50.0, obs.theta + 1.0, sp, so)
        elif k == 20:
            obs = None
        out.append(Epoch(e.index, e.time_s, pb, e.scanner_id, obs))
    cfg = EstimationConfig(iekf=IEKFConfig(innovation_gate_k=gate))
    r0, r1 = _runs(out, cfg, truth_initial(tr, (0.05, -0.03, 0.02), (0.2, -0.1, 0.3)), dt, sigma_model=0.01,
                   sigma_dtm=0.01)
    _assert_same_run(r0, r1)
    assert r0.iterations[20] == 0 and r0.iterations[7] == 1 and r0.iterations.max() >= 2
    if gate is not None:                         # the comparison covers the gates
        blocks = r0.diagnostics["n_pose_blocks_gated"]
        assert blocks[12] == 1 and blocks[15] == 1 and blocks[17] == 2
        g = r0.diagnostics["n_gated"]
        assert np.all(g[-5:] >= 8) and np.all(g[-5:] <= 10)


def _one_step(kernels: bool, P: np.ndarray, obs_sigma=(0.05, 0.01)):
    rng = np.random.default_rng(3)
    dt = 0.1
    tr = cv_truth(2, dt)
    eps = make_epochs(tr, dt, rng, n_per_plane=20, sigma=0.01, pose_sigma=obs_sigma)
    run = _Run(ctx_for(EstimationConfig(), NearestPlaneAssigner(), truth_initial(tr), dt), kernels)
    run.P = P.copy()
    info = run.step(eps[0])
    return run, info


def test_posterior_fallback_for_a_prior_that_is_not_positive_definite(monkeypatch):
    """P^- with a negative eigenvalue (rounding after a constraint projection, say): the kernel hands the
    posterior back to the jitter-lifted Cholesky of the numpy path; both paths give the same state."""
    rng = np.random.default_rng(8)
    V, _ = np.linalg.qr(rng.normal(size=(12, 12)))
    w = np.geomspace(1e-2, 1e-8, 12)
    w[-1] = -1e-12
    P = (V * w) @ V.T
    P = 0.5 * (P + P.T)
    L = np.empty((12, 12))
    assert not ik._cholesky(P, L)
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(P)
    r0, i0 = _one_step(False, P)
    calls = []
    ref = _Run._posterior
    monkeypatch.setattr(_Run, "_posterior", staticmethod(lambda *a: calls.append(1) or ref(*a)))
    r1, i1 = _one_step(True, P)
    assert calls == [1]                          # the kernel handed the posterior back
    np.testing.assert_allclose(r1.x, r0.x, rtol=0, atol=1e-10)
    np.testing.assert_allclose(r1.P, r0.P, rtol=1e-6, atol=1e-18)
    assert i0["iterations"] == i1["iterations"] >= 1


def test_singular_iteration_matrix_raises_like_the_numpy_path():
    """I + J P^-_oo singular (P^- = -I with unit pose weights, no points): LinAlgError on both paths, which
    IEKF.run turns into an EstimationError."""
    rng = np.random.default_rng(3)
    tr = cv_truth(1, 0.1)
    eps = make_epochs(tr, 0.1, rng, planes=(), pose_sigma=(1.0, 1.0))
    for kern in (False, True):
        run = _Run(ctx_for(EstimationConfig(), NearestPlaneAssigner(), truth_initial(tr), 0.1), kern)
        run.P = -np.eye(12)
        with pytest.raises(np.linalg.LinAlgError):
            run.step(eps[0])


def test_fixed_epoch_is_not_recompiled_in_a_run():
    """The warm-up compiles fixed_epoch and predict for the argument types a run passes: no compilation inside
    run()."""
    ik.warm_up()
    n0 = len(ik.fixed_epoch.signatures)
    assert len(ik.predict.signatures) == 1
    rng = np.random.default_rng(2)
    tr = cv_truth(6, 0.1)
    eps = make_epochs(tr, 0.1, rng, n_per_plane=10, pose_sigma=(0.1, 0.01), empty=(3,))

    class ReadOnly(NearestPlaneAssigner):          # an assigner handing out read-only / strided arrays
        def assign(self, points_b, pose, pose_cov):
            a = super().assign(points_b, pose, pose_cov)
            for v in (a.points_b, a.normals, a.offsets, a.sigma_m):
                v.flags.writeable = False
            return replace(a, normals=np.asfortranarray(a.normals))

    for asg in (NearestPlaneAssigner(), ReadOnly()):
        res = IEKF(kernels=True).run(eps, ctx_for(EstimationConfig(), asg, truth_initial(tr), 0.1))
        assert res.n_points.max() == 50            # 5 planes x 10 points
    assert len(ik.fixed_epoch.signatures) == n0 == 1 and len(ik.predict.signatures) == 1


def test_iekf_kernel_flag(monkeypatch):
    from test_assignment_kernels import _canyon_epochs
    from georef_fg.estimators.base import EstimationContext
    from georef_fg.objectspace.assignment import PlaneAssigner

    model, dtm, eps, init, dt = _canyon_epochs(40, 9)
    cfg = EstimationConfig()
    ctx = EstimationContext(cfg, PlaneAssigner(model, dtm, cfg.assignment, cfg.measurement, kernels=False),
                            init, dt, model)
    assert _Run(ctx, True).kernels and not _Run(ctx, False).kernels
    monkeypatch.setattr(iekf_mod, "USE_KERNELS", False)
    assert not _Run(ctx).kernels
    r0 = IEKF(kernels=False).run(eps, ctx)
    r1 = IEKF(kernels=True).run(eps, ctx)
    assert np.max(np.abs(r0.positions - r1.positions)) <= 1e-9
    assert np.max(np.abs(r0.euler_rad - r1.euler_rad)) <= 1e-9
    assert r0.n_points.min() > 50


def test_predict_kernel_equals_the_system_model():
    """iekf_kernels.predict with SystemModel's F, Q against SystemModel.predict (numpy), with an angle that
    wraps and a state with a constraint plane."""
    from georef_fg.config import ProcessNoise
    from georef_fg.estimators.state import StateLayout, SystemModel

    rng = np.random.default_rng(17)
    sm = SystemModel(ProcessNoise(form="white_acceleration"), 0.01)
    for lay in (StateLayout(), StateLayout(("w",))):
        u = lay.dim
        x = rng.normal(size=u)
        x[5], x[11] = 3.14, 5.0                      # kappa + dt * rate crosses pi: wrapped
        A = rng.normal(size=(u, u))
        P = A @ A.T
        for dt in (0.01, 0.05):
            xr, Pr = sm.predict(lay, x, P, dt)
            xk, Pk = ik.predict(x, P, *sm.matrices(lay, dt))
            np.testing.assert_allclose(xk, xr, rtol=0, atol=1e-14)
            np.testing.assert_allclose(Pk, Pr, rtol=1e-13, atol=1e-13)
            assert xr[5] < 0 and xk[5] < 0
