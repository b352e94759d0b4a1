"""`georef-fg inspect`: dispatch a path to the describer of its kind (building model, DTM, scan, dataset, results).

A results folder (`georef-fg run --out RESULTS_DIR`: summary.json + trajectory_<name>.csv) is described by
`describe_results`: per estimator the median assigned points and planes per epoch (from its trajectory CSV),
the distinct facades assigned over the run (summary.json) and their comparison with the thesis's Table 5.1.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from georef_fg.errors import DataError

_MODEL_SUFFIXES = (".gml", ".xml", ".citygml", ".json", ".jsonl")
_DTM_SUFFIXES = (".tif", ".tiff", ".xyz", ".xyz.gz", ".txt", ".asc")
_SCAN_SUFFIXES = (".las", ".laz", ".ply")


def _suffix(path: Path) -> str:
    name = path.name.lower()
    return ".xyz.gz" if name.endswith(".xyz.gz") else path.suffix.lower()


def inspect_path(path: Path, crs: str | None = None, plot_dir: Path | None = None) -> dict[str, Any]:
    """Statistics of one input as a JSON-able dict; the `kind` key says which describer answered."""
    if not path.exists():
        raise DataError("no such file or directory", path)
    suffix = _suffix(path)
    if path.is_dir() and (path / "summary.json").is_file():
        return describe_results(path)
    if path.is_dir() or suffix == ".toml":
        from georef_fg.io.dataset import describe_dataset

        info = describe_dataset(path, plot_dir=plot_dir)
        return {"kind": "dataset", **info}
    if suffix in _SCAN_SUFFIXES:
        from georef_fg.io.scans import describe_scan

        return {"kind": "scan", **describe_scan(path, crs=crs)}
    if suffix in _DTM_SUFFIXES:
        from georef_fg.io.dtm import describe_dtm

        return {"kind": "dtm", **describe_dtm(path, crs=crs)}
    if suffix in _MODEL_SUFFIXES:
        from georef_fg.io.model_stats import describe_building_model

        return {"kind": "building_model", **describe_building_model(path, crs=crs, plot_dir=plot_dir)}
    raise DataError(f"unknown file type '{suffix}' (expected CityGML, CityJSON, GeoTIFF/XYZ, LAS/LAZ/PLY, "
                    "a dataset directory or a results directory)", path)


# ------------------------------------------------------------------------------------------ results folder
#: Thesis Table 5.1 (Vogel 2020): median assigned 3-D points per epoch and distinct facades assigned over the run.
TABLE_5_1: dict[str, dict[str, float]] = {
    "inner_courtyard": {"assigned_points": 2000.0, "assigned_facades": 98.0},
    "urban_canyon": {"assigned_points": 350.0, "assigned_facades": 41.0},
}
#: Band of the comparison (issue 4: within +-30 % of Table 5.1).
TABLE_5_1_TOLERANCE = 0.30


def thesis_scenario(summary: dict[str, Any]) -> str | None:
    """"inner_courtyard" / "urban_canyon" for a run on one of the thesis's scenarios (by the dataset name, then the
    platform), None otherwise (e.g. the Xanten street)."""
    ds = summary.get("dataset") or {}
    name = str(ds.get("name") or "")
    for key in TABLE_5_1:
        if name.startswith(key):
            return key
    return None


def _compare(value: float | None, thesis: float) -> dict[str, Any]:
    """value vs the thesis value: deviation in % of the thesis value and whether it is within the band."""
    if value is None or not math.isfinite(value):
        return {"value": None, "thesis": thesis, "deviation_percent": None, "within_band": None}
    dev = (value - thesis) / thesis
    return {"value": value, "thesis": thesis, "deviation_percent": 100.0 * dev,
            "within_band": bool(abs(dev) <= TABLE_5_1_TOLERANCE + 1e-12)}


def describe_results(path: Path) -> dict[str, Any]:
    """Assignment statistics of a results folder (summary.json + trajectory_<name>.csv) as a JSON-able dict.

    Per estimator with a trajectory CSV: epochs, median assigned points and planes per epoch (the CSV's n_points,
    n_planes columns), distinct facades assigned over the run and distinct DTM cells (summary.json, None where
    not recorded), and for the thesis scenarios the comparison with Table 5.1 (value, thesis value, deviation %,
    within +-30 %). Estimators that assign no points (lkf, pose) are listed without a comparison."""
    from georef_fg.io.results import list_trajectories, read_summary, read_trajectory_csv, trajectory_paths

    summary = read_summary(path)
    if not isinstance(summary, dict) or not isinstance(summary.get("estimators", {}), dict):
        raise DataError("summary.json has no 'estimators' table", path / "summary.json")
    entries = summary.get("estimators") or {}
    scen = thesis_scenario(summary)
    table = TABLE_5_1.get(scen) if scen else None
    out: dict[str, Any] = {}
    for name in list_trajectories(path):
        csv = trajectory_paths(path, name)[0]
        try:
            tr = read_trajectory_csv(csv)
        except DataError:
            raise
        except (OSError, ValueError, KeyError) as e:
            raise DataError(f"unreadable trajectory CSV ({e})", csv) from None
        e = entries.get(name) or {}
        n_pts = np.asarray(tr.n_points, float)
        n_pl = np.asarray(tr.n_planes, float)
        assigns = bool(n_pts.size and n_pts.max() > 0)
        facades = e.get("distinct_facades")
        row: dict[str, Any] = {
            "epochs": int(n_pts.size),
            "median_assigned_points": float(np.median(n_pts)) if n_pts.size else None,
            "median_assigned_planes": float(np.median(n_pl)) if n_pl.size else None,
            "distinct_facades": None if facades is None else int(facades),
            "distinct_dtm_cells": e.get("distinct_dtm_cells"),
        }
        if table is not None and assigns:
            row["table_5_1"] = {
                "assigned_points": _compare(row["median_assigned_points"], table["assigned_points"]),
                "assigned_facades": _compare(None if facades is None else float(facades),
                                             table["assigned_facades"]),
            }
        out[name] = row
    ds = summary.get("dataset") or {}
    return {"kind": "results", "path": str(path), "dataset": ds.get("name"), "thesis_scenario": scen,
            "model_facades": ds.get("model_facades"), "tolerance_percent": 100.0 * TABLE_5_1_TOLERANCE,
            "estimators": out}


def format_results(info: dict[str, Any]) -> str:
    """The table of `describe_results`: one row per estimator, Table 5.1 comparison where there is one."""
    lines = [f"results: {info['path']}  (dataset {info.get('dataset')}, model facades {info.get('model_facades')})"]
    scen = info.get("thesis_scenario")
    tol = info.get("tolerance_percent", 100.0 * TABLE_5_1_TOLERANCE)
    lines.append(f"thesis Table 5.1: {scen} (band +-{tol:.0f} %)" if scen else
                 "thesis Table 5.1: no thesis scenario (no comparison)")
    hdr = (f"{'estimator':<16}{'epochs':>7}{'pts/ep':>9}{'planes/ep':>10}{'facades':>8}{'dtm cells':>10}"
           f"  {'points vs thesis':<28}{'facades vs thesis':<28}")
    lines += [hdr, "-" * len(hdr)]

    def fmt(v: Any, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    def cmp(c: dict[str, Any] | None) -> str:
        if not c:
            return "-"
        if c["value"] is None:
            return f"n/a (thesis {c['thesis']:.0f})"
        flag = "in" if c["within_band"] else "OUT"
        return f"{c['value']:.0f} vs {c['thesis']:.0f} {c['deviation_percent']:+.1f}% {flag}"

    for name, r in info["estimators"].items():
        t = r.get("table_5_1") or {}
        lines.append(f"{name:<16}{r['epochs']:>7}{fmt(r['median_assigned_points'], '.0f'):>9}"
                     f"{fmt(r['median_assigned_planes'], '.1f'):>10}{fmt(r['distinct_facades'], 'd'):>8}"
                     f"{fmt(r['distinct_dtm_cells'], 'd'):>10}  {cmp(t.get('assigned_points')):<28}"
                     f"{cmp(t.get('assigned_facades')):<28}")
    return "\n".join(lines)


def format_inspection(info: dict[str, Any]) -> str:
    """Human-readable `key: value` lines (nested dicts indented); a results folder as a table."""
    if info.get("kind") == "results":
        return format_results(info)
    lines: list[str] = []

    def emit(d: dict[str, Any], indent: int) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                lines.append(" " * indent + f"{k}:")
                emit(v, indent + 2)
            else:
                lines.append(" " * indent + f"{k}: {json.dumps(v) if isinstance(v, (list, tuple)) else v}")

    emit(info, 0)
    return "\n".join(lines)
