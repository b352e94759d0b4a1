"""DTM files: GeoTIFF (rasterio), DGM1 XYZ ASCII (`x y z` lines, also .xyz.gz), the TrixiBottomTopography
text layout, and a GeoTIFF writer.

Node positions: a DTM sample is a grid NODE. GDAL normalises the geotransform to the pixel-corner (area)
convention also for PixelIsPoint files (it shifts the tie point by half a pixel), so in both cases the nodes
are the pixel centres of rasterio's transform; the Slovenian 1 m tile (bounds on half metres) has its nodes
on whole metres. XYZ files list the nodes themselves.

Project CRS -> world: the file grid is regular in the project CRS; the world (local ENU) frame is rotated by
the meridian convergence and scaled by the projection's scale factor against it. `read_dtm` converts every
file node exactly into the world frame (`DTM.nodes`; nothing is resampled, no node is lost); for a LOCAL
(engineering) frame the grid is only shifted. `write_geotiff` writes such a DTM back exactly; a DTM defined
on a regular *world* grid (simulations) with a projected frame is resampled once onto a project-CRS grid
of the same resolution (bilinear; exact conversion of each node by iterating the frame transformation).
"""
from __future__ import annotations

import gzip
import logging
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pyproj

from georef_fg.conventions import FloatArray
from georef_fg.crs import (LocalFrame, check_same_crs, crs_short_name, horizontal_crs, is_local_crs,
                           make_local_frame, resolve_crs)
from georef_fg.errors import GeorefError, ModelFileError
from georef_fg.objectspace.dtm import DTM

log = logging.getLogger(__name__)

_TIFF = (".tif", ".tiff")
_NODATA_XYZ = -9999.0


class _Grid:
    """A regular grid in file (project CRS) coordinates: node (r, c) at (X0 + c*res, Y0 + r*res), rows
    increasing northwards."""

    def __init__(self, X0: float, Y0: float, res: float, heights: FloatArray, crs: pyproj.CRS | None,
                 kind: str, extra: dict | None = None) -> None:
        self.X0, self.Y0, self.res = float(X0), float(Y0), float(res)
        self.heights = np.asarray(heights, dtype=float)
        self.crs = crs
        self.kind = kind
        self.extra = extra or {}


# ---------------------------------------------------------------------------------------------------------
# file readers -> _Grid
# ---------------------------------------------------------------------------------------------------------
def _read_geotiff(path: Path) -> _Grid:
    import rasterio
    from rasterio.errors import RasterioIOError

    try:
        with rasterio.open(path) as ds:
            T = ds.transform
            if abs(T.b) > 1e-12 or abs(T.d) > 1e-12:
                raise ModelFileError("rotated or sheared GeoTIFF grids are not supported", path)
            if abs(abs(T.a) - abs(T.e)) > 1e-9 * abs(T.a):
                raise ModelFileError(f"non-square pixels ({abs(T.a)} x {abs(T.e)}) are not supported", path)
            band = ds.read(1, masked=True)
            z = np.ma.filled(band.astype(float), np.nan)
            if ds.nodata is not None and np.isfinite(ds.nodata):
                z[z == ds.nodata] = np.nan
            crs = None if ds.crs is None else pyproj.CRS.from_wkt(ds.crs.to_wkt())
            area_or_point = ds.tags().get("AREA_OR_POINT", "Area")
            nodata = ds.nodata
    except RasterioIOError as exc:
        raise ModelFileError(f"cannot read GeoTIFF: {exc}", path) from exc
    res = abs(T.a)
    ny, nx = z.shape
    # node (row i, col j) of the file is the pixel centre (see the module docstring)
    xs = T.c + T.a * (np.arange(nx) + 0.5)
    ys = T.f + T.e * (np.arange(ny) + 0.5)
    if T.a < 0:
        z, xs = z[:, ::-1], xs[::-1]
    if T.e < 0:  # north-up file: first row is the northernmost
        z, ys = z[::-1, :], ys[::-1]
    return _Grid(xs[0], ys[0], res, z, crs, "GeoTIFF",
                 {"area_or_point": area_or_point, "nodata_value": nodata})


def _open_text(path: Path):
    if path.name.lower().endswith(".gz"):
        return gzip.open(path, "rt", encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")


def _read_trixi(path: Path, text: str) -> _Grid:
    values = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    try:
        nx, ny = int(float(values[0])), int(float(values[1]))
        nums = np.array(values[2:], dtype=float)
    except (IndexError, ValueError, OverflowError) as exc:  # OverflowError: a count of 'inf'
        raise ModelFileError(f"not a valid Trixi DTM text file ({exc})", path) from exc
    if nums.size != nx + ny + nx * ny:
        raise ModelFileError(f"Trixi DTM text file: expected {nx} x, {ny} y and {nx * ny} z values, found "
                             f"{nums.size} numbers in total", path)
    xs, ys, z = nums[:nx], nums[nx:nx + ny], nums[nx + ny:].reshape(ny, nx)  # z row j = y_j, x fastest
    return _grid_from_axes(path, xs, ys, z, "Trixi text")


def _grid_from_axes(path: Path, xs: FloatArray, ys: FloatArray, z: FloatArray, kind: str) -> _Grid:
    if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(ys))):
        raise ModelFileError("NaN or infinite x/y grid coordinates", path)
    if np.any(np.isinf(z)):
        raise ModelFileError("infinite height value(s) (use NaN or -9999 for nodata)", path)
    if xs.size > 1 and xs[1] < xs[0]:
        xs, z = xs[::-1], z[:, ::-1]
    if ys.size > 1 and ys[1] < ys[0]:
        ys, z = ys[::-1], z[::-1, :]
    dx, dy = np.diff(xs), np.diff(ys)
    if xs.size < 2 or ys.size < 2:
        raise ModelFileError("a DTM needs at least 2 x 2 nodes", path)
    res = float(dx[0])
    for name, d in (("x", dx), ("y", dy)):
        if np.any(d <= 0) or np.max(np.abs(d - res)) > 1e-6 * max(res, 1.0):
            raise ModelFileError(f"irregular grid: {name} spacings range {d.min():g}..{d.max():g} "
                                 f"(a regular grid with equal x and y spacing is required)", path)
    z = np.where(z <= _NODATA_XYZ, np.nan, z)
    return _Grid(xs[0], ys[0], res, z, None, kind)


def _sorted_unique(a: FloatArray) -> FloatArray:
    """np.unique without the (slow, hash-based in numpy 2) generic path."""
    s = np.sort(a)
    return s[np.concatenate([[True], s[1:] != s[:-1]])]


def _read_xyz(path: Path, text: str) -> _Grid:
    first, _, rest = text.lstrip().partition("\n")
    try:
        [float(v) for v in first.replace(",", " ").replace(";", " ").split()]
    except ValueError:
        text = rest  # a header line such as 'x y z'
    cleaned = text.replace(",", " ").replace(";", " ") if ("," in text or ";" in text) else text
    try:
        nums = np.array(cleaned.split(), dtype=float)
    except ValueError as exc:
        raise ModelFileError(f"not an 'x y z' DTM text file ({str(exc)[:80]})", path) from exc
    if nums.size == 0 or nums.size % 3:
        raise ModelFileError(f"'x y z' DTM file: {nums.size} numbers is not a multiple of 3", path)
    P = nums.reshape(-1, 3)
    if not np.all(np.isfinite(P[:, :2])):
        raise ModelFileError("'x y z' DTM file contains NaN or infinite coordinates", path)
    if np.any(np.isinf(P[:, 2])):
        raise ModelFileError("'x y z' DTM file contains infinite heights (use NaN or -9999 for nodata)", path)
    ux, uy = _sorted_unique(P[:, 0]), _sorted_unique(P[:, 1])
    if ux.size < 2 or uy.size < 2:
        raise ModelFileError("irregular grid: fewer than 2 distinct x or y values", path)
    res = float(np.min(np.diff(ux)))
    fx = (P[:, 0] - ux[0]) / res
    fy = (P[:, 1] - uy[0]) / res
    cx, cy = np.rint(fx), np.rint(fy)
    off = max(np.max(np.abs(fx - cx)), np.max(np.abs(fy - cy)))
    if off > 1e-3:
        raise ModelFileError(f"irregular grid: points are up to {off * res:.3g} m off a {res:g} m lattice "
                             f"(x spacings {np.diff(ux).min():g}..{np.diff(ux).max():g}, y spacings "
                             f"{np.diff(uy).min():g}..{np.diff(uy).max():g})", path)
    nx, ny = int(cx.max()) + 1, int(cy.max()) + 1
    if nx * ny > 50_000_000:
        raise ModelFileError(f"irregular grid: {nx} x {ny} lattice nodes for {len(P)} points", path)
    flat = cy.astype(np.int64) * nx + cx.astype(np.int64)
    if np.bincount(flat, minlength=nx * ny).max() > 1:
        raise ModelFileError("irregular grid: duplicate x y positions", path)
    z = np.full(nx * ny, np.nan)
    z[flat] = P[:, 2]
    missing = nx * ny - len(P)
    if missing > 0.5 * nx * ny:
        raise ModelFileError(f"irregular grid: only {len(P)} points for a {nx} x {ny} lattice of {res:g} m",
                             path)
    if missing:
        log.warning("%s: %d of %d grid nodes missing (nodata)", path, missing, nx * ny)
    z = z.reshape(ny, nx)
    z[z <= _NODATA_XYZ] = np.nan
    return _Grid(ux[0], uy[0], res, z, None, "XYZ")


def _read_grid(path: Path) -> _Grid:
    path = Path(path)
    if not path.is_file():
        raise ModelFileError("no such DTM file", path)
    if path.suffix.lower() in _TIFF:
        return _read_geotiff(path)
    try:
        with _open_text(path) as fh:
            text = fh.read()
    except (OSError, EOFError, gzip.BadGzipFile, zlib.error) as exc:  # zlib.error: corrupt .gz stream
        raise ModelFileError(f"cannot read DTM text file: {exc}", path) from exc
    head = text.lstrip()[:200].lower()
    if head.startswith("# number of x values"):
        return _read_trixi(path, text)
    if not head:
        raise ModelFileError("empty DTM file", path)
    return _read_xyz(path, text)


# ---------------------------------------------------------------------------------------------------------
# project grid -> world DTM
# ---------------------------------------------------------------------------------------------------------
def _project_dtm(g: _Grid) -> DTM:
    return DTM(g.X0, g.Y0, g.res, g.heights, None, "")


def _grid_to_world(g: _Grid, frame: LocalFrame, source: str) -> DTM:
    """Exact conversion of every file node to the world frame (no resampling); see objectspace.dtm."""
    ny, nx = g.heights.shape
    X, Y = np.meshgrid(g.X0 + g.res * np.arange(nx), g.Y0 + g.res * np.arange(ny))
    H = g.heights
    fill = float(np.nanmedian(H))
    W = frame.to_local(np.column_stack([X.ravel(), Y.ravel(), np.where(np.isfinite(H), H, fill).ravel()]))
    W = W.reshape(ny, nx, 3)
    heights = np.where(np.isfinite(H), W[..., 2], np.nan)
    return DTM(g.X0, g.Y0, g.res * _unit_factor(frame.crs), heights, frame, source, nodes=W)


def _unit_factor(crs: pyproj.CRS | None) -> float:
    if crs is None or is_local_crs(crs):
        return 1.0
    h = horizontal_crs(crs)
    if h.axis_info and h.is_projected:
        return float(h.axis_info[0].unit_conversion_factor)
    return 1.0


def _file_crs(g: _Grid, path: Path, crs: Any, frame: LocalFrame | None) -> pyproj.CRS:
    if crs is not None:
        user = resolve_crs(crs, source=path)
        if g.crs is not None and not g.crs.equals(user, ignore_axis_order=True):
            log.warning("%s: file CRS %s overridden by the given CRS %s", path, crs_short_name(g.crs),
                        crs_short_name(user))
        return user
    if g.crs is not None:
        return g.crs
    if g.kind != "GeoTIFF" and frame is not None:
        log.info("%s: %s file has no CRS; taking the frame's %s", path, g.kind, crs_short_name(frame.crs))
        return frame.crs
    what = "GeoTIFF without CRS" if g.kind == "GeoTIFF" else f"{g.kind} DTM files carry no CRS"
    raise ModelFileError(f"{what}: give the CRS explicitly (e.g. --crs EPSG:25832)", path)


def read_dtm(path: str | Path, crs: Any = None, frame: LocalFrame | None = None) -> DTM:
    """Read a DTM file (GeoTIFF, XYZ/.xyz.gz, Trixi text) into a world-frame DTM.

    crs: the file's CRS when it has none (or to override it); frame: the project's LocalFrame (its CRS
    must match the file's: CRSMismatchError otherwise). frame None: a frame at the grid centre (x, y rounded
    to 1 m, z = lowest height rounded to 1 m).
    """
    path = Path(path)
    g = _read_grid(path)
    if not np.any(np.isfinite(g.heights)):
        raise ModelFileError("DTM has no valid height (all nodata)", path)
    fcrs = _file_crs(g, path, crs, frame)
    if frame is None:
        ny, nx = g.heights.shape
        cx = np.round(g.X0 + 0.5 * (nx - 1) * g.res)
        cy = np.round(g.Y0 + 0.5 * (ny - 1) * g.res)
        frame = make_local_frame(fcrs, [cx, cy, np.round(np.nanmin(g.heights))])
    else:
        check_same_crs(frame.crs, fcrs, "project frame", path)
    try:
        if frame.is_local:
            o = frame.origin
            return DTM(g.X0 - o[0], g.Y0 - o[1], g.res, g.heights - o[2], frame, str(path))
        return _grid_to_world(g, frame, str(path))
    except GeorefError as exc:
        if exc.source is None:
            exc.source = str(path)
        raise


# ---------------------------------------------------------------------------------------------------------
# writer
# ---------------------------------------------------------------------------------------------------------
def write_geotiff(dtm: DTM, path: str | Path, crs: Any = None, iterations: int = 3) -> Path:
    """Write the DTM as a float32 GeoTIFF (nodes = pixel centres, AREA_OR_POINT=Area, nodata -9999).

    With a real (projected) frame the world grid is resampled onto a project-CRS grid of the same
    resolution (aligned to whole multiples of it); with a LOCAL frame or no frame it is written as is
    (LOCAL: shifted by the origin, no CRS tag unless `crs` is given).
    """
    import rasterio
    from rasterio.transform import from_origin

    path = Path(path)
    frame = dtm.frame
    res = dtm.resolution_m
    if dtm.nodes is not None and frame is not None and not frame.is_local:
        out_crs = frame.crs
        ny, nx = dtm.shape
        fill = float(np.nanmedian(dtm.heights))
        nodes = dtm.nodes.reshape(-1, 3).copy()
        bad = ~np.isfinite(nodes[:, 2])
        nodes[bad, 2] = fill
        P = frame.to_project(nodes)
        X0, Y0 = dtm.x0, dtm.y0
        res = dtm.resolution_m / _unit_factor(frame.crs)
        Z = np.where(bad, np.nan, P[:, 2]).reshape(ny, nx)
    elif frame is None or frame.is_local:
        off = np.zeros(3) if frame is None else frame.origin
        X0, Y0 = dtm.x0 + off[0], dtm.y0 + off[1]
        Z = dtm.heights + off[2]
        out_crs = None if crs is None else resolve_crs(crs)
    else:
        out_crs = frame.crs
        b = dtm.bounds()
        zref = float(np.nanmedian(dtm.heights))
        corners = np.array([[x, y, zref] for x in (b[0], b[3]) for y in (b[1], b[4])])
        P = frame.to_project(corners)
        res_p = res / _unit_factor(frame.crs)
        X0 = np.floor(P[:, 0].min() / res_p) * res_p
        Y0 = np.floor(P[:, 1].min() / res_p) * res_p
        nx = int(np.ceil((P[:, 0].max() - X0) / res_p)) + 1
        ny = int(np.ceil((P[:, 1].max() - Y0) / res_p)) + 1
        X, Y = np.meshgrid(X0 + res_p * np.arange(nx), Y0 + res_p * np.arange(ny))
        X, Y = X.ravel(), Y.ravel()
        H = np.full(X.shape, zref + frame.origin[2])
        for _ in range(iterations):
            W = frame.to_local(np.column_stack([X, Y, H]))
            u = dtm.height(W[:, :2])
            good = np.isfinite(u)
            Q = frame.to_project(np.column_stack([W[:, 0], W[:, 1], np.where(good, u, zref)]))
            H = np.where(good, Q[:, 2], H)
        Z = np.where(good, H, np.nan).reshape(ny, nx)
        res = res_p
    Zf = np.where(np.isfinite(Z), Z, -9999.0).astype(np.float32)[::-1, :]  # north-up
    ny, nx = Zf.shape
    transform = from_origin(X0 - 0.5 * res, Y0 + (ny - 1) * res + 0.5 * res, res, res)
    wkt = None if out_crs is None or is_local_crs(out_crs) else out_crs.to_wkt()
    with rasterio.open(path, "w", driver="GTiff", width=nx, height=ny, count=1, dtype="float32",
                       crs=wkt, transform=transform, nodata=-9999.0, compress="deflate") as ds:
        ds.write(Zf, 1)
        ds.update_tags(AREA_OR_POINT="Area")
    return path


# ---------------------------------------------------------------------------------------------------------
# statistics for `georef-fg inspect`
# ---------------------------------------------------------------------------------------------------------
def describe_dtm(path: str | Path, crs: Any = None) -> dict[str, Any]:
    """{'format', 'crs', 'shape' [ny, nx], 'resolution_m', 'bounds' [x_min, y_min, z_min, x_max, y_max, z_max]
    of the nodes in the file CRS, 'z_min', 'z_max', 'nodata_cells'} (nodata_cells = nodes without height).
    A GeoTIFF without CRS and without `crs` is an error; XYZ/Trixi files report crs None."""
    path = Path(path)
    g = _read_grid(path)
    if crs is not None:
        fcrs = resolve_crs(crs, source=path)
    elif g.crs is not None:
        fcrs = g.crs
    elif g.kind == "GeoTIFF":
        raise ModelFileError("GeoTIFF without CRS: give the CRS explicitly (e.g. --crs EPSG:25832)", path)
    else:
        fcrs = None
    H = g.heights
    ny, nx = H.shape
    finite = np.isfinite(H)
    zmin = float(np.nanmin(H)) if finite.any() else None
    zmax = float(np.nanmax(H)) if finite.any() else None
    info: dict[str, Any] = {
        "format": g.kind,
        "crs": crs_short_name(fcrs),
        "shape": [int(ny), int(nx)],
        "resolution_m": float(g.res * _unit_factor(fcrs)),
        "bounds": [float(g.X0), float(g.Y0), zmin, float(g.X0 + (nx - 1) * g.res),
                   float(g.Y0 + (ny - 1) * g.res), zmax],
        "z_min": zmin,
        "z_max": zmax,
        "nodata_cells": int((~finite).sum()),
    }
    if "area_or_point" in g.extra:
        info["area_or_point"] = g.extra["area_or_point"]
    return info


__all__ = ["describe_dtm", "read_dtm", "write_geotiff"]
