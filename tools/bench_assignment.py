"""Benchmark of voxel subsampling and PlaneAssigner on a synthetic courtyard epoch (no simulator needed).

A ring of 12 box buildings (48 walls) around an 82 m x 30 m courtyard, a flat 1 m DTM, parked "cars" that
the model lacks; a VLP-16-like scan (16 lines, +-15 deg, 0.2 deg azimuth steps -> 28 800 rays) from a UAV
8 m above the courtyard, tilted 30 deg down, ray-cast with open3d, 2 cm range noise; voxel-subsampled
(25 cm) and, like Table 5.1's ~5000 subsampled points, cut to --points at random (seeded).
Prints a table and writes JSON (--json).

    .venv/bin/python tools/bench_assignment.py [--repeat 50] [--points 5000] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from georef_fg._o3d import o3d
from georef_fg.config import AssignmentConfig, MeasurementNoise
from georef_fg.conventions import Pose
from georef_fg.objectspace.assignment import PlaneAssigner
from georef_fg.objectspace.building import build_model, facade_from_rings
from georef_fg.objectspace.dtm import DTM
from georef_fg.objectspace.subsample import voxel_subsample


def box(x0, y0, x1, y1, h, bid):
    c = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    out = []
    for i in range(4):
        (ax, ay), (bx, by) = c[i], c[(i + 1) % 4]
        out.append(facade_from_rings(f"{bid}_w{i}", "wall", bid, [(ax, ay, 0), (bx, by, 0), (bx, by, h), (ax, ay, h)]))
    out.append(facade_from_rings(f"{bid}_r", "roof", bid, [(x, y, h) for x, y in c]))
    return out


def scene(rng):
    facades = []
    k = 0
    for x0 in (-40.0, -20.0, 0.0, 20.0):          # north and south rows
        for y0, y1 in ((-35.0, -15.0), (15.0, 35.0)):
            facades += box(x0 + 0.5, y0, x0 + 19.5, y1, rng.uniform(9, 16), f"b{k}"); k += 1
    for y0 in (-14.0, 0.5):                           # west and east blocks
        for x0, x1 in ((-60.0, -41.0), (41.0, 60.0)):
            facades += box(x0, y0, x1, y0 + 13.5, rng.uniform(9, 16), f"b{k}"); k += 1
    model = build_model(facades)
    dtm = DTM.from_function(lambda X, Y: 0.0 * X, (-80.0, 80.0), (-60.0, 60.0), 1.0)
    cars = [box(x, y, x + 4.5, y + 1.8, 1.5, f"car{i}") for i, (x, y) in
            enumerate(rng.uniform([-30, -12], [30, 10], (8, 2)))]
    return model, dtm, [f for c in cars for f in c]


def scan(model, dtm, clutter, pose, rng):
    """VLP-16-like rays from the pose; returns body-frame points (N,3)."""
    V, T, _ = model.mesh()
    cm = build_model(clutter)
    Vc, Tc, _ = cm.mesh()
    Vd, Td = dtm.mesh()
    rs = o3d.t.geometry.RaycastingScene()
    for v, t in ((V, T), (Vc, Tc), (Vd, Td)):
        rs.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(t.astype(np.uint32)))
    el = np.radians(np.linspace(-15, 15, 16))
    az = np.radians(np.arange(0, 360, 0.2))
    E, A = np.meshgrid(el, az)
    d_s = np.column_stack([np.cos(E.ravel()) * np.cos(A.ravel()), np.cos(E.ravel()) * np.sin(A.ravel()),
                           np.sin(E.ravel())])
    # scanner tilted 30 deg about y (forward-down): walls all around, ground and roofs in front
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    Rbs = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    d_w = d_s @ (pose.R @ Rbs).T
    rays = np.hstack([np.tile(pose.t, (len(d_w), 1)), d_w]).astype(np.float32)
    hit = rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float)
    ok = np.isfinite(hit) & (hit < 100.0)
    r = hit[ok] + rng.normal(0, 0.02, ok.sum())
    pw = pose.t + d_w[ok] * r[:, None]
    return (pw - pose.t) @ pose.R


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=50)
    ap.add_argument("--points", type=int, default=5000, help="subsampled points per epoch (0: all)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rng = np.random.default_rng(42)
    model, dtm, clutter = scene(rng)
    pose = Pose(np.array([0.0, 0.0, 8.0]), np.array([0.02, -0.03, 0.4]))
    raw = scan(model, dtm, clutter, pose, rng)
    cov = np.diag([0.02**2] * 3 + [np.radians(0.05) ** 2] * 3)   # a predicted (filter) covariance
    noise = MeasurementNoise(sigma_ls_model_m=0.017, sigma_ls_dtm_m=0.17)
    asg = PlaneAssigner(model, dtm, AssignmentConfig(), noise)

    def timed(f):
        """(median wall ms, p90 wall ms, median CPU ms of this process: less sensitive to a shared machine)."""
        f()
        ts, cs = [], []
        for _ in range(args.repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            f()
            ts.append(time.perf_counter() - t0); cs.append(time.process_time() - c0)
        return 1e3 * float(np.median(ts)), 1e3 * float(np.percentile(ts, 90)), 1e3 * float(np.median(cs))

    idx = voxel_subsample(raw, 0.25)
    if 0 < args.points < len(idx):
        idx = np.sort(rng.choice(idx, args.points, replace=False))
    pts = raw[idx]
    pw = pose.transform(pts)
    res = {
        "raw_points": int(len(raw)), "voxels": int(len(voxel_subsample(raw, 0.25))), "points": int(len(pts)),
        "subsample_ms": timed(lambda: voxel_subsample(raw, 0.25)),
        "closest_facade_ms": timed(lambda: model.closest_facade(pw, kinds=("wall",))),
        "assign_ms": timed(lambda: asg.assign(pts, pose, cov)),
    }
    a = asg.assign(pts, pose, cov)
    res["assigned_points"] = a.n_points
    res["assigned_planes"] = a.n_planes
    res["assigned_model_planes"] = sum(k == "model" for k in a.plane_kind)
    res["stats"] = asg.last_stats.__dict__
    print(f"raw points {res['raw_points']}, voxels {res['voxels']}, used {res['points']}, assigned {a.n_points} "
          f"to {a.n_planes} planes ({res['assigned_model_planes']} facades)")
    for k in ("subsample_ms", "closest_facade_ms", "assign_ms"):
        print(f"{k:20s} median {res[k][0]:7.2f} ms   p90 {res[k][1]:7.2f} ms   CPU median {res[k][2]:7.2f} ms")
    print("assign without the closest-facade query: "
          f"~{res['assign_ms'][0] - res['closest_facade_ms'][0]:.2f} ms")
    print("stats:", res["stats"])
    print("load average:", " ".join(f"{x:.2f}" for x in os.getloadavg()))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
