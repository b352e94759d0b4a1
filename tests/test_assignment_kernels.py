"""numba kernels of the assignment (georef_fg.objectspace.assignment_kernels) against the numpy reference path
(PlaneAssigner(kernels=False)): the same assignment, bit for bit, on the synthetic street of
test_assignment_fast (coincident party walls, T-junction bays, gables, a window hole, an L-shaped wall, a
non-planar wall, a DTM on a rotated project grid) and on simulated canyon epochs run through the IEKF."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from georef_fg._numba import NUMBA_AVAILABLE
from georef_fg.config import AssignmentConfig, ConstraintConfig, EstimationConfig, MeasurementNoise
from georef_fg.conventions import Pose, euler_to_matrix
from georef_fg.estimators.base import Epoch, EstimationContext, InitialState, PoseObservation
from georef_fg.estimators.iekf import IEKF
from georef_fg.objectspace import assignment as am
from georef_fg.objectspace import assignment_kernels as ak
from georef_fg.objectspace.assignment import PlaneAssigner
from test_assignment_fast import near_facade_points, rotated_dtm, street_model

pytestmark = pytest.mark.skipif(not NUMBA_AVAILABLE, reason="numba not importable (not installed, or GEOREF_FG_NO_NUMBA=1): only the numpy path runs")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))


def _same(a, b):
    np.testing.assert_array_equal(a.points_b, b.points_b)
    np.testing.assert_array_equal(a.plane_index, b.plane_index)
    np.testing.assert_array_equal(a.normals, b.normals)
    np.testing.assert_array_equal(a.offsets, b.offsets)
    np.testing.assert_array_equal(a.sigma_m, b.sigma_m)
    assert a.plane_ids == b.plane_ids and a.plane_kind == b.plane_kind and a.n_rejected == b.n_rejected


@pytest.fixture(scope="module")
def scene():
    return street_model(), rotated_dtm()


@pytest.mark.parametrize("use_roofs,surface", [(False, 90.0), (True, 90.0), (False, 30.0), (True, 20.0)])
def test_kernels_equal_numpy_path_on_the_street(scene, use_roofs, surface):
    model, dtm = scene
    rng = np.random.default_rng(5)
    pw = near_facade_points(model, rng)
    noise = MeasurementNoise(sigma_ls_model_m=0.05, sigma_ls_dtm_m=0.1)
    cfg = AssignmentConfig(use_roofs=use_roofs, min_points_per_plane=3, min_dtm_points_per_cell=2,
                           max_surface_angle_deg=surface)
    ref = PlaneAssigner(model, dtm, cfg, noise, ("n1_w1",), kernels=False)
    ker = PlaneAssigner(model, dtm, cfg, noise, ("n1_w1",), kernels=True)
    stage = PlaneAssigner(model, dtm, cfg, noise, ("n1_w1",), kernels=True)
    assert ker._kernels and not ref._kernels and ker._fused is not None and ref._fused is None
    stage._fused = None                               # the stage-wise kernel path
    n_model = n_amb = 0
    for k, (sd_t, sd_r) in enumerate([(0.0, 0.0), (0.02, 0.05), (0.3, 0.5), (1.0, 5.0), (0.1, 1.0)]):
        truth = Pose(np.array([17.0, 3.0, 1.6]), np.array([0.01, -0.02, 0.3 + k]))
        pb = (pw - truth.t) @ truth.R
        pred = Pose(truth.t + rng.normal(0, sd_t, 3), truth.theta + rng.normal(0, np.radians(sd_r), 3))
        cov = None if k == 0 else np.diag([sd_t**2] * 3 + [np.radians(sd_r) ** 2] * 3)
        a, sa = ref.assign_with_stats(pb, pred, cov)
        b, sb = ker.assign_with_stats(pb, pred, cov)
        c, sc = stage.assign_with_stats(pb, pred, cov)
        _same(a, b)
        _same(a, c)
        assert sa == sb == sc                         # every stage count, too
        n_model += sum(kk != "dtm" for kk in a.plane_kind)
        n_amb += sa.n_ambiguous
    assert n_model > 20 and n_amb > 0                 # the comparison is not vacuous


def test_kernel_pieces_equal_their_numpy_functions(scene):
    """Each kernel against the numpy function it replaces, on random inputs (independent of the assigner's
    orchestration)."""
    model, _ = scene
    rng = np.random.default_rng(8)
    poly = am.PolygonIndex(list(model.facades))
    F = len(model.facades)
    P = rng.uniform([-5, -8, -1], [40, 22, 14], (3000, 3))
    fi = rng.integers(0, F, P.shape[0])
    for b in (0.0, 0.2):
        ref = poly.inside(P, fi, b)
        got = ak.inside_general(P, fi, poly.origin, poly.u, poly.v, poly.edge_start.astype(np.int64),
                                poly._ax, poly._ay, poly._bx, poly._by, b)
        np.testing.assert_array_equal(got, ref)
        assert ref.sum() > 50
    # sigma: a_i C a_i^T with the explicit Jacobian (independent of the (12,12) trick)
    C = np.cov(rng.normal(size=(6, 40))) * 0.01
    theta = np.array([0.1, -0.2, 1.3])
    E = am._rate_matrix(theta)
    Q = rng.normal(size=(200, 3)) * 10
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    sig, srot = ak.sigma_rows(Q, n, C, E, 0.03)
    a = am._jacobian_from_rotated(Q, n, E)
    np.testing.assert_allclose(sig, np.sqrt(np.einsum("ij,jk,ik->i", a, C, a) + 0.03**2), rtol=1e-12)
    np.testing.assert_allclose(srot, np.sqrt(np.einsum("ij,jk,ik->i", a[:, 3:], C[3:, 3:], a[:, 3:])),
                               rtol=1e-10, atol=1e-15)
    # robust test per contiguous group
    counts = rng.integers(1, 40, 30)
    grp = np.repeat(np.arange(counts.size), counts)
    s = rng.normal(size=grp.size) * 0.05 + rng.normal(size=counts.size)[grp]
    s[::7] += 0.8
    sr = np.abs(rng.normal(size=grp.size)) * 0.01
    ref = am.robust_inliers(s, grp, counts.size, 3.0, am.MAD_SCALE_FLOOR_M, sr)
    got = ak.robust_contiguous(s, counts.astype(np.int64), 3.0, am.MAD_SCALE_FLOOR_M, am._MAD_TO_SIGMA, sr)
    np.testing.assert_array_equal(got, ref)
    assert 0 < (~ref).sum() < ref.size


def test_group_robust_slots_equals_group_robust():
    """The counting-sort grouping of the fused path against the sorting one, and the slot array restored."""
    rng = np.random.default_rng(12)
    n_labels = 5000
    slot = np.full(n_labels, -1, dtype=np.int64)
    for trial in range(20):
        M = int(rng.integers(0, 900))
        used = rng.choice(n_labels, int(rng.integers(1, 60)), replace=False)
        label = np.where(rng.random(M) < 0.3, -1, rng.choice(used, M)).astype(np.int64)
        s = rng.normal(size=M) * 0.05 + rng.normal(size=n_labels)[np.maximum(label, 0)]
        s[::9] += 0.7
        sr = np.abs(rng.normal(size=M)) * 0.01
        ref = ak.group_robust(label, s, sr, 3.0, am.MAD_SCALE_FLOOR_M, am._MAD_TO_SIGMA)
        got = ak.group_robust_slots(label, s, sr, 3.0, am.MAD_SCALE_FLOOR_M, am._MAD_TO_SIGMA, slot)
        for x, y in zip(ref, got):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert np.all(slot == -1)
        if M > 100:
            assert 0 < got[0].size < got[3]            # some points kept, some rejected


def test_selection_median_equals_the_sorted_median():
    """_median (quickselect) against the sorted definition 0.5 (x_((m-1)//2) + x_(m//2)): random, rounded (ties),
    constant, sorted and reversed inputs of every size up to 80 and a few large ones."""
    rng = np.random.default_rng(13)
    n = 0
    for m in list(range(1, 81)) + [255, 298, 1001]:
        for kind in ("normal", "ties", "constant", "sorted", "reversed"):
            x = rng.normal(size=m)
            if kind == "ties":
                x = np.round(x, 1)
            elif kind == "constant":
                x = np.full(m, 0.25)
            elif kind == "sorted":
                x = np.sort(x)
            elif kind == "reversed":
                x = np.sort(x)[::-1].copy()
            xs = np.sort(x)
            assert ak._median(x.copy(), m) == 0.5 * (xs[(m - 1) // 2] + xs[m // 2])
            n += 1
    assert n == 83 * 5


def _regular_dtm():
    from georef_fg.objectspace.dtm import DTM

    y, x = np.mgrid[0:40, 0:60].astype(float)
    h = 0.02 * (x - 10.0) - 0.01 * (y - 15.0)
    return DTM(-10.0, -15.0, 1.0, h)


@pytest.mark.parametrize("dtm_kind", ["project", "regular", "none"])
def test_fused_path_edge_cases_equal_numpy_path(scene, dtm_kind):
    """Non-finite points, no covariance, an all-zero covariance, a pose so wrong that nothing is assigned, no
    DTM and a regular world-grid DTM (every cell through DTM.cell_id): fused kernels == numpy path."""
    model, dtm = scene
    dtm = {"project": dtm, "regular": _regular_dtm(), "none": None}[dtm_kind]
    rng = np.random.default_rng(6)
    pw = near_facade_points(model, rng)
    noise = MeasurementNoise(sigma_ls_model_m=0.05, sigma_ls_dtm_m=0.1)
    cfg = AssignmentConfig(min_points_per_plane=3, min_dtm_points_per_cell=2, max_surface_angle_deg=30.0)
    ref = PlaneAssigner(model, dtm, cfg, noise, kernels=False)
    ker = PlaneAssigner(model, dtm, cfg, noise, kernels=True)
    assert ker._fused is not None
    truth = Pose(np.array([17.0, 3.0, 1.6]), np.array([0.01, -0.02, 0.3]))
    pb = (pw - truth.t) @ truth.R
    pb[::50] = np.nan
    pb[3, 1] = np.inf
    n_assigned = 0
    for pred, cov in [(truth, None), (truth, np.zeros((6, 6))), (truth, np.diag([0.01] * 3 + [1e-4] * 3)),
                      (Pose(truth.t + 500.0, truth.theta), np.eye(6) * 0.01)]:
        a, sa = ref.assign_with_stats(pb, pred, cov)
        b, sb = ker.assign_with_stats(pb, pred, cov)
        _same(a, b)
        assert sa == sb and sa.n_nonfinite == len(pb[::50]) + 1
        n_assigned += a.n_points
    assert b.n_points == 0 and n_assigned > 300
    empty = ker.assign(np.zeros((0, 3)), truth, None)
    assert empty.n_points == 0 and empty.n_rejected == 0


def test_fused_path_off_for_opt_in_stages_it_does_not_contain(scene):
    """Opt-in assignment stages that live only in the stage-wise path (robust gates) switch the fused path
    off, and so do nearest="open3d" and kernels=False."""
    model, dtm = scene
    noise = MeasurementNoise()
    assert PlaneAssigner(model, dtm, AssignmentConfig(), noise)._fused is not None
    assert PlaneAssigner(model, dtm, AssignmentConfig(), noise, nearest="open3d")._fused is None
    assert PlaneAssigner(model, dtm, AssignmentConfig(), noise, kernels=False)._fused is None
    if "occluder_test" in AssignmentConfig.model_fields:
        assert PlaneAssigner(model, dtm, AssignmentConfig(occluder_test=True), noise)._fused is None


@pytest.mark.parametrize("flag", [k for k, f in AssignmentConfig.model_fields.items() if f.annotation is bool])
def test_every_assignment_switch_kernels_equal_numpy_path(scene, flag):
    """Each boolean switch of AssignmentConfig flipped from its default: the kernel assigner (fused or
    stage-wise, whichever applies) gives the numpy path's assignment and counts. Guards the fused path
    against a stage it does not contain."""
    model, dtm = scene
    rng = np.random.default_rng(7)
    pw = near_facade_points(model, rng)
    noise = MeasurementNoise(sigma_ls_model_m=0.05, sigma_ls_dtm_m=0.1)
    cfg = AssignmentConfig(min_points_per_plane=3, min_dtm_points_per_cell=2, max_surface_angle_deg=30.0)
    cfg = cfg.model_copy(update={flag: not getattr(cfg, flag)})
    ref = PlaneAssigner(model, dtm, cfg, noise, ("n1_w1",), kernels=False)
    ker = PlaneAssigner(model, dtm, cfg, noise, ("n1_w1",), kernels=True)
    for k, (sd_t, sd_r) in enumerate([(0.02, 0.05), (0.3, 0.5)]):
        truth = Pose(np.array([17.0, 3.0, 1.6]), np.array([0.01, -0.02, 0.3 + k]))
        pred = Pose(truth.t + rng.normal(0, sd_t, 3), truth.theta + rng.normal(0, np.radians(sd_r), 3))
        cov = np.diag([sd_t**2] * 3 + [np.radians(sd_r) ** 2] * 3)
        a, sa = ref.assign_with_stats((pw - truth.t) @ truth.R, pred, cov)
        b, sb = ker.assign_with_stats((pw - truth.t) @ truth.R, pred, cov)
        _same(a, b)
        assert sa == sb


def test_fused_kernels_are_not_recompiled_in_assign(scene):
    """warm_up compiles the fused kernels for the argument types FusedAssigner passes (no JIT in a timed
    assign())."""
    model, dtm = scene
    ak.warm_up()
    fns = (ak.fused_front, ak.fused_model_dtm, ak.fused_tail)
    before = [len(f.signatures) for f in fns]
    rng = np.random.default_rng(2)
    pw = near_facade_points(model, rng, n=40)
    asg = PlaneAssigner(model, dtm, AssignmentConfig(), MeasurementNoise(), kernels=True)
    truth = Pose(np.array([17.0, 3.0, 1.6]), np.array([0.01, -0.02, 0.3]))
    pb = (pw - truth.t) @ truth.R
    ro = pb.copy()
    ro.flags.writeable = False                    # a read-only input (e.g. a memory-mapped scan) ...
    for points, cov in ((pb, None), (ro, np.eye(6) * 1e-3), (np.asfortranarray(pb), np.eye(6) * 1e-3)):
        assert asg.assign(points, truth, cov).n_points > 50
    assert [len(f.signatures) for f in fns] == before == [1, 1, 1]   # ... is copied, not compiled for


def _canyon_epochs(n_epochs: int, seed: int):
    from bench_iekf_canyon import build_scene, sample_points   # the simulated canyon of the IEKF benchmark

    rng = np.random.default_rng(seed)
    model, dtm = build_scene()
    dt, v = 0.01, np.array([0.0, 1.78, 0.0])
    t0, th0 = np.array([0.3, 0.0, 1.9]), np.radians([0.4, -0.6, 90.0])
    eps = []
    for k in range(n_epochs):
        t = t0 + k * dt * v
        pb = (sample_points(model, t[1], 500, rng) - t) @ euler_to_matrix(th0)
        obs = PoseObservation(t + rng.normal(0, 1.0, 3), th0 + rng.normal(0, math.radians(5.0), 3), 1.0,
                              math.radians(5.0))
        eps.append(Epoch(k, k * dt, pb, np.zeros(len(pb), dtype=int), obs))
    return model, dtm, eps, InitialState(Pose(t0, th0), v), dt


@pytest.mark.parametrize("constraint", [False, True])
def test_iekf_trajectory_with_kernels_equals_numpy_path(constraint):
    model, dtm, eps, init, dt = _canyon_epochs(60, 3)
    cons = ConstraintConfig(facades=("W0_street", "W1_street")) if constraint else ConstraintConfig()
    cfg = EstimationConfig(constraints=cons)
    res = {}
    for kern in (False, True):
        asg = PlaneAssigner(model, dtm, cfg.assignment, cfg.measurement, cons.facades, kernels=kern)
        res[kern] = IEKF(kernels=kern).run(eps, EstimationContext(cfg, asg, init, dt, model))
    assert np.max(np.abs(res[True].positions - res[False].positions)) <= 1e-9
    assert np.max(np.abs(res[True].euler_rad - res[False].euler_rad)) <= 1e-9
    np.testing.assert_array_equal(res[True].n_points, res[False].n_points)
    assert res[False].n_points.min() > 50


def test_kernels_off_by_flag_and_request(scene, monkeypatch):
    model, dtm = scene
    cfg, noise = AssignmentConfig(), MeasurementNoise()
    monkeypatch.setattr(am, "USE_KERNELS", False)
    assert not PlaneAssigner(model, dtm, cfg, noise)._kernels
    assert PlaneAssigner(model, dtm, cfg, noise, kernels=True)._kernels
    monkeypatch.setattr(am, "USE_KERNELS", True)
    assert PlaneAssigner(model, dtm, cfg, noise)._kernels
    assert not PlaneAssigner(model, dtm, cfg, noise, kernels=False)._kernels
