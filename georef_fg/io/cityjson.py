"""CityJSON 1.0 / 1.1 / 2.0 building models (and CityJSONSeq, `.city.jsonl`) -> BuildingModel.

- vertices are integers with `transform` (scale, translate) in 1.1/2.0, optional in 1.0;
- Building, BuildingPart and BuildingInstallation objects; geometry types MultiSurface, CompositeSurface,
  Solid, CompositeSolid, MultiSolid (GeometryInstance templates are skipped with a warning);
- semantics per surface (`semantics.values` index into `semantics.surfaces`): Wall/Roof/Ground/Closure
  surfaces -> their kinds, every other semantic type (or none) -> "other"; one semantic surface object may
  cover several polygons (3D BAG), the surface counts count the objects;
- LoD choice per object: the highest LoD <= 2.x by default, or `lod=` ("2.2", 2, "1.3"; an integer picks the
  highest sub-LoD of that major LoD);
- CRS from metadata.referenceSystem (OGC URL or URN) or `crs=`; none -> ModelFileError;
- a vertex index out of range, NaN/inf vertices, implausibly large vertices after the transform
  (|coordinate| > 1e8, or a bbox wider than 1e7: see io/citygml.MAX_ABS_COORD_M / MAX_EXTENT_M), members of
  the wrong JSON type (`transform`, `vertices`, a CityObject's `type`, `parents`, `geometry`, ...), a
  non-CityJSON file -> ModelFileError naming the file and the member.
"""
from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from georef_fg.errors import ModelFileError
from georef_fg.io.citygml import (DEFAULT_PLANARITY_TOL_M, MAX_EXTENT_M, check_plausible_coordinates,
                                  model_from_raw, resolve_file_crs)
from georef_fg.objectspace.building import BuildingModel

log = logging.getLogger(__name__)

__all__ = ["read_cityjson", "load_cityjson_document", "SEMANTIC_KINDS"]

SEMANTIC_KINDS = {"WallSurface": "wall", "RoofSurface": "roof", "GroundSurface": "ground",
                  "ClosureSurface": "closure"}
_OBJECT_TYPES = {"Building", "BuildingPart", "BuildingInstallation"}


@dataclass
class _Raw:
    id: str | None
    kind: str | None
    surface_id: str | None
    owner: str
    exterior: np.ndarray
    holes: list[np.ndarray]


def crs_from_reference_system(ref: Any) -> str | None:
    """'EPSG:2056' from 'https://www.opengis.net/def/crs/EPSG/0/2056' or 'urn:ogc:def:crs:EPSG::2056'."""
    if ref is None:
        return None
    if isinstance(ref, dict):  # CityJSON 1.0 extended metadata sometimes nests it
        ref = ref.get("referenceSystem") or ref.get("crs")
        if ref is None:
            return None
    s = str(ref).strip()
    m = re.search(r"EPSG/[^/]*/(\d+)\s*$", s, re.I) or re.search(r"EPSG:[^:]*:(\d+)\s*$", s, re.I)
    if m:
        return f"EPSG:{m.group(1)}"
    return s or None


def load_cityjson_document(path: Path) -> dict:
    """Parse a CityJSON file (or a CityJSONSeq: header line + CityJSONFeature lines) into one document."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ModelFileError(f"not a text (UTF-8) file ({exc})", path) from None
    if not text.strip():
        raise ModelFileError("empty file", path)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        lines = [ln for ln in text.splitlines() if ln.strip()]
        try:
            objs = [json.loads(ln) for ln in lines]
        except json.JSONDecodeError:
            raise ModelFileError(f"malformed or truncated JSON ({exc})", path) from None
        if not objs or not isinstance(objs[0], dict) or objs[0].get("type") != "CityJSON":
            raise ModelFileError("not a CityJSON file (first object is not of type 'CityJSON')", path)
        return _merge_seq(objs, path)
    if not isinstance(doc, dict) or doc.get("type") != "CityJSON":
        t = doc.get("type") if isinstance(doc, dict) else type(doc).__name__
        raise ModelFileError(f"not a CityJSON file (type {t!r}, expected 'CityJSON')", path)
    return doc


def _merge_seq(objs: list[dict], path: Path) -> dict:
    """CityJSONSeq -> one document: each feature's local vertices appended, indices shifted."""
    head = dict(objs[0])
    verts: list[list] = []
    cos: dict = {}
    for line, feat in enumerate(objs[1:], start=2):
        t = feat.get("type") if isinstance(feat, dict) else type(feat).__name__
        if t != "CityJSONFeature":
            raise ModelFileError(f"CityJSONSeq line {line} of type {t!r}", path)
        off = len(verts)
        fv = feat.get("vertices", [])
        fcos = feat.get("CityObjects", {})
        if not isinstance(fv, list):
            raise ModelFileError(f"CityJSONSeq line {line}: 'vertices' must be an array", path)
        if not isinstance(fcos, dict):
            raise ModelFileError(f"CityJSONSeq line {line}: 'CityObjects' must be an object", path)
        verts.extend(fv)
        for oid, o in fcos.items():
            if not isinstance(o, dict):
                raise ModelFileError(f"CityObject {oid!r} is not a JSON object", path)
            geoms = _geometry_list(oid, o, path)
            o = dict(o)
            o["geometry"] = [dict(g, boundaries=_shift(g.get("boundaries", []), off)) for g in geoms]
            cos[oid] = o
    head["CityObjects"] = cos
    head["vertices"] = verts
    return head


def _shift(b: Any, off: int) -> Any:
    if isinstance(b, list):
        return [_shift(x, off) for x in b]
    return b + off if isinstance(b, int) and not isinstance(b, bool) else b


def _short(v: Any, n: int = 60) -> str:
    r = repr(v)
    return r if len(r) <= n else r[:n - 3] + "..."


def _geometry_list(oid: str, o: dict, path: Path) -> list[dict]:
    """A CityObject's `geometry` member: absent/null -> [], else a list of JSON objects."""
    geoms = o.get("geometry")
    if geoms is None:
        return []
    if not isinstance(geoms, list) or not all(isinstance(g, dict) for g in geoms):
        raise ModelFileError(f"CityObject {oid!r}: 'geometry' must be an array of geometry objects "
                             f"(got {_short(geoms)})", path)
    return geoms


def _number_triple(v: Any) -> bool:
    return (isinstance(v, list) and len(v) == 3
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v))


def _finite(x: float | int) -> bool:
    try:
        return bool(np.isfinite(float(x)))
    except OverflowError:  # an integer beyond the float range
        return False


def _vertices(doc: dict, path: Path) -> np.ndarray:
    """The `vertices` member -> (N,3) float project CRS (transform applied), checked finite and plausible."""
    raw = doc.get("vertices", [])
    if not isinstance(raw, list):
        raise ModelFileError(f"'vertices' must be an array of [x, y, z] (got {type(raw).__name__})", path)
    if not raw:
        return np.zeros((0, 3))
    try:
        A = np.asarray(raw)
    except (ValueError, TypeError):  # ragged
        A = np.zeros((0,))
    if A.ndim != 2 or A.shape[1] != 3 or A.dtype.kind not in "iuf":
        bad = next((i for i, v in enumerate(raw) if not _number_triple(v)), None)
        if bad is not None:
            what = f"vertex {bad} is {_short(raw[bad])}"
        else:  # all triples of numbers, yet no numeric array: an integer beyond 64 bits
            big = next(i for i, v in enumerate(raw) if any(isinstance(x, int) and abs(x) >= 2**63 for x in v))
            what = f"vertex {big} is {_short(raw[big])}: integer too large"
        raise ModelFileError(f"bad 'vertices' array: each vertex must be [x, y, z] numbers ({what})", path)
    V = A.astype(float)
    tr = doc.get("transform")
    if tr is not None:
        if not isinstance(tr, dict):
            raise ModelFileError(f"'transform' must be an object with 'scale' and 'translate' (got "
                                 f"{_short(tr)})", path)
        st = []
        for key in ("scale", "translate"):
            v = tr.get(key)
            if not _number_triple(v) or not all(_finite(x) for x in v):
                raise ModelFileError(f"'transform.{key}' must be an array of 3 finite numbers (got {_short(v)})",
                                     path)
            st.append(np.asarray(v, dtype=float))
        if np.any(st[0] == 0):
            raise ModelFileError(f"'transform.scale' {st[0].tolist()} has a zero component", path)
        with np.errstate(over="ignore", invalid="ignore"):
            V = V * st[0] + st[1]
    if not np.all(np.isfinite(V)):
        i = int(np.argmax(~np.all(np.isfinite(V), axis=1)))
        raise ModelFileError(f"NaN or infinite vertex coordinates (vertex {i}"
                             f"{', after the transform' if tr is not None else ''})", path)
    m = np.abs(V).max(axis=1)
    i = int(np.argmax(m))
    check_plausible_coordinates(V[i:i + 1], path, f"vertex {i}{' (after the transform)' if tr is not None else ''}")
    ext = V.max(axis=0) - V.min(axis=0)
    if np.any(ext > MAX_EXTENT_M):
        j = int(np.argmax(ext))
        med = float(np.median(V[:, j]))
        i = int(np.argmax(np.abs(V[:, j] - med)))
        raise ModelFileError(f"the vertices span {ext[j]:.3g} in {'xyz'[j]} (more than {MAX_EXTENT_M:.0e}): "
                             f"far-off vertex {i} with {'xyz'[j]} = {V[i, j]:.6g}", path)
    return V


def _lod_value(lod: Any) -> float:
    try:
        return float(str(lod))
    except ValueError:
        return float("nan")


def _choose_geometries(geoms: list[dict], lod: Any) -> list[dict]:
    gs = [g for g in geoms if g.get("type") != "GeometryInstance"]
    if len(gs) != len(geoms):
        log.warning("GeometryInstance (template) geometries are skipped")
    if not gs:
        return []
    if lod is None:
        cands = [g for g in gs if _lod_value(g.get("lod", 0)) < 3.0]
        if not cands:
            cands = gs
    else:
        s = str(lod)
        cands = [g for g in gs if str(g.get("lod")) == s]
        if not cands and "." not in s:
            cands = [g for g in gs if str(g.get("lod", "")).split(".")[0] == s]
    if not cands:
        return []
    best = max(_lod_value(g.get("lod", 0)) for g in cands)
    return [g for g in cands if _lod_value(g.get("lod", 0)) == best]


def read_cityjson(path: str | Path, crs: Any = None, frame: Any = None, lod: Any = None,
                  planarity_tol_m: float = DEFAULT_PLANARITY_TOL_M, on_degenerate: str = "error",
                  aoi: Any = None) -> BuildingModel:
    """Read a CityJSON file into a BuildingModel in the world frame (local ENU). See the module docstring.

    crs: CRS when the file names none (a different one from the file's is an error); frame: LocalFrame
    (default at the bbox centre); lod: LoD to use; aoi: (xmin, ymin, xmax, ymax) project CRS.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError("no such file", path)
    doc = load_cityjson_document(path)
    version = str(doc.get("version", "?"))
    cos = doc.get("CityObjects")
    if not isinstance(cos, dict):
        raise ModelFileError("CityJSON without a 'CityObjects' object", path)
    V = _vertices(doc, path)
    nV = len(V)
    md = doc.get("metadata")
    ref = md.get("referenceSystem") if isinstance(md, dict) else None
    if ref is not None and not isinstance(ref, (str, dict)):
        raise ModelFileError(f"'metadata.referenceSystem' must be a string (got {_short(ref)})", path)
    srs = crs_from_reference_system(ref)
    file_crs = resolve_file_crs({srs} if srs else set(), crs, path, "no metadata.referenceSystem in the file")

    polys: list[_Raw] = []
    counts = {k: 0 for k in ("wall", "roof", "ground", "closure", "other")}
    parts: dict[str, str] = {}
    n_b = n_p = 0
    used_lods: set[str] = set()

    def ring(idx: Any, where: str) -> np.ndarray:
        a = np.asarray(idx)
        if a.ndim != 1 or not np.issubdtype(a.dtype, np.integer):
            raise ModelFileError(f"{where}: a ring must be a list of vertex indices", path)
        if len(a) and (a.min() < 0 or a.max() >= nV):
            bad = int(a.max() if a.max() >= nV else a.min())
            raise ModelFileError(f"{where}: vertex index {bad} out of range (file has {nV} vertices)", path)
        return V[a]

    for oid, o in cos.items():
        if not isinstance(o, dict):
            raise ModelFileError(f"CityObject {oid!r} is not a JSON object", path)
        otype = o.get("type")
        if not isinstance(otype, str):
            what = "no 'type'" if otype is None else f"'type' {_short(otype)} (must be a string)"
            raise ModelFileError(f"CityObject {oid!r} has {what}", path)
        if otype not in _OBJECT_TYPES:
            continue
        par = o.get("parents")
        if par is None and "parent" in o:  # CityJSON 1.0 drafts
            par = [o["parent"]]
        if par is not None and (not isinstance(par, list) or not all(isinstance(x, str) for x in par)):
            raise ModelFileError(f"CityObject {oid!r}: 'parents' must be an array of CityObject ids (got "
                                 f"{_short(par)})", path)
        if otype == "Building":
            n_b += 1
        elif otype == "BuildingPart":
            n_p += 1
            if par:
                parts[oid] = par[0]
        _geometry_list(oid, o, path)
        try:
            if aoi is not None and not _object_in_aoi(o, V, aoi):
                continue
            _read_object(oid, o, lod, ring, polys, counts, used_lods, path)
        except ModelFileError:
            raise
        except (IndexError, TypeError, KeyError, ValueError, AttributeError) as exc:
            raise ModelFileError(f"object {oid}: malformed geometry ({type(exc).__name__}: {exc})", path) from None
    return model_from_raw(polys, path=path, crs=file_crs, frame=frame, fmt="CityJSON", version=version,
                          n_buildings=n_b, n_building_parts=n_p, surface_counts=counts, parts=parts,
                          planarity_tol_m=planarity_tol_m, on_degenerate=on_degenerate,
                          extra_meta={"lods": sorted(used_lods), "srs_name": srs})


def _read_object(oid: str, o: dict, lod: Any, ring: Any, polys: list, counts: dict, used_lods: set,
                 path: Path) -> None:
    """Polygons of one CityObject's chosen geometries (appended to polys; semantic surfaces counted)."""
    for gi, g in enumerate(_choose_geometries(_geometry_list(oid, o, path), lod)):
        used_lods.add(str(g.get("lod")))
        gtype = g.get("type")
        b = g.get("boundaries", [])
        sem = g.get("semantics") or {}
        surfs = sem.get("surfaces") or []
        values = sem.get("values")
        sem_kinds = [SEMANTIC_KINDS.get(s.get("type"), "other") for s in surfs]
        for k in sem_kinds:
            counts[k] += 1
        if gtype in ("MultiSurface", "CompositeSurface"):
            shells = [(b, values)]
        elif gtype == "Solid":
            shells = [(sh, None if values is None else values[i]) for i, sh in enumerate(b)]
        elif gtype in ("MultiSolid", "CompositeSolid"):
            shells = [(sh, None if values is None else values[si][i])
                      for si, solid in enumerate(b) for i, sh in enumerate(solid)]
        else:
            log.debug("%s: %s geometry of %s ignored", path, gtype, oid)
            continue
        k = 0
        for si, (shell, vals) in enumerate(shells):
            for pi, surface in enumerate(shell):
                where = f"object {oid} geometry {gi} surface {pi}"
                if not surface:
                    continue
                sidx = None if vals is None else vals[pi]
                kind = sem_kinds[sidx] if sidx is not None and 0 <= sidx < len(sem_kinds) else None
                if sidx is not None and not 0 <= sidx < len(sem_kinds):
                    raise ModelFileError(f"{where}: semantics index {sidx} out of range", path)
                ext = ring(surface[0], where)
                holes = [ring(h, where) for h in surface[1:]]
                polys.append(_Raw(f"{oid}_g{gi}_{k}", kind,
                                  None if sidx is None else f"{oid}_g{gi}_sem{sidx}", oid, ext, holes))
                k += 1


def _object_in_aoi(o: dict, V: np.ndarray, aoi: Any) -> bool:
    idx: list[int] = []

    def walk(b: Any) -> None:
        if isinstance(b, list):
            for x in b:
                walk(x)
        elif isinstance(b, int) and not isinstance(b, bool) and 0 <= b < len(V):
            idx.append(b)

    for g in o.get("geometry", []) or []:
        walk(g.get("boundaries", []))
    if not idx:
        return False
    P = V[np.asarray(idx)]
    xmin, ymin, xmax, ymax = (float(v) for v in aoi)
    return bool(P[:, 0].max() >= xmin and P[:, 0].min() <= xmax and P[:, 1].max() >= ymin
                and P[:, 1].min() <= ymax)
