"""Constraint-facade planes of a graph solution as result diagnostics, in the IEKF's form.

``diagnostics["constraint_planes"]``: facade id -> [n_x, n_y, n_z, d] (world frame, n . p - d = 0, m);
``diagnostics["constraint_plane_sigmas"]``: facade id -> standard deviations of the same four numbers (the
OrientedPlane3 tangent marginal [delta (2) in Unit3.basis(), delta_distance] mapped to n = n0 + B delta and
d = -distance; omitted when no marginal is available). The pipeline writes them to summary.json
("constraint_planes") and the evaluation compares them with the true facade (georef_fg.evaluation.planes).
``diagnostics["model_plane_shifts"]`` (graph.model_plane_sigma_m: the model facades as plane variables):
facade id -> [estimated d - model d (m, along the model normal), its standard deviation (m) or NaN].
"""
from __future__ import annotations

import logging
import math
from typing import Callable, Mapping

import gtsam
import numpy as np

from georef_fg.conventions import Plane
from georef_fg.estimators.graph.factors import plane_from_value
from georef_fg.estimators.graph.keys import PlaneKeys

log = logging.getLogger(__name__)


def plane_sigmas(value: gtsam.OrientedPlane3, tangent_cov: np.ndarray) -> list[float]:
    """Standard deviations of [n (3), d] from the 3x3 tangent covariance of an OrientedPlane3."""
    C = np.asarray(tangent_cov, dtype=float).reshape(3, 3)
    B = np.asarray(value.normal().basis(), dtype=float).reshape(3, 2)
    Cn = B @ C[:2, :2] @ B.T
    return [*np.sqrt(np.clip(np.diag(Cn), 0.0, None)).tolist(), float(np.sqrt(max(C[2, 2], 0.0)))]


def constraint_plane_diagnostics(planes: PlaneKeys | None, values: gtsam.Values,
                                 marginal: Callable[[int], np.ndarray] | None = None,
                                 model_planes: Mapping[str, Plane] | None = None) -> dict:
    """{"constraint_planes": ..., "constraint_plane_sigmas": ...} of every constraint plane in `values` and
    {"model_plane_shifts": ...} of the model planes (ids in `model_planes`: facade id -> its model plane); empty
    dict when there is none. marginal(key): the tangent marginal covariance, or None to leave out the sigmas."""
    if planes is None or len(planes) == 0:
        return {}
    model_planes = model_planes or {}
    est: dict[str, list[float]] = {}
    sig: dict[str, list[float]] = {}
    shifts: dict[str, list[float]] = {}
    for fid, key in planes.items():
        if not values.exists(key):
            continue
        value = values.atOrientedPlane3(key)
        pl = plane_from_value(value)
        s = None
        if marginal is not None:
            try:
                s = plane_sigmas(value, marginal(key))
            except (RuntimeError, IndexError, ValueError) as exc:   # gtsam: key not in the (marginalised) tree
                log.debug("plane %s: no marginal (%s)", fid, exc)
        prior = model_planes.get(fid)
        if prior is not None:
            shifts[fid] = [float(pl.d - prior.d), float(s[3]) if s is not None else math.nan]
            continue
        est[fid] = [*pl.n.tolist(), float(pl.d)]
        if s is not None:
            sig[fid] = s
    out: dict = {"constraint_planes": est, "constraint_plane_sigmas": sig} if est else {}
    if shifts:
        out["model_plane_shifts"] = shifts
    return out


def incremental_plane_diagnostics(run) -> dict:
    """constraint_plane_diagnostics of an incremental run (georef_fg.estimators.graph.incremental.IncrementalRun):
    the backend's current estimate and marginals (the plane states stay in the window for the whole run)."""
    be, builder = run.backend, run.builder
    if be is None or builder is None or len(builder.planes) == 0:
        return {}
    try:
        values = be.estimate()
    except (RuntimeError, IndexError) as exc:
        log.debug("no plane estimate (%s)", exc)
        return {}
    return constraint_plane_diagnostics(builder.planes, values, be.marginal, builder.model_plane_priors)
