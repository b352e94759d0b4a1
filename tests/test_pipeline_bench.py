"""tools/bench_estimators.py: aggregation of runs (medians, same-run ratios) on hand-made numbers."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "bench_estimators", Path(__file__).resolve().parents[1] / "tools" / "bench_estimators.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def _run(seed, lkf_t, iekf_t, lkf_e, iekf_e):
    rm = lambda e: {"east": e, "north": 2 * e, "up": 3 * e, "3d": 4 * e}  # noqa: E731
    return {"seed": seed, "repeat": 0, "preprocess_s": 1.0 + seed, "estimators": {
        "lkf": {"runtime_s": lkf_t, "realtime_factor": 24.8 / lkf_t, "rmse_m": rm(lkf_e)},
        "iekf": {"runtime_s": iekf_t, "realtime_factor": 24.8 / iekf_t, "rmse_m": rm(iekf_e)}}}


def test_aggregate_medians_and_same_run_ratios():
    runs = [_run(1, 1.0, 4.0, 0.30, 0.03), _run(2, 2.0, 2.0, 0.20, 0.10), _run(3, 1.0, 3.0, 0.10, 0.01)]
    agg = bench.aggregate(runs)
    assert agg["preprocess_s_median"] == 3.0
    assert agg["estimators"]["iekf"]["runtime_s_median"] == 3.0
    assert agg["estimators"]["iekf"]["runtime_s_min"] == 2.0
    assert agg["estimators"]["lkf"]["rmse_m_median"]["east"] == pytest.approx(0.20)
    r = agg["ratios"]["iekf/lkf"]
    assert r["runtime"] == pytest.approx(3.0)            # median of 4, 1, 3 (per run, not of medians)
    assert r["rmse"]["east"] == pytest.approx(0.1)       # median of 0.1, 0.5, 0.1
    assert r["rmse_max"]["up"] == pytest.approx(0.5)
    assert "isam2/iekf" not in agg["ratios"]
    text = bench.format_table({"scenario": "s", "seeds": [1, 2, 3], "repeats": 1, "epochs": None,
                               "aggregate": agg})
    assert "iekf/lkf" in text and "iekf" in text.splitlines()[4]
