"""Time the IEKF (and LKF) on a simulated dataset directory, split into assignment and filter time.

Usage: .venv/bin/python tools/bench_iekf_dataset.py DATASET_DIR [--epochs N]
Prints wall and CPU time, realtime factor (data duration / wall incl. assignment), RMSE against the truth.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from georef_fg.config import load_estimation_config
from georef_fg.estimators.iekf import IEKF
from georef_fg.estimators.lkf import LKF
from georef_fg.io.dataset import load_dataset
from georef_fg.pipeline import get_assigner, make_context, prepare_epochs, epoch_interval


class TimedAssigner:
    def __init__(self, inner):
        self.inner, self.seconds = inner, 0.0

    def assign(self, points_b, pose, pose_cov):
        t = time.perf_counter()
        out = self.inner.assign(points_b, pose, pose_cov)
        self.seconds += time.perf_counter() - t
        return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--epochs", type=int, default=None)
    a = ap.parse_args()
    ds = load_dataset(a.dataset, epochs=a.epochs)
    cfg = load_estimation_config(ds.estimation_config_path)
    t0 = time.perf_counter()
    epochs = prepare_epochs(ds, cfg, a.epochs)
    print(f"prepare_epochs: {len(epochs)} epochs in {time.perf_counter() - t0:.2f} s")
    dt = epoch_interval(ds, epochs)
    duration = len(epochs) * dt
    inner = get_assigner(ds, cfg)
    inner.assign(epochs[0].points_b, ds.initial_pose, np.eye(6) * 0.25)    # warm-up (open3d import, index)
    for est in (LKF(), IEKF()):
        asg = TimedAssigner(inner)
        ctx = make_context(ds, cfg, asg, dt)
        w0, c0 = time.perf_counter(), time.process_time()
        res = est.run(epochs, ctx)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        msg = (f"{est.name}: wall {wall:.2f} s (realtime x{duration / wall:.1f}), cpu {cpu:.2f} s, "
               f"assign {asg.seconds:.2f} s, filter {wall - asg.seconds:.2f} s "
               f"({1e3 * (wall - asg.seconds) / len(epochs):.3f} ms/epoch)")
        if ds.truth is not None:
            K = res.epochs
            tt = np.array([np.interp(res.times_s, ds.truth.times_s, ds.truth.t[:, i]) for i in range(3)]).T
            rmse = np.sqrt(np.mean((res.positions - tt) ** 2, axis=0))
            msg += f"; RMSE vs truth e/n/u {rmse[0]:.4f} {rmse[1]:.4f} {rmse[2]:.4f} m"
        if est.name == "iekf":
            msg += (f"; median points {np.median(res.n_points):.0f}, planes {np.median(res.n_planes):.0f}, "
                    f"iterations mean {res.iterations.mean():.2f}")
        print(msg)


if __name__ == "__main__":
    main()
