"""IEKF: Jacobians, equivalence with the (E)KF, noise-free truth recovery on a box, constraint facades, NEES.

All geometry is synthetic: a rectangular courtyard (four walls + ground) with exact planes, a constant-velocity
truth, points sampled on the planes and expressed in the body frame, and a nearest-plane fake assigner.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy import stats

from georef_fg.config import ConstraintConfig, EstimationConfig, IEKFConfig, ProcessNoise
from georef_fg.conventions import Plane, Pose, euler_rate_jacobians, euler_to_matrix
from georef_fg.estimators.base import Assignment, Epoch, EstimationContext, InitialState, PoseObservation
from georef_fg.estimators.iekf import (IEKF, Constraints, _FixedRows, _PlaneRows, _Run, init_plane,
                                       point_plane_rows, project_constraints, rotation_jacobian9)
from georef_fg.estimators.lkf import LKF
from georef_fg.estimators.registry import get_estimator
from georef_fg.estimators.state import StateLayout

# ------------------------------------------------------------------------------------------ synthetic scene

#: the box: walls x = -6, x = 7, y = -20, y = 25 (normals outward), ground z = 0 (normal up)
BOX = {
    "wall_w": Plane(np.array([-1.0, 0, 0]), 6.0),
    "wall_e": Plane(np.array([1.0, 0, 0]), 7.0),
    "wall_s": Plane(np.array([0, -1.0, 0]), 20.0),
    "wall_n": Plane(np.array([0, 1.0, 0]), 25.0),
    "ground": Plane(np.array([0, 0, 1.0]), 0.0),
}
#: patches (ranges of the two in-plane coordinates) where points are sampled, away from the box edges
_PATCH = {"wall_w": ("yz", (-10, 15), (2.0, 6)), "wall_e": ("yz", (-10, 15), (2.0, 6)),
          "wall_s": ("xz", (-4, 5), (2.0, 6)), "wall_n": ("xz", (-4, 5), (2.0, 6)),
          "ground": ("xy", (-4, 5), (-10, 15))}


def sample_plane_points(pid: str, n: int, rng: np.random.Generator) -> np.ndarray:
    axes, (a0, a1), (b0, b1) = _PATCH[pid]
    pl = BOX[pid]
    p = np.zeros((n, 3))
    ia, ib = "xyz".index(axes[0]), "xyz".index(axes[1])
    ic = 3 - ia - ib
    p[:, ia] = rng.uniform(a0, a1, n)
    p[:, ib] = rng.uniform(b0, b1, n)
    p[:, ic] = (pl.d - pl.n[ia] * p[:, ia] - pl.n[ib] * p[:, ib]) / pl.n[ic]
    return p


@dataclass
class Truth:
    t: np.ndarray      # (K,3)
    theta: np.ndarray  # (K,3)
    v: np.ndarray      # (3,)
    w: np.ndarray      # (3,)


def cv_truth(K: int, dt: float) -> Truth:
    v = np.array([0.2, 1.5, 0.05])
    w = np.radians([0.5, -0.3, 2.0])
    k = np.arange(K)[:, None] * dt
    return Truth(np.array([0.5, -2.0, 1.6]) + k * v, np.radians([1.0, -2.0, 80.0]) + k * w, v, w)


def make_epochs(truth: Truth, dt: float, rng: np.random.Generator, n_per_plane: int = 40, sigma: float = 0.0,
                planes=tuple(BOX), pose_sigma: tuple[float, float] | None = None, empty=()) -> list[Epoch]:
    eps = []
    for k in range(truth.t.shape[0]):
        R = euler_to_matrix(truth.theta[k])
        pts = []
        for pid in planes:
            pw = sample_plane_points(pid, n_per_plane, rng)
            if sigma:
                pw = pw + rng.normal(0, sigma, (n_per_plane, 1)) * BOX[pid].n
            pts.append(pw)
        pw = np.concatenate(pts) if pts and k not in empty else np.zeros((0, 3))
        pb = (pw - truth.t[k]) @ R
        obs = None
        if pose_sigma is not None:
            sp, so = pose_sigma
            obs = PoseObservation(truth.t[k] + rng.normal(0, sp, 3), truth.theta[k] + rng.normal(0, so, 3), sp, so)
        eps.append(Epoch(k, k * dt, pb, np.zeros(pb.shape[0], dtype=int), obs))
    return eps


class NearestPlaneAssigner:
    """Assigns each point to the nearest BOX plane (|distance| <= gate) given the pose; kinds: ground -> dtm,
    ids in `constraint` -> constraint, else model."""

    def __init__(self, sigma_model=0.02, sigma_dtm=0.03, gate=0.5, constraint=(), planes=tuple(BOX)):
        self.ids = tuple(planes)
        self.N = np.array([BOX[i].n for i in self.ids])
        self.d = np.array([BOX[i].d for i in self.ids])
        self.kind = tuple("constraint" if i in constraint else ("dtm" if i == "ground" else "model")
                          for i in self.ids)
        self.sig = np.array([sigma_dtm if k == "dtm" else sigma_model for k in self.kind])
        self.gate = gate
        self.calls = 0

    def assign(self, points_b, pose: Pose, pose_cov) -> Assignment:
        self.calls += 1
        assert pose_cov.shape == (6, 6)
        pw = pose.transform(points_b)
        dist = pw @ self.N.T - self.d
        j = np.argmin(np.abs(dist), axis=1)
        ok = np.abs(dist[np.arange(len(j)), j]) <= self.gate
        j = j[ok]
        used, inv = np.unique(j, return_inverse=True)
        return Assignment(points_b[ok], self.N[j], self.d[j], self.sig[j], inv.astype(int),
                          tuple(self.ids[u] for u in used), tuple(self.kind[u] for u in used),
                          n_rejected=int((~ok).sum()))


class EmptyAssigner:
    def assign(self, points_b, pose, pose_cov) -> Assignment:
        return Assignment.empty()


def truth_initial(tr: Truth, dpos=(0, 0, 0), dth=(0, 0, 0)) -> InitialState:
    return InitialState(Pose(tr.t[0] + np.asarray(dpos), tr.theta[0] + np.radians(dth)), tr.v.copy(), tr.w.copy())


def ctx_for(cfg, assigner, init, dt, model=None) -> EstimationContext:
    return EstimationContext(cfg, assigner, init, dt, model)


# ------------------------------------------------------------------------------------------ Jacobians

def _num_jac(f, x, eps=1e-6):
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = eps
        cols.append((f(x + e) - f(x - e)) / (2 * eps))
    return np.stack(cols, axis=-1)


def test_point_plane_jacobians_match_central_differences(rng):
    pb = rng.normal(0, 5, (30, 3))
    n = rng.normal(size=(30, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = rng.normal(0, 3, 30)
    for theta in (np.radians([3.0, -7.0, 120.0]), np.radians([0.0, 89.0, -179.0]), np.zeros(3)):
        t = np.array([1.0, -2.0, 0.5])
        h, A_pose, A_plane = point_plane_rows(pb, n, d, t, theta)
        num_pose = _num_jac(lambda p: point_plane_rows(pb, n, d, p[:3], p[3:])[0], np.concatenate([t, theta]))
        np.testing.assert_allclose(A_pose, num_pose, atol=1e-7)

        def by_plane(nd):
            return np.array([point_plane_rows(pb[i:i + 1], nd[None, :3], nd[3:], t, theta)[0][0]
                             for i in range(3)])
        for i in range(3):
            num_pl = _num_jac(lambda nd: by_plane(nd), np.append(n[i], d[i]))[i]
            h_i, _, Ap = point_plane_rows(pb[i:i + 1], n[i:i + 1], d[i:i + 1], t, theta)
            np.testing.assert_allclose(Ap[0], num_pl, atol=1e-7)
        # the fast rotation/Jacobian table equals the conventions' functions
        R, dR = euler_to_matrix(theta), euler_rate_jacobians(theta)
        M9 = rotation_jacobian9(theta)
        np.testing.assert_allclose(M9, np.column_stack([R.ravel()] + [g.ravel() for g in dR]), atol=1e-15)
        # the precomputed, whitened fast path gives the same rows
        fr = _FixedRows(pb, n, d, np.full(30, 0.1))
        hf, Af = fr.rows(t, M9)
        E = fr.whitened(t, M9)
        np.testing.assert_allclose(E, np.column_stack([A_pose, h]) / 0.1, atol=1e-10)
        np.testing.assert_allclose(hf, h, atol=1e-12)
        np.testing.assert_allclose(Af, A_pose, atol=1e-12)


def test_plane_state_rows_match_central_differences(rng):
    lay = StateLayout().with_plane("a").with_plane("b")
    x = rng.normal(0, 0.3, lay.dim)
    x[lay.rot] = np.radians([2.0, -4.0, 60.0])
    for c in range(2):
        nn = rng.normal(size=3)
        x[lay.normal(c)] = nn / np.linalg.norm(nn)
    pb = rng.normal(0, 4, (12, 3))
    cidx = np.array([0, 1] * 6)
    pr = _PlaneRows(pb, cidx, np.full(12, 0.05))

    def h_of(xx):
        return pr.rows(lay, xx, rotation_jacobian9(xx[lay.rot]))[0]
    h, A = pr.rows(lay, x, rotation_jacobian9(x[lay.rot]))
    np.testing.assert_allclose(A, _num_jac(h_of, x), atol=1e-7)
    # independent: the generic rows with each point's plane taken from the state
    n_pts = np.array([x[lay.normal(c)] for c in cidx])
    d_pts = np.array([x[lay.offset(c)] for c in cidx])
    h2, A_pose, A_plane = point_plane_rows(pb, n_pts, d_pts, x[lay.pos], x[lay.rot])
    np.testing.assert_allclose(h, h2, atol=1e-12)
    np.testing.assert_allclose(A[:, :6], A_pose, atol=1e-12)
    # whitened rows in the observed space [pose, planes | h] / sigma
    E = pr.whitened(lay, x, rotation_jacobian9(x[lay.rot]))
    np.testing.assert_allclose(E[:, :6], A_pose / 0.05, atol=1e-10)
    np.testing.assert_allclose(E[:, 6:-1], A[:, 12:] / 0.05, atol=1e-10)
    np.testing.assert_allclose(E[:, -1], h / 0.05, atol=1e-10)
    assert np.all(A[:, lay.vel] == 0) and np.all(A[:, lay.angvel] == 0)
    assert np.all(A[cidx == 0][:, lay.plane(1)] == 0)


def test_plane_init_jacobians_and_fit_covariance(rng):
    lay = StateLayout()
    x = np.zeros(12)
    x[lay.pos] = [1.0, 2.0, 1.5]
    x[lay.rot] = np.radians([2.0, -1.0, 75.0])
    pw = sample_plane_points("wall_w", 25, rng)
    R = euler_to_matrix(x[lay.rot])
    pb = (pw - x[lay.pos]) @ R
    sig = np.full(25, 0.02)
    plane, cross, cov = init_plane(pb, sig, lay, x, np.eye(12), BOX["wall_w"].n)
    np.testing.assert_allclose(plane, np.append(BOX["wall_w"].n, BOX["wall_w"].d), atol=1e-12)

    def fit(xx):
        return init_plane(pb, sig, lay, xx, np.eye(12), BOX["wall_w"].n)[0]
    Jx = _num_jac(fit, x)
    np.testing.assert_allclose(cross, Jx, atol=1e-6)    # P = I: the cross-covariance is J_x itself
    # fit part: sigma^2 J_l J_l^T with J_l the derivative w.r.t. each point's offset along the normal
    n_b = R.T @ BOX["wall_w"].n

    def fit_l(off):
        return init_plane(pb + off[:, None] * n_b, sig, lay, x, np.eye(12), BOX["wall_w"].n)[0]
    Jl = _num_jac(fit_l, np.zeros(25))
    np.testing.assert_allclose(cov - cross @ cross.T, 0.02**2 * Jl @ Jl.T, rtol=1e-6, atol=1e-12)
    # collinear points are refused
    line = pw[:1] + np.outer(np.linspace(0, 3, 10), [0, 1, 0.2])
    assert init_plane((line - x[lay.pos]) @ R, np.full(10, 0.02), lay, x, np.eye(12), BOX["wall_w"].n) is None
    noisy = line + rng.normal(0, 0.02, line.shape)          # one noisy scan line: still not a plane
    assert init_plane((noisy - x[lay.pos]) @ R, np.full(10, 0.02), lay, x, np.eye(12), BOX["wall_w"].n) is None
    assert init_plane(pb[:3], sig[:3], lay, x, np.eye(12), BOX["wall_w"].n) is None   # too few points


# ------------------------------------------------------------------------------------------ equivalences

def test_registry_constructs_iekf():
    assert isinstance(get_estimator("iekf"), IEKF)


@pytest.mark.parametrize("kernels", [False, True])
def test_pose_only_iekf_equals_lkf(rng, kernels):
    dt, K = 0.01, 60
    tr = cv_truth(K, dt)
    eps = make_epochs(tr, dt, rng, planes=(), pose_sigma=(1.0, math.radians(5.0)))
    eps = [e if k % 4 else Epoch(e.index, e.time_s, e.points_b, e.scanner_id, None) for k, e in enumerate(eps)]
    init = truth_initial(tr, (0.3, -0.2, 0.1), (0.1, 0.1, -0.2))
    for iters in (1, 10):
        cfg = EstimationConfig(iekf=IEKFConfig(max_iterations=iters))
        a = LKF().run(eps, ctx_for(cfg, EmptyAssigner(), init, dt))
        b = IEKF(kernels=kernels).run(eps, ctx_for(cfg, EmptyAssigner(), init, dt))
        np.testing.assert_allclose(b.positions, a.positions, atol=1e-10)
        np.testing.assert_allclose(b.euler_rad, a.euler_rad, atol=1e-10)
        np.testing.assert_allclose(b.covariances, a.covariances, atol=1e-10)
        assert set(b.iterations.tolist()) == {0, 1}   # linear rows: one iteration; no rows: prediction


@pytest.mark.parametrize("kernels", [False, True])
def test_one_iteration_equals_covariance_form_ekf(rng, kernels):
    """One IEKF iteration in information form == the EKF update K = P A^T (A P A^T + S)^-1 (Joseph form)."""
    dt = 0.1
    tr = cv_truth(2, dt)
    eps = make_epochs(tr, dt, rng, n_per_plane=15, sigma=0.02, pose_sigma=(0.5, math.radians(2.0)))
    init = truth_initial(tr, (0.05, -0.03, 0.02), (0.2, -0.1, 0.3))
    cfg = EstimationConfig(iekf=IEKFConfig(max_iterations=1))
    asg = NearestPlaneAssigner()
    run = _Run(ctx_for(cfg, asg, init, dt), kernels)
    lay = run.layout
    x0, P0 = run.x.copy(), run.P.copy()
    a = asg.assign(eps[0].points_b, Pose(x0[:3], x0[3:6]), P0[:6, :6])
    run.step(eps[0])
    h, A6, _ = point_plane_rows(a.points_b, a.normals, a.offsets, x0[lay.pos], x0[lay.rot])
    o = eps[0].pose_obs
    A = np.zeros((a.n_points + 6, 12))
    A[:a.n_points, :6] = A6
    A[a.n_points:, :6] = np.eye(6)
    w = np.concatenate([h, x0[:6] - np.concatenate([o.t, o.theta])])
    S = np.diag(np.concatenate([a.sigma_m**2, [o.sigma_position_m**2] * 3, [o.sigma_orientation_rad**2] * 3]))
    Kg = P0 @ A.T @ np.linalg.inv(A @ P0 @ A.T + S)
    x1 = x0 - Kg @ w
    IKA = np.eye(12) - Kg @ A
    P1 = IKA @ P0 @ IKA.T + Kg @ S @ Kg.T
    np.testing.assert_allclose(run.x, x1, atol=1e-10)
    np.testing.assert_allclose(run.P, P1, atol=1e-10)


@pytest.mark.parametrize("kernels", [False, True])
def test_epoch_without_points_is_a_pure_prediction(rng, kernels):
    from georef_fg.estimators import iekf_kernels

    dt, K = 0.1, 6
    tr = cv_truth(K, dt)
    eps = make_epochs(tr, dt, rng, n_per_plane=20, empty=(3,))
    cfg = EstimationConfig()
    asg = NearestPlaneAssigner()
    run = _Run(ctx_for(cfg, asg, truth_initial(tr, (0.02, 0, 0)), dt), kernels)
    for k in range(3):
        run.step(eps[k])
    x2, P2 = run.x.copy(), run.P.copy()
    calls = asg.calls
    info = run.step(eps[3])
    if run.fused:                     # the prediction kernel (same F, Q; matrix products in its own order)
        xp, Pp = iekf_kernels.predict(x2, P2, *run.system.matrices(run.layout, dt))
    else:
        xp, Pp = run.system.predict(run.layout, x2, P2, dt)
    np.testing.assert_array_equal(run.x, xp)
    np.testing.assert_array_equal(run.P, Pp)
    assert info["iterations"] == 0 and info["n_points"] == 0 and asg.calls == calls   # not even assigned
    res = IEKF().run(eps, ctx_for(cfg, NearestPlaneAssigner(), truth_initial(tr, (0.02, 0, 0)), dt))
    assert res.iterations[3] == 0 and res.n_points[3] == 0 and res.n_planes[3] == 0
    assert res.n_planes[2] == 5 and res.assigned_plane_ids[2] == frozenset(BOX)


# ------------------------------------------------------------------------------------------ truth recovery

@pytest.mark.parametrize("kernels", [False, True])
def test_noise_free_box_returns_the_truth(kernels):
    rng = np.random.default_rng(11)
    dt, K = 0.1, 25
    tr = cv_truth(K, dt)
    eps = make_epochs(tr, dt, rng, n_per_plane=40)
    cfg = EstimationConfig(iekf=IEKFConfig(tolerance=1e-10, max_iterations=20),
                           process=ProcessNoise(position_m=0.01, orientation_deg=0.05, velocity_mps=0.05,
                                                angular_velocity_degps=0.1))
    # exact start: every epoch is the truth
    res = IEKF(kernels=kernels).run(eps, ctx_for(cfg, NearestPlaneAssigner(), truth_initial(tr), dt))
    assert np.max(np.abs(res.positions - tr.t)) < 1e-6
    assert np.max(np.abs(res.euler_rad - tr.theta)) < 1e-8
    # start 10 cm / 0.3 deg off, with the courtyard's loose process noise (Table 5.2) so the prior does not
    # hold the error: the points pull the state onto the truth within a few epochs
    cfg = EstimationConfig(iekf=IEKFConfig(tolerance=1e-10, max_iterations=20),
                           process=ProcessNoise(position_m=0.3, orientation_deg=0.3, velocity_mps=0.5,
                                                angular_velocity_degps=0.5))
    res = IEKF(kernels=kernels).run(eps, ctx_for(cfg, NearestPlaneAssigner(),
                                                 truth_initial(tr, (0.1, -0.08, 0.05), (0.3, -0.2, 0.3)), dt))
    err = np.max(np.abs(res.positions - tr.t), axis=1)
    assert err[0] > 1e-4 and np.max(err[15:]) < 1e-6 and np.all(np.diff(err[3:]) < 0)
    assert np.max(np.abs(res.euler_rad[15:] - tr.theta[15:])) < 1e-6
    assert np.all(res.iterations[:1] >= 2) and np.all(res.iterations <= 20)
    assert np.all(res.n_planes == 5) and np.all(res.n_points == 200)


@pytest.mark.parametrize("kernels", [False, True])      # numpy reference path and fused kernel
def test_innovation_gate_removes_outliers(rng, kernels):
    dt, K = 0.1, 12
    tr = cv_truth(K, dt)
    eps = make_epochs(tr, dt, rng, n_per_plane=30, sigma=0.01)
    bad = []
    for k, e in enumerate(eps):   # the first 10 points (wall_w) of each epoch pushed 30 cm off their plane
        pb = e.points_b.copy()
        pb[:10] += 0.3 * euler_to_matrix(tr.theta[k]).T @ BOX["wall_w"].n
        bad.append(Epoch(e.index, e.time_s, pb, e.scanner_id))
    cfg_g = EstimationConfig(iekf=IEKFConfig(innovation_gate_k=4.0))
    asg = NearestPlaneAssigner(sigma_model=0.01, sigma_dtm=0.01)
    res = IEKF(kernels=kernels).run(bad, ctx_for(cfg_g, asg, truth_initial(tr), dt))
    # epoch 0: the prior (0.5 m) hides a 30 cm offset (and the outliers bias the pose for a few epochs);
    # once the pose has settled exactly the outliers (plus at most a 4-sigma tail of good points) are gated
    g = res.diagnostics["n_gated"]
    assert g[0] == 0 and np.all(g[-4:] >= 10) and np.all(g[-4:] <= 12)
    assert np.all(res.n_points == 150 - res.diagnostics["n_gated"])
    assert np.max(np.linalg.norm(res.positions[-4:] - tr.t[-4:], axis=1)) < 0.005


# ------------------------------------------------------------------------------------------ constraints

class _FakeFacade:
    def __init__(self, plane):
        self.plane = plane


class _FakeModel:
    def facade(self, fid):
        return _FakeFacade(BOX[fid])


@pytest.mark.parametrize("relation,ref,method", [("vertical", None, "projection"),
                                                 ("parallel", "wall_e", "projection"),
                                                 ("orthogonal", "wall_s", "projection"),
                                                 ("vertical", None, "perfect_measurement"),
                                                 ("none", None, "projection")])
def test_constraints_hold_after_every_update(relation, ref, method):
    rng = np.random.default_rng(5)
    dt, K = 0.1, 12
    tr = cv_truth(K, dt)
    eps = make_epochs(tr, dt, rng, n_per_plane=30, sigma=0.02, pose_sigma=(0.3, math.radians(1.0)))
    cfg = EstimationConfig(constraints=ConstraintConfig(facades=("wall_w",), relation=relation,
                                                        reference_facade=ref, method=method))
    asg = NearestPlaneAssigner(constraint=("wall_w",))
    run = _Run(ctx_for(cfg, asg, truth_initial(tr, (0.05, 0.02, -0.03)), dt, _FakeModel()))
    for k, e in enumerate(eps):
        info = run.step(e)
        lay = run.layout
        assert lay.plane_ids == ("wall_w",)
        n = run.x[lay.normal(0)]
        assert abs(np.linalg.norm(n) - 1.0) < 1e-9
        if relation in ("vertical", "parallel"):      # parallel to a vertical facade implies vertical
            assert abs(n[2]) < 1e-9
        if relation == "parallel":
            assert np.linalg.norm(np.cross(n, BOX["wall_e"].n)) < 1e-9
        if relation == "orthogonal":
            assert abs(n @ BOX["wall_s"].n) < 1e-9
        assert info["active"]
        # the covariance is projected: no variance left along the constraint gradients
        g, D = Constraints(relation, None if ref is None else BOX[ref].n).evaluate(lay, run.x)
        assert np.max(np.abs(D @ run.P @ D.T)) < 1e-12
    nd = run.x[run.layout.plane(0)]
    assert np.degrees(np.arccos(min(1.0, abs(nd[:3] @ BOX["wall_w"].n)))) < 0.5
    assert abs(nd[3] - BOX["wall_w"].d) < 0.05


@pytest.mark.parametrize("relation", ["none", "vertical"])
def test_leaning_constraint_facade(relation):
    """wall_w leans 0.5 deg (top outward), noise-free points: relation "none" (|n| = 1 only) recovers the
    leaning plane and the truth to 1e-6; "vertical" cannot represent it (the thesis's g2): its plane is off
    by about the lean."""
    rng = np.random.default_rng(8)
    dt, K = 0.1, 15
    tr = cv_truth(K, dt)
    tan_a = math.tan(math.radians(0.5))
    eps = []
    for e in make_epochs(tr, dt, rng, n_per_plane=40):
        R = euler_to_matrix(tr.theta[e.index])
        pw = e.points_b @ R.T + tr.t[e.index]
        w = slice(0, 40)                                   # wall_w's points come first (BOX order)
        pw[w, 0] -= tan_a * pw[w, 2]                       # x = -6 - tan(a) z
        eps.append(Epoch(e.index, e.time_s, (pw - tr.t[e.index]) @ R, e.scanner_id))
    n_true = np.array([-1.0, 0.0, -tan_a]) / math.hypot(1.0, tan_a)
    d_true = 6.0 / math.hypot(1.0, tan_a)
    cfg = EstimationConfig(iekf=IEKFConfig(tolerance=1e-10, max_iterations=20),
                           constraints=ConstraintConfig(facades=("wall_w",), relation=relation))
    res = IEKF().run(eps, ctx_for(cfg, NearestPlaneAssigner(constraint=("wall_w",)), truth_initial(tr), dt))
    nd = np.asarray(res.diagnostics["constraint_planes"]["wall_w"])
    ang = math.degrees(math.acos(min(1.0, float(nd[:3] @ n_true))))
    if relation == "none":
        np.testing.assert_allclose(nd, np.append(n_true, d_true), atol=1e-6)
        assert np.max(np.abs(res.positions - tr.t)) < 1e-6
    else:
        assert abs(nd[2]) < 1e-9 and 0.4 < ang < 0.6


def test_constraint_facade_noise_free_recovers_plane_and_truth():
    rng = np.random.default_rng(8)
    dt, K = 0.1, 15
    tr = cv_truth(K, dt)
    eps = make_epochs(tr, dt, rng, n_per_plane=40)
    eps = eps[:3] + [Epoch(e.index, e.time_s, e.points_b[40:], e.scanner_id[40:]) for e in eps[3:8]] + eps[8:]
    cfg = EstimationConfig(iekf=IEKFConfig(tolerance=1e-10, max_iterations=20),
                           constraints=ConstraintConfig(facades=("wall_w",)))
    res = IEKF().run(eps, ctx_for(cfg, NearestPlaneAssigner(constraint=("wall_w",)),
                                  truth_initial(tr), dt))
    np.testing.assert_allclose(res.diagnostics["constraint_planes"]["wall_w"],
                               np.append(BOX["wall_w"].n, BOX["wall_w"].d), atol=1e-6)
    assert res.diagnostics["constraint_init_epoch"] == {"wall_w": 0}
    act = res.diagnostics["constraint_active"]
    assert act.dtype == bool and act[:3].all() and not act[3:8].any() and act[8:].all()
    assert np.max(np.abs(res.positions - tr.t)) < 1e-6


def test_projection_equals_closed_form_for_linear_constraint(rng):
    """With |n| = 1 already holding, the projection of a linear constraint is the textbook
    x - P D^T (D P D^T)^-1 (D x - b) and the covariance P - P D^T (D P D^T)^-1 D P."""
    lay = StateLayout().with_plane("c")
    B = rng.normal(size=(16, 16))
    P = B @ B.T / 16 + 0.01 * np.eye(16)
    x = rng.normal(size=16)
    x[lay.normal(0)] = np.array([0.6, 0.8, 0.0])
    cons = Constraints("orthogonal", np.array([0.8, -0.6, 0.0]))   # already satisfied: nothing moves
    xp, Pp = project_constraints(lay, x, P, cons)
    np.testing.assert_allclose(xp, x, atol=1e-14)
    x[lay.normal(0)] = np.array([0.6, 0.7, 0.05])
    xp, Pp = project_constraints(lay, x, P, Constraints("vertical"))
    n = xp[lay.normal(0)]
    assert abs(n @ n - 1) < 1e-12 and abs(n[2]) < 1e-12
    g, D = Constraints("vertical").evaluate(lay, xp)
    np.testing.assert_allclose(Pp, P - P @ D.T @ np.linalg.solve(D @ P @ D.T, D @ P), atol=1e-12)


# ------------------------------------------------------------------------------------------ consistency

def test_iekf_nees_monte_carlo_on_box():
    """Seeded Monte Carlo, M = 40 runs of 8 epochs: truth from the filter's own system model (process noise
    sampled), points with sigma 2 cm along the normal, pose information 0.3 m / 1 deg. Bound: the grand mean
    pose NEES inside the 99 % interval of chi^2(6 M K)/(M K), widened by 25 % for the correlation between
    epochs of a run and the (mild) nonlinearity of the rotation."""
    rng = np.random.default_rng(21)
    M, K, dt = 40, 8, 0.1
    proc = ProcessNoise(position_m=0.01, orientation_deg=0.05, velocity_mps=0.02, angular_velocity_degps=0.1)
    cfg = EstimationConfig(process=proc, iekf=IEKFConfig(tolerance=1e-8))
    lay = StateLayout()
    from georef_fg.estimators.state import initial_covariance, process_noise, transition_matrix
    F, Q = transition_matrix(lay, dt), process_noise(lay, proc, dt, dt)
    LQ, L0 = np.linalg.cholesky(Q), np.linalg.cholesky(initial_covariance(lay, cfg.initial))
    base = cv_truth(K, dt)
    nees = np.empty((M, K))
    for m in range(M):
        x0_hat = np.concatenate([base.t[0], base.theta[0], base.v, base.w])
        xt = x0_hat + L0 @ rng.normal(size=12)
        xs = []
        for k in range(K):
            if k:
                xt = F @ xt + LQ @ rng.normal(size=12)
            xs.append(xt.copy())
        xs = np.array(xs)
        tr = Truth(xs[:, :3], xs[:, 3:6], base.v, base.w)
        eps = make_epochs(tr, dt, rng, n_per_plane=8, sigma=0.02, pose_sigma=(0.3, math.radians(1.0)))
        init = InitialState(Pose(base.t[0], base.theta[0]), base.v, base.w)
        res = IEKF().run(eps, ctx_for(cfg, NearestPlaneAssigner(sigma_model=0.02, sigma_dtm=0.02, gate=1.5),
                                      init, dt))
        err = np.concatenate([res.positions - xs[:, :3], res.euler_rad - xs[:, 3:6]], axis=1)
        nees[m] = np.einsum("ki,kij,kj->k", err, np.linalg.inv(res.covariances), err)
    glo, ghi = stats.chi2.ppf([0.005, 0.995], 6 * M * K) / (M * K)
    assert 6.0 - 1.25 * (6.0 - glo) <= nees.mean() <= 6.0 + 1.25 * (ghi - 6.0)


def test_pose_information_switch_and_config_errors(rng):
    dt, K = 0.1, 5
    tr = cv_truth(K, dt)
    eps = make_epochs(tr, dt, rng, planes=(), pose_sigma=(0.5, math.radians(2.0)))
    init = truth_initial(tr, (0.2, 0, 0))
    off = IEKF().run(eps, ctx_for(EstimationConfig(use_pose_information=False), EmptyAssigner(), init, dt))
    pred = np.array([init.pose.t + k * dt * init.velocity_mps for k in range(K)])
    np.testing.assert_allclose(off.positions, pred, atol=1e-12)
    assert off.iterations.sum() == 0
    from georef_fg.errors import ConfigError
    bad = EstimationConfig(constraints=ConstraintConfig(facades=("wall_w",), relation="parallel"))
    with pytest.raises(ConfigError):
        IEKF().run(eps, ctx_for(bad, EmptyAssigner(), init, dt, _FakeModel()))
    bad = EstimationConfig(constraints=ConstraintConfig(facades=("wall_w",), relation="parallel",
                                                        reference_facade="nope"))

    class _Model:
        def facade(self, fid):
            raise KeyError(fid)
    with pytest.raises(ConfigError):
        IEKF().run(eps, ctx_for(bad, EmptyAssigner(), init, dt, _Model()))


def test_divergence_is_an_estimation_error(rng):
    from georef_fg.errors import EstimationError
    dt = 0.1
    obs = PoseObservation(np.array([np.nan, 0, 0]), np.zeros(3), 1.0, 0.1)
    eps = [Epoch(7, 0.0, np.zeros((0, 3)), np.zeros(0, dtype=int), obs)]
    with pytest.raises(EstimationError) as e:
        IEKF().run(eps, ctx_for(EstimationConfig(), EmptyAssigner(), InitialState(Pose(np.zeros(3), np.zeros(3))),
                                dt))
    assert e.value.epoch == 7


@pytest.mark.parametrize("kernels", [False, True])
def test_innovation_gate_drops_a_pose_information_outlier_per_block(rng, kernels):
    """A +100 m position outlier in the pose information (orientation fine) is gated: the position block is
    dropped, the orientation block kept. Independent reference: the same epoch given with a position sigma so
    large that its weight is nil (1e9 m); without the gate the outlier drags the estimate by metres."""
    dt, K, k_bad = 0.01, 80, 60
    tr = cv_truth(K, dt)
    sp, so = 0.05, math.radians(0.5)
    eps = make_epochs(tr, dt, rng, planes=(), pose_sigma=(sp, so))
    e = eps[k_bad]
    z_t = e.pose_obs.t + np.array([100.0, 0.0, 0.0])
    outlier = eps[:k_bad] + [Epoch(e.index, e.time_s, e.points_b, e.scanner_id,
                                   PoseObservation(z_t, e.pose_obs.theta, sp, so))] + eps[k_bad + 1:]
    reference = eps[:k_bad] + [Epoch(e.index, e.time_s, e.points_b, e.scanner_id,
                                     PoseObservation(z_t, e.pose_obs.theta, 1e9, so))] + eps[k_bad + 1:]
    init = truth_initial(tr, (0.03, -0.02, 0.01), (0.1, 0.1, -0.2))
    gated_cfg = EstimationConfig(iekf=IEKFConfig(innovation_gate_k=5.0))
    g = IEKF(kernels=kernels).run(outlier, ctx_for(gated_cfg, EmptyAssigner(), init, dt))
    r = IEKF(kernels=kernels).run(reference, ctx_for(EstimationConfig(), EmptyAssigner(), init, dt))
    u = IEKF(kernels=kernels).run(outlier, ctx_for(EstimationConfig(), EmptyAssigner(), init, dt))
    blocks = g.diagnostics["n_pose_blocks_gated"]
    assert blocks[k_bad] == 1 and blocks.sum() == 1          # only the outlier's position block (k = 5: no tail)
    np.testing.assert_allclose(g.positions, r.positions, atol=1e-9)
    np.testing.assert_allclose(g.euler_rad, r.euler_rad, atol=1e-12)
    assert np.linalg.norm(u.positions[k_bad] - tr.t[k_bad]) > 1.0
    assert np.linalg.norm(g.positions[k_bad] - tr.t[k_bad]) < 0.1


def test_checkpoint_writing_is_not_estimator_time(rng, tmp_path, monkeypatch):
    """Epoch checkpoints (georef_fg.checkpoint) are crash safety of the pipeline, not estimator work: the time
    spent writing them is left out of the IEKF's runtime_s and of the pipeline's wall time (run_estimator), and
    reported as checkpoint_s. Each file write is slowed by 0.1 s here (chunk + manifest: 0.2 s per checkpoint,
    five checkpoints): the run time stays far below that second."""
    import time as _time

    import georef_fg.checkpoint as ckmod
    from georef_fg.pipeline import run_estimator

    dt, K = 0.1, 30
    tr = cv_truth(K, dt)
    eps = make_epochs(tr, dt, rng, n_per_plane=10)
    write = ckmod._atomic_write
    monkeypatch.setattr(ckmod, "_atomic_write", lambda *a: (_time.sleep(0.1), write(*a))[1])
    ck = ckmod.open_checkpoint(tmp_path, "iekf", {"test": 1}, 5, K, False)
    ctx = EstimationContext(EstimationConfig(), NearestPlaneAssigner(), truth_initial(tr), dt, None, ck)
    res, wall = run_estimator(IEKF(), eps, ctx)
    assert ck.n_saved == 5 and ck.save_s >= 5 * 0.2           # chunk + manifest per checkpoint
    assert res.runtime_s < 0.5 and wall < 0.5 and abs(wall - res.runtime_s) < 0.1
