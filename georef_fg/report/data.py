"""Load a results directory for the report: summary.json, trajectory_<name>.csv, the reference, errors.

Everything here reads files of RESULTS_DIR (ARCHITECTURE.md "Results on disk", georef_fg.io.results):
summary.json, trajectory_<name>.csv, covariance_<name>.npy, reference.csv, truth.csv; and, where the figures need
the model, DTM or scans, the dataset named by ``summary["config"]["dataset_path"]`` (loaded on demand).
Errors and NEES are computed exactly as georef_fg.evaluation does, so the curves end at summary.json's values.

Frames: trajectory CSVs are in project-CRS coordinates (east, north, up; metres) with Euler angles in degrees
in the world (local ENU) frame; ``Trajectory.local`` gives the positions in the local ENU frame of the dataset.
Errors against the reference are differences in project-CRS axes (east, north, up), like summary.json's RMSE.
"""
from __future__ import annotations

import csv
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from georef_fg.conventions import FloatArray
from georef_fg.errors import DataError

log = logging.getLogger(__name__)

#: Columns of trajectory_<name>.csv (ARCHITECTURE.md); extra columns are kept in Trajectory.extra.
TRAJECTORY_COLUMNS = ("time", "east", "north", "up", "omega_deg", "phi_deg", "kappa_deg", "sigma_east",
                      "sigma_north", "sigma_up", "sigma_omega_deg", "sigma_phi_deg", "sigma_kappa_deg",
                      "n_points", "n_planes")
#: Text columns (not parsed as numbers): the weak axes per epoch (georef_fg.evaluation.degeneracy).
TEXT_COLUMNS = frozenset({"degenerate_axes"})
AXES = ("east", "north", "up")
#: Order in which estimators appear in tables and legends (unknown names follow, sorted).
ESTIMATOR_ORDER = ("pose", "lkf", "iekf", "isam2", "isam2-smoothed", "fixed-lag", "smoother")
FILTERS = ("isam2", "iekf", "lkf")
SMOOTHERS = ("smoother", "isam2-smoothed", "fixed-lag")


def order_names(names) -> list[str]:
    names = list(names)
    known = [n for n in ESTIMATOR_ORDER if n in names]
    return known + sorted(n for n in names if n not in ESTIMATOR_ORDER)


@dataclass(frozen=True)
class Trajectory:
    """One estimator's trajectory_<name>.csv; K epochs.

    times_s (K,); xyz (K,3) project CRS m; euler_deg (K,3) (omega, phi, kappa), world frame; sigma_xyz_m (K,3);
    sigma_euler_deg (K,3); n_points, n_planes (K,) int; local (K,3) world (local ENU) m, or None without a frame;
    extra: any further numeric columns by name (e.g. ``constraint_active``); degenerate_axes: K labels of the
    weakly constrained axes per epoch ("north;kappa", "" = none), None when the file has no such column.
    """

    name: str
    times_s: FloatArray
    xyz: FloatArray
    euler_deg: FloatArray
    sigma_xyz_m: FloatArray
    sigma_euler_deg: FloatArray
    n_points: np.ndarray
    n_planes: np.ndarray
    local: FloatArray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    degenerate_axes: tuple[str, ...] | None = None

    @property
    def epochs(self) -> int:
        return int(self.times_s.shape[0])

    @property
    def euler_rad(self) -> FloatArray:
        return np.radians(self.euler_deg)

    def positions_world(self) -> FloatArray:
        """(K,3) local ENU positions (the project coordinates themselves when no frame was available)."""
        return self.xyz if self.local is None else self.local


def read_trajectory(path: str | Path, frame=None) -> Trajectory:
    """Read a trajectory_<name>.csv (header line, comma separated; '#' lines ignored)."""
    p = Path(path)
    name = p.stem.removeprefix("trajectory_")
    try:
        with p.open(newline="") as fh:
            rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    except OSError as e:
        raise DataError(f"cannot read trajectory ({e})", p) from None
    if not rows:
        raise DataError("empty trajectory file", p)
    header = [h.strip() for h in rows[0]]
    missing = [c for c in TRAJECTORY_COLUMNS if c not in header]
    if missing:
        raise DataError(f"missing columns {missing} (expected {list(TRAJECTORY_COLUMNS)})", p)
    body = rows[1:]
    if any(len(r) != len(header) for r in body):
        raise DataError(f"rows with a number of values other than the header's {len(header)}", p)
    num = [i for i, h in enumerate(header) if h not in TEXT_COLUMNS]
    try:
        data = np.array([[float(r[i]) if r[i].strip() != "" else math.nan for i in num] for r in body],
                        dtype=float).reshape(-1, len(num))
    except ValueError as e:
        raise DataError(f"non-numeric value ({e})", p) from None
    col = {header[i]: data[:, j] for j, i in enumerate(num)}
    text = {h: tuple(r[i].strip() for r in body) for i, h in enumerate(header) if h in TEXT_COLUMNS}
    xyz = np.column_stack([col["east"], col["north"], col["up"]])
    local = None
    if frame is not None and len(xyz):
        local = np.asarray(frame.to_local(xyz), dtype=float)
    return Trajectory(
        name=name, times_s=col["time"], xyz=xyz,
        euler_deg=np.column_stack([col["omega_deg"], col["phi_deg"], col["kappa_deg"]]),
        sigma_xyz_m=np.column_stack([col["sigma_east"], col["sigma_north"], col["sigma_up"]]),
        sigma_euler_deg=np.column_stack([col["sigma_omega_deg"], col["sigma_phi_deg"], col["sigma_kappa_deg"]]),
        n_points=np.nan_to_num(col["n_points"]).astype(int), n_planes=np.nan_to_num(col["n_planes"]).astype(int),
        local=local, extra={h: col[h] for h in col if h not in TRAJECTORY_COLUMNS},
        degenerate_axes=text.get("degenerate_axes"))


def reference_errors(traj: Trajectory, reference, frame) -> FloatArray:
    """(K,3) estimated minus reference reflector position, project-CRS axes (m), NaN where the reference
    does not cover the epoch. Same computation as evaluation.metrics.evaluate_estimate (so the curves end
    at summary.json's RMSE). reference: evaluation.reference.Reference (world frame)."""
    from georef_fg.evaluation.reference import interpolate_positions, reflector_positions

    ccr = reflector_positions(traj.positions_world(), traj.euler_rad, reference.lever_arm_b)
    ref_xyz, valid = interpolate_positions(reference.times_s, reference.xyz, traj.times_s)
    err = np.asarray(frame.to_project(ccr), float) - np.asarray(frame.to_project(ref_xyz), float)
    err[~valid] = np.nan
    return err


def reference_nees(traj: Trajectory, reference, covariances: FloatArray) -> FloatArray:
    """(K,) NEES of the reflector position (3 dof) against J Sigma J^T, as in the evaluation; NaN where
    the reference does not cover the epoch. Errors in local ENU (the covariance's axes)."""
    from georef_fg.evaluation.metrics import nees
    from georef_fg.evaluation.reference import (interpolate_positions, reflector_covariances,
                                                reflector_positions)

    ccr = reflector_positions(traj.positions_world(), traj.euler_rad, reference.lever_arm_b)
    ref_xyz, valid = interpolate_positions(reference.times_s, reference.xyz, traj.times_s)
    out = np.full(traj.epochs, np.nan)
    if valid.any():
        C = reflector_covariances(traj.euler_rad[valid], np.asarray(covariances, float)[valid],
                                  reference.lever_arm_b)
        out[valid] = nees(ccr[valid] - ref_xyz[valid], C)
    return out


def cumulative_rmse(errors: FloatArray) -> FloatArray:
    """(K,3) errors -> (K,3) RMSE over epochs 1..k per axis, NaN epochs skipped (NaN until the first valid)."""
    e = np.asarray(errors, float)
    valid = np.isfinite(e)
    n = np.cumsum(valid, axis=0)
    s = np.cumsum(np.where(valid, e * e, 0.0), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt(s / np.maximum(n, 1)), np.nan)


def diagonal_covariances(traj: Trajectory) -> FloatArray:
    """(K,6,6) diagonal covariances (m, rad) from the CSV's standard deviations."""
    s = np.column_stack([traj.sigma_xyz_m, np.radians(traj.sigma_euler_deg)])
    return np.einsum("ki,ij->kij", s ** 2, np.eye(6))


@dataclass
class ResultsData:
    """Everything the report draws. summary: summary.json; trajectories by name; frame: the LocalFrame (or an
    identity frame); covariances (K,6,6) by name (file, else diagonal from the CSV); reference / truth:
    evaluation.reference.Reference / Truth (world frame) or None; errors (K,3) and nees (K,) by name;
    dataset: loaded on demand (dataset()) from summary["config"]["dataset_path"]."""

    root: Path
    summary: dict[str, Any]
    trajectories: dict[str, Trajectory]
    frame: Any
    covariances: dict[str, FloatArray] = field(default_factory=dict)
    reference: Any = None
    truth: Any = None
    errors: dict[str, FloatArray] = field(default_factory=dict)
    nees: dict[str, FloatArray] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    _dataset: Any = None
    _dataset_tried: bool = False

    @property
    def names(self) -> list[str]:
        return order_names(self.trajectories)

    @property
    def config(self) -> dict[str, Any]:
        return self.summary.get("config") or {}

    def dataset(self):
        """The dataset of the run (io.dataset.load_dataset), or None (with a note) when it cannot be read."""
        if self._dataset is not None or self._dataset_tried:
            return self._dataset
        self._dataset_tried = True
        dp = dataset_path(self.summary, self.root)
        if dp is None:
            self.notes.append("summary.json names no dataset_path: no model, DTM or point clouds.")
        elif not dp.exists():
            self.notes.append(f"dataset {dp} not found: no model, DTM or point clouds.")
        else:
            try:
                from georef_fg.io.dataset import load_dataset

                self._dataset = load_dataset(dp)
            except Exception as e:  # noqa: BLE001 - the report must still show what it can
                log.warning("cannot load dataset %s: %s", dp, e)
                self.notes.append(f"dataset {dp} could not be loaded ({e}): no model, DTM or point clouds.")
        return self._dataset


def dataset_path(summary: Mapping[str, Any], results_dir: Path) -> Path | None:
    raw = (summary.get("config") or {}).get("dataset_path")
    if not raw:
        return None
    p = Path(raw)
    return p if p.is_absolute() else (results_dir / p)


def load_results(results_dir: str | Path, dataset=None) -> ResultsData:
    """Read summary.json, every trajectory_<name>.csv (+ covariance_<name>.npy), reference.csv (else the
    dataset's laser tracker) and truth.csv of a results directory; compute errors and NEES per epoch."""
    from georef_fg.evaluation.reference import Reference, Truth
    from georef_fg.evaluation.summary import frame_from_summary
    from georef_fg.io import results as rio

    root = Path(results_dir)
    summary = rio.read_summary(root)
    frame = frame_from_summary(summary)
    data = ResultsData(root, summary, {}, frame)
    if dataset is not None:
        data._dataset, data._dataset_tried = dataset, True
    for name in rio.list_trajectories(root):
        csv_path, _, cov_path = rio.trajectory_paths(root, name)
        tr = read_trajectory(csv_path, frame)
        data.trajectories[name] = tr
        cov = rio.read_covariances(cov_path)
        data.covariances[name] = cov if cov is not None and cov.shape == (tr.epochs, 6, 6) \
            else diagonal_covariances(tr)
    if not data.trajectories:
        raise DataError("no trajectory_<name>.csv in the results directory", root)
    ref_csv = root / "reference.csv"
    if ref_csv.is_file():
        lever = data.config.get("reference_lever_arm_b") or [0.0, 0.0, 0.0]
        t, xyz = rio.read_reference_csv(ref_csv)
        data.reference = Reference(t, np.asarray(frame.to_local(xyz), float), np.asarray(lever, float))
    else:
        ds = data.dataset()
        if ds is not None and getattr(ds, "reference", None) is not None:
            data.reference = Reference.from_track(ds.reference)
    if (root / "truth.csv").is_file():
        tab = rio.read_trajectory_csv(root / "truth.csv")
        data.truth = Truth(tab.times_s, np.asarray(frame.to_local(tab.xyz), float), np.radians(tab.euler_deg))
    if data.reference is not None:
        for name, tr in data.trajectories.items():
            data.errors[name] = reference_errors(tr, data.reference, frame)
            data.nees[name] = reference_nees(tr, data.reference, data.covariances[name])
    else:
        data.notes.append("no laser-tracker reference: no error, RMSE or NEES figures.")
    return data
