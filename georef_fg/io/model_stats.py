"""`georef-fg inspect MODEL`: statistics of a building model file (issue 2 item 7), optional plan-view PNG."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from georef_fg.io.building_model import read_building_model
from georef_fg.objectspace.building import BuildingModel
from georef_fg.objectspace.planes import SURFACE_KINDS

log = logging.getLogger(__name__)

__all__ = ["describe_building_model", "model_statistics", "plot_plan_view"]

_COLOURS = {"wall": "#4c72b0", "roof": "#c44e52", "ground": "#8c8c8c", "closure": "#dd8452", "other": "#55a868"}


def model_statistics(model: BuildingModel) -> dict[str, Any]:
    """The statistics dict of a model already read (see describe_building_model)."""
    from georef_fg.crs import crs_short_name

    polys = {k: 0 for k in SURFACE_KINDS}
    area = {k: 0.0 for k in SURFACE_KINDS}
    for f in model.facades:
        polys[f.kind] += 1
        area[f.kind] += f.area_m2
    surfaces = {k: int(model.meta.get("surfaces", {}).get(k, 0)) for k in SURFACE_KINDS}
    bounds = None
    if model.facades:
        P = np.vstack([f.polygon for f in model.facades])
        if model.frame is not None:
            P = model.frame.to_project(P)
        bounds = [round(float(v), 3) for v in np.concatenate([P.min(axis=0), P.max(axis=0)])]
    resid = max((f.planarity_residual_m for f in model.facades), default=0.0)
    return {
        "format": model.meta.get("format"),
        "version": model.meta.get("version"),
        "crs": crs_short_name(model.crs),
        "buildings": int(model.n_buildings),
        "building_parts": int(model.n_building_parts),
        "surfaces": surfaces,
        "polygons": polys,
        "area_m2": {k: round(v, 3) for k, v in area.items()},
        "bounds": bounds,
        "max_planarity_residual_m": round(float(resid), 4),
    }


def describe_building_model(path: str | Path, crs: Any = None, plot_dir: str | Path | None = None
                            ) -> dict[str, Any]:
    """{"format", "version", "crs", "buildings", "building_parts", "surfaces": {wall, roof, ground, closure,
    other}, "polygons": {...}, "area_m2": {...}, "bounds": [xmin, ymin, zmin, xmax, ymax, zmax] (project CRS),
    "max_planarity_residual_m"} of a CityGML/CityJSON file.

    surfaces counts semantic surfaces (a surface may hold several polygons; openings count as "other"),
    polygons the polygons kept. With plot_dir, writes `<file stem>_plan.png` (plan view by kind) there.
    """
    path = Path(path)
    model = read_building_model(path, crs=crs)
    info = model_statistics(model)
    if plot_dir is not None:
        out = plot_plan_view(model, Path(plot_dir) / f"{path.name.split('.')[0]}_plan.png")
        log.info("plan view written to %s", out)
    return info


def plot_plan_view(model: BuildingModel, out: Path) -> Path:
    """Plan view (x, y in the project CRS) of the facades coloured by kind, roofs on top; PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Patch

    out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 8), dpi=120)
    order = ["ground", "closure", "other", "wall", "roof"]
    for kind in order:
        fs = [f for f in model.facades if f.kind == kind]
        if not fs:
            continue
        rings = []
        for f in fs:
            P = np.asarray(f.polygon)
            if model.frame is not None:
                P = model.frame.to_project(P)
            rings.append(P[:, :2])
        if kind == "wall":
            for r in rings:
                ax.plot(np.r_[r[:, 0], r[0, 0]], np.r_[r[:, 1], r[0, 1]], color=_COLOURS[kind], lw=0.6)
        else:
            ax.add_collection(PolyCollection(rings, facecolors=_COLOURS[kind], edgecolors="k", linewidths=0.2,
                                             alpha=0.8))
    ax.autoscale_view()
    ax.set_aspect("equal")
    ax.set_xlabel("x (project CRS) [m]")
    ax.set_ylabel("y (project CRS) [m]")
    from georef_fg.crs import crs_short_name

    ax.set_title(f"{Path(model.source).name}: {model.n_buildings} buildings, {len(model.facades)} polygons "
                 f"({crs_short_name(model.crs)})", fontsize=9)
    ax.legend(handles=[Patch(color=_COLOURS[k], label=k) for k in order], loc="upper right", fontsize=8)
    ax.ticklabel_format(useOffset=False, style="plain")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
