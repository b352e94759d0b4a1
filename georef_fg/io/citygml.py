"""CityGML 1.0 / 2.0 building models: a streaming reader (lxml iterparse) and a CityGML 2.0 writer.

Reading (`read_citygml`):
- elements are matched by local name, so CityGML 1.0, 2.0 (and the AdV profile) read alike;
- every `bldg:Building` (with its `BuildingPart`s) is parsed when its end tag arrives and then cleared, so
  memory stays flat in the file size (only the polygons kept and the set of gml:ids grow);
- geometry comes from the semantic surfaces in `boundedBy` (Wall/Roof/Ground/Closure -> their kinds,
  OuterCeiling/OuterFloor and openings (Window, Door) -> "other"), any LoD 0-3 (`lodNMultiSurface`,
  `lodNSolid`, `lodNGeometry`); the highest LoD present in each building is used unless `lod=` is given;
- `xlink:href` references (e.g. `lod2Solid` made of references to the `boundedBy` polygons) are never read as
  geometry, only checked: a reference whose target does not exist in the file is an error. A polygon defined
  outside the semantic surfaces takes the kind of a semantic surface that references it; an inline polygon
  outside the semantic surfaces that repeats a semantic polygon vertex for vertex is dropped (no double count);
- polygons with fewer than three distinct vertices, NaN/inf coordinates, implausibly large coordinates
  (|coordinate| > MAX_ABS_COORD_M, or a model bbox wider than MAX_EXTENT_M: a corrupt far-off vertex), a
  duplicate gml:id, a broken xlink,
  empty or truncated XML, a non-CityGML file, or no srsName without `crs=` raise ModelFileError (or
  CRSMismatchError for an unknown CRS name) naming the file; polygons far from planar are skipped with one
  warning giving their count.
Coordinates are converted once into the world frame (local ENU, `georef_fg.crs.LocalFrame`).
"""
from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
from lxml import etree

from georef_fg.errors import CRSMismatchError, GeorefError, ModelFileError
from georef_fg.objectspace.building import (BuildingModel, DegeneratePolygonError, build_model,
                                            facade_from_rings, ring_area_vector)

log = logging.getLogger(__name__)

__all__ = ["read_citygml", "write_citygml", "scan_citygml", "SEMANTIC_KINDS", "DEFAULT_PLANARITY_TOL_M",
           "MAX_ABS_COORD_M", "MAX_EXTENT_M", "check_plausible_coordinates"]

XLINK_HREF = "{http://www.w3.org/1999/xlink}href"
GML_NS = "http://www.opengis.net/gml"

#: CityGML semantic surface element (local name) -> facade kind.
SEMANTIC_KINDS = {
    "WallSurface": "wall", "RoofSurface": "roof", "GroundSurface": "ground", "ClosureSurface": "closure",
    "OuterCeilingSurface": "other", "OuterFloorSurface": "other", "Window": "other", "Door": "other",
}
#: Polygons whose vertices deviate more than this from their least-squares plane are skipped (with a warning).
DEFAULT_PLANARITY_TOL_M = 0.5
#: Project-CRS coordinates (m, or degrees) beyond this magnitude are rejected as corrupt: the largest real
#: ones (UTM northings with a zone prefix, geocentric) are < 4e7.
MAX_ABS_COORD_M = 1.0e8
#: A model whose bounding box (project CRS) or whose distance from the frame origin exceeds this in any axis
#: has a corrupt far-off vertex (more than the size of the Earth); rejected.
MAX_EXTENT_M = 1.0e7

_POLYGON_TAGS = {"Polygon", "Triangle", "Rectangle", "PolygonPatch"}
_SKIP_SUBTREES = {"interiorRoom", "interiorFurniture", "interiorBuildingInstallation", "appearance",
                  "externalReference", "address", "Address", "lod1TerrainIntersection", "lod2TerrainIntersection",
                  "lod3TerrainIntersection", "lod4TerrainIntersection", "lod0TerrainIntersection",
                  "stringAttribute", "intAttribute", "doubleAttribute", "dateAttribute", "uriAttribute",
                  "measureAttribute", "genericAttributeSet", "lod2MultiCurve", "lod3MultiCurve",
                  "lod4MultiCurve", "lod1MultiCurve", "lod0MultiCurve"}
_LOD_RE = re.compile(r"^lod([0-4])")


def _local(el: Any) -> str:
    tag = el.tag
    if not isinstance(tag, str):  # comments, processing instructions
        return ""
    i = tag.rfind("}")
    return tag[i + 1:] if i >= 0 else tag


def _gml_id(el: Any) -> str | None:
    v = el.get(f"{{{GML_NS}}}id")
    if v is None:
        v = el.get("{http://www.opengis.net/gml/3.2}id")
    return v


# ----------------------------------------------------------------------------------------------------------------
# raw parsing
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class _RawPolygon:
    id: str | None
    kind: str | None          # semantic kind, None when outside a semantic surface
    surface_id: str | None
    owner: str                # Building or BuildingPart id
    building: str             # top-level Building id
    lod: int | None
    exterior: np.ndarray      # (M,3) project CRS
    holes: list[np.ndarray]
    in_solid: bool


@dataclass
class _Surface:
    id: str
    kind: str
    owner: str
    building: str


@dataclass
class _State:
    path: Path
    srs: set[str] = field(default_factory=set)
    ids: set[str] = field(default_factory=set)
    hrefs: list[tuple[str, str | None, str]] = field(default_factory=list)  # (target, kind, building)
    n_auto: int = 0


def _coords(el: Any, dim: int, state: _State, where: str) -> np.ndarray:
    """Coordinates of a LinearRing-like element: posList, pos*, coordinates (GML 2) -> (M,3)."""
    vals: list[float] = []
    d = dim
    for c in el:
        n = _local(c)
        if n == "posList":
            sd = c.get("srsDimension") or c.get("dimension")
            if sd is not None:
                d = _int_attr(sd, state, where)
            vals.extend(_floats(c.text, state, where))
        elif n == "pos":
            sd = c.get("srsDimension")
            if sd is not None:
                d = _int_attr(sd, state, where)
            vals.extend(_floats(c.text, state, where))
        elif n == "coordinates":
            text = (c.text or "").replace(",", " ")
            vals.extend(_floats(text, state, where))
        elif n == "coord":  # GML 2 <coord><X/><Y/><Z/></coord>
            vals.extend(_floats(" ".join((x.text or "") for x in c), state, where))
    if d != 3:
        raise ModelFileError(f"{where}: {d}D coordinates (srsDimension={d}); building models need 3D", state.path)
    a = np.asarray(vals, dtype=float)
    if len(a) % 3:
        raise ModelFileError(f"{where}: {len(a)} numbers is not a multiple of 3", state.path)
    a = a.reshape(-1, 3)
    if not np.all(np.isfinite(a)):
        raise ModelFileError(f"{where}: NaN or infinite coordinates", state.path)
    check_plausible_coordinates(a, state.path, where)
    return a


def check_plausible_coordinates(a: np.ndarray, path: Path | str, where: str) -> None:
    """ModelFileError if a finite coordinate of `a` (N,3) exceeds MAX_ABS_COORD_M in magnitude."""
    if a.size == 0:
        return
    m = np.abs(a)
    if m.max() > MAX_ABS_COORD_M:
        i, j = np.unravel_index(int(np.argmax(m)), a.shape)
        raise ModelFileError(f"{where}: implausible coordinate {'xyz'[j]} = {a[i, j]:.6g} (|coordinate| > "
                             f"{MAX_ABS_COORD_M:.0e}; corrupt value?)", path)


def _int_attr(v: str, state: _State, where: str) -> int:
    try:
        return int(v)
    except ValueError:
        raise ModelFileError(f"{where}: bad srsDimension {v!r}", state.path) from None


def _floats(text: str | None, state: _State, where: str) -> list[float]:
    try:
        return [float(t) for t in (text or "").split()]
    except ValueError as exc:
        raise ModelFileError(f"{where}: bad coordinate ({exc})", state.path) from None


def _polygon_rings(poly: Any, dim: int, state: _State, where: str) -> tuple[np.ndarray | None, list[np.ndarray]]:
    ext: np.ndarray | None = None
    holes: list[np.ndarray] = []
    name = _local(poly)
    if name == "Rectangle" or name == "Triangle":
        rings = [("exterior", c) for c in poly if _local(c) == "exterior"]
    else:
        rings = [(_local(c), c) for c in poly if _local(c) in ("exterior", "interior", "outerBoundaryIs",
                                                                 "innerBoundaryIs")]
    for kind, r in rings:
        lr = next((c for c in r if _local(c) in ("LinearRing", "Ring")), None)
        if lr is None:
            continue
        if _local(lr) == "Ring":  # gml:Ring of curveMembers -> concatenate the LineStrings
            parts = [_coords(ls, dim, state, where) for ls in lr.iter() if _local(ls) in ("LineString",
                                                                                      "LineStringSegment")]
            xyz = np.vstack(parts) if parts else np.zeros((0, 3))
        else:
            xyz = _coords(lr, dim, state, where)
        if kind in ("exterior", "outerBoundaryIs"):
            ext = xyz
        else:
            holes.append(xyz)
    return ext, holes


def _parse_building(bldg: Any, state: _State, polys: list[_RawPolygon], surfaces: list[_Surface],
                    parts: dict[str, str]) -> tuple[str, int]:
    """Collect polygons, semantic surfaces, ids and hrefs of one Building subtree. Returns (id, n_parts)."""
    bid = _gml_id(bldg)
    if bid is None:
        state.n_auto += 1
        bid = f"building_{state.n_auto}"
    n_parts = 0

    def visit(el: Any, owner: str, kind: str | None, surf: str | None, lod: int | None, in_solid: bool,
              dim: int) -> None:
        nonlocal n_parts
        for c in el:
            name = _local(c)
            if not name or name in _SKIP_SUBTREES:
                continue
            gid = _gml_id(c)
            if gid is not None:
                if gid in state.ids:
                    raise ModelFileError(f"duplicate gml:id '{gid}' (in building {bid})", state.path)
                state.ids.add(gid)
            srs = c.get("srsName")
            if srs:
                state.srs.add(srs)
            sd = c.get("srsDimension")
            cdim = _int_attr(sd, state, bid) if sd is not None and name not in ("posList", "pos") else dim
            href = c.get(XLINK_HREF)
            if href is not None and len(c) == 0:
                state.hrefs.append((href, kind, bid))
                continue
            if name == "BuildingPart":
                n_parts += 1
                pid = gid
                if pid is None:
                    state.n_auto += 1
                    pid = f"{bid}_part_{state.n_auto}"
                parts[pid] = bid
                visit(c, pid, None, None, None, False, cdim)
                continue
            if name in SEMANTIC_KINDS:
                sid = gid
                if sid is None:
                    state.n_auto += 1
                    sid = f"{owner}_surface_{state.n_auto}"
                surfaces.append(_Surface(sid, SEMANTIC_KINDS[name], owner, bid))
                visit(c, owner, SEMANTIC_KINDS[name], sid, lod, in_solid, cdim)
                continue
            m = _LOD_RE.match(name)
            if m:
                visit(c, owner, kind, surf, int(m.group(1)), in_solid or name.endswith("Solid"), cdim)
                continue
            if name in _POLYGON_TAGS:
                where = f"polygon {gid or '(no id)'} of building {bid}"
                ext, holes = _polygon_rings(c, cdim, state, where)
                for sub in c.iter():  # ids and srsNames of the rings
                    if sub is c:
                        continue
                    sid2 = _gml_id(sub)
                    if sid2 is not None:
                        if sid2 in state.ids:
                            raise ModelFileError(f"duplicate gml:id '{sid2}' (in building {bid})", state.path)
                        state.ids.add(sid2)
                if ext is None:
                    log.debug("%s: polygon without exterior ring ignored", where)
                    continue
                polys.append(_RawPolygon(gid, kind, surf, owner, bid, lod, ext, holes, in_solid))
                continue
            if name in ("Solid", "CompositeSolid", "MultiSolid"):
                visit(c, owner, kind, surf, lod, True, cdim)
                continue
            visit(c, owner, kind, surf, lod, in_solid, cdim)

    visit(bldg, bid, None, None, None, False, 3)
    return bid, n_parts


def _dedupe_key(a: np.ndarray) -> tuple:
    r = np.round(a, 3)
    return tuple(sorted(map(tuple, r.tolist())))


def _check_root(path: Path) -> str:
    """Version ('1.0', '2.0', '3.0', '?') from the root element; ModelFileError if this is not CityGML."""
    try:
        for _, el in etree.iterparse(str(path), events=("start",), huge_tree=True,
                                      resolve_entities=False, no_network=True):
            ns = el.tag.split("}")[0].lstrip("{") if el.tag.startswith("{") else ""
            nsmap_values = " ".join(v for v in (el.nsmap or {}).values() if v)
            if "citygml" not in ns and "citygml" not in nsmap_values:
                raise ModelFileError(f"not a CityGML file (root element <{_local(el)}>, namespace "
                                     f"'{ns or 'none'}')", path)
            m = re.search(r"citygml/(\d\.\d)", ns + " " + nsmap_values)
            return m.group(1) if m else "?"
    except etree.XMLSyntaxError as exc:
        raise ModelFileError(f"empty or malformed XML ({exc})", path) from None
    raise ModelFileError("empty XML file", path)


@dataclass
class CityGMLScan:
    """Raw content of a CityGML file in the project CRS (before conversion to the world frame)."""

    path: Path
    version: str
    srs_names: set[str]
    polygons: list[_RawPolygon]
    surfaces: list[_Surface]
    buildings: list[str]
    parts: dict[str, str]
    n_building_parts: int
    n_duplicates_dropped: int


def scan_citygml(path: str | Path, aoi: Sequence[float] | None = None, lod: int | None = None) -> CityGMLScan:
    """Stream a CityGML file into raw polygons (project CRS). See the module docstring for the rules.

    aoi: (xmin, ymin, xmax, ymax) in the project CRS; buildings whose bounding box misses it are dropped.
    lod: use only this LoD (default: the highest LoD present in each building).
    """
    path = Path(path)
    version = _check_root(path)
    state = _State(path)
    polys_all: list[_RawPolygon] = []
    surfaces_all: list[_Surface] = []
    buildings: list[str] = []
    parts_all: dict[str, str] = {}
    n_parts_total = 0
    n_dup = 0
    tags = ("{*}Building", "{*}Envelope", "{*}cityObjectMember", "{*}featureMember", "{*}member",
            "{*}featureMembers", "{*}appearanceMember")
    try:
        ctx = etree.iterparse(str(path), events=("end",), tag=tags, huge_tree=True, remove_comments=True,
                              resolve_entities=False, no_network=True)
        for _, el in ctx:
            name = _local(el)
            if name == "Building":
                polys: list[_RawPolygon] = []
                surfaces: list[_Surface] = []
                parts: dict[str, str] = {}
                bid, n_parts = _parse_building(el, state, polys, surfaces, parts)
                el.clear()
                polys, nd = _select_building_polygons(polys, lod)
                n_dup += nd
                if aoi is not None and not _in_aoi(polys, aoi):
                    continue
                buildings.append(bid)
                n_parts_total += n_parts
                parts_all.update(parts)
                polys_all.extend(polys)
                surfaces_all.extend(surfaces)
            elif name == "Envelope":
                srs = el.get("srsName")
                if srs:
                    state.srs.add(srs)
            else:
                el.clear()
                parent = el.getparent()
                if parent is not None:
                    while el.getprevious() is not None:
                        del parent[0]
        del ctx
    except etree.XMLSyntaxError as exc:
        raise ModelFileError(f"malformed or truncated XML ({exc})", path) from None
    # references: every xlink target must exist; semantic references give kinds to non-semantic polygons
    href_kind: dict[str, str] = {}
    for target, kind, bid in state.hrefs:
        if not target.startswith("#"):
            raise ModelFileError(f"external xlink:href '{target}' (in building {bid}) is not supported", path)
        t = target[1:]
        if t not in state.ids:
            raise ModelFileError(f"broken xlink:href '{target}' (in building {bid}): no element has this "
                                 "gml:id", path)
        if kind is not None:
            href_kind.setdefault(t, kind)
    for p in polys_all:
        if p.kind is None and p.id is not None and p.id in href_kind:
            p.kind = href_kind[p.id]
    return CityGMLScan(path, version, set(state.srs), polys_all, surfaces_all, buildings, parts_all,
                       n_parts_total, n_dup)


def _select_building_polygons(polys: list[_RawPolygon], lod: int | None) -> tuple[list[_RawPolygon], int]:
    """LoD choice per building, then drop non-semantic inline copies of semantic polygons."""
    if not polys:
        return polys, 0
    lods = {p.lod for p in polys if p.lod is not None}
    if lod is not None:
        keep_lod = lod
    else:
        keep_lod = max(lods) if lods else None
    sel = [p for p in polys if p.lod is None or p.lod == keep_lod]
    sem_keys = {_dedupe_key(p.exterior) for p in sel if p.kind is not None}
    out, nd = [], 0
    for p in sel:
        if p.kind is None and sem_keys and _dedupe_key(p.exterior) in sem_keys:
            nd += 1
            continue
        out.append(p)
    return out, nd


def _in_aoi(polys: list[_RawPolygon], aoi: Sequence[float]) -> bool:
    if not polys:
        return False
    P = np.vstack([p.exterior for p in polys])
    xmin, ymin, xmax, ymax = (float(v) for v in aoi)
    return bool(P[:, 0].max() >= xmin and P[:, 0].min() <= xmax and P[:, 1].max() >= ymin
                and P[:, 1].min() <= ymax)


# ----------------------------------------------------------------------------------------------------------------
# the model
# ----------------------------------------------------------------------------------------------------------------
def resolve_file_crs(srs_names: set[str], crs: Any, path: Path, what: str = "no srsName in the file") -> Any:
    """Project CRS from the file's srsName(s) and/or the user's `crs`; ModelFileError if there is none."""
    from georef_fg.crs import check_same_crs, resolve_crs

    file_crs = None
    for s in sorted(srs_names):
        c = resolve_crs(s, path)
        if file_crs is None:
            file_crs = c
        else:
            check_same_crs(file_crs, c, path, path)
    if crs is not None:
        user = resolve_crs(crs, "--crs")
        if file_crs is not None:
            check_same_crs(file_crs, user, path, "--crs")
            return file_crs
        return user
    if file_crs is None:
        raise ModelFileError(f"{what}; give the CRS (e.g. --crs EPSG:25832+7837)", path)
    return file_crs


def default_frame(crs: Any, xyz_min: np.ndarray, xyz_max: np.ndarray, source: Path | str | None = None) -> Any:
    """LocalFrame at the bbox centre (x, y rounded to 1 m), z = minimum height rounded to 1 m.

    ModelFileError (naming `source`) for a non-finite or implausibly large bbox (see MAX_ABS_COORD_M).
    """
    from georef_fg.crs import make_local_frame

    lo = np.asarray(xyz_min, dtype=float).reshape(3)
    hi = np.asarray(xyz_max, dtype=float).reshape(3)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ModelFileError(f"cannot place the default frame: non-finite bounding box {lo} .. {hi}", source)
    if max(np.abs(lo).max(), np.abs(hi).max()) > MAX_ABS_COORD_M:
        raise ModelFileError(f"cannot place the default frame: implausible bounding box {lo} .. {hi} "
                             f"(|coordinate| > {MAX_ABS_COORD_M:.0e})", source)
    c = 0.5 * lo + 0.5 * hi  # no overflow for any finite lo, hi
    return make_local_frame(crs, [round(float(c[0])), round(float(c[1])), round(float(lo[2]))])


def _check_extent(polys: list[Any], lo: np.ndarray, hi: np.ndarray, path: Path) -> None:
    """ModelFileError for implausible coordinates (any ring) or a bbox wider than MAX_EXTENT_M, naming a
    polygon holding the outlying vertex."""
    # the readers check each ring already; a vectorised backstop for every caller (holes included)
    rings = [np.asarray(r, dtype=float).reshape(-1, 3) for p in polys for r in (p.exterior, *p.holes)]
    allr = np.vstack(rings)
    if not np.all(np.isfinite(allr)) or np.abs(allr).max() > MAX_ABS_COORD_M:
        for p in polys:
            where = f"polygon {p.id or '(no id)'} of {p.owner}"
            for r in (p.exterior, *p.holes):
                a = np.asarray(r, dtype=float).reshape(-1, 3)
                if not np.all(np.isfinite(a)):
                    raise ModelFileError(f"{where}: NaN or infinite coordinates", path)
                check_plausible_coordinates(a, path, where)
    with np.errstate(over="ignore"):
        ext = hi - lo
    if np.all(ext <= MAX_EXTENT_M):
        return
    j = int(np.argmax(ext))
    med = float(np.median(np.concatenate([p.exterior[:, j] for p in polys])))
    worst = max(polys, key=lambda p: float(np.abs(p.exterior[:, j] - med).max()))
    v = worst.exterior[int(np.argmax(np.abs(worst.exterior[:, j] - med))), j]
    raise ModelFileError(f"the model spans {ext[j]:.3g} in {'xyz'[j]} (more than {MAX_EXTENT_M:.0e}): "
                         f"far-off vertex {'xyz'[j]} = {v:.6g} in polygon {worst.id or '(no id)'} of "
                         f"{worst.owner}", path)


def model_from_raw(polys: list[Any], *, path: Path, crs: Any, frame: Any, fmt: str, version: str,
                   n_buildings: int, n_building_parts: int, surface_counts: dict[str, int],
                   parts: dict[str, str], planarity_tol_m: float, on_degenerate: str = "error",
                   extra_meta: dict | None = None) -> BuildingModel:
    """Shared by the CityGML and CityJSON readers: raw polygons (project CRS) -> BuildingModel (world frame).

    polys: objects with id, kind, surface_id, owner, exterior (M,3), holes.
    """
    from georef_fg.crs import check_same_crs

    if polys:
        allp = np.vstack([p.exterior for p in polys])
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        _check_extent(polys, lo, hi, path)
    else:
        lo = hi = np.full(3, np.nan)
    if frame is None:
        if not polys:
            frame = None
        else:
            frame = default_frame(crs, lo, hi, source=path)
    else:
        check_same_crs(crs, frame.crs, path, "frame")
    # one vectorised conversion of all vertices
    if polys:
        chunks = []
        for p in polys:
            chunks.append(p.exterior)
            chunks.extend(p.holes)
        sizes = [len(c) for c in chunks]
        try:
            local = frame.to_local(np.vstack(chunks))
        except GeorefError:
            raise
        except Exception as exc:  # pyproj failure
            raise CRSMismatchError(f"cannot convert coordinates to the local frame ({exc})", path) from None
        if not np.all(np.isfinite(local)):
            raise ModelFileError("coordinates outside the CRS's area (conversion gave NaN/inf)", path)
        far = float(np.abs(local).max()) if len(local) else 0.0
        if far > MAX_EXTENT_M:
            raise ModelFileError(f"coordinates up to {far:.3g} m from the frame origin {frame.origin.tolist()} "
                                 f"(more than {MAX_EXTENT_M:.0e} m: wrong frame or corrupt vertex)", path)
        splits = np.split(local, np.cumsum(sizes)[:-1])
    else:
        splits = []
    facades, surface_ids = [], []
    used: set[str] = {p.id for p in polys if p.id is not None}   # generated ids avoid every real one
    seen: set[str] = set()
    n_nonplanar, n_degenerate, worst = 0, 0, 0.0
    k = 0
    for i, p in enumerate(polys):
        ext = splits[k]
        holes = splits[k + 1:k + 1 + len(p.holes)]
        k += 1 + len(p.holes)
        fid = p.id
        if fid is None or fid in seen:
            base = f"{p.surface_id or p.owner}_poly"
            j = 0
            while f"{base}{j}" in used:
                j += 1
            fid = f"{base}{j}"
            used.add(fid)
        seen.add(fid)
        kind = p.kind or "other"
        try:
            f = facade_from_rings(fid, kind, p.owner, ext, holes)
        except DegeneratePolygonError as exc:
            if on_degenerate == "error":
                raise ModelFileError(f"{exc} (building {p.owner})", path) from None
            n_degenerate += 1
            continue
        if f.planarity_residual_m > planarity_tol_m:
            n_nonplanar += 1
            worst = max(worst, f.planarity_residual_m)
            continue
        facades.append(f)
        surface_ids.append(p.surface_id or fid)
    if n_nonplanar:
        log.warning("%s: %d polygon(s) far from planar (> %.2f m, worst %.2f m) skipped", path, n_nonplanar,
                    planarity_tol_m, worst)
    if n_degenerate:
        log.warning("%s: %d degenerate polygon(s) (< 3 distinct vertices or zero area) skipped", path,
                    n_degenerate)
    meta = {"format": fmt, "version": version, "surfaces": dict(surface_counts), "parts": dict(parts),
            "project_bounds": [float(v) for v in np.concatenate([lo, hi])],
            "skipped_nonplanar": n_nonplanar, "skipped_degenerate": n_degenerate, "planarity_tol_m": planarity_tol_m}
    if extra_meta:
        meta.update(extra_meta)
    return build_model(facades, frame=frame, crs=crs, source=str(path), n_buildings=n_buildings,
                       n_building_parts=n_building_parts, surface_ids=surface_ids, meta=meta)


def read_citygml(path: str | Path, crs: Any = None, frame: Any = None, aoi: Sequence[float] | None = None,
                 lod: int | None = None, planarity_tol_m: float = DEFAULT_PLANARITY_TOL_M,
                 on_degenerate: str = "error") -> BuildingModel:
    """Read a CityGML 1.0/2.0 file into a BuildingModel in the world frame (local ENU).

    crs: CRS of the file when it names none (an srsName in the file takes precedence; a different one is an
    error). frame: the LocalFrame to use (default: origin at the bbox centre, see `default_frame`).
    aoi: (xmin, ymin, xmax, ymax) project CRS. lod: LoD to use (default: highest per building).
    planarity_tol_m: polygons with a larger max vertex-to-plane distance are skipped (warning with count).
    on_degenerate: "error" (default) or "skip" for polygons with < 3 distinct vertices.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError("no such file", path)
    scan = scan_citygml(path, aoi=aoi, lod=lod)
    file_crs = resolve_file_crs(scan.srs_names, crs, path)
    counts = {k: 0 for k in ("wall", "roof", "ground", "closure", "other")}
    for s in scan.surfaces:
        counts[s.kind] += 1
    model = model_from_raw(scan.polygons, path=path, crs=file_crs, frame=frame, fmt="CityGML",
                           version=scan.version, n_buildings=len(scan.buildings),
                           n_building_parts=scan.n_building_parts, surface_counts=counts, parts=scan.parts,
                           planarity_tol_m=planarity_tol_m, on_degenerate=on_degenerate,
                           extra_meta={"duplicates_dropped": scan.n_duplicates_dropped,
                                       "srs_name": sorted(scan.srs_names)[0] if scan.srs_names else None})
    log.info("%s: %d buildings, %d parts, %d facades", path, model.n_buildings, model.n_building_parts,
             len(model.facades))
    return model


# ----------------------------------------------------------------------------------------------------------------
# writer
# ----------------------------------------------------------------------------------------------------------------
_KIND_ELEMENT = {"wall": "WallSurface", "roof": "RoofSurface", "ground": "GroundSurface",
                 "closure": "ClosureSurface", "other": "OuterCeilingSurface"}
_NS2 = {"core": "http://www.opengis.net/citygml/2.0", "bldg": "http://www.opengis.net/citygml/building/2.0",
        "gml": GML_NS, "xlink": "http://www.w3.org/1999/xlink"}


def _srs_name(crs: Any) -> str:
    from georef_fg.crs import crs_short_name

    name = crs_short_name(crs)
    if name is None:
        raise ModelFileError("the model has no CRS; cannot write CityGML")
    if name.startswith("EPSG:") or name == "LOCAL":
        return name
    return crs.to_wkt()


def write_citygml(model: BuildingModel, path: str | Path, precision: int = 4) -> Path:
    """Write a BuildingModel as CityGML 2.0 in the project CRS (model.frame.to_project), streaming.

    One bldg:Building per building id (BuildingParts, if the model knows them from meta["parts"], as
    consistsOfBuildingPart), one boundedBy Wall/Roof/Ground/ClosureSurface per semantic surface ("other" ->
    OuterCeilingSurface) with lod2MultiSurface polygons keeping their gml:ids; exterior rings are written
    counter-clockwise seen from outside (right-hand rule = outward normal), interior rings clockwise.
    precision: decimals of the coordinates (4 = 0.1 mm).
    """
    path = Path(path)
    frame = model.frame
    crs = model.crs if model.crs is not None else (frame.crs if frame is not None else None)
    if crs is None:
        from georef_fg.crs import local_crs

        crs = local_crs()
    srs = _srs_name(crs)

    def to_proj(a: np.ndarray) -> np.ndarray:
        return frame.to_project(a) if frame is not None else np.asarray(a, dtype=float)

    fmt = f"{{:.{precision}f}}"

    def poslist(a: np.ndarray) -> str:
        closed = np.vstack([a, a[:1]])
        return " ".join(fmt.format(v) for v in closed.reshape(-1))

    parts = dict(model.meta.get("parts", {})) if isinstance(model.meta, dict) else {}
    # group facades: building -> surface -> facades
    order: dict[str, dict[str, list[int]]] = {}
    for i, f in enumerate(model.facades):
        order.setdefault(f.building_id, {}).setdefault(model.surface_ids[i], []).append(i)
    tops = [b for b in order if b not in parts]
    children: dict[str, list[str]] = {}
    for p, b in parts.items():
        if p in order:
            children.setdefault(b, []).append(p)
            if b not in order and b not in tops:
                tops.append(b)
    # all vertices to the project CRS in one call
    rings_local: list[np.ndarray] = []
    for f in model.facades:
        rings_local.append(np.asarray(f.polygon, dtype=float))
        rings_local.extend(np.asarray(h, dtype=float) for h in f.holes)
    lo = hi = None
    proj: list[np.ndarray] = []
    if rings_local:
        allp = to_proj(np.vstack(rings_local))
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        proj = np.split(allp, np.cumsum([len(r) for r in rings_local])[:-1])
    ring_start = np.cumsum([0] + [1 + len(f.holes) for f in model.facades])
    G = "{%s}" % GML_NS
    B = "{%s}" % _NS2["bldg"]
    C = "{%s}" % _NS2["core"]
    with etree.xmlfile(str(path), encoding="utf-8") as xf:
        xf.write_declaration()
        with xf.element(C + "CityModel", nsmap=_NS2):
            if lo is not None:
                bb = etree.Element(G + "boundedBy", nsmap=_NS2)
                env = etree.SubElement(bb, G + "Envelope", srsName=srs, srsDimension="3")
                etree.SubElement(env, G + "lowerCorner").text = " ".join(fmt.format(v) for v in lo)
                etree.SubElement(env, G + "upperCorner").text = " ".join(fmt.format(v) for v in hi)
                xf.write(bb, pretty_print=True)

            def building_element(bid: str, tag: str) -> Any:
                el = etree.Element(B + tag, {G + "id": bid}, nsmap=_NS2)
                for sid, idx in order.get(bid, {}).items():
                    bb = etree.SubElement(el, B + "boundedBy")
                    kind = model.facades[idx[0]].kind
                    surf = etree.SubElement(bb, B + _KIND_ELEMENT[kind])
                    if sid not in {model.facades[i].id for i in idx}:
                        surf.set(G + "id", sid)
                    ms = etree.SubElement(etree.SubElement(surf, B + "lod2MultiSurface"), G + "MultiSurface")
                    for i in idx:
                        f = model.facades[i]
                        n = f.plane.n
                        r0 = int(ring_start[i])
                        ext, ext_p = np.asarray(f.polygon, dtype=float), proj[r0]
                        if ring_area_vector(ext) @ n < 0:
                            ext_p = ext_p[::-1]
                        poly = etree.SubElement(etree.SubElement(ms, G + "surfaceMember"), G + "Polygon",
                                                {G + "id": f.id})
                        lr = etree.SubElement(etree.SubElement(poly, G + "exterior"), G + "LinearRing")
                        pl = etree.SubElement(lr, G + "posList", srsDimension="3")
                        pl.text = poslist(ext_p)
                        for j, h in enumerate(f.holes):
                            h, h_p = np.asarray(h, dtype=float), proj[r0 + 1 + j]
                            if ring_area_vector(h) @ n > 0:
                                h_p = h_p[::-1]
                            lr = etree.SubElement(etree.SubElement(poly, G + "interior"), G + "LinearRing")
                            pl = etree.SubElement(lr, G + "posList", srsDimension="3")
                            pl.text = poslist(h_p)
                return el

            for bid in tops:
                el = building_element(bid, "Building")
                for pid in children.get(bid, []):
                    cp = etree.SubElement(el, B + "consistsOfBuildingPart")
                    cp.append(building_element(pid, "BuildingPart"))
                com = etree.Element(C + "cityObjectMember", nsmap=_NS2)
                com.append(el)
                xf.write(com, pretty_print=True)
    return path


def iter_building_ids(path: str | Path) -> Iterator[str]:
    """gml:ids of the top-level Buildings, streaming (for tools and tests)."""
    for _, el in etree.iterparse(str(path), events=("end",), tag="{*}Building", huge_tree=True):
        yield _gml_id(el) or ""
        el.clear()
