"""Constraint-facade planes in summary.json: the true wall face of a simulated facade, the plane errors, the
graph estimators' plane output (values and sigmas), the summarised diagnostics, and one short end-to-end run."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest

from georef_fg.config import ConstraintConfig
from georef_fg.conventions import Plane
from georef_fg.evaluation.planes import TruePlane, plane_errors, true_facade_plane
from georef_fg.estimators.graph.factors import plane_from_value
from georef_fg.estimators.graph.plane_output import plane_sigmas
from georef_fg.estimators.isam2_filter import ISAM2Filter
from georef_fg.estimators.smoother import BatchSmoother
from georef_fg.pipeline import _scalar_diagnostics, constraint_plane_summary
from georef_fg.sim.config import WorldEffects
from georef_fg.sim.world import MeshBuilder, true_wall

sys.path.insert(0, str(Path(__file__).parent))
from test_graph_constraints import PLANES  # noqa: E402
from test_graph_synthetic import make_config, make_ctx, make_scene  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _wall(length=20.0, height=12.0, seed=5, **eff):
    """A model wall polygon (bottom edge first, outward normal -y) and its simulated true counterpart."""
    poly = np.array([[0.0, 0.0, 0.0], [length, 0.0, 0.0], [length, 0.0, height], [0.0, 0.0, height]])
    effects = WorldEffects(**eff)
    mb = MeshBuilder()
    true_wall(mb, poly, True, effects, np.random.default_rng(seed))
    V, T, _ = mb.build()
    # the simulator's first two draws of this generator are the wall's offset and tilt (sim.world.true_wall)
    r = np.random.default_rng(seed)
    offset = r.normal(0.0, effects.facade_offset_sigma_m)
    tilt = math.radians(r.normal(0.0, effects.facade_tilt_sigma_deg))
    return poly, V, T, offset, tilt


def test_true_facade_plane_is_the_simulated_wall_face():
    """Independent construction: the wall is shifted by `offset` along n = (0,-1,0) and tilted by `tilt` about
    its bottom edge (the x axis through the origin), so the face normal is Rx(tilt) n and it passes through
    offset * n. Window backs (15 cm behind) and balconies must not pull the fit."""
    # every window with its back 15 cm behind the face (no room behind it), so a naive fit must be pulled
    poly, V, T, offset, tilt = _wall(seed=5, facade_tilt_sigma_deg=0.3, balcony_probability=0.5,
                                     window_interior_probability=0.0)
    n0 = np.array([0.0, -1.0, 0.0])
    c, s = math.cos(tilt), math.sin(tilt)
    Rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    n_true = Rx @ n0
    d_true = float(n_true @ (offset * n0))
    tp = true_facade_plane(V, T, poly, Plane(n0, 0.0))
    assert tp is not None
    # to 1e-6: the back faces of the simulated balcony boxes touch the wall (d/2 (1 - cos tilt) = 15 um off it)
    np.testing.assert_allclose(tp.plane.n, n_true, atol=1e-6)
    assert tp.plane.d == pytest.approx(d_true, abs=1e-5)           # (1e-6 rad x 10 m lever to the origin)
    assert tp.rms_m < 1e-5
    # the naive fit of every parallel triangle vertex near the wall (window backs included) is off by mm (200x
    # the true-plane fit's tolerance above)
    A, B, C = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    nrm = np.cross(B - A, C - A)
    par = np.abs(nrm[:, 1]) > 0.99 * np.linalg.norm(nrm, axis=1)
    near = par & (np.abs((A + B + C)[:, 1] / 3) < 0.5)
    naive, _ = Plane.fit(np.concatenate([A[near], B[near], C[near]]))
    assert abs(abs(naive.d) - abs(d_true)) > 0.002


def test_true_facade_plane_none_without_the_facade():
    poly, V, T, _, _ = _wall()
    far = poly + np.array([0.0, 30.0, 0.0])                  # a model wall where the mesh has nothing
    assert true_facade_plane(V, T, far, Plane(np.array([0.0, -1.0, 0.0]), -30.0)) is None
    assert true_facade_plane(V, np.zeros((0, 3), dtype=int), poly, Plane(np.array([0.0, -1.0, 0.0]), 0.0)) is None


def test_plane_errors_closed_form():
    """True face: y = 0 (n = -y, d = 0), centroid (10, 0, 5), corners of a 20 x 10 wall. Estimate: rotated by
    a about z and shifted: closed-form angle and distances."""
    n_t = np.array([0.0, -1.0, 0.0])
    corners = np.array([[0, 0, 0], [20, 0, 0], [20, 0, 10], [0, 0, 10]], float)
    tp = TruePlane(Plane(n_t, 0.0), 200.0, np.array([10.0, 0.0, 5.0]), corners, 0.0)
    a = math.radians(0.05)
    n_e = np.array([math.sin(a), -math.cos(a), 0.0])
    d_e = 0.01                                                # n_e . p = 0.01
    e = plane_errors(2.0 * n_e, 2.0 * d_e, tp)                # scaling must not matter
    assert e["angle_deg"] == pytest.approx(0.05, rel=1e-9)
    assert e["distance_m"] == pytest.approx(10 * math.sin(a) - 0.01, abs=1e-12)
    assert e["max_distance_m"] == pytest.approx(max(0.01, abs(20 * math.sin(a) - 0.01)), abs=1e-12)


def test_graph_plane_sigmas_against_numerical_retraction():
    """sigma of [n, d] from the OrientedPlane3 tangent covariance = sqrt(diag(J C J^T)) with J the numerical
    derivative of [n, d](retract(delta)) at 0 (central differences)."""
    p = gtsam.OrientedPlane3(gtsam.Unit3(np.array([0.6, 0.8, 0.0])), -4.0)
    rng = np.random.default_rng(2)
    L = rng.normal(size=(3, 3)) * 1e-3
    C = L @ L.T
    J = np.zeros((4, 3))
    h = 1e-6
    for j in range(3):
        dp = np.zeros(3)
        dp[j] = h
        a, b = plane_from_value(p.retract(dp)), plane_from_value(p.retract(-dp))
        J[:, j] = (np.append(a.n, a.d) - np.append(b.n, b.d)) / (2 * h)
    expected = np.sqrt(np.diag(J @ C @ J.T))
    np.testing.assert_allclose(plane_sigmas(p, C), expected, rtol=1e-5, atol=1e-12)


@pytest.mark.parametrize("estimator", [ISAM2Filter, BatchSmoother])
def test_graph_estimators_report_their_constraint_plane(estimator):
    scene = make_scene(K=15, sigma_points=0.01, planes=PLANES, seed=3)
    cfg = make_config().model_copy(update={"constraints": ConstraintConfig(facades=("wall_n",))})
    res = estimator().run(scene.epochs, make_ctx(scene, cfg))
    nd = np.asarray(res.diagnostics["constraint_planes"]["wall_n"])
    sig = np.asarray(res.diagnostics["constraint_plane_sigmas"]["wall_n"])
    true = dict((p[0], p[1]) for p in PLANES)["wall_n"]
    assert np.linalg.norm(nd[:3]) == pytest.approx(1.0, abs=1e-12)
    assert math.degrees(math.acos(min(1.0, abs(float(nd[:3] @ true.n))))) < 0.2
    assert abs(nd[3] - true.d) < 0.02
    assert np.all(np.isfinite(sig)) and 0 < sig[3] < 0.05
    summ = constraint_plane_summary(res.diagnostics)
    assert summ["wall_n"]["n"] == nd[:3].tolist() and summ["wall_n"]["sigma_d"] == sig[3]


def test_scalar_diagnostics_summarises_per_epoch_arrays():
    diag = {"n_gated": np.array([0, 3, 0, 5]), "constraint_active": np.array([False, True, True, False]),
            "assignment_change": np.array([0.2, 0.01]), "rounds": np.int64(2), "kind": "riegl",
            "constraint_planes": {"f": [1.0, 0.0, 0.0, 2.0]}, "constraint_init_epoch": {"f": 3},
            "smoothed": object(), "matrix": np.zeros((3, 3))}
    out = _scalar_diagnostics(diag)
    assert out["n_gated"] == {"n": 4, "sum": 8, "max": 5, "nonzero": 2}
    assert out["constraint_active"] == {"n": 4, "sum": 2, "max": 1, "nonzero": 2}
    assert out["assignment_change"] == {"n": 2, "mean": pytest.approx(0.105), "max": 0.2, "last": 0.01}
    assert out["rounds"] == 2 and type(out["rounds"]) is int and out["kind"] == "riegl"
    assert not {"constraint_planes", "constraint_init_epoch", "smoothed", "matrix"} & set(out)
    json.dumps(out)
    s = constraint_plane_summary({**diag, "constraint_plane_sigmas": {"f": [0.1, 0.2, 0.0, 0.01]}})
    assert s == {"f": {"n": [1.0, 0.0, 0.0], "d": 2.0, "sigma_n": [0.1, 0.2, 0.0], "sigma_d": 0.01, "init_epoch": 3}}
    assert constraint_plane_summary({"n_gated": np.zeros(2)}) is None


@pytest.mark.slow
def test_short_constraint_run_puts_planes_and_truth_errors_in_summary(tmp_path):
    """A 60-epoch constraint-facade canyon through the pipeline: the IEKF's plane, its sigmas and its errors
    against the true wall face (recomputed here from the dataset's mesh) in summary.json; `evaluate` keeps them."""
    from georef_fg._o3d import o3d
    from georef_fg.evaluation.summary import evaluate_results_dir
    from georef_fg.io.dataset import load_dataset
    from georef_fg.pipeline import run, simulate_cached
    from georef_fg.sim.config import load_scenario

    scenario = REPO / "scenarios" / "urban_canyon_riegl_constraint.toml"
    ds_path = simulate_cached(scenario, tmp_path / ".cache", epochs=60)
    ds = load_dataset(ds_path)
    sc = load_scenario(scenario)
    res = run(ds, sc.estimation, ["iekf"], tmp_path / "r", epochs=60, dataset_path=ds_path)
    e = res.summary["estimators"]["iekf"]
    pl = e["constraint_planes"]["UC_W00_wall0"]
    assert pl["init_epoch"] == 0 and pl["sigma_d"] > 0 and abs(pl["n"][2]) < 1e-9
    assert isinstance(e["diagnostics"]["n_gated"]["sum"], int)
    mesh = o3d.io.read_triangle_mesh(str(ds_path / "truth" / "true_world.ply"))
    fac = ds.model.facade("UC_W00_wall0")
    tp = true_facade_plane(np.asarray(mesh.vertices), np.asarray(mesh.triangles), fac.polygon, fac.plane)
    exp = plane_errors(np.asarray(pl["n"]), pl["d"], tp)
    for k, v in exp.items():
        assert pl[k] == pytest.approx(v, abs=1e-12)
    assert pl["truth"]["fit_rms_m"] < 1e-6
    assert pl["angle_deg"] < 1.0 and abs(pl["distance_m"]) < 0.2      # a plausible estimate after 0.6 s
    again = evaluate_results_dir(tmp_path / "r")["estimators"]["iekf"]["constraint_planes"]["UC_W00_wall0"]
    assert again == pl
