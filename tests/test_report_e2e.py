"""End to end on a short simulated run: the report from the pipeline's results directory, clouds re-assigned."""
from __future__ import annotations

import json
from pathlib import Path

import laspy
import numpy as np
import pytest
from lxml import html as lhtml

from georef_fg.report.html import SUMMARY_COLUMNS, build_report, format_value, get_path

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_report_of_a_short_pipeline_run(tmp_path):
    from georef_fg.config import EstimationConfig
    from georef_fg.io.dataset import load_dataset
    from georef_fg.pipeline import run
    from georef_fg.sim.config import load_scenario
    from georef_fg.sim.scenarios import simulate

    scenario = ROOT / "scenarios" / "urban_canyon_artificial.toml"
    ds_dir = simulate(scenario, tmp_path / "ds", epochs=25, progress=False)
    cfg: EstimationConfig = load_scenario(scenario).estimation
    out = tmp_path / "res"
    run(load_dataset(ds_dir), cfg, ["lkf", "iekf"], out, dataset_path=ds_dir)
    path = build_report(out)
    summary = json.loads((out / "summary.json").read_text())
    doc = lhtml.fromstring(path.read_text())
    figs = {f.get("id") for f in doc.iter("figure")}
    assert figs == {"fig-plan_view", "fig-clouds", "fig-pose_change", "fig-pose_information_deviation",
                    "fig-pose_change_pose", "fig-cumulative_rmse", "fig-error_bands", "fig-nees",
                    "fig-degeneracy"}
    # the degeneracy of the IEKF's epochs (lkf has no point observations): table row = summary.json
    deg_rows = {tr.get("data-estimator") for tr in doc.get_element_by_id("degeneracy-table").iter("tr")
                if tr.get("data-estimator")}
    assert deg_rows == {"iekf"} and "degenerate_epochs" in summary["estimators"]["iekf"]
    rows = {tr.get("data-estimator"): tr for tr in doc.get_element_by_id("summary-table").iter("tr")
            if tr.get("data-estimator")}
    assert set(rows) == {"pose", "lkf", "iekf"} == set(summary["estimators"])
    for name, tr in rows.items():
        cells = {td.get("data-key"): td.text_content() for td in tr.iter("td")}
        for _, key, scale, spec in SUMMARY_COLUMNS:
            assert cells[f"estimators.{name}.{key}"] == format_value(get_path(summary["estimators"][name], key),
                                                                     scale, spec)
    # clouds: project CRS in the file, the assigned points a non-empty subset of all points' extent
    crs_name = summary["dataset"]["crs"]
    all_las = laspy.read(str(out / "clouds" / "iekf_all.laz"))
    ass_las = laspy.read(str(out / "clouds" / "iekf_assigned.laz"))
    assert all_las.header.parse_crs().equals(ass_las.header.parse_crs())
    assert "25832" in crs_name and "UTM zone 32N" in all_las.header.parse_crs().name
    assert 0 < len(ass_las.points) <= len(all_las.points)
    traj = np.loadtxt(out / "trajectory_iekf.csv", delimiter=",", skiprows=1, usecols=range(15))
    centre = traj[:, 1:4].mean(axis=0)
    xyz = np.column_stack([all_las.x, all_las.y, all_las.z])
    assert np.median(np.linalg.norm(xyz[:, :2] - centre[:2], axis=1)) < 60.0   # around the street, project CRS
    # the re-assignment at the estimated poses is kept per epoch (n_planes, constraint flag) for rebuilds
    a = np.loadtxt(out / "clouds" / "iekf_assignment.csv", delimiter=",", skiprows=1, ndmin=2)
    assert a.shape == (summary["estimators"]["iekf"]["epochs"], 4)
    np.testing.assert_allclose(a[:, 0], traj[:, 0], atol=1e-6)
    assert a[:, 3].sum() == 0                            # no constraint facade configured
    assert build_report(out) == path                     # rebuilt from the files (clouds read back)
