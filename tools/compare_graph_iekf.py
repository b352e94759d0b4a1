#!/usr/bin/env python
"""The iSAM2 filter and the batch smoother against the IEKF (issue 5's accuracy Must-show), with PASS/FAIL.

    .venv/bin/python tools/compare_graph_iekf.py [--cases default] [--seeds 20201,1,2,3,4] \
        [--json results/compare_graph_iekf.json] [--estimators iekf,isam2,smoother] [--config SETTINGS.toml]

Cases (default): urban_canyon_artificial for each seed of --seeds, then urban_canyon_riegl,
urban_canyon_artificial_constraint and urban_canyon_riegl_constraint at their scenario seed; --config lays a
settings file over each scenario's estimation settings (as `georef-fg run --config`; e.g. the innovation gates
iekf.innovation_gate_k = graph.innovation_gate_k, with which the iSAM2 filter makes the gated IEKF's
decisions). Each case runs the
full pipeline (georef_fg.pipeline.run, same models and assignment settings for every estimator; the smoother
reuses the isam2 run's filter pass) on the simulated dataset (results/.cache). Per case and axis (east, north,
up, 3-D; RMSE against the laser-tracker reference):

- isam2 vs iekf: |RMSE_isam2 - RMSE_iekf| <= max(5 % of RMSE_iekf, 5 mm);
- the median over epochs of |p_isam2(k) - p_iekf(k)| (3-D) < 20 % of the IEKF's 3-D RMSE;
- smoother vs isam2: RMSE_smoother <= RMSE_isam2 + max(2 % of RMSE_isam2, 2 mm).

Prints one line per case and check (values, ratio, tolerance, PASS/FAIL) and writes every number to --json.
Heavy (a full canyon run per case): run it under the shared lock (flock /tmp/georef_heavy.lock ...).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from georef_fg.errors import GeorefError  # noqa: E402

AXES = ("east", "north", "up", "3d")
#: tolerances of issue 5 (relative, absolute m)
FILTER_REL, FILTER_ABS = 0.05, 0.005
MEDIAN_DIFF_REL = 0.20
SMOOTHER_REL, SMOOTHER_ABS = 0.02, 0.002


def default_cases(seeds: list[int]) -> list[tuple[str, int | None]]:
    return ([("urban_canyon_artificial", s) for s in seeds]
            + [("urban_canyon_riegl", None), ("urban_canyon_artificial_constraint", None),
               ("urban_canyon_riegl_constraint", None)])


def run_case(scenario: str, seed: int | None, estimators: list[str], out: Path, epochs: int | None,
             config: Path | None = None) -> dict:
    from georef_fg.config import load_estimation_config
    from georef_fg.io.dataset import load_dataset
    from georef_fg.pipeline import run, simulate_cached
    from georef_fg.sim.config import load_scenario

    path = REPO / "scenarios" / f"{scenario}.toml"
    sc = load_scenario(path)
    seed = sc.seed if seed is None else seed
    ds_path = simulate_cached(path, REPO / "results" / ".cache", epochs=epochs, seed=seed, progress=False)
    dataset = load_dataset(ds_path, epochs=epochs)
    cfg = sc.estimation if config is None else load_estimation_config(config, base=sc.estimation)
    res = run(dataset, cfg, estimators, out, epochs=epochs, progress=False, dataset_path=ds_path,
              seed=seed, source=path, degeneracy=False)
    s = res.summary["estimators"]
    case: dict = {"scenario": scenario, "seed": seed, "epochs": res.summary["preprocess"]["epochs"],
                  "duration_s": res.summary["preprocess"]["duration_s"], "estimators": {}}
    for name in estimators:
        e = s.get(name, {})
        case["estimators"][name] = {"rmse_m": e.get("rmse_m"), "runtime_s": e.get("runtime_s"),
                                    "realtime_factor": e.get("realtime_factor"), "error": e.get("error")}
    a, b = res.results.get("isam2"), res.results.get("iekf")
    if a is not None and b is not None:
        n = min(len(a.positions), len(b.positions))
        d = np.linalg.norm(a.positions[:n] - b.positions[:n], axis=1)
        d = d[np.isfinite(d)]
        case["isam2_iekf_position_diff_m"] = {"median": float(np.median(d)), "p95": float(np.percentile(d, 95)),
                                              "max": float(np.max(d)), "epochs": int(n)}
    case["checks"] = checks(case)
    return case


def checks(case: dict) -> list[dict]:
    """The Must-show checks of one case (a list of {check, axis, values, ratio, tolerance, pass})."""
    est = case["estimators"]
    out: list[dict] = []

    def rm(name: str, ax: str):
        r = (est.get(name) or {}).get("rmse_m") or {}
        v = r.get(ax)
        return float(v) if isinstance(v, (int, float)) else None

    for ax in AXES:
        fi, ie = rm("isam2", ax), rm("iekf", ax)
        if fi is not None and ie is not None:
            tol = max(FILTER_REL * ie, FILTER_ABS)
            out.append({"check": "isam2 vs iekf", "axis": ax, "a_m": fi, "b_m": ie, "ratio": fi / ie if ie else None,
                        "diff_m": fi - ie, "tolerance_m": tol, "pass": abs(fi - ie) <= tol})
    for ax in AXES:
        sm, fi = rm("smoother", ax), rm("isam2", ax)
        if sm is not None and fi is not None:
            tol = max(SMOOTHER_REL * fi, SMOOTHER_ABS)
            out.append({"check": "smoother vs isam2", "axis": ax, "a_m": sm, "b_m": fi,
                        "ratio": sm / fi if fi else None, "diff_m": sm - fi, "tolerance_m": tol,
                        "pass": sm - fi <= tol})
    diff, ie3 = case.get("isam2_iekf_position_diff_m"), rm("iekf", "3d")
    if diff is not None and ie3:
        out.append({"check": "median |isam2-iekf| / iekf 3-D RMSE", "axis": "3d", "a_m": diff["median"], "b_m": ie3,
                    "ratio": diff["median"] / ie3, "diff_m": None, "tolerance_m": MEDIAN_DIFF_REL * ie3,
                    "pass": diff["median"] < MEDIAN_DIFF_REL * ie3})
    return out


def format_table(cases: list[dict]) -> str:
    head = (f"{'case':<42}{'check':<40}{'axis':<6}{'a cm':>8}{'b cm':>8}{'ratio':>7}{'a-b cm':>8}"
            f"{'tol cm':>8}  result")
    lines = [head, "-" * len(head)]
    n_fail = 0
    for c in cases:
        label = f"{c['scenario']} s{c['seed']}"
        errs = [f"{n}: {e['error']}" for n, e in c["estimators"].items() if e.get("error")]
        if errs:
            lines.append(f"{label:<42}failed: {'; '.join(errs)}")
            n_fail += 1
        for ch in c["checks"]:
            ok = "PASS" if ch["pass"] else "FAIL"
            n_fail += not ch["pass"]
            d = "" if ch["diff_m"] is None else f"{100 * ch['diff_m']:8.2f}"
            lines.append(f"{label:<42}{ch['check']:<40}{ch['axis']:<6}{100 * ch['a_m']:8.2f}{100 * ch['b_m']:8.2f}"
                         f"{ch['ratio']:7.3f}{d:>8}{100 * ch['tolerance_m']:8.2f}  {ok}")
        rt = "  ".join(f"{n} {e['realtime_factor']:.1f}x" for n, e in c["estimators"].items()
                       if isinstance(e.get("realtime_factor"), (int, float)))
        lines.append(f"{label:<42}real-time factors: {rt}")
    total = sum(len(c["checks"]) for c in cases)
    lines.append(f"{total - n_fail} of {total} checks pass" + ("" if n_fail else " (all)"))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="20201,1,2,3,4", help="seeds of the artificial-pose canyon")
    p.add_argument("--cases", default="default",
                   help="'default' or comma-separated scenario[:seed] (scenario file stems under scenarios/)")
    p.add_argument("--estimators", default="iekf,isam2,smoother")
    p.add_argument("--epochs", type=int, default=None, help="first N epochs only (quick checks)")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--config", type=Path, default=None,
                   help="settings TOML laid over each scenario's [estimation] (as georef-fg run --config)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(name)s: %(message)s")
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    if args.cases == "default":
        cases = default_cases(seeds)
    else:
        cases = []
        for item in args.cases.split(","):
            name, _, seed = item.strip().partition(":")
            cases.append((name, int(seed) if seed else None))
    names = [s.strip() for s in args.estimators.split(",") if s.strip()]
    out: list[dict] = []
    try:
        with tempfile.TemporaryDirectory(prefix="cmp_graph_") as tmp:
            for i, (sc, seed) in enumerate(cases):
                c = run_case(sc, seed, names, Path(tmp) / f"case{i}", args.epochs, args.config)
                out.append(c)
                print(f"done {sc} seed {c['seed']}: " + ", ".join(
                    f"{n} {100 * e['rmse_m']['3d']:.2f} cm" for n, e in c["estimators"].items()
                    if e.get("rmse_m")), file=sys.stderr, flush=True)
    except GeorefError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    from georef_fg.pipeline import git_revision, versions

    result = {"cases": out, "estimators": names, "epochs": args.epochs, "git_revision": git_revision(),
              "config": None if args.config is None else str(args.config),
              "versions": versions(),
              "tolerances": {"isam2_vs_iekf": [FILTER_REL, FILTER_ABS], "median_diff_rel": MEDIAN_DIFF_REL,
                             "smoother_vs_isam2": [SMOOTHER_REL, SMOOTHER_ABS]},
              "all_pass": all(ch["pass"] for c in out for ch in c["checks"])
              and not any(e.get("error") for c in out for e in c["estimators"].values())}
    print(format_table(out))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"JSON written to {args.json}")
    return 0 if result["all_pass"] else 2


if __name__ == "__main__":
    sys.exit(main())
