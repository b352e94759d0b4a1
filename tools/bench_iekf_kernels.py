"""IEKF incl. assignment on a simulated dataset: numpy reference path vs numba kernels, same process.

Runs the IEKF with PlaneAssigner(kernels=False) and (kernels=True) interleaved, --repeat times each, and reports
medians of assignment time, filter time (wall - assignment), ms/epoch and the realtime factor (data duration /
wall incl. assignment), plus the largest difference of the two trajectories (m, rad) and whether the assignment
of every epoch is identical (the reference run's predicted poses replayed through both assigners).
Prints a table and writes JSON (--json).

    .venv/bin/python tools/bench_iekf_kernels.py DATASET_DIR [--epochs N] [--repeat 3] [--json out.json]

It also times the kernels' warm-up (what PlaneAssigner / IEKF construction pays) in two fresh interpreters
sharing an empty NUMBA_CACHE_DIR: the first compiles (a clean clone / CI), the second loads the cache.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from georef_fg._numba import NUMBA_AVAILABLE
from georef_fg.config import load_estimation_config
from georef_fg.estimators.iekf import IEKF
from georef_fg.io.dataset import load_dataset
from georef_fg.objectspace.assignment import PlaneAssigner
from georef_fg.pipeline import epoch_interval, make_context, prepare_epochs


class RecordingAssigner:
    """Times the inner assigner and records its inputs (body points, pose, covariance)."""

    def __init__(self, inner, record: bool = False):
        self.inner, self.seconds, self.calls = inner, 0.0, []
        self.record = record

    def assign(self, points_b, pose, pose_cov):
        t = time.perf_counter()
        out = self.inner.assign(points_b, pose, pose_cov)
        self.seconds += time.perf_counter() - t
        if self.record:
            self.calls.append((points_b, pose, np.array(pose_cov)))
        return out


def same_assignment(a, b) -> bool:
    return (a.plane_ids == b.plane_ids and a.plane_kind == b.plane_kind and a.n_rejected == b.n_rejected
            and np.array_equal(a.plane_index, b.plane_index) and np.array_equal(a.points_b, b.points_b)
            and np.array_equal(a.normals, b.normals) and np.array_equal(a.offsets, b.offsets))


_WARM = ("import time; t = time.perf_counter(); "
         "from georef_fg.objectspace import assignment_kernels as a; from georef_fg.estimators import iekf_kernels as b; "
         "t1 = time.perf_counter(); a.warm_up(); b.warm_up(); print(t1 - t, time.perf_counter() - t1)")


def compile_times() -> dict:
    """Import and warm-up seconds of the kernels with an empty cache (compile) and then with the cache."""
    out = {}
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, NUMBA_CACHE_DIR=d)
        for name in ("cold_compile", "warm_cache"):
            r = subprocess.run([sys.executable, "-c", _WARM], env=env, capture_output=True, text=True, check=True)
            imp, warm = (float(x) for x in r.stdout.split()[-2:])
            out[name] = {"import_s": imp, "warm_up_s": warm}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-compile-time", action="store_true", help="skip the fresh-cache compile timing")
    a = ap.parse_args()
    ds = load_dataset(a.dataset, epochs=a.epochs)
    cfg = load_estimation_config(ds.estimation_config_path)
    epochs = prepare_epochs(ds, cfg, a.epochs)
    dt = epoch_interval(ds, epochs)
    duration = len(epochs) * dt
    t0 = time.perf_counter()
    ref = PlaneAssigner(ds.model, ds.dtm, cfg.assignment, cfg.measurement, tuple(cfg.constraints.facades),
                        kernels=False)
    t_ref = time.perf_counter() - t0
    t0 = time.perf_counter()
    ker = PlaneAssigner(ds.model, ds.dtm, cfg.assignment, cfg.measurement, tuple(cfg.constraints.facades),
                        kernels=True)
    t_ker = time.perf_counter() - t0
    rows: dict[str, list[dict]] = {"numpy": [], "numba": []}
    results = {}
    calls = None
    for r in range(a.repeat):
        for name, inner in (("numpy", ref), ("numba", ker)):
            asg = RecordingAssigner(inner, record=(name == "numpy" and r == 0))
            ctx = make_context(ds, cfg, asg, dt)
            w0 = time.perf_counter()
            res = IEKF(kernels=(name == "numba")).run(epochs, ctx)
            wall = time.perf_counter() - w0
            rows[name].append({"wall_s": wall, "assign_s": asg.seconds, "filter_s": wall - asg.seconds})
            results[name] = res
            if asg.record:
                calls = asg.calls
    n_same = sum(same_assignment(ref.assign(*c), ker.assign(*c)) for c in calls)
    dpos = float(np.max(np.abs(results["numpy"].positions - results["numba"].positions)))
    drot = float(np.max(np.abs(results["numpy"].euler_rad - results["numba"].euler_rad)))
    K = len(epochs)
    out = {"dataset": str(a.dataset), "epochs": K, "duration_s": duration, "repeat": a.repeat,
           "numba_available": NUMBA_AVAILABLE, "constructor_s": {"numpy": t_ref, "numba": t_ker},
           "identical_assignments": f"{n_same}/{len(calls)}", "max_position_diff_m": dpos,
           "max_euler_diff_rad": drot, "runs": rows, "median": {}}
    print(f"{K} epochs ({duration:.1f} s of data), medians of {a.repeat} runs")
    print(f"{'path':6s} {'wall s':>8s} {'assign s':>9s} {'filter s':>9s} {'assign ms/ep':>13s} "
          f"{'filter ms/ep':>13s} {'realtime x':>11s}")
    for name, rr in rows.items():
        med = {k: statistics.median(x[k] for x in rr) for k in rr[0]}
        med["realtime_factor"] = duration / med["wall_s"]
        out["median"][name] = med
        print(f"{name:6s} {med['wall_s']:8.2f} {med['assign_s']:9.2f} {med['filter_s']:9.2f} "
              f"{1e3 * med['assign_s'] / K:13.3f} {1e3 * med['filter_s'] / K:13.3f} {med['realtime_factor']:11.1f}")
    print(f"identical assignments: {out['identical_assignments']}; max |trajectory diff| {dpos:.3g} m, "
          f"{drot:.3g} rad; constructor numpy {t_ref:.2f} s, numba {t_ker:.2f} s (incl. JIT/cache load)")
    if not a.no_compile_time and NUMBA_AVAILABLE:
        out["compile"] = ct = compile_times()
        print(f"kernel warm-up, empty cache (clean clone): {ct['cold_compile']['warm_up_s']:.1f} s; "
              f"from the cache: {ct['warm_cache']['warm_up_s']:.2f} s (+ import numba "
              f"{ct['warm_cache']['import_s']:.2f} s)")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main()
