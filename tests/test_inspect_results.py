"""`georef-fg inspect RESULTS_DIR`: per estimator the median assigned points and planes per epoch, the distinct
facades over the run and the comparison with the thesis's Table 5.1 (value, thesis value, deviation %, within
+-30 %). Driven through the CLI; expected numbers computed independently from the files written."""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from georef_fg.cli import main
from georef_fg.io import results as rio

REPO = Path(__file__).resolve().parents[1]


def write_results(d: Path, name: str, rows: dict[str, tuple[np.ndarray, np.ndarray, int | None]]) -> None:
    """A results folder: summary.json (dataset name, per estimator distinct_facades) + trajectory CSVs."""
    d.mkdir(parents=True)
    est = {}
    for n, (pts, planes, facades) in rows.items():
        K = len(pts)
        tab = rio.trajectory_table(np.arange(K) * 0.1, np.zeros((K, 3)) + [364000.0, 5621000.0, 60.0],
                                   np.zeros((K, 3)), np.tile(np.eye(6) * 1e-4, (K, 1, 1)), pts, planes)
        rio.write_trajectory_csv(d / f"trajectory_{n}.csv", tab)
        est[n] = {"epochs": K} if facades is None else {"epochs": K, "distinct_facades": facades,
                                                         "distinct_dtm_cells": 7}
    rio.write_summary(d, {"dataset": {"name": name, "model_facades": 120}, "estimators": est})


def run_cli(capsys, *args) -> tuple[int, str, str]:
    rc = main(list(args))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_courtyard_counts_against_table_5_1(tmp_path, capsys):
    rng = np.random.default_rng(4)
    pts = rng.integers(1500, 3200, 201)
    planes = rng.integers(50, 150, 201)
    lkf = np.zeros(201, dtype=int)
    d = tmp_path / "cy"
    write_results(d, "inner_courtyard", {"iekf": (pts, planes, 80), "lkf": (lkf, lkf, 0),
                                         "smoother": (pts + 700, planes, None)})
    rc, out, _ = run_cli(capsys, "inspect", str(d), "--json")
    assert rc == 0
    info = json.loads(out)
    assert info["kind"] == "results" and info["thesis_scenario"] == "inner_courtyard"
    e = info["estimators"]["iekf"]
    med = float(np.median(pts))
    assert e["median_assigned_points"] == med and e["median_assigned_planes"] == float(np.median(planes))
    assert e["distinct_facades"] == 80 and e["epochs"] == 201
    c = e["table_5_1"]["assigned_points"]
    assert c["thesis"] == 2000.0 and c["deviation_percent"] == pytest.approx(100 * (med - 2000) / 2000)
    assert c["within_band"] == (abs(med - 2000) <= 600)
    f = e["table_5_1"]["assigned_facades"]
    assert f["deviation_percent"] == pytest.approx(100 * (80 - 98) / 98) and f["within_band"] is True
    # an estimator that assigns nothing has no comparison; one without a recorded facade count says so
    assert "table_5_1" not in info["estimators"]["lkf"]
    s = info["estimators"]["smoother"]
    assert s["distinct_facades"] is None and s["table_5_1"]["assigned_facades"]["within_band"] is None
    assert s["table_5_1"]["assigned_points"]["within_band"] == bool(abs(np.median(pts + 700) - 2000) <= 600)
    # the text table names the band and flags in / OUT
    rc, out, _ = run_cli(capsys, "inspect", str(d))
    assert rc == 0 and "inner_courtyard" in out and "+-30 %" in out
    line = next(ln for ln in out.splitlines() if ln.startswith("iekf"))
    assert f"{med:.0f} vs 2000" in line and "80 vs 98" in line and " in" in line


def test_band_edges_and_the_canyon(tmp_path, capsys):
    """455 = 350 + 30 % is in, 456 is out; 29 facades (41 - 29.3 %) in, 28 out."""
    d = tmp_path / "uc"
    write_results(d, "urban_canyon_artificial", {"a": (np.full(5, 455), np.full(5, 40), 29),
                                                 "b": (np.full(5, 456), np.full(5, 40), 28)})
    rc, out, _ = run_cli(capsys, "inspect", str(d), "--json")
    e = json.loads(out)["estimators"]
    assert rc == 0
    assert e["a"]["table_5_1"]["assigned_points"]["within_band"] is True
    assert e["b"]["table_5_1"]["assigned_points"]["within_band"] is False
    assert e["a"]["table_5_1"]["assigned_facades"]["within_band"] is True
    assert e["b"]["table_5_1"]["assigned_facades"]["within_band"] is False


def test_other_dataset_has_no_comparison(tmp_path, capsys):
    d = tmp_path / "x"
    write_results(d, "xanten_street", {"iekf": (np.full(3, 100), np.full(3, 9), 5)})
    rc, out, _ = run_cli(capsys, "inspect", str(d), "--json")
    info = json.loads(out)
    assert rc == 0 and info["thesis_scenario"] is None and "table_5_1" not in info["estimators"]["iekf"]


def test_broken_summary_is_a_one_line_error(tmp_path, capsys):
    d = tmp_path / "bad"
    d.mkdir()
    (d / "summary.json").write_text("{not json")
    rc, out, err = run_cli(capsys, "inspect", str(d))
    assert rc == 1 and err.startswith("error: ") and "summary.json" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_inspect_after_a_short_run(tmp_path):
    """`georef-fg run` (40 canyon epochs, iekf) then `georef-fg inspect RESULTS_DIR --json`: the medians are those
    of the trajectory CSV's columns, the facade count that of summary.json."""
    exe = REPO / ".venv" / "bin" / "georef-fg"
    out = tmp_path / "results" / "uc"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    p = subprocess.run([str(exe), "run", str(REPO / "scenarios" / "urban_canyon_artificial.toml"), "--out",
                        str(out), "--estimators", "iekf", "--epochs", "40", "--no-report", "--quiet"],
                       capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    p = subprocess.run([str(exe), "inspect", str(out), "--json"], capture_output=True, text=True, timeout=60,
                       env=env, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    info = json.loads(p.stdout)
    csv = np.genfromtxt(out / "trajectory_iekf.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    e = info["estimators"]["iekf"]
    assert e["epochs"] == 40 and e["median_assigned_points"] == float(np.median(csv["n_points"]))
    assert e["median_assigned_points"] > 0
    assert e["median_assigned_planes"] == float(np.median(csv["n_planes"]))
    summ = json.loads((out / "summary.json").read_text())
    assert e["distinct_facades"] == summ["estimators"]["iekf"]["distinct_facades"] > 0
    c = e["table_5_1"]["assigned_points"]
    assert c["thesis"] == 350.0 and c["deviation_percent"] == pytest.approx(100 * (c["value"] - 350) / 350)
