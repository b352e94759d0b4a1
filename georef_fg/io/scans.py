"""Laser scans: LAS/LAZ (laspy + lazrs) and PLY (open3d tensor API).

LAS conventions used here:
- coordinates are stored as scaled integers (`scale`, per-axis offset at the floor of the minimum), so
  absolute project coordinates (UTM) keep 0.1 mm; never write absolute coordinates as float32.
- `gps_time` = the measurement time (s) of each point; point format 6 (LAS 1.4) is written.
- `point_source_id` = the scanner id (which scanner of the platform measured the point).
- the CRS is written as an OGC WKT VLR; on reading, WKT VLRs and GeoTIFF keys are both understood.
- linear units: a CRS in feet (e.g. the Autzen sample, international feet) is converted to metres on
  reading: the points are multiplied by the unit factor and the CRS is replaced by the same CRS with metre
  axes; `ScanData.unit_factor` and `units` report it. Heights are assumed to be in the horizontal unit unless
  a GeoTIFF VerticalUnitsGeoKey says otherwise.
NaN coordinates cannot be stored in LAS: `write_scan_laz` drops those rows (logged) and returns the count.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from struct import error as struct_error
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pyproj

from georef_fg.conventions import FloatArray
from georef_fg.crs import crs_short_name, horizontal_crs, is_local_crs, resolve_crs
from georef_fg.errors import DataError

log = logging.getLogger(__name__)

_LAS = (".las", ".laz")
_PLY = (".ply",)
# GeoTIFF linear unit codes (EPSG) -> metres
_GEOTIFF_UNITS = {9001: 1.0, 9002: 0.3048, 9003: 1200.0 / 3937.0, 9030: 1852.0}
_GPS_FORMATS = {1, 3, 4, 5, 6, 7, 8, 9, 10}


@dataclass(frozen=True)
class ScanData:
    """Points of one scan file (or chunk).

    points: (N,3) float64 metres (file CRS, or scanner frame for dataset scans); gps_time: (N,) s or None;
    scanner_id: (N,) int (LAS point_source_id) or None; crs: pyproj CRS (metre axes) or None;
    unit_factor: metres per file unit (1 or e.g. 0.3048 for international feet); units: file unit name.
    """

    points: FloatArray
    gps_time: FloatArray | None
    scanner_id: np.ndarray | None
    crs: pyproj.CRS | None
    unit_factor: float = 1.0
    units: str = "metre"
    source: str = ""

    def __len__(self) -> int:
        return int(self.points.shape[0])


# ---------------------------------------------------------------------------------------------------------
# CRS and units
# ---------------------------------------------------------------------------------------------------------
def _metre_crs(crs: pyproj.CRS) -> pyproj.CRS:
    """The same CRS with every linear axis in metres (projection parameters keep their own units)."""
    d = crs.to_json_dict()

    def fix(node: Any) -> None:
        if isinstance(node, dict):
            cs = node.get("coordinate_system")
            if isinstance(cs, dict):
                for ax in cs.get("axis", []):
                    unit = ax.get("unit")
                    if (isinstance(unit, dict) and unit.get("type") == "LinearUnit") or unit in ("foot", "US survey foot"):
                        ax["unit"] = "metre"
            for key in ("components",):
                for sub in node.get(key, []) or []:
                    fix(sub)

    fix(d)
    d.pop("id", None)
    if "name" in d:
        d["name"] = f"{d['name']} (metre)"
    return pyproj.CRS.from_json_dict(d)


def _geokeys(header) -> dict[int, int]:
    for v in header.vlrs:
        if hasattr(v, "geo_keys"):
            return {int(k.id): int(k.value_offset) for k in v.geo_keys if k.tiff_tag_location == 0}
    return {}


def _las_crs(header, path: Path) -> tuple[pyproj.CRS | None, float, float, str]:
    """(CRS as in the file or None, horizontal unit factor, vertical unit factor, unit name)."""
    crs = None
    try:
        parsed = header.parse_crs()
    except Exception as exc:  # laspy raises various errors for broken VLRs
        log.warning("%s: cannot parse the CRS VLR (%s)", path, exc)
        parsed = None
    if parsed is not None:
        try:
            crs = pyproj.CRS.from_user_input(parsed)
        except pyproj.exceptions.CRSError as exc:
            log.warning("%s: unusable CRS in VLRs (%s)", path, exc)
    keys = _geokeys(header)
    if crs is None and keys:
        code = keys.get(3072) or keys.get(2048)
        if code and code != 32767:
            try:
                crs = pyproj.CRS.from_epsg(code)
            except pyproj.exceptions.CRSError:
                log.warning("%s: unknown EPSG code %s in GeoTIFF keys", path, code)
    hfac, name = 1.0, "metre"
    if crs is not None and not is_local_crs(crs):
        h = horizontal_crs(crs)
        if h.is_projected and h.axis_info:
            hfac = float(h.axis_info[0].unit_conversion_factor)
            name = h.axis_info[0].unit_name
    elif keys.get(3076) in _GEOTIFF_UNITS:
        hfac = _GEOTIFF_UNITS[keys[3076]]
        name = {9001: "metre", 9002: "foot", 9003: "US survey foot", 9030: "nautical mile"}[keys[3076]]
    vfac = _GEOTIFF_UNITS.get(keys.get(4099, -1), hfac)
    if crs is not None and crs.is_compound:
        from georef_fg.crs import vertical_crs

        v = vertical_crs(crs)
        if v is not None and v.axis_info:
            vfac = float(v.axis_info[0].unit_conversion_factor)
    return crs, hfac, vfac, name


# ---------------------------------------------------------------------------------------------------------
# LAS/LAZ
# ---------------------------------------------------------------------------------------------------------
def write_scan_laz(path: str | Path, points: FloatArray, gps_time: FloatArray | None = None,
                   scanner_id: np.ndarray | int | None = None, crs: Any = None, scale: float = 1e-4,
                   intensity: np.ndarray | None = None) -> int:
    """Write (N,3) metres points as LAS 1.4 point format 6 (.laz compressed with lazrs).

    gps_time (N,) s; scanner_id (N,) or one int -> point_source_id; crs -> WKT VLR. Rows with NaN
    coordinates are dropped (logged). Returns the number of points written.
    """
    import laspy

    path = Path(path)
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    n = len(P)
    t = None if gps_time is None else np.broadcast_to(np.asarray(gps_time, dtype=float), (n,))
    sid = None if scanner_id is None else np.broadcast_to(np.asarray(scanner_id), (n,))
    ok = np.all(np.isfinite(P), axis=1)
    if t is not None:
        ok &= np.isfinite(t)
    if not ok.all():
        log.warning("%s: %d of %d points with NaN/inf coordinates or time not written", path, int((~ok).sum()), n)
        P = P[ok]
        t = None if t is None else t[ok]
        sid = None if sid is None else sid[ok]
        intensity = None if intensity is None else np.asarray(intensity)[ok]
    if sid is not None and len(sid) and (sid.min() < 0 or sid.max() > 65535):
        raise DataError("scanner id must be in 0..65535 (LAS point_source_id)", path)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([scale] * 3)
    mins = P.min(axis=0) if len(P) else np.zeros(3)
    header.offsets = np.floor(mins)
    if crs is not None:
        c = resolve_crs(crs)
        if not is_local_crs(c):
            header.add_crs(c)
    las = laspy.LasData(header)
    las.x, las.y, las.z = P[:, 0], P[:, 1], P[:, 2]
    if t is not None:
        las.gps_time = t
    if sid is not None:
        las.point_source_id = sid.astype(np.uint16)
    if intensity is not None:
        las.intensity = np.asarray(intensity).astype(np.uint16)
    path.parent.mkdir(parents=True, exist_ok=True)
    las.write(str(path))
    return int(len(P))


def _las_to_scan(pts, header, path: Path, require_gps_time: bool, crs_info) -> ScanData:
    crs, hfac, vfac, unit = crs_info
    P = np.column_stack([np.asarray(pts.x, dtype=float), np.asarray(pts.y, dtype=float),
                         np.asarray(pts.z, dtype=float)])
    if hfac != 1.0 or vfac != 1.0:
        P *= np.array([hfac, hfac, vfac])
    has_t = header.point_format.id in _GPS_FORMATS
    if require_gps_time and not has_t:
        raise DataError(f"LAS point format {header.point_format.id} has no GPS time, which is needed here "
                        "(use point format 1, 3 or 6-10)", path)
    t = np.asarray(pts.gps_time, dtype=float) if has_t else None
    sid = np.asarray(pts.point_source_id).astype(np.int64)
    out_crs = crs
    if crs is not None and hfac != 1.0:
        out_crs = _metre_crs(crs)
    return ScanData(P, t, sid, out_crs, hfac, unit, str(path))


def _check_laz_chunk_table(path: Path, header) -> None:
    """Validate the LAZ chunk table before lazrs reads it: lazrs allocates `number_of_chunks` entries
    unchecked, and a corrupt count aborts the whole process ("memory allocation of N bytes failed")."""
    import struct

    if not any(getattr(v, "user_id", "") == "laszip encoded" for v in header.vlrs):
        return
    size = path.stat().st_size
    start = int(header.offset_to_point_data)
    with open(path, "rb") as fh:
        fh.seek(start)
        raw = fh.read(8)
        if len(raw) < 8:
            raise DataError("truncated LAZ file (no chunk table offset after the header)", path)
        off = struct.unpack("<q", raw)[0]
        if off == -1:  # offset not written in place: LASzip stores it in the last 8 bytes
            fh.seek(max(size - 8, 0))
            off = struct.unpack("<q", fh.read(8).rjust(8, b"\0"))[0]
        if not start + 8 <= off <= size - 8:
            raise DataError(f"broken LAZ file: chunk table offset {off} outside the point data "
                            f"({start + 8}..{size - 8})", path)
        fh.seek(off)
        _, n_chunks = struct.unpack("<II", fh.read(8))
    limit = min(int(header.point_count) + 1, size - start)
    if n_chunks > limit:
        raise DataError(f"broken LAZ file: chunk table with {n_chunks} chunks for {header.point_count} points "
                        f"in {size - start} bytes", path)


def _check_las_header(path: Path) -> None:
    """Bounds of the raw LAS header counts before laspy parses them: laspy loops over a corrupt
    `number_of_vlrs` (up to 4e9 empty records, a hang) and trusts the EVLR count and offset."""
    import struct

    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(375)
    if len(head) < 227 or head[:4] != b"LASF":
        raise DataError(f"not a LAS/LAZ file (no 'LASF' signature or header shorter than 227 bytes, "
                        f"{size} bytes)", path)
    minor = head[25]
    header_size, offset_points, n_vlrs = struct.unpack_from("<HII", head, 94)
    if not 227 <= header_size <= min(size, offset_points):
        raise DataError(f"broken LAS header: header size {header_size}, point data at {offset_points}, "
                        f"file {size} bytes", path)
    if offset_points > size:
        raise DataError(f"truncated LAS/LAZ file: point data at byte {offset_points} of {size}", path)
    if n_vlrs * 54 > offset_points - header_size:
        raise DataError(f"broken LAS header: {n_vlrs} VLRs cannot fit in the "
                        f"{offset_points - header_size} bytes before the point data", path)
    if minor >= 4 and len(head) >= 247:
        start_evlr, n_evlrs = struct.unpack_from("<QI", head, 235)
        if n_evlrs and (start_evlr > size or n_evlrs * 60 > size - start_evlr):
            raise DataError(f"broken LAS header: {n_evlrs} EVLRs at byte {start_evlr} of a {size}-byte file",
                            path)


def _open_las(path: Path):
    import laspy

    try:
        _check_las_header(path)
    except OSError as exc:
        raise DataError(f"cannot read LAS/LAZ file: {exc}", path) from exc
    try:
        reader = laspy.open(str(path))
    except Exception as exc:  # laspy/lazrs raise many types (LaspyException, LazrsError, OSError, ...)
        raise DataError(f"cannot read LAS/LAZ file: {exc}", path) from exc
    try:
        _check_laz_chunk_table(path, reader.header)
    except DataError:
        reader.close()
        raise
    except (OSError, struct_error) as exc:
        reader.close()
        raise DataError(f"cannot read the LAZ chunk table: {exc}", path) from exc
    return reader


def read_scan(path: str | Path, require_gps_time: bool = False) -> ScanData:
    """Read a LAS/LAZ/PLY scan; points in metres (feet converted). require_gps_time: DataError without it."""
    path = Path(path)
    if not path.is_file():
        raise DataError("no such scan file", path)
    suffix = path.suffix.lower()
    if suffix in _PLY:
        return _read_ply(path, require_gps_time)
    if suffix not in _LAS:
        raise DataError(f"unknown scan file type '{suffix}' (expected .las, .laz, .ply)", path)
    with _open_las(path) as reader:
        info = _las_crs(reader.header, path)
        try:
            pts = reader.read_points(reader.header.point_count)
        except Exception as exc:  # noqa: BLE001 - lazrs errors have no common base
            raise DataError(f"truncated or broken LAS/LAZ point data: {exc}", path) from exc
        if len(pts) != reader.header.point_count:
            raise DataError(f"truncated LAS/LAZ file: {len(pts)} of {reader.header.point_count} points", path)
        return _las_to_scan(pts, reader.header, path, require_gps_time, info)


def iter_scan_chunks(path: str | Path, chunk_size: int = 1_000_000,
                     require_gps_time: bool = False) -> Iterator[ScanData]:
    """Stream a LAS/LAZ (or PLY, in one chunk) file as ScanData chunks of at most chunk_size points."""
    path = Path(path)
    if path.suffix.lower() in _PLY:
        yield read_scan(path, require_gps_time)
        return
    if not path.is_file():
        raise DataError("no such scan file", path)
    with _open_las(path) as reader:
        info = _las_crs(reader.header, path)
        try:
            for pts in reader.chunk_iterator(int(chunk_size)):
                yield _las_to_scan(pts, reader.header, path, require_gps_time, info)
        except DataError:
            raise
        except Exception as exc:  # noqa: BLE001 - lazrs errors have no common base
            raise DataError(f"truncated or broken LAS/LAZ point data: {exc}", path) from exc


# ---------------------------------------------------------------------------------------------------------
# PLY
# ---------------------------------------------------------------------------------------------------------
def write_scan_ply(path: str | Path, points: FloatArray, gps_time: FloatArray | None = None,
                   scanner_id: np.ndarray | None = None) -> Path:
    """Write float64 points (+ optional gps_time, scanner_id vertex properties) as binary PLY (open3d)."""
    from georef_fg._o3d import o3d

    path = Path(path)
    P = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(P))
    if gps_time is not None:
        pc.point["gps_time"] = o3d.core.Tensor(np.asarray(gps_time, dtype=np.float64).reshape(-1, 1))
    if scanner_id is not None:
        pc.point["scanner_id"] = o3d.core.Tensor(np.asarray(scanner_id, dtype=np.int32).reshape(-1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    if not o3d.t.io.write_point_cloud(str(path), pc):
        raise DataError("open3d could not write the PLY file", path)
    return path


def _read_ply(path: Path, require_gps_time: bool) -> ScanData:
    from georef_fg._o3d import o3d

    with open(path, "rb") as fh:
        if fh.read(3) != b"ply":
            raise DataError("not a PLY file (missing 'ply' magic)", path)
    pc = o3d.t.io.read_point_cloud(str(path))
    keys = set(pc.point)
    if "positions" not in keys or len(pc.point["positions"]) == 0:
        raise DataError("PLY file without vertices", path)
    P = pc.point["positions"].numpy().astype(np.float64).reshape(-1, 3)
    t = None
    for name in ("gps_time", "timestamp", "time"):
        if name in keys:
            t = pc.point[name].numpy().astype(np.float64).reshape(-1)
            break
    if require_gps_time and t is None:
        raise DataError("PLY file has no gps_time/timestamp vertex property, which is needed here", path)
    sid = None
    for name in ("scanner_id", "point_source_id"):
        if name in keys:
            sid = pc.point[name].numpy().astype(np.int64).reshape(-1)
            break
    return ScanData(P, t, sid, None, 1.0, "metre", str(path))


# ---------------------------------------------------------------------------------------------------------
# statistics for `georef-fg inspect`
# ---------------------------------------------------------------------------------------------------------
def describe_scan(path: str | Path, crs: Any = None) -> dict[str, Any]:
    """{'points', 'crs', 'bounds' [x_min, y_min, z_min, x_max, y_max, z_max] (metres), 'has_gps_time',
    'scanner_ids'} plus 'units' (file unit; converted to metres) and 'nan_points'. Streams LAS/LAZ."""
    path = Path(path)
    user_crs = None if crs is None else resolve_crs(crs, source=path)
    n = 0
    nan = 0
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    ids: set[int] = set()
    has_t = False
    file_crs = None
    unit, fac = "metre", 1.0
    t_range = [np.inf, -np.inf]
    for chunk in iter_scan_chunks(path, 1_000_000):
        P = chunk.points
        ok = np.all(np.isfinite(P), axis=1)
        nan += int((~ok).sum())
        n += len(P)
        if ok.any():
            lo = np.minimum(lo, P[ok].min(axis=0))
            hi = np.maximum(hi, P[ok].max(axis=0))
        if chunk.scanner_id is not None:
            ids.update(int(i) for i in np.unique(chunk.scanner_id))
        if chunk.gps_time is not None and len(chunk.gps_time):
            has_t = True
            t_range = [min(t_range[0], float(np.nanmin(chunk.gps_time))),
                       max(t_range[1], float(np.nanmax(chunk.gps_time)))]
        file_crs, unit, fac = chunk.crs, chunk.units, chunk.unit_factor
    out_crs = user_crs if user_crs is not None else file_crs
    info: dict[str, Any] = {
        "points": n,
        "crs": crs_short_name(out_crs),
        "bounds": [float(v) for v in lo] + [float(v) for v in hi] if n > nan else None,
        "has_gps_time": has_t,
        "scanner_ids": sorted(ids),
        "units": unit if fac == 1.0 else f"{unit} (x {fac:g} m, converted to metres)",
        "nan_points": nan,
    }
    if has_t:
        info["gps_time_range"] = t_range
    return info


__all__ = ["ScanData", "describe_scan", "iter_scan_chunks", "read_scan", "write_scan_laz", "write_scan_ply"]
