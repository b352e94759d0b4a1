"""A LAS file without GPS time where one is needed (a dataset's scan): the CLI names the scan file."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

CLI = Path(sys.executable).parent / "georef-fg"
SCEN = Path(__file__).resolve().parents[1] / "scenarios" / "urban_canyon_riegl.toml"


@pytest.mark.slow
def test_cli_dataset_scan_without_gps_time(tmp_path, monkeypatch):
    import laspy

    from georef_fg.sim import scenarios as S

    monkeypatch.setenv("PROJ_NETWORK", "OFF")
    d = S.simulate(SCEN, tmp_path / "ds", epochs=3, progress=False)
    scan = d / "scans" / "riegl_left.laz"
    assert scan.is_file()
    header = laspy.LasHeader(point_format=0, version="1.2")  # format 0: no GPS time
    las = laspy.LasData(header)
    P = np.random.default_rng(3).normal(size=(100, 3))
    las.x, las.y, las.z = P.T
    las.write(str(scan))
    res = subprocess.run([str(CLI), "inspect", str(d), "--json"], capture_output=True, text=True, timeout=300,
                         env={"PROJ_NETWORK": "OFF", "PATH": "/usr/bin:/bin", "MPLBACKEND": "Agg"})
    assert res.returncode == 1, res.stdout + res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {scan}: ") and "no GPS time" in lines[0], lines
    assert "Traceback" not in res.stderr
