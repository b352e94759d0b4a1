"""From a loaded results directory to figure PNGs and point clouds (the report's orchestration).

`make_figures(data)` writes RESULTS_DIR/figures/*.png and returns FigureInfo records (file, caption) for the
HTML; `make_clouds(data, name)` writes RESULTS_DIR/clouds/<name>_{all,assigned}.laz from the dataset's scans
and the estimator's poses (re-running the assignment with them) unless they exist already.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from georef_fg.conventions import FloatArray
from georef_fg.report import figures as F
from georef_fg.report.clouds import (assign_with_poses, read_cloud, transform_epoch_points,
                                     write_estimator_clouds)
from georef_fg.report.data import FILTERS, SMOOTHERS, ResultsData, cumulative_rmse

log = logging.getLogger(__name__)

#: Which estimator's poses the point clouds and the pose-change figure use (first present); thesis: IEKF.
PRIMARY_ORDER = ("iekf", "isam2", "smoother", "fixed-lag", "isam2-smoothed", "lkf")


@dataclass(frozen=True)
class FigureInfo:
    """One written figure: key (stable id used by the HTML and the tests), path, caption."""

    key: str
    path: Path
    caption: str


@dataclass
class CloudSet:
    """World (local ENU) points of one estimator: all (N,3), assigned (M,3) or None; per-epoch flags."""

    name: str
    points_all: FloatArray
    points_assigned: FloatArray | None
    paths: dict[str, Path]
    n_planes: np.ndarray | None = None
    constraint_active: np.ndarray | None = None


def primary_estimator(data: ResultsData) -> str:
    for n in PRIMARY_ORDER:
        if n in data.trajectories:
            return n
    return data.names[0]


def estimation_config(data: ResultsData):
    """The run's EstimationConfig from summary["config"] ("estimation" table, or the config itself)."""
    from georef_fg.config import EstimationConfig

    cfg = data.config
    raw = cfg.get("estimation") if isinstance(cfg.get("estimation"), dict) else cfg
    fields = set(EstimationConfig.model_fields)
    try:
        return EstimationConfig.model_validate({k: v for k, v in raw.items() if k in fields})
    except Exception as e:  # noqa: BLE001 - fall back to the defaults, but say so
        log.warning("summary.json config is not a valid estimation config (%s): using the defaults", e)
        data.notes.append(f"estimation config not readable from summary.json ({e}); defaults used for the clouds.")
        return EstimationConfig()


# ------------------------------------------------------------------------------------------------ clouds
def _epoch_points(dataset, cfg, epochs: int | None) -> tuple[FloatArray, list[FloatArray]]:
    """(times (K,), body points per epoch) exactly as the pipeline prepared them (read, calibrate, subsample)."""
    from georef_fg.pipeline import prepare_epochs

    eps = prepare_epochs(dataset, cfg, epochs)
    return np.array([e.time_s for e in eps], float), [np.asarray(e.points_b, float) for e in eps]


def _match(times_a: FloatArray, times_b: FloatArray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices (ia, ib) of the pairs of equal times (|dt| <= tol), both increasing."""
    j = np.clip(np.searchsorted(times_b, times_a), 0, max(len(times_b) - 1, 0))
    j0 = np.clip(j - 1, 0, None)
    pick = np.where(np.abs(times_b[j0] - times_a) < np.abs(times_b[j] - times_a), j0, j)
    ok = np.abs(times_b[pick] - times_a) <= tol
    return np.flatnonzero(ok), pick[ok]


def make_clouds(data: ResultsData, name: str, fmt: str = "laz", force: bool = False) -> CloudSet | None:
    """Clouds of estimator `name`: read clouds/<name>_*.<fmt> if present (and not force), else build them from
    the dataset's scans with the estimator's poses and the assignment re-run at those poses; None (with a
    note) when neither is possible."""
    root = data.root / "clouds"
    p_all, p_ass = root / f"{name}_all.{fmt}", root / f"{name}_assigned.{fmt}"
    if fmt in ("laz", "las") and p_all.is_file() and not force:
        to_local = data.frame.to_local
        pa = np.asarray(to_local(read_cloud(p_all).xyz), float)
        pas = np.asarray(to_local(read_cloud(p_ass).xyz), float) if p_ass.is_file() else None
        paths = {"all": p_all, **({"assigned": p_ass} if p_ass.is_file() else {})}
        planes, flags = _read_assignment_csv(root / f"{name}_assignment.csv", data.trajectories[name].times_s)
        return CloudSet(name, pa, pas, paths, planes, flags)
    ds = data.dataset()
    if ds is None:
        return None
    tr = data.trajectories[name]
    cfg = estimation_config(data)
    try:
        times, points_b = _epoch_points(ds, cfg, data.config.get("epochs_requested"))
    except Exception as e:  # noqa: BLE001
        log.warning("cannot prepare the epochs of %s: %s", getattr(ds, "root", ds), e)
        data.notes.append(f"point clouds skipped: the dataset's epochs could not be prepared ({e}).")
        return None
    dt = float(np.median(np.diff(times))) if len(times) > 1 else 1.0
    ia, ib = _match(tr.times_s, times, 0.25 * dt)
    pos, eul, cov = tr.positions_world()[ia], tr.euler_rad[ia], data.covariances[name][ia]
    pts_b = [points_b[j] for j in ib]
    assigned = n_planes = flags = None
    try:
        from georef_fg.objectspace.assignment import PlaneAssigner
        from georef_fg.pipeline import scanner_origin_b

        assigner = PlaneAssigner(ds.model, ds.dtm, cfg.assignment, cfg.measurement,
                                 constraint_facades=tuple(cfg.constraints.facades),
                                 ray_origin_b=scanner_origin_b(ds))
        assigned, n_planes, flags = assign_with_poses(assigner, pts_b, pos, eul, cov)
    except Exception as e:  # noqa: BLE001 - the "all" cloud is still useful
        log.warning("re-assignment for the clouds failed: %s", e)
        data.notes.append(f"assigned-points cloud skipped: the assignment failed ({e}).")
    paths = write_estimator_clouds(data.root, name, pts_b, pos, eul, ds.frame, assigned, tr.times_s[ia], fmt)
    all_w, _ = transform_epoch_points(pts_b, pos, eul)
    ass_w = np.vstack(assigned) if assigned else None
    full_planes = full_flags = None
    if n_planes is not None:
        full_planes = np.full(tr.epochs, np.nan)
        full_planes[ia] = n_planes
        full_flags = np.zeros(tr.epochs, dtype=bool)
        full_flags[ia] = flags
        paths["assignment"] = _write_assignment_csv(root / f"{name}_assignment.csv", tr.times_s[ia],
                                                    [len(a) for a in assigned], n_planes, flags)
    return CloudSet(name, all_w, ass_w, paths, full_planes, full_flags)


def _write_assignment_csv(path: Path, times, n_points, n_planes, flags) -> Path:
    """clouds/<name>_assignment.csv: the re-assignment at the estimated poses, per epoch (kept so that a
    rebuilt report shows the same constraint flag without re-running the assignment)."""
    from georef_fg.io.results import atomic_write_text

    lines = ["time,n_points,n_planes,constraint_active"] + [
        f"{t:.6f},{int(a)},{int(b)},{int(bool(c))}" for t, a, b, c in zip(times, n_points, n_planes, flags)]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def _read_assignment_csv(path: Path, times) -> tuple[np.ndarray | None, np.ndarray | None]:
    if not path.is_file():
        return None, None
    try:
        a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError:
        log.warning("ignoring unreadable %s", path)
        return None, None
    planes = np.full(len(times), np.nan)
    flags = np.zeros(len(times), dtype=bool)
    if len(a):
        ia, ib = _match(np.asarray(times, float), a[:, 0], 1e-4)
        planes[ia] = a[ib, 2]
        flags[ia] = a[ib, 3] > 0.5
    return planes, flags


# ----------------------------------------------------------------------------------------------- figures
def _facades(model) -> list | None:
    return None if model is None else list(getattr(model, "facades", []) or [])


def make_figures(data: ResultsData, clouds: CloudSet | None = None) -> list[FigureInfo]:
    """Write every figure the data allows into RESULTS_DIR/figures; returns them in report order."""
    out = data.root / "figures"
    figs: list[FigureInfo] = []
    names = data.names
    primary = primary_estimator(data)
    t0 = min(float(tr.times_s[0]) for tr in data.trajectories.values() if tr.epochs)
    ds = data.dataset()

    # Fig. 5.12: plan view
    lines = {n: data.trajectories[n].positions_world() for n in names if n != "pose"}
    if not lines:
        lines = {n: data.trajectories[n].positions_world() for n in names}
    ref_xy = data.reference.xyz[:, :2] if data.reference is not None else None
    origin = getattr(data.frame, "origin", None)
    origin_label = "" if origin is None else f"origin E {origin[0]:.1f}, N {origin[1]:.1f}"
    p = F.plot_plan_view(out / "plan_view.png", lines, _facades(getattr(ds, "model", None)),
                         getattr(ds, "dtm", None), ref_xy, origin_label=origin_label,
                         pose_xy=data.trajectories["pose"].positions_world() if "pose" in data.trajectories
                         else None,
                         start_end_xy=(data.reference.xyz if data.reference is not None
                                       else data.trajectories[primary].positions_world()))
    figs.append(FigureInfo("plan_view", p, "Plan view of the estimated trajectories over the LoD-2 walls, "
                           "roof footprints and the DTM (cf. thesis Fig. 5.12)."
                           + ("" if ds is not None else " No dataset available: model and DTM not drawn.")))

    # Fig. 5.13 / 5.16: point clouds
    if clouds is not None and len(clouds.points_all):
        p = F.plot_point_clouds(out / f"clouds_{clouds.name}.png", clouds.points_all, clouds.points_assigned,
                                title=f"Point clouds transformed with the {clouds.name} poses",
                                travel_direction_deg=_travel_direction_deg(data.trajectories[clouds.name]))
        figs.append(FigureInfo("clouds", p, f"Points of all epochs transformed with the {clouds.name} poses: "
                               "(a) all subsampled points, (b) only the points assigned to model planes and DTM "
                               "cells; colour = altitude (cf. thesis Fig. 5.13/5.16)."))

    # Fig. 5.14: pose change and sigmas of the primary estimator
    tr = data.trajectories[primary]
    p = F.plot_pose_change(out / f"pose_change_{primary}.png", tr.times_s, tr.positions_world(), tr.euler_deg,
                           tr.sigma_xyz_m, tr.sigma_euler_deg, tr.n_planes, primary)
    figs.append(FigureInfo("pose_change", p, f"{primary}: change of the pose since the first epoch and its "
                           "estimated standard deviations; grey: number of assigned planes (cf. thesis Fig. 5.14)."))

    # Fig. 5.15 (a): the pose information's change over time
    if "pose" in data.trajectories:
        trp = data.trajectories["pose"]
        p = F.plot_pose_change(out / "pose_change_pose.png", trp.times_s, trp.positions_world(),
                               trp.euler_deg, trp.sigma_xyz_m, trp.sigma_euler_deg, None, "pose information")
        figs.append(FigureInfo("pose_change_pose", p, "Pose information: change since the first epoch and "
                               "its standard deviations (cf. thesis Fig. 5.15 a)."))

    if data.errors:
        # Fig. 5.15 (b, c): pose information (and LKF) against the laser tracker
        dev = {n: (data.trajectories[n].times_s, data.errors[n]) for n in ("pose", "lkf") if n in data.errors}
        if dev:
            p = F.plot_reference_deviation(out / "pose_information_deviation.png", dev, t0=t0,
                                           title="Deviation of the pose information from the laser tracker")
            figs.append(FigureInfo("pose_information_deviation", p, "Deviation of the pose information (pose) "
                                   "and of the LKF on it from the laser-tracker reflector position, per axis "
                                   "(cf. thesis Fig. 5.15 b, c)."))

        # Fig. 5.17 / 5.18: cumulative RMSE
        series = {n: (data.trajectories[n].times_s, cumulative_rmse(data.errors[n])) for n in names}
        secondary = _secondary(data, primary, clouds)
        p = F.plot_cumulative_rmse(out / "cumulative_rmse.png", series, secondary, t0=t0)
        figs.append(FigureInfo("cumulative_rmse", p, "Cumulative RMSE of the reflector position against the "
                               f"laser tracker over time, per axis and estimator; grey: {secondary[2]} "
                               f"({primary}) (cf. thesis Fig. 5.17/5.18). The last value of each curve is the "
                               "RMSE in the table."))
        _add_degeneracy_figure(data, out, figs, t0)

        # filter vs smoother with +-3 sigma
        pair = [n for n in (_first(FILTERS, data.errors), _first(SMOOTHERS, data.errors)) if n]
        if pair:
            band = {n: (data.trajectories[n].times_s, data.errors[n], data.trajectories[n].sigma_xyz_m)
                    for n in pair}
            p = F.plot_error_bands(out / "error_bands.png", band, t0=t0,
                                   title="Position error with ±3σ bands: " + " vs ".join(pair))
            figs.append(FigureInfo("error_bands", p, "Reflector position error against the laser tracker with "
                                   "the estimated ±3σ bounds (dashed) of the position: " + " (filter) vs ".join(pair)
                                   + (" (smoother)." if len(pair) == 2 else ".")
                                   + " The y range is set by the epochs after the start-up."))

        # NEES
        from georef_fg.evaluation.metrics import chi2_interval

        nees = {n: (data.trajectories[n].times_s, data.nees[n]) for n in names if n in data.nees}
        if nees:
            p = F.plot_nees(out / "nees.png", nees, 3, chi2_interval(3, 0.95), 0.95, t0=t0,
                            title="NEES of the reflector position")
            figs.append(FigureInfo("nees", p, "NEES of the reflector position (3 dof) against the laser tracker "
                                   "with the two-sided 95 % chi-square interval; inside in about 95 % of the "
                                   "epochs for a consistent estimator."))
    else:
        _add_degeneracy_figure(data, out, figs, t0)
    return figs


def degeneracy_series(data: ResultsData) -> dict[str, tuple[FloatArray, tuple[str, ...]]]:
    """name -> (times_s, degenerate_axes labels) of the estimators whose epochs were analysed (summary entry
    "degenerate_epochs", or any non-empty label in the CSV), in report order."""
    est = data.summary.get("estimators") or {}
    out = {}
    for n in data.names:
        labels = data.trajectories[n].degenerate_axes
        if labels is not None and ("degenerate_epochs" in (est.get(n) or {}) or any(labels)):
            out[n] = (data.trajectories[n].times_s, labels)
    return out


def _add_degeneracy_figure(data: ResultsData, out: Path, figs: list[FigureInfo], t0: float) -> None:
    series = degeneracy_series(data)
    if not series:
        return
    p = F.plot_degeneracy(out / "degeneracy.png", series, t0=t0)
    figs.append(FigureInfo("degeneracy", p, "Pose axes that the planes assigned in an epoch leave weakly "
                           "constrained (eigen-analysis of the information of the point-to-plane rows at the "
                           "estimated pose, without the motion model or the pose information; CSV column "
                           "degenerate_axes), one row per axis and estimator; right: share of the epochs. An "
                           "epoch without assigned points is weak in all six axes."))


def _travel_direction_deg(tr) -> float | None:
    """Angle (deg, from east, counter-clockwise) of the overall horizontal direction of travel."""
    p = tr.positions_world()
    if len(p) < 2:
        return None
    d = p[-1, :2] - p[0, :2]
    return float(np.degrees(np.arctan2(d[1], d[0]))) if np.linalg.norm(d) > 0.5 else None


def _first(order, available) -> str | None:
    return next((n for n in order if n in available), None)


def _secondary(data: ResultsData, primary: str, clouds: CloudSet | None) -> tuple[Any, Any, str, bool]:
    """The second axis of Fig. 5.17/5.18: the constraint flag when constraint facades are configured
    (CSV column `constraint_active`, else from the re-assignment for the clouds), else assigned planes."""
    tr = data.trajectories[primary]
    cfg = data.config.get("estimation", data.config) if isinstance(data.config, dict) else {}
    has_constraint = bool(((cfg or {}).get("constraints") or {}).get("facades"))
    if has_constraint:
        if "constraint_active" in tr.extra:
            return tr.times_s, tr.extra["constraint_active"] > 0.5, "constraint active", True
        if clouds is not None and clouds.name == primary and clouds.constraint_active is not None:
            return tr.times_s, clouds.constraint_active, "constraint active", True
    return tr.times_s, tr.n_planes, "assigned planes", False
