"""End to end: the real estimators through the pipeline, and `georef-fg run` on a short simulated canyon."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from georef_fg.config import EstimationConfig
from georef_fg.io import results as rio
from georef_fg.pipeline import run

sys.path.insert(0, str(Path(__file__).parent))
from test_pipeline_run import FakeAssigner, make_dataset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "scenarios" / "urban_canyon_artificial.toml"


def test_registry_filters_agree_without_points(tmp_path):
    """With no assigned points the IEKF is the LKF (same state, prediction and pose update): equal to 1e-8 m,
    and the pipeline's plumbing (epochs, dt, initial state, pose information) is the same for both."""
    ds = make_dataset(tmp_path)
    res = run(ds, EstimationConfig(), ["lkf", "iekf"], tmp_path / "r", assigner=FakeAssigner())
    assert res.failed == {}
    a, b = res.results["lkf"], res.results["iekf"]
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-8)
    np.testing.assert_allclose(a.covariances, b.covariances, atol=1e-10)
    # the filter improves on its own input, the pose information (sigma 0.5 m here, configured 1 m)
    s = res.summary["estimators"]
    assert s["lkf"]["rmse_m"]["3d"] < s["pose"]["rmse_m"]["3d"]


@pytest.mark.slow
def test_cli_run_on_a_short_canyon(tmp_path):
    """`georef-fg run SCENARIO --epochs 100`: exit 0, the results files, a summary with RMSE per axis."""
    if not SCENARIO.is_file():
        pytest.fail(f"{SCENARIO} missing (H3 delivers the scenarios)")
    out = tmp_path / "results" / "canyon"
    exe = REPO / ".venv" / "bin" / "georef-fg"
    proc = subprocess.run([str(exe), "run", str(SCENARIO), "--out", str(out), "--estimators", "lkf,iekf",
                           "--epochs", "100", "--no-report", "--quiet"], capture_output=True, text=True,
                          timeout=300, env={**os.environ, "MPLBACKEND": "Agg"}, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "iekf" in proc.stdout and "E cm" in proc.stdout
    s = json.loads((out / "summary.json").read_text())
    for name in ("pose", "lkf", "iekf"):
        e = s["estimators"][name]
        assert set(e["rmse_m"]) == {"east", "north", "up", "horizontal", "3d"}
        assert all(np.isfinite(v) for v in e["rmse_m"].values())
        tab = rio.read_trajectory_csv(out / f"trajectory_{name}.csv")
        assert len(tab) == 100
        assert (out / f"trajectory_{name}.tum").is_file()
    assert s["estimators"]["iekf"]["epochs"] == 100
    assert s["estimators"]["iekf"]["mean_assigned_points"] > 0
    assert s["estimators"]["iekf"]["realtime_factor"] > 0
    assert s["config"]["dataset_path"] and Path(s["config"]["dataset_path"]).is_dir()
    # the simulated dataset is cached next to the results and reused
    cache = out.parent / ".cache"
    assert len(list(cache.iterdir())) == 1
    # evaluate gives the same numbers as the run
    proc2 = subprocess.run([str(exe), "evaluate", str(out)], capture_output=True, text=True, timeout=120)
    assert proc2.returncode == 0, proc2.stderr[-2000:]
    s2 = json.loads((out / "summary.json").read_text())
    assert s2["estimators"]["iekf"]["rmse_m"] == s["estimators"]["iekf"]["rmse_m"]
