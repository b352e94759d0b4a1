"""Facades: the planar surfaces of a building model, in the world frame (local ENU, metres)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from georef_fg.conventions import FloatArray, Plane

SurfaceKind = Literal["wall", "roof", "ground", "closure", "other"]
SURFACE_KINDS: tuple[SurfaceKind, ...] = ("wall", "roof", "ground", "closure", "other")


@dataclass(frozen=True)
class Facade:
    """One planar polygon of a building model.

    id: the gml:id (or CityJSON surface id); kind: semantic class; building_id: id of the Building/BuildingPart;
    polygon: (M, 3) exterior ring in the world frame, not closed (first vertex not repeated);
    holes: interior rings, each (H, 3); plane: least-squares plane, normal pointing outward (away from the
    building); area_m2: polygon area minus holes; planarity_residual_m: max |distance| of a vertex to the plane.
    """

    id: str
    kind: SurfaceKind
    building_id: str
    polygon: FloatArray
    plane: Plane
    area_m2: float
    planarity_residual_m: float
    holes: tuple[FloatArray, ...] = ()

    @property
    def centroid(self) -> FloatArray:
        return np.asarray(self.polygon, dtype=float).mean(axis=0)
