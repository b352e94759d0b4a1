"""Scanner ray patterns and error models against closed forms (a single plane)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from georef_fg.sim.config import ScannerConfig
from georef_fg.sim.scanners import RayCaster, SimScanner, measure_epoch


def _plane_world(z=0.0, size=500.0):
    V = np.array([[-size, -size, z], [size, -size, z], [size, size, z], [-size, size, z]])
    return RayCaster(V, np.array([[0, 1, 2], [0, 2, 3]]))


def test_vlp16_ground_ranges_closed_form():
    cfg = ScannerConfig(type="vlp16", name="v", lever_arm_m=(0, 0, 0), points_per_profile=360,
                        range_noise_m=0.0, angle_noise_deg=0.0, max_range_m=100.0, min_range_m=0.5)
    sc = SimScanner.from_config(0, cfg)
    h = 10.0
    (p, frac), = measure_epoch(_plane_world(), [sc], np.array([0, 0, h]), np.zeros(3), np.random.default_rng(0))
    # downward channels (-15..-1 deg) hit at range h / sin(-e); those beyond 100 m are lost
    el = np.degrees(np.arcsin(p[:, 2] / np.linalg.norm(p, axis=1)))
    channels = np.linspace(-15, 15, 16)
    expected = channels[(channels < 0) & (h / np.sin(np.radians(-np.minimum(channels, -1e-9))) <= 100.0)]
    assert len(expected) == 5
    assert np.allclose(np.unique(np.round(el, 6)), expected, atol=1e-4)
    np.testing.assert_allclose(p[:, 2], -h, atol=1e-4)
    assert len(p) == len(expected) * 360 and np.all((frac >= 0) & (frac < 1))
    assert np.all(np.diff(frac) >= 0)


def test_vlp16_max_range_drops_far_returns():
    cfg = ScannerConfig(type="vlp16", name="v", lever_arm_m=(0, 0, 0), points_per_profile=90,
                        range_noise_m=0.0, angle_noise_deg=0.0, max_range_m=100.0)
    sc = SimScanner.from_config(0, cfg)
    (p, _), = measure_epoch(_plane_world(), [sc], np.array([0, 0, 2.0]), np.zeros(3), np.random.default_rng(0))
    # -1 deg channel hits at 2 / sin(1 deg) = 114.6 m > 100 m: lost; -3 deg at 38.2 m: kept
    r = np.linalg.norm(p, axis=1)
    assert r.max() < 100.0
    assert np.isclose(r, 2.0 / math.sin(math.radians(3.0)), atol=1e-3).sum() == 90


def test_riegl_profile_on_a_wall_and_range_noise():
    # a wall at x = 5 m (world), scanner at the origin with its profile plane = world x-z plane
    V = np.array([[5, -50, -50], [5, 50, -50], [5, 50, 50], [5, -50, 50]], float)
    caster = RayCaster(V, np.array([[0, 1, 2], [0, 2, 3]]))
    cfg = ScannerConfig(type="riegl_vq250", name="r", lever_arm_m=(0, 0, 0), boresight_deg=(0, 0, -90),
                        points_per_profile=3600, range_noise_m=0.005, angle_noise_deg=0.0)
    sc = SimScanner.from_config(0, cfg)
    (p, frac), = measure_epoch(caster, [sc], np.zeros(3), np.zeros(3), np.random.default_rng(1))
    assert np.all(np.abs(p[:, 0]) < 1e-9)               # in the scanner y-z plane
    pw = p @ sc.R_bs.T
    # the rays that hit: the half of the profile towards +x with |angle| < atan(50/5)
    assert len(p) == pytest.approx(3600 * 2 * math.atan(10) / (2 * math.pi), abs=3)
    r = np.linalg.norm(pw, axis=1)
    true_r = 5.0 / (pw[:, 0] / r)
    resid = r - true_r
    assert resid.std() == pytest.approx(0.005, rel=0.15)


def test_mount_calibration_is_applied():
    """Points reported in the scanner frame map back to the hit points with p_b = R_bs p_s + t_bs."""
    cfg = ScannerConfig(type="riegl_vq250", name="r", lever_arm_m=(0.3, -0.2, 1.5), boresight_deg=(5, 30, 40),
                        points_per_profile=720, range_noise_m=0.0, angle_noise_deg=0.0)
    sc = SimScanner.from_config(0, cfg)
    t, th = np.array([1.0, 2.0, 3.0]), np.radians([2.0, -1.0, 60.0])
    (p, _), = measure_epoch(_plane_world(z=0.0), [sc], t, th, np.random.default_rng(0))
    from georef_fg.conventions import euler_to_matrix

    pw = (p @ sc.R_bs.T + sc.t_bs) @ euler_to_matrix(th).T + t
    np.testing.assert_allclose(pw[:, 2], 0.0, atol=2e-4)
