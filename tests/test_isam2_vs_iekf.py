"""The iSAM2 filter reproduces H5's IEKF on the same synthetic data (same assignment, same noise settings)."""
from __future__ import annotations

import numpy as np
import pytest

from georef_fg.estimators.isam2_filter import ISAM2Filter
from test_graph_synthetic import make_config, make_ctx, make_scene

iekf = pytest.importorskip("georef_fg.estimators.iekf", reason="H5's IEKF not available")


@pytest.mark.parametrize("pose_obs", [None, (0.3, 0.01)])
def test_isam2_filter_agrees_with_iekf(pose_obs):
    scene = make_scene(K=40, sigma_points=0.05, points_per_plane=6, seed=21, pose_obs_sigma=pose_obs)
    ctx = make_ctx(scene, make_config(), t0=scene.truth_t[0] + 0.3)
    a = iekf.IEKF().run(scene.epochs, ctx)
    b = ISAM2Filter(smoothed=False).run(scene.epochs, ctx)
    assert a.epochs == b.epochs == 40
    rmse_a = np.sqrt(np.mean(np.sum((a.positions - scene.truth_t) ** 2, axis=1)))
    rmse_b = np.sqrt(np.mean(np.sum((b.positions - scene.truth_t) ** 2, axis=1)))
    d = np.linalg.norm(a.positions - b.positions, axis=1)
    assert np.median(d) < 0.05 * rmse_a                 # per-epoch difference: a small fraction of the error
    assert abs(rmse_b - rmse_a) < 0.05 * rmse_a          # RMSE within 5 %
    assert np.max(np.abs(a.euler_rad - b.euler_rad)) < 1e-3
    np.testing.assert_allclose(b.sigmas(), a.sigmas(), rtol=0.05)
