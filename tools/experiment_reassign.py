#!/usr/bin/env python
"""Experiment (not the estimator): the IEKF with a second assignment pass per epoch, at the updated pose.

    .venv/bin/python tools/experiment_reassign.py DATASET_DIR [plain|reassign]

plain: the IEKF as it is (assignment with the predicted pose and its covariance P^-).
reassign: per epoch, the normal step (predict, assign with x^-, P^-, update), then the epoch is redone from the
same prediction with the assignment made at the updated pose and its posterior covariance P+. With the courtyard's
Sigma_ww (0.3 m / 0.3 deg per epoch, Table 5.2) the predicted pose is always >= 0.3 m uncertain, so the gates
(3 sigma_pose, capped at max_gate_m = 1 m) admit clutter up to ~1 m above the DTM and in front of the walls; at
P+ they are ~0.5 m (DTM) / ~0.2 m (facades). Prints the RMSE against the simulated truth (body origin, local ENU),
the largest errors, the run time and the median standard deviations. The patch is applied by wrapping
georef_fg.estimators.iekf._Run.step (nothing in the package is changed).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from georef_fg.config import load_estimation_config  # noqa: E402
from georef_fg.conventions import Pose  # noqa: E402
from georef_fg.estimators import iekf as I  # noqa: E402
from georef_fg.io.dataset import load_dataset  # noqa: E402
from georef_fg.pipeline import epoch_interval, get_assigner, make_context, prepare_epochs  # noqa: E402

_step = I._Run.step


def _step_reassign(self, ep):
    x0, P0, tp0 = self.x.copy(), self.P.copy(), self.t_prev
    _step(self, ep)
    lay = self.layout
    post = Pose(self.x[lay.pos].copy(), self.x[lay.rot].copy())
    C_post = self.P[lay.pose, lay.pose].copy()
    inner = self.ctx.assigner

    class AtPosterior:
        def assign(self_, points_b, pose, cov):
            return inner.assign(points_b, post, C_post)

        def __getattr__(self_, name):
            return getattr(inner, name)

    self.x, self.P, self.t_prev = x0, P0, tp0
    self.ctx = type(self.ctx)(**{**self.ctx.__dict__, "assigner": AtPosterior()})
    try:
        return _step(self, ep)
    finally:
        self.ctx = type(self.ctx)(**{**self.ctx.__dict__, "assigner": inner})


def main() -> None:
    ds = load_dataset(sys.argv[1])
    mode = sys.argv[2] if len(sys.argv) > 2 else "reassign"
    cfg = load_estimation_config(ds.estimation_config_path)
    epochs = prepare_epochs(ds, cfg, None)
    ctx = make_context(ds, cfg, get_assigner(ds, cfg), epoch_interval(ds, epochs))
    I._Run.step = _step_reassign if mode == "reassign" else _step
    t0 = time.perf_counter()
    res = I.IEKF().run(epochs, ctx)
    wall = time.perf_counter() - t0
    tt = np.array([np.interp(res.times_s, ds.truth.times_s, ds.truth.t[:, i]) for i in range(3)]).T
    e = res.positions - tt
    s = np.sqrt(np.diagonal(res.covariances, axis1=1, axis2=2))
    print(f"{mode}: RMSE vs truth e/n/u {np.round(100 * np.sqrt((e ** 2).mean(0)), 2)} cm, 3-D "
          f"{100 * np.sqrt((e ** 2).sum(1).mean()):.2f} cm; max |e| {np.round(100 * np.abs(e).max(0), 1)} cm; "
          f"{wall:.1f} s")
    print(f"  median sigma e/n/u {np.round(1000 * np.median(s[:, :3], 0), 2)} mm, omega/phi/kappa "
          f"{np.round(np.degrees(np.median(s[:, 3:], 0)), 4)} deg")


if __name__ == "__main__":
    main()
