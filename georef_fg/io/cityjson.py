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
- a vertex index out of range, NaN/inf vertices, a non-CityJSON file -> ModelFileError naming the file.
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
from georef_fg.io.citygml import DEFAULT_PLANARITY_TOL_M, model_from_raw, resolve_file_crs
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
    for feat in objs[1:]:
        if feat.get("type") != "CityJSONFeature":
            raise ModelFileError(f"CityJSONSeq line of type {feat.get('type')!r}", path)
        off = len(verts)
        fv = feat.get("vertices", [])
        verts.extend(fv)
        for oid, o in feat.get("CityObjects", {}).items():
            o = dict(o)
            o["geometry"] = [dict(g, boundaries=_shift(g.get("boundaries", []), off)) for g in o.get("geometry", [])]
            cos[oid] = o
    head["CityObjects"] = cos
    head["vertices"] = verts
    return head


def _shift(b: Any, off: int) -> Any:
    if isinstance(b, list):
        return [_shift(x, off) for x in b]
    return b + off if isinstance(b, int) else b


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
    try:
        V = np.asarray(doc.get("vertices", []), dtype=float).reshape(-1, 3)
    except (ValueError, TypeError) as exc:
        raise ModelFileError(f"bad 'vertices' array ({exc})", path) from None
    tr = doc.get("transform")
    if tr is not None:
        try:
            V = V * np.asarray(tr["scale"], dtype=float) + np.asarray(tr["translate"], dtype=float)
        except (KeyError, ValueError, TypeError) as exc:
            raise ModelFileError(f"bad 'transform' ({exc})", path) from None
    if not np.all(np.isfinite(V)):
        raise ModelFileError("NaN or infinite vertex coordinates", path)
    nV = len(V)
    md = doc.get("metadata")
    ref = md.get("referenceSystem") if isinstance(md, dict) else None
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
        if otype not in _OBJECT_TYPES:
            continue
        if otype == "Building":
            n_b += 1
        elif otype == "BuildingPart":
            n_p += 1
            par = o.get("parents") or ([o["parent"]] if "parent" in o else [])
            if par:
                parts[oid] = par[0]
        if aoi is not None and not _object_in_aoi(o, V, aoi):
            continue
        try:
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
    for gi, g in enumerate(_choose_geometries(o.get("geometry", []) or [], lod)):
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
        elif isinstance(b, int) and 0 <= b < len(V):
            idx.append(b)

    for g in o.get("geometry", []) or []:
        walk(g.get("boundaries", []))
    if not idx:
        return False
    P = V[np.asarray(idx)]
    xmin, ymin, xmax, ymax = (float(v) for v in aoi)
    return bool(P[:, 0].max() >= xmin and P[:, 0].min() <= xmax and P[:, 1].max() >= ymin
                and P[:, 1].min() <= ymax)
