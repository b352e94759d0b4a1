"""Constraint facades in the graph estimators: plane variable initialised from its first epoch, coplanarity,
verticality; the estimated plane converges to the true one."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from georef_fg.config import ConstraintConfig
from georef_fg.conventions import Plane, euler_to_matrix
from georef_fg.estimators.graph.builder import fit_plane
from georef_fg.estimators.graph.factors import plane_from_value
from georef_fg.estimators.isam2_filter import ISAM2Filter
from georef_fg.estimators.fixed_lag import FixedLagSmoother
from georef_fg.estimators.smoother import BatchSmoother
from test_graph_synthetic import BOX_PLANES, Scene, make_config, make_ctx, make_scene

PLANES = BOX_PLANES[:2] + (("wall_n", BOX_PLANES[2][1], "constraint"),) + BOX_PLANES[3:]


def test_fit_plane_full_and_degenerate():
    rng = np.random.default_rng(1)
    pl = Plane(np.array([0.0, 1.0, 0.0]), 15.0)
    P = np.column_stack([rng.uniform(-5, 5, 20), np.full(20, 15.0), rng.uniform(0, 10, 20)])
    f = fit_plane(P, np.array([0.1, 0.99, 0.0]))
    np.testing.assert_allclose(f.n, pl.n, atol=1e-12)
    assert f.d == pytest.approx(15.0)
    line = np.column_stack([np.zeros(10), np.full(10, 15.0), np.linspace(0, 9, 10)])   # collinear (profile)
    f2 = fit_plane(line, np.array([0.2, 0.98, 0.0]))
    assert abs(f2.n @ np.array([0.0, 0.0, 1.0])) < 1e-12 and f2.n[1] > 0.9


@pytest.mark.parametrize("estimator", [ISAM2Filter, BatchSmoother])
def test_constraint_plane_estimated_and_vertical(estimator):
    scene = make_scene(K=15, sigma_points=0.01, planes=PLANES, seed=3)
    cfg = make_config().model_copy(update={"constraints": ConstraintConfig(facades=("wall_n",))})
    est = estimator()
    res = est.run(scene.epochs, make_ctx(scene, cfg))
    assert res.complete
    err = np.linalg.norm(res.positions - scene.truth_t, axis=1)
    assert err[-1] < 0.02
    if isinstance(est, ISAM2Filter):
        run = est.run_data
        key = run.builder.planes.key("wall_n")
        pl = plane_from_value(run.backend.estimate().atOrientedPlane3(key))
        assert abs(pl.n[2]) < 1e-5                            # verticality (near-perfect measurement rows)
        assert np.degrees(np.arccos(min(1.0, pl.n @ np.array([0.0, 1.0, 0.0])))) < 0.2
        assert pl.d == pytest.approx(15.0, abs=0.02)


@pytest.mark.parametrize("estimator", [ISAM2Filter, BatchSmoother, FixedLagSmoother])
def test_constraint_plane_survives_a_gap_in_its_observation(estimator):
    """A constraint facade seen, then out of view for longer than every window (1.6 s > fixed_lag_s and
    >> the filter's 1.5-epoch window), then seen again: its plane state must still exist (as in the IEKF,
    whose plane states stay for the whole run). Regression: the windowed backend marginalised P(c) and
    failed with "timestamp supplied for key 'p0', but no value exists" when the facade came back."""
    K = 40
    seen = make_scene(K=K, sigma_points=0.01, planes=PLANES, seed=3)
    unseen = make_scene(K=K, sigma_points=0.01, planes=tuple(p for p in PLANES if p[0] != "wall_n"), seed=4)
    gap = range(10, 26)
    epochs = [unseen.epochs[k] if k in gap else seen.epochs[k] for k in range(K)]
    assigner = seen.assigner
    assigner.table.update(unseen.assigner.table)
    scene = Scene(epochs, seen.truth_t, seen.truth_theta, assigner, seen.dt)
    cfg = make_config().model_copy(update={"constraints": ConstraintConfig(facades=("wall_n",))})
    res = estimator().run(scene.epochs, make_ctx(scene, cfg))
    assert res.complete and res.epochs == K
    err = np.linalg.norm(res.positions - scene.truth_t, axis=1)
    assert err.max() < 0.05


@pytest.mark.parametrize("estimator", [ISAM2Filter, BatchSmoother])
def test_leaning_constraint_plane_with_relation_none(estimator):
    """constraints.relation = "none": no verticality rows, the plane variable may lean (0.5 deg here, exact
    points): its estimate has the lean, the vertical one would not."""
    a = np.radians(0.5)
    n = np.array([0.0, np.cos(a), np.sin(a)])
    planes = BOX_PLANES[:2] + (("wall_n", Plane(n, 15.0), "constraint"),) + BOX_PLANES[3:]
    scene = make_scene(K=15, sigma_points=0.0, planes=planes, seed=3)
    # make_scene draws wall heights after placing the points on the plane: put wall_n's back on the leaning one
    for ep in scene.epochs:
        asg = scene.assigner.table.pop(np.ascontiguousarray(ep.points_b).tobytes())
        k = ep.index
        R = euler_to_matrix(scene.truth_theta[k])
        pw = ep.points_b @ R.T + scene.truth_t[k]
        on = asg.plane_index == asg.plane_ids.index("wall_n")
        pw[on, 1] = (15.0 - n[2] * pw[on, 2]) / n[1]
        ep.points_b[:] = (pw - scene.truth_t[k]) @ R
        scene.assigner.add(ep.points_b, replace(asg, points_b=ep.points_b))
    cfg = make_config().model_copy(update={"constraints": ConstraintConfig(facades=("wall_n",), relation="none")})
    est = estimator()
    res = est.run(scene.epochs, make_ctx(scene, cfg))
    nd = np.asarray(res.diagnostics["constraint_planes"]["wall_n"])
    assert np.degrees(np.arccos(min(1.0, nd[:3] @ n))) < 0.01
    assert nd[3] == pytest.approx(15.0, abs=1e-3)
    assert np.max(np.linalg.norm(res.positions - scene.truth_t, axis=1)) < 1e-3
