"""Trajectories as CSV (documented columns) and TUM text files.

CSV (comma separated, one header row, '#' lines ignored), columns in this order:
  time                      s (GPS time or time since start; strictly increasing)
  east, north, up           m (the caller's frame: project CRS in results files, world ENU internally)
  omega_deg, phi_deg, kappa_deg   degrees, R = Rz(kappa) Ry(phi) Rx(omega), body -> world
  [sigma_east, sigma_north, sigma_up, sigma_omega_deg, sigma_phi_deg, sigma_kappa_deg]   optional, m / deg
  [any further numeric columns, e.g. n_points, n_planes]   kept in Trajectory.extra
TUM: `t tx ty tz qx qy qz qw` per line (space separated, '#' comments), quaternion of R body -> world,
Hamilton convention, scalar last.
Time stamps that do not strictly increase (or NaN values) raise DataError naming the file and the line.
"""
from __future__ import annotations

import csv
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from georef_fg.conventions import (FloatArray, euler_to_matrix, matrix_to_euler, matrix_to_quaternion,
                                  quaternion_to_matrix)
from georef_fg.errors import DataError

log = logging.getLogger(__name__)

POSE_COLUMNS = ("time", "east", "north", "up", "omega_deg", "phi_deg", "kappa_deg")
SIGMA_COLUMNS = ("sigma_east", "sigma_north", "sigma_up", "sigma_omega_deg", "sigma_phi_deg", "sigma_kappa_deg")


@dataclass(frozen=True)
class Trajectory:
    """times_s (K,); t (K,3) m; theta (K,3) rad (omega, phi, kappa); sigmas (K,6) [m, m, m, rad, rad, rad]
    or None; extra: further columns by name, each (K,)."""

    times_s: FloatArray
    t: FloatArray
    theta: FloatArray
    sigmas: FloatArray | None = None
    extra: dict[str, FloatArray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(len(self.times_s))


def _check_times(times: FloatArray, path: Path, first_line: int | list[int]) -> None:
    lines = first_line if isinstance(first_line, list) else [first_line + i for i in range(len(times))]
    bad = np.nonzero(~np.isfinite(times))[0]
    if bad.size:
        raise DataError(f"line {lines[bad[0]]}: time is not a finite number", path)
    d = np.diff(times)
    bad = np.nonzero(d <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        what = "duplicate" if d[bad[0]] == 0 else "non-monotonic"
        raise DataError(f"line {lines[i]}: {what} time {times[i]!r} after {times[i - 1]!r} (times must "
                        "strictly increase)", path)


def _as_arrays(times_s: ArrayLike, t: ArrayLike, theta: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    T = np.asarray(times_s, dtype=float).reshape(-1)
    P = np.asarray(t, dtype=float).reshape(-1, 3)
    A = np.asarray(theta, dtype=float).reshape(-1, 3)
    if not (len(T) == len(P) == len(A)):
        raise ValueError(f"times ({len(T)}), positions ({len(P)}) and angles ({len(A)}) differ in length")
    return T, P, A


def write_trajectory_csv(path: str | Path, times_s: ArrayLike, t: ArrayLike, theta: ArrayLike,
                         sigmas: ArrayLike | None = None, extra: dict[str, ArrayLike] | None = None) -> Path:
    """Write poses (theta in rad, written in degrees; sigmas (K,6) in m/rad, written in m/deg)."""
    path = Path(path)
    T, P, A = _as_arrays(times_s, t, theta)
    cols = [T, P[:, 0], P[:, 1], P[:, 2], *np.rad2deg(A).T]
    names = list(POSE_COLUMNS)
    fmts = ["%.9f", "%.6f", "%.6f", "%.6f", "%.9f", "%.9f", "%.9f"]
    if sigmas is not None:
        S = np.asarray(sigmas, dtype=float).reshape(-1, 6).copy()
        S[:, 3:] = np.rad2deg(S[:, 3:])
        cols += list(S.T)
        names += list(SIGMA_COLUMNS)
        fmts += ["%.6g"] * 6
    for name, values in (extra or {}).items():
        v = np.asarray(values).reshape(-1)
        cols.append(v)
        names.append(name)
        fmts.append("%d" if np.issubdtype(v.dtype, np.integer) else "%.9g")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        fh.write(",".join(names) + "\n")
        for i in range(len(T)):
            fh.write(",".join(f % c[i] for f, c in zip(fmts, cols)) + "\n")
    return path


def read_trajectory_csv(path: str | Path) -> Trajectory:
    """Read a trajectory CSV (see the module docstring); DataError for missing columns, bad numbers or
    times that do not strictly increase, naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise DataError("no such trajectory file", path)
    with open(path, newline="", encoding="utf-8", errors="replace") as fh:
        rows = [(i + 1, r) for i, r in enumerate(csv.reader(fh)) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise DataError("empty trajectory file (no header row)", path)
    header = [h.strip() for h in rows[0][1]]
    missing = [c for c in POSE_COLUMNS if c not in header]
    if missing:
        raise DataError(f"missing column(s) {', '.join(missing)} (expected {', '.join(POSE_COLUMNS)})", path)
    body = rows[1:]
    lines = [ln for ln, _ in body]
    data = np.empty((len(body), len(header)))
    for k, (ln, r) in enumerate(body):
        if len(r) != len(header):
            raise DataError(f"line {ln}: {len(r)} values for {len(header)} columns", path)
        try:
            data[k] = [float(v) for v in r]
        except ValueError as exc:
            raise DataError(f"line {ln}: not a number ({exc})", path) from exc
    col = {h: data[:, j] for j, h in enumerate(header)}
    times = col["time"]
    _check_times(times, path, lines)
    P = np.column_stack([col["east"], col["north"], col["up"]])
    A = np.deg2rad(np.column_stack([col["omega_deg"], col["phi_deg"], col["kappa_deg"]]))
    bad = np.nonzero(~np.all(np.isfinite(np.hstack([P, A])), axis=1))[0]
    if bad.size:
        raise DataError(f"line {lines[bad[0]]}: NaN or infinite pose value", path)
    sig = None
    if all(c in col for c in SIGMA_COLUMNS):
        sig = np.column_stack([col[c] for c in SIGMA_COLUMNS])
        sig[:, 3:] = np.deg2rad(sig[:, 3:])
    used = set(POSE_COLUMNS) | (set(SIGMA_COLUMNS) if sig is not None else set())
    extra = {h: col[h] for h in header if h not in used}
    return Trajectory(times, P, A, sig, extra)




def write_tum(path: str | Path, times_s: ArrayLike, t: ArrayLike, theta: ArrayLike) -> Path:
    """Write `t tx ty tz qx qy qz qw` lines (theta rad -> quaternion of R body -> world)."""
    path = Path(path)
    T, P, A = _as_arrays(times_s, t, theta)
    q = matrix_to_quaternion(euler_to_matrix(A)) if len(A) else np.zeros((0, 4))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fh.write("# timestamp tx ty tz qx qy qz qw\n")
        for i in range(len(T)):
            fh.write(f"{T[i]:.9f} {P[i, 0]:.6f} {P[i, 1]:.6f} {P[i, 2]:.6f} "
                     f"{q[i, 0]:.12f} {q[i, 1]:.12f} {q[i, 2]:.12f} {q[i, 3]:.12f}\n")
    return path


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory -> Trajectory (theta from the quaternions; no sigmas)."""
    path = Path(path)
    if not path.is_file():
        raise DataError("no such trajectory file", path)
    lines: list[int] = []
    vals: list[list[float]] = []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for ln, text in enumerate(fh, start=1):
            s = text.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.replace(",", " ").split()
            if len(parts) != 8:
                raise DataError(f"line {ln}: {len(parts)} values, TUM needs 8 (t tx ty tz qx qy qz qw)", path)
            try:
                vals.append([float(p) for p in parts])
            except ValueError as exc:
                raise DataError(f"line {ln}: not a number ({exc})", path) from exc
            lines.append(ln)
    if not vals:
        raise DataError("empty TUM trajectory file", path)
    D = np.asarray(vals)
    _check_times(D[:, 0], path, lines)
    bad = np.nonzero(~np.all(np.isfinite(D), axis=1) | (np.linalg.norm(D[:, 4:], axis=1) < 1e-12))[0]
    if bad.size:
        raise DataError(f"line {lines[bad[0]]}: NaN value or zero quaternion", path)
    theta = matrix_to_euler(quaternion_to_matrix(D[:, 4:]))
    return Trajectory(D[:, 0], D[:, 1:4], theta.reshape(-1, 3))


__all__ = ["POSE_COLUMNS", "SIGMA_COLUMNS", "Trajectory", 
           "read_trajectory_csv", "read_tum", "write_trajectory_csv", "write_tum"]
