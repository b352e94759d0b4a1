"""Point clouds transformed with an estimator's poses (Fig. 5.13/5.16): LAZ/LAS (CRS as WKT VLR) or PLY.

Frames: body-frame points per epoch (metres, x forward, y left, z up), poses body -> world (local ENU, m, rad);
files are written in the project CRS (via the dataset's LocalFrame) with RGB by altitude (viridis, 16 bit).

Entry points for the pipeline (it holds the epochs and results in memory):
``write_estimator_clouds(out_dir, name, points_b, positions_w, euler_rad, frame, assigned_points_w=...)`` or,
to re-run the assignment with the estimated poses, ``assign_with_poses(assigner, points_b, ...)`` first.
From a results directory alone: ``clouds_from_results(results_dir, names)``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from georef_fg.conventions import FloatArray, Pose, euler_to_matrix
from georef_fg.errors import DataError

log = logging.getLogger(__name__)


def altitude_rgb(z: FloatArray, z_range: tuple[float, float] | None = None) -> np.ndarray:
    """(N,) heights -> (N,3) uint16 RGB (LAS 16-bit colour), viridis from z_range[0] (low) to z_range[1]."""
    from matplotlib import colormaps

    z = np.asarray(z, float)
    if z_range is None:
        z_range = tuple(np.percentile(z, [1, 99])) if z.size else (0.0, 1.0)
    lo, hi = float(z_range[0]), float(z_range[1])
    u = np.clip((z - lo) / (hi - lo if hi > lo else 1.0), 0.0, 1.0)
    rgb = colormaps["viridis"](u)[:, :3]
    return np.round(rgb * 65535.0).astype(np.uint16)


def transform_epoch_points(points_b: Sequence[FloatArray], positions_w: FloatArray,
                           euler_rad: FloatArray) -> tuple[FloatArray, np.ndarray]:
    """Per-epoch (N_k,3) body points and K poses (world m, rad) -> (sum N_k, 3) world points, (sum N_k,) epoch."""
    R = euler_to_matrix(np.asarray(euler_rad, float).reshape(-1, 3))
    t = np.asarray(positions_w, float).reshape(-1, 3)
    if len(points_b) != len(t):
        raise ValueError(f"{len(points_b)} epochs of points but {len(t)} poses")
    out, idx = [], []
    for k, p in enumerate(points_b):
        p = np.asarray(p, float).reshape(-1, 3)
        out.append(p @ R[k].T + t[k])
        idx.append(np.full(len(p), k, dtype=np.int64))
    if not out:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.vstack(out), np.concatenate(idx)


def _crs_of(frame, crs):
    if crs is not None:
        return crs
    return getattr(frame, "crs", None) if frame is not None else None


def write_cloud(path: str | Path, points_w: FloatArray, frame=None, rgb: np.ndarray | None = None,
                gps_time: FloatArray | None = None, crs=None, scale_m: float = 1e-3) -> Path:
    """Write (N,3) world (local ENU) points as LAS/LAZ (by suffix; project CRS via `frame`, CRS as WKT VLR,
    point format 7, scale `scale_m`) or PLY (binary, float64 project coordinates, uchar RGB).
    Without a frame, the points are written as given (they must then already be project coordinates)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    xyz = np.asarray(points_w, float).reshape(-1, 3)
    if frame is not None and len(xyz):
        xyz = np.asarray(frame.to_project(xyz), dtype=float)
    if rgb is None:
        rgb = altitude_rgb(points_w[:, 2] if len(xyz) else np.zeros(0))
    rgb = np.asarray(rgb, dtype=np.uint16).reshape(-1, 3)
    the_crs = _crs_of(frame, crs)
    suffix = p.suffix.lower()
    if suffix in (".las", ".laz"):
        import laspy

        header = laspy.LasHeader(point_format=7, version="1.4")
        header.scales = np.array([scale_m] * 3)
        header.offsets = np.floor(xyz.min(axis=0)) if len(xyz) else np.zeros(3)
        if the_crs is not None:
            import pyproj

            header.add_crs(pyproj.CRS.from_user_input(the_crs))
        las = laspy.LasData(header)
        las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        if gps_time is not None:
            las.gps_time = np.asarray(gps_time, float)
        las.write(str(p))
    elif suffix == ".ply":
        _write_ply(p, xyz, (rgb // 257).astype(np.uint8), the_crs)
    else:
        raise DataError(f"unknown point-cloud format '{suffix}' (use .laz, .las or .ply)", p)
    return p


def _write_ply(path: Path, xyz: FloatArray, rgb8: np.ndarray, crs) -> None:
    comment = ""
    if crs is not None:
        import pyproj

        comment = "comment crs " + pyproj.CRS.from_user_input(crs).to_string() + "\n"
    head = ("ply\nformat binary_little_endian 1.0\n" + comment + f"element vertex {len(xyz)}\n"
            "property double x\nproperty double y\nproperty double z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    rec = np.empty(len(xyz), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rec["r"], rec["g"], rec["b"] = rgb8[:, 0], rgb8[:, 1], rgb8[:, 2]
    with path.open("wb") as fh:
        fh.write(head.encode("ascii"))
        fh.write(rec.tobytes())


@dataclass(frozen=True)
class Cloud:
    """A read-back cloud: xyz (N,3) project CRS m, rgb (N,3) uint16, crs (pyproj.CRS or None)."""

    xyz: FloatArray
    rgb: np.ndarray
    crs: object


def read_cloud(path: str | Path) -> Cloud:
    """Read a LAS/LAZ cloud written by write_cloud (coordinates, colours, CRS)."""
    import laspy

    p = Path(path)
    try:
        las = laspy.read(str(p))
    except Exception as e:  # laspy raises several types for broken files
        raise DataError(f"cannot read point cloud ({e})", p) from None
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
    rgb = np.column_stack([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)])
    return Cloud(xyz, rgb, las.header.parse_crs())


def assign_with_poses(assigner, points_b: Sequence[FloatArray], positions_w: FloatArray, euler_rad: FloatArray,
                      covariances: FloatArray, assignments_out: list | None = None
                      ) -> tuple[list[FloatArray], np.ndarray, np.ndarray]:
    """Re-run an Assigner (estimators.base.Assigner) at each estimated pose.

    points_b: K arrays (N_k,3) body m; positions_w (K,3) world m; euler_rad (K,3); covariances (K,6,6).
    Returns per-epoch assigned world points (M_k,3), the number of assigned planes (K,) and a (K,) bool
    flag "a constraint facade was assigned" (plane_kind "constraint"). assignments_out: a list that receives
    the K Assignment objects themselves (e.g. for the degeneracy analysis)."""
    pts, n_planes, constraint = [], [], []
    for k, p in enumerate(points_b):
        pose = Pose(np.asarray(positions_w[k], float), np.asarray(euler_rad[k], float))
        a = assigner.assign(np.asarray(p, float).reshape(-1, 3), pose, np.asarray(covariances[k], float))
        if assignments_out is not None:
            assignments_out.append(a)
        pts.append(pose.transform(a.points_b) if a.n_points else np.zeros((0, 3)))
        n_planes.append(a.n_planes)
        constraint.append("constraint" in tuple(a.plane_kind))
    return pts, np.asarray(n_planes, dtype=int), np.asarray(constraint, dtype=bool)


def write_estimator_clouds(out_dir: str | Path, name: str, points_b: Sequence[FloatArray], positions_w: FloatArray,
                           euler_rad: FloatArray, frame=None, assigned_points_w: Sequence[FloatArray] | None = None,
                           times_s: FloatArray | None = None, fmt: str = "laz",
                           z_range: tuple[float, float] | None = None) -> dict[str, Path]:
    """Write clouds/<name>_all.<fmt> (every body point transformed with the estimator's pose of its epoch)
    and, if given, clouds/<name>_assigned.<fmt> (per-epoch assigned world points), RGB by altitude on one
    common scale (z_range, default the 1-99 % heights of the "all" cloud). out_dir is the RESULTS_DIR;
    points_b: K arrays (N_k,3) body m; positions_w (K,3) world m; euler_rad (K,3); times_s (K,) -> GPS time.
    Returns {"all": path, "assigned": path}."""
    clouds = Path(out_dir) / "clouds"
    pts, ep = transform_epoch_points(points_b, positions_w, euler_rad)
    if z_range is None:
        z_range = tuple(np.percentile(pts[:, 2], [1, 99])) if len(pts) else (0.0, 1.0)
    gps = None if times_s is None else np.asarray(times_s, float)[ep]
    out = {"all": write_cloud(clouds / f"{name}_all.{fmt}", pts, frame, altitude_rgb(pts[:, 2], z_range), gps)}
    if assigned_points_w is not None:
        ap = [np.asarray(a, float).reshape(-1, 3) for a in assigned_points_w]
        apts = np.vstack(ap) if ap else np.zeros((0, 3))
        agps = None
        if times_s is not None and len(ap) == len(times_s):
            agps = np.concatenate([np.full(len(a), float(times_s[k])) for k, a in enumerate(ap)] or [np.zeros(0)])
        out["assigned"] = write_cloud(clouds / f"{name}_assigned.{fmt}", apts, frame,
                                      altitude_rgb(apts[:, 2], z_range), agps)
    return out
