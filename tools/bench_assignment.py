"""Benchmark of voxel subsampling and PlaneAssigner on a synthetic courtyard epoch (no simulator needed).

A ring of 12 box buildings (48 walls) around an 82 m x 30 m courtyard, a flat 1 m DTM, parked "cars" that
the model lacks; a VLP-16-like scan (16 lines, +-15 deg, 0.2 deg azimuth steps -> 28 800 rays) from a UAV
8 m above the courtyard, tilted 30 deg down, ray-cast with open3d, 2 cm range noise; voxel-subsampled
(25 cm) and, like Table 5.1's ~5000 subsampled points, cut to --points at random (seeded).
With --dataset DIR (e.g. a simulated urban canyon) it also times the epochs of that dataset
(body-frame epochs from `pipeline.prepare_epochs`, the truth pose perturbed by the given prediction sigmas).
Both scenes are run with the open3d reference path (`nearest="open3d"`, the path before the grid index) and
the grid path (default), interleaved in the same process, and the assignments are checked to be identical.
Prints a table and writes JSON (--json).

    .venv/bin/python tools/bench_assignment.py [--repeat 20] [--points 5000] [--dataset DIR --epochs 200]
        [--baseline OLD_assignment.py] [--json out.json]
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


def _same(a, b) -> bool:
    return (np.array_equal(a.points_b, b.points_b) and np.array_equal(a.plane_index, b.plane_index)
            and np.array_equal(a.normals, b.normals) and a.plane_ids == b.plane_ids
            and a.plane_kind == b.plane_kind and a.n_rejected == b.n_rejected)


_BASELINE = None


def _load_baseline(path):
    """An older assignment.py (e.g. `git show REV:georef_fg/objectspace/assignment.py > old.py`) as a module."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("assignment_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["assignment_baseline"] = mod
    spec.loader.exec_module(mod)
    return mod


def _compare(name, make, cases, repeat):
    """Construct the assigners (timed), check equal results on all cases, time them interleaved.
    make(mode) -> assigner for mode "open3d" / "grid"; with --baseline also the old module's assigner."""
    out = {"cases": len(cases), "median_points": float(np.median([len(c[0]) for c in cases]))}
    asg = {}
    modes = (("baseline",) if _BASELINE is not None else ()) + ("open3d", "grid")
    for mode in modes:
        t0 = time.perf_counter()
        asg[mode] = make(mode)
        if mode == "baseline":
            asg[mode].assign(*cases[0])       # its first call imports open3d and builds the BVH
        out[f"construct_{mode}_s"] = time.perf_counter() - t0
    out["identical"] = all(all(_same(asg["grid"].assign(*c), asg[m].assign(*c)) for m in modes if m != "grid")
                           for c in cases)
    per = {m: [] for m in asg}
    cpu = {m: [] for m in asg}
    for _ in range(repeat):
        for mode, a in asg.items():
            t0, c0 = time.perf_counter(), time.process_time()
            for c in cases:
                a.assign(*c)
            per[mode].append(1e3 * (time.perf_counter() - t0) / len(cases))
            cpu[mode].append(1e3 * (time.process_time() - c0) / len(cases))
    for mode in asg:
        out[f"{mode}_ms_per_call"] = {"median": float(np.median(per[mode])), "min": float(np.min(per[mode])),
                                      "cpu_median": float(np.median(cpu[mode]))}
    ref = "baseline" if "baseline" in asg else "open3d"
    out["reference"] = ref
    out["speedup_median"] = out[f"{ref}_ms_per_call"]["median"] / out["grid_ms_per_call"]["median"]
    out["speedup_min"] = out[f"{ref}_ms_per_call"]["min"] / out["grid_ms_per_call"]["min"]
    g = asg["grid"]._grid
    if g is not None:
        nm = no = 0
        for P, pose, _ in cases:
            _, m, o = g.nearest(pose.transform(P))
            nm += m; no += o
        n = sum(len(c[0]) for c in cases)
        out["grid_fraction_multi"] = nm / n
        out["grid_fraction_open3d"] = no / n
    cols = "  ".join(f"{m} {out[f'{m}_ms_per_call']['median']:6.3f} (min {out[f'{m}_ms_per_call']['min']:6.3f}, "
                     f"built {out[f'construct_{m}_s']:.2f} s)" for m in modes)
    print(f"{name:10s} {out['median_points']:6.0f} pts  identical={out['identical']}  ms/call: {cols}  "
          f"speed-up vs {ref} x{out['speedup_median']:.2f} (min-based x{out['speedup_min']:.2f})")
    return out


def _make(mode, model, dtm, cfg, noise, constraints):
    if mode == "baseline":
        return _BASELINE.PlaneAssigner(model, dtm, cfg, noise, constraints)
    return PlaneAssigner(model, dtm, cfg, noise, constraints, nearest=mode)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--points", type=int, default=5000, help="subsampled points per epoch (0: all)")
    ap.add_argument("--dataset", default=None, help="a dataset directory (e.g. simulated urban canyon)")
    ap.add_argument("--epochs", type=int, default=200)
    ap.add_argument("--baseline", default=None,
                    help="an older assignment.py to time against (its PlaneAssigner, open3d nearest facade)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    global _BASELINE
    if args.baseline:
        _BASELINE = _load_baseline(args.baseline)
    rng = np.random.default_rng(42)
    model, dtm, clutter = scene(rng)
    pose = Pose(np.array([0.0, 0.0, 8.0]), np.array([0.02, -0.03, 0.4]))
    raw = scan(model, dtm, clutter, pose, rng)
    cov = np.diag([0.02**2] * 3 + [np.radians(0.05) ** 2] * 3)   # a predicted (filter) covariance
    noise = MeasurementNoise(sigma_ls_model_m=0.017, sigma_ls_dtm_m=0.17)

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
        "closest_facade_norefine_ms": timed(lambda: model.closest_facade(pw, kinds=("wall",), refine=False)),
    }
    for k in ("subsample_ms", "closest_facade_ms", "closest_facade_norefine_ms"):
        print(f"{k:28s} median {res[k][0]:7.2f} ms   p90 {res[k][1]:7.2f} ms   CPU median {res[k][2]:7.2f} ms")
    # courtyard: the scan's pose and a few perturbed predictions
    cases = []
    for sd_t, sd_r in ((0.0, 0.0), (0.02, 0.05), (0.3, 0.5)):
        pred = Pose(pose.t + rng.normal(0, sd_t, 3), pose.theta + rng.normal(0, np.radians(sd_r), 3))
        c = np.diag([max(sd_t, 0.02) ** 2] * 3 + [np.radians(max(sd_r, 0.05)) ** 2] * 3)
        cases.append((pts, pred, c))
    res["courtyard"] = _compare("courtyard", lambda m: _make(m, model, dtm, AssignmentConfig(), noise, ()),
                                cases, args.repeat)
    a = PlaneAssigner(model, dtm, AssignmentConfig(), noise)
    asg = a.assign(pts, pose, cov)
    res["courtyard"]["stats"] = a.last_stats.__dict__
    print(f"  courtyard: assigned {asg.n_points} of {len(pts)} to {asg.n_planes} planes")
    if args.dataset:
        from georef_fg.io.dataset import load_dataset
        from georef_fg.pipeline import load_run_config, prepare_epochs

        ds = load_dataset(args.dataset)
        cfg = load_run_config(ds, None, None)
        eps = prepare_epochs(ds, cfg, args.epochs)
        track = ds.truth if ds.truth is not None else ds.pose_info
        cases = []
        for k, ep in enumerate(eps):
            j = min(int(np.searchsorted(track.times_s, ep.time_s)), len(track.times_s) - 1)
            pred = Pose(track.t[j] + rng.normal(0, 0.03, 3), track.theta[j] + rng.normal(0, np.radians(0.05), 3))
            c = np.diag([0.03**2] * 3 + [np.radians(0.05) ** 2] * 3)
            cases.append((ep.points_b, pred, c))
        res["dataset"] = {"path": str(args.dataset), **_compare(
            ds.name[:10], lambda m: _make(m, ds.model, ds.dtm, cfg.assignment, cfg.measurement,
                                          tuple(cfg.constraints.facades)),
            cases, max(1, args.repeat // 4))}
    res["load_average"] = os.getloadavg()
    print("load average:", " ".join(f"{x:.2f}" for x in os.getloadavg()))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
