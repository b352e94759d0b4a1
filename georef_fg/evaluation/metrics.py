"""Accuracy and consistency metrics of an estimated trajectory (numpy only; no I/O).

Position errors e_k = estimate - reference, (K,3) world m in the order (east, north, up).
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
from scipy.stats import chi2

from georef_fg.conventions import FloatArray, wrap_angle
from georef_fg.evaluation.reference import (Reference, Truth, interpolate_positions, interpolate_truth,
                                            reflector_covariances, reflector_positions, travel_directions)

AXES = ("east", "north", "up", "horizontal", "3d")


def rmse_per_axis(errors: FloatArray) -> dict[str, float]:
    """RMSE over all epochs: east, north, up, horizontal (sqrt mean(e^2+n^2)), 3d (sqrt mean |e|^2), metres."""
    e = np.asarray(errors, float).reshape(-1, 3)
    if e.shape[0] == 0:
        return {a: float("nan") for a in AXES}
    ms = np.mean(e ** 2, axis=0)
    return {"east": float(np.sqrt(ms[0])), "north": float(np.sqrt(ms[1])), "up": float(np.sqrt(ms[2])),
            "horizontal": float(np.sqrt(ms[0] + ms[1])), "3d": float(np.sqrt(ms.sum()))}


def cumulative_rmse(errors: FloatArray) -> FloatArray:
    """RMSE over epochs 1..k for every k (thesis Fig. 5.17/5.18): (K,3) -> (K,5) columns AXES, metres."""
    e = np.asarray(errors, float).reshape(-1, 3)
    n = np.arange(1, e.shape[0] + 1, dtype=float)[:, None]
    c = np.cumsum(e ** 2, axis=0) / n
    return np.sqrt(np.column_stack([c, c[:, 0] + c[:, 1], c.sum(axis=1)]))


def along_cross_track(errors: FloatArray, directions: FloatArray) -> FloatArray:
    """Split horizontal errors into along-track (along the travel direction) and cross-track (positive to the
    left of the direction of travel): (K,3), (K,2) unit -> (K,2) metres."""
    e = np.asarray(errors, float).reshape(-1, 3)[:, :2]
    d = np.asarray(directions, float).reshape(-1, 2)
    along = np.sum(e * d, axis=1)
    cross = -e[:, 0] * d[:, 1] + e[:, 1] * d[:, 0]
    return np.column_stack([along, cross])


def nees(errors: FloatArray, covariances: FloatArray) -> FloatArray:
    """Normalised estimation error squared e^T Sigma^-1 e per epoch: (K,d), (K,d,d) -> (K,).
    Epochs with a singular or non-finite covariance give NaN."""
    e = np.asarray(errors, float)
    C = np.asarray(covariances, float)
    out = np.full(e.shape[0], np.nan)
    ok = np.all(np.isfinite(C.reshape(len(C), -1)), axis=1) & np.all(np.isfinite(e), axis=1)
    if not np.any(ok):
        return out
    try:
        L = np.linalg.cholesky(C[ok])
    except np.linalg.LinAlgError:
        idx = np.flatnonzero(ok)
        for i in idx:
            try:
                out[i] = float(e[i] @ np.linalg.solve(C[i], e[i]))
            except np.linalg.LinAlgError:
                pass
        return out
    y = np.linalg.solve(L, e[ok][..., None])[..., 0]
    out[ok] = np.sum(y ** 2, axis=1)
    return out


def chi2_interval(dof: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square interval holding `probability` of a dof-dimensional NEES."""
    a = (1.0 - probability) / 2.0
    return float(chi2.ppf(a, dof)), float(chi2.ppf(1.0 - a, dof))


def nees_summary(values: FloatArray, dof: int = 3, probability: float = 0.95) -> dict[str, Any]:
    """Mean NEES and the share of epochs inside the two-sided chi-square interval (ideal: `probability`)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    lo, hi = chi2_interval(dof, probability)
    if v.size == 0:
        return {"dof": dof, "probability": probability, "interval": [lo, hi], "mean": None,
                "share_inside": None, "share_above": None, "epochs": 0}
    return {"dof": dof, "probability": probability, "interval": [lo, hi], "mean": float(v.mean()),
            "share_inside": float(np.mean((v >= lo) & (v <= hi))), "share_above": float(np.mean(v > hi)),
            "epochs": int(v.size)}


def orientation_errors(euler_est: FloatArray, euler_true: FloatArray) -> FloatArray:
    """Wrapped angle differences estimate - truth, (K,3) rad (omega, phi, kappa)."""
    d = np.asarray(euler_est, float) - np.asarray(euler_true, float)
    return np.asarray(wrap_angle(d)).reshape(-1, 3)


def _rms(x: FloatArray) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x ** 2))) if x.size else float("nan")


def evaluate_estimate(times_s: FloatArray, positions: FloatArray, euler_rad: FloatArray,
                      covariances: FloatArray | None, reference: Reference | None = None,
                      truth: Truth | None = None,
                      to_project: Callable[[FloatArray], FloatArray] | None = None) -> dict[str, Any]:
    """All metrics of one estimate (inputs in the world frame), as a JSON-able dict.

    to_project: the LocalFrame's world -> project CRS conversion; when given, the reference errors are
    differences of project-CRS coordinates (ARCHITECTURE.md: east/north/up are the project CRS's axes);
    they differ from local-ENU differences only by the meridian convergence and the grid scale (< 0.1 %).

    With a reference: "rmse_m" (AXES) of the reflector position t + R l, "along_cross_rmse_m", "nees" (3-D
    reflector position against J Sigma J^T, 3 dof, 95 %), "reference_epochs" (epochs inside the reference span).
    With a truth (simulation): "truth_rmse_m" (AXES) of the body origin, "orientation_rmse_deg".
    """
    t = np.asarray(times_s, float)
    out: dict[str, Any] = {}
    if reference is not None:
        ccr = reflector_positions(positions, euler_rad, reference.lever_arm_b)
        ref_xyz, valid = interpolate_positions(reference.times_s, reference.xyz, t)
        if to_project is not None:
            err = (np.asarray(to_project(ccr), float) - np.asarray(to_project(ref_xyz), float))[valid]
        else:
            err = (ccr - ref_xyz)[valid]
        out["reference_epochs"] = int(valid.sum())
        out["rmse_m"] = rmse_per_axis(err)
        ref_track = reference.xyz if to_project is None else np.asarray(to_project(reference.xyz), float)
        ac = along_cross_track(err, travel_directions(reference.times_s, ref_track, t[valid]))
        out["along_cross_rmse_m"] = {"along": _rms(ac[:, 0]), "cross": _rms(ac[:, 1])}
        out["max_abs_error_m"] = ({a: float(np.max(np.abs(err[:, i]))) for i, a in enumerate(AXES[:3])}
                                  if err.size else None)
        if covariances is not None:
            C = reflector_covariances(np.asarray(euler_rad)[valid], np.asarray(covariances)[valid],
                                      reference.lever_arm_b)
            out["nees"] = nees_summary(nees(err, C), dof=3)
    if truth is not None:
        tt, th, valid = interpolate_truth(truth, t)
        perr = (np.asarray(positions, float) - tt)[valid]
        oerr = orientation_errors(np.asarray(euler_rad, float)[valid], th[valid])
        out["truth_epochs"] = int(valid.sum())
        out["truth_rmse_m"] = rmse_per_axis(perr)
        out["orientation_rmse_deg"] = {a: float(np.degrees(_rms(oerr[:, i])))
                                       for i, a in enumerate(("omega", "phi", "kappa"))}
        if covariances is not None and perr.size:
            C = np.asarray(covariances, float)[valid]
            out["truth_nees"] = nees_summary(nees(np.column_stack([perr, oerr]), C), dof=6)
    return out
