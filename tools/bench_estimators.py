#!/usr/bin/env python
"""Benchmark estimators on a scenario: runtime, real-time factor, RMSE per axis, ratios in the same run.

    .venv/bin/python tools/bench_estimators.py scenarios/urban_canyon_artificial.toml \
        --estimators lkf,iekf,isam2 --repeats 3 [--epochs 500] [--seeds 1,2,3] [--json bench.json]

Each (seed, repeat) runs the full pipeline (georef_fg.pipeline.run) on the simulated dataset (simulated once per
seed, cached in results/.cache). Printed per estimator: median and min wall time (s, including assignment),
median real-time factor (data duration / wall time), RMSE east/north/up/3-D (cm, median over runs) against the
laser-tracker reference, NEES share. Ratios (iekf/lkf, isam2/iekf, smoother/iekf, smoother/isam2, ...) are formed
per run from numbers measured in that same run, then the median is taken. Preprocessing (read + subsample) is
reported separately. JSON with every run's numbers goes to --json.
"""
from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from georef_fg.errors import GeorefError  # noqa: E402

AXES = ("east", "north", "up", "3d")
RATIO_PAIRS = (("iekf", "lkf"), ("isam2", "iekf"), ("smoother", "iekf"), ("fixed-lag", "iekf"),
               ("smoother", "isam2"), ("fixed-lag", "isam2"), ("isam2-smoothed", "isam2"), ("iekf", "pose"))


def _median(xs):
    xs = [x for x in xs if isinstance(x, (int, float))]
    return statistics.median(xs) if xs else None


def _fmt(v, fmt, width):
    return format(v, fmt).rjust(width) if isinstance(v, (int, float)) else "-".rjust(width)


def bench(scenario: Path, estimators: list[str], repeats: int, epochs: int | None, seeds: list[int | None],
          out_root: Path) -> dict:
    from georef_fg.io.dataset import load_dataset
    from georef_fg.pipeline import run, simulate_cached
    from georef_fg.sim.config import load_scenario

    sc = load_scenario(scenario)
    runs = []
    for seed in seeds:
        ds_path = simulate_cached(scenario, REPO / "results" / ".cache", epochs=epochs, seed=seed, progress=False)
        dataset = load_dataset(ds_path, epochs=epochs)
        for r in range(repeats):
            out = out_root / f"seed{seed if seed is not None else sc.seed}-rep{r}"
            res = run(dataset, sc.estimation, estimators, out, epochs=epochs, progress=False,
                      dataset_path=ds_path, seed=sc.seed if seed is None else seed, source=scenario)
            s = res.summary
            entry = {"seed": sc.seed if seed is None else seed, "repeat": r, "preprocess_s": s["preprocess_s"],
                     "epochs": s["preprocess"]["epochs"], "duration_s": s["preprocess"]["duration_s"],
                     "estimators": {}}
            for name, e in s["estimators"].items():
                entry["estimators"][name] = {k: e.get(k) for k in (
                    "runtime_s", "realtime_factor", "rmse_m", "along_cross_rmse_m", "nees_share_95",
                    "mean_assigned_points", "mean_assigned_planes", "truth_rmse_m", "orientation_rmse_deg",
                    "error")}
            runs.append(entry)
            print(f"run seed={entry['seed']} repeat={r}: " + ", ".join(
                f"{n} {e['runtime_s']:.2f}s" for n, e in entry["estimators"].items()
                if isinstance(e.get("runtime_s"), (int, float))), file=sys.stderr)
    from georef_fg.pipeline import git_revision, versions

    return {"scenario": str(scenario), "estimators": estimators, "git_revision": git_revision(),
            "versions": versions(), "repeats": repeats, "epochs": epochs,
            "seeds": [sc.seed if s is None else s for s in seeds], "runs": runs, "aggregate": aggregate(runs)}


def aggregate(runs: list[dict]) -> dict:
    names: list[str] = []
    for r in runs:
        names += [n for n in r["estimators"] if n not in names]
    agg: dict = {"preprocess_s_median": _median([r["preprocess_s"] for r in runs]), "estimators": {}, "ratios": {}}
    for n in names:
        es = [r["estimators"][n] for r in runs if n in r["estimators"]]
        agg["estimators"][n] = {
            "runtime_s_median": _median([e.get("runtime_s") for e in es]),
            "runtime_s_min": min([e["runtime_s"] for e in es if isinstance(e.get("runtime_s"), (int, float))],
                                 default=None),
            "realtime_factor_median": _median([e.get("realtime_factor") for e in es]),
            "rmse_m_median": {a: _median([(e.get("rmse_m") or {}).get(a) for e in es]) for a in AXES},
            "nees_share_95_median": _median([e.get("nees_share_95") for e in es]),
            "errors": sorted({e["error"] for e in es if e.get("error")}),
        }
    for a, b in RATIO_PAIRS:
        if a not in names or b not in names:
            continue
        rt, rm = [], {ax: [] for ax in AXES}
        for r in runs:
            ea, eb = r["estimators"].get(a, {}), r["estimators"].get(b, {})
            if (ea.get("runtime_s") or 0) > 0 and (eb.get("runtime_s") or 0) > 0:
                rt.append(ea["runtime_s"] / eb["runtime_s"])
            for ax in AXES:
                va, vb = (ea.get("rmse_m") or {}).get(ax), (eb.get("rmse_m") or {}).get(ax)
                if isinstance(va, (int, float)) and isinstance(vb, (int, float)) and vb > 0:
                    rm[ax].append(va / vb)
        agg["ratios"][f"{a}/{b}"] = {"runtime": _median(rt), "rmse": {ax: _median(v) for ax, v in rm.items()},
                                     "rmse_max": {ax: max(v) if v else None for ax, v in rm.items()},
                                     "runs": len(rt)}
    return agg


def format_table(result: dict) -> str:
    agg = result["aggregate"]
    head = (f"{'estimator':<15}{'t_med s':>9}{'t_min s':>9}{'RT x':>8}{'E cm':>8}{'N cm':>8}{'U cm':>8}"
            f"{'3D cm':>8}{'NEES95':>8}")
    lines = [f"scenario {result['scenario']}, seeds {result['seeds']}, {result['repeats']} repeat(s), "
             f"epochs {result['epochs'] or 'all'}", head, "-" * len(head)]
    for n, e in agg["estimators"].items():
        if e["errors"]:
            lines.append(f"{n:<15}failed: {'; '.join(e['errors'])}")
            continue
        rm = e["rmse_m_median"]
        lines.append(f"{n:<15}{_fmt(e['runtime_s_median'], '.2f', 9)}{_fmt(e['runtime_s_min'], '.2f', 9)}"
                     f"{_fmt(e['realtime_factor_median'], '.1f', 8)}"
                     + "".join(_fmt(None if rm[a] is None else 100 * rm[a], '.2f', 8) for a in AXES)
                     + _fmt(e["nees_share_95_median"], ".2f", 8))
    if agg["ratios"]:
        lines += ["", f"{'ratio (same run)':<20}{'runtime':>9}{'E':>8}{'N':>8}{'U':>8}{'3D':>8}"
                      f"{'E max':>8}{'N max':>8}{'U max':>8}{'3D max':>8}   (median; max over runs)"]
        for k, v in agg["ratios"].items():
            lines.append(f"{k:<20}{_fmt(v['runtime'], '.2f', 9)}"
                         + "".join(_fmt(v["rmse"][a], ".2f", 8) for a in AXES)
                         + "".join(_fmt(v["rmse_max"][a], ".2f", 8) for a in AXES))
    lines.append(f"preprocessing (median): {agg['preprocess_s_median']:.2f} s")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario", type=Path)
    p.add_argument("--estimators", default="lkf,iekf")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--seeds", default=None, help="comma-separated seeds (default: the scenario's seed)")
    p.add_argument("--json", type=Path, default=None, help="write all numbers to this JSON file")
    p.add_argument("--out", type=Path, default=None, help="keep the results directories here (default: temp)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(name)s: %(message)s")
    seeds = [None] if not args.seeds else [int(s) for s in args.seeds.split(",")]
    names = [s.strip() for s in args.estimators.split(",") if s.strip()]
    try:
        with tempfile.TemporaryDirectory(prefix="bench_") as tmp:
            result = bench(args.scenario, names, args.repeats, args.epochs, seeds,
                           args.out if args.out is not None else Path(tmp))
    except GeorefError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(format_table(result))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"JSON written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
