"""Robust pose prior (graph.robust_pose_prior, issue 8): a 100 m pose-information outlier against a tight
prior. Closed forms: Gaussian  delta = o * s_a^2 / (s_a^2 + s_b^2);  Huber (threshold kg = k sqrt(6) on the
whitened norm of the 6-row group, factors.robust_noise)  delta = kg * s_a^2 / s_b  (influence bounded)."""
from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from georef_fg.conventions import to_gtsam_pose
from georef_fg.estimators.graph import factors as fac


def _solve(kernel: str, outlier_m: float, s_a: float = 0.01, s_b: float = 1.0, k: float = 1.345) -> np.ndarray:
    t0, th0 = np.array([10.0, 20.0, 1.0]), np.array([0.01, -0.02, 0.3])
    key = gtsam.symbol("x", 0)
    g = gtsam.NonlinearFactorGraph()
    g.add(fac.euler_pose_prior_factor(key, t0, th0, np.full(6, s_a)))
    g.add(fac.euler_pose_prior_factor(key, t0 + [outlier_m, 0, 0], th0, np.full(6, s_b), kernel, k))
    v = gtsam.Values()
    v.insert(key, to_gtsam_pose(t0, th0))
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-12)
    p.setAbsoluteErrorTol(1e-15)
    p.setMaxIterations(100)
    r = gtsam.LevenbergMarquardtOptimizer(g, v, p).optimize()
    return np.asarray(r.atPose3(key).translation()) - t0


def test_gaussian_pose_prior_is_pulled_by_outlier():
    d = _solve("none", 100.0)
    assert d[0] == pytest.approx(100.0 * 0.01**2 / (0.01**2 + 1.0), rel=1e-6)
    assert np.allclose(d[1:], 0.0, atol=1e-9)


@pytest.mark.parametrize("k", [1.345, 2.0])
def test_huber_pose_prior_bounds_outlier_influence(k):
    d = _solve("huber", 100.0, k=k)
    kg = k * math.sqrt(6)
    assert d[0] == pytest.approx(kg * 0.01**2 / 1.0, rel=1e-3)
    assert d[0] < 1e-3                                  # 100 m outlier moves the pose by < 1 mm here


def test_huber_pose_prior_inlier_is_gaussian():
    # inside the threshold the kernel is quadratic: identical to the Gaussian solution
    assert np.allclose(_solve("huber", 1.0, s_a=1.0, s_b=1.0), _solve("none", 1.0, s_a=1.0, s_b=1.0), atol=1e-9)
