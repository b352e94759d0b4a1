"""The check logic of tools/check_thesis_filters.py on hand-made summary entries (no scenario run)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

_PATH = Path(__file__).resolve().parents[1] / "tools" / "check_thesis_filters.py"
_spec = importlib.util.spec_from_file_location("check_thesis_filters", _PATH)
ctf = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ctf)


def _rmse(e, n, u):
    return {"rmse_m": {"east": e, "north": n, "up": u, "3d": float(np.sqrt(e * e + n * n + u * u))}}


def _judged(checks):
    return {c["check"]: c["pass"] for c in checks if c["pass"] is not None}


def test_canyon_artificial_ratios_at_and_past_the_limits():
    est = {"pose": _rmse(1.0, 1.0, 1.0), "lkf": _rmse(0.10, 0.05, 0.20), "iekf": _rmse(0.05, 0.05, 0.08)}
    r = _judged(ctf.checks_canyon_artificial(est, "c"))
    # east exactly 0.5 x lkf passes (<=), up 0.4 x passes, north equal passes
    assert r == {"iekf east RMSE <= 0.5 x lkf": True, "iekf up RMSE <= 0.5 x lkf": True,
                 "iekf north RMSE <= lkf": True}
    est["iekf"] = _rmse(0.0501, 0.0501, 0.11)
    r = _judged(ctf.checks_canyon_artificial(est, "c"))
    assert r == {"iekf east RMSE <= 0.5 x lkf": False, "iekf up RMSE <= 0.5 x lkf": False,
                 "iekf north RMSE <= lkf": False}


def test_missing_estimator_fails_instead_of_passing():
    est = {"pose": _rmse(1.0, 1.0, 1.0), "lkf": {"error": "boom", "rmse_m": None}, "iekf": _rmse(0.01, 0.01, 0.01)}
    checks = ctf.checks_canyon_artificial(est, "c")
    assert not any(c["pass"] for c in checks if c["pass"] is not None)
    assert ctf.checks_canyon_riegl({"iekf": _rmse(0.1, 0.1, 0.1)}, "r")[-1]["pass"] is False


def test_riegl_north_strictly_below_pose():
    est = {"pose": _rmse(0.1, 0.08, 0.1), "lkf": _rmse(0.1, 0.08, 0.1), "iekf": _rmse(0.3, 0.079, 0.3)}
    assert ctf.checks_canyon_riegl(est, "r")[-1]["pass"] is True
    est["iekf"] = _rmse(0.01, 0.08, 0.01)
    assert ctf.checks_canyon_riegl(est, "r")[-1]["pass"] is False     # equal is not "below"


def test_constraint_plane_uses_absolute_offset_and_angle():
    def plane(dist, ang):
        return {"iekf": {"constraint_planes": {"W": {"distance_m": dist, "angle_deg": ang, "max_distance_m": 0.03,
                                                     "truth": {"n": [1, 0, 0], "d": 0.0}, "init_epoch": 0,
                                                     "sigma_d": 0.001}},
                         "along_cross_rmse_m": {"along": 0.02, "cross": 0.01}}}
    without = {"iekf": {"along_cross_rmse_m": {"along": 0.03, "cross": 0.015}}}
    r = _judged(ctf.checks_constraint(plane(-0.0199, 0.0999), without, ["W"], "k"))
    assert r == {"W |plane offset| at face centre": True, "W plane normal angle": True}
    r = _judged(ctf.checks_constraint(plane(-0.0201, 0.1001), without, ["W"], "k"))
    assert r == {"W |plane offset| at face centre": False, "W plane normal angle": False}
    # a facade without an estimate in the summary fails; no configured facade fails too
    assert not any(_judged(ctf.checks_constraint({"iekf": {}}, without, ["W"], "k")).values())
    assert _judged(ctf.checks_constraint(plane(0.0, 0.0), without, [], "k")) == {
        "constraint facades configured": False}
    info = [c["text"] for c in ctf.checks_constraint(plane(0.0, 0.0), without, ["W"], "k") if c["pass"] is None]
    assert any("cross 1.00 cm" in t for t in info) and any("cross 1.50 cm" in t for t in info)


def test_table51_follows_describe_results_band():
    from georef_fg.inspection import _compare

    info = {"thesis_scenario": "urban_canyon", "tolerance_percent": 30.0, "estimators": {"iekf": {"table_5_1": {
        "assigned_points": _compare(455.0, 350.0), "assigned_facades": _compare(28.0, 41.0)}}}}
    checks = ctf.checks_table51(info, "c")
    assert [c["pass"] for c in checks] == [True, False]      # +30 % in, -31.7 % out
    assert checks[0]["band"] == pytest.approx([245.0, 455.0])
    # no comparison (not a thesis scenario, or an estimator without points): FAIL, not silently PASS
    assert [c["pass"] for c in ctf.checks_table51({"estimators": {"iekf": {}}}, "c")] == [False, False]


def test_sigma_statistics_units_and_percentiles():
    k = np.arange(101, dtype=float)
    sig = np.column_stack([k * 1e-4, k * 2e-4, k * 3e-4, k * 1e-3, k * 2e-3, k * 3e-3])
    sig = np.vstack([sig, np.full(6, np.nan)])            # a non-finite row is ignored
    s = ctf.sigma_statistics(sig)
    assert s["east_mm"] == pytest.approx([5.0, 0.5, 9.5])
    assert s["up_mm"] == pytest.approx([15.0, 1.5, 28.5])
    assert s["roll_deg"] == pytest.approx([0.05, 0.005, 0.095])
    assert s["yaw_deg"] == pytest.approx([0.15, 0.015, 0.285])


def test_courtyard_and_speed_checks():
    est = {"iekf": {"epochs": 1902, "nonfinite_epochs": 0, "complete": True,
                    "truth_rmse_m": {"east": 0.05, "north": 0.05, "up": 0.05, "3d": 0.0866}}}
    assert all(_judged(ctf.checks_courtyard(est, 1902, None, "y")).values())
    est["iekf"]["epochs"] = 1901
    est["iekf"]["truth_rmse_m"]["3d"] = 0.10
    r = _judged(ctf.checks_courtyard(est, 1902, None, "y"))
    assert r["iekf epochs estimated"] is False and r["iekf 3-D RMSE vs truth"] is False
    sp = ctf.checks_speed([30.0, 10.0, 25.0], 4.9)
    assert sp[0]["value"] == 25.0 and sp[0]["pass"] is True and sp[1]["pass"] is False
    text = ctf.format_table(sp)
    assert "1 of 2 checks pass" in text and "FAIL" in text
