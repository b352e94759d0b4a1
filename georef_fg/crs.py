"""Coordinate reference systems: name lookup, the local ENU frame, meridian convergence, the geoid guard.

Everything inside the package works in one *world* frame: the local topocentric east-north-up (ENU) frame
at the project origin (metres, see `georef_fg.conventions`). Files come in a *project CRS* (usually a
projected CRS, often compound with a vertical CRS such as EPSG:25832+7837). `LocalFrame` converts both ways.

Heights: the ENU conversion takes the project heights as they are (normal heights treated as ellipsoidal
heights). Shifting a point by the geoid undulation N along the ellipsoid normal changes horizontal distances
by N / R (47 m / 6371 km = 7.4 ppm in Germany) and leaves vertical differences alone, so this costs < 10 ppm;
and the conversion is exactly invertible, so results go back to the project CRS without loss.
A GNSS *ellipsoidal* height is something else: converting it to a normal height needs the quasigeoid grid
(`ellipsoidal_to_project_height`, which refuses to silently skip the grid).

Set `PROJ_NETWORK=OFF` for deterministic runs (the tests do).
"""
from __future__ import annotations

import logging
import re
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyproj
from numpy.typing import ArrayLike, NDArray
from pyproj.exceptions import CRSError
from pyproj.transformer import TransformerGroup

from georef_fg.errors import CRSMismatchError

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: A purely local engineering CRS (metres, x east, y north, z up) for simulations without a real CRS.
LOCAL_CRS_WKT = (
    'ENGCRS["local",EDATUM["local"],CS[Cartesian,3],'
    'AXIS["easting (E)",east,ORDER[1],LENGTHUNIT["metre",1]],'
    'AXIS["northing (N)",north,ORDER[2],LENGTHUNIT["metre",1]],'
    'AXIS["up (U)",up,ORDER[3],LENGTHUNIT["metre",1]]]'
)
_LOCAL_NAMES = {"local", "engineering", "local_enu", "none"}

# AdV (German surveying authorities) CRS URN parts: urn:adv:crs:<horizontal>[*<vertical>][*<quasigeoid>]
_ADV_HORIZONTAL = {
    "ETRS89_UTM31": 25831,
    "ETRS89_UTM32": 25832,
    "ETRS89_UTM33": 25833,
    "ETRS89_LAT-LON": 4258,
    "ETRS89_LATLON": 4258,
    "ETRS89": 4258,
    "DE_DHDN_3GK2": 31466,
    "DE_DHDN_3GK3": 31467,
    "DE_DHDN_3GK4": 31468,
    "DE_DHDN_3GK5": 31469,
}
_ADV_VERTICAL = {
    "DE_DHHN2016_NH": 7837,
    "DE_DHHN92_NH": 5783,
}
_ADV_QUASIGEOID = {"GCG2016", "GCG2011", "GCG05"}


class MissingGridError(CRSMismatchError):
    """A height transformation needs a PROJ grid (e.g. the GCG2016 quasigeoid) that is not installed."""


def local_crs() -> pyproj.CRS:
    """The engineering CRS used for purely local (simulated) projects."""
    return pyproj.CRS.from_wkt(LOCAL_CRS_WKT)


def is_local_crs(crs: pyproj.CRS) -> bool:
    """True for an engineering (local Cartesian) CRS: no projection, the frame is identity plus an offset."""
    return bool(crs.is_engineering) or crs.type_name == "Engineering CRS"


def _resolve_adv(name: str, source: Any) -> pyproj.CRS:
    rest = name[len("urn:adv:crs:"):]
    parts = [p for p in rest.split("*") if p]
    if not parts:
        raise CRSMismatchError(f"unknown CRS name '{name}' (empty AdV URN)", source)
    horiz = _ADV_HORIZONTAL.get(parts[0].upper())
    if horiz is None:
        raise CRSMismatchError(f"unknown CRS name '{name}': AdV horizontal part '{parts[0]}' not known "
                               f"(known: {', '.join(sorted(_ADV_HORIZONTAL))}); give the CRS explicitly "
                               "(e.g. --crs EPSG:25832+7837)", source)
    vert = None
    for p in parts[1:]:
        up = p.upper()
        if up in _ADV_VERTICAL:
            if vert is not None:
                raise CRSMismatchError(f"unknown CRS name '{name}': two vertical parts", source)
            vert = _ADV_VERTICAL[up]
        elif up in _ADV_QUASIGEOID:
            continue  # the quasigeoid model names how heights were derived; the vertical CRS is the same
        else:
            raise CRSMismatchError(f"unknown CRS name '{name}': AdV part '{p}' not known", source)
    code = f"EPSG:{horiz}" if vert is None else f"EPSG:{horiz}+{vert}"
    return pyproj.CRS.from_user_input(code)


def resolve_crs(name: str | int | pyproj.CRS, source: Any = None) -> pyproj.CRS:
    """A pyproj CRS from an AdV URN, an OGC (compound) URN, 'EPSG:x', 'EPSG:a+b', an EPSG int, WKT or 'LOCAL'.

    `source` names where the name came from (file or config key); an unknown name raises CRSMismatchError
    naming it.
    """
    if isinstance(name, pyproj.CRS):
        return name
    if isinstance(name, (int, np.integer)) and not isinstance(name, bool):
        try:
            return pyproj.CRS.from_epsg(int(name))
        except CRSError as exc:
            raise CRSMismatchError(f"unknown CRS name 'EPSG:{int(name)}'", source) from exc
    if not isinstance(name, str):
        raise CRSMismatchError(f"unknown CRS name {name!r} (expected a string, an EPSG code or a pyproj CRS)",
                               source)
    text = name.strip()
    if not text:
        raise CRSMismatchError("empty CRS name", source)
    if text.lower() in _LOCAL_NAMES:
        return local_crs()
    if text.lower().startswith("urn:adv:crs:"):
        return _resolve_adv(text, source)
    if re.fullmatch(r"\d+", text):
        text = f"EPSG:{text}"
    m = re.fullmatch(r"(?i)epsg:\s*(\d+)\s*\+\s*(\d+)", text)
    if m:
        text = f"EPSG:{m.group(1)}+{m.group(2)}"
    try:
        return pyproj.CRS.from_user_input(text)
    except CRSError as exc:
        raise CRSMismatchError(f"unknown CRS name '{name}' (give an EPSG code such as EPSG:25832+7837)",
                               source) from exc


def crs_short_name(crs: pyproj.CRS | None) -> str | None:
    """'EPSG:25832+7837', 'EPSG:3794', 'LOCAL', or the CRS name when it has no EPSG code; None for None."""
    if crs is None:
        return None
    if is_local_crs(crs):
        return "LOCAL"
    if crs.is_compound:
        codes = [s.to_epsg() for s in crs.sub_crs_list]
        if all(c is not None for c in codes):
            return "EPSG:" + "+".join(str(c) for c in codes)
    code = crs.to_epsg()
    if code is not None:
        return f"EPSG:{code}"
    auth = crs.to_authority()
    if auth is not None:
        return f"{auth[0]}:{auth[1]}"
    return crs.name


def horizontal_crs(crs: pyproj.CRS) -> pyproj.CRS:
    """The horizontal component of a (compound) CRS."""
    if crs.is_compound:
        for sub in crs.sub_crs_list:
            if not sub.is_vertical:
                return sub
    return crs


def vertical_crs(crs: pyproj.CRS) -> pyproj.CRS | None:
    """The vertical component of a compound CRS, or None."""
    if crs.is_compound:
        for sub in crs.sub_crs_list:
            if sub.is_vertical:
                return sub
    return None


def _vertical_unit_factor(crs: pyproj.CRS) -> float:
    """Metres per vertical unit of the project CRS (1 when it has no vertical axis)."""
    v = vertical_crs(crs)
    if v is not None and v.axis_info:
        return float(v.axis_info[0].unit_conversion_factor)
    return 1.0


def check_same_crs(a: pyproj.CRS | None, b: pyproj.CRS | None, source_a: Any, source_b: Any,
                   allow_missing_vertical: bool = True) -> None:
    """Raise CRSMismatchError unless `a` and `b` are the same CRS.

    With `allow_missing_vertical` a 2D CRS equal to the horizontal part of the other (compound) CRS is
    accepted (DGM1 GeoTIFFs are EPSG:25832 with DHHN2016 heights); this is logged.
    A None CRS is an error naming its source.
    """
    if a is None or b is None:
        missing = source_a if a is None else source_b
        raise CRSMismatchError("no CRS known for this input (set it explicitly, e.g. --crs EPSG:25832+7837)",
                               missing)
    if a.equals(b, ignore_axis_order=True):
        return
    if allow_missing_vertical and (a.is_compound != b.is_compound):
        comp, flat = (a, b) if a.is_compound else (b, a)
        if horizontal_crs(comp).equals(flat, ignore_axis_order=True):
            log.info("%s is %s and %s is %s: heights of the 2D input are taken as %s", source_a,
                     crs_short_name(a), source_b, crs_short_name(b), crs_short_name(vertical_crs(comp)))
            return
    raise CRSMismatchError(f"CRS mismatch: {crs_short_name(a)} ({source_a}) vs {crs_short_name(b)} "
                           f"({source_b}); convert one of them or set the CRS explicitly", source_b)


def _ellipsoid_params(crs: pyproj.CRS) -> str:
    ell = crs.ellipsoid
    if ell is None:
        return "+ellps=GRS80"
    if ell.inverse_flattening and np.isfinite(ell.inverse_flattening) and ell.inverse_flattening > 0:
        return f"+a={float(ell.semi_major_metre)!r} +rf={float(ell.inverse_flattening)!r}"
    return f"+a={float(ell.semi_major_metre)!r} +b={float(ell.semi_minor_metre)!r}"


def _as_points(a: ArrayLike) -> tuple[FloatArray, bool]:
    """(N,3) or (3,) -> ((N,3) float array, whether the input was a single point)."""
    P = np.asarray(a, dtype=float)
    single = P.ndim == 1
    P = np.atleast_2d(P)
    if P.shape[-1] != 3:
        raise ValueError(f"expected (N,3) coordinates, got shape {P.shape}")
    return P, single


@dataclass(frozen=True)
class LocalFrame:
    """The world frame: local topocentric ENU at `origin` (project CRS coordinates, (3,)).

    Exact conversion (no flat-earth approximation): project CRS horizontal -> geographic -> geocentric ->
    topocentric at the origin; project heights are used as given (see the module docstring: < 10 ppm).
    For an engineering (local) CRS the conversion is identity with the origin as offset.
    Picklable: pyproj objects are rebuilt lazily from the CRS WKT.
    """

    crs: pyproj.CRS
    origin: FloatArray
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        crs = resolve_crs(self.crs)
        o = np.asarray(self.origin, dtype=float).reshape(-1)
        if o.shape == (2,):
            o = np.array([o[0], o[1], 0.0])
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise CRSMismatchError(f"local frame origin must be 3 finite numbers, got {self.origin!r}")
        object.__setattr__(self, "crs", crs)
        object.__setattr__(self, "origin", o)
        o.setflags(write=False)

    # -- pickling: drop the transformer cache ------------------------------------------------------------
    def __getstate__(self) -> dict:
        return {"crs": self.crs.to_wkt(), "origin": self.origin.tolist()}

    def __setstate__(self, state: dict) -> None:
        object.__setattr__(self, "crs", pyproj.CRS.from_wkt(state["crs"]))
        o = np.asarray(state["origin"], dtype=float)
        o.setflags(write=False)
        object.__setattr__(self, "origin", o)
        object.__setattr__(self, "_cache", {})

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LocalFrame):
            return NotImplemented
        return bool(self.crs.equals(other.crs)) and bool(np.array_equal(self.origin, other.origin))

    def __hash__(self) -> int:
        return hash((crs_short_name(self.crs), tuple(self.origin)))

    @property
    def is_local(self) -> bool:
        """True for an engineering CRS (identity plus offset)."""
        return is_local_crs(self.crs)

    def _transformers(self) -> tuple[pyproj.Transformer, pyproj.Transformer]:
        """(project horizontal -> geographic lon/lat deg, geographic lon/lat/h -> topocentric ENU)."""
        if "tr" not in self._cache:
            horiz = horizontal_crs(self.crs)
            geo = horiz.geodetic_crs
            if geo is None:
                raise CRSMismatchError(f"CRS {crs_short_name(self.crs)} has no geodetic datum; use LOCAL "
                                       "for a purely local frame")
            if horiz.is_geographic:
                to_geo = pyproj.Transformer.from_crs(horiz, geo.to_2d() if hasattr(geo, "to_2d") else geo,
                                                     always_xy=True)
            else:
                to_geo = pyproj.Transformer.from_crs(horiz, geo, always_xy=True)
            lon0, lat0 = (float(v) for v in to_geo.transform(float(self.origin[0]), float(self.origin[1])))
            h0 = float(self.origin[2]) * _vertical_unit_factor(self.crs)
            ell = _ellipsoid_params(geo)
            pipe = (f"+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad "
                    f"+step +proj=cart {ell} "
                    f"+step +proj=topocentric {ell} +lon_0={lon0!r} +lat_0={lat0!r} +h_0={h0!r}")
            to_enu = pyproj.Transformer.from_pipeline(pipe)
            self._cache["tr"] = (to_geo, to_enu)
            self._cache["lonlat0"] = (float(lon0), float(lat0))
        return self._cache["tr"]

    def origin_lonlat(self) -> tuple[float, float]:
        """Geographic longitude, latitude (deg) of the origin on the CRS's own datum."""
        self._transformers()
        return self._cache["lonlat0"]

    def to_local(self, xyz: ArrayLike) -> FloatArray:
        """(N,3) or (3,) project-CRS coordinates -> world ENU metres, same shape. NaN stays NaN."""
        P, single = _as_points(xyz)
        if self.is_local:
            out = P - self.origin
        else:
            to_geo, to_enu = self._transformers()
            lon, lat = to_geo.transform(P[:, 0], P[:, 1])
            h = P[:, 2] * _vertical_unit_factor(self.crs)
            e, n, u = to_enu.transform(lon, lat, h)
            out = np.column_stack([e, n, u]).astype(float)
        return out[0] if single else out

    def to_project(self, enu: ArrayLike) -> FloatArray:
        """(N,3) or (3,) world ENU metres -> project-CRS coordinates, same shape."""
        P, single = _as_points(enu)
        if self.is_local:
            out = P + self.origin
        else:
            to_geo, to_enu = self._transformers()
            lon, lat, h = to_enu.transform(P[:, 0], P[:, 1], P[:, 2], direction="INVERSE")
            x, y = to_geo.transform(lon, lat, direction="INVERSE")
            out = np.column_stack([x, y, np.asarray(h) / _vertical_unit_factor(self.crs)]).astype(float)
        return out[0] if single else out

    def to_dict(self) -> dict[str, Any]:
        """{'crs': short name or WKT, 'origin': [x, y, z]} for dataset.toml and results."""
        name = crs_short_name(self.crs)
        crs_text = name if name is not None and (name == "LOCAL" or name.startswith("EPSG:")) else self.crs.to_wkt()
        return {"crs": crs_text, "origin": [float(v) for v in self.origin]}

    @staticmethod
    def from_dict(d: dict[str, Any], source: Any = None) -> "LocalFrame":
        if not isinstance(d, dict):
            raise CRSMismatchError("local frame must be a table with 'crs' and 'origin'", source)
        try:
            return LocalFrame(resolve_crs(d["crs"], source), np.asarray(d["origin"], dtype=float))
        except KeyError as exc:
            raise CRSMismatchError(f"local frame needs 'crs' and 'origin' (missing {exc})", source) from exc
        except (TypeError, ValueError) as exc:  # origin not numeric / ragged
            raise CRSMismatchError(f"local frame origin must be 3 finite numbers ({exc})", source) from None
        except CRSMismatchError as exc:  # from LocalFrame.__post_init__, which knows no source
            if exc.source is None and source is not None:
                exc.source = str(source)
            raise


def make_local_frame(crs: str | int | pyproj.CRS, origin_xyz: ArrayLike) -> LocalFrame:
    """LocalFrame with the ENU origin at `origin_xyz` (project CRS)."""
    return LocalFrame(resolve_crs(crs), np.asarray(origin_xyz, dtype=float))


def heading_convergence_rad(frame: LocalFrame) -> float:
    """Meridian convergence gamma (rad) of the projected CRS at the frame origin.

    Grid azimuth = true azimuth - gamma (azimuths clockwise from north). In ENU yaw terms (kappa counter-
    clockwise from east): kappa_grid = kappa_true + gamma. 0 for a local or geographic CRS.
    """
    if frame.is_local:
        return 0.0
    horiz = horizontal_crs(frame.crs)
    if not horiz.is_projected:
        return 0.0
    lon, lat = frame.origin_lonlat()
    factors = pyproj.Proj(horiz).get_factors(lon, lat)
    return float(np.deg2rad(factors.meridian_convergence))


def _missing_grids(group: TransformerGroup) -> list[str]:
    names: list[str] = []
    for op in group.unavailable_operations:
        for g in getattr(op, "grids", []) or []:
            if not g.available and g.short_name and g.short_name not in names:
                names.append(g.short_name)
    return names


def ellipsoidal_to_project_height(lon_deg: ArrayLike, lat_deg: ArrayLike, h_ellipsoidal_m: ArrayLike,
                                  project_crs: str | int | pyproj.CRS, *, allow_ballpark: bool = False,
                                  geoid_undulation_m: float | ArrayLike | None = None,
                                  source: Any = None) -> FloatArray:
    """GNSS (lon, lat, ellipsoidal height) on the project CRS's datum -> (N,3) project coordinates (x, y, H).

    The geoid guard: when the best transformation to the vertical CRS needs a grid that is not installed
    (e.g. `de_bkg_gcg2016.tif` for DHHN2016), PROJ would silently use a ballpark transformation that skips
    the ~47 m undulation. This raises MissingGridError naming the grid unless `allow_ballpark` (logged) or
    `geoid_undulation_m` (N, H = h - N) is given. For a 2D project CRS the height is returned unchanged.
    """
    crs = resolve_crs(project_crs, source)
    lon = np.atleast_1d(np.asarray(lon_deg, dtype=float))
    lat = np.atleast_1d(np.asarray(lat_deg, dtype=float))
    h = np.atleast_1d(np.asarray(h_ellipsoidal_m, dtype=float))
    horiz = horizontal_crs(crs)
    geo = horiz.geodetic_crs
    if geo is None:
        raise CRSMismatchError(f"CRS {crs_short_name(crs)} has no geodetic datum", source)
    to_h = pyproj.Transformer.from_crs(geo, horiz, always_xy=True)
    x, y = to_h.transform(lon, lat)
    vert = vertical_crs(crs)
    if vert is None:
        return np.column_stack([x, y, h])
    vfac = _vertical_unit_factor(crs)
    if geoid_undulation_m is not None:
        H = (h - np.asarray(geoid_undulation_m, dtype=float)) / vfac
        return np.column_stack([x, y, H])
    geo3d = geo.to_3d()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        group = TransformerGroup(geo3d, crs, always_xy=True)
    if not group.best_available:
        missing = _missing_grids(group) or ["(unknown grid)"]
        if not allow_ballpark:
            raise MissingGridError(
                f"converting ellipsoidal heights to {crs_short_name(crs)} needs the PROJ grid "
                f"{', '.join(missing)}, which is not installed; install it into the PROJ data directory "
                "(pyproj.datadir.get_user_data_dir()), give the geoid undulation, or allow the ballpark "
                "conversion (heights off by the undulation, ~47 m in Germany)", source)
        log.warning("ballpark height conversion to %s without grid %s: heights are off by the geoid "
                    "undulation", crs_short_name(crs), ", ".join(missing))
    if not group.transformers:
        raise CRSMismatchError(f"no transformation from {crs_short_name(geo3d)} to {crs_short_name(crs)}",
                               source)
    X, Y, H = group.transformers[0].transform(lon, lat, h)
    return np.column_stack([X, Y, H])


__all__ = [
    "LOCAL_CRS_WKT", "LocalFrame", "MissingGridError", "check_same_crs", "crs_short_name",
    "ellipsoidal_to_project_height", "heading_convergence_rad", "horizontal_crs", "is_local_crs",
    "local_crs", "make_local_frame", "resolve_crs", "vertical_crs",
]
