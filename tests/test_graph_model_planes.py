"""graph.model_plane_sigma_m: the LoD-2 model facades as plane variables with a prior at their model plane.

Box scene whose east wall is 5 cm off in the model (the scanner sees the true wall) and has three times the
points of the west wall: with fixed planes the east position error is the point-weighted mean of the two
walls' model errors; with model planes whose prior sigma s dominates the (precise) point information it is the
prior-weighted one -- closed forms of the same 1-D least-squares problem."""
from __future__ import annotations

import math

import numpy as np
import pytest

from georef_fg.config import GraphConfig
from georef_fg.conventions import Plane, euler_to_matrix
from georef_fg.errors import ConfigError
from georef_fg.estimators.base import Assignment, Epoch
from georef_fg.estimators.fixed_lag import FixedLagSmoother
from georef_fg.estimators.iekf import IEKF
from georef_fg.estimators.graph import fast_window
from georef_fg.estimators.isam2_filter import ISAM2Filter
from georef_fg.estimators.smoother import BatchSmoother
from georef_fg.config import parse_model
from test_graph_synthetic import FakeAssigner, Scene, constant_velocity_truth, make_config, make_ctx, sample_plane_points

SIGMA_P = 0.02                      # make_config's sigma_ls_model_m
ERR_E = 0.05                        # the east wall's model error (m, along its normal)
K = 15
# (id, true plane, model plane, kind, points per epoch)
WALLS = (
    ("wall_e", Plane(np.array([1.0, 0.0, 0.0]), 20.0), Plane(np.array([1.0, 0.0, 0.0]), 20.0 + ERR_E), "model", 36),
    ("wall_w", Plane(np.array([-1.0, 0.0, 0.0]), 20.0), Plane(np.array([-1.0, 0.0, 0.0]), 20.0), "model", 12),
    ("wall_n", Plane(np.array([0.0, 1.0, 0.0]), 15.0), Plane(np.array([0.0, 1.0, 0.0]), 15.0), "model", 12),
    ("wall_s", Plane(np.array([0.0, -1.0, 0.0]), 15.0), Plane(np.array([0.0, -1.0, 0.0]), 15.0), "model", 12),
    ("dtm:0", Plane(np.array([0.0, 0.0, 1.0]), 0.0), Plane(np.array([0.0, 0.0, 1.0]), 0.0), "dtm", 12),
)


def _symmetric_points(plane: Plane, center: np.ndarray, m: int, rng: np.random.Generator) -> np.ndarray:
    """m points on the plane, point-symmetric about the foot of `center` on it: the rotation columns of the
    point rows sum to zero on every wall, so the east position decouples from the attitude (1-D closed form)."""
    c = center - plane.signed_distance(center[None])[0] * plane.n
    half = sample_plane_points(plane, center, m // 2, rng)
    return np.vstack([half, 2.0 * c - half])


def _scene(seed: int = 5) -> Scene:
    rng = np.random.default_rng(seed)
    tt, th = constant_velocity_truth(K, 0.1)
    assigner, epochs = FakeAssigner(), []
    for k in range(K):
        R = euler_to_matrix(th[k])
        parts = [(_symmetric_points(true, tt[k], m, rng), model, kind, j)
                 for j, (_, true, model, kind, m) in enumerate(WALLS)]
        Pw = np.vstack([p for p, *_ in parts])
        pb = (Pw - tt[k]) @ R
        asg = Assignment(pb, np.vstack([np.tile(mo.n, (len(p), 1)) for p, mo, _, _ in parts]),
                         np.concatenate([np.full(len(p), mo.d) for p, mo, _, _ in parts]),
                         np.concatenate([np.full(len(p), 0.05 if kd == "dtm" else SIGMA_P) for p, _, kd, _ in parts]),
                         np.concatenate([np.full(len(p), j) for p, _, _, j in parts]),
                         tuple(w[0] for w in WALLS), tuple(w[3] for w in WALLS))
        assigner.add(pb, asg)
        epochs.append(Epoch(index=k, time_s=k * 0.1, points_b=pb, scanner_id=np.zeros(len(pb), dtype=int)))
    return Scene(epochs, tt, th, assigner, 0.1)


def expected_east_error(s: float | None) -> float:
    """East error of the pose: each wall measures it (east wall: ERR_E, west wall: 0) with variance s^2 + 1/w,
    w = its points' total weight over the run (fixed planes: s = 0)."""
    w_e = WALLS[0][4] * K / SIGMA_P ** 2
    w_w = WALLS[1][4] * K / SIGMA_P ** 2
    v_e, v_w = (s or 0.0) ** 2 + 1 / w_e, (s or 0.0) ** 2 + 1 / w_w
    return ERR_E * (1 / v_e) / (1 / v_e + 1 / v_w)


def _config(s: float | None):
    """make_config with the model planes (sigma s) in the graph AND the IEKF."""
    cfg = make_config(model_plane_sigma_m=s)
    return cfg.model_copy(update={"iekf": cfg.iekf.model_copy(update={"model_plane_sigma_m": s})})


@pytest.mark.parametrize("s", [None, 0.03])
@pytest.mark.parametrize("estimator", [BatchSmoother, ISAM2Filter, FixedLagSmoother, IEKF])
def test_east_error_is_the_closed_form(estimator, s):
    scene = _scene()
    cfg = _config(s)
    res = estimator().run(scene.epochs, make_ctx(scene, cfg))
    assert res.complete
    e = res.positions[:, 0] - scene.truth_t[:, 0]
    want = expected_east_error(s)
    assert abs(want - expected_east_error(None if s else 0.03)) > 0.01        # the two models differ by > 1 cm
    last = slice(-1, None) if estimator is not BatchSmoother else slice(None)   # filters: the newest epoch
    np.testing.assert_allclose(e[last], want, atol=1.5e-3)
    shifts = res.diagnostics.get("model_plane_shifts")
    if s is None:
        assert not shifts
        return
    assert set(shifts) == {"wall_e", "wall_w", "wall_n", "wall_s"}                # DTM cells stay fixed
    # the east wall's estimate = true wall + pose error (the points are placed with the pose): shift e - ERR_E;
    # the west wall's (normal -x): -e
    assert shifts["wall_e"][0] == pytest.approx(want - ERR_E, abs=2e-3)
    assert shifts["wall_w"][0] == pytest.approx(-want, abs=2e-3)
    if estimator in (BatchSmoother, IEKF):                                       # marginals: sigma_d < s
        assert 0.0 < shifts["wall_e"][1] < s
    if estimator is IEKF:
        assert not res.diagnostics["constraint_planes"]                         # model planes are not those
        assert not res.diagnostics["constraint_active"].any()


def test_tiny_prior_is_the_fixed_model():
    """sigmas -> 0: the plane variables are held at the model planes: the fixed-plane solution (to 1e-5 m)."""
    scene = _scene()
    a = BatchSmoother().run(scene.epochs, make_ctx(scene, make_config()))
    b = BatchSmoother().run(scene.epochs, make_ctx(scene, make_config(model_plane_sigma_m=1e-6,
                                                                      model_plane_sigma_normal_deg=1e-4)))
    np.testing.assert_allclose(b.positions, a.positions, atol=1e-5)


def test_fused_window_loop_is_not_used_with_model_planes():
    scene = _scene()
    assert fast_window.applies(make_ctx(scene, make_config()))
    assert not fast_window.applies(make_ctx(scene, make_config(model_plane_sigma_m=0.03)))


@pytest.mark.parametrize("bad", [{"model_plane_sigma_m": -0.01}, {"model_plane_sigma_m": 0.0},
                                 {"model_plane_sigma_normal_deg": 0.0}])
def test_sigma_out_of_range_names_the_key(bad):
    with pytest.raises(ConfigError) as ei:
        parse_model(GraphConfig, bad, "x.toml")
    assert next(iter(bad)) in str(ei.value)


def test_summary_entry_and_truth_comparison():
    """summary.json's "model_planes": shifts, RMS and max; the evaluation adds each true shift (the true face's
    centroid along the model normal minus the model d) and the error, from a stand-in FacadeTruth."""
    import types

    from georef_fg.evaluation.planes import evaluate_model_planes
    from georef_fg.pipeline import model_plane_summary

    entry = model_plane_summary({"model_plane_shifts": {"a": [0.03, 0.01], "b": [-0.04, math.nan]}})
    assert entry["n"] == 2 and entry["shift_rms_m"] == pytest.approx(math.sqrt((0.03 ** 2 + 0.04 ** 2) / 2))
    assert entry["shift_max_abs_m"] == pytest.approx(0.04) and entry["sigma_mean_m"] == pytest.approx(0.01)
    assert entry["planes"]["b"]["sigma_m"] is None
    assert model_plane_summary({}) is None
    model = {"a": Plane(np.array([1.0, 0.0, 0.0]), 20.0), "b": Plane(np.array([0.0, -1.0, 0.0]), 5.0)}
    true = {"a": types.SimpleNamespace(centroid=np.array([20.025, 3.0, 4.0]))}     # b: no truth
    truth = types.SimpleNamespace(plane=lambda f: true.get(f), model_plane=lambda f: model.get(f))
    evaluate_model_planes(entry, truth)
    assert entry["planes"]["a"]["true_shift_m"] == pytest.approx(0.025)
    assert entry["planes"]["a"]["shift_error_m"] == pytest.approx(0.005)
    assert "true_shift_m" not in entry["planes"]["b"]
    assert entry["n_truth"] == 1 and entry["shift_error_rms_m"] == pytest.approx(0.005)


def test_iekf_constraint_facade_beside_model_planes_and_resume():
    """IEKF with model plane states AND a constraint facade: the constraints hold for the constraint plane
    only (|n| = 1, vertical), the model planes keep their (non-vertical allowed) normals; a run stopped
    half-way and continued from get_state() gives the uninterrupted run's numbers."""
    from georef_fg.config import ConstraintConfig
    from georef_fg.estimators.iekf import _Run

    scene = _scene()
    base = _config(0.03)
    cfg = base.model_copy(update={"constraints": ConstraintConfig(facades=("wall_n",))})
    kinds = {"wall_n": "constraint"}
    for ep in scene.epochs:                       # mark wall_n as the constraint facade in every assignment
        key = np.ascontiguousarray(ep.points_b).tobytes()
        a = scene.assigner.table[key]
        scene.assigner.table[key] = Assignment(a.points_b, a.normals, a.offsets, a.sigma_m, a.plane_index,
                                               a.plane_ids, tuple(kinds.get(i, k) for i, k in
                                                                  zip(a.plane_ids, a.plane_kind)))
    ctx = make_ctx(scene, cfg)
    full = _Run(ctx)
    for ep in scene.epochs:
        full.step(ep)
    lay = full.layout
    assert set(lay.plane_ids) == {"wall_e", "wall_w", "wall_n", "wall_s"}
    c = lay.plane_index("wall_n")
    n = full.x[lay.normal(c)]
    assert abs(np.linalg.norm(n) - 1.0) < 1e-9 and abs(n[2]) < 1e-9
    assert set(full.model_plane_shifts()) == {"wall_e", "wall_w", "wall_s"}
    assert set(full.planes()[0]) == {"wall_n"}
    half = _Run(ctx)
    for ep in scene.epochs[:7]:
        half.step(ep)
    state = half.get_state()
    cont = _Run(ctx)
    cont.set_state(state)
    for ep in scene.epochs[7:]:
        cont.step(ep)
    np.testing.assert_array_equal(cont.x, full.x)
    np.testing.assert_array_equal(cont.P, full.P)
    assert cont.model_plane_shifts() == full.model_plane_shifts()
