"""Estimated constraint-facade planes against the true facade (simulation): the true plane, angle and distance.

The true plane of a facade is recovered from the simulated true-world mesh (truth/true_world.ply): the
simulator builds each real wall as the model wall shifted along its normal and tilted about its bottom edge
(georef_fg.sim.world.true_wall), so the wall's own triangles lie exactly on one plane, while window and door
reveals (recessed by ~15 cm), balconies (in front) and reveal sides (perpendicular) do not. `true_facade_plane`
keeps the mesh triangles parallel to the model facade, near it and inside its extent, and fits the area-weighted
plane of the dominant (by area) parallel surface: the wall face, to rounding. Fitting everything near the facade
instead (window backs included) biases the plane by the window area share times the recess depth.

The comparison (`plane_errors`) gives the angle between the normals and distances between the estimated plane
and the true wall face, evaluated on the true face itself (at its area centroid and, as the maximum, over the
corners of the model polygon projected onto the true plane): for a vertical-constrained estimate of a slightly
tilted true wall no single offset exists, so the distance is stated where the facade is.

Units: metres, degrees; world frame (local ENU).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from georef_fg.conventions import FloatArray, Plane

log = logging.getLogger(__name__)

#: triangles whose normal is within this angle of the model facade's normal (either sense) are candidates
PARALLEL_TOL_DEG = 3.0
#: ... whose centroid lies within this distance of the model plane (offset + tilt x height of the simulator) ...
BAND_M = 0.5
#: ... and whose centroid lies inside the model polygon's extent along the facade, shrunk by this margin
EDGE_MARGIN_M = 0.05
#: robust fit: triangles with a vertex farther than this from the current fit are dropped (window backs are
#: ~15 cm behind; the simulator's balcony boxes touch the wall with faces not tilted with it)
INLIER_M = (0.06, 0.02, 0.005, 0.001)


@dataclass(frozen=True)
class TruePlane:
    """The true wall face of a facade: plane (normal in the model facade's sense), area m^2 and area centroid of
    the triangles used, the model polygon's corners projected onto it (M, 3), RMS residual of the fit (m)."""

    plane: Plane
    area_m2: float
    centroid: FloatArray
    corners: FloatArray
    rms_m: float


def _weighted_fit(P: FloatArray, w: FloatArray) -> Plane:
    c = (w[:, None] * P).sum(axis=0) / w.sum()
    X = (P - c) * np.sqrt(w)[:, None]
    _, _, Vt = np.linalg.svd(X, full_matrices=False)
    n = Vt[-1]
    return Plane(n, float(n @ c))


def true_facade_plane(vertices: FloatArray, triangles: np.ndarray, polygon: FloatArray, model_plane: Plane
                      ) -> TruePlane | None:
    """The true wall face of one model facade (polygon (M,3), model_plane) in a true-world mesh; None when fewer
    than 3 parallel triangles lie near the facade (e.g. a facade the simulator did not build)."""
    V = np.asarray(vertices, float)
    T = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if T.shape[0] == 0:
        return None
    A, B, C = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    cr = np.cross(B - A, C - A)
    area2 = np.linalg.norm(cr, axis=1)
    ok = area2 > 1e-12
    nrm = np.zeros_like(cr)
    nrm[ok] = cr[ok] / area2[ok, None]
    cen = (A + B + C) / 3.0
    n0 = model_plane.n
    # in-plane axes of the model facade: u horizontal along it (if not horizontal), w the third
    u = np.cross([0.0, 0.0, 1.0], n0)
    if np.linalg.norm(u) < 1e-6:
        u = np.cross([1.0, 0.0, 0.0], n0)
    u /= np.linalg.norm(u)
    w = np.cross(n0, u)
    poly = np.asarray(polygon, float)
    pu, pw = poly @ u, poly @ w
    cu, cw = cen @ u, cen @ w
    m = EDGE_MARGIN_M
    sel = (ok & (np.abs(nrm @ n0) >= math.cos(math.radians(PARALLEL_TOL_DEG)))
           & (np.abs(model_plane.signed_distance(cen)) <= BAND_M)
           & (cu >= pu.min() + m) & (cu <= pu.max() - m) & (cw >= pw.min() - BAND_M) & (cw <= pw.max() + BAND_M))
    if sel.sum() < 3:
        return None
    # every selected triangle as its 3 vertices plus centroid, weighted by area (exact for a planar set)
    idx = np.flatnonzero(sel)
    wts = area2[idx] / 2.0
    P = np.concatenate([A[idx], B[idx], C[idx], cen[idx]])
    W = np.tile(wts, 4)
    tri_of = np.tile(np.arange(idx.size), 4)
    keep = np.ones(idx.size, dtype=bool)
    # start from the area-weighted fit of all of them (the wall face holds most of the area; window backs pull
    # it by at most their area share x the recess), then refit on the inliers with a shrinking tolerance
    pl = _weighted_fit(P, W)
    if pl.n @ n0 < 0:
        pl = pl.flipped()
    for tol in INLIER_M:
        r = np.max(np.abs(pl.signed_distance(P).reshape(4, -1)), axis=0)   # worst vertex of each triangle
        keep = r <= tol
        if keep.sum() < 1:
            return None
        mask = keep[tri_of]
        pl = _weighted_fit(P[mask], W[mask])
        if pl.n @ n0 < 0:
            pl = pl.flipped()
    mask = keep[tri_of]
    res = pl.signed_distance(P[mask])
    rms = float(np.sqrt(np.average(res ** 2, weights=W[mask])))
    centroid = (W[mask][:, None] * P[mask]).sum(axis=0) / W[mask].sum()
    corners = poly - np.outer(pl.signed_distance(poly), pl.n)
    return TruePlane(pl, float(wts[keep].sum()), centroid, corners, rms)


def plane_errors(n_est: FloatArray, d_est: float, truth: TruePlane) -> dict[str, Any]:
    """Estimated plane n^T p = d (n need not be exactly unit) against the true wall face: angle between the
    normals (deg), signed distance of the true face's centroid from the estimated plane (m, along the estimated
    normal) and the largest |distance| over the true face's corners (m)."""
    n = np.asarray(n_est, float).reshape(3)
    nn = float(np.linalg.norm(n))
    n_u, d_u = n / nn, float(d_est) / nn
    ang = math.degrees(math.acos(min(1.0, abs(float(n_u @ truth.plane.n)))))
    return {"angle_deg": ang,
            "distance_m": float(truth.centroid @ n_u - d_u),
            "max_distance_m": float(np.max(np.abs(truth.corners @ n_u - d_u)))}


def true_plane_dict(tp: TruePlane) -> dict[str, Any]:
    return {"n": tp.plane.n.tolist(), "d": tp.plane.d, "area_m2": tp.area_m2, "fit_rms_m": tp.rms_m,
            "tilt_from_vertical_deg": math.degrees(math.asin(min(1.0, abs(float(tp.plane.n[2])))))}


#: keys evaluate_constraint_planes (re)computes in each plane entry of summary.json
TRUTH_KEYS = ("truth", "angle_deg", "distance_m", "max_distance_m")


class FacadeTruth:
    """True wall faces of a simulated dataset's facades, from its model and truth/true_world.ply (lazy: the
    dataset and the mesh are read on the first query). `plane(facade_id)` -> TruePlane or None (not simulated,
    facade unknown, unreadable mesh)."""

    def __init__(self, dataset_path: str | None) -> None:
        self.path = dataset_path
        self._loaded = False
        self._ds = None
        self._mesh: tuple[FloatArray, np.ndarray] | None = None
        self._cache: dict[str, TruePlane | None] = {}

    def _load(self) -> None:
        self._loaded = True
        if not self.path:
            return
        from pathlib import Path

        from georef_fg.errors import GeorefError
        from georef_fg.io.dataset import load_dataset

        try:
            ds = load_dataset(Path(self.path))
        except (GeorefError, OSError) as exc:
            log.info("constraint planes: no dataset for the truth (%s)", exc)
            return
        f = (ds.metadata or {}).get("true_world_file")
        if not f or not (ds.root / f).is_file():
            return
        from georef_fg._o3d import o3d

        mesh = o3d.io.read_triangle_mesh(str(ds.root / f))
        self._ds = ds
        self._mesh = (np.asarray(mesh.vertices, float), np.asarray(mesh.triangles, dtype=np.int64))

    def model_plane(self, facade_id: str):
        """The model's plane of the facade, or None (not simulated, facade unknown)."""
        if not self._loaded:
            self._load()
        if self._ds is None:
            return None
        try:
            return self._ds.model.facade(facade_id).plane
        except KeyError:
            return None

    def plane(self, facade_id: str) -> TruePlane | None:
        if facade_id in self._cache:
            return self._cache[facade_id]
        if not self._loaded:
            self._load()
        tp = None
        if self._mesh is not None:
            try:
                fac = self._ds.model.facade(facade_id)
            except KeyError:
                fac = None
            if fac is not None:
                tp = true_facade_plane(*self._mesh, fac.polygon, fac.plane)
        self._cache[facade_id] = tp
        return tp


def evaluate_constraint_planes(planes: dict[str, Any], truth: FacadeTruth) -> None:
    """Add, in place, to every plane entry {"n", "d", ...} of summary.json the true wall face ("truth": n, d,
    area, fit RMS, tilt from vertical) and the errors of plane_errors (angle_deg, distance_m, max_distance_m);
    None where the truth is unknown."""
    for fid, e in planes.items():
        for k in TRUTH_KEYS:
            e.pop(k, None)
        tp = truth.plane(fid)
        if tp is None or e.get("n") is None or e.get("d") is None:
            e.update({k: None for k in TRUTH_KEYS})
            continue
        e["truth"] = true_plane_dict(tp)
        e.update(plane_errors(np.asarray(e["n"], float), float(e["d"]), tp))


def evaluate_model_planes(entry: dict[str, Any], truth: FacadeTruth) -> None:
    """Add, in place, to summary.json's "model_planes" entry (model_plane_summary) each plane's true shift
    ("true_shift_m": the true wall face's centroid along the model normal, minus the model d) and its error
    ("shift_error_m" = shift_m - true_shift_m), and over the planes with a truth "shift_error_rms_m",
    "true_shift_rms_m" and "n_truth"; nothing where the truth is unknown."""
    errs, trues = [], []
    for fid, e in (entry.get("planes") or {}).items():
        e.pop("true_shift_m", None), e.pop("shift_error_m", None)
        tp, mp = truth.plane(fid), truth.model_plane(fid)
        if tp is None or mp is None:
            continue
        ts = float(np.asarray(mp.n, float) @ tp.centroid - mp.d)
        e["true_shift_m"] = ts
        e["shift_error_m"] = float(e["shift_m"]) - ts
        errs.append(e["shift_error_m"])
        trues.append(ts)
    for k in ("shift_error_rms_m", "true_shift_rms_m", "n_truth"):
        entry.pop(k, None)
    if errs:
        entry["shift_error_rms_m"] = float(np.sqrt(np.mean(np.square(errs))))
        entry["true_shift_rms_m"] = float(np.sqrt(np.mean(np.square(trues))))
        entry["n_truth"] = len(errs)
