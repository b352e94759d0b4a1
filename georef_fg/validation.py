"""Dataset sanity checks before estimation (issue 8 item 3): problems no single reader can see.

`check_trajectory_extent`: the trajectory (the start pose and the pose information) must lie within the
building model's horizontal extent plus `margin_m` (default TRAJECTORY_MARGIN_M = 200 m, the longest scanner
range of the shipped scenarios, Riegl VQ-250 max_range_m): a platform farther from every building sees none of
them, and such a dataset almost always means a trajectory or model in another CRS / origin / unit. Raises a
DataError naming dataset.toml when the start pose is outside or when no pose-information position is inside;
logs one warning with the count when only a part of the pose information is outside. World frame = local ENU
(m) of the dataset's LocalFrame, as every reader returns it.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from georef_fg.errors import DataError

log = logging.getLogger(__name__)

__all__ = ["TRAJECTORY_MARGIN_M", "model_xy_extent", "check_trajectory_extent"]

#: metres beyond the model's horizontal bounding box that a trajectory may be
TRAJECTORY_MARGIN_M = 200.0


def model_xy_extent(model: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """(lo (2,), hi (2,)) world xy bounding box of the model's facade polygons (m), None without facades."""
    facades = getattr(model, "facades", None) or []
    pts = [np.asarray(f.polygon, float)[:, :2] for f in facades if len(f.polygon)]
    if not pts:
        return None
    xy = np.concatenate(pts)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if not len(xy):
        return None
    return xy.min(axis=0), xy.max(axis=0)


def _outside_m(xy: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N,) horizontal distance (m) of the points xy (N,2) from the box [lo, hi] (0 inside)."""
    d = np.maximum(np.maximum(lo - xy, xy - hi), 0.0)
    return np.linalg.norm(d, axis=1)


def check_trajectory_extent(dataset: Any, margin_m: float = TRAJECTORY_MARGIN_M) -> None:
    """Raise DataError if the dataset's trajectory lies outside its building model (module docstring)."""
    box = model_xy_extent(getattr(dataset, "model", None))
    if box is None:
        return
    lo, hi = box
    root = getattr(dataset, "root", None)
    src = Path(root) / "dataset.toml" if root is not None else "dataset"
    size = f"model extent x {lo[0]:.1f}..{hi[0]:.1f} m, y {lo[1]:.1f}..{hi[1]:.1f} m (world frame)"
    init = getattr(dataset, "initial_pose", None)
    if init is not None:
        t0 = np.asarray(init.t, float)[:2]
        if np.all(np.isfinite(t0)):
            d0 = float(_outside_m(t0[None], lo, hi)[0])
            if d0 > margin_m:
                raise DataError(f"the start pose is {d0:.0f} m outside the building model ({size}; allowed "
                                f"{margin_m:.0f} m): trajectory and model in different CRSs or origins?", src)
    track = getattr(dataset, "pose_info", None)
    if track is None or not len(track.times_s):
        return
    xy = np.asarray(track.t, float)[:, :2]
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if not len(xy):
        return
    d = _outside_m(xy, lo, hi)
    far = d > margin_m
    if far.all():
        raise DataError(f"the pose information lies {d.min():.0f} m or more outside the building model ({size}; "
                        f"allowed {margin_m:.0f} m): trajectory and model in different CRSs or origins?", src)
    if far.any():
        log.warning("%s: %d of %d pose-information positions are more than %.0f m outside the building model",
                    src, int(far.sum()), far.size, margin_m)
