"""The dataset on disk (docs/dataset-format.md): `dataset.toml` plus open formats.

A dataset directory holds the building model (CityGML/CityJSON), the DTM (GeoTIFF/XYZ), one LAS/LAZ file per
scanner (points in the scanner frame, GPS time, scanner id = point_source_id), the pose information, the
laser-tracker reference and (simulation only) the true trajectory as CSV. Everything is converted into the
world frame (local ENU at the dataset's origin) at load time; the scans are streamed epoch by epoch.

Epoch k covers the GPS times [t_k, t_{k+1}) (the last one [t_K-1, t_K-1 + 1/rate)); a point belongs to the
epoch whose interval contains its time. Positions in the CSV files are project-CRS coordinates; the Euler
angles refer to the local ENU axes at the origin (true north, as a GNSS/IMU gives its heading; the same
convention as the results files, georef_fg.io.results), not to the grid axes of the projection (they differ
by the meridian convergence, ~1.5 deg in NRW).
"""
from __future__ import annotations

import csv
import logging
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from georef_fg.conventions import FloatArray, Pose, euler_to_matrix
from georef_fg.errors import DataError, GeorefError

log = logging.getLogger(__name__)

FORMAT = "georef_fg-dataset"
FORMAT_VERSION = 1
DATASET_FILE = "dataset.toml"
REFERENCE_COLUMNS = ("time", "east", "north", "up")


@dataclass(frozen=True)
class ScannerCalibration:
    """Mount of one scanner: p_b = R_bs @ p_s + t_bs (body frame m); file: its scan file (relative to root)."""

    id: int
    name: str
    R_bs: FloatArray
    t_bs: FloatArray
    file: str
    type: str = ""


@dataclass(frozen=True)
class PoseTrack:
    """times_s (K,); t (K,3) world m; theta (K,3) rad (world ENU axes); kind 'riegl'|'artificial'|'truth'|..."""

    times_s: FloatArray
    t: FloatArray
    theta: FloatArray
    kind: str


@dataclass(frozen=True)
class ReferenceTrack:
    """Laser tracker: times_s (M,); xyz (M,3) world m of the reflector (CCR); lever_arm_b (3,) body frame m."""

    times_s: FloatArray
    xyz: FloatArray
    lever_arm_b: FloatArray


@dataclass(frozen=True)
class RawEpoch:
    """One epoch's raw points: points_s (N,3) scanner frame m (each point in its own scanner's frame),
    scanner_id (N,) int, gps_time (N,) s."""

    index: int
    time_s: float
    points_s: FloatArray
    scanner_id: np.ndarray
    gps_time: FloatArray | None = None


@dataclass
class Dataset:
    root: Path
    name: str
    frame: Any                       # georef_fg.crs.LocalFrame
    epoch_times_s: FloatArray
    rate_hz: float | None
    scanners: list[ScannerCalibration]
    model: Any                       # BuildingModel
    dtm: Any                         # DTM
    pose_info: PoseTrack | None
    reference: ReferenceTrack | None
    truth: PoseTrack | None
    initial_pose: Pose
    metadata: dict = field(default_factory=dict)
    estimation_config_path: Path | None = None
    platform: str = ""

    @property
    def n_epochs(self) -> int:
        return int(len(self.epoch_times_s))

    def _scan_files(self) -> list[tuple[Path, int | None]]:
        """The distinct scan files, each with the scanner id of points that carry none (None: the file is
        listed by several scanners, so its points must carry their scanner id). A file that several scanners
        list (one file of all scanners, point_source_id = scanner id) is read once, not once per scanner."""
        files: dict[Path, list[int]] = {}
        for sc in self.scanners:
            files.setdefault((self.root / sc.file).resolve(), []).append(sc.id)
        return [(path, ids[0] if len(ids) == 1 else None) for path, ids in files.items()]

    def iter_epochs(self, epochs: int | None = None, chunk_size: int = 200_000,
                    with_gps_time: bool = False) -> Iterator[RawEpoch]:
        """Stream the epochs (the first `epochs` of them) from the scan files; memory: one chunk per scanner.

        Each RawEpoch holds points_s (N,3) float64 (scanner frame of each point's scanner), scanner_id (N,)
        int32 and, with_gps_time, gps_time (N,) s (else None). Epochs without points have N = 0.
        """
        K = self.n_epochs if epochs is None else min(int(epochs), self.n_epochs)
        if K <= 0:
            return
        times = self.epoch_times_s[:K]
        dt = (1.0 / self.rate_hz) if self.rate_hz else (float(np.median(np.diff(self.epoch_times_s)))
                                                       if self.n_epochs > 1 else 1.0)
        t_end = float(times[-1] + dt) if K == self.n_epochs else float(self.epoch_times_s[K])
        streams = [_epoch_stream(path, sid, times, t_end, chunk_size) for path, sid in self._scan_files()]
        pending: list[tuple[int, Any] | None] = [next(s, None) for s in streams]
        for k in range(K):
            parts_p, parts_s, parts_t = [], [], []
            for i, s in enumerate(streams):
                while pending[i] is not None and pending[i][0] == k:
                    _, (p, sid, t) = pending[i]
                    parts_p.append(p), parts_s.append(sid), parts_t.append(t)
                    pending[i] = next(s, None)
            if parts_p:
                P = np.concatenate(parts_p) if len(parts_p) > 1 else parts_p[0]
                S = np.concatenate(parts_s) if len(parts_s) > 1 else parts_s[0]
                T = (np.concatenate(parts_t) if len(parts_t) > 1 else parts_t[0]) if with_gps_time else None
            else:
                P, S = np.zeros((0, 3)), np.zeros(0, dtype=np.int32)
                T = np.zeros(0) if with_gps_time else None
            yield RawEpoch(k, float(times[k]), P, S, T)
        for s in streams:
            s.close()


def _epoch_stream(path: Path, sid_default: int | None, times: FloatArray, t_end: float, chunk_size: int
                  ) -> Iterator[tuple[int, tuple[FloatArray, np.ndarray, FloatArray]]]:
    """(epoch index, (points, scanner ids, times)) per epoch that has points, in epoch order. sid_default:
    the scanner id of points without one (None: the file is shared by several scanners, its points must
    carry their id)."""
    from georef_fg.io.scans import iter_scan_chunks

    last_t = -np.inf
    for chunk in iter_scan_chunks(path, chunk_size, require_gps_time=True):
        t = chunk.gps_time
        if len(t) == 0:
            continue
        if t[0] < last_t or np.any(np.diff(t) < 0):
            raise DataError("GPS times of the points are not sorted (non-monotonic); sort the file by time",
                            path)
        last_t = float(t[-1])
        if t[0] >= t_end:
            return
        if chunk.scanner_id is None and sid_default is None:
            raise DataError("the file is listed by several [[scanners]] but its points carry no scanner id "
                            "(LAS point_source_id / PLY scanner_id): which scanner measured them is unknown", path)
        sid = chunk.scanner_id if chunk.scanner_id is not None else np.full(len(t), sid_default)
        k = np.searchsorted(times, t, side="right") - 1
        keep = (k >= 0) & (t < t_end)
        if not keep.all():
            k, t, P, sid = k[keep], t[keep], chunk.points[keep], sid[keep]
        else:
            P = chunk.points
        if len(k) == 0:
            continue
        cuts = np.flatnonzero(np.diff(k)) + 1
        starts = np.r_[0, cuts]
        ends = np.r_[cuts, len(k)]
        for a, b in zip(starts, ends):
            yield int(k[a]), (P[a:b].copy(), np.asarray(sid[a:b], dtype=np.int32), t[a:b].copy())


# ------------------------------------------------------------------------------------------------ reading

def _dataset_toml(path: str | Path) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / DATASET_FILE
    if not p.is_file():
        raise DataError(f"no {DATASET_FILE} (not a dataset directory)", p)
    return p


def _read_toml(p: Path) -> dict:
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise DataError(f"not valid TOML ({e})", p) from None
    except UnicodeDecodeError as e:
        raise DataError(f"not UTF-8 text ({e.reason} at byte {e.start})", p) from None
    except OSError as e:
        raise DataError(f"cannot read ({e.strerror})", p) from None


MAX_EPOCHS = 10_000_000


def _need(d: Any, key: str, src: Path, where: str = "") -> Any:
    if not isinstance(d, dict):
        raise DataError(f"'{where.rstrip('.') or key}' must be a table", src)
    if key not in d:
        raise DataError(f"missing key '{where}{key}'", src)
    return d[key]


def _table(doc: dict, key: str, src: Path, required: bool = True) -> dict | None:
    if key not in doc:
        if required:
            raise DataError(f"missing table [{key}]", src)
        return None
    v = doc[key]
    if not isinstance(v, dict):
        raise DataError(f"'{key}' must be a table", src)
    return v


def _str(v: Any, key: str, src: Path) -> str:
    if not isinstance(v, str) or not v or "\x00" in v:
        raise DataError(f"'{key}' must be a non-empty string", src)
    return v


def _num(v: Any, key: str, src: Path, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)) \
            or (positive and not float(v) > 0):
        raise DataError(f"'{key}' must be a finite{' positive' if positive else ''} number", src)
    return float(v)


def _file(root: Path, rel: Any, what: str, src: Path | None = None, key: str = "file") -> Path:
    if src is not None:
        rel = _str(rel, key, src)
    p = root / str(rel)
    try:
        ok = p.is_file()
    except (OSError, ValueError):
        ok = False
    if not ok:
        raise DataError(f"{what} file missing (named in {DATASET_FILE})", p)
    return p


def _vec(v: Any, n: int, key: str, src: Path) -> FloatArray:
    try:
        if isinstance(v, (str, bytes, dict, bool)) or v is None:
            raise TypeError
        if isinstance(v, (list, tuple)) and any(isinstance(x, (bool, str, list, dict)) for x in v):
            raise TypeError
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        raise DataError(f"'{key}' must be {n} finite numbers", src) from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise DataError(f"'{key}' must be {n} finite numbers", src)
    return a


def _finite_track(t: FloatArray, theta: FloatArray | None, path: Path) -> None:
    bad = ~np.all(np.isfinite(t), axis=1)
    if theta is not None:
        bad |= ~np.all(np.isfinite(theta), axis=1)
    if bad.any():
        raise DataError(f"row {int(np.flatnonzero(bad)[0]) + 1}: coordinates not convertible to the world frame "
                        "(out of range for the CRS)", path)


def read_pose_csv(path: Path, frame: Any, kind: str) -> PoseTrack:
    """Pose CSV (project-CRS positions, ENU-referenced angles) -> PoseTrack in the world frame."""
    from georef_fg.io.trajectory import read_trajectory_csv

    tr = read_trajectory_csv(path)
    if len(tr.times_s) == 0:
        raise DataError("no poses in the file", path)
    with np.errstate(all="ignore"):
        t = frame.to_local(tr.t)
    theta = tr.theta.copy()
    _finite_track(t, theta, path)
    return PoseTrack(tr.times_s, t, theta, kind)


def write_pose_csv(path: Path, frame: Any, times: FloatArray, t: FloatArray, theta: FloatArray) -> Path:
    from georef_fg.io.trajectory import write_trajectory_csv

    return write_trajectory_csv(path, times, frame.to_project(t), np.asarray(theta, float))


def read_reference_csv(path: Path, frame: Any, lever_arm_b: FloatArray) -> ReferenceTrack:
    """CSV with columns time, east, north, up (project CRS); '#' lines ignored; times strictly increasing."""
    try:
        with open(path, newline="", encoding="utf-8", errors="replace") as fh:
            rows = [(i + 1, r) for i, r in enumerate(csv.reader(fh)) if r and not r[0].lstrip().startswith("#")]
    except csv.Error as e:
        raise DataError(f"not a readable CSV file ({e})", path) from None
    if not rows:
        raise DataError("empty reference file (no header row)", path)
    header = [h.strip() for h in rows[0][1]]
    missing = [c for c in REFERENCE_COLUMNS if c not in header]
    if missing:
        raise DataError(f"missing column(s) {', '.join(missing)} (expected {', '.join(REFERENCE_COLUMNS)})", path)
    idx = [header.index(c) for c in REFERENCE_COLUMNS]
    data = np.empty((len(rows) - 1, 4))
    for k, (ln, r) in enumerate(rows[1:]):
        try:
            data[k] = [float(r[i]) for i in idx]
        except (ValueError, IndexError) as e:
            raise DataError(f"line {ln}: bad row ({e})", path) from None
    d = np.diff(data[:, 0])
    if np.any(~np.isfinite(data)) or np.any(d <= 0):
        bad = int(np.flatnonzero(~(d > 0))[0]) + 1 if np.any(~(d > 0)) else 0
        raise DataError(f"line {rows[bad + 1][0]}: times must be finite and strictly increasing "
                        "(non-monotonic)", path)
    with np.errstate(all="ignore"):
        xyz = frame.to_local(data[:, 1:]) if len(data) else np.zeros((0, 3))
    _finite_track(xyz, None, path)
    return ReferenceTrack(data[:, 0], xyz, np.asarray(lever_arm_b, float))


def write_reference_csv(path: Path, frame: Any, times: FloatArray, xyz: FloatArray) -> Path:
    P = frame.to_project(xyz)
    with open(path, "w", newline="") as fh:
        fh.write("time,east,north,up\n")
        for i in range(len(times)):
            fh.write(f"{times[i]:.9f},{P[i, 0]:.6f},{P[i, 1]:.6f},{P[i, 2]:.6f}\n")
    return path


def _epoch_times(doc: dict, root: Path, src: Path) -> tuple[FloatArray, float | None]:
    ep = _table(doc, "epochs", src)
    rate = None if ep.get("rate_hz") is None else _num(ep["rate_hz"], "epochs.rate_hz", src, positive=True)
    if "file" in ep:
        p = _file(root, ep["file"], "epoch times", src, "epochs.file")
        try:
            times = np.loadtxt(p, delimiter=",", skiprows=1, usecols=0, ndmin=1, comments="#")
        except (ValueError, IndexError, UnicodeDecodeError) as e:
            raise DataError(f"cannot read epoch times ({e})", p) from None
        if len(times) == 0 or len(times) > MAX_EPOCHS:
            raise DataError(f"between 1 and {MAX_EPOCHS} epoch times needed", p)
        if np.any(~np.isfinite(times)) or np.any(np.diff(times) <= 0):
            raise DataError("epoch times must be finite and strictly increasing (non-monotonic)", p)
        return times, rate
    if rate is None:
        raise DataError("[epochs] needs 'rate_hz' and 'count', or 'file'", src)
    n = _need(ep, "count", src, "epochs.")
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_EPOCHS:
        raise DataError(f"'epochs.count' must be an integer between 1 and {MAX_EPOCHS}", src)
    t0 = _num(ep.get("start_time_s", 0.0), "epochs.start_time_s", src)
    times = t0 + np.arange(n) / rate
    if not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
        raise DataError("epoch times from start_time_s and rate_hz are not strictly increasing (precision)", src)
    return times, rate


def _scanner(s: Any, i: int, root: Path, src: Path) -> ScannerCalibration:
    w = f"scanners[{i}]."
    if not isinstance(s, dict):
        raise DataError(f"'scanners[{i}]' must be a table", src)
    sid = _need(s, "id", src, w)
    if isinstance(sid, bool) or not isinstance(sid, int) or not 0 <= sid <= 65535:
        raise DataError(f"'{w}id' must be an integer 0..65535 (LAS point_source_id)", src)
    if "R_bs" in s:
        R = _vec(s["R_bs"] if not isinstance(s["R_bs"], list) else
                 [x for row in s["R_bs"] for x in (row if isinstance(row, list) else [row])], 9, w + "R_bs", src)
        R = R.reshape(3, 3)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise DataError(f"'{w}R_bs' is not a rotation matrix", src)
    else:
        R = euler_to_matrix(np.radians(_vec(s.get("boresight_deg", [0, 0, 0]), 3, w + "boresight_deg", src)))
    f = _str(_need(s, "file", src, w), w + "file", src)
    name = s.get("name", f"scanner{i}")
    _file(root, f, f"scan (scanner {name})")
    return ScannerCalibration(sid, str(name), R, _vec(_need(s, "lever_arm_m", src, w), 3, w + "lever_arm_m", src),
                              f, str(s.get("type", "")))


def load_dataset(path: str | Path, epochs: int | None = None) -> Dataset:
    """Read `dataset.toml` (or a directory holding it) and everything it names into the world frame.

    epochs: keep only the first N epochs (and the trajectories up to their end). Missing files, broken
    files, bad values and non-monotonic times are DataError (or ModelFileError / CRSMismatchError) naming
    the file.
    """
    from georef_fg.crs import LocalFrame
    from georef_fg.io.building_model import read_building_model
    from georef_fg.io.dtm import read_dtm

    src = _dataset_toml(path)
    root = src.parent
    doc = _read_toml(src)
    if doc.get("format", FORMAT) != FORMAT:
        raise DataError(f"format '{doc.get('format')}' is not '{FORMAT}'", src)
    fr = _table(doc, "frame", src)
    crs_text = _str(_need(fr, "crs", src, "frame."), "frame.crs", src)
    origin = _vec(_need(fr, "origin", src, "frame."), 3, "frame.origin", src)
    try:
        frame = LocalFrame.from_dict({"crs": crs_text, "origin": origin}, src)
        frame.to_local(origin)
    except GeorefError as e:
        raise DataError(f"[frame]: {e.message}", src) from None
    except Exception as e:  # pyproj raises a zoo of errors for odd CRS/origin combinations
        raise DataError(f"[frame]: unusable CRS or origin ({type(e).__name__}: {e})", src) from None
    times, rate = _epoch_times(doc, root, src)
    if epochs is not None:
        times = times[:max(int(epochs), 0)]
    if len(times) == 0:
        raise DataError("no epochs", src)
    dt = 1.0 / rate if rate else (float(np.median(np.diff(times))) if len(times) > 1 else 1.0)
    t_last = float(times[-1]) + 0.5 * dt

    scans = doc.get("scanners")
    if not isinstance(scans, list) or not scans:
        raise DataError("missing or empty [[scanners]] list", src)
    scanners = [_scanner(s, i, root, src) for i, s in enumerate(scans)]
    if len({s.id for s in scanners}) != len(scanners):
        raise DataError("scanner ids must be unique", src)

    mfile = _file(root, _need(_table(doc, "model", src), "file", src, "model."), "building model", src, "model.file")
    model = read_building_model(mfile, frame=frame)
    dfile = _file(root, _need(_table(doc, "dtm", src), "file", src, "dtm."), "DTM", src, "dtm.file")
    dtm = read_dtm(dfile, frame=frame)

    def cut_track(tr: PoseTrack) -> PoseTrack:
        m = tr.times_s <= t_last
        return PoseTrack(tr.times_s[m], tr.t[m], tr.theta[m], tr.kind)

    pose_info = None
    pi = _table(doc, "pose_information", src, required=False)
    if pi is not None:
        f = _file(root, _need(pi, "file", src, "pose_information."), "pose information", src,
                  "pose_information.file")
        pose_info = cut_track(read_pose_csv(f, frame, str(pi.get("kind", "gnss_imu"))))
    reference = None
    rf = _table(doc, "reference", src, required=False)
    if rf is not None:
        lever = _vec(rf.get("lever_arm_m", [0, 0, 0]), 3, "reference.lever_arm_m", src)
        f = _file(root, _need(rf, "file", src, "reference."), "reference", src, "reference.file")
        r = read_reference_csv(f, frame, lever)
        m = r.times_s <= t_last
        reference = ReferenceTrack(r.times_s[m], r.xyz[m], r.lever_arm_b)
    truth = None
    tt = _table(doc, "truth", src, required=False)
    if tt is not None:
        f = _file(root, _need(tt, "file", src, "truth."), "truth", src, "truth.file")
        truth = cut_track(read_pose_csv(f, frame, "truth"))
    md = doc.get("metadata", {})
    meta = {k: v for k, v in md.items() if not k.startswith("initial_")} if isinstance(md, dict) else {}
    ip = _table(doc, "initial_pose", src, required=False)
    if ip is not None:
        with np.errstate(all="ignore"):
            t0 = frame.to_local(_vec(_need(ip, "position", src, "initial_pose."), 3, "initial_pose.position", src))
        th0 = np.radians(_vec(_need(ip, "theta_deg", src, "initial_pose."), 3, "initial_pose.theta_deg", src))
        if not (np.all(np.isfinite(t0)) and np.all(np.isfinite(th0))):
            raise DataError("'initial_pose.position' is not convertible to the world frame", src)
        if "velocity_mps" in ip:
            meta["initial_velocity_mps"] = _vec(ip["velocity_mps"], 3, "initial_pose.velocity_mps", src).tolist()
        if "angular_velocity_degps" in ip:
            meta["initial_angular_velocity_radps"] = np.radians(
                _vec(ip["angular_velocity_degps"], 3, "initial_pose.angular_velocity_degps", src)).tolist()
        initial = Pose(t0, th0)
    elif pose_info is not None and len(pose_info.times_s):
        initial = Pose(pose_info.t[0].copy(), pose_info.theta[0].copy())
    else:
        raise DataError("no [initial_pose] and no pose information to start from", src)
    est = None
    es = _table(doc, "estimation", src, required=False)
    if es is not None and "file" in es:
        est = _file(root, es["file"], "estimation settings", src, "estimation.file")
    platform = doc.get("platform", "")
    name = doc.get("name", root.name)
    return Dataset(root=root, name=str(name), frame=frame, epoch_times_s=times,
                   rate_hz=rate, scanners=scanners, model=model, dtm=dtm, pose_info=pose_info,
                   reference=reference, truth=truth, initial_pose=initial, metadata=meta,
                   estimation_config_path=est, platform=str(platform))


# ---------------------------------------------------------------------------------------- describing

def _trajectory_of(ds: Dataset) -> tuple[FloatArray | None, str]:
    if ds.truth is not None and len(ds.truth.times_s) > 1:
        return ds.truth.t, "truth"
    if ds.reference is not None and len(ds.reference.times_s) > 1:
        return ds.reference.xyz, "reference"
    if ds.pose_info is not None and len(ds.pose_info.times_s) > 1:
        return ds.pose_info.t, "pose_information"
    return None, "none"


def _scanner_summary(scanners: list[ScannerCalibration]) -> str:
    types: dict[str, int] = {}
    for s in scanners:
        types[s.type or s.name] = types.get(s.type or s.name, 0) + 1
    return ", ".join(f"{n} x {t}" for t, n in types.items())


def describe_dataset(path: str | Path, plot_dir: str | Path | None = None, voxel_m: float = 0.25,
                     epochs: int | None = None) -> dict[str, Any]:
    """Table 5.1 statistics of a dataset (a scenario TOML is simulated first, cached).

    Keys: name, platform, scanners, scanner_names, epochs, rate_hz, duration_s, trajectory_length_m (sum of
    3-D distances between epochs of the truth, else the reference, else the pose information),
    trajectory_source, captured_points_median, subsampled_points_median (voxel_m grid in the body frame),
    voxel_m, pose_information, reference, crs, origin, model_facades, dtm_nodes; with plot_dir also `plots`.
    """
    p = Path(path)
    if p.is_file() and p.suffix.lower() == ".toml" and p.name != DATASET_FILE:
        p = _simulated(p)
    ds = load_dataset(p, epochs=epochs)
    captured, sub = [], []
    mid = ds.n_epochs // 2
    mid_epoch = None
    for ep in ds.iter_epochs():
        captured.append(len(ep.points_s))
        if len(ep.points_s):
            pb = _to_body(ep, ds.scanners)
            sub.append(_occupied_voxels(pb, voxel_m))
        else:
            sub.append(0)
        if ep.index == mid:
            mid_epoch = ep
    traj, source = _trajectory_of(ds)
    length = float(np.linalg.norm(np.diff(traj, axis=0), axis=1).sum()) if traj is not None else None
    out: dict[str, Any] = {
        "name": ds.name,
        "platform": ds.platform,
        "scanners": _scanner_summary(ds.scanners),
        "scanner_names": [s.name for s in ds.scanners],
        "epochs": ds.n_epochs,
        "rate_hz": ds.rate_hz,
        "duration_s": float(ds.epoch_times_s[-1] - ds.epoch_times_s[0]),
        "trajectory_length_m": length,
        "trajectory_source": source,
        "captured_points_median": float(np.median(captured)) if captured else 0.0,
        "subsampled_points_median": float(np.median(sub)) if sub else 0.0,
        "voxel_m": voxel_m,
        "pose_information": None if ds.pose_info is None else ds.pose_info.kind,
        "reference": None if ds.reference is None else "laser_tracker",
        "crs": ds.frame.to_dict()["crs"],
        "origin": [float(v) for v in ds.frame.origin],
        "model_facades": len(ds.model.facades),
        "dtm_nodes": list(ds.dtm.heights.shape),
    }
    if plot_dir is not None:
        out["plots"] = [str(q) for q in plot_dataset(ds, Path(plot_dir), mid_epoch)]
    return out


def _occupied_voxels(p: FloatArray, voxel_m: float) -> int:
    """Number of occupied voxels of a grid anchored at the origin (same grid as objectspace.subsample)."""
    keys = np.floor(p / voxel_m).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    return int(len(np.unique(flat)))


def _to_body(ep: RawEpoch, scanners: list[ScannerCalibration]) -> FloatArray:
    pb = np.empty_like(ep.points_s)
    for sc in scanners:
        m = ep.scanner_id == sc.id
        if m.any():
            pb[m] = ep.points_s[m] @ sc.R_bs.T + sc.t_bs
    return pb


def _simulated(scenario: Path) -> Path:
    """A scenario file -> its simulated dataset in the cache ($GEOREF_FG_CACHE or ~/.cache/georef_fg)."""
    import os

    from georef_fg.pipeline import simulate_cached

    root = Path(os.environ.get("GEOREF_FG_CACHE", str(Path.home() / ".cache" / "georef_fg")))
    return simulate_cached(scenario, root)


def plot_dataset(ds: Dataset, out_dir: Path, epoch: RawEpoch | None) -> list[Path]:
    """PNGs: plan view of the model walls/roofs, the true world (simulated datasets) and the trajectories;
    one epoch's point cloud in the world frame (with the truth, else the pose information) coloured by height."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, ax = plt.subplots(figsize=(9, 9))
    true_file = ds.metadata.get("true_world_file")
    if true_file and (ds.root / true_file).is_file():
        from georef_fg._o3d import o3d

        mesh = o3d.io.read_triangle_mesh(str(ds.root / true_file))
        V = np.asarray(mesh.vertices)
        T = np.asarray(mesh.triangles)
        C = V[T].mean(axis=1)
        ax.scatter(C[:, 0], C[:, 1], s=0.3, c="tab:orange", alpha=0.4, label="true world (details, clutter)")
    for f in ds.model.facades:
        P = np.vstack([f.polygon, f.polygon[:1]])
        if f.kind == "wall":
            ax.plot(P[:, 0], P[:, 1], "k-", lw=0.8)
        elif f.kind == "roof":
            ax.plot(P[:, 0], P[:, 1], "-", color="0.7", lw=0.4)
    cid = set(ds.metadata.get("constraint_facade_candidates", []))
    for f in ds.model.facades:
        if f.id in cid:
            P = np.vstack([f.polygon, f.polygon[:1]])
            ax.plot(P[:, 0], P[:, 1], "m-", lw=2.5, label=f"constraint facade {f.id}")
    for tr, style, lab in ((ds.truth, "g-", "truth"), (ds.pose_info, "b.", "pose information")):
        if tr is not None:
            ax.plot(tr.t[:, 0], tr.t[:, 1], style, ms=1, lw=1.2, label=f"{lab} ({tr.kind})")
    if ds.reference is not None:
        ax.plot(ds.reference.xyz[:, 0], ds.reference.xyz[:, 1], "r--", lw=0.8, label="laser tracker")
    ax.set_aspect("equal")
    ax.set_xlabel("east [m] (world frame)")
    ax.set_ylabel("north [m]")
    ax.set_title(f"{ds.name}: model walls (black), roofs (grey), trajectories")
    ax.legend(loc="upper right", fontsize=7, markerscale=5)
    p = out_dir / f"{ds.name}_plan.png"
    fig.savefig(p, dpi=110, bbox_inches="tight")
    plt.close(fig)
    paths.append(p)
    if epoch is not None and len(epoch.points_s):
        track = ds.truth if ds.truth is not None else ds.pose_info
        pb = _to_body(epoch, ds.scanners)
        if track is not None:
            k = int(np.argmin(np.abs(track.times_s - epoch.time_s)))
            pw = pb @ euler_to_matrix(track.theta[k]).T + track.t[k]
            frame_name = f"world, {track.kind} pose"
        else:
            pw, frame_name = pb, "body"
        fig = plt.figure(figsize=(13, 6))
        ax1 = fig.add_subplot(1, 2, 1)
        sc = ax1.scatter(pw[:, 0], pw[:, 1], c=pw[:, 2], s=1, cmap="jet")
        ax1.set_aspect("equal")
        ax1.set_title(f"epoch {epoch.index}: {len(pw)} points, plan ({frame_name})")
        fig.colorbar(sc, ax=ax1, label="up [m]")
        ax2 = fig.add_subplot(1, 2, 2, projection="3d")
        ax2.scatter(pw[:, 0], pw[:, 1], pw[:, 2], c=epoch.scanner_id, s=1, cmap="coolwarm")
        ax2.set_title("3-D view, colour = scanner")
        try:
            ax2.set_box_aspect(np.ptp(pw, axis=0) + 1e-3)
        except Exception:  # pragma: no cover - old matplotlib
            pass
        p = out_dir / f"{ds.name}_epoch{epoch.index}.png"
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        paths.append(p)
    return paths


# ------------------------------------------------------------------------------------------------ writing

class LazStreamWriter:
    """Streaming LAZ writer (LAS 1.4, point format 6: GPS time, point_source_id = scanner id), scanner frame."""

    def __init__(self, path: Path, scale: float) -> None:
        import datetime

        import laspy

        header = laspy.LasHeader(point_format=6, version="1.4")
        header.scales = np.array([scale] * 3)
        header.offsets = np.zeros(3)
        header.creation_date = datetime.date(2020, 1, 1)   # fixed: byte-identical files for one seed
        header.generating_software = "georef_fg simulator"
        header.system_identifier = "georef_fg"
        self._laspy = laspy
        self._header = header
        self._writer = laspy.open(str(path), mode="w", header=header, do_compress=True)
        self.count = 0

    def write(self, points: FloatArray, gps_time: FloatArray, scanner_id: int) -> None:
        if len(points) == 0:
            return
        rec = self._laspy.ScaleAwarePointRecord.zeros(len(points), header=self._header)
        rec.x, rec.y, rec.z = points[:, 0], points[:, 1], points[:, 2]
        rec.gps_time = gps_time
        rec.point_source_id = np.full(len(points), scanner_id, dtype=np.uint16)
        self._writer.write_points(rec)
        self.count += len(points)

    def close(self) -> None:
        self._writer.close()


def write_mesh_ply(path: Path, vertices: FloatArray, triangles: np.ndarray) -> Path:
    """A triangle mesh (world frame) as binary PLY, unused vertices dropped (for plots of the true world)."""
    from georef_fg._o3d import o3d

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    used, inv = np.unique(np.asarray(triangles).ravel(), return_inverse=True)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, float)[used]),
                                     o3d.utility.Vector3iVector(inv.reshape(-1, 3).astype(np.int32)))
    if not o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False, compressed=False):
        raise DataError("cannot write the mesh", path)
    return path
