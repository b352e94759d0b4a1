"""Issue 8 item 3: every bad dataset / config gives one clear line `error: <file>: <problem>` and exit code 1 from
`georef-fg run` (the CLI is driven as a subprocess); NaN points are dropped with a counted warning and empty epochs
are prediction only (exit 0, no NaN in any output)."""
from __future__ import annotations

import csv
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_fuzz_cli import assert_one_line_error as _one_line_error

ENV = {**os.environ, "PROJ_NETWORK": "OFF", "MPLBACKEND": "Agg"}
REPO = Path(__file__).resolve().parents[1]


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "georef_fg.cli", *args], capture_output=True, text=True,
                          env=ENV, timeout=300, cwd=REPO)


def run_lkf(ds: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return run_cli("run", str(ds), "--out", str(out), "--estimators", "lkf", "--no-report", "--quiet", *extra)


def assert_one_line_error(proc: subprocess.CompletedProcess, names: str, problem: str) -> str:
    """Exit 1, no traceback, exactly one `error:` line (the last on stderr) naming `names` and matching `problem`."""
    return _one_line_error(proc, names, problem, empty_stdout=False)


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory) -> Path:
    scen = REPO / "scenarios" / "urban_canyon_artificial.toml"
    out = tmp_path_factory.mktemp("bad_input") / "ds"
    proc = run_cli("simulate", str(scen), "--out", str(out), "--epochs", "6", "--quiet")
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture
def ds(small_dataset, tmp_path) -> Path:
    d = tmp_path / "ds"
    shutil.copytree(small_dataset, d)
    return d


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert text.count(old) == 1, (path, old)
    path.write_text(text.replace(old, new))


def epochs_file(ds: Path, times: list[float]) -> None:
    """Replace [epochs] rate_hz / count / start_time_s by an epochs file with `times`."""
    (ds / "epochs.txt").write_text("".join(f"{t:.3f}\n" for t in times))
    toml = ds / "dataset.toml"
    text = re.sub(r"\[epochs\]\n(?:[a-z_]+ = [^\n]*\n)+", '[epochs]\nfile = "epochs.txt"\n', toml.read_text())
    toml.write_text(text)


def no_nan_anywhere(out: Path) -> None:
    """Every CSV cell and every JSON number of a results directory is finite (issue 8: no output contains NaN)."""
    files = list(out.glob("*.csv"))
    assert files
    for f in files:
        with open(f) as fh:
            for row in csv.reader(fh):
                for cell in row:
                    assert cell.strip().lower() not in ("nan", "inf", "-inf", "+inf"), (f, row)
    text = (out / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    json.loads(text)


# ---------------------------------------------------------------------------------------------- epoch times
def test_duplicate_epoch_times(ds, tmp_path):
    epochs_file(ds, [0.0, 0.01, 0.01, 0.03, 0.04, 0.05])
    assert_one_line_error(run_lkf(ds, tmp_path / "out"), "epochs.txt", "strictly increasing")


def test_non_monotonic_epoch_times(ds, tmp_path):
    epochs_file(ds, [0.0, 0.02, 0.01, 0.03, 0.04, 0.05])
    assert_one_line_error(run_lkf(ds, tmp_path / "out"), "epochs.txt", "strictly increasing")


def test_non_monotonic_pose_information_times(ds, tmp_path):
    f = ds / "pose_information.csv"
    lines = f.read_text().splitlines()
    f.write_text("\n".join(lines[:2] + [lines[3], lines[2]] + lines[4:]) + "\n")  # two epochs swapped
    assert_one_line_error(run_lkf(ds, tmp_path / "out"), "pose_information.csv", r"line \d+")


# ---------------------------------------------------------------------------------------------- files
def test_scanner_file_listed_but_missing(ds, tmp_path):
    (ds / "scans" / "riegl_left.laz").unlink()
    assert_one_line_error(run_lkf(ds, tmp_path / "out"), "riegl_left.laz", "missing")


def _rewrite_scans(ds: Path, mutate) -> int:
    """Rewrite every scan as PLY after mutate(points, gps_time) -> (points, gps_time); returns points changed."""
    from georef_fg.io.scans import read_scan, write_scan_ply

    toml = ds / "dataset.toml"
    n_changed = 0
    for laz in sorted((ds / "scans").glob("*.laz")):
        sc = read_scan(laz, require_gps_time=True)
        P, T, n = mutate(sc.points.copy(), sc.gps_time.copy())
        n_changed += n
        write_scan_ply(laz.with_suffix(".ply"), P, T)
        laz.unlink()
        edit(toml, f'file = "scans/{laz.name}"', f'file = "scans/{laz.with_suffix(".ply").name}"')
    return n_changed


def test_nan_and_inf_points_dropped_with_a_counted_warning(ds, tmp_path):
    rng = np.random.default_rng(8)

    def poison(P, T):
        idx = rng.choice(len(P), size=7, replace=False)
        P[idx[:4], rng.integers(0, 3, 4)] = np.nan
        P[idx[4:], 0] = np.inf
        return P, T, 7

    n = _rewrite_scans(ds, poison)
    out = tmp_path / "out"
    proc = run_lkf(ds, out)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    m = re.search(r"dropped (\d+) non-finite \(NaN/inf\) points", proc.stderr)
    assert m and int(m.group(1)) == n == 14, proc.stderr   # 7 per scanner file
    no_nan_anywhere(out)


def test_empty_epochs_are_prediction_only(ds, tmp_path):
    times = 0.01 * np.arange(6)

    def empty_epochs_2_3(P, T):
        k = np.searchsorted(times, T + 1e-9, side="right") - 1
        keep = (k != 2) & (k != 3)
        return P[keep], T[keep], int((~keep).sum())

    assert _rewrite_scans(ds, empty_epochs_2_3) > 0
    out = tmp_path / "out"
    proc = run_cli("run", str(ds), "--out", str(out), "--estimators", "iekf", "--no-report", "--quiet")
    assert proc.returncode == 0, proc.stderr
    for name in ("iekf",):                    # (the LKF uses no points: its n_points is always 0)
        with open(out / f"trajectory_{name}.csv") as fh:
            rows = list(csv.DictReader(fh))
        assert len(rows) == 6
        n = [int(r["n_points"]) for r in rows]
        assert n[2] == n[3] == 0 and min(n[:2] + n[4:]) > 0, n
        # prediction only: the up sigma (fixed by the DTM points from the first epoch on; the pose information's
        # 1 m adds next to nothing) grows over the empty epochs by the process noise, and shrinks again after.
        # (Not the horizontal sigma: along the street the first epochs rest on the pose information while the
        # raised start gates make the transverse walls ambiguous, decisions.md #24, so it shrinks at every epoch.)
        s = [float(r["sigma_up"]) for r in rows]
        assert s[3] > s[2] > s[1] and s[4] < s[3], s
    no_nan_anywhere(out)


def test_model_and_dtm_in_different_crs(ds, tmp_path):
    gml = ds / "model.gml"
    text = gml.read_text()
    assert 'srsName="EPSG:25832+7837"' in text
    gml.write_text(text.replace('srsName="EPSG:25832+7837"', 'srsName="EPSG:25833"'))
    assert_one_line_error(run_lkf(ds, tmp_path / "out"), "model.gml", "CRS mismatch")


def test_trajectory_outside_the_model_extent(ds, tmp_path):
    toml = ds / "dataset.toml"
    m = re.search(r"\[initial_pose\]\nposition = \[([0-9.]+),", toml.read_text())
    x = float(m.group(1))
    edit(toml, f"position = [{m.group(1)},", f"position = [{x + 5000.0!r},")   # 5 km east of the model
    assert_one_line_error(run_lkf(ds, tmp_path / "out"), "dataset.toml", r"start pose is \d+ m outside")


def test_pose_information_outside_the_model_extent(ds, tmp_path):
    f = ds / "pose_information.csv"
    lines = f.read_text().splitlines()
    head = lines[0].split(",")
    ie = head.index("east")
    rows = [ln.split(",") for ln in lines[1:]]
    for r in rows:
        r[ie] = repr(float(r[ie]) + 5000.0)
    f.write_text("\n".join([lines[0]] + [",".join(r) for r in rows]) + "\n")
    toml = ds / "dataset.toml"
    toml.write_text(re.sub(r"\[initial_pose\]\n(?:[a-z_]+ = [^\n]*\n)+", "", toml.read_text()))
    assert_one_line_error(run_lkf(ds, tmp_path / "out"), "dataset.toml", "outside the building model")


# ---------------------------------------------------------------------------------------------- configs
def test_misspelt_config_key_names_key_and_file(ds, tmp_path):
    edit(ds / "estimation.toml", "sigma_ls_model_m =", "sigma_ls_modl_m =")
    assert_one_line_error(run_lkf(ds, tmp_path / "out"), "estimation.toml", "sigma_ls_modl_m: unknown key")


def test_negative_sigma_is_out_of_range(ds, tmp_path):
    edit(ds / "estimation.toml", "sigma_ls_model_m = 0.2", "sigma_ls_model_m = -0.2")
    assert_one_line_error(run_lkf(ds, tmp_path / "out"), "estimation.toml", "sigma_ls_model_m.*greater than 0")


def test_zero_rate_is_out_of_range(ds, tmp_path):
    edit(ds / "dataset.toml", "rate_hz = 100.0", "rate_hz = 0.0")
    assert_one_line_error(run_lkf(ds, tmp_path / "out"), "dataset.toml", "rate_hz.*positive")


def test_unknown_estimator_name(ds, tmp_path):
    proc = run_cli("run", str(ds), "--out", str(tmp_path / "out"), "--estimators", "kalmn", "--no-report")
    assert_one_line_error(proc, "estimators", "unknown estimator 'kalmn'")


def test_unknown_estimator_in_the_config_file(ds, tmp_path):
    edit(ds / "estimation.toml", 'estimators = ["lkf",', 'estimators = ["lfk",')
    proc = run_cli("run", str(ds), "--out", str(tmp_path / "out"), "--no-report", "--quiet")
    assert_one_line_error(proc, "estimation.toml", "lfk")


def test_good_dataset_runs_and_has_no_nan(ds, tmp_path):
    out = tmp_path / "out"
    proc = run_cli("run", str(ds), "--out", str(out), "--estimators", "lkf,iekf", "--no-report", "--quiet")
    assert proc.returncode == 0, proc.stderr
    no_nan_anywhere(out)


def test_misspelt_key_in_the_config_overlay_names_key_and_file(ds, tmp_path):
    over = tmp_path / "over.toml"
    over.write_text("[estimation.graph]\nrobust_kernell = \"huber\"\n")
    proc = run_lkf(ds, tmp_path / "out", "--config", str(over))
    assert_one_line_error(proc, "over.toml", "robust_kernell: unknown key")


def test_config_overlay_changes_only_its_keys(ds, tmp_path):
    """`run --config` lays the file over the dataset's estimation.toml: its key replaces, the rest stays."""
    edit(ds / "estimation.toml", "sigma_ls_model_m = 0.2", "sigma_ls_model_m = 0.25")
    over = tmp_path / "over.toml"
    over.write_text("[estimation.measurement]\nsigma_position_m = 2.0\n")
    out = tmp_path / "out"
    proc = run_lkf(ds, out, "--config", str(over))
    assert proc.returncode == 0, proc.stderr
    cfg = json.loads((out / "summary.json").read_text())["config"]["estimation"]
    assert cfg["measurement"]["sigma_position_m"] == 2.0            # the overlay's
    assert cfg["measurement"]["sigma_ls_model_m"] == 0.25           # the dataset's, not the default 0.2
