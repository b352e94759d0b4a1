"""The CLI on mutated files (issue 8 items 3/5): one line `error: <file>: <problem>` on stderr, exit code 1,
no traceback, for each reader family (CityGML, CityJSON, GeoTIFF, DTM text, LAZ, dataset + its trajectory)."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ENV = {**os.environ, "PROJ_NETWORK": "OFF", "MPLBACKEND": "Agg"}


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "georef_fg.cli", *args], capture_output=True, text=True,
                          env=ENV, timeout=120)


def assert_one_line_error(proc: subprocess.CompletedProcess, names: str, problem: str | None = None,
                          empty_stdout: bool = True) -> str:
    """Exit 1, no traceback, exactly one `error:` line, the last line on stderr, naming the file `names` (and
    matching the regex `problem`); with empty_stdout, nothing on stdout."""
    assert proc.returncode == 1, f"exit {proc.returncode}\nstdout:{proc.stdout}\nstderr:{proc.stderr}"
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], proc.stderr
    assert names in errors[0], errors[0]
    if problem is not None:
        assert re.search(problem, errors[0]), errors[0]
    if empty_stdout:
        assert proc.stdout.strip() == ""
    return errors[0]


def test_cli_citygml_truncated(data_dir, tmp_path):
    text = (data_dir / "citygml" / "LoD2_32_327_5727_1_NW.gml").read_bytes()
    p = tmp_path / "tile_truncated.gml"
    p.write_bytes(text[:50_000])  # mid-building, unclosed elements
    assert_one_line_error(run_cli("inspect", str(p)), p.name)


def test_cli_cityjson_bad_vertex_index(data_dir, tmp_path):
    doc = json.loads((data_dir / "cityjson" / "denhaag_DH_01_subs.city.json").read_text())
    doc["vertices"] = doc["vertices"][:10]  # dropped elements: boundaries now index missing vertices
    p = tmp_path / "denhaag_cut.city.json"
    p.write_text(json.dumps(doc))
    assert_one_line_error(run_cli("inspect", str(p), "--crs", "EPSG:28992+5709"), p.name)


def test_cli_geotiff_truncated(data_dir, tmp_path):
    p = tmp_path / "dtm_truncated.tif"
    p.write_bytes((data_dir / "dtm" / "slovenia_TM1_564_146_dtm1m.tif").read_bytes()[:4096])
    assert_one_line_error(run_cli("inspect", str(p)), p.name)


def test_cli_trixi_number_swapped_for_text(data_dir, tmp_path):
    text = (data_dir / "dtm" / "nrw_dgm1_32_357_5646_decimated20m_trixi.txt").read_text()
    p = tmp_path / "trixi_text.txt"
    p.write_text(text.replace("\n46.92\n", "\nabc\n", 1))
    assert_one_line_error(run_cli("inspect", str(p), "--crs", "EPSG:25832"), p.name)


@pytest.mark.parametrize("mutation", ["truncate", "vlr_count"])
def test_cli_laz_mutated(data_dir, tmp_path, mutation):
    raw = bytearray((data_dir / "pointcloud" / "autzen_trim.laz").read_bytes())
    if mutation == "truncate":
        raw = raw[:1000]
    else:  # number_of_vlrs (u32 at byte 100) corrupted: laspy alone would loop for ~4e9 records
        raw[103] ^= 0x40
    p = tmp_path / f"autzen_{mutation}.laz"
    p.write_bytes(bytes(raw))
    assert_one_line_error(run_cli("inspect", str(p)), p.name)


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory) -> Path:
    scen = Path(__file__).resolve().parents[1] / "scenarios" / "urban_canyon_artificial.toml"
    out = tmp_path_factory.mktemp("cli_ds") / "ds"
    proc = run_cli("simulate", str(scen), "--out", str(out), "--epochs", "2", "--quiet")
    assert proc.returncode == 0, proc.stderr
    return out


def test_cli_dataset_toml_truncated(small_dataset, tmp_path):
    d = tmp_path / "ds"
    shutil.copytree(small_dataset, d)
    toml = d / "dataset.toml"
    toml.write_text(toml.read_text()[:400])  # cut inside a table
    assert_one_line_error(run_cli("inspect", str(d)), "dataset.toml")


def test_cli_dataset_pose_csv_duplicate_line(small_dataset, tmp_path):
    d = tmp_path / "ds"
    shutil.copytree(small_dataset, d)
    csv = d / "pose_information.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join(lines[:2] + [lines[1]] + lines[2:]) + "\n")  # duplicated epoch time
    err = assert_one_line_error(run_cli("inspect", str(d)), "pose_information.csv")
    assert re.search(r"line \d+", err)
