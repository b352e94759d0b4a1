"""The run pipeline: dataset -> epochs -> estimators -> results directory -> evaluation.

`run()` reads as its list of steps; each step is a small function usable on its own (from Python or a
notebook). `run_from_cli()` adds what only the command line needs: simulating a scenario file first (cached),
the summary table on stdout and the HTML report.

Frames and units: epochs carry body-frame points (m); estimates are in the world frame (local ENU, m, rad);
the results directory holds project-CRS coordinates (georef_fg.io.results).
"""
from __future__ import annotations

import hashlib
import importlib.metadata
import json
import logging
import math
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

import georef_fg
from georef_fg.checkpoint import (MANIFEST_SUFFIX, EpochCheckpoint, code_digest, epoch_digest, files_digest,
                                  open_checkpoint, remove_stale_temporaries)
from georef_fg.config import EstimationConfig, deg, load_estimation_config
from georef_fg.errors import ConfigError, DataError, EstimationError, GeorefError
from georef_fg.estimators.base import (Assigner, Epoch, EstimationContext, EstimationResult, Estimator,
                                       InitialState, PoseObservation, assign_with_cap)
from georef_fg.estimators.registry import ESTIMATORS, get_estimator
from georef_fg.io import results as rio

log = logging.getLogger(__name__)

#: Name of the pseudo-estimator that is the pose information itself (GNSS/IMU), evaluated like the filters.
POSE_NAME = "pose"
SMOOTHED_SUFFIX = "-smoothed"
CHECKPOINT_DIR = ".checkpoints"


@dataclass(frozen=True)
class PreprocessStats:
    """What prepare_epochs did: epochs, points read / finite / kept per epoch (medians), dropped non-finite,
    wall time (s)."""

    epochs: int
    median_points_captured: float
    median_points_subsampled: float
    dropped_nonfinite: int
    preprocess_s: float


@dataclass(frozen=True)
class RunResult:
    """out_dir: the results directory; summary: the content of summary.json; results: estimator name ->
    EstimationResult of this run (estimators resumed from checkpoints are absent); failed: name -> error."""

    out_dir: Path
    summary: dict[str, Any]
    results: dict[str, EstimationResult] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------ progress
class _NullBar:
    """A progress bar that does nothing (null object instead of `if progress:` everywhere)."""

    n = 0

    def update(self, n: int = 1) -> None:
        self.n += n

    def close(self) -> None:
        pass


@contextmanager
def _progress_bar(enabled: bool, total: int, desc: str) -> Iterator[Any]:
    if enabled:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=desc, unit="epoch", file=sys.stderr, leave=False, dynamic_ncols=True)
    else:
        bar = _NullBar()
    try:
        yield bar
    finally:
        bar.close()


# ------------------------------------------------------------------------------------------------- sources
def _simulator_fingerprint() -> bytes:
    """Hash of the simulator's and the dataset writer's source: a changed simulator invalidates the cache."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256(georef_fg.__version__.encode())
    for p in sorted((root / "sim").glob("*.py")) + [root / "io" / "dataset.py"]:
        if p.is_file():
            h.update(p.name.encode() + p.read_bytes())
    return h.digest()


def scenario_cache_key(scenario_path: Path, seed: int | None, epochs: int | None) -> str:
    """Hash of the scenario file's content + seed + epochs + the simulator's source code."""
    h = hashlib.sha256(Path(scenario_path).read_bytes())
    h.update(f"|seed={seed}|epochs={epochs}|".encode())
    h.update(_simulator_fingerprint())
    return h.hexdigest()[:16]


def simulate_cached(scenario_path: Path, cache_root: Path, epochs: int | None = None, seed: int | None = None,
                    progress: bool = False) -> Path:
    """Simulate `scenario_path` into `cache_root/<stem>-<key>` unless that dataset already exists.

    The simulation writes into a temporary sibling folder that is renamed when complete, so a killed run never
    leaves a half dataset that would be reused.
    """
    from georef_fg.sim.config import load_scenario
    from georef_fg.sim.scenarios import simulate

    scenario = load_scenario(scenario_path)
    seed = scenario.seed if seed is None else seed
    key = scenario_cache_key(scenario_path, seed, epochs)
    target = cache_root / f"{Path(scenario_path).stem}-s{seed}-e{epochs or 'all'}-{key}"
    if (target / "dataset.toml").is_file():
        log.info("reusing simulated dataset %s", target)
        return target
    cache_root.mkdir(parents=True, exist_ok=True)
    # a unique temporary folder: concurrent runs of the same scenario do not clobber each other
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=cache_root))
    log.info("simulating %s (seed %s, epochs %s) into %s", scenario_path, seed, epochs, target)
    try:
        written = Path(simulate(Path(scenario_path), tmp, seed=seed, epochs=epochs, progress=progress))
        if (target / "dataset.toml").is_file():  # another run finished the same dataset meanwhile
            return target
        if target.exists():
            shutil.rmtree(target)
        if written.resolve() == tmp.resolve():
            written.rename(target)
        else:  # simulate() wrote into a subfolder of tmp
            shutil.move(str(written), target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    # the same scenario, seed and epochs simulated by an older simulator or scenario version: stale
    prefix = target.name[: -len(key)]
    for old in cache_root.glob(f"{prefix}*"):
        if old != target and old.is_dir() and len(old.name) == len(target.name):
            log.info("removing stale simulated dataset %s", old)
            shutil.rmtree(old, ignore_errors=True)
    return target


def default_cache_root(out: Path) -> Path:
    """Cache of simulated datasets: `<out>/../.cache` (shared by sibling results directories)."""
    return Path(out).resolve().parent / ".cache"


def resolve_source(source: Path, out: Path, epochs: int | None, progress: bool) -> tuple[Path, Path | None]:
    """(dataset directory, scenario file or None). A SCENARIO.toml is simulated first (cached)."""
    source = Path(source)
    if not source.exists():
        raise DataError("no such scenario file or dataset directory", source)
    if source.is_file() and source.suffix.lower() == ".toml" and source.name != "dataset.toml":
        return simulate_cached(source, default_cache_root(out), epochs=epochs, progress=progress), source
    if source.is_file() and source.name == "dataset.toml":
        return source.parent, None
    if source.is_dir():
        return source, None
    raise DataError("expected a SCENARIO.toml or a dataset directory", source)


def load_run_config(dataset: Any, scenario_path: Path | None,
                    config_path: "Path | Sequence[Path] | None") -> EstimationConfig:
    """The scenario's [estimation] table > the dataset's copied one > defaults, with the --config file(s) (if
    any) laid over it in order: the keys a file sets replace the base's (config.load_estimation_config with
    base), so a file of a few settings (e.g. scenarios/settings/robust.toml) changes only those, and a second
    file (e.g. model_planes.toml) adds its keys on top."""
    base = None
    if scenario_path is not None:
        from georef_fg.sim.config import load_scenario

        base = load_scenario(scenario_path).estimation
    else:
        cfg_path = getattr(dataset, "estimation_config_path", None)
        if cfg_path is not None and Path(cfg_path).is_file():
            base = load_estimation_config(cfg_path)
    paths = [] if config_path is None else ([config_path] if isinstance(config_path, (str, Path))
                                            else list(config_path))
    if paths:
        cfg = base or EstimationConfig()
        for p in paths:
            cfg = load_estimation_config(p, base=cfg)
        return cfg
    if base is None:
        log.warning("no estimation settings in the dataset or on the command line: using the defaults")
        return EstimationConfig()
    return base


# ------------------------------------------------------------------------------------------------- epochs
def _pose_track_at(track: Any, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A PoseTrack at given times: (t (K,3), theta (K,3) rad); exact sample where times match, else linear
    (angles unwrapped), clamped at the ends."""
    tt = np.asarray(track.times_s, float)
    t = np.asarray(track.t, float)
    th = np.unwrap(np.asarray(track.theta, float), axis=0)
    idx = np.searchsorted(tt, times_s)
    idx_c = np.clip(idx, 0, len(tt) - 1)
    exact = np.isclose(tt[idx_c], times_s, rtol=0.0, atol=1e-9)
    if np.all(exact):
        return t[idx_c], np.asarray(track.theta, float)[idx_c]
    pos = np.column_stack([np.interp(times_s, tt, t[:, i]) for i in range(3)])
    ang = np.column_stack([np.interp(times_s, tt, th[:, i]) for i in range(3)])
    from georef_fg.conventions import wrap_angle

    return pos, np.asarray(wrap_angle(ang)).reshape(-1, 3)


def calibrate_points(points_s: np.ndarray, scanner_id: np.ndarray, scanners: Sequence[Any]) -> np.ndarray:
    """Scanner -> body frame: p_b = R_bs p_s + t_bs per scanner id; (N,3) m -> (N,3) m."""
    pts = np.asarray(points_s, float).reshape(-1, 3)
    sid = np.asarray(scanner_id).reshape(-1)
    out = np.empty_like(pts)
    known = np.zeros(pts.shape[0], dtype=bool)
    for sc in scanners:
        m = sid == sc.id
        if np.any(m):
            out[m] = pts[m] @ np.asarray(sc.R_bs, float).T + np.asarray(sc.t_bs, float)
            known |= m
    if not np.all(known):
        bad = sorted(set(np.unique(sid[~known]).tolist()))
        raise DataError(f"points of unknown scanner id(s) {bad}", "dataset.toml")
    return out


def prepare_epochs_with_stats(dataset: Any, cfg: EstimationConfig, epochs: int | None = None
                              ) -> tuple[list[Epoch], PreprocessStats]:
    """Read, calibrate to the body frame, drop non-finite points, voxel-subsample, attach pose information."""
    from georef_fg.objectspace.subsample import voxel_subsample

    t0 = time.perf_counter()
    raw = list(dataset.iter_epochs(epochs))
    times = np.array([r.time_s for r in raw], dtype=float)
    pose_t = pose_th = None
    if cfg.use_pose_information and getattr(dataset, "pose_info", None) is not None and len(raw):
        pose_t, pose_th = _pose_track_at(dataset.pose_info, times)
    sp, so = cfg.measurement.sigma_position_m, deg(cfg.measurement.sigma_orientation_deg)
    out: list[Epoch] = []
    captured, kept, dropped = [], [], 0
    for k, r in enumerate(raw):
        pts_s = np.asarray(r.points_s, float).reshape(-1, 3)
        sid = np.asarray(r.scanner_id).reshape(-1)
        finite = np.all(np.isfinite(pts_s), axis=1)
        dropped += int((~finite).sum())
        pts_s, sid = pts_s[finite], sid[finite]
        pts_b = calibrate_points(pts_s, sid, dataset.scanners)
        if pts_b.shape[0]:
            idx = voxel_subsample(pts_b, cfg.assignment.voxel_size_m, sid)
            pts_b, sid = pts_b[idx], sid[idx]
        captured.append(int(finite.size))
        kept.append(int(pts_b.shape[0]))
        obs = None
        if pose_t is not None:
            obs = PoseObservation(t=pose_t[k].copy(), theta=pose_th[k].copy(), sigma_position_m=sp,
                                  sigma_orientation_rad=so)
        out.append(Epoch(index=int(r.index), time_s=float(r.time_s), points_b=pts_b, scanner_id=sid,
                         pose_obs=obs))
    if dropped:
        log.warning("dropped %d non-finite (NaN/inf) points in %d epochs", dropped, len(raw))
    stats = PreprocessStats(epochs=len(out), median_points_captured=float(np.median(captured)) if captured else 0.0,
                            median_points_subsampled=float(np.median(kept)) if kept else 0.0,
                            dropped_nonfinite=dropped, preprocess_s=time.perf_counter() - t0)
    return out, stats


def prepare_epochs(dataset: Any, cfg: EstimationConfig, epochs: int | None = None) -> list[Epoch]:
    """The epoch stream every estimator consumes (see prepare_epochs_with_stats)."""
    return prepare_epochs_with_stats(dataset, cfg, epochs)[0]


# ------------------------------------------------------------------------------------------- components
def scanner_origin_b(dataset: Any) -> np.ndarray:
    """(3,) body frame m: the mean lever arm of the dataset's scanners (zeros without scanners), the ray origin
    of the assignment's line-of-sight test (objectspace/visibility.py)."""
    arms = [np.asarray(s.t_bs, float).reshape(3) for s in (getattr(dataset, "scanners", None) or [])]
    return np.mean(arms, axis=0) if arms else np.zeros(3)


def get_assigner(dataset: Any, cfg: EstimationConfig) -> Assigner:
    """The points -> planes assigner on the dataset's building model and DTM."""
    import georef_fg._o3d  # noqa: F401 - load open3d here, not inside the first timed estimator epoch
    from georef_fg.objectspace.assignment import PlaneAssigner

    asg = PlaneAssigner(dataset.model, dataset.dtm, cfg.assignment, cfg.measurement, cfg.constraints.facades,
                        ray_origin_b=scanner_origin_b(dataset))
    if cfg.assignment.facade_consensus:      # opt-in robust gate (issue 8, objectspace/robust_gates.py)
        from georef_fg.objectspace.robust_gates import ConsensusAssigner

        return ConsensusAssigner(asg, cfg.assignment)
    return asg


def epoch_interval(dataset: Any, epochs: Sequence[Epoch]) -> float:
    """dt (s): 1 / rate_hz, or the median epoch interval when no rate is given."""
    rate = getattr(dataset, "rate_hz", None)
    if rate:
        return 1.0 / float(rate)
    t = np.array([e.time_s for e in epochs])
    if t.size < 2:
        raise DataError("cannot derive the epoch interval: no rate and fewer than two epochs", dataset.root)
    return float(np.median(np.diff(t)))


def make_context(dataset: Any, cfg: EstimationConfig, assigner: Assigner, dt_s: float) -> EstimationContext:
    """x_0 from the dataset's given start pose (velocities from its metadata if present, else zero)."""
    meta = getattr(dataset, "metadata", None) or {}
    v0 = np.asarray(meta.get("initial_velocity_mps", (0.0, 0.0, 0.0)), float).reshape(3)
    w0 = np.asarray(meta.get("initial_angular_velocity_radps", (0.0, 0.0, 0.0)), float).reshape(3)
    initial = InitialState(pose=dataset.initial_pose, velocity_mps=v0, angular_velocity_radps=w0)
    return EstimationContext(config=cfg, assigner=assigner, initial=initial, dt_s=dt_s, model=dataset.model)


def pose_pseudo_result(dataset: Any, epochs: Sequence[Epoch], cfg: EstimationConfig) -> EstimationResult | None:
    """The pose information at the epoch times as an EstimationResult (covariance from its configured sigmas)."""
    track = getattr(dataset, "pose_info", None)
    if track is None or not epochs:
        return None
    times = np.array([e.time_s for e in epochs], dtype=float)
    t, th = _pose_track_at(track, times)
    var = np.r_[np.full(3, cfg.measurement.sigma_position_m ** 2),
                np.full(3, deg(cfg.measurement.sigma_orientation_deg) ** 2)]
    K = times.size
    zeros = np.zeros(K, dtype=int)
    return EstimationResult(name=POSE_NAME, times_s=times, positions=t, euler_rad=th,
                            covariances=np.tile(np.diag(var), (K, 1, 1)), n_points=zeros, n_planes=zeros.copy(),
                            iterations=zeros.copy(), runtime_s=0.0,
                            diagnostics={"kind": getattr(track, "kind", "")})


def run_estimator(estimator: Estimator, epochs: Sequence[Epoch], ctx: EstimationContext,
                  progress: bool = False) -> tuple[EstimationResult, float]:
    """Run one estimator over the epochs; returns (result, wall time s including its assignment).

    With an epoch checkpoint in ctx.checkpoint that was resumed, the progress bar starts at its epoch and the
    wall time includes the sessions before (the checkpoint's recorded run time). The time spent writing epoch
    checkpoints is not estimator time: it is left out (ck.save_s, reported as "checkpoint_s")."""
    ck = ctx.checkpoint
    with _progress_bar(progress, len(epochs), estimator.name) as bar:
        if ck is not None and ck.start:
            bar.update(ck.start)
        t0 = time.perf_counter()
        result = estimator.run(epochs, ctx, progress=bar.update)
        wall = time.perf_counter() - t0
    if ck is not None:
        wall += ck.runtime_before_s - ck.save_s
    return result, wall


# --------------------------------------------------------------------------------------- results writing
def finite_rows(result: EstimationResult) -> np.ndarray:
    """(K,) bool: epochs whose pose and covariance diagonal are finite."""
    diag = np.diagonal(np.asarray(result.covariances, float), axis1=1, axis2=2)
    return (np.all(np.isfinite(result.positions), axis=1) & np.all(np.isfinite(result.euler_rad), axis=1)
            & np.all(np.isfinite(diag), axis=1) & np.isfinite(result.times_s))


def write_estimate(out_dir: Path, name: str, result: EstimationResult, frame: Any,
                   degenerate_axes: Sequence[str] | None = None) -> int:
    """trajectory_<name>.csv/.tum and covariance_<name>.npy; epochs with non-finite values are left out
    (counted, returned, logged). degenerate_axes: K labels for the CSV column (None: left empty)."""
    ok = finite_rows(result)
    n_bad = int((~ok).sum())
    if n_bad:
        log.warning("%s: %d epochs with non-finite pose or covariance left out of the results", name, n_bad)
    xyz = np.asarray(frame.to_project(result.positions[ok]), float).reshape(-1, 3)
    labels = None if degenerate_axes is None else [a for a, keep in zip(degenerate_axes, ok) if keep]
    rejected, downweighted = epoch_diagnostics(result)
    table = rio.trajectory_table(result.times_s[ok], xyz, result.euler_rad[ok], result.covariances[ok],
                                 result.n_points[ok], result.n_planes[ok], labels,
                                 None if rejected is None else rejected[ok],
                                 None if downweighted is None else downweighted[ok])
    csv_path, tum_path, cov_path = rio.trajectory_paths(out_dir, name)
    rio.write_trajectory_csv(csv_path, table)
    rio.write_tum(tum_path, table)
    rio.write_covariances(cov_path, np.asarray(result.covariances, float)[ok])
    return n_bad


def _per_epoch_counts(result: EstimationResult, key: str) -> np.ndarray | None:
    v = result.diagnostics.get(key)
    if v is None:
        return None
    a = np.asarray(v)
    if a.shape != (result.epochs,) or a.dtype.kind not in "iub":
        log.warning("%s: diagnostics[%r] is not one count per epoch: not written", result.name, key)
        return None
    return a.astype(int)


def epoch_diagnostics(result: EstimationResult) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Per-epoch robustness diagnostics of a result, the `n_rejected` and `n_downweighted` CSV columns:
    (K,) int arrays, or None when the estimator has none (lkf, pose).

    n_rejected: diagnostics["n_rejected"], points the assignment did not assign (Assignment.n_rejected: outside
    every gate / polygon, or removed by its MAD, surface, ambiguity or minimum-support tests).
    n_downweighted: diagnostics["n_downweighted"] (graph estimators: robust factors whose kernel acts at the
    solution) or, for the IEKF, diagnostics["n_gated"] + diagnostics["n_pose_blocks_gated"] (observations its
    innovation gate removed: points, and position / orientation blocks of the pose information)."""
    rejected = _per_epoch_counts(result, "n_rejected")
    down = _per_epoch_counts(result, "n_downweighted")
    if down is None and "n_gated" in result.diagnostics:
        gated = _per_epoch_counts(result, "n_gated")
        pose = _per_epoch_counts(result, "n_pose_blocks_gated")
        if gated is not None:
            down = gated + (0 if pose is None else pose)
    return rejected, down


def _distinct_planes(result: EstimationResult) -> tuple[int | None, int | None]:
    if not result.assigned_plane_ids:
        return None, None
    ids: set[str] = set().union(*result.assigned_plane_ids)
    dtm = sum(1 for i in ids if str(i).startswith("dtm:"))
    return len(ids) - dtm, dtm


_SCALARS = (bool, int, float, str, np.integer, np.floating, np.bool_)
#: diagnostics that constraint_plane_summary reports (summary["constraint_planes"]), not repeated in "diagnostics"
_PLANE_KEYS = ("constraint_planes", "constraint_plane_sigmas", "constraint_init_epoch", "model_plane_shifts")


def _scalar(v: Any) -> Any:
    return v.item() if isinstance(v, (np.generic,)) else v


def _scalar_diagnostics(diag: dict[str, Any]) -> dict[str, Any]:
    """summary.json's view of an estimator's diagnostics: scalars as they are; a 1-D numeric or boolean array
    (one value per epoch or per round, e.g. the IEKF's n_gated, n_pose_blocks_gated, n_rejected,
    constraint_active) as {"n", "sum", "max", "nonzero"} (counts and flags) or {"n", "mean", "max", "last"}
    (floats); a dict of scalars as it is. Constraint planes have their own entry (constraint_plane_summary);
    anything else (isam2's smoothed result) is left out."""
    out: dict[str, Any] = {}
    for k, v in diag.items():
        if k in _PLANE_KEYS:
            continue
        if isinstance(v, _SCALARS):
            out[k] = _scalar(v)
        elif isinstance(v, (np.ndarray, list, tuple)) and not isinstance(v, str):
            a = np.asarray(v)
            if a.ndim != 1 or a.dtype.kind not in "biuf":
                continue
            if a.size == 0:
                out[k] = {"n": 0}
            elif a.dtype.kind in "biu":
                out[k] = {"n": int(a.size), "sum": int(a.sum()), "max": int(a.max()),
                          "nonzero": int(np.count_nonzero(a))}
            else:
                fin = a[np.isfinite(a)]
                out[k] = {"n": int(a.size), "mean": float(fin.mean()) if fin.size else None,
                          "max": float(fin.max()) if fin.size else None, "last": float(a[-1])}
        elif isinstance(v, dict) and v and all(isinstance(x, _SCALARS) for x in v.values()):
            out[k] = {str(kk): _scalar(x) for kk, x in v.items()}
    return out


def constraint_plane_summary(diag: dict[str, Any]) -> dict[str, Any] | None:
    """The estimated constraint-facade planes of a result (diagnostics "constraint_planes" [n (3), d] and
    "constraint_plane_sigmas", as the IEKF and the graph estimators report them): facade id -> {"n", "d",
    "sigma_n", "sigma_d", "init_epoch"} (world frame, n . p - d = 0, m; None where unknown), or None without
    planes. The evaluation adds the comparison with the true facade (evaluation.planes)."""
    planes = diag.get("constraint_planes") or {}
    if not planes:
        return None
    sig = diag.get("constraint_plane_sigmas") or {}
    init = diag.get("constraint_init_epoch") or {}
    out = {}
    for fid, nd in planes.items():
        nd = np.asarray(nd, dtype=float).reshape(4)
        s = sig.get(fid)
        s = None if s is None or len(s) != 4 else np.asarray(s, dtype=float)
        out[str(fid)] = {"n": nd[:3].tolist(), "d": float(nd[3]),
                         "sigma_n": None if s is None else s[:3].tolist(),
                         "sigma_d": None if s is None else float(s[3]),
                         "init_epoch": None if fid not in init else int(init[fid])}
    return out


def model_plane_summary(diag: dict[str, Any]) -> dict[str, Any] | None:
    """The model facades estimated as plane variables (graph.model_plane_sigma_m; diagnostics
    "model_plane_shifts" {id: [shift m, sigma m]}): {"n", "shift_rms_m", "shift_max_abs_m", "sigma_mean_m",
    "planes": {id: {"shift_m", "sigma_m"}}}, shift = estimated d - model d along the model normal (m); None
    without them. The evaluation adds the true shifts (evaluation.planes.evaluate_model_planes)."""
    shifts = diag.get("model_plane_shifts") or {}
    if not shifts:
        return None
    a = np.array([v[0] for v in shifts.values()], dtype=float)
    sg = np.array([v[1] for v in shifts.values()], dtype=float)
    fin = sg[np.isfinite(sg)]
    return {"n": int(a.size), "shift_rms_m": float(np.sqrt(np.mean(a ** 2))),
            "shift_max_abs_m": float(np.max(np.abs(a))),
            "sigma_mean_m": float(fin.mean()) if fin.size else None,
            "planes": {str(f): {"shift_m": float(v[0]), "sigma_m": float(v[1]) if math.isfinite(v[1]) else None}
                       for f, v in shifts.items()}}


def estimator_stats(result: EstimationResult, wall_s: float, duration_s: float, n_nonfinite: int) -> dict[str, Any]:
    """The run-time part of an estimator's summary entry (evaluation adds the accuracy metrics)."""
    facades, cells = _distinct_planes(result)
    np_ = np.asarray(result.n_points, float)
    nl = np.asarray(result.n_planes, float)
    it = np.asarray(result.iterations, float)
    rejected, down = epoch_diagnostics(result)
    return {
        "runtime_s": wall_s,
        "estimator_runtime_s": float(result.runtime_s),
        "realtime_factor": duration_s / wall_s if wall_s > 0 else None,
        "epochs": result.epochs,
        "complete": bool(result.complete),
        "nonfinite_epochs": n_nonfinite,
        "mean_assigned_points": float(np_.mean()) if np_.size else 0.0,
        "median_assigned_points": float(np.median(np_)) if np_.size else 0.0,
        "mean_assigned_planes": float(nl.mean()) if nl.size else 0.0,
        "median_assigned_planes": float(np.median(nl)) if nl.size else 0.0,
        "distinct_facades": facades,
        "distinct_dtm_cells": cells,
        "mean_iterations": float(it.mean()) if it.size else 0.0,
        "max_iterations": int(it.max()) if it.size else 0,
        # sums of the per-epoch n_rejected / n_downweighted columns (None: the estimator has none)
        "rejected_points_total": None if rejected is None else int(rejected.sum()),
        "downweighted_total": None if down is None else int(down.sum()),
        "downweighted_epochs": None if down is None else int(np.count_nonzero(down)),
        "diagnostics": _scalar_diagnostics(result.diagnostics),
        "constraint_planes": constraint_plane_summary(result.diagnostics),
        "model_planes": model_plane_summary(result.diagnostics),
    }


# ---------------------------------------------------------------------------------------- degeneracy
class RecordingAssigner:
    """The run's Assigner, keeping per epoch the last assignment an estimator asked for (its final one).

    Epochs are recognised by the identity of their `points_b` array (every estimator passes `ep.points_b`);
    kept per epoch: (points_b (M,3) body m, normals (M,3) world, sigma_m (M,) m), what the degeneracy analysis
    needs. Calls with other arrays pass through and are counted (`unmatched`). Costs one dict look-up per call.
    """

    def __init__(self, inner: Assigner, epochs: Sequence[Epoch]) -> None:
        self.inner = inner
        self._epochs = list(epochs)          # holds the arrays: their ids stay unique while we look them up
        self._index = {id(e.points_b): k for k, e in enumerate(self._epochs)}
        self.assignments: list[tuple[np.ndarray, np.ndarray, np.ndarray] | None] = [None] * len(self._epochs)
        self.n_calls = 0
        self.unmatched = 0
        K = len(self._epochs)
        # the inputs of each epoch's last call, (K,) / (K,3) / (K,3) / (K,6,6): saved with the epoch
        # checkpoints so that a resumed run re-creates the assignments of the epochs before it (replay())
        # (K,) raised gate cap of the call (m; NaN: none, objectspace.assignment.state_gate_cap)
        self.inputs = {"called": np.zeros(K, dtype=bool), "t": np.zeros((K, 3)), "theta": np.zeros((K, 3)),
                       "cov": np.zeros((K, 6, 6)), "gate_cap": np.full(K, np.nan)}

    def assign(self, points_b: np.ndarray, pose: Any, pose_cov: np.ndarray, gate_cap_m: float | None = None
               ) -> Any:
        a = assign_with_cap(self.inner, points_b, pose, pose_cov, gate_cap_m)
        self.n_calls += 1
        k = self._index.get(id(points_b))
        if k is not None and self._epochs[k].points_b is points_b:
            self.assignments[k] = (a.points_b, a.normals, a.sigma_m)
            inp = self.inputs
            inp["called"][k] = True
            inp["t"][k] = pose.t
            inp["theta"][k] = pose.theta
            inp["cov"][k] = np.nan if pose_cov is None else pose_cov
            inp["gate_cap"][k] = np.nan if gate_cap_m is None else gate_cap_m
        else:
            self.unmatched += 1
        return a

    def replay(self, upto: int) -> int:
        """Re-create the recorded assignments of epochs [0, upto) from the recorded call inputs (restored from
        an epoch checkpoint): the same deterministic assigner with the same pose and covariance gives the same
        assignment. Returns the number of epochs re-assigned."""
        from georef_fg.conventions import Pose

        inp = self.inputs
        n = 0
        for k in np.flatnonzero(inp["called"][:upto]):
            cov = inp["cov"][k]
            cap = inp["gate_cap"][k]
            a = assign_with_cap(self.inner, self._epochs[k].points_b,
                                Pose(inp["t"][k].copy(), inp["theta"][k].copy()),
                                None if np.isnan(cov).all() else cov.copy(), None if np.isnan(cap) else float(cap))
            self.assignments[k] = (a.points_b, a.normals, a.sigma_m)
            n += 1
        return n

    def __getattr__(self, name: str) -> Any:      # anything else an estimator asks the assigner for
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


def analyse_degeneracy(result: EstimationResult, epochs: Sequence[Epoch], recorded: Sequence[Any] | None,
                       assigner: Assigner | None = None) -> tuple[list[str], Any] | None:
    """Weakly constrained pose axes per epoch of `result` (georef_fg.evaluation.degeneracy.analyse_run).

    recorded: per epoch of `epochs` the assignment the estimator used (RecordingAssigner.assignments) or
    None. Epochs of the result with assigned points but nothing recorded are re-assigned at the estimated
    pose with `assigner` (report.clouds.assign_with_poses). The rows are evaluated at the estimated poses.
    Cost: ~0.17 ms per epoch of ~600 points (one 6x6 information and eigen-decomposition per epoch).
    Returns (K labels, "" = none or a non-finite epoch; RunDegeneracy of the finite epochs), or None for an
    estimator that assigns no points (lkf, pose information).
    """
    from georef_fg.evaluation.degeneracy import analyse_run

    K = result.epochs
    if K == 0:
        return None
    et = np.array([e.time_s for e in epochs], dtype=float)
    j = np.clip(np.searchsorted(et, result.times_s - 1e-9), 0, len(et) - 1)
    matched = np.abs(et[j] - result.times_s) <= 1e-6
    rec = list(recorded) if recorded is not None else [None] * len(epochs)
    asg: list[Any] = [rec[jk] if m else None for jk, m in zip(j, matched)]
    npts = np.asarray(result.n_points, dtype=int)
    if all(a is None for a in asg) and not npts.any():
        return None                                   # not an estimator on the point observations
    ok = finite_rows(result)
    missing = [k for k in range(K) if asg[k] is None and npts[k] > 0 and ok[k] and matched[k]]
    if missing and assigner is not None:
        from georef_fg.report.clouds import assign_with_poses

        log.debug("%s: re-assigning %d epochs at the estimated poses for the degeneracy", result.name,
                  len(missing))
        out: list[Any] = []
        assign_with_poses(assigner, [epochs[j[k]].points_b for k in missing], result.positions[missing],
                          result.euler_rad[missing], np.asarray(result.covariances, float)[missing], out)
        for k, a in zip(missing, out):
            asg[k] = a
    idx = np.flatnonzero(ok)
    deg = analyse_run([asg[k] for k in idx], [(result.positions[k], result.euler_rad[k]) for k in idx])
    labels = [""] * K
    for k, lab in zip(idx, deg.labels):
        labels[k] = lab
    return labels, deg


# ---------------------------------------------------------------------------------------- provenance
def git_revision() -> str | None:
    """HEAD of the repository holding the package (+ "-dirty" with uncommitted changes), or None."""
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5)
        if rev.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=5)
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def versions() -> dict[str, str | None]:
    """Versions of the package and the libraries that shape the numbers."""
    out: dict[str, str | None] = {"georef_fg": georef_fg.__version__, "python": sys.version.split()[0]}
    for dist in ("gtsam", "numpy", "scipy", "open3d-cpu", "pyproj"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = None
    return out


def _frame_dict(frame: Any) -> dict[str, Any] | None:
    to_dict = getattr(frame, "to_dict", None)
    return to_dict() if callable(to_dict) else None


def dataset_statistics(dataset: Any, epochs: Sequence[Epoch], pre: PreprocessStats, cfg: EstimationConfig
                       ) -> dict[str, Any]:
    """Table 5.1 statistics of the epochs used (the keys of io.dataset.describe_dataset), computed from the
    loaded dataset and the preprocessing, without reading the scans a second time."""
    track, source = None, "none"
    for attr, label in (("truth", "truth"), ("reference", "reference"), ("pose_info", "pose_information")):
        tr = getattr(dataset, attr, None)
        if tr is not None and len(tr.times_s) > 1:
            xyz = np.asarray(tr.t if hasattr(tr, "t") else tr.xyz, float)
            t_end = epochs[-1].time_s + 1e-9
            track, source = xyz[np.asarray(tr.times_s) <= t_end], label
            break
    types: dict[str, int] = {}
    for sc in dataset.scanners:
        key = getattr(sc, "type", "") or sc.name
        types[key] = types.get(key, 0) + 1
    frame = dataset.frame
    model, dtm = getattr(dataset, "model", None), getattr(dataset, "dtm", None)
    pose = getattr(dataset, "pose_info", None)
    return {
        "name": getattr(dataset, "name", None),
        "platform": getattr(dataset, "platform", ""),
        "scanners": ", ".join(f"{n} x {t}" for t, n in types.items()),
        "scanner_names": [sc.name for sc in dataset.scanners],
        "epochs": len(epochs),
        "rate_hz": getattr(dataset, "rate_hz", None),
        "duration_s": float(epochs[-1].time_s - epochs[0].time_s),
        "trajectory_length_m": (float(np.linalg.norm(np.diff(track, axis=0), axis=1).sum())
                                if track is not None and len(track) > 1 else None),
        "trajectory_source": source,
        "captured_points_median": pre.median_points_captured,
        "subsampled_points_median": pre.median_points_subsampled,
        "voxel_m": cfg.assignment.voxel_size_m,
        "pose_information": None if pose is None else getattr(pose, "kind", None),
        "reference": None if getattr(dataset, "reference", None) is None else "laser_tracker",
        "crs": (_frame_dict(frame) or {}).get("crs"),
        "origin": None if getattr(frame, "origin", None) is None else [float(v) for v in frame.origin],
        "model_facades": None if model is None else len(model.facades),
        "dtm_nodes": None if dtm is None else list(np.shape(dtm.heights)),
    }


def _assigned_statistics(summary: dict[str, Any], preferred: str = "iekf") -> dict[str, Any]:
    """Assigned points (median per epoch) and distinct facades of the IEKF (else the first estimator with
    points): the 'assigned' rows of Table 5.1."""
    est = summary["estimators"]
    names = [preferred] + [n for n in est if n != preferred]
    for n in names:
        e = est.get(n) or {}
        if e.get("median_assigned_points"):
            return {"assigned_points_median": e["median_assigned_points"],
                    "assigned_facades_distinct": e.get("distinct_facades"), "assigned_by": n}
    return {}


def _fingerprint(cfg: EstimationConfig, dataset_path: Path | None, epochs: int | None) -> str:
    """The run's identity for resuming: configuration (without the checkpoint period, which changes no
    number), dataset path and epoch count."""
    c = cfg.model_dump(mode="json")
    c.pop("checkpoint_every_epochs", None)
    text = json.dumps({"cfg": c, "dataset": str(dataset_path), "epochs": epochs}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _write_auxiliary(out_dir: Path, dataset: Any) -> None:
    """reference.csv and truth.csv (project CRS) so that evaluate/report need only the results directory."""
    frame = dataset.frame
    ref = getattr(dataset, "reference", None)
    if ref is not None and len(ref.times_s) >= 2:
        rio.write_reference_csv(out_dir / "reference.csv", np.asarray(ref.times_s, float),
                                np.asarray(frame.to_project(np.asarray(ref.xyz, float)), float))
    truth = getattr(dataset, "truth", None)
    if truth is not None and len(truth.times_s):
        tab = rio.trajectory_table(np.asarray(truth.times_s, float),
                                   np.asarray(frame.to_project(np.asarray(truth.t, float)), float),
                                   np.asarray(truth.theta, float), None)
        rio.write_trajectory_csv(out_dir / "truth.csv", tab)


def _remove_previous_results(out_dir: Path) -> None:
    """A fresh run replaces the previous one: remove its trajectories, covariances and checkpoints (only files
    of our own naming patterns), so that no stale estimator is evaluated or plotted."""
    for pattern in ("trajectory_*.csv", "trajectory_*.tum", "covariance_*.npy", f"{CHECKPOINT_DIR}/*.json",
                    f"{CHECKPOINT_DIR}/*.epochs-*.npz", "truth.csv", "reference.csv"):
        for p in out_dir.glob(pattern):
            p.unlink(missing_ok=True)


# --------------------------------------------------------------------------------------------------- run
def run(dataset: Any, cfg: EstimationConfig, estimators: Sequence[str | Estimator] | None, out_dir: Path, *,
        epochs: int | None = None, progress: bool = False, resume: bool = False,
        assigner: Assigner | None = None, dataset_path: Path | None = None, seed: int | None = None,
        source: Path | None = None, prepared: tuple[list[Epoch], PreprocessStats] | None = None,
        degeneracy: bool = True) -> RunResult:
    """Run estimators on a dataset and write the results directory (ARCHITECTURE.md "Results on disk").

    estimators: registry names or Estimator instances (default: cfg.estimators). The pose information, when the
    dataset has one, is added as the pseudo-estimator "pose"; an isam2 result's diagnostics["smoothed"] is
    written as "isam2-smoothed". A failing estimator is logged and recorded (summary "error"), the others run.
    Crash safety: summary.json is removed first and written last (a results directory with a summary.json is
    complete); every finished estimator leaves a completion record in `.checkpoints/<name>.json`, and the
    estimators with epoch checkpoints (lkf, iekf: georef_fg.checkpoint) write one every
    cfg.checkpoint_every_epochs epochs. resume=True skips the finished estimators of a run with the same
    fingerprint and continues an interrupted one from its newest valid epoch checkpoint (the others restart
    at epoch 0); "resumed_from_epoch" in its summary entry says where.
    Every estimator that assigns points gets its epochs' degeneracy (analyse_degeneracy on the assignments it
    used, recorded by a RecordingAssigner): the `degenerate_axes` CSV column, "degenerate_epochs" (epochs per
    weak axis), "degenerate_epochs_total" and "degeneracy_s" in its summary entry, one warning line
    (degeneracy=False skips it: ~0.5 s per estimator on the canyon, which a study does not use).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset_path = Path(dataset_path) if dataset_path is not None else getattr(dataset, "root", None)
    names_or_est = list(estimators) if estimators else list(cfg.estimators)
    fp = _fingerprint(cfg, dataset_path, epochs)
    for item in names_or_est:
        if isinstance(item, str) and item not in ESTIMATORS:
            raise ConfigError(f"unknown estimator '{item}' (known: {', '.join(ESTIMATORS)})", "estimators")
    from georef_fg.validation import check_trajectory_extent

    check_trajectory_extent(dataset)          # a trajectory far outside the model: DataError (issue 8 item 3)

    # 1. the epoch stream (read, calibrate, subsample, pose information): shared, done once
    # (prepared: the result of prepare_epochs_with_stats(dataset, cfg, epochs) made by the caller, e.g. a study
    # worker that reuses the scans of one dataset for many pose realisations)
    epoch_list, pre = prepared if prepared is not None else prepare_epochs_with_stats(dataset, cfg, epochs)
    if not epoch_list:
        raise DataError("the dataset has no epochs", dataset_path)
    dt = epoch_interval(dataset, epoch_list)
    duration = float(epoch_list[-1].time_s - epoch_list[0].time_s) + dt

    # 2. the assigner and the estimation context
    if assigner is None:
        assigner = get_assigner(dataset, cfg)
    ctx = make_context(dataset, cfg, assigner, dt)

    # 3. the summary skeleton: dataset statistics, resolved config and provenance
    summary: dict[str, Any] = {
        "dataset": dataset_statistics(dataset, epoch_list, pre, cfg),
        "config": {
            "estimation": cfg.model_dump(mode="json"),
            "estimators": [e if isinstance(e, str) else e.name for e in names_or_est],
            "dataset_path": None if dataset_path is None else str(Path(dataset_path).resolve()),
            "source": None if source is None else str(Path(source).resolve()),
            "seed": seed if seed is not None else (getattr(dataset, "metadata", None) or {}).get("seed"),
            "epochs_requested": epochs,
            "frame": _frame_dict(dataset.frame),
            "reference_lever_arm_b": (None if getattr(dataset, "reference", None) is None
                                      else np.asarray(dataset.reference.lever_arm_b, float).tolist()),
            "fingerprint": fp,
        },
        "version": georef_fg.__version__,
        "versions": versions(),
        "git_revision": git_revision(),
        "preprocess_s": pre.preprocess_s,
        "preprocess": {"epochs": pre.epochs, "duration_s": duration, "dt_s": dt,
                       "median_points_captured": pre.median_points_captured,
                       "median_points_subsampled": pre.median_points_subsampled,
                       "dropped_nonfinite_points": pre.dropped_nonfinite},
        "estimators": {},
    }
    (out_dir / rio.SUMMARY_FILE).unlink(missing_ok=True)     # present again only when this run completes
    ckpt_dir = out_dir / CHECKPOINT_DIR
    remove_stale_temporaries(out_dir)
    remove_stale_temporaries(ckpt_dir)
    if not resume:
        _remove_previous_results(out_dir)
    _write_auxiliary(out_dir, dataset)
    results: dict[str, EstimationResult] = {}
    failed: dict[str, str] = {}
    every = int(getattr(cfg, "checkpoint_every_epochs", 0) or 0)
    epoch_fp: dict[str, Any] = {}

    def open_epoch_checkpoint(name: str, rec: RecordingAssigner) -> EpochCheckpoint | None:
        """The epoch checkpoint of estimator `name` (loaded when resuming); None when checkpoints are off."""
        if every == 0 and not resume:
            return None
        if not epoch_fp:
            epoch_fp.update(run=fp, code=code_digest(), epochs=epoch_digest(epoch_list, dt, ctx.initial),
                            dataset_files=files_digest(dataset_path, exclude=out_dir))
        try:
            ck = open_checkpoint(ckpt_dir, name, {**epoch_fp, "estimator": name}, every, len(epoch_list),
                                 resume, extra={f"assign_{k}": v for k, v in rec.inputs.items()})
        except ValueError as e:          # e.g. an estimator name that is no file name
            log.warning("%s: no epoch checkpoints (%s)", name, e)
            return None
        if ck.start:
            t0 = time.perf_counter()
            n = rec.replay(ck.start)
            log.info("%s: resumed after epoch %d (%d assignments re-created in %.2f s)", name, ck.start, n,
                     time.perf_counter() - t0)
        return ck

    def record(name: str, result: EstimationResult, wall: float, rec: RecordingAssigner | None = None,
               extra_stats: dict[str, Any] | None = None) -> None:
        labels, deg_stats = None, {}
        if rec is not None and degeneracy:     # degeneracy=False (studies): no per-epoch axis analysis
            t_deg = time.perf_counter()
            found = analyse_degeneracy(result, epoch_list, rec.assignments, assigner)
            if found is not None:
                labels, deg = found
                deg_stats = {"degenerate_epochs": dict(deg.epochs_per_axis),
                             "degenerate_epochs_total": deg.n_degenerate,
                             "degeneracy_s": time.perf_counter() - t_deg}
                text = deg.warning_text()
                if text:
                    log.warning("%s: %s", name, text)
        n_bad = write_estimate(out_dir, name, result, dataset.frame, labels)
        stats = estimator_stats(result, wall, duration, n_bad)
        stats.update(deg_stats)
        stats.update(extra_stats or {})
        summary["estimators"][name] = stats
        rio.atomic_write_text(ckpt_dir / f"{name}.json", json.dumps(
            rio.to_jsonable({"fingerprint": fp, "stats": stats}), allow_nan=False))
        results[name] = result

    def resumed(name: str) -> bool:
        ck = ckpt_dir / f"{name}.json"
        if not (resume and ck.is_file() and rio.trajectory_paths(out_dir, name)[0].is_file()):
            return False
        try:
            data = json.loads(ck.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            log.warning("%s: unreadable completion record %s: run again", name, ck)
            return False
        if not isinstance(data, dict) or data.get("fingerprint") != fp or not isinstance(data.get("stats"), dict):
            return False
        for stale in ckpt_dir.glob(f"{name}.epochs-*.npz"):       # killed after completion, before the clean-up
            stale.unlink(missing_ok=True)
        (ckpt_dir / f"{name}{MANIFEST_SUFFIX}").unlink(missing_ok=True)
        summary["estimators"][name] = data["stats"]
        log.info("%s: resumed from its checkpoint", name)
        return True

    # 4. the pose information as a pseudo-estimator
    pose_res = pose_pseudo_result(dataset, epoch_list, cfg)
    if pose_res is not None:
        record(POSE_NAME, pose_res, 0.0)

    # 5. every estimator on the same epochs
    # a finished isam2 filter whose pass the smoother reuses (it checks: same epochs and context); its filter
    # time is added to the smoother's wall time (diagnostics filter_reused, filter_runtime_s)
    names = [i if isinstance(i, str) else i.name for i in names_or_est]
    filter_run = None
    for item in names_or_est:
        name = item if isinstance(item, str) else item.name
        if resumed(name):
            resumed(name + SMOOTHED_SUFFIX)  # the smoothed trajectory of an isam2 run, if it had one
            continue
        ck = None
        try:
            est = get_estimator(item) if isinstance(item, str) else item
            if filter_run is not None and hasattr(est, "reuse_filter"):
                est.reuse_filter(filter_run)
                filter_run = None
            rec = RecordingAssigner(assigner, epoch_list)
            ck = open_epoch_checkpoint(name, rec)
            result, wall = run_estimator(est, epoch_list, replace(ctx, assigner=rec, checkpoint=ck), progress)
            if result.diagnostics.get("filter_reused"):
                wall += float(result.diagnostics.get("filter_runtime_s", 0.0))
            if name == "isam2" and "smoother" in names[names.index(name) + 1:]:
                filter_run = est if getattr(est, "run_data", None) is not None else None
        except ImportError as e:
            failed[name] = f"not available ({e})"
            log.error("%s: not available: %s", name, e)
            summary["estimators"][name] = {"error": failed[name]}
            continue
        except Exception as e:  # noqa: BLE001 - one broken estimator must not lose the others' results
            failed[name] = f"{type(e).__name__}: {e}"
            log.error("%s failed: %s", name, failed[name], exc_info=not isinstance(e, GeorefError))
            summary["estimators"][name] = {"error": failed[name]}
            continue
        resumed_at = {"resumed_from_epoch": 0 if ck is None else ck.start,
                      "checkpoint_s": 0.0 if ck is None else ck.save_s}   # not in runtime_s (run_estimator)
        smoothed = result.diagnostics.get("smoothed")
        if isinstance(smoothed, EstimationResult):   # the filter's assignments, smoothed poses; written first,
            summary["estimators"][name] = {}         # so that the filter's completion record implies both
            record(name + SMOOTHED_SUFFIX, smoothed, wall, rec, resumed_at)
        record(name, result, wall, rec, resumed_at)
        if ck is not None:
            if ck.n_saved:
                log.info("%s: %d epoch checkpoints written in %.3f s", name, ck.n_saved, ck.save_s)
            ck.clear()                   # after the completion record: the finished estimator needs none
        del rec

    # 6. evaluation from the written files (the same path as `georef-fg evaluate`)
    summary["dataset"].update(_assigned_statistics(summary))
    rio.write_summary(out_dir, summary)
    from georef_fg.evaluation.summary import evaluate_results_dir

    summary = evaluate_results_dir(out_dir)
    return RunResult(out_dir=out_dir, summary=summary, results=results, failed=failed)


def run_from_cli(source: Path, out: Path, estimators: Sequence[str] | None = None, epochs: int | None = None,
                 config: "Path | Sequence[Path] | None" = None, resume: bool = False, progress: bool = True,
                 report: bool = True, checkpoint_every: int | None = None) -> RunResult:
    """`georef-fg run`: simulate a scenario file first (cached), run, print the summary table, build the report.

    checkpoint_every: overrides the configuration's checkpoint_every_epochs (>= 0; 0: no epoch checkpoints).
    Failed estimators are reported after everything else was written (EstimationError -> exit 1).
    """
    from georef_fg.evaluation.summary import format_summary_table
    from georef_fg.io.dataset import load_dataset

    dataset_path, scenario = resolve_source(Path(source), Path(out), epochs, progress)
    dataset = load_dataset(dataset_path, epochs=epochs)
    cfg = load_run_config(dataset, scenario, config)
    if checkpoint_every is not None:
        if int(checkpoint_every) < 0:
            raise ConfigError(f"checkpoint period must be >= 0 epochs, got {checkpoint_every}",
                              "--checkpoint-every")
        cfg = cfg.model_copy(update={"checkpoint_every_epochs": int(checkpoint_every)})
    seed = None
    if scenario is not None:
        from georef_fg.sim.config import load_scenario

        seed = load_scenario(scenario).seed
    res = run(dataset, cfg, estimators, Path(out), epochs=epochs, progress=progress, resume=resume,
              dataset_path=dataset_path, seed=seed, source=Path(source))
    print(format_summary_table(res.summary))
    print(f"results written to {Path(out)}")
    if report:
        try:
            from georef_fg.report.html import build_report

            path = build_report(Path(out))
            print(f"report written to {path}")
        except Exception as e:  # noqa: BLE001 - the results stand without the report
            log.debug("report failed", exc_info=True)
            print(f"warning: report not built ({type(e).__name__}: {e}); the results are complete; "
                  f"retry with `georef-fg report {out}`", file=sys.stderr)
    if res.failed:
        raise EstimationError("estimator(s) failed: " + "; ".join(f"{k}: {v}" for k, v in res.failed.items()),
                              source=out)
    return res
