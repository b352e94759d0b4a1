#!/usr/bin/env python
"""The fixed-lag smoother on the urban canyon and on the 10x longer one: per-epoch time and memory (issue 5).

    flock /tmp/georef_heavy.lock /usr/bin/time -v .venv/bin/python tools/bench_fixed_lag_long.py \
        [--normal scenarios/urban_canyon_artificial.toml] [--long scenarios/urban_canyon_artificial_long.toml] \
        [--long-epochs N] [--rss-every 100] [--json tools/bench_fixed_lag_long.json]

Both scenarios run in the same process, the normal canyon first. Each is simulated once (simulate_cached,
results/.cache; the simulator streams to the scan files) and its epochs are STREAMED from the scan files into
FixedLagSmoother.run (StreamedEpochs: read, calibrate, voxel-subsample and the pose information epoch by epoch,
exactly as pipeline.prepare_epochs does for all epochs at once): the process never holds more than one epoch's
scans, so its memory is the smoother's (the normal pipeline keeps every raw epoch: ~4 GB for 24 820 epochs).

Measured per epoch: the smoother's time (between two progress calls, minus the time the stream took to produce
that epoch: assignment, factors, iSAM2 update, marginalisation, covariance, the output); every --rss-every
epochs the process RSS (/proc/self/statm) and the iSAM2's size (variables, factor slots, Bayes-tree nonzeros).
Printed: per-epoch time median / p10 / p90 / p99 / mean (ms) per scenario and the long / normal ratio of the
medians (issue 5: within 1.5x), the RSS trend over the run (least-squares slope after the first 10 % of the
epochs, MB per 1000 epochs, and the change from 10 % to the end), the peak RSS (ru_maxrss, of the whole
process: with `/usr/bin/time -v` the same number appears as "Maximum resident set size"), and the RMSE
against the laser-tracker reference (cm) as a check that the long run does not drift.
The JSON (--json) has every number plus the RSS samples and the per-epoch time histogram.

    .venv/bin/python tools/bench_fixed_lag_long.py --compare-constraint UC_W00_wall0 [--repeats 3] [--json F]

instead times the fixed-lag smoother on the normal canyon's epochs (prepared once, in memory) without and with
that constraint facade (as the filter-vs-smoother study's two variants), alternating, --repeats times each, in
one process: median runtimes and their ratio (the study needs the constrained run within ~2x).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path
from typing import Iterator

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from georef_fg.errors import GeorefError  # noqa: E402

_PAGE_MB = os.sysconf("SC_PAGE_SIZE") / 2**20


def rss_mb() -> float:
    """The process's resident set size now (MB)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE_MB


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class StreamedEpochs:
    """The epoch stream of pipeline.prepare_epochs_with_stats, produced one epoch at a time from the scan files.

    A sequence for the estimators (len(), iteration); `produce_s[k]` is the time the stream took for epoch k
    (reading, calibration, subsampling), so a consumer can subtract it from its own per-epoch time.
    """

    def __init__(self, dataset, cfg, epochs: int | None = None) -> None:
        from georef_fg.config import deg
        from georef_fg.pipeline import _pose_track_at

        self.ds, self.cfg = dataset, cfg
        n_all = len(dataset.epoch_times_s)
        self.K = n_all if epochs is None else min(int(epochs), n_all)
        self.times = np.asarray(dataset.epoch_times_s[:self.K], float)
        self.pose_t = self.pose_th = None
        if cfg.use_pose_information and getattr(dataset, "pose_info", None) is not None and self.K:
            self.pose_t, self.pose_th = _pose_track_at(dataset.pose_info, self.times)
        self.sigmas = (cfg.measurement.sigma_position_m, deg(cfg.measurement.sigma_orientation_deg))
        self.produce_s = np.zeros(self.K)

    def __len__(self) -> int:
        return self.K

    def __iter__(self) -> Iterator:
        from georef_fg.estimators.base import Epoch, PoseObservation
        from georef_fg.objectspace.subsample import voxel_subsample
        from georef_fg.pipeline import calibrate_points

        voxel = self.cfg.assignment.voxel_size_m
        raw = self.ds.iter_epochs(self.K)
        for k in range(self.K):
            t0 = time.perf_counter()
            r = next(raw)
            pts_s = np.asarray(r.points_s, float).reshape(-1, 3)
            sid = np.asarray(r.scanner_id).reshape(-1)
            finite = np.all(np.isfinite(pts_s), axis=1)
            pts_s, sid = pts_s[finite], sid[finite]
            pts_b = calibrate_points(pts_s, sid, self.ds.scanners)
            if pts_b.shape[0]:
                idx = voxel_subsample(pts_b, voxel, sid)
                pts_b, sid = pts_b[idx], sid[idx]
            obs = None
            if self.pose_t is not None:
                obs = PoseObservation(t=self.pose_t[k].copy(), theta=self.pose_th[k].copy(),
                                      sigma_position_m=self.sigmas[0], sigma_orientation_rad=self.sigmas[1])
            ep = Epoch(index=int(r.index), time_s=float(r.time_s), points_b=pts_b, scanner_id=sid, pose_obs=obs)
            self.produce_s[k] = time.perf_counter() - t0
            yield ep
        raw.close()


def deep_size(obj, seen: set | None = None) -> int:
    """Bytes of an object graph (containers, dataclasses, numpy arrays), each object counted once."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    n = sys.getsizeof(obj)
    if isinstance(obj, np.ndarray):
        return n if obj.base is None else n + deep_size(obj.base, seen)
    if isinstance(obj, dict):
        return n + sum(deep_size(k, seen) + deep_size(v, seen) for k, v in obj.items())
    if isinstance(obj, (list, tuple, set, frozenset)):
        return n + sum(deep_size(x, seen) for x in obj)
    if hasattr(obj, "__dict__"):
        return n + deep_size(vars(obj), seen)
    return n


def _isam_size(backend) -> tuple[int, int, int] | None:
    isam = getattr(backend, "isam", None)
    if isam is None:
        return None
    return int(isam.getLinearizationPoint().size()), int(isam.getFactorsUnsafe().size()), int(isam.treeNnz())


def bench_one(scenario: Path, epochs: int | None, rss_every: int) -> dict:
    """Simulate (cached), stream, run the fixed-lag smoother; per-epoch times, RSS samples, RMSE."""
    from georef_fg.estimators import fixed_lag
    from georef_fg.estimators.fixed_lag import FixedLagSmoother
    from georef_fg.estimators.graph import incremental as inc
    from georef_fg.evaluation.metrics import evaluate_estimate
    from georef_fg.evaluation.reference import Reference, Truth
    from georef_fg.io.dataset import load_dataset
    from georef_fg.pipeline import get_assigner, make_context, simulate_cached
    from georef_fg.sim.config import load_scenario

    sc = load_scenario(scenario)
    t0 = time.perf_counter()
    ds_path = simulate_cached(scenario, REPO / "results" / ".cache", epochs=epochs, progress=False)
    simulate_s = time.perf_counter() - t0
    ds = load_dataset(ds_path, epochs=epochs)
    cfg = sc.estimation
    stream = StreamedEpochs(ds, cfg, epochs)
    K = len(stream)
    dt = (1.0 / ds.rate_hz) if ds.rate_hz else float(np.median(np.diff(stream.times)))   # = epoch_interval
    ctx = make_context(ds, cfg, get_assigner(ds, cfg), dt)

    holder: dict = {}
    orig_make = inc.make_backend

    def make_backend(*a, **kw):                       # keep a handle on the backend for its size
        be = orig_make(*a, **kw)
        holder["be"] = be
        return be

    stamps = np.zeros(K + 1)
    samples: list[tuple[int, float, float, tuple | None]] = []
    n = [0]

    def progress(m: int) -> None:
        n[0] += m
        k = n[0]
        stamps[k] = time.perf_counter()
        if k % rss_every == 0 or k == K:
            samples.append((k, stamps[k] - stamps[0], rss_mb(), _isam_size(holder.get("be"))))

    orig_run = fixed_lag.run_incremental

    def run_incremental(*a, **kw):                    # keep the loop's outputs for their size
        r = orig_run(*a, **kw)
        holder["run"] = r
        return r

    rss_before = rss_mb()
    inc.make_backend, fixed_lag.run_incremental = make_backend, run_incremental
    try:
        stamps[0] = time.perf_counter()
        res = FixedLagSmoother().run(stream, ctx, progress)
    finally:
        inc.make_backend, fixed_lag.run_incremental = orig_make, orig_run
    wall = time.perf_counter() - stamps[0]
    done = n[0]
    per_epoch = np.diff(stamps[:done + 1]) - stream.produce_s[:done]
    ms = per_epoch * 1e3
    ks = np.array([s[0] for s in samples], float)
    rss = np.array([s[2] for s in samples], float)
    late = ks >= 0.1 * K
    slope = float(np.polyfit(ks[late], rss[late], 1)[0] * 1000.0) if late.sum() >= 3 else None
    growth = float(rss[late][-1] - rss[late][0]) if late.any() else None
    metrics = evaluate_estimate(res.times_s, res.positions, res.euler_rad, res.covariances,
                                Reference.from_track(ds.reference) if ds.reference is not None else None,
                                Truth.from_track(ds.truth) if ds.truth is not None else None,
                                to_project=ds.frame.to_project)
    sizes = [s[3] for s in samples if s[3] is not None]
    tenths = []                                       # 3-D RMSE against the reference per tenth (a drift shows)
    if ds.reference is not None:
        for idx in np.array_split(np.arange(len(res.times_s)), 10):
            m = evaluate_estimate(res.times_s[idx], res.positions[idx], res.euler_rad[idx], None,
                                  Reference.from_track(ds.reference), None, to_project=ds.frame.to_project)
            tenths.append(100 * m["rmse_m"]["3d"])
    r = holder.pop("run", None)
    # what the loop keeps per epoch for its output (records, filtered and leaving estimates, counters): the
    # part of the RSS that has to grow with the run
    out_bytes = (sum(deep_size(getattr(r, name), seen) for seen in [set()]
                     for name in ("records", "filtered", "leaving", "iterations")) if r is not None else None)
    return {
        "scenario": str(scenario), "dataset": str(ds_path), "epochs": K, "epochs_done": done,
        "complete": bool(res.complete), "error": res.diagnostics.get("error"),
        "simulate_or_cache_s": simulate_s, "wall_s": wall, "runtime_s": float(res.runtime_s),
        "stream_s": float(stream.produce_s[:done].sum()),
        "per_epoch_ms": {"median": float(np.median(ms)), "p10": float(np.percentile(ms, 10)),
                         "p90": float(np.percentile(ms, 90)), "p99": float(np.percentile(ms, 99)),
                         "mean": float(np.mean(ms)), "max": float(np.max(ms)),
                         # the median of each tenth of the run (a trend would show here)
                         "median_per_tenth": [float(np.median(c)) for c in np.array_split(ms, 10)]},
        "histogram_ms": dict(zip(("edges", "counts"), (lambda h: (h[1].tolist(), h[0].tolist()))(
            np.histogram(ms, bins=np.r_[0:20.5:0.5, np.inf])))),
        "rss_mb": {"before_run": rss_before, "at_10pct": float(rss[late][0]) if late.any() else None,
                   "end": float(rss[-1]) if rss.size else None, "slope_mb_per_1000_epochs": slope,
                   "growth_10pct_to_end_mb": growth, "peak_process_mb_so_far": peak_rss_mb(),
                   "loop_outputs_mb": out_bytes / 2**20 if out_bytes else None,
                   "loop_outputs_mb_per_1000_epochs": out_bytes / 2**20 / done * 1000 if out_bytes else None},
        "isam2_size": {"variables": sorted({s[0] for s in sizes}), "factor_slots_max": max(s[1] for s in sizes),
                       "factor_slots_last": sizes[-1][1], "tree_nnz_max": max(s[2] for s in sizes),
                       "tree_nnz_median": float(np.median([s[2] for s in sizes]))} if sizes else None,
        "rss_samples": [{"epoch": s[0], "t_s": s[1], "rss_mb": s[2], "isam2": s[3]} for s in samples],
        "rmse_cm": {a: 100 * v for a, v in (metrics.get("rmse_m") or {}).items()},
        "rmse_3d_cm_per_tenth": tenths,
        "truth_rmse_cm": {a: 100 * v for a, v in (metrics.get("truth_rmse_m") or {}).items()},
    }


def compare_constraint(scenario: Path, facade: str, repeats: int, epochs: int | None) -> dict:
    """Fixed-lag runtime without / with a constraint facade on the same epochs, alternating."""
    import statistics

    from georef_fg.estimators.fixed_lag import FixedLagSmoother
    from georef_fg.io.dataset import load_dataset
    from georef_fg.pipeline import epoch_interval, get_assigner, make_context, prepare_epochs, simulate_cached
    from georef_fg.sim.config import load_scenario

    sc = load_scenario(scenario)
    ds = load_dataset(simulate_cached(scenario, REPO / "results" / ".cache", epochs=epochs), epochs=epochs)
    base = sc.estimation
    con = base.model_copy(update={"constraints": base.constraints.model_copy(update={"facades": (facade,)})})
    eps = prepare_epochs(ds, base, epochs)
    dt = epoch_interval(ds, eps)
    ctxs = {"no_constraint": make_context(ds, base, get_assigner(ds, base), dt),
            "constraint": make_context(ds, con, get_assigner(ds, con), dt)}
    runs: dict[str, list] = {k: [] for k in ctxs}
    for r in range(repeats):
        for name, ctx in ctxs.items():
            res = FixedLagSmoother().run(eps, ctx)
            runs[name].append({"runtime_s": float(res.runtime_s), "complete": bool(res.complete),
                               "error": res.diagnostics.get("error")})
            print(f"repeat {r} {name}: {res.runtime_s:.2f} s", file=sys.stderr)
    med = {k: statistics.median(x["runtime_s"] for x in v) for k, v in runs.items()}
    return {"scenario": str(scenario), "facade": facade, "epochs": len(eps), "repeats": repeats, "runs": runs,
            "median_runtime_s": med, "ratio_constraint_over_no_constraint": med["constraint"] / med["no_constraint"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--normal", type=Path, default=REPO / "scenarios" / "urban_canyon_artificial.toml")
    ap.add_argument("--long", type=Path, default=REPO / "scenarios" / "urban_canyon_artificial_long.toml")
    ap.add_argument("--normal-epochs", type=int, default=None, help="first N epochs of the normal canyon")
    ap.add_argument("--long-epochs", type=int, default=None, help="first N epochs of the long canyon")
    ap.add_argument("--rss-every", type=int, default=100, help="RSS sample every N epochs")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--compare-constraint", metavar="FACADE", default=None,
                    help="instead: fixed-lag on the normal canyon without / with this constraint facade")
    ap.add_argument("--repeats", type=int, default=3, help="--compare-constraint: runs per variant")
    a = ap.parse_args(argv)
    from georef_fg.pipeline import git_revision, versions

    if a.compare_constraint:
        try:
            c = compare_constraint(a.normal, a.compare_constraint, a.repeats, a.normal_epochs)
        except GeorefError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        for name, t in c["median_runtime_s"].items():
            runs = ", ".join(f"{x['runtime_s']:.2f}" for x in c["runs"][name])
            print(f"fixed-lag {name:<14} median {t:6.2f} s  (runs {runs})")
        print(f"constraint / no constraint: {c['ratio_constraint_over_no_constraint']:.2f} "
              f"({c['epochs']} epochs, facade {c['facade']})")
        if a.json:
            a.json.write_text(json.dumps({"tool": "bench_fixed_lag_long --compare-constraint",
                                          "git_revision": git_revision(), "versions": versions(),
                                          "load_avg": os.getloadavg(), **c}, indent=1))
            print(f"wrote {a.json}")
        return 0

    try:
        rows = {"normal": bench_one(a.normal, a.normal_epochs, a.rss_every),
                "long": bench_one(a.long, a.long_epochs, a.rss_every)}
    except GeorefError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    n, lg = rows["normal"], rows["long"]
    ratio = lg["per_epoch_ms"]["median"] / n["per_epoch_ms"]["median"]
    ratio_mean = lg["per_epoch_ms"]["mean"] / n["per_epoch_ms"]["mean"]
    print(f"{'scenario':<36}{'epochs':>7}{'median':>8}{'p10':>7}{'p90':>7}{'p99':>7}{'mean':>7}  ms/epoch"
          f"{'RSS@10%':>9}{'end':>7}{'slope':>8} MB/1000ep{'  RMSE E/N/U/3D cm':>20}")
    for name, r in rows.items():
        p, m = r["per_epoch_ms"], r["rss_mb"]
        e = r["rmse_cm"]
        print(f"{Path(r['scenario']).stem:<36}{r['epochs_done']:>7}{p['median']:>8.2f}{p['p10']:>7.2f}"
              f"{p['p90']:>7.2f}{p['p99']:>7.2f}{p['mean']:>7.2f}          {m['at_10pct'] or 0:>9.0f}"
              f"{m['end'] or 0:>7.0f}{m['slope_mb_per_1000_epochs'] or 0:>8.2f}          "
              + " ".join(f"{e.get(x, float('nan')):.2f}" for x in ("east", "north", "up", "3d")))
    print(f"per-epoch time long / normal: median {ratio:.3f}, mean {ratio_mean:.3f} (issue 5: <= 1.5)")
    print(f"iSAM2 size (variables; max factor slots; max tree nnz): normal {n['isam2_size']['variables']}; "
          f"{n['isam2_size']['factor_slots_max']}; {n['isam2_size']['tree_nnz_max']}  |  long "
          f"{lg['isam2_size']['variables']}; {lg['isam2_size']['factor_slots_max']}; "
          f"{lg['isam2_size']['tree_nnz_max']}")
    for name, r in rows.items():
        m = r["rss_mb"]
        print(f"{name}: RSS {m['at_10pct']:.0f} MB at 10 % -> {m['end']:.0f} MB at the end "
              f"({m['growth_10pct_to_end_mb']:+.0f} MB, {m['slope_mb_per_1000_epochs']:.2f} MB/1000 epochs); the "
              f"loop's per-epoch outputs: {m['loop_outputs_mb']:.0f} MB ({m['loop_outputs_mb_per_1000_epochs']:.2f}"
              f" MB/1000 epochs)")
    for name, r in rows.items():
        print(f"{name}: 3-D RMSE per tenth of the run (cm): " + " ".join(f"{x:.2f}" for x in r["rmse_3d_cm_per_tenth"]))
    print(f"peak RSS of the process: {peak_rss_mb():.0f} MB")
    out = {"tool": "bench_fixed_lag_long", "git_revision": git_revision(), "versions": versions(),
           "ratio_median_long_over_normal": ratio, "ratio_mean_long_over_normal": ratio_mean,
           "peak_rss_mb": peak_rss_mb(), "load_avg": os.getloadavg(), **rows}
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
