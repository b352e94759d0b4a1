"""Pose information statistics: artificial pose (thesis Eq. 5.21/5.22), Riegl-like deviation, laser tracker."""
from __future__ import annotations

import math

import numpy as np
import pytest

from georef_fg.conventions import euler_to_matrix
from georef_fg.sim.config import ArtificialPoseConfig, InitialPoseConfig, PlatformConfig, RieglPoseConfig, \
    TrackerConfig, UrbanCanyonWorld
from georef_fg.config import InitialSigmas
from georef_fg.sim import platforms, poses, world


@pytest.fixture(scope="module")
def canyon_truth():
    w = world.urban_canyon(UrbanCanyonWorld(), np.random.default_rng(1))
    return platforms.car_on_street(PlatformConfig(), w, np.random.default_rng(2))


def test_car_trajectory_matches_table_5_1(canyon_truth):
    tr = canyon_truth
    assert len(tr.times_s) == 2482
    assert tr.times_s[-1] - tr.times_s[0] == pytest.approx(24.81)
    assert tr.length_m == pytest.approx(44.1, rel=1e-6)
    speed = np.linalg.norm(tr.velocity, axis=1)
    assert 0.05 < speed.std() / speed.mean() < 0.3          # slightly varying speed
    # bump between 8 and 9 s: vertical jolt relative to the smooth road
    z_rate = np.abs(np.diff(tr.t[:, 2]))
    k = np.argmax(z_rate)
    assert 8.0 <= tr.times_s[k] <= 9.0


def test_artificial_pose_has_eq_5_21_statistics(canyon_truth):
    base = poses.riegl_pose(canyon_truth, RieglPoseConfig(), np.random.default_rng(3))
    cfg = ArtificialPoseConfig()
    art = poses.artificial_pose(base, cfg, np.random.default_rng(4))
    K = len(base.times_s)
    bad = art.bad_epochs
    assert bad.sum() == round(0.85 * K)
    dp = art.t - base.t
    do = np.degrees(art.theta - base.theta)
    do[:, 2] = (do[:, 2] + 180) % 360 - 180
    n_bad, n_good = 3 * bad.sum(), 3 * (~bad).sum()
    # sample sigma of N(0, s) from n values has relative standard error 1/sqrt(2n); allow 4 of them
    s_bad = np.sqrt(np.mean(dp[bad] ** 2))
    s_good = np.sqrt(np.mean(dp[~bad] ** 2))
    assert s_bad == pytest.approx(3.0, rel=4 / math.sqrt(2 * n_bad))
    assert s_good == pytest.approx(1.0, rel=4 / math.sqrt(2 * n_good))
    s_ori = np.sqrt(np.mean(do ** 2))
    assert s_ori == pytest.approx(5.0, rel=4 / math.sqrt(2 * 3 * K))
    # the selection is random: not a block of epochs
    assert 0.7 < bad[: K // 2].mean() / 0.85 < 1.3


def test_artificial_pose_is_seeded(canyon_truth):
    base = poses.riegl_pose(canyon_truth, RieglPoseConfig(), np.random.default_rng(3))
    a = poses.artificial_pose(base, ArtificialPoseConfig(), np.random.default_rng(9))
    b = poses.artificial_pose(base, ArtificialPoseConfig(), np.random.default_rng(9))
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.bad_epochs, b.bad_epochs)


def test_riegl_deviation_grows_to_10_25_cm(canyon_truth):
    r = poses.riegl_pose(canyon_truth, RieglPoseConfig(), np.random.default_rng(5))
    d = r.t - canyon_truth.t
    tau = canyon_truth.times_s - canyon_truth.times_s[0]
    early = np.abs(d[tau < 1.0]).max(axis=0)
    late = np.abs(d[tau > 23.0]).mean(axis=0)
    assert early[0] < 0.05 and early[2] < 0.05        # east and up: a few cm at the start ...
    assert 0.10 <= late[0] <= 0.25 and 0.10 <= late[2] <= 0.25   # ... growing to ~17 cm
    # north (the driving direction) does not grow: ~10 cm from the start (thesis Fig. 5.17a, decisions.md 13)
    north_early = d[tau < 8.0, 1].mean()
    assert 0.08 <= north_early <= 0.12 and abs(late[1] - north_early) < 0.03
    assert abs(d[tau < 1.0, 2]).mean() < 0.01        # altitude virtually zero at the beginning
    # the jump between 8 and 9 s: 1-2 cm per axis (east down, north and up up)
    before = d[(tau > 8.3) & (tau < 8.5)].mean(axis=0)
    after = d[(tau > 8.5) & (tau < 8.7)].mean(axis=0)
    jump = after - before
    assert -0.025 < jump[0] < -0.008 and 0.008 < jump[1] < 0.025 and 0.008 < jump[2] < 0.025
    # white noise: a few mm
    resid = d - np.array([np.convolve(d[:, i], np.ones(21) / 21, mode="same") for i in range(3)]).T
    assert 0.001 < resid[20:-20].std() < 0.006


def test_laser_tracker_is_ccr_position(canyon_truth):
    cfg = TrackerConfig(noise_m=0.0)
    x = poses.laser_tracker(canyon_truth, cfg, np.random.default_rng(0))
    k = 1234
    expected = canyon_truth.t[k] + euler_to_matrix(canyon_truth.theta[k]) @ np.array(cfg.lever_arm_m)
    np.testing.assert_allclose(x[k], expected, atol=1e-12)
    noisy = poses.laser_tracker(canyon_truth, TrackerConfig(), np.random.default_rng(0))
    assert np.std(noisy - x) == pytest.approx(0.001, rel=0.1)


def test_initial_pose_modes(canyon_truth):
    s = InitialSigmas()
    t, th = poses.initial_pose(canyon_truth, InitialPoseConfig(mode="truth"), s, np.random.default_rng(0))
    np.testing.assert_array_equal(t, canyon_truth.t[0])
    draws = np.array([poses.initial_pose(canyon_truth, InitialPoseConfig(), s, np.random.default_rng(i))[0]
                      for i in range(400)]) - canyon_truth.t[0]
    assert draws.std() == pytest.approx(0.5, rel=0.1)
