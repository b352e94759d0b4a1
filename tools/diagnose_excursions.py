#!/usr/bin/env python
"""Why does the IEKF leave the truth? Leave-one-plane-out analysis of the recorded assignments (simulated data).

    .venv/bin/python tools/diagnose_excursions.py DATASET_DIR [--config RUN.toml] [--threshold-cm 10]
                                                 [--max-gate M] [--epochs-per-span 4]

Runs the IEKF on the dataset (its estimation config, or --config; --max-gate overrides assignment.max_gate_m),
recording each epoch's assignment (made with the predicted pose, as the filter does). For the first epochs of
every span in which the 3-D error against the simulated truth exceeds the threshold it solves the one-epoch
least-squares pose correction FROM THE TRUE POSE with all assigned points (dx_all: where this epoch's
assignment pulls a perfect estimate) and again without each plane in turn; the planes whose removal changes
dx_all most are listed with their point count and median signed distance at the true pose (a plane whose points
sit tens of cm off at the truth is a wrong assignment: clutter or a surface the model lacks). docs/decisions.md
#18 (the courtyard's balcony sides next to short transverse walls) came from this.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from georef_fg.config import load_estimation_config  # noqa: E402
from georef_fg.conventions import Pose  # noqa: E402
from georef_fg.estimators.iekf import IEKF  # noqa: E402
from georef_fg.io.dataset import load_dataset  # noqa: E402
from georef_fg.objectspace.assignment import pose_normal_jacobian  # noqa: E402
from georef_fg.pipeline import epoch_interval, get_assigner, make_context, prepare_epochs  # noqa: E402


class Recorder:
    """Wraps the assigner: keeps the first assignment of every call sequence (keyed by the call count)."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []

    def assign(self, points_b, pose, cov):
        a = self.inner.assign(points_b, pose, cov)
        self.calls.append(a)
        return a

    def __getattr__(self, name):
        return getattr(self.inner, name)


def correction(a, tp: Pose, keep: np.ndarray) -> np.ndarray:
    """(6,) least-squares pose correction from tp with the kept points (weights 1/sigma^2)."""
    A = pose_normal_jacobian(a.points_b[keep], tp, a.normals[keep])
    r = np.einsum("ij,ij->i", a.points_b[keep] @ tp.R.T + tp.t, a.normals[keep]) - a.offsets[keep]
    w = 1.0 / a.sigma_m[keep] ** 2
    return -np.linalg.lstsq(A.T @ (A * w[:, None]), A.T @ (w * r), rcond=None)[0]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--config", default=None)
    ap.add_argument("--threshold-cm", type=float, default=10.0)
    ap.add_argument("--max-gate", type=float, default=None)
    ap.add_argument("--epochs-per-span", type=int, default=4)
    args = ap.parse_args()
    ds = load_dataset(args.dataset)
    cfg = load_estimation_config(args.config or ds.estimation_config_path)
    if args.max_gate is not None:
        cfg = cfg.model_copy(update={"assignment": cfg.assignment.model_copy(update={"max_gate_m": args.max_gate})})
    epochs = prepare_epochs(ds, cfg, None)
    rec = Recorder(get_assigner(ds, cfg))
    ctx = make_context(ds, cfg, rec, epoch_interval(ds, epochs))
    res = IEKF(kernels=True).run(epochs, ctx)
    if len(rec.calls) != len(epochs):
        sys.exit(f"expected one assignment per epoch, got {len(rec.calls)} for {len(epochs)} epochs")
    tr = ds.truth
    tt = np.column_stack([np.interp(res.times_s, tr.times_s, tr.t[:, i]) for i in range(3)])
    th = np.column_stack([np.interp(res.times_s, tr.times_s, np.unwrap(tr.theta[:, i])) for i in range(3)])
    e = res.positions - tt
    r = np.sqrt((e ** 2).sum(axis=1))
    print(f"IEKF RMSE against the truth e/n/u {np.round(100 * np.sqrt((e ** 2).mean(0)), 2)} cm, "
          f"3-D {100 * np.sqrt((r ** 2).mean()):.2f} cm, max {100 * r.max():.1f} cm at epoch {int(r.argmax())}")
    big = np.flatnonzero(r > args.threshold_cm / 100)
    if not big.size:
        return
    starts = big[np.r_[True, np.diff(big) > 1]]
    ends = big[np.r_[np.diff(big) > 1, True]]
    print(f"spans above {args.threshold_cm} cm: {[(int(a), int(b)) for a, b in zip(starts, ends)]}")
    for s0, s1 in zip(starts, ends):
        for k in range(max(int(s0) - 1, 0), min(int(s0) - 1 + args.epochs_per_span, int(s1) + 1)):
            a = rec.calls[k]
            if a.n_points < 6:
                continue
            tp = Pose(tt[k], th[k])
            s = np.einsum("ij,ij->i", a.points_b @ tp.R.T + tp.t, a.normals) - a.offsets
            d0 = correction(a, tp, np.ones(a.n_points, dtype=bool))
            infl = []
            for i, pid in enumerate(a.plane_ids):
                m = a.plane_index == i
                infl.append((float(np.linalg.norm((d0 - correction(a, tp, ~m))[:3])), pid, int(m.sum()),
                             float(np.median(s[m]))))
            infl.sort(reverse=True)
            top = ", ".join(f"{p} ({n} pts, median {100 * md:+.0f} cm) {100 * v:.1f} cm" for v, p, n, md in infl[:3])
            print(f"epoch {k}: error {np.round(100 * e[k], 1)} cm; dx_all {np.round(100 * d0[:3], 1)} cm; "
                  f"most influential: {top}")


if __name__ == "__main__":
    main()
