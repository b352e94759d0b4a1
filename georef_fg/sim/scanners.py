"""Laser scanners by ray casting (open3d RaycastingScene, float32, world = local ENU frame) against the TRUE mesh.

Scanner frames:
- Riegl VQ-250 (2-D profiler): rays in the scanner y-z plane, d_s = (0, cos a, sin a); the mirror axis is x_s.
  One profile of `points_per_profile` rays per scanner per epoch (100 profiles/s at the 100 Hz epoch rate);
  the start angle of each profile is random (uniform within one angular step) so profiles do not alias.
- Velodyne VLP-16: rotation axis z_s, azimuth a from x_s, d_s = (cos e cos a, cos e sin a, sin e) for the
  16 elevations e spread evenly over vertical_fov_deg, one 360 deg rotation per epoch (10 Hz).
Mount: p_b = R_bs p_s + t_bs with R_bs = R(boresight) (conventions.euler_to_matrix).

Error model: the beam leaves along the nominal direction perturbed by angle_noise (the recorded angle is
the nominal one), the recorded range is the true range + N(0, range_noise^2); returns beyond max_range or
below min_range (and rays into the sky: no hit) are lost.

Motion: every ray of an epoch is cast from the epoch's pose (no motion distortion within an epoch); the
GPS time of a point is its firing time within [t_k, t_k + 1/rate), for the record only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from georef_fg._o3d import o3d
from georef_fg.conventions import FloatArray, euler_to_matrix
from georef_fg.sim.config import ScannerConfig


@dataclass
class SimScanner:
    id: int
    cfg: ScannerConfig
    R_bs: FloatArray
    t_bs: FloatArray

    @staticmethod
    def from_config(sid: int, cfg: ScannerConfig) -> "SimScanner":
        return SimScanner(sid, cfg, euler_to_matrix(np.radians(cfg.boresight_deg)),
                          np.asarray(cfg.lever_arm_m, float))

    def nominal_rays(self, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        """(directions_s (N,3), firing fraction of the epoch interval (N,) in [0, 1))."""
        n = self.cfg.points_per_profile
        if self.cfg.type == "riegl_vq250":
            step = 2 * math.pi / n
            a = rng.uniform(0, step) + step * np.arange(n)
            d = np.column_stack([np.zeros(n), np.cos(a), np.sin(a)])
            return d, np.arange(n) / n
        lo, hi = (math.radians(v) for v in self.cfg.vertical_fov_deg)
        c = self.cfg.channels
        el = np.linspace(lo, hi, c) if c > 1 else np.array([0.5 * (lo + hi)])
        step = 2 * math.pi / n
        az = rng.uniform(0, step) + step * np.arange(n)
        A, E = np.meshgrid(az, el, indexing="ij")        # azimuth-major: firing order
        A, E = A.ravel(), E.ravel()
        d = np.column_stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)])
        frac = (np.arange(n * c) // c) / n
        return d, frac


class RayCaster:
    """A RaycastingScene over the true mesh (world frame, float32)."""

    def __init__(self, vertices: FloatArray, triangles: np.ndarray) -> None:
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                                 o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)))

    def cast(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        """(N,3), (N,3) unit -> (N,) hit distance (inf = no hit)."""
        rays = np.ascontiguousarray(np.hstack([origins, directions]), dtype=np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)
        return ans["t_hit"].numpy().astype(float)


def measure_epoch(caster: RayCaster, scanners: list[SimScanner], t: FloatArray, theta: FloatArray,
                  rng: np.random.Generator) -> list[tuple[FloatArray, FloatArray]]:
    """All scanners at one pose (t world, theta rad) -> per scanner (points_s (M,3), firing fraction (M,))."""
    R = euler_to_matrix(theta)
    origins, dirs, parts = [], [], []
    for sc in scanners:
        d_s, frac = sc.nominal_rays(rng)
        sig = math.radians(sc.cfg.angle_noise_deg)
        d_true = d_s + rng.normal(0.0, sig, d_s.shape) if sig > 0 else d_s
        d_true /= np.linalg.norm(d_true, axis=1, keepdims=True)
        o = t + R @ sc.t_bs
        origins.append(np.broadcast_to(o, d_s.shape))
        dirs.append(d_true @ (R @ sc.R_bs).T)
        parts.append((d_s, frac))
    r_all = caster.cast(np.concatenate(origins), np.concatenate(dirs))
    out = []
    k = 0
    for sc, (d_s, frac) in zip(scanners, parts):
        r = r_all[k:k + len(d_s)]
        k += len(d_s)
        ok = np.isfinite(r) & (r <= sc.cfg.max_range_m) & (r >= sc.cfg.min_range_m)
        rr = r[ok] + rng.normal(0.0, sc.cfg.range_noise_m, int(ok.sum()))
        out.append((d_s[ok] * rr[:, None], frac[ok]))
    return out
