"""Benchmark the thesis filters' own cost (no real assignment) on a synthetic urban-canyon-sized run.

A street canyon (two long facades, a few transverse ones, ground), 2482 epochs at 100 Hz, ~350 assigned points
per epoch, constant-velocity truth, pose information each epoch; the assigner returns a precomputed assignment,
so the numbers are the IEKF/LKF per-epoch cost only (the real assigner's time comes on top).

Usage: .venv/bin/python tools/bench_iekf.py [--epochs 2482] [--points 350] [--constraint]
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from georef_fg.config import ConstraintConfig, EstimationConfig
from georef_fg.conventions import Pose, euler_to_matrix
from georef_fg.estimators.base import Assignment, Epoch, EstimationContext, InitialState, PoseObservation
from georef_fg.estimators.iekf import IEKF
from georef_fg.estimators.lkf import LKF

PLANES = {"west": (np.array([-1.0, 0, 0]), 5.0), "east": (np.array([1.0, 0, 0]), 6.0),
          "t1": (np.array([0, 1.0, 0]), 60.0), "ground": (np.array([0, 0, 1.0]), 0.0)}


class Precomputed:
    """Returns, per call, the assignment stored for the epoch (the truth's)."""

    def __init__(self, assignments, constraint=()):
        self.a = assignments
        self.k = 0

    def assign(self, points_b, pose, pose_cov):
        a = self.a[self.k]
        self.k += 1
        return a


def build(K: int, n: int, constraint: bool, seed: int = 1):
    rng = np.random.default_rng(seed)
    dt = 0.01
    v = np.array([0.0, 1.78, 0.0])
    t0, th0 = np.array([0.0, 0.0, 1.8]), np.radians([0.5, -0.3, 90.0])
    ids = tuple(PLANES)
    N = np.array([PLANES[i][0] for i in ids])
    D = np.array([PLANES[i][1] for i in ids])
    kinds = tuple("constraint" if (constraint and i == "west") else ("dtm" if i == "ground" else "model")
                  for i in ids)
    share = np.array([0.4, 0.4, 0.05, 0.15])
    eps, asg = [], []
    for k in range(K):
        t, th = t0 + k * dt * v, th0
        R = euler_to_matrix(th)
        j = rng.choice(len(ids), size=n, p=share)
        p = np.zeros((n, 3))
        y = t[1] + rng.uniform(-15, 15, n)
        z = rng.uniform(0.5, 10, n)
        x = rng.uniform(-4, 5, n)
        p[:, 0] = np.where(j == 0, -5.0, np.where(j == 1, 6.0, x))
        p[:, 1] = np.where(j == 2, 60.0, y)
        p[:, 2] = np.where(j == 3, 0.0, z)
        p += rng.normal(0, 0.05, (n, 1)) * N[j]
        pb = (p - t) @ R
        obs = PoseObservation(t + rng.normal(0, 1.0, 3), th + rng.normal(0, math.radians(5), 3), 1.0,
                              math.radians(5.0))
        eps.append(Epoch(k, k * dt, pb, np.zeros(n, dtype=int), obs))
        used, inv = np.unique(j, return_inverse=True)
        sig = np.where(j == 3, 0.3, 0.2)
        asg.append(Assignment(pb, N[j], D[j], sig, inv, tuple(ids[u] for u in used),
                              tuple(kinds[u] for u in used)))
    init = InitialState(Pose(t0, th0), v)
    return eps, asg, init, dt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--epochs", type=int, default=2482)
    ap.add_argument("--points", type=int, default=350)
    ap.add_argument("--constraint", action="store_true")
    a = ap.parse_args()
    eps, asg, init, dt = build(a.epochs, a.points, a.constraint)
    cc = ConstraintConfig(facades=("west",)) if a.constraint else ConstraintConfig()
    cfg = EstimationConfig(constraints=cc)
    duration = a.epochs * dt
    for est in (LKF(), IEKF()):
        ctx = EstimationContext(cfg, Precomputed(asg), init, dt)
        t0, c0 = time.perf_counter(), time.process_time()
        res = est.run(eps, ctx)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        print(f"{est.name}: {a.epochs} epochs, {a.points} pts/epoch: {wall:.3f} s wall, "
              f"{cpu:.3f} s cpu, {1e3 * wall / a.epochs:.3f} ms/epoch, realtime factor {duration / wall:.1f} "
              f"(cpu: {duration / cpu:.1f}), "
              f"mean iterations {res.iterations.mean():.2f}, "
              f"final |dt| {np.linalg.norm(res.positions[-1] - (init.pose.t + (a.epochs - 1) * dt * init.velocity_mps)):.4f} m")
        if a.constraint and est.name == "iekf":
            print("  constraint planes:", {k: np.round(v, 5).tolist() for k, v in
                                           res.diagnostics['constraint_planes'].items()})


if __name__ == "__main__":
    main()
