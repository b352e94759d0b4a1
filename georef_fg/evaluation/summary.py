"""Evaluate a results directory from its files and format the summary table.

`evaluate_results_dir` is the single evaluation path: `georef-fg run` writes the trajectories and then calls
it, and `georef-fg evaluate` calls it again (optionally with another reference file), so both give the same
numbers. It reads (see georef_fg.io.results): summary.json, trajectory_<name>.csv, covariance_<name>.npy
(full covariances for the NEES; without it the CSV's standard deviations are used as a diagonal),
reference.csv (or the dataset's reference), truth.csv (simulation). Estimated constraint-facade planes
(summary "constraint_planes") are compared with the true facade when the results are simulated (truth.csv) and
the dataset with its truth/true_world.ply is still at summary["config"]["dataset_path"] (evaluation.planes).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from georef_fg.errors import DataError
from georef_fg.evaluation.metrics import evaluate_estimate
from georef_fg.evaluation.planes import FacadeTruth, evaluate_constraint_planes, evaluate_model_planes
from georef_fg.evaluation.reference import Reference, Truth
from georef_fg.io import results as rio

log = logging.getLogger(__name__)

#: Keys evaluate_results_dir (re)computes; everything else in an estimator's entry is kept.
METRIC_KEYS = ("rmse_m", "along_cross_rmse_m", "max_abs_error_m", "nees", "reference_epochs", "truth_epochs",
               "truth_rmse_m", "orientation_rmse_deg", "truth_nees", "mean_sigma_m", "mean_sigma_deg",
               "nees_share_95")


class _IdentityFrame:
    """Used when a results directory has no frame: coordinates are local already."""

    def to_local(self, xyz):
        return np.asarray(xyz, float)

    def to_project(self, enu):
        return np.asarray(enu, float)


def frame_from_summary(summary: dict[str, Any]):
    """The LocalFrame recorded in summary["config"]["frame"] (identity when none was recorded)."""
    d = (summary.get("config") or {}).get("frame")
    if not d:
        return _IdentityFrame()
    from georef_fg.crs import LocalFrame

    return LocalFrame.from_dict(d)


def _load_reference(results_dir: Path, summary: dict[str, Any], frame, reference: Path | None
                    ) -> tuple[Reference | None, str | None]:
    lever = (summary.get("config") or {}).get("reference_lever_arm_b")
    path = reference if reference is not None else results_dir / "reference.csv"
    if path.is_file():
        if lever is None:
            log.warning("no reflector lever arm recorded in summary.json: using (0, 0, 0)")
            lever = [0.0, 0.0, 0.0]
        t, xyz = rio.read_reference_csv(path)
        return Reference(t, np.asarray(frame.to_local(xyz), float), np.asarray(lever, float)), str(path)
    if reference is not None:
        raise DataError("reference file not found", reference)
    ds_path = (summary.get("config") or {}).get("dataset_path")
    if ds_path and Path(ds_path).exists():
        from georef_fg.io.dataset import load_dataset

        ds = load_dataset(Path(ds_path))
        if ds.reference is not None:
            return Reference.from_track(ds.reference), str(ds_path)
    return None, None


def _load_truth(results_dir: Path, frame) -> Truth | None:
    path = results_dir / "truth.csv"
    if not path.is_file():
        return None
    tab = rio.read_trajectory_csv(path)
    return Truth(tab.times_s, np.asarray(frame.to_local(tab.xyz), float), np.radians(tab.euler_deg))


def evaluate_trajectory_files(results_dir: Path, name: str, frame, reference: Reference | None,
                              truth: Truth | None) -> dict[str, Any]:
    """Metrics of one estimator from its files (see evaluate_estimate), plus mean sigmas."""
    csv_path, _, cov_path = rio.trajectory_paths(results_dir, name)
    tab = rio.read_trajectory_csv(csv_path)
    out: dict[str, Any] = {}
    if len(tab) == 0:
        return out
    cov = rio.read_covariances(cov_path)
    if cov is None or cov.shape != (len(tab), 6, 6):
        s = tab.sigmas.copy()
        s[:, 3:] = np.radians(s[:, 3:])
        cov = np.einsum("ki,ij->kij", s ** 2, np.eye(6))
    positions = np.asarray(frame.to_local(tab.xyz), float)
    out.update(evaluate_estimate(tab.times_s, positions, np.radians(tab.euler_deg), cov, reference, truth,
                                 to_project=frame.to_project))
    out["mean_sigma_m"] = {a: float(np.mean(tab.sigmas[:, i])) for i, a in enumerate(("east", "north", "up"))}
    out["mean_sigma_deg"] = {a: float(np.mean(tab.sigmas[:, 3 + i]))
                             for i, a in enumerate(("omega", "phi", "kappa"))}
    if "nees" in out:
        out["nees_share_95"] = out["nees"]["share_inside"]
    return out


def evaluate_results_dir(results_dir: str | Path, reference: str | Path | None = None) -> dict[str, Any]:
    """Re-read every trajectory of a results directory, evaluate it, rewrite summary.json; returns the summary.

    reference: a CSV `time, east, north, up` (project CRS) of the reflector; default: the directory's
    reference.csv (the dataset's laser tracker) or the dataset's own reference.
    """
    d = Path(results_dir)
    summary = rio.read_summary(d)
    frame = frame_from_summary(summary)
    ref, ref_source = _load_reference(d, summary, frame, None if reference is None else Path(reference))
    truth = _load_truth(d, frame)
    estimators: dict[str, Any] = summary.setdefault("estimators", {})
    names = list(estimators) + [n for n in rio.list_trajectories(d) if n not in estimators]
    facade_truth = FacadeTruth((summary.get("config") or {}).get("dataset_path") if truth is not None else None)
    for name in names:
        entry = estimators.setdefault(name, {})
        for k in METRIC_KEYS:
            entry.pop(k, None)
        if entry.get("constraint_planes"):
            evaluate_constraint_planes(entry["constraint_planes"], facade_truth)
        if entry.get("model_planes"):
            evaluate_model_planes(entry["model_planes"], facade_truth)
        if not rio.trajectory_paths(d, name)[0].is_file():
            continue
        entry.update(evaluate_trajectory_files(d, name, frame, ref, truth))
    summary["evaluation"] = {"reference": ref_source, "truth": truth is not None,
                             "lever_arm_b": None if ref is None else ref.lever_arm_b.tolist()}
    rio.write_summary(d, summary)
    return summary


def _cm(rmse: dict[str, Any] | None, axis: str) -> str:
    v = (rmse or {}).get(axis)
    if not isinstance(v, (int, float)):
        return f"{'-':>8}"
    cm = 100.0 * v
    return f" {cm:7.2f}" if abs(cm) < 9999.995 else f" {cm:7.1e}"  # a diverged run keeps the columns


def _num(v: Any, fmt: str, width: int) -> str:
    return format(v, fmt).rjust(width) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-".rjust(width)


def format_summary_table(summary: dict[str, Any]) -> str:
    """Fixed-width table: estimator, RMSE E/N/U/3D (cm), runtime (s), real-time factor, mean points/planes,
    NEES share in the 95 % interval. Without a reference the RMSE against the simulated truth is shown
    (marked *). Failed estimators are listed with their error."""
    head = (f"{'estimator':<15}{'E cm':>8}{'N cm':>8}{'U cm':>8}{'3D cm':>8}{'runtime s':>11}{'RT x':>8}"
            f"{'points':>8}{'planes':>8}{'NEES95':>8}")
    lines = [head, "-" * len(head)]
    vs_truth = False
    for name, e in (summary.get("estimators") or {}).items():
        if e.get("error"):
            lines.append(f"{name:<15}failed: {e['error']}")
            continue
        rmse, label = e.get("rmse_m"), name
        if not rmse and e.get("truth_rmse_m"):
            rmse, label, vs_truth = e["truth_rmse_m"], name + "*", True
        lines.append(f"{label:<15}{_cm(rmse, 'east')}{_cm(rmse, 'north')}{_cm(rmse, 'up')}{_cm(rmse, '3d')}"
                     f"{_num(e.get('runtime_s'), '.2f', 11)}{_num(e.get('realtime_factor'), '.1f', 8)}"
                     f"{_num(e.get('mean_assigned_points'), '.0f', 8)}{_num(e.get('mean_assigned_planes'), '.1f', 8)}"
                     f"{_num(e.get('nees_share_95'), '.2f', 8)}")
    if vs_truth:
        lines.append("* no reference: RMSE of the body origin against the simulated truth")
    for name, e in (summary.get("estimators") or {}).items():
        for fid, pl in (e.get("constraint_planes") or {}).items():
            if isinstance(pl.get("angle_deg"), (int, float)):
                lines.append(f"constraint plane {fid} ({name}): {100 * pl['distance_m']:+.2f} cm at the true "
                             f"facade's centre (max {100 * pl['max_distance_m']:.2f} cm), {pl['angle_deg']:.3f} deg")
        mp = e.get("model_planes")
        if mp and isinstance(mp.get("shift_rms_m"), (int, float)):
            txt = (f"model planes ({name}): {mp['n']} estimated, shift from the model RMS "
                   f"{100 * mp['shift_rms_m']:.2f} cm (max {100 * mp['shift_max_abs_m']:.2f} cm)")
            if isinstance(mp.get("shift_error_rms_m"), (int, float)):
                txt += (f"; true shifts RMS {100 * mp['true_shift_rms_m']:.2f} cm, estimate's error RMS "
                        f"{100 * mp['shift_error_rms_m']:.2f} cm over {mp['n_truth']}")
            lines.append(txt)
    pre = summary.get("preprocess_s")
    if isinstance(pre, (int, float)):
        lines.append(f"preprocessing (read, calibrate, subsample; shared): {pre:.2f} s")
    return "\n".join(lines)
