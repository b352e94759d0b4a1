"""Constraint-facade check on a simulated dataset: IEKF with and without one constraint facade.

Usage: .venv/bin/python tools/check_iekf_constraint.py DATASET_DIR [--facade ID] [--epochs N]
       [--relation vertical|parallel|orthogonal] [--reference ID] [--method projection|perfect_measurement]
The facade defaults to the dataset's first metadata["constraint_facade_candidates"]. Prints the estimated plane
against the true wall face (georef_fg.evaluation.planes; the model plane if the truth world is not available),
the cross-track (east) RMSE against the truth with and without the constraint facade, and the epochs it was
active.
"""
from __future__ import annotations

import argparse
import math

import numpy as np

from georef_fg.config import load_estimation_config
from georef_fg.estimators.iekf import IEKF
from georef_fg.io.dataset import load_dataset
from georef_fg.pipeline import epoch_interval, get_assigner, make_context, prepare_epochs


def true_plane(ds, fid: str):
    """The true wall face of the facade (georef_fg.evaluation.planes.true_facade_plane on truth/true_world.ply:
    the wall's own triangles, without window reveals and balconies); None if unavailable."""
    f = ds.metadata.get("true_world_file")
    if not f:
        return None
    from georef_fg._o3d import o3d
    from georef_fg.evaluation.planes import true_facade_plane

    mesh = o3d.io.read_triangle_mesh(str(ds.root / f))
    fac = ds.model.facade(fid)
    return true_facade_plane(np.asarray(mesh.vertices), np.asarray(mesh.triangles), fac.polygon, fac.plane)


def observed_true_plane(ds, cfg, epochs, fid: str, n_epochs: int = 40):
    """Plane fit of the facade's points placed with the TRUE pose (assigned at the truth pose): the surface the
    scanner actually sees of this facade (None without truth or points)."""
    if ds.truth is None:
        return None
    from georef_fg.conventions import Plane, Pose

    cons = cfg.constraints.model_copy(update={"facades": (fid,)})
    asg = get_assigner(ds, cfg.model_copy(update={"constraints": cons}))
    pts = []
    for ep in epochs[:: max(1, len(epochs) // n_epochs)]:
        k = int(np.argmin(np.abs(ds.truth.times_s - ep.time_s)))
        pose = Pose(ds.truth.t[k], ds.truth.theta[k])
        a = asg.assign(ep.points_b, pose, np.eye(6) * 1e-6)
        if fid in a.plane_ids:
            sel = a.plane_index == a.plane_ids.index(fid)
            pts.append(pose.transform(a.points_b[sel]))
    if not pts:
        return None
    pl, _ = Plane.fit(np.concatenate(pts))
    return pl if pl.n @ ds.model.facade(fid).plane.n > 0 else pl.flipped()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--facade", default=None)
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--relation", default="vertical")
    ap.add_argument("--reference", default=None)
    ap.add_argument("--method", default="projection")
    a = ap.parse_args()
    ds = load_dataset(a.dataset, epochs=a.epochs)
    base = load_estimation_config(ds.estimation_config_path)
    fid = a.facade or (ds.metadata.get("constraint_facade_candidates") or [None])[0]
    if fid is None:
        raise SystemExit("no constraint facade given and none in the dataset metadata")
    epochs = prepare_epochs(ds, base, a.epochs)
    dt = epoch_interval(ds, epochs)
    tt = None
    for label, facades in (("without", ()), ("with", (fid,))):
        cons = base.constraints.model_copy(update={"facades": facades, "relation": a.relation,
                                                   "reference_facade": a.reference, "method": a.method})
        cfg = base.model_copy(update={"constraints": cons})
        res = IEKF().run(epochs, make_context(ds, cfg, get_assigner(ds, cfg), dt))
        if tt is None and ds.truth is not None:
            tt = np.array([np.interp(res.times_s, ds.truth.times_s, ds.truth.t[:, i]) for i in range(3)]).T
        msg = f"{label} constraint facade {fid}: runtime {res.runtime_s:.1f} s"
        if tt is not None:
            rmse = np.sqrt(np.mean((res.positions - tt) ** 2, axis=0))
            msg += f", RMSE vs truth e/n/u {rmse[0]:.4f} {rmse[1]:.4f} {rmse[2]:.4f} m"
        print(msg)
        if facades:
            d = res.diagnostics
            nd = np.asarray(d["constraint_planes"].get(fid, [np.nan] * 4))
            model_plane = ds.model.facade(fid).plane
            ang = math.degrees(math.acos(min(1.0, abs(float(nd[:3] @ model_plane.n)))))
            print(f"  plane estimate n={np.round(nd[:3], 6)} d={nd[3]:.4f}; model plane n={np.round(model_plane.n, 6)} "
                  f"d={model_plane.d:.4f}: angle {ang:.4f} deg, offset {nd[3] - model_plane.d:+.4f} m "
                  f"(the model is generalised: compare with the true world plane)")
            tp = true_plane(ds, fid)
            if tp is not None:
                from georef_fg.evaluation.planes import plane_errors

                e = plane_errors(nd[:3], nd[3], tp)
                print(f"  true wall face n={np.round(tp.plane.n, 6)} d={tp.plane.d:.4f} (tilt "
                      f"{math.degrees(math.asin(abs(tp.plane.n[2]))):.4f} deg): estimate off by {e['angle_deg']:.4f} "
                      f"deg, {100 * e['distance_m']:+.2f} cm at the face's centre, max {100 * e['max_distance_m']:.2f} "
                      f"cm over its corners")
            op = observed_true_plane(ds, base, epochs, fid)
            if op is not None:
                ang_o = math.degrees(math.acos(min(1.0, abs(float(nd[:3] @ op.n)))))
                c = tp.centroid if tp is not None else None
                off = ("" if c is None else
                       f", {100 * (float(nd[:3] @ c - nd[3]) - float(op.n @ c - op.d)):+.2f} cm at the face's centre")
                print(f"  its points placed with the true pose: plane n={np.round(op.n, 6)} d={op.d:.4f}: estimate "
                      f"off by {ang_o:.4f} deg{off}")
            print(f"  |n|-1 = {np.linalg.norm(nd[:3]) - 1:.2e}, n_z = {nd[2]:.2e}, sigmas {np.round(d['constraint_plane_sigmas'].get(fid, []), 6)}")
            print(f"  initialised at epoch {d['constraint_init_epoch'].get(fid)}, active in "
                  f"{int(d['constraint_active'].sum())} of {res.epochs} epochs")


if __name__ == "__main__":
    main()
