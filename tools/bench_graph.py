"""Benchmark of the graph estimators on a synthetic urban-canyon-sized problem (no I/O, exact fake assignment).

Street along x, walls y = +-8 m split into facades of 5 m, ground cells of 1 m as DTM planes; 100 Hz,
Table 5.2 canyon sigmas, artificial-pose-like pose information. Prints ms/epoch and the realtime factor of the
graph part (the assignment here is a dictionary lookup; the real assigner's time adds to it).

    .venv/bin/python tools/bench_graph.py --epochs 2482 --estimators isam2,smoother,fixed-lag [--robust huber]
"""
from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np

from georef_fg.config import EstimationConfig, GraphConfig, deg
from georef_fg.conventions import Pose, euler_to_matrix
from georef_fg.estimators.base import Assignment, Epoch, EstimationContext, InitialState, PoseObservation
from georef_fg.estimators.registry import get_estimator


class LookupAssigner:
    def __init__(self) -> None:
        self.table: dict[int, Assignment] = {}

    def assign(self, points_b, pose, pose_cov) -> Assignment:
        return self.table[id(points_b)]


def canyon(K: int, rate_hz: float = 100.0, n_facades: int = 15, pts_facade: int = 15, n_cells: int = 10,
           pts_cell: int = 10, seed: int = 1):
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    v = np.array([1.8, 0.0, 0.0])
    t0, th0 = np.array([0.0, 0.0, 1.5]), np.array([0.0, 0.0, 0.0])
    asg_tab = LookupAssigner()
    epochs = []
    for k in range(K):
        t = t0 + k * dt * v
        th = th0 + np.array([0.002 * np.sin(0.5 * k * dt), 0.001 * np.cos(0.3 * k * dt), 0.01 * np.sin(0.1 * k * dt)])
        R = euler_to_matrix(th)
        P, N, D, S, I, ids, kinds = [], [], [], [], [], [], []
        for j in range(n_facades):
            side = 1.0 if j % 2 else -1.0
            x0 = t[0] + 5.0 * (j // 2 - n_facades // 4)
            n = np.array([0.0, -side, 0.0])
            p = np.column_stack([rng.uniform(x0, x0 + 5, pts_facade), np.full(pts_facade, 8.0 * side),
                                 rng.uniform(0.5, 10, pts_facade)])
            p[:, 1] += rng.normal(0, 0.05, pts_facade)
            P.append(p); N.append(np.tile(n, (pts_facade, 1))); D.append(np.full(pts_facade, -8.0))   # n.p = -8
            S.append(np.full(pts_facade, 0.2)); I.append(np.full(pts_facade, j)); ids.append(f"f{j + 2 * int(t[0] // 5)}"); kinds.append("model")
        for c in range(n_cells):
            cx, cy = np.floor(t[0]) + c - n_cells // 2, rng.integers(-5, 5)
            p = np.column_stack([rng.uniform(cx, cx + 1, pts_cell), rng.uniform(cy, cy + 1, pts_cell),
                                 rng.normal(0, 0.05, pts_cell)])
            P.append(p); N.append(np.tile([0.0, 0.0, 1.0], (pts_cell, 1))); D.append(np.zeros(pts_cell))
            S.append(np.full(pts_cell, 0.3)); I.append(np.full(pts_cell, n_facades + c)); ids.append(f"dtm:{c}"); kinds.append("dtm")
        Pw = np.vstack(P)
        N = np.vstack(N)
        D = np.concatenate(D)
        pb = (Pw - t) @ R
        asg = Assignment(pb, N, D, np.concatenate(S), np.concatenate(I), tuple(ids), tuple(kinds))
        po = PoseObservation(t + rng.normal(0, 1.0, 3), th + rng.normal(0, deg(5.0), 3), 1.0, deg(5.0))
        ep = Epoch(k, k * dt, pb, np.zeros(len(pb), dtype=int), po)
        asg_tab.table[id(pb)] = asg
        epochs.append(ep)
    init = InitialState(Pose(t0, th0), v, np.zeros(3))
    return epochs, asg_tab, init, dt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--epochs", type=int, default=2482)
    ap.add_argument("--estimators", default="isam2")
    ap.add_argument("--robust", default="none")
    ap.add_argument("--relin", type=float, default=0.01)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    epochs, assigner, init, dt = canyon(a.epochs)
    cfg = EstimationConfig(graph=GraphConfig(robust_kernel=a.robust, relinearize_threshold=a.relin))
    ctx = EstimationContext(cfg, assigner, init, dt)
    duration = a.epochs * dt
    out = {}
    for name in a.estimators.split(","):
        est = get_estimator(name)
        t = time.perf_counter()
        res = est.run(epochs, ctx)
        wall = time.perf_counter() - t
        extra = float(res.diagnostics.get("smoothing_s", 0.0))
        out[name] = {"epochs": res.epochs, "wall_s": wall, "runtime_s": res.runtime_s, "smoothing_s": extra, "ms_per_epoch": 1e3 * wall / a.epochs,
                     "realtime_factor": duration / wall, "mean_iterations": float(np.mean(res.iterations)),
                     "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                     "complete": res.complete}
        print(f"{name:10s} {res.epochs} epochs  {wall:7.2f} s  {1e3 * wall / a.epochs:6.3f} ms/epoch  "
              f"realtime x{duration / wall:6.1f}  iterations {np.mean(res.iterations):.2f}  "
              f"maxRSS {out[name]['max_rss_mb']:.0f} MB | runtime_s {res.runtime_s:.2f} "
              f"({1e3 * res.runtime_s / a.epochs:.3f} ms/epoch, x{duration / res.runtime_s:.1f}) + smoothed {extra:.2f} s")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
