"""Simulating scenarios: short datasets, reproducibility (file hashes), prefix property, scenario files, CLI."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from georef_fg.errors import ConfigError
from georef_fg.io.dataset import load_dataset
from georef_fg.sim.config import load_scenario
from georef_fg.sim.scenarios import simulate

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "scenarios"


def _hashes(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture(autouse=True)
def _no_proj_network(monkeypatch):
    monkeypatch.setenv("PROJ_NETWORK", "OFF")


def test_same_seed_gives_identical_files(tmp_path):
    a = simulate(SCEN / "urban_canyon_riegl.toml", tmp_path / "a", epochs=15, progress=False)
    b = simulate(SCEN / "urban_canyon_riegl.toml", tmp_path / "b", epochs=15, progress=False)
    ha, hb = _hashes(a), _hashes(b)
    assert "scans/riegl_left.laz" in ha and "model.gml" in ha and "dtm.tif" in ha
    assert ha == hb
    c = simulate(SCEN / "urban_canyon_riegl.toml", tmp_path / "c", epochs=15, seed=7, progress=False)
    hc = _hashes(c)
    assert hc["scans/riegl_left.laz"] != ha["scans/riegl_left.laz"]


def test_short_dataset_is_prefix_of_longer(tmp_path):
    a = load_dataset(simulate(SCEN / "urban_canyon_artificial.toml", tmp_path / "a", epochs=8, progress=False))
    b = load_dataset(simulate(SCEN / "urban_canyon_artificial.toml", tmp_path / "b", epochs=16, progress=False))
    assert a.n_epochs == 8 and b.n_epochs == 16
    for ea, eb in zip(a.iter_epochs(), b.iter_epochs()):
        np.testing.assert_array_equal(ea.points_s, eb.points_s)
    np.testing.assert_array_equal(a.pose_info.t, b.pose_info.t[:8])
    np.testing.assert_allclose(a.initial_pose.t, b.initial_pose.t)


def test_riegl_and_artificial_share_world_and_scans(tmp_path):
    r = simulate(SCEN / "urban_canyon_riegl.toml", tmp_path / "r", epochs=5, progress=False)
    a = simulate(SCEN / "urban_canyon_artificial.toml", tmp_path / "a", epochs=5, progress=False)
    hr, ha = _hashes(r), _hashes(a)
    for f in ("model.gml", "dtm.tif", "scans/riegl_left.laz", "scans/riegl_right.laz", "truth/trajectory.csv",
              "reference_laser_tracker.csv"):
        assert hr[f] == ha[f], f
    assert hr["pose_information.csv"] != ha["pose_information.csv"]


@pytest.mark.parametrize("name", ["urban_canyon_riegl", "urban_canyon_artificial", "inner_courtyard"])
def test_scenario_files_carry_table_5_2(name):
    s = load_scenario(SCEN / f"{name}.toml")
    e = s.estimation
    assert e.initial.position_m == 0.5 and e.initial.orientation_deg == 0.2
    if name == "inner_courtyard":
        assert s.simulation.platform.epochs == 1902 and s.simulation.platform.rate_hz == 10
        assert e.process.position_m == 0.3 and e.process.orientation_deg == 0.3
        assert e.measurement.sigma_ls_model_m == 0.017 and e.measurement.sigma_ls_dtm_m == 0.17
        assert not e.use_pose_information
    else:
        assert s.simulation.platform.epochs == 2482 and s.simulation.platform.rate_hz == 100
        assert e.process.position_m == 0.002 and e.process.orientation_deg == 0.002
        assert e.process.velocity_mps == 0.005 and e.process.angular_velocity_degps == 0.005
        assert e.measurement.sigma_ls_model_m == 0.20 and e.measurement.sigma_ls_dtm_m == 0.30
        sp = 0.075 if name.endswith("riegl") else 1.0
        assert e.measurement.sigma_position_m == sp
        assert s.simulation.poses.pose_information == name.split("_")[-1]


def test_unknown_key_names_key_and_file(tmp_path):
    text = (SCEN / "urban_canyon_riegl.toml").read_text().replace("length_m = 44.1", "lenght_m = 44.1")
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    assert "lenght_m" in str(ei.value) and ei.value.source == str(p)


@pytest.mark.parametrize("bad", ['"riegl_left"', '"scans/left"'])
def test_scanner_names_must_make_distinct_files(tmp_path, bad):
    """Each scanner writes scans/<name>.laz: a second scanner of the same name would write into the first's
    file (a broken LAZ, found only when read) -> an error naming the key and the scenario file, before
    anything is simulated."""
    text = (SCEN / "urban_canyon_riegl.toml").read_text().replace('name = "riegl_right"', f"name = {bad}")
    assert text != (SCEN / "urban_canyon_riegl.toml").read_text()
    p = tmp_path / "dup.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    assert "scanners" in str(ei.value) and ei.value.source == str(p)
    assert ("unique" if bad == '"riegl_left"' else "file name") in str(ei.value)


def test_not_a_scenario(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text("name = 'x'\nseed = 1\n")
    with pytest.raises(ConfigError, match="simulation"):
        load_scenario(p)


def test_epochs_out_of_range(tmp_path):
    with pytest.raises(ConfigError, match="epochs"):
        simulate(SCEN / "urban_canyon_riegl.toml", tmp_path / "x", epochs=5000, progress=False)


def test_cli_simulate_and_inspect(tmp_path, capsys):
    import json

    from georef_fg.cli import main

    assert main(["simulate", str(SCEN / "urban_canyon_riegl.toml"), "--out", str(tmp_path / "d"),
                 "--epochs", "10", "--quiet"]) == 0
    assert main(["inspect", str(tmp_path / "d"), "--json", "--plot", str(tmp_path / "plots")]) == 0
    out = capsys.readouterr().out
    info = json.loads(out[out.index("{"):])
    for key in ("epochs", "duration_s", "trajectory_length_m", "rate_hz", "captured_points_median",
                "subsampled_points_median", "scanners", "platform"):
        assert key in info
    assert info["epochs"] == 10 and info["rate_hz"] == 100.0
    assert len(list((tmp_path / "plots").glob("*.png"))) == 2
