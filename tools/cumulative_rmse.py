#!/usr/bin/env python
"""Cumulative RMSE over time (thesis Fig. 5.17/5.18) of the estimators in a results directory, as a table.

    .venv/bin/python tools/cumulative_rmse.py RESULTS_DIR [--estimators pose,iekf] [--times 1,2,4,8,12,16,20,24.8]

For every estimator: the RMSE over epochs 1..k of the reflector position against the laser-tracker reference
(project-CRS axes east/north/up, along/cross track), printed at the epochs nearest to the given times (s after
the first epoch), in cm. Uses the same evaluation functions as summary.json (georef_fg.evaluation).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from georef_fg.evaluation.metrics import along_cross_track, cumulative_rmse  # noqa: E402
from georef_fg.evaluation.reference import interpolate_positions, reflector_positions, travel_directions  # noqa: E402
from georef_fg.evaluation.summary import _load_reference, frame_from_summary  # noqa: E402
from georef_fg.io import results as rio  # noqa: E402


def curves(results_dir: Path, names: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (times_s relative to the first epoch (K,), cumulative RMSE (K, 7): e, n, u, hor, 3d, along, cross)."""
    summary = rio.read_summary(results_dir)
    frame = frame_from_summary(summary)
    ref, _ = _load_reference(results_dir, summary, frame, None)
    if ref is None:
        raise SystemExit(f"{results_dir}: no reference")
    out = {}
    for name in names:
        tab = rio.read_trajectory_csv(rio.trajectory_paths(results_dir, name)[0])
        pos = np.asarray(frame.to_local(tab.xyz), float)
        ccr = reflector_positions(pos, np.radians(tab.euler_deg), ref.lever_arm_b)
        rx, valid = interpolate_positions(ref.times_s, ref.xyz, tab.times_s)
        err = (np.asarray(frame.to_project(ccr), float) - np.asarray(frame.to_project(rx), float))[valid]
        t = tab.times_s[valid]
        ac = along_cross_track(err, travel_directions(ref.times_s, np.asarray(frame.to_project(ref.xyz), float), t))
        n = np.arange(1, len(t) + 1, dtype=float)
        ac_c = np.sqrt(np.cumsum(ac ** 2, axis=0) / n[:, None])
        out[name] = (t - t[0], np.column_stack([cumulative_rmse(err), ac_c]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("results_dir", type=Path)
    ap.add_argument("--estimators", default="pose,iekf")
    ap.add_argument("--times", default="1,2,4,6,8,9,10,12,16,20,24.8")
    a = ap.parse_args()
    names = a.estimators.split(",")
    times = [float(x) for x in a.times.split(",")]
    cv = curves(a.results_dir, names)
    cols = ("east", "north", "up", "along", "cross")
    idx = (0, 1, 2, 5, 6)
    print("cumulative RMSE (cm) at t [s]; columns " + " ".join(f"{n}:{c}" for n in names for c in cols))
    print(f"{'t s':>6}" + "".join(f"{n[:5] + ':' + c[:5]:>13}" for n in names for c in cols))
    for tq in times:
        row = f"{tq:6.1f}"
        for n in names:
            t, c = cv[n]
            k = int(np.argmin(np.abs(t - tq)))
            row += "".join(f"{100 * c[k, i]:13.2f}" for i in idx)
        print(row)


if __name__ == "__main__":
    main()
