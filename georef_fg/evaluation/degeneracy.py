"""Degeneracy of an epoch's plane observations: which pose directions do the assigned planes not constrain?

Observation of point i on its plane (world normal n_i, offset d_i, point-to-plane sigma sigma_i):
    r_i = n_i . (t + R(theta) p_b,i) - d_i
Its Jacobian row with respect to the pose parameters [east, north, up, omega, phi, kappa] (m, rad) is
    A_i = [n_i^T, n_i^T dR/domega p_b,i, n_i^T dR/dphi p_b,i, n_i^T dR/dkappa p_b,i] / sigma_i
(georef_fg.conventions.euler_rate_jacobians) and the information of the epoch is N = A^T A (6x6, m^-2 /
rad^-2 blocks).

Weak directions: N is made unit-free by the configurable minimum information, i.e. by the largest standard
deviation still counted as "constrained" on each axis (default 1 m for the position, 1 deg for the
orientation): N_s = S N S with S = diag(sigma_max). An eigenvector v of N_s with eigenvalue lambda is weak
when lambda < 1, i.e. when the standard deviation of the (scaled) direction v exceeds the minimum
information (sigma_v = 1/sqrt(lambda) > 1 in units of sigma_max).

Names: an axis k is reported as degenerate when the weak subspace holds at least `axis_share` of it,
||P_weak e_k||^2 = sum_weak v_k^2 >= axis_share (invariant to the choice of basis inside a multiple
eigenvalue, e.g. the all-zero N of an empty epoch). Each weak eigenvector also gets its own dominant axes
(components with v_k^2 >= axis_share, at least the largest one) for diagnostics.

Pure numpy, no I/O. Points on "constraint" planes are treated like model planes (their plane state is not
part of this analysis).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from georef_fg.conventions import POSE_PARAMETER_NAMES, FloatArray, euler_rate_jacobians

__all__ = ["DegeneracyConfig", "EpochDegeneracy", "RunDegeneracy", "WeakDirection", "analyse_epoch",
           "analyse_information", "analyse_run", "format_axes", "point_information", "point_rows"]


@dataclass(frozen=True)
class DegeneracyConfig:
    """Minimum information: the largest sigma still counted as constrained (position m, orientation deg);
    axis_share: share of an axis (0..1) that must lie in the weak subspace for it to be named."""

    sigma_max_position_m: float = 1.0
    sigma_max_orientation_deg: float = 1.0
    axis_share: float = 0.25

    def __post_init__(self) -> None:
        if not (self.sigma_max_position_m > 0 and self.sigma_max_orientation_deg > 0):
            raise ValueError("sigma_max_position_m and sigma_max_orientation_deg must be > 0")
        if not 0.0 < self.axis_share <= 1.0:
            raise ValueError("axis_share must be in (0, 1]")

    @property
    def scale(self) -> FloatArray:
        """(6,) sigma_max per axis in internal units (m, m, m, rad, rad, rad)."""
        a = np.deg2rad(self.sigma_max_orientation_deg)
        p = self.sigma_max_position_m
        return np.array([p, p, p, a, a, a])


@dataclass(frozen=True)
class WeakDirection:
    """One weak eigenvector: vector (6,) unit, in the sigma_max-scaled parameter space; eigenvalue of N_s;
    sigma: its standard deviation in units of sigma_max (inf when unobserved); axes: dominant axis names."""

    vector: FloatArray
    eigenvalue: float
    sigma: float
    axes: tuple[str, ...]


@dataclass(frozen=True)
class EpochDegeneracy:
    """Result for one epoch: axes (degenerate axis names in the order of POSE_PARAMETER_NAMES), weak
    directions, eigenvalues (6,) of N_s ascending, the information N (6,6, unscaled, m/rad) and the number
    of point rows used (rows with non-finite values or sigma <= 0 are skipped)."""

    axes: tuple[str, ...]
    weak: tuple[WeakDirection, ...]
    eigenvalues: FloatArray
    information: FloatArray
    n_rows: int

    @property
    def label(self) -> str:
        """The `degenerate_axes` CSV value, e.g. "north;kappa" ("" when nothing is degenerate)."""
        return format_axes(self.axes)

    @property
    def is_degenerate(self) -> bool:
        return bool(self.axes)


@dataclass(frozen=True)
class RunDegeneracy:
    """Per-epoch labels (`degenerate_axes` column), per-epoch details, and the summary: epochs per weak axis
    (all six names, zero included), number of degenerate epochs and of epochs."""

    labels: list[str]
    epochs: list[EpochDegeneracy]
    epochs_per_axis: dict[str, int] = field(default_factory=dict)
    n_degenerate: int = 0
    n_epochs: int = 0

    def summary(self) -> dict[str, Any]:
        """JSON-able summary: {"epochs": K, "degenerate_epochs": n, "epochs_per_axis": {axis: count}}."""
        return {"epochs": self.n_epochs, "degenerate_epochs": self.n_degenerate,
                "epochs_per_axis": dict(self.epochs_per_axis)}

    def warning_text(self) -> str | None:
        """One line for a warning summary, or None when no epoch is degenerate."""
        if not self.n_degenerate:
            return None
        parts = [f"{k} {v}" for k, v in self.epochs_per_axis.items() if v]
        return (f"{self.n_degenerate} of {self.n_epochs} epochs with weakly constrained directions "
                f"(epochs per axis: {', '.join(parts)})")


_NULL_RTOL = 1e-14  # relative to the largest eigenvalue: round-off of A^T A and eigh is ~1e-15


def _axis_aligned_basis(W: FloatArray) -> FloatArray:
    """An orthonormal basis of span(W) (6,k) built greedily from the coordinate axes most inside it
    (pivoted Gram-Schmidt of the projector's columns): basis-independent and axis-aligned when possible."""
    P = W @ W.T
    out = np.zeros_like(W)
    for j in range(W.shape[1]):
        norms = np.linalg.norm(P, axis=0)
        k = int(np.argmax(norms))
        q = P[:, k] / norms[k]
        out[:, j] = q
        P = P - np.outer(q, q @ P)
    return out


def format_axes(axes: Iterable[str]) -> str:
    """Axis names -> "north;kappa" in the canonical order of POSE_PARAMETER_NAMES."""
    s = set(axes)
    return ";".join(n for n in POSE_PARAMETER_NAMES if n in s)


def point_rows(points_b: ArrayLike, normals: ArrayLike, sigma: ArrayLike, t: ArrayLike,
               theta: ArrayLike) -> FloatArray:
    """(M,6) whitened Jacobian rows A_i of the point-to-plane residuals w.r.t. [t, theta] (m, rad).

    points_b: (M,3) body frame m; normals: (M,3) world unit normals; sigma: (M,) m (or scalar);
    t: (3,) world m (does not enter the rows; kept for the signature's symmetry); theta: (3,) rad.
    Rows with non-finite values or sigma <= 0 are dropped.
    """
    P = np.asarray(points_b, dtype=float).reshape(-1, 3)
    Nrm = np.asarray(normals, dtype=float).reshape(-1, 3)
    s = np.broadcast_to(np.asarray(sigma, dtype=float), (len(P),)) if np.ndim(sigma) == 0 else \
        np.asarray(sigma, dtype=float).reshape(-1)
    if not (len(P) == len(Nrm) == len(s)):
        raise ValueError(f"points_b ({len(P)}), normals ({len(Nrm)}) and sigma ({len(s)}) differ in length")
    ok = np.all(np.isfinite(P), axis=1) & np.all(np.isfinite(Nrm), axis=1) & np.isfinite(s) & (s > 0)
    P, Nrm, s = P[ok], Nrm[ok], s[ok]
    dR = euler_rate_jacobians(np.asarray(theta, dtype=float).reshape(3))
    rot = np.column_stack([np.einsum("ij,ij->i", Nrm, P @ D.T) for D in dR]) if len(P) else np.zeros((0, 3))
    return np.hstack([Nrm, rot]) / s[:, None]


def point_information(points_b: ArrayLike, normals: ArrayLike, sigma: ArrayLike, t: ArrayLike,
                      theta: ArrayLike) -> tuple[FloatArray, int]:
    """(6,6) information N = A^T A of the point rows (see point_rows) and the number of rows used."""
    A = point_rows(points_b, normals, sigma, t, theta)
    return A.T @ A, int(len(A))


def analyse_information(N: ArrayLike, cfg: DegeneracyConfig | None = None, n_rows: int = -1) -> EpochDegeneracy:
    """Eigen-analysis of a 6x6 information matrix (order east, north, up, omega, phi, kappa; m, rad)."""
    cfg = cfg or DegeneracyConfig()
    N = np.asarray(N, dtype=float).reshape(6, 6)
    N = 0.5 * (N + N.T)
    S = cfg.scale
    Ns = N * np.outer(S, S)
    lam, V = np.linalg.eigh(Ns)
    # unobserved (numerically zero) cluster: eigenvalues are 0 up to round-off, and its eigenvectors are an
    # arbitrary basis of the null space -> replace it by the basis closest to the coordinate axes
    null = (lam <= _NULL_RTOL * max(float(lam[-1]), 1.0)) & (lam < 1.0)  # never re-labels a constrained one
    if null.sum() > 1:
        V[:, null] = _axis_aligned_basis(V[:, null])
    lam = np.where(null, 0.0, lam)
    weak_idx = np.nonzero(lam < 1.0)[0]
    names = np.array(POSE_PARAMETER_NAMES)
    weak: list[WeakDirection] = []
    for j in weak_idx:
        v = V[:, j] * (1.0 if V[np.argmax(np.abs(V[:, j])), j] >= 0 else -1.0)
        share = v * v
        dom = share >= cfg.axis_share
        dom[np.argmax(share)] = True
        lj = float(max(lam[j], 0.0))
        weak.append(WeakDirection(v, lj, float(np.inf) if lj == 0.0 else 1.0 / np.sqrt(lj),
                                  tuple(str(x) for x in names[dom])))
    share_weak = (V[:, weak_idx] ** 2).sum(axis=1)
    axes = tuple(str(x) for x in names[share_weak >= cfg.axis_share - 1e-12]) if weak_idx.size else ()
    return EpochDegeneracy(axes, tuple(weak), lam, N, n_rows)


def analyse_epoch(points_b: ArrayLike, normals: ArrayLike, sigma: ArrayLike, t: ArrayLike, theta: ArrayLike,
                  cfg: DegeneracyConfig | None = None, extra_information: ArrayLike | None = None
                  ) -> EpochDegeneracy:
    """Degenerate directions of one epoch's point rows at the pose (t, theta).

    extra_information: optional (6,6) information (m, rad) added to the points' (e.g. a pose prior); None
    analyses the planes alone.
    """
    N, m = point_information(points_b, normals, sigma, t, theta)
    if extra_information is not None:
        N = N + np.asarray(extra_information, dtype=float).reshape(6, 6)
    return analyse_information(N, cfg, m)


def _pose_parts(pose: Any) -> tuple[FloatArray, FloatArray]:
    if hasattr(pose, "t") and hasattr(pose, "theta"):
        return np.asarray(pose.t, dtype=float), np.asarray(pose.theta, dtype=float)
    t, theta = pose
    return np.asarray(t, dtype=float), np.asarray(theta, dtype=float)


def analyse_run(assignments: Sequence[Any], poses: Sequence[Any], cfg: DegeneracyConfig | None = None
                ) -> RunDegeneracy:
    """Apply analyse_epoch to a run.

    assignments: per epoch an object with points_b (M,3), normals (M,3), sigma_m (M,) (an Assignment), or a
    tuple (points_b, normals, sigma), or None for an epoch without assignment (all six axes degenerate);
    poses: per epoch a Pose (t, theta) or a tuple (t (3,), theta (3,)).
    """
    if len(assignments) != len(poses):
        raise ValueError(f"{len(assignments)} assignments for {len(poses)} poses")
    cfg = cfg or DegeneracyConfig()
    results: list[EpochDegeneracy] = []
    for a, pose in zip(assignments, poses):
        t, theta = _pose_parts(pose)
        if a is None:
            P, Nrm, s = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
        elif hasattr(a, "points_b"):
            P, Nrm, s = a.points_b, a.normals, a.sigma_m
        else:
            P, Nrm, s = a
        results.append(analyse_epoch(P, Nrm, s, t, theta, cfg))
    counts = {n: 0 for n in POSE_PARAMETER_NAMES}
    for r in results:
        for ax in r.axes:
            counts[ax] += 1
    return RunDegeneracy([r.label for r in results], results, counts,
                         sum(1 for r in results if r.is_degenerate), len(results))
