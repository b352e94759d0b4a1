#!/usr/bin/env python
"""Benchmark the batch smoother against the iSAM2 filter on a (cached) scenario dataset, in the same process.

    .venv/bin/python tools/bench_smoother.py scenarios/urban_canyon_artificial.toml --repeats 3 \
        [--epochs N] [--seed N] [--modes filter,smoother,reuse] [--profile out.prof] [--json out.json]

Per repeat, on the same prepared epochs and assigner (the pipeline's components, no result files):
  filter    ISAM2Filter(smoothed=False), wall time;
  smoother  BatchSmoother() with its own filter pass (the `run --estimators smoother` case);
  reuse     BatchSmoother() reusing the filter run of this repeat (the `run --estimators isam2,smoother`
            case; its runtime_s includes the reused filter time, the wall time printed is the smoother's own);
  baseline  BatchSmoother of another module file (--baseline FILE, e.g. a copy of an older smoother.py),
            for a before/after comparison in the same process.
Printed: median wall times, the ratio smoother/filter formed per repeat, RMSE per axis (cm) against the
laser-tracker reference (project CRS, as the pipeline) or, without one, against the simulated truth, and the
smoother's diagnostics (rounds, assignment change, time split). --profile runs cProfile over one smoother run
(after the timed repeats) and prints the top functions.
"""
from __future__ import annotations

import argparse
import cProfile
import json
import logging
import pstats
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

AXES = ("east", "north", "up", "3d")


def _setup(scenario: Path, epochs: int | None, seed: int | None):
    """(dataset, its path, epochs, context) as the pipeline builds them; `scenario` may be a dataset folder
    (then its first `epochs` epochs are used without simulating anything)."""
    from georef_fg.io.dataset import load_dataset
    from georef_fg.pipeline import (epoch_interval, get_assigner, load_run_config, make_context, prepare_epochs,
                                    simulate_cached)

    if scenario.is_dir():
        ds_path = scenario
        ds = load_dataset(ds_path, epochs=epochs)
        cfg = load_run_config(ds, None, None)
    else:
        ds_path = simulate_cached(scenario, REPO / "results" / ".cache", epochs=epochs, seed=seed, progress=False)
        ds = load_dataset(ds_path, epochs=epochs)
        cfg = load_run_config(ds, scenario, None)
    eps = prepare_epochs(ds, cfg, epochs)
    ctx = make_context(ds, cfg, get_assigner(ds, cfg), epoch_interval(ds, eps))
    return ds, ds_path, eps, ctx


def _rmse(ds, res) -> dict:
    from georef_fg.evaluation.metrics import evaluate_estimate
    from georef_fg.evaluation.reference import Reference, Truth

    if ds.reference is not None:
        m = evaluate_estimate(res.times_s, res.positions, res.euler_rad, None, Reference.from_track(ds.reference),
                              None, to_project=ds.frame.to_project)
        return {a: m["rmse_m"][a] for a in AXES}
    m = evaluate_estimate(res.times_s, res.positions, res.euler_rad, None, None, Truth.from_track(ds.truth))
    return {a: m["truth_rmse_m"][a] for a in AXES}


def _med(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario", type=Path, help="SCENARIO.toml (simulated, cached) or a dataset folder")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--modes", default="filter,smoother,reuse")
    p.add_argument("--profile", type=Path, default=None, help="cProfile one smoother run into this file")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--baseline", type=Path, default=None, help="module file with a BatchSmoother (mode baseline)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(name)s: %(message)s")
    from georef_fg.estimators.isam2_filter import ISAM2Filter
    from georef_fg.estimators.smoother import BatchSmoother

    modes = [m.strip() for m in a.modes.split(",") if m.strip()]
    baseline_cls = None
    if a.baseline is not None:
        import importlib.util

        sys.path.insert(0, str(a.baseline.resolve().parent))
        spec = importlib.util.spec_from_file_location("bench_baseline_smoother", a.baseline)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        baseline_cls = mod.BatchSmoother
        if "baseline" not in modes:
            modes.append("baseline")
    t0 = time.perf_counter()
    ds, ds_path, eps, ctx = _setup(a.scenario, a.epochs, a.seed)
    print(f"dataset {ds_path} ({len(eps)} epochs, duration {eps[-1].time_s - eps[0].time_s + ctx.dt_s:.1f} s), "
          f"set-up {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    # warm-up (numba kernels, open3d, first-call caches), not timed
    n_w = min(30, len(eps))
    BatchSmoother().run(eps[:n_w], ctx)
    runs = []
    for r in range(a.repeats):
        entry: dict = {}
        filt = None
        if "filter" in modes or "reuse" in modes:
            filt = ISAM2Filter(smoothed=False)
            t = time.perf_counter()
            fres = filt.run(eps, ctx)
            entry["filter"] = {"wall_s": time.perf_counter() - t, "runtime_s": fres.runtime_s,
                               "rmse_m": _rmse(ds, fres)}
        for mode in ("baseline", "smoother", "reuse"):
            if mode not in modes:
                continue
            sm = baseline_cls() if mode == "baseline" else BatchSmoother()
            if mode == "reuse":
                sm.reuse_filter(filt)
            t = time.perf_counter()
            sres = sm.run(eps, ctx)
            d = sres.diagnostics
            diag = {k: v for k, v in d.items() if isinstance(v, (int, float, bool, str))}
            if "assignment_change" in d:
                diag["assignment_change"] = [round(float(x), 5) for x in d["assignment_change"]]
            entry[mode] = {"wall_s": time.perf_counter() - t, "runtime_s": sres.runtime_s,
                           "rmse_m": _rmse(ds, sres), "complete": sres.complete, "diagnostics": diag,
                           "sigma_m_mean": np.nanmean(sres.sigmas()[:, :3], axis=0).tolist()}
        if "filter" in entry:
            for mode in ("baseline", "smoother", "reuse"):
                if mode in entry:
                    entry[mode]["ratio_to_filter"] = entry[mode]["runtime_s"] / entry["filter"]["runtime_s"]
        runs.append(entry)
        print(f"repeat {r}: " + ", ".join(f"{m} {e['runtime_s']:.2f} s" for m, e in entry.items()), file=sys.stderr)
    lines = [f"{'mode':<10}{'runtime_s':>10}{'ratio':>8}" + "".join(f"{ax + ' cm':>10}" for ax in AXES)
             + "   diagnostics (last repeat)"]
    for mode in modes:
        es = [r[mode] for r in runs if mode in r]
        if not es:
            continue
        rt = _med([e["runtime_s"] for e in es])
        ratio = _med([e.get("ratio_to_filter") for e in es])
        rm = {ax: _med([e["rmse_m"][ax] for e in es]) for ax in AXES}
        diag = es[-1].get("diagnostics", {})
        dtxt = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in diag.items()
                         if k not in ("error",))
        if "sigma_m_mean" in es[-1]:
            dtxt += ", mean sigma ENU mm=" + "/".join(f"{1000 * x:.3f}" for x in es[-1]["sigma_m_mean"])
        lines.append(f"{mode:<10}{rt:>10.2f}{'' if ratio is None else format(ratio, '.2f'):>8}"
                     + "".join(f"{100 * rm[ax]:>10.2f}" for ax in AXES) + "   " + dtxt)
    print("\n".join(lines))
    if a.profile is not None:
        prof = cProfile.Profile()
        prof.enable()
        BatchSmoother().run(eps, ctx)
        prof.disable()
        prof.dump_stats(str(a.profile))
        st = pstats.Stats(prof)
        st.sort_stats("cumulative").print_stats(35)
        st.sort_stats("tottime").print_stats(25)
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"scenario": str(a.scenario), "dataset": str(ds_path), "epochs": len(eps),
                                      "runs": runs}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
