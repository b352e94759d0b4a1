"""The numba kernel of the IEKF normal equations (georef_fg.estimators.iekf_kernels) against the numpy
reference E^T E of georef_fg.estimators.iekf._FixedRows, and the IEKF trajectory with / without kernels."""
from __future__ import annotations

import numpy as np
import pytest

from georef_fg._numba import NUMBA_AVAILABLE
from georef_fg.estimators import iekf as iekf_mod
from georef_fg.estimators.iekf import IEKF, _FixedRows, rotation_jacobian9
from georef_fg.estimators.iekf_kernels import fixed_normal_equations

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


def test_iekf_kernel_flag(monkeypatch):
    from georef_fg.estimators.iekf import _Run
    from test_assignment_kernels import _canyon_epochs
    from georef_fg.config import EstimationConfig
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
