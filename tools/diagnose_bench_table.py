"""Per-seed table of LKF / IEKF RMSE (E, N, U cm) and the IEKF's assignment counts from bench_estimators runs.

Usage: .venv/bin/python tools/diagnose_bench_table.py BENCH.json[:RESULTS_DIR] [BENCH2.json[:RESULTS_DIR2] ...]
RESULTS_DIR is bench_estimators' --out (seed<seed>-rep0/summary.json holds the assignment counts).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def rows(bench: Path, out: Path | None) -> list[str]:
    d = json.loads(bench.read_text())
    lines = []
    for r in d["runs"]:
        e = r["estimators"]
        lk, ie = e["lkf"]["rmse_m"], e["iekf"]["rmse_m"]
        pts = fac = "-"
        if out is not None:
            sp = out / f"seed{r['seed']}-rep{r['repeat']}" / "summary.json"
            if sp.is_file():
                s = json.loads(sp.read_text())["estimators"]["iekf"]
                pts, fac = f"{s['median_assigned_points']:.0f}", str(s["distinct_facades"])
        ok = ie["east"] <= lk["east"] / 2 and ie["up"] <= lk["up"] / 2 and ie["north"] <= lk["north"]
        lines.append(f"{r['seed']:>6} | {lk['east']*100:6.1f} {lk['north']*100:6.1f} {lk['up']*100:6.1f} | "
                     f"{ie['east']*100:6.1f} {ie['north']*100:6.1f} {ie['up']*100:6.1f} | {pts:>5} {fac:>4} | "
                     f"{'yes' if ok else 'NO'}")
    return lines


def main(argv: list[str]) -> int:
    for arg in argv:
        b, _, o = arg.partition(":")
        print(f"\n{b}")
        print("  seed |  LKF E      N      U |  IEKF E     N      U |  pts/ep fac | goal")
        for line in rows(Path(b), Path(o) if o else None):
            print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
