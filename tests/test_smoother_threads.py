"""The batch smoother's parallel re-assignment: FusedAssigner.assign and AssignmentTracker.change called from
several threads give what the same calls give one after the other, the smoother's result with two
re-assignment threads is bit for bit the one-thread result, and only the fused PlaneAssigner (behind the
pipeline's RecordingAssigner) is run from threads."""
from __future__ import annotations

import math
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from types import SimpleNamespace

import numpy as np
import pytest

from georef_fg._numba import NUMBA_AVAILABLE
from georef_fg.config import AssignmentConfig, EstimationConfig, MeasurementNoise
from georef_fg.conventions import Pose
from georef_fg.estimators import smoother as sm
from georef_fg.estimators.base import Assignment, Epoch, EstimationContext
from georef_fg.estimators.smoother import AssignmentTracker, BatchSmoother, assign_threads
from georef_fg.objectspace.assignment import PlaneAssigner
from georef_fg.objectspace.robust_gates import ConsensusAssigner
from georef_fg.pipeline import RecordingAssigner

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_assignment_fast import near_facade_points, rotated_dtm, street_model  # noqa: E402
from test_assignment_kernels import _canyon_epochs, _same  # noqa: E402
from test_smoother_batch import _reference_change  # noqa: E402

needs_numba = pytest.mark.skipif(not NUMBA_AVAILABLE, reason="numba not importable: no fused kernel path")


@needs_numba
def test_fused_assigner_from_threads_equals_one_after_the_other():
    model, dtm = street_model(), rotated_dtm()
    rng = np.random.default_rng(21)
    pw = near_facade_points(model, rng)
    noise = MeasurementNoise(sigma_ls_model_m=0.05, sigma_ls_dtm_m=0.1)
    cfg = AssignmentConfig(min_points_per_plane=3, min_dtm_points_per_cell=2, max_surface_angle_deg=30.0)
    asg = PlaneAssigner(model, dtm, cfg, noise, ("n1_w1",), kernels=True)
    assert asg._fused is not None
    calls = []
    for k in range(48):
        truth = Pose(np.array([17.0, 3.0, 1.6]), np.array([0.01, -0.02, 0.3 + 0.1 * k]))
        pb = (pw - truth.t) @ truth.R
        sd_t, sd_r = 0.05 * (k % 5), 0.4 * (k % 3)
        pred = Pose(truth.t + rng.normal(0, sd_t, 3), truth.theta + rng.normal(0, math.radians(sd_r), 3))
        cov = None if k % 7 == 0 else np.diag([sd_t**2 + 1e-4] * 3 + [math.radians(sd_r) ** 2 + 1e-6] * 3)
        calls.append((pb, pred, cov))
    seq = [asg.assign(*c) for c in calls]
    with ThreadPoolExecutor(4) as pool:
        for _ in range(3):
            par = list(pool.map(lambda c: asg.assign(*c), calls))
            for a, b in zip(seq, par):
                _same(a, b)
    assert sum(a.n_points for a in seq) > 1000 and len({a.n_points for a in seq}) > 5   # not vacuous
    assert np.all(asg._fused._slot == -1)              # the scratch is left as found


def test_tracker_from_threads_equals_the_dict_reference():
    rng = np.random.default_rng(8)
    epochs, seqs = [], []
    for k in range(60):
        P = np.round(rng.normal(size=(int(rng.integers(1, 80)), 3)), 1)
        epochs.append(Epoch(k, 0.1 * k, P, np.zeros(len(P), dtype=int)))

        def draw():
            pts = P[rng.random(len(P)) < 0.7]
            ids = tuple(rng.choice([f"f{i}" for i in range(30)], size=int(rng.integers(1, 6)), replace=False))
            idx = rng.integers(0, len(ids), len(pts))
            return Assignment(pts, np.zeros_like(pts), np.zeros(len(pts)), np.ones(len(pts)), idx, ids,
                              ("model",) * len(ids))

        seqs.append([draw() for _ in range(4)])
    tracker = AssignmentTracker(epochs)
    with ThreadPoolExecutor(4) as pool:
        for r in range(3):
            got = list(pool.map(lambda k: tracker.change(k, seqs[k][r], seqs[k][r + 1]), range(len(epochs))))
            assert got == [_reference_change(seqs[k][r], seqs[k][r + 1]) for k in range(len(epochs))]


@needs_numba
def test_assign_threads_only_for_the_fused_plane_assigner(monkeypatch):
    monkeypatch.setattr(sm.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    model, dtm = street_model(), rotated_dtm()
    noise = MeasurementNoise()
    fused = PlaneAssigner(model, dtm, AssignmentConfig(), noise, kernels=True)
    plain = PlaneAssigner(model, dtm, AssignmentConfig(), noise, kernels=False)
    rec = RecordingAssigner(fused, [])
    assert assign_threads(fused) == assign_threads(rec) == sm.ASSIGN_THREADS == 2
    assert assign_threads(plain) == 1
    assert assign_threads(ConsensusAssigner(fused, AssignmentConfig())) == 1
    assert assign_threads(RecordingAssigner(ConsensusAssigner(fused, AssignmentConfig()), [])) == 1
    light = [SimpleNamespace(points_b=np.zeros((sm.THREAD_MIN_MEDIAN_POINTS - 1, 3)))] * 3
    heavy = [SimpleNamespace(points_b=np.zeros((sm.THREAD_MIN_MEDIAN_POINTS, 3)))] * 3
    assert assign_threads(rec, light) == 1             # light epochs: threads measured slower
    assert assign_threads(rec, heavy) == 2
    monkeypatch.setattr(sm.os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert assign_threads(rec) == 1                    # one usable core: no pool


@needs_numba
def test_smoother_with_two_assign_threads_equals_one_thread(monkeypatch):
    monkeypatch.setattr(sm.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.setattr(sm, "THREAD_MIN_MEDIAN_POINTS", 0)
    model, dtm, eps, init, dt = _canyon_epochs(40, 4)
    cfg = EstimationConfig()
    res = {}
    for n in (1, 2):
        monkeypatch.setattr(sm, "ASSIGN_THREADS", n)
        inner = PlaneAssigner(model, dtm, cfg.assignment, cfg.measurement, kernels=True)
        rec = RecordingAssigner(inner, eps)
        res[n] = (BatchSmoother().run(eps, EstimationContext(cfg, rec, init, dt, model)), rec)
    (one, rec1), (two, rec2) = res[1], res[2]
    assert one.diagnostics["assign_threads"] == 1 and two.diagnostics["assign_threads"] == 2
    assert len(two.diagnostics["assignment_change"]) >= 1 and "error" not in two.diagnostics
    np.testing.assert_array_equal(two.positions, one.positions)
    np.testing.assert_array_equal(two.euler_rad, one.euler_rad)
    np.testing.assert_array_equal(two.covariances, one.covariances)
    np.testing.assert_array_equal(two.n_points, one.n_points)
    np.testing.assert_array_equal(two.diagnostics["assignment_change"], one.diagnostics["assignment_change"])
    assert rec1.n_calls == rec2.n_calls                # the same calls, recorded per epoch
    for k in range(len(eps)):
        for x, y in zip(rec1.assignments[k], rec2.assignments[k]):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(rec1.inputs["cov"][k], rec2.inputs["cov"][k])
    assert one.n_points.min() > 50
