"""Fixed-lag smoother: noise-free truth, lag >= run = smoothed solution, accuracy between filter and smoother."""
from __future__ import annotations

import numpy as np

from georef_fg.estimators.fixed_lag import FixedLagSmoother
from georef_fg.estimators.isam2_filter import ISAM2Filter
from georef_fg.estimators.registry import get_estimator
from test_graph_synthetic import make_config, make_ctx, make_scene


def test_registry_builds_fixed_lag():
    assert isinstance(get_estimator("fixed-lag"), FixedLagSmoother)


def test_noise_free_returns_truth():
    scene = make_scene(K=25, sigma_points=0.0)
    ctx = make_ctx(scene, make_config(fixed_lag_s=0.5), t0=scene.truth_t[0] + 0.05)
    res = FixedLagSmoother().run(scene.epochs, ctx)
    assert res.complete and res.epochs == 25
    assert np.max(np.abs(res.positions[-10:] - scene.truth_t[-10:])) < 1e-6
    assert np.all(np.isfinite(res.covariances))


def test_long_lag_equals_smoothed_solution():
    scene = make_scene(K=15, sigma_points=0.02, seed=4, pose_obs_sigma=(0.3, 0.01))
    cfg = make_config(fixed_lag_s=100.0, relinearize_threshold=1e-5)
    ctx = make_ctx(scene, cfg, t0=scene.truth_t[0] + 0.1)
    fl = FixedLagSmoother().run(scene.epochs, ctx)
    fi = ISAM2Filter().run(scene.epochs, ctx)
    # iSAM2's wildfire back-substitution (threshold 1e-3) leaves ~1e-5 m on the oldest pose
    np.testing.assert_allclose(fl.positions, fi.diagnostics["smoothed"].positions, atol=5e-5)
    np.testing.assert_allclose(fl.positions[-1], fi.positions[-1], atol=1e-6)   # the newest = filtered


def test_fixed_lag_between_filter_and_smoother():
    scene = make_scene(K=40, sigma_points=0.05, points_per_plane=6, seed=21, pose_obs_sigma=(0.3, 0.01))
    ctx = make_ctx(scene, make_config(fixed_lag_s=0.5), t0=scene.truth_t[0] + 0.3)
    fl = FixedLagSmoother().run(scene.epochs, ctx)
    fi = ISAM2Filter().run(scene.epochs, ctx)
    err = lambda r: np.sqrt(np.mean(np.sum((r.positions - scene.truth_t) ** 2, axis=1)))   # noqa: E731
    assert err(fl) <= err(fi) * 1.02
    sig_fl, sig_fi = fl.sigmas(), fi.sigmas()
    assert np.all(sig_fl[:-1, :3] <= sig_fi[:-1, :3] * (1 + 1e-6))      # smoothed sigmas are smaller
