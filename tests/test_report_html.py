"""The report from a synthetic results directory: every figure, every table row, numbers equal summary.json.

The fake is honest: a true trajectory (straight street, 20 Hz), a laser-tracker reference that is the true
reflector position, and per estimator a known position error e_k (orientation exact), so the reflector error
is e_k and its RMSE is known in closed form. summary.json is written by the project's own evaluation
(evaluate_results_dir) and checked against the closed form before the report is built.
"""
from __future__ import annotations

import base64
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from lxml import html as lhtml

from georef_fg.config import EstimationConfig
from georef_fg.conventions import euler_to_matrix
from georef_fg.crs import make_local_frame
from georef_fg.evaluation.summary import evaluate_results_dir
from georef_fg.io import results as rio
from georef_fg.objectspace.building import BuildingModel, facade_from_rings
from georef_fg.objectspace.dtm import DTM
from georef_fg.report.clouds import write_estimator_clouds
from georef_fg.report.data import cumulative_rmse, load_results
from georef_fg.report.html import SUMMARY_COLUMNS, build_report, format_value, get_path

pytestmark = pytest.mark.slow   # builds whole reports (a few seconds under load)

LEVER = np.array([0.4, -0.3, 1.6])
RATE_HZ = 20.0
K = 240
#: Per estimator: (bias e/n/u (m), noise sigma (m)) of the position error; sigma_est = the reported sigmas.
ERRORS = {"pose": ((0.30, -0.20, 0.50), 0.8), "lkf": ((0.10, -0.05, 0.20), 0.15),
          "iekf": ((0.04, 0.02, 0.05), 0.03), "isam2": ((0.045, 0.015, 0.05), 0.03),
          "smoother": ((0.02, 0.01, 0.03), 0.015)}


def _model() -> BuildingModel:
    f = []
    for side, x in (("w", -8.0), ("e", 8.0)):
        for j, (y0, y1) in enumerate(((-5.0, 15.0), (15.0, 40.0), (40.0, 60.0))):
            h = 12.0 + 3 * j
            ring = [(x, y0, 0.0), (x, y1, 0.0), (x, y1, h), (x, y0, h)]
            f.append(facade_from_rings(f"{side}{j}", "wall", f"b{side}{j}", ring))
            xo = x - 10.0 if side == "w" else x + 10.0
            f.append(facade_from_rings(f"{side}{j}r", "roof", f"b{side}{j}",
                                       [(x, y0, h), (x, y1, h), (xo, y1, h), (xo, y0, h)]))
    return BuildingModel(f)


def _truth(times: np.ndarray):
    s = 4.0 * (times - 1000.0)                        # 4 m/s along north from t = 1000 s
    t = np.column_stack([0.3 * np.sin(0.2 * s), s, 0.5 + 0.02 * s])
    theta = np.column_stack([0.01 * np.sin(times), 0.005 * np.cos(times), np.full_like(times, np.pi / 2)])
    return t, theta


AXES6 = ("east", "north", "up", "omega", "phi", "kappa")
#: degenerate_axes labels written per analysed estimator (filled by make_results).
DEGENERATE: dict[str, list[str]] = {}


def make_results(root: Path, with_clouds: bool = True):
    """Write a synthetic RESULTS_DIR; returns (fake dataset, {name: local-frame error (K,3)})."""
    rng = np.random.default_rng(7)
    frame = make_local_frame("EPSG:25832", [477_000.0, 5_550_000.0, 100.0])
    times = 1000.0 + np.arange(K) / RATE_HZ
    t_true, th_true = _truth(times)
    R = euler_to_matrix(th_true)
    # laser tracker at 50 Hz: the true reflector position t + R l
    rt = np.arange(times[0] - 0.5, times[-1] + 0.5, 0.02)
    rt_t, rt_th = _truth(rt)
    ref_local = rt_t + np.einsum("kij,j->ki", euler_to_matrix(rt_th), LEVER)
    rio.write_reference_csv(root / "reference.csv", rt, frame.to_project(ref_local))
    errors = {}
    for name, (bias, sig) in ERRORS.items():
        e = np.asarray(bias) * np.linspace(0.5, 1.5, K)[:, None] + rng.normal(0.0, sig, (K, 3))
        errors[name] = e
        pos = t_true + e
        sig_est = np.column_stack([np.full(K, 1.2 * sig), np.full(K, 1.1 * sig), np.full(K, 1.3 * sig)])
        sig_est[:5] *= np.linspace(20, 1, 5)[:, None]            # filter start-up
        cov = np.zeros((K, 6, 6))
        cov[:, [0, 1, 2], [0, 1, 2]] = sig_est ** 2
        cov[:, [3, 4, 5], [3, 4, 5]] = np.radians(0.05) ** 2
        n_planes = np.clip(12 + np.round(4 * np.sin(times / 2)).astype(int), 0, None)
        n_points = 30 * n_planes
        if name == "pose":
            n_planes[:] = 0
            n_points[:] = 0
        labels = None
        if name not in ("pose", "lkf"):     # weak in north where few planes are seen, all axes in one gap
            labels = np.where(n_planes < 10, "north", "").astype(object)
            labels[100:104] = "east;north;up;omega;phi;kappa"
            DEGENERATE[name] = list(labels)
        tab = rio.trajectory_table(times, frame.to_project(pos), th_true, cov, n_points, n_planes, labels)
        rio.write_trajectory_csv(root / f"trajectory_{name}.csv", tab)
        rio.write_tum(root / f"trajectory_{name}.tum", tab)
        rio.write_covariances(root / f"covariance_{name}.npy", cov)
    est = {n: {"runtime_s": 0.5 + i, "realtime_factor": (K / RATE_HZ) / (0.5 + i), "epochs": K,
               "mean_assigned_points": 0.0 if n == "pose" else 360.25,
               "mean_assigned_planes": 0.0 if n == "pose" else 12.0,
               "distinct_facades": None if n == "pose" else 6} for i, n in enumerate(ERRORS)}
    for n, labels in DEGENERATE.items():
        est[n]["degenerate_epochs"] = {a: sum(a in lab.split(";") for lab in labels) for a in AXES6}
        est[n]["degenerate_epochs_total"] = sum(bool(lab) for lab in labels)
    summary = {"dataset": {"name": "synthetic street", "epochs": K, "duration_s": (K - 1) / RATE_HZ,
                           "trajectory_length_m": 4.0 * (K - 1) / RATE_HZ, "rate_hz": RATE_HZ,
                           "points_per_epoch": {"captured": 5000, "subsampled": 800, "assigned": 350},
                           "assigned_facades": 6},
               "config": {"dataset_path": None, "frame": frame.to_dict(), "reference_lever_arm_b": LEVER.tolist(),
                          "seed": 4242, "estimation": EstimationConfig().model_dump(mode="json")},
               "version": "0.1.0", "preprocess_s": 0.75, "estimators": est}
    rio.write_summary(root, summary)
    evaluate_results_dir(root)
    model = _model()
    dtm = DTM.from_function(lambda x, y: 0.02 * y, (-30.0, 30.0), (-10.0, 70.0), 1.0, frame)
    dataset = SimpleNamespace(model=model, dtm=dtm, frame=frame, reference=None, root=root)
    if with_clouds:
        # body points: walls at x = +-8 m and the ground, seen from the true pose; the "assigned" ones are
        # the wall points, transformed with the iekf poses
        pts_b, ass_w = [], []
        pos = t_true + errors["iekf"]
        for k in range(K):
            y = t_true[k, 1] + rng.uniform(-10, 10, 60)
            wall = np.column_stack([np.where(rng.random(60) < 0.5, -8.0, 8.0), y, rng.uniform(0, 10, 60)])
            ground = np.column_stack([rng.uniform(-7, 7, 40), t_true[k, 1] + rng.uniform(-10, 10, 40),
                                      np.zeros(40)])
            ground[:, 2] = 0.02 * ground[:, 1]
            pw = np.vstack([wall, ground])
            pb = (pw - t_true[k]) @ R[k]
            pts_b.append(pb)
            ass_w.append(pb[:60] @ R[k].T + pos[k])
        write_estimator_clouds(root, "iekf", pts_b, pos, th_true, frame, ass_w, times)
    return dataset, errors


def _closed_form_rmse(e: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(e ** 2, axis=0))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("results")
    dataset, errors = make_results(root)
    path = build_report(root, dataset=dataset)
    return root, path, dataset, errors


EXPECTED_FIGURES = {"plan_view": "plan_view.png", "clouds": "clouds_iekf.png", "pose_change": "pose_change_iekf.png",
                    "pose_information_deviation": "pose_information_deviation.png",
                    "pose_change_pose": "pose_change_pose.png", "cumulative_rmse": "cumulative_rmse.png",
                    "error_bands": "error_bands.png", "nees": "nees.png", "degeneracy": "degeneracy.png"}


def test_summary_consistent_with_known_errors(report):
    root, _, _, errors = report
    s = rio.read_summary(root)
    for name, e in errors.items():
        r = s["estimators"][name]["rmse_m"]
        expect = _closed_form_rmse(e)
        # project-CRS axes differ from local ENU by grid scale and meridian convergence (< 0.5 % here)
        np.testing.assert_allclose([r["east"], r["north"], r["up"]], expect, rtol=0.01, atol=2e-3)


def test_every_figure_written_and_inlined(report):
    root, path, _, _ = report
    doc = lhtml.fromstring(path.read_text())
    for key, fname in EXPECTED_FIGURES.items():
        png = root / "figures" / fname
        assert png.is_file() and png.stat().st_size > 10_000, fname
        fig = doc.get_element_by_id(f"fig-{key}")
        assert fig.get("data-file") == fname
        src = fig.find("img").get("src")
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1]) == png.read_bytes()


def test_self_contained(report):
    _, path, _, _ = report
    text = path.read_text()
    doc = lhtml.fromstring(text)
    for el in doc.iter():
        for attr in ("src", "href"):
            v = el.get(attr)
            assert v is None or v.startswith("data:") or v.startswith("#"), (el.tag, v)
    assert "http://" not in text.replace("http://www.w3.org", "") and "https://" not in text


def test_summary_table_numbers_equal_summary_json(report):
    root, path, _, _ = report
    s = rio.read_summary(root)
    doc = lhtml.fromstring(path.read_text())
    table = doc.get_element_by_id("summary-table")
    rows = {tr.get("data-estimator"): tr for tr in table.iter("tr") if tr.get("data-estimator")}
    assert set(rows) == set(s["estimators"])
    for name, entry in s["estimators"].items():
        cells = {td.get("data-key"): td for td in rows[name].iter("td")}
        for _, key, scale, spec in SUMMARY_COLUMNS:
            td = cells[f"estimators.{name}.{key}"]
            value = get_path(entry, key)
            assert json.loads(td.get("data-value")) == value
            assert td.text_content() == format_value(value, scale, spec)
            if value is not None and key.startswith("rmse_m"):
                assert td.text_content() == f"{100 * value:.2f}"
        assert entry["nees_share_95"] is not None


def test_dataset_seed_versions_config_present(report):
    root, path, _, _ = report
    s = rio.read_summary(root)
    doc = lhtml.fromstring(path.read_text())
    ds = {td.get("data-key"): json.loads(td.get("data-value"))
          for td in doc.get_element_by_id("dataset-table").iter("td")}
    assert ds["dataset.points_per_epoch.subsampled"] == 800
    assert ds["dataset.trajectory_length_m"] == s["dataset"]["trajectory_length_m"]
    assert len(ds) == 9
    seeds = {td.get("data-key"): json.loads(td.get("data-value")) for td in doc.get_element_by_id("seed-table").iter("td")}
    assert seeds == {"config.seed": 4242}
    ver = {td.get("data-key"): json.loads(td.get("data-value"))
           for td in doc.get_element_by_id("versions-table").iter("td")}
    assert ver["versions.run.version"] == "0.1.0"
    assert json.loads(doc.get_element_by_id("config-json").text_content()) == s["config"]


def test_cumulative_rmse_ends_at_summary_rmse(report):
    root, _, dataset, _ = report
    data = load_results(root, dataset=dataset)
    s = data.summary
    for name in data.names:
        c = cumulative_rmse(data.errors[name])
        r = s["estimators"][name]["rmse_m"]
        np.testing.assert_allclose(c[-1], [r["east"], r["north"], r["up"]], rtol=1e-9)
        # the per-epoch NEES gives the share of the summary
        lo, hi = s["estimators"][name]["nees"]["interval"]
        v = data.nees[name][np.isfinite(data.nees[name])]
        assert math.isclose(np.mean((v >= lo) & (v <= hi)), s["estimators"][name]["nees_share_95"], abs_tol=1e-12)


def test_report_without_dataset_still_builds(tmp_path):
    make_results(tmp_path, with_clouds=False)
    path = build_report(tmp_path, clouds=True)
    doc = lhtml.fromstring(path.read_text())
    keys = {f.get("id") for f in doc.iter("figure")}
    assert {"fig-plan_view", "fig-cumulative_rmse", "fig-nees", "fig-error_bands"} <= keys
    assert "fig-clouds" not in keys
    assert "no dataset_path" in path.read_text()


def test_report_without_reference(tmp_path):
    """No laser tracker (e.g. the inner courtyard): plan view and pose figures only, and a note saying why."""
    dataset, _ = make_results(tmp_path, with_clouds=False)
    (tmp_path / "reference.csv").unlink()
    s = rio.read_summary(tmp_path)
    s["config"]["reference_lever_arm_b"] = None
    for e in s["estimators"].values():
        for k in ("rmse_m", "nees", "nees_share_95"):
            e.pop(k, None)
    rio.write_summary(tmp_path, s)
    path = build_report(tmp_path, dataset=dataset, clouds=False)
    doc = lhtml.fromstring(path.read_text())
    assert {f.get("id") for f in doc.iter("figure")} == {"fig-plan_view", "fig-pose_change",
                                                                 "fig-pose_change_pose", "fig-degeneracy"}
    assert "no laser-tracker reference" in path.read_text()
    cells = [td.text_content() for td in doc.get_element_by_id("summary-table").iter("td")]
    assert "–" in cells


def test_degeneracy_figure_and_table(report):
    """The weak-axes raster is drawn after the cumulative RMSE; the table's cells equal summary.json, whose
    counts equal the CSV labels; estimators without analysis (pose, lkf) are not listed."""
    from georef_fg.report.build import degeneracy_series
    from georef_fg.report.figures import weak_axis_matrix

    root, path, dataset, _ = report
    doc = lhtml.fromstring(path.read_text())
    ids = [f.get("id") for f in doc.iter("figure")]
    assert ids.index("fig-degeneracy") == ids.index("fig-cumulative_rmse") + 1
    s = rio.read_summary(root)
    table = doc.get_element_by_id("degeneracy-table")
    rows = {tr.get("data-estimator"): tr for tr in table.iter("tr") if tr.get("data-estimator")}
    assert set(rows) == set(DEGENERATE) == {"iekf", "isam2", "smoother"}
    for name, tr in rows.items():
        cells = {td.get("data-key"): td.get("data-value") for td in tr.iter("td")}
        e = s["estimators"][name]
        W = weak_axis_matrix(rio.read_trajectory_csv(root / f"trajectory_{name}.csv").degenerate_axes)
        assert int(cells[f"estimators.{name}.degenerate_epochs_total"]) == e["degenerate_epochs_total"] \
            == int(W.any(axis=0).sum())
        for i, a in enumerate(AXES6):
            assert int(cells[f"estimators.{name}.degenerate_epochs.{a}"]) == e["degenerate_epochs"][a] \
                == int(W[i].sum())
    assert list(degeneracy_series(load_results(root, dataset=dataset))) == ["iekf", "isam2", "smoother"]
