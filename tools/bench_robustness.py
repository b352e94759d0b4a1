#!/usr/bin/env python
"""Robustness bench (issue 8, Must-show 1 and 2): urban canyon (artificial pose), clean vs faulted.

    .venv/bin/python tools/bench_robustness.py [--epochs 1500 | 0 = all 2482] [--estimators smoother,iekf,isam2] \
        [--seeds 20201,1,2] [--datasets faulted_facade,faulted,oracle,burst] [--settings non-robust,robust] \
        [--out results/rb_x] [--json results/bench_robustness.json]

--seeds re-simulates every dataset with each simulation seed (world, clutter panels, noise and pose information
all change; the scenario files' own seed is 20201); the table has one block per seed. --datasets / --settings
select a subset (the clean dataset is always run: it is what the rises are relative to).

Datasets (simulated once, cached in results/.cache; same seed, world, trajectory and scans):
  clean          scenarios/urban_canyon_artificial.toml
  fault          scenarios/faults/urban_canyon_artificial_clutter_moved.toml: 20 % of ALL points are clutter
                 (objects 0.2-1 m in front of the walls that occlude them, georef_fg/sim/faults.py
                 ClutterObjects; ~44 % of the wall area) + facade UC_W00_wall0 moved by 0.5 m in the model
  oracle         the fault dataset with its clutter points removed (derived here, `without_clutter`): the
                 information a perfect clutter filter would keep; its rise is what the lost wall points cost
  fault-wall     scenarios/faults/urban_canyon_artificial_clutter_facade_moved.toml: 20 % of the WALL points are
                 clutter (20 % of the wall area; ~12 % of all points) + the same moved facade
  oracle-wall    (--datasets oracle_facade, not run by default) the fault-wall dataset with its clutter points
                 removed (the moved facade kept)
  burst          scenarios/faults/urban_canyon_artificial_pose_burst.toml (pose information +100 m east, 10-11 s)
Each dataset is run with these settings of the scenario's estimation config (--settings; default the first three):
  non-robust  as in the scenario file;
  kernels     graph.robust_kernel = --kernel on the point factors (per facade group), graph.robust_pose_prior
              = true, iekf.innovation_gate_k = --gate-k;
  robust      kernels + the robust gates of the assignment (assignment.occluder_test = true,
              assignment.facade_consensus = true, assignment.temporal_test = true: the smoother's temporal
              facade test; georef_fg/objectspace/robust_gates.py);
  robust-epoch  robust without the temporal facade test (the per-epoch gates only; not run by default);
  robust-gated  robust + the innovation gate in the incremental graph loops, graph.innovation_gate_k = --gate-k
              (the iSAM2 filter then makes the IEKF's gate decisions; georef_fg/estimators/innovation_gate.py;
              the smoother starts from that filter pass; not run by default);
  model-planes  non-robust + the model facades as plane variables / states, graph. and
              iekf.model_plane_sigma_m = 0.03 (docs/decisions.md #31; not run by default);
  robust-model-planes  robust + the same (scenarios/settings/robust.toml + model_planes.toml; not run by
              default).
Printed per estimator and setting: 3-D RMSE (laser tracker reference) of the clean run and of every faulted
dataset with its rise over the clean run of the same setting (%), and the maximum 3-D position deviation of the
burst run from the clean run (cm, over all epochs, so during and after the burst; the burst epochs must be
within --epochs); the clutter shares actually written. JSON with all numbers.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SCENARIOS = {"clean": REPO / "scenarios" / "urban_canyon_artificial.toml",
             "faulted": REPO / "scenarios" / "faults" / "urban_canyon_artificial_clutter_moved.toml",
             "faulted_facade": REPO / "scenarios" / "faults" / "urban_canyon_artificial_clutter_facade_moved.toml",
             "burst": REPO / "scenarios" / "faults" / "urban_canyon_artificial_pose_burst.toml"}
#: graph.model_plane_sigma_m of the model-planes settings (scenarios/settings/model_planes.toml)
MODEL_PLANE_SIGMA_M = 0.03
#: faulted datasets of the table: (dataset key, column label)
FAULTED = (("faulted", "fault"), ("oracle", "oracle"), ("faulted_facade", "fault-wall"),
           ("oracle_facade", "oracle-wall"))


def robust_config(cfg, gate_k: float, kernel: str, gates: bool = True, temporal: bool = True,
                  graph_gate: bool = False, pose_gate: str = "components", model_planes_m: float | None = None):
    """The "kernels" (gates=False), "robust", "robust-epoch" (temporal=False), "robust-gated" (graph_gate=True)
    or "robust-model-planes" (model_planes_m) settings of the module docstring; pose_gate: the innovation
    gate's pose rule (iekf and graph)."""
    graph = cfg.graph.model_copy(update={"robust_kernel": kernel, "robust_pose_prior": True,
                                         "innovation_gate_k": gate_k if graph_gate else None,
                                         "pose_gate": pose_gate, "model_plane_sigma_m": model_planes_m})
    iekf = cfg.iekf.model_copy(update={"innovation_gate_k": gate_k, "pose_gate": pose_gate,
                                       "model_plane_sigma_m": model_planes_m})
    upd = {"graph": graph, "iekf": iekf}
    if gates:
        upd["assignment"] = cfg.assignment.model_copy(update={"occluder_test": True, "facade_consensus": True,
                                                              "temporal_test": temporal})
    return cfg.model_copy(update=upd)


def without_clutter(faulted, clean):
    """The faulted dataset with its clutter points removed (the "oracle": what a perfect clutter filter keeps).

    Clutter objects replace occluded points in place (same count and order per epoch as the clean scan of the same
    seed, only the range differs), so a point is clutter where its range differs from the clean one by > 1 mm.
    Returns None for another clutter model (point counts differ)."""
    import dataclasses

    import numpy as np

    if ((faulted.metadata or {}).get("faults") or {}).get("clutter_kind") != "objects":
        return None
    inner = faulted.iter_epochs

    def iter_epochs(epochs=None, **kw):
        for a, b in zip(inner(epochs, **kw), clean.iter_epochs(epochs, **kw)):
            if a.points_s.shape != b.points_s.shape or not np.array_equal(a.scanner_id, b.scanner_id):
                raise ValueError(f"epoch {a.index}: the faulted and clean scans differ in points")
            keep = np.abs(np.linalg.norm(a.points_s, axis=1) - np.linalg.norm(b.points_s, axis=1)) <= 1e-3
            yield dataclasses.replace(a, points_s=a.points_s[keep], scanner_id=a.scanner_id[keep],
                                      gps_time=None if a.gps_time is None else a.gps_time[keep])

    out = dataclasses.replace(faulted)
    out.iter_epochs = iter_epochs
    return out


def bench(estimators: list[str], epochs: int | None, gate_k: float, kernel: str, out_root: Path,
          seeds: list[int] | None = None, datasets: list[str] | None = None,
          setting_names: list[str] | None = None, pose_gate: str = "components") -> dict:
    """All runs; seeds None: each scenario's own seed (20201); datasets / setting_names None: all."""
    import numpy as np

    from georef_fg.io.dataset import load_dataset
    from georef_fg.pipeline import git_revision, run, simulate_cached
    from georef_fg.sim.config import load_scenario

    wanted = set(datasets or ("clean", "faulted", "oracle", "faulted_facade", "burst"))
    wanted.add("clean")
    if "oracle" in wanted:
        wanted.add("faulted")
    if "oracle_facade" in wanted:
        wanted.add("faulted_facade")
    sc0 = load_scenario(SCENARIOS["clean"])
    seeds = list(seeds) if seeds else [sc0.seed]
    all_settings = {"non-robust": sc0.estimation,
                    "kernels": robust_config(sc0.estimation, gate_k, kernel, gates=False, pose_gate=pose_gate),
                    "robust": robust_config(sc0.estimation, gate_k, kernel, pose_gate=pose_gate),
                    "robust-epoch": robust_config(sc0.estimation, gate_k, kernel, temporal=False,
                                                  pose_gate=pose_gate),
                    "robust-gated": robust_config(sc0.estimation, gate_k, kernel, graph_gate=True,
                                                  pose_gate=pose_gate),
                    "model-planes": sc0.estimation.model_copy(update={
                        "graph": sc0.estimation.graph.model_copy(update={"model_plane_sigma_m": MODEL_PLANE_SIGMA_M}),
                        "iekf": sc0.estimation.iekf.model_copy(update={"model_plane_sigma_m": MODEL_PLANE_SIGMA_M})}),
                    "robust-model-planes": robust_config(sc0.estimation, gate_k, kernel, pose_gate=pose_gate,
                                                         model_planes_m=MODEL_PLANE_SIGMA_M)}
    optional = ("robust-epoch", "robust-gated", "model-planes", "robust-model-planes")
    settings = {k: v for k, v in all_settings.items()
                if (setting_names is None and k not in optional)
                or (setting_names and k in setting_names)}
    clutter: dict = {}
    runs: dict = {}
    positions: dict = {}
    for seed in seeds:
        datasets_s = {}
        for ds_name, scen in SCENARIOS.items():
            if ds_name not in wanted:
                continue
            sc = load_scenario(scen)
            ds_path = simulate_cached(scen, REPO / "results" / ".cache", epochs=epochs, seed=seed, progress=False)
            dataset = load_dataset(ds_path, epochs=epochs)
            fm = (dataset.metadata or {}).get("faults") or {}
            if fm.get("clutter_share"):
                clutter[f"{ds_name}/{seed}"] = {k: fm.get(k) for k in (
                    "clutter_kind", "clutter_share", "clutter_share_of", "clutter_share_written",
                    "clutter_coverage")}
            datasets_s[ds_name] = (dataset, ds_path, sc, scen)
            for fk, ok in (("faulted", "oracle"), ("faulted_facade", "oracle_facade")):
                if ds_name == fk and ok in wanted:
                    oracle = without_clutter(dataset, datasets_s["clean"][0])
                    if oracle is not None:
                        datasets_s[ok] = (oracle, ds_path, sc, scen)
        for ds_name, (dataset, ds_path, sc, scen) in datasets_s.items():
            if datasets and ds_name not in datasets and ds_name != "clean":
                continue
            for st_name, cfg in settings.items():
                t0 = time.perf_counter()
                res = run(dataset, cfg, estimators, out_root / f"s{seed}-{ds_name}-{st_name}", epochs=epochs,
                          progress=False, dataset_path=ds_path, seed=seed, source=scen)
                for name in estimators:
                    e = res.summary["estimators"].get(name, {})
                    runs[(seed, ds_name, st_name, name)] = {
                        "rmse_3d_m": (e.get("rmse_m") or {}).get("3d"), "rmse_m": e.get("rmse_m"),
                        "runtime_s": e.get("runtime_s"), "error": e.get("error"),
                        "mean_assigned_points": e.get("mean_assigned_points")}
                    if name in res.results:
                        positions[(seed, ds_name, st_name, name)] = (res.results[name].times_s,
                                                                     res.results[name].positions)
                print(f"seed {seed} {ds_name}/{st_name}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    burst = load_scenario(SCENARIOS["burst"]).simulation.faults
    table = []
    for seed in seeds:
        for st_name in settings:
            for name in estimators:
                c = runs.get((seed, "clean", st_name, name))
                if c is None:
                    continue
                row = {"seed": seed, "estimator": name, "setting": st_name, "rmse_clean_m": c["rmse_3d_m"],
                       "burst_max_dev_m": None, "burst_max_dev_after_start_m": None}
                for key, _ in FAULTED:
                    f = runs.get((seed, key, st_name, name), {}).get("rmse_3d_m")
                    row[f"rmse_{key}_m"] = f
                    row[f"rise_{key}_percent"] = (100.0 * (f / c["rmse_3d_m"] - 1.0)
                                                  if c["rmse_3d_m"] and f is not None else None)
                pc = positions.get((seed, "clean", st_name, name))
                pb = positions.get((seed, "burst", st_name, name))
                if pc is not None and pb is not None and pc[1].shape == pb[1].shape:
                    dev = np.linalg.norm(pb[1] - pc[1], axis=1)
                    row["burst_max_dev_m"] = float(dev.max())
                    after = pc[0] >= burst.pose_outlier_start_s
                    row["burst_max_dev_after_start_m"] = float(dev[after].max()) if after.any() else None
                table.append(row)
    return {"epochs": epochs, "estimators": estimators, "gate_k": gate_k, "robust_kernel": kernel,
            "pose_gate": pose_gate,
            "seeds": seeds, "clutter": clutter,
            "git_revision": git_revision(), "scenarios": {k: str(v) for k, v in SCENARIOS.items()},
            "burst": burst.model_dump(mode="json"),
            "runs": [{"seed": k[0], "dataset": k[1], "setting": k[2], "estimator": k[3], **v}
                     for k, v in runs.items()],
            "table": table}


def format_table(result: dict) -> str:
    def f(v, fmt):
        return format(v, fmt) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"

    def cm(v):
        return f(None if v is None else 100 * v, ".2f")

    head = f"{'seed':<7}{'estimator':<10}{'setting':<14}{'clean cm':>9}"
    for _, label in FAULTED:
        head += f"{label + ' cm':>16}{'rise %':>9}"
    head += f"{'burst max dev cm':>18}"
    lines = [f"urban canyon (artificial pose), epochs {result['epochs'] or 'all'}; burst = "
             f"{result['burst']['pose_outlier_m']} m for {result['burst']['pose_outlier_duration_s']} s at "
             f"{result['burst']['pose_outlier_start_s']} s"]
    names = {"faulted": "fault", "faulted_facade": "fault-wall"}
    for key_seed, cl in (result.get("clutter") or {}).items():
        key, seed = key_seed.split("/")
        share = cl.get("clutter_share_written")
        lines.append(f"  {names.get(key, key)} seed {seed}: {Path(result['scenarios'][key]).name}, clutter "
                     f"{cl.get('clutter_kind')} {cl.get('clutter_share')} of {cl.get('clutter_share_of')} -> "
                     f"{'-' if share is None else format(100 * share, '.1f')} % of all points written, "
                     f"wall coverage {f(cl.get('clutter_coverage'), '.3f')}; + facade UC_W00_wall0 moved 0.5 m")
    lines.append("  oracle: the fault dataset with its clutter points removed (the information a perfect clutter "
                 "filter keeps)")
    lines += [head, "-" * len(head)]
    for r in result["table"]:
        line = f"{r['seed']:<7}{r['estimator']:<10}{r['setting']:<14}{cm(r['rmse_clean_m']):>9}"
        for key, _ in FAULTED:
            line += f"{cm(r.get(f'rmse_{key}_m')):>16}{f(r.get(f'rise_{key}_percent'), '+.1f'):>9}"
        line += f"{cm(r['burst_max_dev_m']):>18}"
        lines.append(line)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--epochs", type=int, default=1500,
                    help="epochs per run (burst at 10-11 s needs > 1100; 0: all 2482)")
    ap.add_argument("--seeds", default="", help="comma-separated simulation seeds (default: the scenarios' 20201)")
    ap.add_argument("--datasets", default="",
                    help="comma-separated subset of clean,faulted,oracle,faulted_facade,oracle_facade,burst "
                         "(default: all but oracle_facade)")
    ap.add_argument("--settings", default="",
                    help="comma-separated subset of non-robust,kernels,robust,robust-epoch,robust-gated "
                         "(default: the first 3)")
    ap.add_argument("--estimators", default="smoother,iekf,isam2")
    ap.add_argument("--gate-k", type=float, default=3.0, help="innovation gate k (IEKF; graph loops with robust-gated)")
    ap.add_argument("--kernel", default="huber", choices=("huber", "cauchy"))
    ap.add_argument("--pose-gate", default="components", choices=("components", "chi2"),
                    help="the innovation gate's pose-information rule (iekf.pose_gate, graph.pose_gate)")
    ap.add_argument("--faulted", type=Path, default=None, help="another scenario for 'fault' (default: above)")
    ap.add_argument("--json", type=Path, default=REPO / "results" / "bench_robustness.json")
    ap.add_argument("--out", type=Path, default=None, help="results directories (default: a temporary folder)")
    a = ap.parse_args(argv)
    ests = [e.strip() for e in a.estimators.split(",") if e.strip()]
    if a.faulted is not None:
        SCENARIOS["faulted"] = a.faulted.resolve()
    kw = {"seeds": [int(v) for v in a.seeds.split(",") if v.strip()] or None,
          "datasets": [v.strip() for v in a.datasets.split(",") if v.strip()] or None,
          "setting_names": [v.strip() for v in a.settings.split(",") if v.strip()] or None,
          "pose_gate": a.pose_gate}
    epochs = a.epochs or None
    if a.out is None:
        with tempfile.TemporaryDirectory(prefix="bench_robustness_") as tmp:
            result = bench(ests, epochs, a.gate_k, a.kernel, Path(tmp), **kw)
    else:
        result = bench(ests, epochs, a.gate_k, a.kernel, a.out, **kw)
    text = format_table(result)
    print(text)
    result["table_text"] = text
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(result, indent=2) + "\n")
    print(f"JSON: {a.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
