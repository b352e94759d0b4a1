#!/usr/bin/env python
"""Benchmark the simulator: wall time and peak memory (RSS) per scenario, each in its own process.

Usage: .venv/bin/python tools/bench_simulate.py [--scenarios a.toml b.toml] [--epochs N] [--json out.json]
Defaults: scenarios/urban_canyon_artificial.toml (target < 60 s) and scenarios/inner_courtyard.toml
(target < 5 min), full length; peak memory target < 2 GB. Prints a table and writes JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGETS_S = {"urban_canyon_artificial": 60.0, "urban_canyon_riegl": 60.0, "inner_courtyard": 300.0}


def _worker(scenario: str, out: str, epochs: int | None) -> None:
    from georef_fg.sim.scenarios import simulate

    t0 = time.perf_counter()
    simulate(scenario, out, epochs=epochs, progress=False)
    wall = time.perf_counter() - t0
    cpu = time.process_time()
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    size = sum(p.stat().st_size for p in Path(out).rglob("*") if p.is_file())
    print(json.dumps({"wall_s": wall, "cpu_s": cpu, "peak_rss_mb": peak_mb, "dataset_mb": size / 2**20}))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="*", default=[str(ROOT / "scenarios" / "urban_canyon_artificial.toml"),
                                                       str(ROOT / "scenarios" / "inner_courtyard.toml")])
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--json", default=str(ROOT / "tools" / "bench_simulate.json"))
    ap.add_argument("--worker", nargs=2, metavar=("SCENARIO", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        _worker(a.worker[0], a.worker[1], a.epochs)
        return 0
    rows = []
    env = dict(os.environ, PROJ_NETWORK="OFF")
    with tempfile.TemporaryDirectory() as tmp:
        for sc in a.scenarios:
            name = Path(sc).stem
            cmd = [sys.executable, __file__, "--worker", sc, str(Path(tmp) / name)]
            if a.epochs:
                cmd += ["--epochs", str(a.epochs)]
            res = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if res.returncode != 0:
                print(res.stderr, file=sys.stderr)
                return 1
            r = json.loads(res.stdout.strip().splitlines()[-1])
            from georef_fg.io.dataset import describe_dataset

            info = describe_dataset(Path(tmp) / name)
            r.update(scenario=name, epochs=info["epochs"], target_s=TARGETS_S.get(name),
                     captured_points_median=info["captured_points_median"],
                     subsampled_points_median=info["subsampled_points_median"],
                     duration_s=info["duration_s"], trajectory_length_m=info["trajectory_length_m"])
            rows.append(r)
    hdr = f"{'scenario':26s} {'epochs':>6s} {'wall s':>8s} {'cpu s':>8s} {'target s':>8s} {'peak MB':>8s} " \
          f"{'data MB':>8s} {'captured':>9s} {'subsamp.':>9s}"
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['scenario']:26s} {r['epochs']:6d} {r['wall_s']:8.1f} {r['cpu_s']:8.1f} "
              f"{(r['target_s'] or float('nan')):8.0f} {r['peak_rss_mb']:8.0f} {r['dataset_mb']:8.1f} "
              f"{r['captured_points_median']:9.0f} {r['subsampled_points_median']:9.0f}")
    Path(a.json).write_text(json.dumps({"rows": rows, "cpu_count": os.cpu_count()}, indent=2))
    print(f"written {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
