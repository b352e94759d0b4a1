"""IEKF incl. assignment on a simulated dataset: numpy reference path vs numba kernels, same process.

Three paths, interleaved, --repeat times each: "numpy" (PlaneAssigner(kernels=False), IEKF(kernels=False)),
"stages" (the kernels one stage at a time: the assigner's stage-wise kernel path, the IEKF's per-iteration
normal-equation kernel; iekf.FUSED_STEP off) and "numba" (the default: assignment_kernels.FusedAssigner, one
iekf_kernels.fixed_epoch call per epoch). Reports medians of assignment time, filter time (wall - assignment),
ms/epoch and the realtime factor (data duration / wall incl. assignment), the largest trajectory differences
to the numpy path (m, rad) and whether the assignment of every epoch is identical (the numpy run's predicted
poses replayed through all three assigners: points, planes, normals, offsets, sigmas, counts).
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
from georef_fg.estimators import iekf as iekf_mod
from georef_fg.estimators.iekf import IEKF
from georef_fg.io.dataset import load_dataset
from georef_fg.objectspace.assignment import PlaneAssigner
from georef_fg.pipeline import epoch_interval, make_context, prepare_epochs, scanner_origin_b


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
            and np.array_equal(a.normals, b.normals) and np.array_equal(a.offsets, b.offsets)
            and np.array_equal(a.sigma_m, b.sigma_m))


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
    assigners, ctor = {}, {}
    for name, kern in (("numpy", False), ("stages", True), ("numba", True)):
        t0 = time.perf_counter()
        assigners[name] = PlaneAssigner(ds.model, ds.dtm, cfg.assignment, cfg.measurement,
                                        tuple(cfg.constraints.facades), kernels=kern,
                                        ray_origin_b=scanner_origin_b(ds))
        ctor[name] = time.perf_counter() - t0
    assigners["stages"]._fused = None            # the stage-wise kernel path
    rows: dict[str, list[dict]] = {name: [] for name in assigners}
    results = {}
    calls = None
    for r in range(a.repeat):
        for name, inner in assigners.items():
            asg = RecordingAssigner(inner, record=(name == "numpy" and r == 0))
            ctx = make_context(ds, cfg, asg, dt)
            iekf_mod.FUSED_STEP = name != "stages"
            est = IEKF(kernels=(name != "numpy"))
            w0 = time.perf_counter()
            res = est.run(epochs, ctx)
            wall = time.perf_counter() - w0
            iekf_mod.FUSED_STEP = True
            rows[name].append({"wall_s": wall, "assign_s": asg.seconds, "filter_s": wall - asg.seconds})
            results[name] = res
            if asg.record:
                calls = asg.calls
    same = {name: 0 for name in ("stages", "numba")}
    for c in calls:
        ref = assigners["numpy"].assign_with_stats(*c)
        for name in same:
            got = assigners[name].assign_with_stats(*c)
            same[name] += same_assignment(ref[0], got[0]) and ref[1] == got[1]
    K = len(epochs)
    diff = {name: {"max_position_diff_m": float(np.max(np.abs(results["numpy"].positions - results[name].positions))),
                   "max_euler_diff_rad": float(np.max(np.abs(results["numpy"].euler_rad - results[name].euler_rad))),
                   "identical_assignments": f"{same[name]}/{len(calls)}"} for name in same}
    out = {"dataset": str(a.dataset), "epochs": K, "duration_s": duration, "repeat": a.repeat,
           "numba_available": NUMBA_AVAILABLE, "constructor_s": ctor, "vs_numpy": diff, "runs": rows,
           "median": {}, "load_average": os.getloadavg()}
    print(f"{K} epochs ({duration:.1f} s of data), medians of {a.repeat} runs, load {os.getloadavg()[0]:.2f}")
    print(f"{'path':6s} {'wall s':>8s} {'assign s':>9s} {'filter s':>9s} {'assign ms/ep':>13s} "
          f"{'filter ms/ep':>13s} {'realtime x':>11s}")
    for name, rr in rows.items():
        med = {k: statistics.median(x[k] for x in rr) for k in rr[0]}
        med["realtime_factor"] = duration / med["wall_s"]
        out["median"][name] = med
        print(f"{name:6s} {med['wall_s']:8.2f} {med['assign_s']:9.2f} {med['filter_s']:9.2f} "
              f"{1e3 * med['assign_s'] / K:13.3f} {1e3 * med['filter_s'] / K:13.3f} {med['realtime_factor']:11.1f}")
    for name, d in diff.items():
        print(f"{name} vs numpy: identical assignments (and stage counts) {d['identical_assignments']}; max "
              f"|trajectory diff| {d['max_position_diff_m']:.3g} m, {d['max_euler_diff_rad']:.3g} rad")
    print("constructor " + ", ".join(f"{n} {t:.2f} s" for n, t in ctor.items()) + " (incl. JIT/cache load)")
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
