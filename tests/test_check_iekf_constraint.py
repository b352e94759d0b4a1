"""tools/check_iekf_constraint.py: the pose errors as they move a facade's points, against closed forms; the
scenario variant with [simulation.world.effects] set (no simulation run)."""
from __future__ import annotations

import importlib.util
import math
import types
from pathlib import Path

import numpy as np
import pytest

from georef_fg.conventions import Pose
from georef_fg.errors import ConfigError

_PATH = Path(__file__).resolve().parents[1] / "tools" / "check_iekf_constraint.py"
_spec = importlib.util.spec_from_file_location("check_iekf_constraint", _PATH)
cic = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cic)

SCEN = Path(__file__).resolve().parents[1] / "scenarios" / "urban_canyon_artificial_constraint.toml"


def _truth_and_points(K: int = 6):
    rng = np.random.default_rng(11)
    t = np.column_stack([np.zeros(K), np.linspace(0.0, 5.0, K), np.full(K, 1.2)])
    theta = np.column_stack([np.zeros(K), np.zeros(K), np.full(K, math.radians(90.0))])
    truth = types.SimpleNamespace(t=t, theta=theta)
    # body points 7-9 m to the left of a platform heading north (kappa 90 deg): ~8 m west of it in the world
    pts = [(k, rng.uniform([-4.0, 7.0, -1.0], [4.0, 9.0, 6.0], (50, 3))) for k in range(K)]
    return types.SimpleNamespace(truth=truth), pts


def test_position_error_moves_points_by_its_projection():
    ds, pts = _truth_and_points()
    n = np.array([0.6, 0.8, 0.0])
    delta = np.array([0.03, -0.01, 0.5])
    res = types.SimpleNamespace(positions=ds.truth.t + delta, euler_rad=ds.truth.theta.copy())
    m, q = cic.point_displacement(res, ds, pts, n)
    assert m == pytest.approx(float(delta @ n), abs=1e-12) and q == pytest.approx(abs(float(delta @ n)), abs=1e-12)


def test_heading_error_moves_points_by_lever_times_angle():
    """A small yaw error e about z moves a point at horizontal offset r (world, from the platform) by e z x r:
    along n the mean of n . (e z x r) over the points -- a closed form for each point."""
    ds, pts = _truth_and_points()
    e = 1e-4
    res = types.SimpleNamespace(positions=ds.truth.t.copy(), euler_rad=ds.truth.theta + [0.0, 0.0, e])
    n = np.array([0.0, 1.0, 0.0])              # the points lie ~8 m to the -x side: lever 8 m along y
    expect = []
    for k, pb in pts:
        r = Pose(ds.truth.t[k], ds.truth.theta[k]).transform(pb) - ds.truth.t[k]
        expect.append(np.cross([0.0, 0.0, e], r) @ n)
    m, _ = cic.point_displacement(res, ds, pts, n)
    assert m == pytest.approx(float(np.mean(np.concatenate(expect))), abs=e * e * 15.0)   # 2nd order: e^2 |r| / 2
    assert abs(m) > 7e-4                                   # |lever| ~8 m x 1e-4: not trivially zero


def test_no_points_gives_nan():
    ds, _ = _truth_and_points()
    res = types.SimpleNamespace(positions=ds.truth.t, euler_rad=ds.truth.theta)
    assert all(math.isnan(v) for v in cic.point_displacement(res, ds, [], np.array([1.0, 0.0, 0.0])))


def test_effect_variant_misspelt_key_names_it(tmp_path, monkeypatch):
    monkeypatch.setattr(cic, "REPO", tmp_path)
    with pytest.raises(ConfigError) as ei:
        cic.dataset_path(str(SCEN), ["facade_ofset_sigma_m=0"], None)
    assert "facade_ofset_sigma_m" in str(ei.value)


def test_effect_needs_a_scenario(tmp_path):
    with pytest.raises(SystemExit):
        cic.dataset_path(str(tmp_path), ["facade_offset_sigma_m=0"], None)
