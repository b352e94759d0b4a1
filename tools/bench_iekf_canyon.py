"""IEKF/LKF on a synthetic street canyon with the real PlaneAssigner: accuracy and speed incl. assignment.

Scene: a 120 m street along north, house facades on both sides (x = -5 m west, x = +6 m east, 10 m wide
houses, 12 m high), a few transverse facades, a flat 1 m DTM; the car drives north at 1.78 m/s at 100 Hz
(2482 epochs = 24.8 s), constant velocity; per epoch ~N points sampled on the facades/ground within 20 m,
plus 10 % clutter, noise 1 cm; artificial pose information (thesis Eq. 5.21/5.22: 1 m / 5 deg, 85 % at 3 m).
Not the simulator (H3): a stand-in to measure the filters with the real assignment before datasets exist.

Usage: .venv/bin/python tools/bench_iekf_canyon.py [--epochs 2482] [--points 600] [--seed 1] [--constraint]
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from georef_fg.config import ConstraintConfig, EstimationConfig, MeasurementNoise
from georef_fg.conventions import Plane, Pose, euler_to_matrix
from georef_fg.estimators.base import Epoch, EstimationContext, InitialState, PoseObservation
from georef_fg.estimators.iekf import IEKF
from georef_fg.estimators.lkf import LKF
from georef_fg.objectspace.assignment import PlaneAssigner
from georef_fg.objectspace.building import BuildingModel
from georef_fg.objectspace.dtm import DTM
from georef_fg.objectspace.planes import Facade

H = 12.0


class TimedAssigner:
    """Wraps an Assigner and accumulates the wall time spent in assign()."""

    def __init__(self, inner):
        self.inner, self.seconds, self.calls = inner, 0.0, 0

    def assign(self, points_b, pose, pose_cov):
        t = time.perf_counter()
        out = self.inner.assign(points_b, pose, pose_cov)
        self.seconds += time.perf_counter() - t
        self.calls += 1
        return out


def _wall(fid: str, p0, p1, n) -> Facade:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    poly = np.array([[*p0, 0.0], [*p1, 0.0], [*p1, H], [*p0, H]])
    pl = Plane(np.asarray(n, float), float(np.asarray(n, float) @ poly[0]))
    return Facade(fid, "wall", fid.split("_")[0], poly, pl, float(np.linalg.norm(p1 - p0) * H), 0.0)


def build_scene():
    fac = []
    for i in range(12):
        y0, y1 = -10 + 10 * i, 0 + 10 * i
        fac.append(_wall(f"W{i}_street", (-5.0, y0), (-5.0, y1), (1, 0, 0)))
        xe = 6.0 + (0.6 if i % 3 == 1 else 0.0)           # jutties on the east side
        fac.append(_wall(f"E{i}_street", (xe, y0), (xe, y1), (-1, 0, 0)))
        if i % 3 == 1:
            fac.append(_wall(f"E{i}_edgeS", (6.0, y0), (xe, y0), (0, -1, 0)))
            fac.append(_wall(f"E{i}_edgeN", (6.0, y1), (xe, y1), (0, 1, 0)))
    model = BuildingModel(fac)
    dtm = DTM(-20.0, -20.0, 1.0, np.zeros((161, 41)))
    return model, dtm


def sample_points(model: BuildingModel, y_car: float, n: int, rng):
    """World points: facades within +-20 m of the car, ground within the street, clutter."""
    near = [f for f in model.facades if abs(f.polygon[:, 1].mean() - y_car) < 25]
    areas = np.array([f.area_m2 for f in near])
    n_g, n_c = int(0.3 * n), int(0.1 * n)
    n_f = n - n_g - n_c
    j = rng.choice(len(near), size=n_f, p=areas / areas.sum())
    u, v = rng.uniform(0, 1, n_f), rng.uniform(0.3, 1.0, n_f)
    P = np.empty((n_f, 3))
    for k, f in enumerate(near):
        s = j == k
        a, b = f.polygon[0], f.polygon[1]
        P[s] = a + u[s, None] * (b - a)
        P[s, 2] = v[s] * H
        P[s] += 0.01 * rng.normal(size=(s.sum(), 1)) * f.plane.n
    G = np.column_stack([rng.uniform(-4.5, 5.5, n_g), y_car + rng.uniform(-15, 15, n_g),
                         0.01 * rng.normal(size=n_g)])
    C = np.column_stack([rng.uniform(-4, 5, n_c), y_car + rng.uniform(-15, 15, n_c), rng.uniform(0.3, 1.8, n_c)])
    return np.concatenate([P, G, C])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--epochs", type=int, default=2482)
    ap.add_argument("--points", type=int, default=600)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--constraint", action="store_true", help="W0/W1 street facades as constraint facades")
    a = ap.parse_args()
    rng = np.random.default_rng(a.seed)
    model, dtm = build_scene()
    dt = 0.01
    v = np.array([0.0, 1.78, 0.0])
    t0, th0 = np.array([0.3, 0.0, 1.9]), np.radians([0.4, -0.6, 90.0])
    eps, truth = [], []
    for k in range(a.epochs):
        t = t0 + k * dt * v
        R = euler_to_matrix(th0)
        pw = sample_points(model, t[1], a.points, rng)
        pb = (pw - t) @ R
        sp = 3.0 if rng.uniform() < 0.85 else 1.0
        obs = PoseObservation(t + rng.normal(0, sp, 3), th0 + rng.normal(0, math.radians(5.0), 3), 1.0,
                              math.radians(5.0))
        eps.append(Epoch(k, k * dt, pb, np.zeros(len(pb), dtype=int), obs))
        truth.append(t)
    truth = np.array(truth)
    cons = ConstraintConfig(facades=("W0_street", "W1_street")) if a.constraint else ConstraintConfig()
    cfg = EstimationConfig(constraints=cons)
    noise = MeasurementNoise()
    init = InitialState(Pose(t0, th0), v)
    duration = a.epochs * dt
    for est in (LKF(), IEKF()):
        asg = TimedAssigner(PlaneAssigner(model, dtm, cfg.assignment, noise, constraint_facades=cons.facades))
        asg.inner.assign(eps[0].points_b, init.pose, np.eye(6) * 0.25)    # warm-up: open3d import, mesh index
        ctx = EstimationContext(cfg, asg, init, dt, model)
        w0, c0 = time.perf_counter(), time.process_time()
        res = est.run(eps, ctx)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        err = res.positions - truth
        rmse = np.sqrt(np.mean(err**2, axis=0))
        print(f"{est.name}: {a.epochs} epochs: wall {wall:.2f} s (realtime x{duration / wall:.1f}), cpu {cpu:.2f} s "
              f"(x{duration / cpu:.1f}); RMSE e/n/u = {rmse[0]:.4f} / {rmse[1]:.4f} / {rmse[2]:.4f} m; "
              f"median points {np.median(res.n_points):.0f}, planes {np.median(res.n_planes):.0f}, "
              f"iterations mean {res.iterations.mean():.2f} max {res.iterations.max()}; of the wall time "
              f"{asg.seconds:.2f} s in assign() ({asg.calls} calls), {wall - asg.seconds:.2f} s filter")
        if est.name == "iekf":
            s = res.sigmas()
            print(f"  iekf median sigma e/n/u {np.median(s[:, 0]):.4f} {np.median(s[:, 1]):.4f} "
                  f"{np.median(s[:, 2]):.4f} m; distinct planes {len(frozenset().union(*res.assigned_plane_ids))}")
            if a.constraint:
                for pid, nd in res.diagnostics["constraint_planes"].items():
                    true = model.facade(pid).plane
                    ang = math.degrees(math.acos(min(1.0, abs(float(np.dot(nd[:3], true.n))))))
                    print(f"  constraint {pid}: n={np.round(nd[:3], 6)}, d={nd[3]:.4f} (true {true.d:.4f}), "
                          f"angle {ang:.4f} deg, active epochs {int(res.diagnostics['constraint_active'].sum())}")


if __name__ == "__main__":
    main()
