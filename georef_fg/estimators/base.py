"""The one estimator interface: every estimator consumes the same epoch stream and returns the same result.

Frames and units: positions in the world frame (local ENU, metres), Euler angles theta = (omega, phi, kappa)
in radians, covariances 6x6 in the order [east, north, up, omega, phi, kappa] (m, rad), body-frame points
in metres (see georef_fg.conventions).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from georef_fg.config import EstimationConfig
from georef_fg.conventions import FloatArray, Pose


@dataclass(frozen=True)
class PoseObservation:
    """GNSS/IMU pose information at one epoch: t (3,) world m, theta (3,) rad, sigmas (m, rad)."""

    t: FloatArray
    theta: FloatArray
    sigma_position_m: float
    sigma_orientation_rad: float


@dataclass(frozen=True)
class Epoch:
    """One epoch as every estimator sees it.

    points_b: (N, 3) float64, metres, body frame, already voxel-subsampled (N may be 0).
    scanner_id: (N,) int, the scanner each point came from.
    pose_obs: the pose information of this epoch, or None.
    """

    index: int
    time_s: float
    points_b: FloatArray
    scanner_id: np.ndarray
    pose_obs: PoseObservation | None = None


@dataclass(frozen=True)
class Assignment:
    """Points of one epoch assigned to planes, given a pose.

    points_b: (M, 3) body frame m; normals: (M, 3) world unit normal of each point's plane; offsets: (M,) plane d (m);
    sigma_m: (M,) point-to-plane sigma (sigma_LS of the class); plane_index: (M,) index into plane_ids;
    plane_ids: facade gml:id, or "dtm:<cell>"; plane_kind: "model" | "dtm" | "constraint" per plane
    (for "constraint" the normal/offset are the model's, used only for assignment: the estimator uses its
    plane state). n_rejected: points dropped by the gate or the MAD test.
    """

    points_b: FloatArray
    normals: FloatArray
    offsets: FloatArray
    sigma_m: FloatArray
    plane_index: np.ndarray
    plane_ids: tuple[str, ...]
    plane_kind: tuple[str, ...]
    n_rejected: int = 0

    @property
    def n_points(self) -> int:
        return int(self.points_b.shape[0])

    @property
    def n_planes(self) -> int:
        return len(self.plane_ids)

    def keep_points(self, rows: np.ndarray, count_rejected: bool = True) -> "Assignment":
        """The assignment with only the points `rows` ((M,) bool) and only the planes that keep a point (in
        their order, plane_index renumbered); count_rejected: the dropped points are added to n_rejected."""
        rows = np.asarray(rows, dtype=bool)
        idx = np.asarray(self.plane_index)[rows]
        used = np.bincount(idx, minlength=self.n_planes) > 0
        n_out = self.n_points - int(np.count_nonzero(rows))
        return Assignment(points_b=self.points_b[rows], normals=self.normals[rows], offsets=self.offsets[rows],
                          sigma_m=self.sigma_m[rows], plane_index=(np.cumsum(used) - 1)[idx].astype(np.int64),
                          plane_ids=tuple(p for p, u in zip(self.plane_ids, used) if u),
                          plane_kind=tuple(k for k, u in zip(self.plane_kind, used) if u),
                          n_rejected=int(self.n_rejected + (n_out if count_rejected else 0)))

    @staticmethod
    def empty() -> "Assignment":
        return Assignment(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0),
                          np.zeros(0, dtype=int), (), ())


class Assigner(Protocol):
    """Assigns body-frame points to planes, given a predicted pose and its 6x6 covariance (and optionally a
    raised gate cap, objectspace.assignment.state_gate_cap; callers pass it only when it is not None)."""

    def assign(self, points_b: FloatArray, pose: Pose, pose_cov: FloatArray, **kw: Any) -> Assignment: ...


def state_gate_cap(assigner: Any, state_cov: FloatArray | None) -> float | None:
    """The raised gate cap (m) for an epoch whose state covariance before the prediction is `state_cov`
    ((n,n), n >= 3, position block first, m^2), or None (feature off, unknown assigner, or no raise needed).
    Any Assigner without `gate_cap_for_state` (test doubles) gets None."""
    f = getattr(assigner, "gate_cap_for_state", None)
    return None if f is None or state_cov is None else f(state_cov)


def assign_with_cap(assigner: Any, points_b: FloatArray, pose: Pose, pose_cov: FloatArray,
                    gate_cap_m: float | None) -> Assignment:
    """assigner.assign(...), with `gate_cap_m=` only when a cap is raised (Assigners without the keyword keep
    working while the feature is off)."""
    if gate_cap_m is None:
        return assigner.assign(points_b, pose, pose_cov)
    return assigner.assign(points_b, pose, pose_cov, gate_cap_m=gate_cap_m)


@dataclass(frozen=True)
class InitialState:
    """x_0: pose (world m, rad) and velocities (m/s, rad/s) of the first epoch."""

    pose: Pose
    velocity_mps: FloatArray = field(default_factory=lambda: np.zeros(3))
    angular_velocity_radps: FloatArray = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True)
class EstimationContext:
    """What an estimator gets besides the epochs: settings, the assigner, x_0, the epoch interval."""

    config: EstimationConfig
    assigner: Assigner
    initial: InitialState
    dt_s: float
    model: Any = None  # BuildingModel (for constraint facades: polygons, reference facades)
    # georef_fg.checkpoint.EpochCheckpoint of this run (epoch checkpoints / resume), None: none
    # (estimators take georef_fg.checkpoint.checkpoint_of(ctx), a no-op object then)
    checkpoint: Any = None


@dataclass(frozen=True)
class EstimationResult:
    """Per-epoch output of one estimator; shapes with K epochs.

    times_s (K,); positions (K,3) world m; euler_rad (K,3); covariances (K,6,6) [e,n,u,omega,phi,kappa];
    n_points, n_planes, iterations (K,) int; runtime_s: wall time including assignment;
    complete: False if the run ended early (then K < epochs given); diagnostics: free-form per-estimator
    data (arrays of length K or scalars); assigned_points_w: optional list of (M_k,3) world points
    of the assigned points per epoch (for the point clouds); assigned_plane_ids: per epoch the frozenset of
    plane ids used -- a tuple, or (graph estimators) a compact `graph.builder.PlaneIdSets` sequence with the
    same len / indexing / iteration / equality (decisions.md #26).
    """

    name: str
    times_s: FloatArray
    positions: FloatArray
    euler_rad: FloatArray
    covariances: FloatArray
    n_points: np.ndarray
    n_planes: np.ndarray
    iterations: np.ndarray
    runtime_s: float
    complete: bool = True
    diagnostics: dict[str, Any] = field(default_factory=dict)
    assigned_plane_ids: Sequence[frozenset[str]] = ()

    @property
    def epochs(self) -> int:
        return int(self.times_s.shape[0])

    def sigmas(self) -> FloatArray:
        """(K,6) standard deviations from the covariance diagonals."""
        return np.sqrt(np.clip(np.diagonal(self.covariances, axis1=1, axis2=2), 0.0, None))


ProgressCallback = Callable[[int], None]


class Estimator(Protocol):
    """name: registry name; run() consumes the epochs in order and returns one EstimationResult."""

    name: str

    def run(self, epochs: Sequence[Epoch], ctx: EstimationContext,
            progress: ProgressCallback | None = None) -> EstimationResult: ...
