"""Platforms and their true trajectories (world frame: local ENU, metres; Euler angles rad).

- car (urban canyon): drives along the street axis at ~1.8 m/s with slowly varying speed, a small lateral
  wiggle, pitch/roll from the road slopes and a bump (vertical jolt + pitch swing) between 8 and 9 s;
- drone (inner courtyard): flies loops of a rounded rectangle inside the yard at a varying altitude with a
  heading that swings around the track direction;
- car on waypoints (real street): a smoothed polyline through given waypoints.
The speed profile is scaled so that the 3-D trajectory length (sum of distances between epochs) equals
`length_m`; epoch k is at start_time_s + k / rate_hz.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from georef_fg.conventions import FloatArray
from georef_fg.sim.config import PlatformConfig
from georef_fg.sim.world import World


@dataclass(frozen=True)
class Trajectory:
    """True platform motion: times (K,), t (K,3) world m, theta (K,3) rad, velocity (K,3) m/s world,
    theta_rate (K,3) rad/s (time derivative of the Euler angles)."""

    times_s: FloatArray
    t: FloatArray
    theta: FloatArray
    velocity: FloatArray
    theta_rate: FloatArray

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.t, axis=0), axis=1).sum())

    def head(self, n: int) -> "Trajectory":
        return Trajectory(self.times_s[:n], self.t[:n], self.theta[:n], self.velocity[:n], self.theta_rate[:n])


def epoch_times(cfg: PlatformConfig) -> FloatArray:
    return cfg.start_time_s + np.arange(cfg.epochs) / cfg.rate_hz


def _speed_shape(tau: FloatArray, amp: float, rng: np.random.Generator) -> FloatArray:
    """Relative speed 1 + slow variations (two sinusoids with random phases), tau = time in s."""
    p1, p2 = rng.uniform(0, 2 * math.pi, 2)
    return 1.0 + amp * (0.7 * np.sin(2 * math.pi * tau / 17.0 + p1) + 0.3 * np.sin(2 * math.pi * tau / 6.3 + p2))


def _finish(times: FloatArray, xyz: FloatArray, theta: FloatArray) -> Trajectory:
    theta = np.column_stack([theta[:, 0], theta[:, 1], np.unwrap(theta[:, 2])])
    vel = np.gradient(xyz, times, axis=0)
    rate = np.gradient(theta, times, axis=0)
    theta = theta.copy()
    theta[:, 2] = (theta[:, 2] + math.pi) % (2 * math.pi) - math.pi
    return Trajectory(times, xyz, theta, vel, rate)


def _ground_attitude(world: World, xy: FloatArray, times: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A car following the terrain: heading kappa from the plan-view velocity, pitch phi and roll omega from
    the ground slope over 1 m along and across the heading (rad, world frame)."""
    vxy = np.gradient(xy, times, axis=0)
    kappa = np.arctan2(vxy[:, 1], vxy[:, 0])
    f = np.column_stack([np.cos(kappa), np.sin(kappa)])
    left = np.column_stack([-np.sin(kappa), np.cos(kappa)])
    phi = -np.arctan(world.ground_height(xy + 0.5 * f) - world.ground_height(xy - 0.5 * f))
    omega = np.arctan(world.ground_height(xy + 0.5 * left) - world.ground_height(xy - 0.5 * left))
    return omega, phi, kappa


def car_on_street(cfg: PlatformConfig, world: World, rng: np.random.Generator) -> Trajectory:
    times = epoch_times(cfg)
    tau = times - times[0]
    dt = 1.0 / cfg.rate_hz
    u = np.array(world.info["street_dir"])
    lv = np.array(world.info["street_left"])
    rel = _speed_shape(tau, cfg.speed_variation, rng)
    wig_phase = rng.uniform(0, 2 * math.pi)
    lat = cfg.lateral_offset_m + cfg.lateral_wiggle_m * np.sin(2 * math.pi * tau / 11.0 + wig_phase)
    ta, tb = cfg.bump_time_s
    in_bump = (tau >= ta) & (tau <= tb)
    phase = np.where(in_bump, (tau - ta) / (tb - ta), 0.0)
    bump_z = np.where(in_bump, cfg.bump_height_m * np.sin(math.pi * phase), 0.0)
    after = np.clip(tau - ta, 0, None)
    bump_pitch = np.where(tau >= ta, math.radians(cfg.bump_pitch_deg) * np.sin(2 * math.pi * after / (tb - ta))
                          * np.exp(-after / (tb - ta)), 0.0)
    scale = cfg.length_m / max(tau[-1], dt)
    for _ in range(4):  # fix the 3-D length by scaling the speed profile
        s = cfg.start_along_m + np.concatenate([[0.0], np.cumsum(0.5 * (rel[1:] + rel[:-1]) * dt)]) * scale
        xy = s[:, None] * u + lat[:, None] * lv
        z = world.ground_height(xy) + cfg.body_height_m + bump_z
        xyz = np.column_stack([xy, z])
        length = float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum())
        scale *= cfg.length_m / length
    omega, phi, kappa = _ground_attitude(world, xy, times)
    return _finish(times, xyz, np.column_stack([omega, phi + bump_pitch, kappa]))


def _rounded_rect(sigma: FloatArray, hx: float, hy: float, r: float) -> tuple[FloatArray, FloatArray]:
    """Point and unit tangent at arc length sigma on a CCW rounded rectangle (half sizes hx, hy, radius r),
    starting at the middle of the south side."""
    ax, ay = hx - r, hy - r
    segs = [2 * ax, math.pi * r / 2, 2 * ay, math.pi * r / 2, 2 * ax, math.pi * r / 2, 2 * ay, math.pi * r / 2]
    per = sum(segs)
    s = np.mod(sigma + ax, per)  # start at (0, -hy)
    pts = np.zeros((len(s), 2))
    tan = np.zeros((len(s), 2))
    edges = np.cumsum([0] + segs)
    corners = [(ax, -ay), (ax, ay), (-ax, ay), (-ax, -ay)]
    for k in range(8):
        m = (s >= edges[k]) & (s < edges[k + 1] + (1e-9 if k == 7 else 0))
        q = s[m] - edges[k]
        side = k // 2
        if k % 2 == 0:
            d = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]][side], float)
            start = np.array([(-ax, -hy), (hx, -ay), (ax, hy), (-hx, ay)][side])
            pts[m] = start + q[:, None] * d
            tan[m] = d
        else:
            c = np.array(corners[side])
            a0 = -math.pi / 2 + side * math.pi / 2
            a = a0 + q / r
            pts[m] = c + r * np.column_stack([np.cos(a), np.sin(a)])
            tan[m] = np.column_stack([-np.sin(a), np.cos(a)])
    return pts, tan


def drone_in_yard(cfg: PlatformConfig, world: World, rng: np.random.Generator) -> Trajectory:
    times = epoch_times(cfg)
    tau = times - times[0]
    dt = 1.0 / cfg.rate_hz
    X, Y = world.info["yard_size_m"]
    hx, hy = X / 2 - cfg.yard_inset_m, Y / 2 - cfg.yard_inset_m
    rel = _speed_shape(tau, cfg.speed_variation, rng)
    a_lo, a_hi = cfg.altitude_m
    p_alt, p_head, p_inset = rng.uniform(0, 2 * math.pi, 3)
    alt = 0.5 * (a_lo + a_hi) + 0.5 * (a_hi - a_lo) * np.sin(2 * math.pi * tau / 53.0 + p_alt)
    breathe = 1.0 + 0.12 * np.sin(2 * math.pi * tau / 71.0 + p_inset)   # loops of varying size
    scale = cfg.length_m / max(tau[-1], dt)
    for _ in range(5):
        sig = np.concatenate([[0.0], np.cumsum(0.5 * (rel[1:] + rel[:-1]) * dt)]) * scale
        xy, tan = _rounded_rect(sig, hx, hy, min(6.0, 0.45 * min(hx, hy)))
        xy = xy * breathe[:, None]
        z = world.ground_height(xy) + alt
        xyz = np.column_stack([xy, z])
        length = float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum())
        scale *= cfg.length_m / length
    track = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
    # smooth the track heading over ~2 s so the heading does not jump at the corners
    w = max(1, int(2.0 * cfg.rate_hz))
    kern = np.ones(w) / w
    track = np.convolve(np.pad(track, (w // 2, w - 1 - w // 2), mode="edge"), kern, mode="valid")
    kappa = track + math.radians(cfg.heading_amplitude_deg) * np.sin(2 * math.pi * tau / 29.0 + p_head)
    p_phi, p_om = rng.uniform(0, 2 * math.pi, 2)
    phi = math.radians(3.0) + math.radians(1.5) * np.sin(2 * math.pi * tau / 13.0 + p_phi)
    omega = math.radians(1.5) * np.sin(2 * math.pi * tau / 9.0 + p_om)
    return _finish(times, xyz, np.column_stack([omega, phi, kappa]))


def car_on_waypoints(cfg: PlatformConfig, world: World, waypoints_xy: FloatArray,
                     rng: np.random.Generator) -> Trajectory:
    """Car along a polyline of world-frame waypoints (N,2), corners rounded by resampling + smoothing."""
    times = epoch_times(cfg)
    tau = times - times[0]
    dt = 1.0 / cfg.rate_hz
    wp = np.asarray(waypoints_xy, float)
    seg = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    dense_s = np.arange(0.0, cum[-1], 0.25)
    dense = np.column_stack([np.interp(dense_s, cum, wp[:, 0]), np.interp(dense_s, cum, wp[:, 1])])
    k = 41
    pad = np.pad(dense, ((k // 2, k // 2), (0, 0)), mode="edge")
    dense = np.column_stack([np.convolve(pad[:, i], np.ones(k) / k, mode="valid") for i in range(2)])
    dcum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    rel = _speed_shape(tau, cfg.speed_variation, rng)
    scale = cfg.length_m / max(tau[-1], dt)
    for _ in range(4):
        s = np.concatenate([[0.0], np.cumsum(0.5 * (rel[1:] + rel[:-1]) * dt)]) * scale
        s = np.clip(s, 0, dcum[-1])
        xy = np.column_stack([np.interp(s, dcum, dense[:, 0]), np.interp(s, dcum, dense[:, 1])])
        z = world.ground_height(xy) + cfg.body_height_m
        xyz = np.column_stack([xy, z])
        length = float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum())
        scale *= cfg.length_m / length
    omega, phi, kappa = _ground_attitude(world, xy, times)
    return _finish(times, xyz, np.column_stack([omega, phi, kappa]))
