"""Per-task timings of a study folder (tasks/*/*/task.json) and the projected wall time of a full study.

    .venv/bin/python tools/study_timings.py results/st_probe [--realisations 50] [--workers 2]

Prints per variant the median seconds per run task of each part (simulate, realise, load, preprocess, each
estimator's runtime_s, run, wall). The smoother's runtime_s includes the isam2 filter pass it reuses (the
pipeline adds it), so "smoother only" = smoother - isam2 is printed too. The projection: (sum over variants
of the median wall of the tasks after each worker's first) x realisations / workers + the first-task extra
(base simulation and per-worker preprocessing) once; an estimate, not a measurement.
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("study_dir", type=Path)
    ap.add_argument("--realisations", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    by: dict[str, list[dict]] = {}
    for p in sorted(a.study_dir.glob("tasks/*/*/task.json")):
        d = json.loads(p.read_text())
        if d.get("same_run_as") or not d.get("timings"):
            continue
        by.setdefault(d["task"]["variant"], []).append(d)
    total = 0.0
    first_extra = 0.0
    for v, ds in by.items():
        cols: dict[str, list[float]] = {}
        for d in ds:
            t = d["timings"]
            for k, x in t.items():
                if isinstance(x, (int, float)):
                    cols.setdefault(k, []).append(float(x))
            est = t.get("estimators") or {}
            for k, x in est.items():
                if isinstance(x, (int, float)):
                    cols.setdefault(k, []).append(float(x))
            if isinstance(est.get("smoother"), (int, float)) and isinstance(est.get("isam2"), (int, float)):
                cols.setdefault("smoother only", []).append(est["smoother"] - est["isam2"])
        med = {k: statistics.median(x) for k, x in cols.items()}
        print(f"{v} ({len(ds)} tasks, attempts {[d.get('attempt', 1) for d in ds]}):")
        print("   " + ", ".join(f"{k} {x:.2f}" for k, x in med.items()))
        warm = [d["timings"]["wall_s"] - (d["timings"].get("simulate_s") or 0) for d in ds]
        total += statistics.median(warm)
        first_extra = max(first_extra, max((d["timings"].get("simulate_s") or 0) for d in ds))
    proj = total * a.realisations / a.workers + first_extra
    print(f"projected: {total:.1f} s per realisation (all variants) x {a.realisations} / {a.workers} workers "
          f"+ {first_extra:.0f} s base simulation = {proj:.0f} s ({proj / 60:.1f} min)")


if __name__ == "__main__":
    main()
