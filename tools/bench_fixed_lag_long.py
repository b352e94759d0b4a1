#!/usr/bin/env python
"""The fixed-lag smoother on the urban canyon and on the 10x longer one: per-epoch time and memory (issue 5).

    flock /tmp/georef_heavy.lock /usr/bin/time -v .venv/bin/python tools/bench_fixed_lag_long.py \
        [--normal scenarios/urban_canyon_artificial.toml] [--long scenarios/urban_canyon_artificial_long.toml] \
        [--normal-dataset DIR] [--long-dataset DIR] [--long-epochs N] [--rss-every 100] [--tracemalloc] \
        [--json tools/bench_fixed_lag_long.json]

Both scenarios run in the same process, the normal canyon first. Each is simulated once (simulate_cached,
results/.cache; the simulator streams to the scan files) and its epochs are STREAMED from the scan files into
FixedLagSmoother.run (StreamedEpochs: read, calibrate, voxel-subsample and the pose information epoch by epoch,
exactly as pipeline.prepare_epochs does for all epochs at once): the process never holds more than one epoch's
scans, so its memory is the smoother's (the normal pipeline keeps every raw epoch: ~4 GB for 24 820 epochs).

Measured per epoch: the smoother's time (between two progress calls, minus the time the stream took to produce
that epoch: assignment, factors, iSAM2 update, marginalisation, covariance, the output); every --rss-every
epochs the process RSS (/proc/self/statm) and the iSAM2's size (variables, factor slots, Bayes-tree nonzeros).
At each tenth of the run also: the C heap in use (glibc mallinfo2 uordblks: numpy data, gtsam, large Python
objects; not pymalloc's arenas), the RSS after malloc_trim(0) (free heap pages returned: live memory, not
fragmentation) and, with --tracemalloc, the Python-traced memory (numpy data included; slows the run).
Printed: per-epoch time median / p10 / p90 / p99 / mean (ms) per scenario and the long / normal ratio of the
medians (issue 5: within 1.5x), the memory per tenth, the slopes (least squares, MB per 1000 epochs) over the
second half of the run, the change from 10 % to the end, the bytes the run stores for its outputs (the
per-epoch records and estimates, graph.builder.EpochRecords / PoseEstimates) and of the EstimationResult, the
peak RSS (ru_maxrss, of the whole process: with `/usr/bin/time -v` the same number appears as "Maximum resident
set size"), and the RMSE against the laser-tracker reference (cm) as a check that the long run does not drift.

"Memory flat" (issue 5) is judged as: the slope of the RSS after malloc_trim at the tenths of the second half
MINUS the stored outputs' bytes per epoch (the results are O(K) by definition) = the growth beyond the results;
flat if that excess is below FLAT_TOLERANCE_KB_PER_EPOCH (0.25 KB per epoch = 0.25 MB per 1000 epochs, ~6 MB
over the 24 820 epochs). The untrimmed RSS samples scatter by +-5 MB (the scan streams' read buffers, freed heap
pages), so their slope is printed too but not used; on the 2482-epoch canyon even the trimmed slope is only good
to a few tenths of a MB per 1000 epochs. The second-half slopes leave out the last epoch: there the scan streams
have ended and freed their read buffers (~30 MB, a drop, not the smoother's memory).
The JSON (--json) has every number plus the RSS samples and the per-epoch time histogram.

--normal-dataset / --long-dataset DIR use an existing dataset folder instead of simulating the scenario (the
scenario still gives the estimation settings).

    .venv/bin/python tools/bench_fixed_lag_long.py --compare-constraint UC_W00_wall0 [--repeats 3] [--json F]

instead times the fixed-lag smoother on the normal canyon's epochs (prepared once, in memory) without and with
that constraint facade (as the filter-vs-smoother study's two variants), alternating, --repeats times each, in
one process: median runtimes and their ratio (the study needs the constrained run within ~2x).
"""
from __future__ import annotations

import argparse
import ctypes
import json
import os
import resource
import sys
import time
import tracemalloc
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


#: growth beyond the stored outputs below which the memory counts as flat (KB per epoch = MB per 1000 epochs)
FLAT_TOLERANCE_KB_PER_EPOCH = 0.25


class _MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]


def _libc():
    try:
        lib = ctypes.CDLL("libc.so.6")
        lib.mallinfo2.restype = _MallInfo2
        lib.malloc_trim.argtypes = [ctypes.c_size_t]
        return lib
    except (OSError, AttributeError):          # not glibc (or glibc < 2.33): those numbers are left out
        return None


_LIBC = _libc()


def heap_in_use_mb() -> float | None:
    """glibc's allocated heap bytes (mallinfo2: uordblks + mmapped blocks), MB; None without glibc."""
    if _LIBC is None:
        return None
    m = _LIBC.mallinfo2()
    return (m.uordblks + m.hblkhd) / 2**20


def rss_trimmed_mb() -> float | None:
    """RSS after malloc_trim(0) (free heap pages given back to the system), MB; None without glibc."""
    if _LIBC is None:
        return None
    _LIBC.malloc_trim(0)
    return rss_mb()


def slope_per_1000(k: np.ndarray, y: np.ndarray) -> float | None:
    """Least-squares slope of y (MB) over the epochs k, in MB per 1000 epochs (None with < 3 points)."""
    ok = np.isfinite(y)
    return float(np.polyfit(k[ok], y[ok], 1)[0] * 1000.0) if ok.sum() >= 3 else None


def result_nbytes(res) -> int:
    """Bytes of an EstimationResult's per-epoch data (its arrays, the plane-id sets, array diagnostics)."""
    n = sum(getattr(res, f).nbytes for f in ("times_s", "positions", "euler_rad", "covariances", "n_points",
                                              "n_planes", "iterations"))
    ids = res.assigned_plane_ids
    n += ids.nbytes if hasattr(ids, "nbytes") else deep_size(ids)
    return n + sum(v.nbytes for v in res.diagnostics.values() if isinstance(v, np.ndarray))


def stored_outputs_nbytes(run) -> int:
    """Bytes the incremental loop holds for its outputs (records, filtered and leaving estimates, iterations,
    down-weighted counts): what has to grow with the epochs."""
    n = 0
    for name in ("records", "filtered", "leaving"):
        x = getattr(run, name)
        n += x.nbytes if hasattr(x, "nbytes") else deep_size(x)
    n += deep_size(run.iterations)
    dw = getattr(run, "downweighted", None)
    return n + (dw.nbytes if isinstance(dw, np.ndarray) else 0)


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


def bench_one(scenario: Path, epochs: int | None, rss_every: int, dataset: Path | None = None,
              trace: bool = False) -> dict:
    """Simulate (cached; or the given dataset folder), stream, run the fixed-lag smoother; per-epoch times,
    RSS samples, memory per tenth, stored-output bytes, RMSE."""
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
    ds_path = (Path(dataset) if dataset is not None
               else simulate_cached(scenario, REPO / "results" / ".cache", epochs=epochs, progress=False))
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
    tenth_at = {int(np.ceil(K * i / 10)): i for i in range(1, 11)} if K else {}
    tenths: list[dict] = []
    pause = np.zeros(K + 1)                            # time of the memory readings, not the smoother's
    n = [0]

    def progress(m: int) -> None:
        n[0] += m
        k = n[0]
        stamps[k] = time.perf_counter()
        if k % rss_every == 0 or k == K:
            samples.append((k, stamps[k] - stamps[0], rss_mb(), _isam_size(holder.get("be"))))
        if k in tenth_at:                              # (its time is taken off the next epoch's)
            tenths.append({"tenth": tenth_at[k], "epoch": k, "rss_mb": rss_mb(), "heap_in_use_mb": heap_in_use_mb(),
                           "rss_trimmed_mb": rss_trimmed_mb(),
                           "tracemalloc_mb": tracemalloc.get_traced_memory()[0] / 2**20 if trace else None})
            pause[k] = time.perf_counter() - stamps[k]

    orig_run = fixed_lag.run_incremental

    def run_incremental(*a, **kw):                    # keep the loop's outputs for their size
        r = orig_run(*a, **kw)
        holder["run"] = r
        return r

    rss_before = rss_mb()
    if trace:
        tracemalloc.start(1)
    inc.make_backend, fixed_lag.run_incremental = make_backend, run_incremental
    try:
        stamps[0] = time.perf_counter()
        res = FixedLagSmoother().run(stream, ctx, progress)
    finally:
        inc.make_backend, fixed_lag.run_incremental = orig_make, orig_run
        if trace:
            tracemalloc.stop()
    wall = time.perf_counter() - stamps[0]
    done = n[0]
    per_epoch = np.diff(stamps[:done + 1]) - stream.produce_s[:done] - pause[:done]
    ms = per_epoch * 1e3
    ks = np.array([s[0] for s in samples], float)
    rss = np.array([s[2] for s in samples], float)
    late = ks >= 0.1 * K
    half = (ks >= 0.5 * K) & (ks < K)                 # second half, without the last epoch's sample (docstring)
    slope = slope_per_1000(ks[late], rss[late])
    slope_half = slope_per_1000(ks[half], rss[half])
    growth = float(rss[late][-1] - rss[late][0]) if late.any() else None
    tk = np.array([x["epoch"] for x in tenths], float)
    t_half = (tk >= 0.5 * K) & (tk < K)

    def tenth_slope(key: str) -> float | None:
        y = np.array([np.nan if x[key] is None else x[key] for x in tenths], float)
        return slope_per_1000(tk[t_half], y[t_half]) if t_half.sum() >= 3 else None

    metrics = evaluate_estimate(res.times_s, res.positions, res.euler_rad, res.covariances,
                                Reference.from_track(ds.reference) if ds.reference is not None else None,
                                Truth.from_track(ds.truth) if ds.truth is not None else None,
                                to_project=ds.frame.to_project)
    sizes = [s[3] for s in samples if s[3] is not None]
    rmse_tenths = []                                  # 3-D RMSE against the reference per tenth (a drift shows)
    if ds.reference is not None:
        for idx in np.array_split(np.arange(len(res.times_s)), 10):
            m = evaluate_estimate(res.times_s[idx], res.positions[idx], res.euler_rad[idx], None,
                                  Reference.from_track(ds.reference), None, to_project=ds.frame.to_project)
            rmse_tenths.append(100 * m["rmse_m"]["3d"])
    r = holder.pop("run", None)
    out_bytes = stored_outputs_nbytes(r) if r is not None else None   # what the loop holds for its outputs
    res_bytes = result_nbytes(res)
    out_kb_per_epoch = out_bytes / 1024 / done if out_bytes and done else None
    out_mb_per_1000 = out_kb_per_epoch * 1000 / 1024 if out_kb_per_epoch is not None else None
    live = tenth_slope("rss_trimmed_mb")              # live memory (free heap pages returned); else the RSS
    live_src = "rss_trimmed_at_tenths" if live is not None else "rss_samples"
    live = slope_half if live is None else live
    excess = live - out_mb_per_1000 if live is not None and out_mb_per_1000 is not None else None
    excess_rss = slope_half - out_mb_per_1000 if slope_half is not None and out_mb_per_1000 is not None else None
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
                   "slope_second_half_mb_per_1000_epochs": slope_half,
                   "growth_10pct_to_end_mb": growth, "peak_process_mb_so_far": peak_rss_mb()},
        "memory_per_tenth": tenths,
        "memory_slopes_second_half_mb_per_1000_epochs": {
            "rss": slope_half, "rss_at_tenths": tenth_slope("rss_mb"), "rss_trimmed": tenth_slope("rss_trimmed_mb"),
            "heap_in_use": tenth_slope("heap_in_use_mb"), "tracemalloc": tenth_slope("tracemalloc_mb")},
        "stored_outputs": {"loop_outputs_mb": out_bytes / 2**20 if out_bytes else None,
                           "loop_outputs_kb_per_epoch": out_kb_per_epoch,
                           "result_mb": res_bytes / 2**20, "result_kb_per_epoch": res_bytes / 1024 / max(done, 1)},
        "flat": {"definition": "slope of the RSS after malloc_trim at the tenths of the second half (MB per 1000 "
                               "epochs) minus the loop's stored outputs per epoch (KB per epoch = MB per 1000 "
                               "epochs): the growth beyond the results",
                 "slope_used": live_src, "excess_mb_per_1000_epochs": excess,
                 "excess_untrimmed_rss_mb_per_1000_epochs": excess_rss,
                 "tolerance_mb_per_1000_epochs": FLAT_TOLERANCE_KB_PER_EPOCH,
                 "flat": bool(excess is not None and abs(excess) <= FLAT_TOLERANCE_KB_PER_EPOCH)},
        "isam2_size": {"variables": sorted({s[0] for s in sizes}), "factor_slots_max": max(s[1] for s in sizes),
                       "factor_slots_last": sizes[-1][1], "tree_nnz_max": max(s[2] for s in sizes),
                       "tree_nnz_median": float(np.median([s[2] for s in sizes]))} if sizes else None,
        "rss_samples": [{"epoch": s[0], "t_s": s[1], "rss_mb": s[2], "isam2": s[3]} for s in samples],
        "rmse_cm": {a: 100 * v for a, v in (metrics.get("rmse_m") or {}).items()},
        "rmse_3d_cm_per_tenth": rmse_tenths,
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
    ap.add_argument("--normal-dataset", type=Path, default=None,
                    help="an existing dataset folder for the normal canyon (instead of simulating --normal)")
    ap.add_argument("--long-dataset", type=Path, default=None,
                    help="an existing dataset folder for the long canyon (instead of simulating --long)")
    ap.add_argument("--tracemalloc", action="store_true",
                    help="also the Python-traced memory at each tenth (tracemalloc; slows the run)")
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
        rows = {"normal": bench_one(a.normal, a.normal_epochs, a.rss_every, a.normal_dataset, a.tracemalloc),
                "long": bench_one(a.long, a.long_epochs, a.rss_every, a.long_dataset, a.tracemalloc)}
    except GeorefError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    n, lg = rows["normal"], rows["long"]
    ratio = lg["per_epoch_ms"]["median"] / n["per_epoch_ms"]["median"]
    ratio_mean = lg["per_epoch_ms"]["mean"] / n["per_epoch_ms"]["mean"]
    f = lambda x, w=7, d=2: f"{x:>{w}.{d}f}" if x is not None else f"{'-':>{w}}"   # noqa: E731
    print(f"{'scenario':<36}{'epochs':>7}{'median':>8}{'p10':>7}{'p90':>7}{'p99':>7}{'mean':>7}  ms/epoch"
          f"{'RSS@10%':>9}{'end':>7}{'slope':>8} MB/1000ep (2nd half){'  RMSE E/N/U/3D cm':>20}")
    for name, r in rows.items():
        p, m = r["per_epoch_ms"], r["rss_mb"]
        e = r["rmse_cm"]
        print(f"{Path(r['scenario']).stem:<36}{r['epochs_done']:>7}{p['median']:>8.2f}{p['p10']:>7.2f}"
              f"{p['p90']:>7.2f}{p['p99']:>7.2f}{p['mean']:>7.2f}          {m['at_10pct'] or 0:>9.0f}"
              f"{m['end'] or 0:>7.0f}{f(m['slope_second_half_mb_per_1000_epochs'], 8)}                     "
              + " ".join(f"{e.get(x, float('nan')):.2f}" for x in ("east", "north", "up", "3d")))
    print(f"per-epoch time long / normal: median {ratio:.3f}, mean {ratio_mean:.3f} (issue 5: <= 1.5)")
    print(f"iSAM2 size (variables; max factor slots; max tree nnz): normal {n['isam2_size']['variables']}; "
          f"{n['isam2_size']['factor_slots_max']}; {n['isam2_size']['tree_nnz_max']}  |  long "
          f"{lg['isam2_size']['variables']}; {lg['isam2_size']['factor_slots_max']}; "
          f"{lg['isam2_size']['tree_nnz_max']}")
    for name, r in rows.items():
        print(f"{name}: memory per tenth of the run (MB): epoch / RSS / RSS after malloc_trim / C heap in use"
              + (" / tracemalloc" if a.tracemalloc else ""))
        for x in r["memory_per_tenth"]:
            print(f"  {x['tenth'] * 10:>4d} % {x['epoch']:>7d}{f(x['rss_mb'], 9, 1)}{f(x['rss_trimmed_mb'], 9, 1)}"
                  f"{f(x['heap_in_use_mb'], 9, 1)}" + (f"{f(x['tracemalloc_mb'], 9, 1)}" if a.tracemalloc else ""))
        sl, so, fl = r["memory_slopes_second_half_mb_per_1000_epochs"], r["stored_outputs"], r["flat"]
        m = r["rss_mb"]
        print(f"{name}: slopes over the second half (MB per 1000 epochs): RSS {f(sl['rss'], 0)}, at the tenths "
              f"{f(sl['rss_at_tenths'], 0)}, after malloc_trim {f(sl['rss_trimmed'], 0)}, C heap in use "
              f"{f(sl['heap_in_use'], 0)}" + (f", tracemalloc {f(sl['tracemalloc'], 0)}" if a.tracemalloc else "")
              + f"; RSS {m['at_10pct']:.0f} MB at 10 % -> {m['end']:.0f} MB at the end "
              f"({m['growth_10pct_to_end_mb']:+.0f} MB)")
        print(f"{name}: stored outputs {f(so['loop_outputs_mb'], 0, 1)} MB ({f(so['loop_outputs_kb_per_epoch'], 0, 3)}"
              f" KB per epoch); the EstimationResult {so['result_mb']:.1f} MB ({so['result_kb_per_epoch']:.3f} KB "
              f"per epoch)")
        print(f"{name}: memory flat = slope of the RSS after malloc_trim - stored outputs per epoch = "
              f"{f(fl['excess_mb_per_1000_epochs'], 0)} MB per 1000 epochs beyond the results (tolerance "
              f"{fl['tolerance_mb_per_1000_epochs']}): {'FLAT' if fl['flat'] else 'NOT FLAT'}  (with the untrimmed "
              f"RSS samples: {f(fl['excess_untrimmed_rss_mb_per_1000_epochs'], 0)})")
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
