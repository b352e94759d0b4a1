"""`georef-fg inspect`: dispatch a path to the describer of its kind (building model, DTM, scan, dataset)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from georef_fg.errors import DataError

_MODEL_SUFFIXES = (".gml", ".xml", ".citygml", ".json", ".jsonl")
_DTM_SUFFIXES = (".tif", ".tiff", ".xyz", ".xyz.gz", ".txt", ".asc")
_SCAN_SUFFIXES = (".las", ".laz", ".ply")


def _suffix(path: Path) -> str:
    name = path.name.lower()
    return ".xyz.gz" if name.endswith(".xyz.gz") else path.suffix.lower()


def inspect_path(path: Path, crs: str | None = None, plot_dir: Path | None = None) -> dict[str, Any]:
    """Statistics of one input as a JSON-able dict; the `kind` key says which describer answered."""
    if not path.exists():
        raise DataError("no such file or directory", path)
    suffix = _suffix(path)
    if path.is_dir() or suffix == ".toml":
        from georef_fg.io.dataset import describe_dataset

        info = describe_dataset(path, plot_dir=plot_dir)
        return {"kind": "dataset", **info}
    if suffix in _SCAN_SUFFIXES:
        from georef_fg.io.scans import describe_scan

        return {"kind": "scan", **describe_scan(path, crs=crs)}
    if suffix in _DTM_SUFFIXES:
        from georef_fg.io.dtm import describe_dtm

        return {"kind": "dtm", **describe_dtm(path, crs=crs)}
    if suffix in _MODEL_SUFFIXES:
        from georef_fg.io.model_stats import describe_building_model

        return {"kind": "building_model", **describe_building_model(path, crs=crs, plot_dir=plot_dir)}
    raise DataError(f"unknown file type '{suffix}' (expected CityGML, CityJSON, GeoTIFF/XYZ, LAS/LAZ/PLY "
                    "or a dataset directory)", path)


def format_inspection(info: dict[str, Any]) -> str:
    """Human-readable `key: value` lines (nested dicts indented)."""
    lines: list[str] = []

    def emit(d: dict[str, Any], indent: int) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                lines.append(" " * indent + f"{k}:")
                emit(v, indent + 2)
            else:
                lines.append(" " * indent + f"{k}: {json.dumps(v) if isinstance(v, (list, tuple)) else v}")

    emit(info, 0)
    return "\n".join(lines)
