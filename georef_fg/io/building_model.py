"""One entry point for building models: CityGML (XML) or CityJSON (JSON / JSON lines), chosen by content."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from georef_fg.errors import ModelFileError
from georef_fg.objectspace.building import BuildingModel

__all__ = ["read_building_model", "sniff_model_format"]


def sniff_model_format(path: str | Path) -> str:
    """'citygml' or 'cityjson' from the first non-blank bytes; ModelFileError for anything else."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError("no such file", path)
    with open(path, "rb") as fh:
        head = fh.read(4096)
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if not text:
        raise ModelFileError("empty file", path)
    if text.startswith(b"<"):
        return "citygml"
    if text.startswith(b"{"):
        return "cityjson"
    raise ModelFileError("not a CityGML (XML) or CityJSON (JSON) file", path)


def read_building_model(path: str | Path, crs: Any = None, frame: Any = None, **kw: Any) -> BuildingModel:
    """Read a CityGML or CityJSON building model into the world frame (see read_citygml / read_cityjson).

    Keyword arguments go to the reader (aoi, lod, planarity_tol_m, on_degenerate).
    """
    fmt = sniff_model_format(path)
    if fmt == "citygml":
        from georef_fg.io.citygml import read_citygml

        return read_citygml(path, crs=crs, frame=frame, **kw)
    from georef_fg.io.cityjson import read_cityjson

    return read_cityjson(path, crs=crs, frame=frame, **kw)
