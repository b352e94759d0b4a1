"""Pose information, laser-tracker reference and the initial pose, derived from the true trajectory.

All in the world frame (local ENU, metres; Euler angles rad). Randomness only from the given Generators;
everything is generated for all epochs of the scenario, so a shortened dataset (--epochs N) is a prefix
of the full one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from georef_fg.config import InitialSigmas
from georef_fg.conventions import FloatArray, euler_to_matrix, wrap_angle
from georef_fg.sim.config import ArtificialPoseConfig, InitialPoseConfig, RieglPoseConfig, TrackerConfig
from georef_fg.sim.platforms import Trajectory


@dataclass(frozen=True)
class PoseSeries:
    times_s: FloatArray
    t: FloatArray
    theta: FloatArray
    bad_epochs: np.ndarray | None = None   # artificial pose: True where sigma_position is the 'bad' one


def riegl_pose(truth: Trajectory, cfg: RieglPoseConfig, rng: np.random.Generator) -> PoseSeries:
    """Truth + systematic deviation start + (end - start) * tau**exponent (+ jump after jump_time_s)
    + white noise; orientation + linear drift + white noise. Defaults: east and up grow to ~17 cm, north is a
    constant ~10 cm (RieglPoseConfig, thesis Fig. 5.15b/5.17a)."""
    tau = (truth.times_s - truth.times_s[0]) / max(truth.times_s[-1] - truth.times_s[0], 1e-9)
    start, end, ex = (np.asarray(v, float) for v in (cfg.deviation_start_m, cfg.deviation_end_m,
                                                     cfg.deviation_exponent))
    dev = start + (end - start) * tau[:, None] ** ex
    dev = dev + np.where((truth.times_s - truth.times_s[0] >= cfg.jump_time_s)[:, None],
                         np.asarray(cfg.jump_m, float), 0.0)
    K = len(tau)
    t = truth.t + dev + rng.normal(0.0, cfg.noise_position_m, (K, 3))
    drift = np.radians(np.asarray(cfg.orientation_drift_deg, float)) * tau[:, None]
    theta = truth.theta + drift + rng.normal(0.0, math.radians(cfg.noise_orientation_deg), (K, 3))
    theta[:, 2] = wrap_angle(theta[:, 2])
    return PoseSeries(truth.times_s, t, theta)


def artificial_pose(base: PoseSeries, cfg: ArtificialPoseConfig, rng: np.random.Generator) -> PoseSeries:
    """Thesis Eq. 5.21/5.22: t = t_base + N(0, sigma_p^2 I), theta = theta_base + N(0, sigma_o^2 I) per epoch;
    sigma_p = bad_sigma_position_m for a random (seeded) share `bad_epoch_share` of the epochs
    (exactly round(share * K) epochs), sigma_position_m otherwise."""
    K = len(base.times_s)
    n_bad = int(round(cfg.bad_epoch_share * K))
    bad = np.zeros(K, dtype=bool)
    bad[rng.permutation(K)[:n_bad]] = True
    sig = np.where(bad, cfg.bad_sigma_position_m, cfg.sigma_position_m)
    t = base.t + rng.normal(0.0, 1.0, (K, 3)) * sig[:, None]
    theta = base.theta + rng.normal(0.0, math.radians(cfg.sigma_orientation_deg), (K, 3))
    theta[:, 2] = wrap_angle(theta[:, 2])
    return PoseSeries(base.times_s, t, theta, bad)


def laser_tracker(truth: Trajectory, cfg: TrackerConfig, rng: np.random.Generator) -> FloatArray:
    """CCR positions (K,3) world: t + R(theta) lever_arm + N(0, noise^2 I)."""
    R = euler_to_matrix(truth.theta)
    lever = np.asarray(cfg.lever_arm_m, float)
    return truth.t + R @ lever + rng.normal(0.0, cfg.noise_m, truth.t.shape)


def initial_pose(truth: Trajectory, cfg: InitialPoseConfig, sigmas: InitialSigmas,
                 rng: np.random.Generator, given_t: FloatArray | None = None) -> tuple[FloatArray, FloatArray]:
    """(t (3,), theta (3,)) at epoch 0: truth perturbed with Sigma_xx,0 * sigma_scale, truth, or given."""
    if cfg.mode == "given":
        return np.asarray(given_t, float), np.radians(np.asarray(cfg.theta_deg, float))
    t0, th0 = truth.t[0].copy(), truth.theta[0].copy()
    if cfg.mode == "perturbed_truth":
        t0 = t0 + rng.normal(0.0, sigmas.position_m * cfg.sigma_scale, 3)
        th0 = th0 + rng.normal(0.0, math.radians(sigmas.orientation_deg) * cfg.sigma_scale, 3)
    return t0, th0
