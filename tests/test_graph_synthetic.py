"""Synthetic geometry for the factor-graph tests (built here, independent of the other modules).

A box "courtyard": four walls (x = +-20 m, y = +-15 m) and the ground z = 0 as known planes; a platform
moving with constant velocity inside it; per epoch points on the planes, exact or with Gaussian noise; a fake
assigner that returns the exact assignment of each epoch's points (and records what it was called with).
Other test modules import from here.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from georef_fg.config import EstimationConfig, GraphConfig, InitialSigmas, MeasurementNoise, ProcessNoise
from georef_fg.conventions import Plane, Pose, euler_to_matrix
from georef_fg.estimators.base import (Assignment, Epoch, EstimationContext, InitialState, PoseObservation)

BOX_PLANES: tuple[tuple[str, Plane, str], ...] = (
    ("wall_e", Plane(np.array([1.0, 0.0, 0.0]), 20.0), "model"),
    ("wall_w", Plane(np.array([-1.0, 0.0, 0.0]), 20.0), "model"),
    ("wall_n", Plane(np.array([0.0, 1.0, 0.0]), 15.0), "model"),
    ("wall_s", Plane(np.array([0.0, -1.0, 0.0]), 15.0), "model"),
    ("dtm:0", Plane(np.array([0.0, 0.0, 1.0]), 0.0), "dtm"),
)


def _basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def sample_plane_points(plane: Plane, center: np.ndarray, m: int, rng: np.random.Generator,
                        extent: float = 6.0) -> np.ndarray:
    """m world points on `plane` around the projection of `center` (spread +-extent m), above the ground."""
    c = center - plane.signed_distance(center[None])[0] * plane.n
    u, w = _basis(plane.n)
    a = rng.uniform(-extent, extent, size=(m, 2))
    P = c + a[:, :1] * u + a[:, 1:] * w
    if plane.n[2] < 0.5:                  # walls: keep z in [0.5, 12]
        P[:, 2] = rng.uniform(0.5, 12.0, size=m)
    return P


@dataclass
class FakeAssigner:
    """Returns the exact Assignment of each epoch (looked up by the points array); records the calls."""

    table: dict[bytes, Assignment] = field(default_factory=dict)
    calls: list[tuple[Pose, np.ndarray]] = field(default_factory=list)

    def add(self, points_b: np.ndarray, asg: Assignment) -> None:
        self.table[np.ascontiguousarray(points_b).tobytes()] = asg

    def assign(self, points_b, pose, pose_cov) -> Assignment:
        self.calls.append((pose, np.array(pose_cov)))
        return self.table.get(np.ascontiguousarray(points_b).tobytes(), Assignment.empty())


@dataclass
class Scene:
    epochs: list[Epoch]
    truth_t: np.ndarray          # (K,3)
    truth_theta: np.ndarray      # (K,3)
    assigner: FakeAssigner
    dt: float


def constant_velocity_truth(K: int, dt: float, t0=(1.0, -2.0, 1.5), theta0=(0.02, -0.01, 0.3),
                            v=(2.0, 0.5, 0.05), w=(0.01, -0.005, 0.05)) -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(K)[:, None] * dt
    return np.asarray(t0) + k * np.asarray(v), np.asarray(theta0) + k * np.asarray(w)


def make_scene(K: int = 20, dt: float = 0.1, points_per_plane: int = 12, sigma_points: float = 0.0,
               seed: int = 7, planes=BOX_PLANES, sigma_model: float = 0.02, sigma_dtm: float = 0.05,
               pose_obs_sigma: tuple[float, float] | None = None, pose_obs_noise: bool = True,
               truth=None) -> Scene:
    """Box scene; sigma_points: std of the simulated point-to-plane noise (0 = exact points)."""
    rng = np.random.default_rng(seed)
    tt, th = truth if truth is not None else constant_velocity_truth(K, dt)
    assigner = FakeAssigner()
    epochs = []
    for k in range(K):
        R = euler_to_matrix(th[k])
        pts_w, normals, offsets, sig, idx, ids, kinds = [], [], [], [], [], [], []
        for j, (pid, pl, kind) in enumerate(planes):
            P = sample_plane_points(pl, tt[k], points_per_plane, rng)
            if sigma_points > 0:
                P = P + rng.normal(0.0, sigma_points, size=(len(P), 1)) * pl.n
            pts_w.append(P)
            normals.append(np.tile(pl.n, (len(P), 1)))
            offsets.append(np.full(len(P), pl.d))
            sig.append(np.full(len(P), sigma_dtm if kind == "dtm" else sigma_model))
            idx.append(np.full(len(P), j))
            ids.append(pid)
            kinds.append(kind)
        if planes:
            Pw = np.vstack(pts_w)
            pb = (Pw - tt[k]) @ R                    # R^T (p_w - t)
            asg = Assignment(pb, np.vstack(normals), np.concatenate(offsets), np.concatenate(sig),
                             np.concatenate(idx), tuple(ids), tuple(kinds))
        else:
            pb = np.zeros((0, 3))
            asg = Assignment.empty()
        po = None
        if pose_obs_sigma is not None:
            sp, so = pose_obs_sigma
            nt = rng.normal(0, sp, 3) if pose_obs_noise else np.zeros(3)
            nth = rng.normal(0, so, 3) if pose_obs_noise else np.zeros(3)
            po = PoseObservation(tt[k] + nt, th[k] + nth, sp, so)
        ep = Epoch(index=k, time_s=k * dt, points_b=pb, scanner_id=np.zeros(len(pb), dtype=int), pose_obs=po)
        if planes:
            assigner.add(pb, asg)
        epochs.append(ep)
    return Scene(epochs, tt, th, assigner, dt)


def make_config(**graph) -> EstimationConfig:
    """Courtyard-like sigmas (points dominate the motion model)."""
    return EstimationConfig(
        initial=InitialSigmas(position_m=0.5, orientation_deg=1.0, velocity_mps=1.0, angular_velocity_degps=1.0),
        process=ProcessNoise(position_m=0.05, orientation_deg=0.3, velocity_mps=0.5, angular_velocity_degps=0.5),
        measurement=MeasurementNoise(sigma_ls_model_m=0.02, sigma_ls_dtm_m=0.05),
        graph=GraphConfig(**graph),
    )


def make_ctx(scene: Scene, cfg: EstimationConfig, t0=None, theta0=None, v0=None, w0=None) -> EstimationContext:
    t0 = scene.truth_t[0] if t0 is None else np.asarray(t0)
    theta0 = scene.truth_theta[0] if theta0 is None else np.asarray(theta0)
    v = (scene.truth_t[1] - scene.truth_t[0]) / scene.dt if v0 is None else np.asarray(v0)
    w = (scene.truth_theta[1] - scene.truth_theta[0]) / scene.dt if w0 is None else np.asarray(w0)
    return EstimationContext(config=cfg, assigner=scene.assigner, initial=InitialState(Pose(t0, theta0), v, w),
                             dt_s=scene.dt)


# ----------------------------------------------------------------------------------------------------- manifold

def retract(value, delta: np.ndarray):
    if isinstance(value, np.ndarray):
        return value + delta
    return value.retract(delta)


def value_of(values: gtsam.Values, key: int):
    s = gtsam.Symbol(key)
    c = chr(s.chr())
    if c == "x":
        return values.atPose3(key)
    if c == "v":
        return values.atVector(key)
    if c == "p":
        return values.atOrientedPlane3(key)
    raise KeyError(c)


def dim_of(value) -> int:
    return value.shape[0] if isinstance(value, np.ndarray) else value.dim()


def numerical_jacobians(factor, values: gtsam.Values, h: float = 1e-6) -> list[np.ndarray]:
    """Central differences of factor.whitenedError on the manifold, one block per key."""
    out = []
    for key in factor.keys():
        x0 = value_of(values, key)
        n = dim_of(x0)
        cols = []
        for i in range(n):
            d = np.zeros(n)
            d[i] = h
            vp, vm = gtsam.Values(values), gtsam.Values(values)
            vp.update(key, retract(x0, d))
            vm.update(key, retract(x0, -d))
            cols.append((factor.whitenedError(vp) - factor.whitenedError(vm)) / (2 * h))
        out.append(np.column_stack(cols))
    return out


def analytic_jacobians(factor, values: gtsam.Values) -> list[np.ndarray]:
    """Whitened Jacobian blocks of factor.linearize (non-robust noise models)."""
    jf = factor.linearize(values)
    A, _ = jf.jacobian()
    blocks, c = [], 0
    for key in factor.keys():
        n = dim_of(value_of(values, key))
        blocks.append(A[:, c:c + n])
        c += n
    return blocks


# ------------------------------------------------------------------------------------------- tests of the helpers

def test_scene_points_lie_on_planes():
    sc = make_scene(K=3)
    for k, ep in enumerate(sc.epochs):
        asg = sc.assigner.assign(ep.points_b, None, np.eye(6))
        pw = ep.points_b @ euler_to_matrix(sc.truth_theta[k]).T + sc.truth_t[k]
        r = np.einsum("ij,ij->i", pw, asg.normals) - asg.offsets
        assert np.max(np.abs(r)) < 1e-12
        assert asg.n_planes == len(BOX_PLANES)


def test_scene_pose_obs_noise_free():
    sc = make_scene(K=2, planes=(), pose_obs_sigma=(0.1, 0.01), pose_obs_noise=False)
    assert np.allclose(sc.epochs[1].pose_obs.t, sc.truth_t[1])
    assert replace(sc.epochs[0], index=5).index == 5
