#!/usr/bin/env python
"""Issue 4's "Must show" numbers for the thesis filters (LKF, IEKF, assignment), with PASS/FAIL.

    .venv/bin/python tools/check_thesis_filters.py [--cases canyon,riegl,constraint,courtyard] \
        [--seeds 20201,1,2,3,4] [--epochs N] [--json results/check_thesis_filters.json] [--out-dir DIR]

Every case runs the full pipeline (georef_fg.pipeline.run) on the simulated dataset of its scenario
(results/.cache, simulated first when missing) and reads the numbers back from the summary it writes:

1. canyon      urban_canyon_artificial, for each seed of --seeds, estimators lkf,iekf (+ the `pose`
               pseudo-estimator): IEKF RMSE east and up <= 0.5 x the LKF's, north <= the LKF's (RMSE against the
               laser-tracker reference); E/N/U/3-D of pose, lkf, iekf reported.
2. riegl       urban_canyon_riegl: IEKF north RMSE < the Riegl pose's own; everything else reported.
3. constraint  urban_canyon_artificial_constraint and urban_canyon_riegl_constraint, IEKF with the scenario's
               constraint facades and, on the same epoch stream, without them: the final estimated plane of
               each constraint facade against the true wall face (summary.json `constraint_planes`,
               georef_fg.evaluation.planes): |offset at the face's centre| <= 2 cm, normal angle <= 0.1 deg;
               along-/cross-track RMSE with and without reported.
4. Table 5.1   median assigned points per epoch and distinct facades of the IEKF within +-30 % of ~350 / 41
               (canyon: check 1's seed-20201 run, else its first seed's) and ~2000 / 98 (courtyard: the run of
               check 5), from georef_fg.inspection.describe_results (what `georef-fg inspect RESULTS_DIR` prints).
5. courtyard   inner_courtyard, iekf, no pose information: all epochs estimated (1902, or --epochs), finite,
               3-D RMSE against the simulated truth < 10 cm; median [5 %, 95 %] of the estimated standard
               deviations (trajectory_iekf.csv) beside the thesis's values.
6. speed       IEKF realtime_factor (summary.json: data duration / wall time incl. assignment): median over the
               canyon runs of check 1 >= 20, courtyard >= 5. Single runs on a shared machine: INDICATIVE only
               (the figures to quote are tools/bench_estimators.py medians).

Lines marked `info` are reported numbers without a criterion. Prints one line per check (value, criterion,
PASS/FAIL) and writes every number to --json. Exit code 0 when all checks pass, 1 otherwise.
Heavy (~10 full runs incl. the courtyard): run it under the shared lock (flock /tmp/georef_heavy.lock ...).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from georef_fg.errors import GeorefError  # noqa: E402

AXES = ("east", "north", "up", "3d")
CASES = ("canyon", "riegl", "constraint", "courtyard")
#: issue 4's criteria
IEKF_LKF_RATIO_EAST_UP = 0.5
PLANE_OFFSET_M = 0.02
PLANE_ANGLE_DEG = 0.1
COURTYARD_TRUTH_RMSE_M = 0.10
SPEED_CANYON, SPEED_COURTYARD = 20.0, 5.0
#: the thesis's standard deviations in the courtyard (issue 4: east/north 1-2 mm, up ~4 mm, yaw 0.001-0.004 deg,
#: roll/pitch 0.004-0.03 deg)
THESIS_SIGMAS = {"east_mm": "1-2", "north_mm": "1-2", "up_mm": "~4", "roll_deg": "0.004-0.03",
                 "pitch_deg": "0.004-0.03", "yaw_deg": "0.001-0.004"}
#: summary.json entries copied per estimator into the JSON
ESTIMATOR_KEYS = ("rmse_m", "along_cross_rmse_m", "truth_rmse_m", "orientation_rmse_deg", "max_abs_error_m",
                  "realtime_factor", "runtime_s", "estimator_runtime_s", "epochs", "complete", "nonfinite_epochs",
                  "median_assigned_points", "distinct_facades", "mean_iterations", "max_iterations",
                  "mean_sigma_m", "mean_sigma_deg", "nees_share_95", "constraint_planes", "error")


# --------------------------------------------------------------------------------------------- check logic
def _num(d: Any, *keys: str) -> float | None:
    """d[k0][k1]... as a finite float, None where missing or not a finite number."""
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    if isinstance(d, bool) or not isinstance(d, (int, float)) or not np.isfinite(d):
        return None
    return float(d)


def _check(cid: str, case: str, what: str, value: float | None, op: str, limit: float | None,
           unit: str = "", scale: float = 1.0, note: str = "") -> dict:
    """One check line: pass = value <op> limit (False when either is missing); value and limit in SI units,
    printed times `scale` in `unit`."""
    ok = False
    if value is not None and limit is not None:
        ok = {"<=": value <= limit, "<": value < limit, ">=": value >= limit, "==": value == limit}[op]
    return {"id": cid, "case": case, "check": what, "value": value, "op": op, "limit": limit, "unit": unit,
            "scale": scale, "pass": bool(ok), "note": note}


def _info(cid: str, case: str, what: str, text: str) -> dict:
    return {"id": cid, "case": case, "check": what, "text": text, "pass": None}


def _rmse_text(est: dict, names: tuple[str, ...], key: str = "rmse_m") -> str:
    """'pose 12.3/4.5/6.7/15.0  lkf ...' (E/N/U/3-D, cm)."""
    parts = []
    for n in names:
        r = (est.get(n) or {}).get(key) or {}
        vals = [_num(r, ax) for ax in AXES]
        parts.append(f"{n} " + "/".join("-" if v is None else f"{100 * v:.2f}" for v in vals))
    return "  ".join(parts) + " cm (E/N/U/3D)"


def checks_canyon_artificial(est: dict, case: str) -> list[dict]:
    """Check 1 on one run's summary["estimators"]: IEKF east, up <= 0.5 x LKF; IEKF north <= LKF north."""
    out = [_info("1", case, "RMSE vs reference", _rmse_text(est, ("pose", "lkf", "iekf")))]
    for ax in ("east", "up"):
        i, lk = _num(est, "iekf", "rmse_m", ax), _num(est, "lkf", "rmse_m", ax)
        out.append(_check("1", case, f"iekf {ax} RMSE <= 0.5 x lkf", i, "<=",
                          None if lk is None else IEKF_LKF_RATIO_EAST_UP * lk, "cm", 100.0,
                          "" if (i is None or not lk) else f"ratio {i / lk:.3f}"))
    i, lk = _num(est, "iekf", "rmse_m", "north"), _num(est, "lkf", "rmse_m", "north")
    out.append(_check("1", case, "iekf north RMSE <= lkf", i, "<=", lk, "cm", 100.0,
                      "" if (i is None or not lk) else f"ratio {i / lk:.3f}"))
    return out


def checks_canyon_riegl(est: dict, case: str) -> list[dict]:
    """Check 2: IEKF north RMSE < the Riegl pose's own north RMSE; the rest reported."""
    out = [_info("2", case, "RMSE vs reference", _rmse_text(est, ("pose", "lkf", "iekf")))]
    i, p = _num(est, "iekf", "rmse_m", "north"), _num(est, "pose", "rmse_m", "north")
    out.append(_check("2", case, "iekf north RMSE < pose (Riegl) north", i, "<", p, "cm", 100.0,
                      "" if (i is None or not p) else f"ratio {i / p:.3f}"))
    return out


def checks_constraint(est_with: dict, est_without: dict, facades: list[str], case: str) -> list[dict]:
    """Check 3: each constraint facade's final plane (iekf) vs the true wall face within 2 cm / 0.1 deg;
    along-/cross-track RMSE with and without the constraint facades (info)."""
    out: list[dict] = []
    planes = (est_with.get("iekf") or {}).get("constraint_planes") or {}
    if not facades:
        out.append(_check("3", case, "constraint facades configured", None, ">=", 1.0, note="none in the scenario"))
    for fid in facades:
        p = planes.get(fid) or {}
        off, ang = _num(p, "distance_m"), _num(p, "angle_deg")
        note = "" if p.get("truth") else "no plane estimate / no true face in the summary"
        mx = _num(p, "max_distance_m")
        out.append(_check("3", case, f"{fid} |plane offset| at face centre", None if off is None else abs(off),
                          "<=", PLANE_OFFSET_M, "cm", 100.0,
                          note or (f"signed {100 * off:+.2f} cm, max over corners "
                                   + ("-" if mx is None else f"{100 * mx:.2f} cm"))))
        out.append(_check("3", case, f"{fid} plane normal angle", ang, "<=", PLANE_ANGLE_DEG, "deg", 1.0, note))
        out.append(_info("3", case, f"{fid} plane init/sigma",
                         f"init epoch {p.get('init_epoch')}, sigma_d "
                         + ("-" if _num(p, "sigma_d") is None else f"{1000 * _num(p, 'sigma_d'):.2f} mm")))
    for label, est in (("with", est_with), ("without", est_without)):
        ac = (est.get("iekf") or {}).get("along_cross_rmse_m") or {}
        a, c = _num(ac, "along"), _num(ac, "cross")
        txt = ("along " + ("-" if a is None else f"{100 * a:.2f}") + " cm, cross "
               + ("-" if c is None else f"{100 * c:.2f}") + " cm; " + _rmse_text(est, ("iekf",)))
        out.append(_info("3", case, f"iekf RMSE {label} constraint", txt))
    return out


def checks_table51(info: dict, case: str, estimator: str = "iekf") -> list[dict]:
    """Check 4 on describe_results(RESULTS_DIR): the estimator's median assigned points per epoch and distinct
    facades within the band of Table 5.1 (the `within_band` describe_results computed)."""
    row = (info.get("estimators") or {}).get(estimator) or {}
    t = row.get("table_5_1") or {}
    tol = info.get("tolerance_percent")
    out = []
    for key, label in (("assigned_points", "median assigned points/epoch"), ("assigned_facades", "distinct facades")):
        c = t.get(key) or {}
        th = _num(c, "thesis")
        dev = _num(c, "deviation_percent")
        ok = c.get("within_band") is True
        note = (f"thesis {th:.0f}, {dev:+.1f} %, band +-{tol:.0f} %" if th is not None and dev is not None
                and tol is not None else f"no Table 5.1 comparison (thesis scenario {info.get('thesis_scenario')})")
        ch = _check("4", case, f"{estimator} {label}", _num(c, "value"), "==", None, note=note)
        ch.update({"op": "in", "limit": th, "pass": bool(ok),
                   "band": None if th is None or tol is None else [th * (1 - tol / 100), th * (1 + tol / 100)]})
        out.append(ch)
    return out


def sigma_statistics(sigmas: np.ndarray) -> dict:
    """Median, 5 % and 95 % of a trajectory CSV's sigma columns (K, 6: east, north, up m; omega, phi, kappa deg)
    as {east_mm, north_mm, up_mm, roll_deg, pitch_deg, yaw_deg: [median, p5, p95]} over the finite rows."""
    s = np.asarray(sigmas, float).reshape(-1, 6)
    s = s[np.all(np.isfinite(s), axis=1)]
    names = ("east_mm", "north_mm", "up_mm", "roll_deg", "pitch_deg", "yaw_deg")
    scale = (1000.0, 1000.0, 1000.0, 1.0, 1.0, 1.0)
    if not len(s):
        return {n: None for n in names}
    return {n: [float(np.median(s[:, i]) * f), float(np.percentile(s[:, i], 5) * f),
                float(np.percentile(s[:, i], 95) * f)] for i, (n, f) in enumerate(zip(names, scale))}


def checks_courtyard(est: dict, expected_epochs: int, sigmas: dict | None, case: str) -> list[dict]:
    """Check 5: the IEKF estimated every epoch, all finite, 3-D RMSE vs the simulated truth < 10 cm; its
    standard deviations beside the thesis's (info)."""
    e = est.get("iekf") or {}
    out = [_check("5", case, "iekf epochs estimated", _num(e, "epochs"), "==", float(expected_epochs),
                  note="" if not e.get("error") else f"error: {e['error']}"),
           _check("5", case, "iekf non-finite epochs", _num(e, "nonfinite_epochs"), "==", 0.0,
                  note=f"complete={e.get('complete')}"),
           _check("5", case, "iekf 3-D RMSE vs truth", _num(e, "truth_rmse_m", "3d"), "<", COURTYARD_TRUTH_RMSE_M,
                  "cm", 100.0, _rmse_text(est, ("iekf",), "truth_rmse_m"))]
    if e.get("complete") is False:
        out[1]["pass"] = False
    for name, v in (sigmas or {}).items():
        unit = name.rsplit("_", 1)[1]
        fmt = ".2f" if unit == "mm" else ".4f"
        txt = ("-" if v is None else f"{v[0]:{fmt}} [{v[1]:{fmt}}, {v[2]:{fmt}}] {unit}"
               ) + f"   thesis {THESIS_SIGMAS[name]} {unit}"
        out.append(_info("5", case, f"iekf sigma {name.rsplit('_', 1)[0]} median [5%, 95%]", txt))
    return out


def checks_speed(canyon_rtf: list[float], courtyard_rtf: float | None) -> list[dict]:
    """Check 6 (indicative): median IEKF realtime factor of the canyon runs >= 20, courtyard >= 5."""
    out = []
    if canyon_rtf:
        runs = f"{len(canyon_rtf)} run{'s' if len(canyon_rtf) > 1 else ''}"
        out.append(_check("6", f"canyon ({runs})", "iekf realtime factor, median (indicative)",
                          float(np.median(canyon_rtf)), ">=", SPEED_CANYON, "x",
                          note="runs " + " ".join(f"{v:.1f}" for v in canyon_rtf)))
    if courtyard_rtf is not None:
        out.append(_check("6", "courtyard", "iekf realtime factor (indicative)", courtyard_rtf, ">=",
                          SPEED_COURTYARD, "x", note="single run"))
    return out


def format_table(checks: list[dict]) -> str:
    head = f"{'#':<3}{'case':<30}{'check':<46}{'value':>10}  {'criterion':<16}{'result':<7}notes"
    lines = [head, "-" * len(head)]
    for c in checks:
        if c["pass"] is None and "text" in c:
            lines.append(f"{c['id']:<3}{c['case']:<30}{c['check']:<46}{'':>10}  {'':<16}{'info':<7}{c['text']}")
            continue
        s = c.get("scale", 1.0)
        spec = ".4f" if c["unit"] == "deg" else ".2f" if s != 1.0 or c["unit"] else "g"
        v = "-" if c["value"] is None else format(s * c["value"], spec)
        if c["op"] == "in":
            b = c.get("band")
            crit = "-" if b is None else f"in [{b[0]:.0f}, {b[1]:.0f}]"
        else:
            crit = f"{c['op']} " + ("-" if c["limit"] is None else format(s * c["limit"], spec))
            crit += f" {c['unit']}" if c["unit"] else ""
        lines.append(f"{c['id']:<3}{c['case']:<30}{c['check']:<46}{v:>10}  {crit:<16}"
                     f"{'PASS' if c['pass'] else 'FAIL':<7}{c.get('note', '')}")
    judged = [c for c in checks if c["pass"] is not None]
    n_ok = sum(c["pass"] for c in judged)
    lines.append(f"{n_ok} of {len(judged)} checks pass" + (" (all)" if n_ok == len(judged) else ""))
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------- runs
def _estimator_numbers(summary: dict) -> dict:
    return {n: {k: e.get(k) for k in ESTIMATOR_KEYS if k in e} for n, e in (summary.get("estimators") or {}).items()}


def run_scenario(scenario: str, seed: int | None, estimators: list[str], out: Path, epochs: int | None,
                 without_constraints: bool = False) -> dict:
    """Simulate (cached) and run one scenario; with without_constraints also a second run of the same epoch
    stream without constraint facades (into out/'without_constraint'). Returns the numbers of the run(s)."""
    from georef_fg.io.dataset import load_dataset
    from georef_fg.pipeline import prepare_epochs_with_stats, run, simulate_cached
    from georef_fg.sim.config import load_scenario

    path = REPO / "scenarios" / f"{scenario}.toml"
    if not path.is_file():
        raise GeorefError(f"no scenario file {path}")
    sc = load_scenario(path)
    seed = sc.seed if seed is None else seed
    t0 = time.perf_counter()
    ds_path = simulate_cached(path, REPO / "results" / ".cache", epochs=epochs, seed=seed, progress=False)
    sim_s = time.perf_counter() - t0
    dataset = load_dataset(ds_path, epochs=epochs)
    cfg = sc.estimation
    prepared = prepare_epochs_with_stats(dataset, cfg, epochs)
    kw = dict(epochs=epochs, progress=False, dataset_path=ds_path, seed=seed, source=path, degeneracy=False)
    res = run(dataset, cfg, estimators, out, prepared=prepared, **kw)
    case: dict = {"scenario": scenario, "seed": seed, "dataset": str(ds_path), "out_dir": str(out),
                  "simulate_or_cache_s": sim_s, "preprocess": res.summary.get("preprocess"),
                  "preprocess_s": res.summary.get("preprocess_s"),
                  "platform_epochs": int(sc.simulation.platform.epochs),
                  "constraint_facades": list(cfg.constraints.facades),
                  "estimators": _estimator_numbers(res.summary)}
    if without_constraints:
        cfg0 = cfg.model_copy(update={"constraints": cfg.constraints.model_copy(update={"facades": ()})})
        res0 = run(dataset, cfg0, estimators, out / "without_constraint", prepared=prepared, **kw)
        case["without_constraint"] = {"out_dir": str(out / "without_constraint"),
                                      "estimators": _estimator_numbers(res0.summary)}
    return case


def table51_info(out: Path) -> dict:
    """What `georef-fg inspect RESULTS_DIR` reports (georef_fg.inspection.describe_results)."""
    from georef_fg.inspection import describe_results

    return describe_results(out)


def courtyard_sigmas(out: Path) -> dict:
    from georef_fg.io.results import read_trajectory_csv

    return sigma_statistics(read_trajectory_csv(out / "trajectory_iekf.csv").sigmas)


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=",".join(CASES), help=f"comma-separated subset of {','.join(CASES)}")
    p.add_argument("--seeds", default="20201,1,2,3,4", help="seeds of the artificial-pose canyon (check 1)")
    p.add_argument("--epochs", type=int, default=None, help="first N epochs only (quick check; the criteria "
                   "are meant for the full runs)")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--out-dir", type=Path, default=None, help="keep the results folders here (default: a "
                   "temporary folder, removed at the end)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(name)s: %(message)s")
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    bad = [c for c in cases if c not in CASES]
    if bad:
        print(f"error: unknown case(s) {', '.join(bad)} (known: {', '.join(CASES)})", file=sys.stderr)
        return 1
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    if "canyon" in cases and not seeds:
        print("error: --seeds is empty", file=sys.stderr)
        return 1
    load0 = _load()
    t_start = time.perf_counter()
    runs: dict[str, Any] = {}
    checks: list[dict] = []
    canyon_rtf: list[float] = []
    courtyard_rtf: float | None = None

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_start:6.0f} s] {msg}", file=sys.stderr, flush=True)

    tmp = None
    try:
        if args.out_dir is None:
            tmp = tempfile.TemporaryDirectory(prefix="check_thesis_")
            root = Path(tmp.name)
        else:
            root = args.out_dir
            root.mkdir(parents=True, exist_ok=True)
        if "canyon" in cases:
            table_seed = 20201 if 20201 in seeds else seeds[0]      # Table 5.1 on the scenario's own seed
            for seed in seeds:
                label = f"canyon_artificial_s{seed}"
                c = run_scenario("urban_canyon_artificial", seed, ["lkf", "iekf"], root / label, args.epochs)
                runs[label] = c
                checks += checks_canyon_artificial(c["estimators"], label)
                rtf = _num(c["estimators"], "iekf", "realtime_factor")
                if rtf is not None:
                    canyon_rtf.append(rtf)
                if seed == table_seed:
                    c["table_5_1"] = table51_info(root / label)
                    checks += checks_table51(c["table_5_1"], label)
                log(f"done {label}")
        if "riegl" in cases:
            label = "canyon_riegl"
            c = run_scenario("urban_canyon_riegl", None, ["lkf", "iekf"], root / label, args.epochs)
            runs[label] = c
            checks += checks_canyon_riegl(c["estimators"], label)
            log(f"done {label}")
        if "constraint" in cases:
            for scen in ("urban_canyon_artificial_constraint", "urban_canyon_riegl_constraint"):
                if not (REPO / "scenarios" / f"{scen}.toml").is_file():
                    continue
                label = scen.replace("urban_", "")
                c = run_scenario(scen, None, ["iekf"], root / label, args.epochs, without_constraints=True)
                runs[label] = c
                checks += checks_constraint(c["estimators"], c["without_constraint"]["estimators"],
                                            c["constraint_facades"], label)
                log(f"done {label}")
        if "courtyard" in cases:
            label = "courtyard"
            c = run_scenario("inner_courtyard", None, ["iekf"], root / label, args.epochs)
            runs[label] = c
            expected = c["platform_epochs"] if args.epochs is None else min(args.epochs, c["platform_epochs"])
            c["sigma_stats"] = courtyard_sigmas(root / label)
            c["thesis_sigmas"] = THESIS_SIGMAS
            checks += checks_courtyard(c["estimators"], expected, c["sigma_stats"], label)
            c["table_5_1"] = table51_info(root / label)
            checks += checks_table51(c["table_5_1"], label)
            courtyard_rtf = _num(c["estimators"], "iekf", "realtime_factor")
            log(f"done {label}")
        checks += checks_speed(canyon_rtf, courtyard_rtf)
    except GeorefError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    finally:
        if tmp is not None:
            tmp.cleanup()
    from georef_fg.pipeline import git_revision, versions

    # checks are ordered by their number (check 4 and 6 collect from several runs)
    checks.sort(key=lambda c: c["id"])
    judged = [c for c in checks if c["pass"] is not None]
    result = {"cases": cases, "seeds": seeds, "epochs": args.epochs, "runs": runs, "checks": checks,
              "all_pass": bool(judged) and all(c["pass"] for c in judged),
              "criteria": {"iekf_lkf_ratio_east_up": IEKF_LKF_RATIO_EAST_UP, "plane_offset_m": PLANE_OFFSET_M,
                           "plane_angle_deg": PLANE_ANGLE_DEG, "courtyard_truth_rmse_m": COURTYARD_TRUTH_RMSE_M,
                           "speed_canyon": SPEED_CANYON, "speed_courtyard": SPEED_COURTYARD},
              "loadavg_start": load0, "loadavg_end": _load(), "wall_s": time.perf_counter() - t_start,
              "git_revision": git_revision(), "versions": versions()}
    print(format_table(checks))
    print(f"load average (1/5/15 min) start {load0}, end {result['loadavg_end']}; wall {result['wall_s']:.0f} s")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2, default=str) + "\n")
        print(f"JSON written to {args.json}")
    return 0 if result["all_pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
