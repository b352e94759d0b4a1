"""Table 5.1 counts of a scenario's world at the TRUE pose, and what the points that are not assigned hit.

A quick look at a procedural world without writing a dataset or running a filter: the world and trajectory
are built from the scenario (its seed), every --step-th epoch is scanned through the simulator's own code
(`measure_epoch`, same per-epoch random streams as `simulate`), calibrated to the body frame, voxel-subsampled
per scanner (as `pipeline.prepare_epochs`) and assigned by the estimators' `PlaneAssigner` at the true pose
with a fixed predicted pose covariance (--sigma-pos, --sigma-rot-deg: what the filter predicts; canyon IEKF
~1 cm / 0.03 deg, courtyard Sigma_ww 0.3 m / 0.3 deg per epoch). Printed: median captured / subsampled /
assigned (model + DTM) points per epoch, distinct facades over the sampled epochs (a lower bound of the full
run's count, which has every epoch), and the share of the subsampled points per true-world label (terrain,
wall, roof, detail, clutter, vegetation), assigned or not.

The numbers of record are those of `georef-fg run` + `inspect` (estimated pose and its covariance); this tool
is for building worlds.

Usage:
  .venv/bin/python tools/world_counts.py scenarios/urban_canyon_artificial.toml --step 10 \
      --sigma-pos 0.01 --sigma-rot-deg 0.03
  .venv/bin/python tools/world_counts.py scenarios/inner_courtyard.toml --step 10 --sigma-pos 0.3 --sigma-rot-deg 0.3
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenario", type=Path)
    ap.add_argument("--step", type=int, default=10, help="use every step-th epoch")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--sigma-pos", type=float, default=0.01, help="predicted position sigma (m)")
    ap.add_argument("--sigma-rot-deg", type=float, default=0.03, help="predicted attitude sigma (deg)")
    ap.add_argument("--facades", action="store_true", help="list the assigned facades with points per epoch")
    ap.add_argument("--bias", type=float, default=None, metavar="CM",
                    help="list the facades whose assigned points lie on average more than CM cm off their model "
                         "plane at the true pose (what the world puts into the filter as a bias), with labels")
    ap.add_argument("--dtm-buffer", type=float, default=None, metavar="M",
                    help="also count the DTM points at least M m inside their 1 m cell (what a cell buffer in the "
                         "DTM assignment, like the facades' polygon buffer, would keep; the assignment is unchanged)")
    a = ap.parse_args(argv)

    from georef_fg._o3d import o3d
    from georef_fg.conventions import Pose
    from georef_fg.crs import make_local_frame
    from georef_fg.objectspace.assignment import PlaneAssigner
    from georef_fg.objectspace.dtm import DTM
    from georef_fg.objectspace.subsample import voxel_subsample
    from georef_fg.sim import scenarios as S, world as W
    from georef_fg.sim.config import load_scenario
    from georef_fg.sim.scanners import RayCaster, SimScanner, measure_epoch

    cfg = load_scenario(a.scenario)
    seed = cfg.seed if a.seed is None else a.seed
    frame = make_local_frame(cfg.simulation.frame.crs, cfg.simulation.frame.origin)
    w = S.build_world(cfg, seed, a.scenario, frame)
    tr = S.build_trajectory(cfg, seed, w, frame, a.scenario)
    model = S.building_model(w, frame, "world_counts")
    dtm = DTM(w.dtm_x0, w.dtm_y0, w.dtm_resolution_m, w.dtm_heights, frame, "simulated")
    est = cfg.estimation
    asg = PlaneAssigner.from_config(model, dtm, est)
    caster = RayCaster(w.true_vertices, w.true_triangles)
    scanners = [SimScanner.from_config(i, s) for i, s in enumerate(cfg.simulation.scanners)]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(w.true_vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(w.true_triangles, np.uint32)))
    labels = np.asarray(w.true_labels)
    names = getattr(W, "LABEL_NAMES", ("terrain", "wall", "roof", "detail", "clutter"))
    sp, sr = a.sigma_pos, np.radians(a.sigma_rot_deg)
    C = np.diag([sp * sp] * 3 + [sr * sr] * 3)
    cap, sub, ass, ass_m = [], [], [], []
    lab_all = np.zeros(len(names))
    lab_ass = np.zeros(len(names))
    facades: dict[str, list[int]] = {}
    resid: dict[str, list[np.ndarray]] = {}
    dtm_res: list[np.ndarray] = []
    ass_buf: list[int] = []
    dtm_lab: list[np.ndarray] = []
    resid_lab: dict[str, list[np.ndarray]] = {}
    ks = np.arange(0, len(tr.times_s), a.step)
    for k in ks:
        res = measure_epoch(caster, scanners, tr.t[k], tr.theta[k], S.rng_for(seed, "scan", int(k)))
        pb = np.concatenate([p @ sc.R_bs.T + sc.t_bs for sc, (p, _) in zip(scanners, res)])
        sid = np.concatenate([np.full(len(p), sc.id) for sc, (p, _) in zip(scanners, res)])
        cap.append(len(pb))
        idx = voxel_subsample(pb, est.assignment.voxel_size_m, sid)
        pb = pb[idx]
        sub.append(len(pb))
        pose = Pose(np.asarray(tr.t[k], float), np.asarray(tr.theta[k], float))
        r = asg.assign(pb, pose, C)
        ass.append(r.n_points)
        model_planes = [j for j, pid in enumerate(r.plane_ids) if not pid.startswith("dtm:")]
        ass_m.append(int(np.isin(r.plane_index, model_planes).sum()))
        for j in model_planes:
            facades.setdefault(r.plane_ids[j], []).append(int(np.sum(r.plane_index == j)))
        pw = pb @ pose.R.T + pose.t
        cl = scene.compute_closest_points(o3d.core.Tensor(pw.astype(np.float32)))
        lab = labels[cl["primitive_ids"].numpy().astype(np.int64)]
        lab_all += np.bincount(lab, minlength=len(names))
        pwa = r.points_b @ pose.R.T + pose.t
        cl = scene.compute_closest_points(o3d.core.Tensor(pwa.astype(np.float32)))
        la = labels[cl["primitive_ids"].numpy().astype(np.int64)]
        lab_ass += np.bincount(la, minlength=len(names))
        res_all = np.einsum("ij,ij->i", pwa, r.normals) - r.offsets
        dm = ~np.isin(r.plane_index, model_planes)
        if a.dtm_buffer is not None:
            res_m = w.dtm_resolution_m
            fx = np.mod((pwa[dm, 0] - w.dtm_x0) / res_m, 1.0) * res_m
            fy = np.mod((pwa[dm, 1] - w.dtm_y0) / res_m, 1.0) * res_m
            inner = (np.minimum(fx, res_m - fx) >= a.dtm_buffer) & (np.minimum(fy, res_m - fy) >= a.dtm_buffer)
            ass_buf.append(ass_m[-1] + int(inner.sum()))
        dtm_res.append(res_all[dm])
        dtm_lab.append(la[dm])
        for j in model_planes:
            m = r.plane_index == j
            resid.setdefault(r.plane_ids[j], []).append(res_all[m])
            resid_lab.setdefault(r.plane_ids[j], []).append(la[m])
    n_walls = sum(1 for s in w.surfaces if s.kind == "wall")
    print(f"{cfg.name} (seed {seed}): {len(w.buildings)} buildings, {n_walls} model walls, "
          f"{len(w.surfaces)} model surfaces; {len(ks)} epochs (every {a.step}th)")
    print(f"median per epoch: captured {np.median(cap):.0f}, subsampled {np.median(sub):.0f}, "
          f"assigned {np.median(ass):.0f} (model {np.median(ass_m):.0f}, DTM {np.median(np.subtract(ass, ass_m)):.0f})")
    dtm_pts = np.subtract(ass, ass_m)
    print(f"distinct facades (sampled epochs): {len(facades)}; DTM points per epoch: 5 % quantile "
          f"{np.percentile(dtm_pts, 5):.0f}, min {dtm_pts.min()} (epoch {ks[int(np.argmin(dtm_pts))]})")
    tot = lab_all.sum()
    print("subsampled points by true-world label (share of all / of them assigned):")
    for i, nm in enumerate(names):
        if lab_all[i]:
            print(f"  {nm:10s} {lab_all[i] / tot * 100:5.1f} %   assigned {lab_ass[i] / lab_all[i] * 100:5.1f} %")
    if ass_buf:
        print(f"with a {a.dtm_buffer} m DTM cell buffer: assigned {np.median(ass_buf):.0f} per epoch (median)")
    dr, dl = np.concatenate(dtm_res), np.concatenate(dtm_lab)
    print(f"DTM-assigned points at the true pose: mean residual {dr.mean() * 100:.1f} cm (median "
          f"{np.median(dr) * 100:.1f} cm); by label (share, mean residual cm): " + ", ".join(
              f"{names[i]} {np.mean(dl == i) * 100:.1f} % {dr[dl == i].mean() * 100:+.0f}"
              for i in range(len(names)) if np.any(dl == i)))
    if a.bias is not None:
        print(f"facades with |mean residual| > {a.bias} cm at the true pose (mean, std cm; points/epoch; labels):")
        for pid in sorted(resid, key=lambda q: -abs(np.concatenate(resid[q]).mean())):
            rr = np.concatenate(resid[pid])
            if abs(rr.mean()) * 100 <= a.bias:
                continue
            lb = np.concatenate(resid_lab[pid])
            tags = " ".join(f"{names[i]}:{np.mean(lb == i) * 100:.0f}%" for i in range(len(names)) if np.any(lb == i))
            print(f"  {pid:28s} {rr.mean() * 100:6.1f} {rr.std() * 100:5.1f}  {len(rr) / len(resid[pid]):6.1f}  {tags}")
    if a.facades:
        for pid, v in sorted(facades.items()):
            print(f"  {pid:28s} epochs {len(v):5d}  points/epoch {np.mean(v):6.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
