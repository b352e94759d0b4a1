"""The results directory on disk (ARCHITECTURE.md "Results on disk"): writers and readers.

Files (all written atomically: a temporary file in the same folder, then `os.replace`):
- `summary.json`: {"dataset", "config", "version", "preprocess_s", "estimators": {name: {...}}}; no NaN
  (non-finite numbers are written as null).
- `trajectory_<name>.csv`: columns TRAJECTORY_COLUMNS (ARCHITECTURE.md's 15, first and in this order), then
  EXTRA_TRAJECTORY_COLUMNS: `degenerate_axes`, the pose axes the epoch's assigned planes leave weakly
  constrained (georef_fg.evaluation.degeneracy), e.g. `north;kappa`, empty when none or not analysed (lkf,
  pose, truth); `n_rejected`, the epoch's points the assignment did not assign (outside every gate and
  polygon, or removed by the MAD, surface, ambiguity or minimum-support tests); `n_downweighted`, observations the estimator's robust step down-weighted or removed (IEKF: points
  and pose blocks dropped by its innovation gate; graph estimators: robust factors whose kernel acts at the
  solution, georef_fg.estimators.graph.robust_weights) - both integers, empty for estimators without them
  (lkf, pose, truth); positions in the PROJECT CRS (metres), angles in degrees; the standard deviations are
  those of the estimator in the local ENU axes (m, deg). Readers accept files without the extra columns.
- `trajectory_<name>.tum`: `t tx ty tz qx qy qz qw` (TUM format, space separated, no header), positions in the
  project CRS, quaternion of R(theta) body -> local ENU world, Hamilton convention, qw >= 0.
- `covariance_<name>.npy`: (K, 6, 6) float64 covariances [e, n, u, omega, phi, kappa] (m, rad), local ENU;
  used by the NEES evaluation (the CSV has only the standard deviations).
- `reference.csv`: the laser-tracker reference `time, east, north, up` (project CRS) — the same format
  `georef-fg evaluate --reference FILE` accepts; `truth.csv` (simulation only): the true trajectory in the
  trajectory CSV format.

Orientation note: omega/phi/kappa (and the TUM quaternion) refer to the local ENU axes at the project origin,
not to the project CRS's grid axes (they differ by the meridian convergence, well below 0.1 deg over a project).
"""
from __future__ import annotations

import io
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from georef_fg.conventions import (FloatArray, euler_to_matrix, matrix_to_euler, matrix_to_quaternion,
                                  quaternion_to_matrix)
from georef_fg.errors import DataError

TRAJECTORY_COLUMNS = ("time", "east", "north", "up", "omega_deg", "phi_deg", "kappa_deg",
                      "sigma_east", "sigma_north", "sigma_up", "sigma_omega_deg", "sigma_phi_deg",
                      "sigma_kappa_deg", "n_points", "n_planes")
#: Written after TRAJECTORY_COLUMNS; optional when reading (older files lack them).
DEGENERATE_AXES_COLUMN = "degenerate_axes"
#: per-epoch robustness diagnostics (integer counts, empty when the estimator has none)
COUNT_COLUMNS = ("n_rejected", "n_downweighted")
EXTRA_TRAJECTORY_COLUMNS = (DEGENERATE_AXES_COLUMN,) + COUNT_COLUMNS
#: Columns holding text (or possibly empty counts), not numbers: parsed by the readers themselves.
TEXT_COLUMNS = frozenset({DEGENERATE_AXES_COLUMN, *COUNT_COLUMNS})
REFERENCE_COLUMNS = ("time", "east", "north", "up")
SUMMARY_FILE = "summary.json"


# --------------------------------------------------------------------------------------------- atomic writes
def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` via a temporary file in the same folder and os.replace (never a half file)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)          # mkstemp makes 0600 files; results are for everyone to read
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return p


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


# ------------------------------------------------------------------------------------------- trajectory table
@dataclass(frozen=True)
class TrajectoryTable:
    """One trajectory as stored in `trajectory_<name>.csv`; K rows.

    times_s (K,); xyz (K,3) PROJECT CRS m; euler_deg (K,3) (omega, phi, kappa) deg w.r.t. local ENU;
    sigmas (K,6) [e, n, u (m), omega, phi, kappa (deg)] in the local ENU axes; n_points, n_planes (K,) int;
    degenerate_axes: K labels like "north;kappa" ("" = none), or None (not analysed: written as empty);
    n_rejected, n_downweighted: (K,) int counts (COUNT_COLUMNS) or None (not available: written as empty).
    """

    times_s: FloatArray
    xyz: FloatArray
    euler_deg: FloatArray
    sigmas: FloatArray
    n_points: np.ndarray
    n_planes: np.ndarray
    degenerate_axes: tuple[str, ...] | None = None
    n_rejected: np.ndarray | None = None
    n_downweighted: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.times_s.shape[0])


def trajectory_table(times_s: FloatArray, xyz_project: FloatArray, euler_rad: FloatArray,
                     covariances: FloatArray | None, n_points: np.ndarray | None = None,
                     n_planes: np.ndarray | None = None,
                     degenerate_axes: Sequence[str] | None = None, n_rejected: np.ndarray | None = None,
                     n_downweighted: np.ndarray | None = None) -> TrajectoryTable:
    """Build a TrajectoryTable from arrays (euler in rad, covariances (K,6,6) in m/rad, local ENU);
    degenerate_axes: K labels ("" = none) or None; n_rejected, n_downweighted: (K,) counts or None."""
    K = len(times_s)
    if covariances is None:
        sig = np.zeros((K, 6))
    else:
        sig = np.sqrt(np.clip(np.diagonal(np.asarray(covariances, float), axis1=1, axis2=2), 0.0, None))
    sig = sig.copy()
    sig[:, 3:] = np.degrees(sig[:, 3:])
    zeros = np.zeros(K, dtype=int)
    return TrajectoryTable(np.asarray(times_s, float), np.asarray(xyz_project, float),
                           np.degrees(np.asarray(euler_rad, float)), sig,
                           zeros if n_points is None else np.asarray(n_points, dtype=int),
                           zeros if n_planes is None else np.asarray(n_planes, dtype=int),
                           None if degenerate_axes is None else tuple(str(a) for a in degenerate_axes),
                           None if n_rejected is None else np.asarray(n_rejected, dtype=int),
                           None if n_downweighted is None else np.asarray(n_downweighted, dtype=int))


def _check_labels(table: TrajectoryTable, path: Path) -> None:
    labels = table.degenerate_axes
    if labels is None:
        return
    if len(labels) != len(table):
        raise DataError(f"{len(labels)} degenerate_axes labels for {len(table)} rows", path)
    bad = next((a for a in labels if any(c in a for c in ',\n\r"')), None)
    if bad is not None:
        raise DataError(f"degenerate_axes label {bad!r} contains a CSV separator", path)


def _check_counts(table: TrajectoryTable, path: Path) -> None:
    for name in COUNT_COLUMNS:
        c = getattr(table, name)
        if c is None:
            continue
        if np.shape(c) != (len(table),):
            raise DataError(f"{name}: {np.shape(c)} values for {len(table)} rows", path)
        if np.any(np.asarray(c) < 0):
            raise DataError(f"{name}: negative counts", path)


def _check_finite(table: TrajectoryTable, path: Path) -> None:
    for label, arr in (("time", table.times_s), ("position", table.xyz), ("orientation", table.euler_deg),
                       ("standard deviation", table.sigmas)):
        if not np.all(np.isfinite(arr)):
            bad = int(np.argwhere(~np.isfinite(np.asarray(arr).reshape(len(table), -1)))[0, 0])
            raise DataError(f"non-finite {label} at row {bad}: refusing to write NaN/inf", path)


def format_trajectory_csv(table: TrajectoryTable) -> str:
    """CSV text: header TRAJECTORY_COLUMNS + EXTRA_TRAJECTORY_COLUMNS; time %.6f s, coordinates %.6f m,
    angles %.9f deg, sigmas %.6e, degenerate_axes as text (empty when none or not analysed), the counts as
    integers (empty when not available)."""
    buf = io.StringIO()
    buf.write(",".join(TRAJECTORY_COLUMNS + EXTRA_TRAJECTORY_COLUMNS) + "\n")
    labels = table.degenerate_axes or ("",) * len(table)
    counts = [("",) * len(table) if getattr(table, c) is None else tuple(str(int(v)) for v in getattr(table, c))
              for c in COUNT_COLUMNS]
    for k in range(len(table)):
        e, n, u = table.xyz[k]
        o, p, ka = table.euler_deg[k]
        s = table.sigmas[k]
        buf.write(f"{table.times_s[k]:.6f},{e:.6f},{n:.6f},{u:.6f},{o:.9f},{p:.9f},{ka:.9f},"
                  f"{s[0]:.6e},{s[1]:.6e},{s[2]:.6e},{s[3]:.6e},{s[4]:.6e},{s[5]:.6e},"
                  f"{int(table.n_points[k])},{int(table.n_planes[k])},{labels[k]},{counts[0][k]},{counts[1][k]}\n")
    return buf.getvalue()


def write_trajectory_csv(path: str | Path, table: TrajectoryTable) -> Path:
    p = Path(path)
    _check_finite(table, p)
    _check_labels(table, p)
    _check_counts(table, p)
    return atomic_write_text(p, format_trajectory_csv(table))


def _read_csv_columns(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Columns by (lower-case) header name: float arrays, except TEXT_COLUMNS (arrays of str)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError("file not found", path) from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise DataError("empty CSV file", path)
    header = [h.strip().lower() for h in lines[0].split(",")]
    missing = [c for c in required if c not in header]
    if missing:
        raise DataError(f"missing column(s) {', '.join(missing)} (header: {', '.join(header)})", path)
    rows = [ln.split(",") for ln in lines[1:]]
    bad = next((i for i, r in enumerate(rows) if len(r) != len(header)), None)
    if bad is not None:
        raise DataError(f"rows have {len(rows[bad])} values, the header {len(header)} (row {bad + 1})", path)
    num = [i for i, h in enumerate(header) if h not in TEXT_COLUMNS]
    try:
        data = np.array([[float(r[i]) for i in num] for r in rows], dtype=float).reshape(len(rows), len(num))
    except ValueError as e:
        raise DataError(f"not a numeric CSV ({e})", path) from None
    if not np.all(np.isfinite(data)):
        raise DataError("non-finite values in CSV", path)
    out: dict[str, np.ndarray] = {header[i]: data[:, j] for j, i in enumerate(num)}
    for i, h in enumerate(header):
        if h in TEXT_COLUMNS:
            out[h] = np.array([r[i].strip() for r in rows], dtype=object)
    return out


def _counts_column(c: dict[str, np.ndarray], name: str, path: Path) -> np.ndarray | None:
    """An optional count column: None when absent or empty in every row, else (K,) int (a non-integer,
    negative or partly empty column is a DataError)."""
    if name not in c:
        return None
    vals = [str(v) for v in c[name]]
    if all(v == "" for v in vals):
        return None
    try:
        out = np.array([int(v) for v in vals], dtype=int)
    except ValueError:
        raise DataError(f"column {name}: expected integer counts (or an empty column)", path) from None
    if np.any(out < 0):
        raise DataError(f"column {name}: negative counts", path)
    return out


def read_trajectory_csv(path: str | Path) -> TrajectoryTable:
    """Read a `trajectory_<name>.csv` (any column order; the TRAJECTORY_COLUMNS must be present, the
    EXTRA_TRAJECTORY_COLUMNS are optional: None without them)."""
    p = Path(path)
    c = _read_csv_columns(p, TRAJECTORY_COLUMNS)
    return TrajectoryTable(
        times_s=c["time"],
        xyz=np.column_stack([c["east"], c["north"], c["up"]]),
        euler_deg=np.column_stack([c["omega_deg"], c["phi_deg"], c["kappa_deg"]]),
        sigmas=np.column_stack([c["sigma_east"], c["sigma_north"], c["sigma_up"], c["sigma_omega_deg"],
                                c["sigma_phi_deg"], c["sigma_kappa_deg"]]),
        n_points=c["n_points"].astype(int), n_planes=c["n_planes"].astype(int),
        degenerate_axes=(tuple(str(a) for a in c[DEGENERATE_AXES_COLUMN]) if DEGENERATE_AXES_COLUMN in c
                         else None),
        n_rejected=_counts_column(c, "n_rejected", p), n_downweighted=_counts_column(c, "n_downweighted", p))


# ------------------------------------------------------------------------------------------------------- TUM
def format_tum(table: TrajectoryTable) -> str:
    """TUM text: one line `t tx ty tz qx qy qz qw` per pose, no header."""
    q = matrix_to_quaternion(euler_to_matrix(np.radians(table.euler_deg).reshape(-1, 3)))
    lines = [f"{table.times_s[k]:.6f} {table.xyz[k, 0]:.6f} {table.xyz[k, 1]:.6f} {table.xyz[k, 2]:.6f} "
             f"{q[k, 0]:.12f} {q[k, 1]:.12f} {q[k, 2]:.12f} {q[k, 3]:.12f}\n" for k in range(len(table))]
    return "".join(lines)


def write_tum(path: str | Path, table: TrajectoryTable) -> Path:
    p = Path(path)
    _check_finite(table, p)
    return atomic_write_text(p, format_tum(table))


def read_tum(path: str | Path) -> tuple[FloatArray, FloatArray, FloatArray]:
    """-> times (K,), xyz (K,3) project CRS, euler_rad (K,3) from the quaternions."""
    p = Path(path)
    try:
        rows = [ln.split() for ln in p.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    except FileNotFoundError:
        raise DataError("file not found", p) from None
    if any(len(r) != 8 for r in rows):
        raise DataError("TUM lines must have 8 values: t tx ty tz qx qy qz qw", p)
    a = np.array(rows, dtype=float).reshape(-1, 8)
    return a[:, 0], a[:, 1:4], matrix_to_euler(quaternion_to_matrix(a[:, 4:8])).reshape(-1, 3)


# ----------------------------------------------------------------------------------------- reference, cov
def write_reference_csv(path: str | Path, times_s: FloatArray, xyz_project: FloatArray) -> Path:
    """`time, east, north, up` (project CRS), the format `georef-fg evaluate --reference` reads."""
    xyz = np.asarray(xyz_project, float).reshape(-1, 3)
    if not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(times_s))):
        raise DataError("non-finite reference values: refusing to write NaN/inf", path)
    body = "".join(f"{t:.6f},{x:.6f},{y:.6f},{z:.6f}\n" for t, (x, y, z) in zip(times_s, xyz))
    return atomic_write_text(path, ",".join(REFERENCE_COLUMNS) + "\n" + body)


def read_reference_csv(path: str | Path) -> tuple[FloatArray, FloatArray]:
    """-> times (M,), xyz (M,3) project CRS. Extra columns are ignored."""
    p = Path(path)
    c = _read_csv_columns(p, REFERENCE_COLUMNS)
    if len(c["time"]) < 2:
        raise DataError("a reference needs at least two rows", p)
    order = np.argsort(c["time"], kind="stable")
    return c["time"][order], np.column_stack([c["east"], c["north"], c["up"]])[order]


def write_covariances(path: str | Path, covariances: FloatArray) -> Path:
    buf = io.BytesIO()
    np.save(buf, np.asarray(covariances, dtype=np.float64), allow_pickle=False)
    return atomic_write_bytes(path, buf.getvalue())


def read_covariances(path: str | Path) -> FloatArray | None:
    p = Path(path)
    if not p.is_file():
        return None
    return np.load(p, allow_pickle=False)


# --------------------------------------------------------------------------------------------------- summary
def to_jsonable(obj: Any) -> Any:
    """Recursively convert numpy types/arrays/paths/tuples to JSON types; non-finite floats -> None."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        items = sorted(obj) if isinstance(obj, (set, frozenset)) else obj
        return [to_jsonable(v) for v in items]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


def write_summary(results_dir: str | Path, summary: dict[str, Any]) -> Path:
    text = json.dumps(to_jsonable(summary), indent=2, allow_nan=False)
    return atomic_write_text(Path(results_dir) / SUMMARY_FILE, text + "\n")


def read_summary(results_dir: str | Path) -> dict[str, Any]:
    p = Path(results_dir) / SUMMARY_FILE
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError("no summary.json: not a results directory", p) from None
    except json.JSONDecodeError as e:
        raise DataError(f"broken JSON ({e})", p) from None


def trajectory_paths(results_dir: str | Path, name: str) -> tuple[Path, Path, Path]:
    """(csv, tum, covariance npy) paths of estimator `name`."""
    d = Path(results_dir)
    return d / f"trajectory_{name}.csv", d / f"trajectory_{name}.tum", d / f"covariance_{name}.npy"


def list_trajectories(results_dir: str | Path) -> list[str]:
    """Estimator names with a trajectory CSV in the folder, sorted."""
    return sorted(p.name[len("trajectory_"):-len(".csv")] for p in Path(results_dir).glob("trajectory_*.csv"))
