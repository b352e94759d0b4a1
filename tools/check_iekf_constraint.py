"""Constraint-facade check on a simulated dataset: IEKF with and without one constraint facade.

Usage: .venv/bin/python tools/check_iekf_constraint.py (DATASET_DIR | SCENARIO.toml) [--facade ID] [--epochs N]
       [--relation vertical|parallel|orthogonal] [--reference ID] [--method projection|perfect_measurement]
       [--effect KEY=VALUE ...]
The facade defaults to the dataset's first metadata["constraint_facade_candidates"]. Prints the estimated plane
against the true wall face (georef_fg.evaluation.planes; the model plane if the truth world is not available),
the cross-track (east) RMSE against the truth with and without the constraint facade, the epochs it was
active, the plane's offset at the centroid of the facade's measured points, and how far the estimated poses
(position and orientation) move those points along the facade normal: the plane's points are placed with the
estimated poses, so the plane's offset follows that displacement.

A scenario file is simulated first (cached in results/.cache); `--effect KEY=VALUE` sets
[simulation.world.effects] KEY of the scenario (a variant file is written beside the cache), e.g.
`--effect facade_offset_sigma_m=0 --effect facade_tilt_sigma_deg=0`: the same world, trajectory and scans but
walls exactly where the LoD-2 model has them -- which part of the plane's error comes from the model errors of
the OTHER facades (through the poses) and which from the estimator.
"""
from __future__ import annotations

import argparse
import hashlib
import math
from pathlib import Path

import numpy as np

from georef_fg.config import load_estimation_config
from georef_fg.conventions import FloatArray, Plane, Pose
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


def facade_points(ds, cfg, epochs, fid: str, step: int = 5) -> list[tuple[int, FloatArray]]:
    """(epoch index, body points (M,3) m) of the facade in every `step`-th epoch, assigned at the TRUE pose:
    the points the scanner actually measures on this facade (empty without truth)."""
    if ds.truth is None:
        return []
    cons = cfg.constraints.model_copy(update={"facades": (fid,)})
    asg = get_assigner(ds, cfg.model_copy(update={"constraints": cons}))
    out = []
    for ep in epochs[::step]:
        k = int(np.argmin(np.abs(ds.truth.times_s - ep.time_s)))
        a = asg.assign(ep.points_b, Pose(ds.truth.t[k], ds.truth.theta[k]), np.eye(6) * 1e-6)
        if fid in a.plane_ids:
            out.append((ep.index, a.points_b[a.plane_index == a.plane_ids.index(fid)]))
    return out


def observed_true_plane(ds, fac_pts: list[tuple[int, FloatArray]], fid: str):
    """Plane fit of the facade's points placed with the TRUE pose: the surface the scanner actually sees of
    this facade, and the centroid of those points (world m); (None, None) without truth or points."""
    if not fac_pts:
        return None, None
    P = np.concatenate([Pose(ds.truth.t[k], ds.truth.theta[k]).transform(pb) for k, pb in fac_pts])
    pl, _ = Plane.fit(P)
    return (pl if pl.n @ ds.model.facade(fid).plane.n > 0 else pl.flipped()), P.mean(axis=0)


def point_displacement(res, ds, fac_pts: list[tuple[int, FloatArray]], n: FloatArray) -> tuple[float, float]:
    """Mean and RMS (m) over the facade's points of (estimated pose - true pose) applied to each point, along
    the unit normal n: position AND orientation errors, as they move the points that place the plane."""
    if not fac_pts:
        return math.nan, math.nan
    d = [(Pose(res.positions[k], res.euler_rad[k]).transform(pb) - Pose(ds.truth.t[k], ds.truth.theta[k])
          .transform(pb)) @ n for k, pb in fac_pts if k < len(res.positions)]
    e = np.concatenate(d)
    return float(e.mean()), float(np.sqrt(np.mean(e ** 2)))


REPO = Path(__file__).resolve().parents[1]


def dataset_path(arg: str, effects: list[str], epochs: int | None) -> Path:
    """A dataset folder as is; a scenario file simulated (cached), with `effects` (KEY=VALUE) written into
    a variant of it as its [simulation.world.effects] table."""
    p = Path(arg)
    if not (p.is_file() and p.suffix == ".toml"):
        if effects:
            raise SystemExit("--effect needs a scenario file, not a dataset")
        return p
    from georef_fg.pipeline import simulate_cached
    from georef_fg.sim.config import load_scenario

    cache = REPO / "results" / ".cache"
    if effects:
        text = p.read_text()
        if "[simulation.world.effects]" in text:
            raise SystemExit(f"{p} has its own [simulation.world.effects] table; set the effects there")
        rows = []
        for e in effects:
            k, sep, v = e.partition("=")
            if not sep:
                raise SystemExit(f"--effect {e!r}: expected KEY=VALUE")
            rows.append(f"{k.strip()} = {v.strip()}")
        text += "\n[simulation.world.effects]\n" + "\n".join(rows) + "\n"
        tag = hashlib.sha256(text.encode()).hexdigest()[:8]
        cache.mkdir(parents=True, exist_ok=True)
        p = cache / f"{p.stem}-effects-{tag}.toml"
        p.write_text(text)
        load_scenario(p)                      # a misspelt effect is a ConfigError naming the key
        print(f"variant scenario {p}: " + ", ".join(rows))
    return simulate_cached(p, cache, epochs=epochs)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--facade", default=None)
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--relation", default="vertical")
    ap.add_argument("--reference", default=None)
    ap.add_argument("--method", default="projection")
    ap.add_argument("--effect", action="append", default=[], metavar="KEY=VALUE",
                    help="scenario files only: set [simulation.world.effects] KEY (repeatable)")
    a = ap.parse_args()
    ds = load_dataset(dataset_path(a.dataset, a.effect, a.epochs), epochs=a.epochs)
    base = load_estimation_config(ds.estimation_config_path)
    fid = a.facade or (ds.metadata.get("constraint_facade_candidates") or [None])[0]
    if fid is None:
        raise SystemExit("no constraint facade given and none in the dataset metadata")
    epochs = prepare_epochs(ds, base, a.epochs)
    dt = epoch_interval(ds, epochs)
    tt = None
    fac_pts = None
    for label, facades in (("without", ()), ("with", (fid,))):
        cons = base.constraints.model_copy(update={"facades": facades, "relation": a.relation,
                                                   "reference_facade": a.reference, "method": a.method})
        cfg = base.model_copy(update={"constraints": cons})
        res = IEKF().run(epochs, make_context(ds, cfg, get_assigner(ds, cfg), dt))
        if not facades:
            res_without = res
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
            if fac_pts is None:
                fac_pts = facade_points(ds, base, epochs, fid)
            op, c_obs = observed_true_plane(ds, fac_pts, fid)
            if op is not None:
                ang_o = math.degrees(math.acos(min(1.0, abs(float(nd[:3] @ op.n)))))
                c = tp.centroid if tp is not None else None
                off = ("" if c is None else
                       f", {100 * (float(nd[:3] @ c - nd[3]) - float(op.n @ c - op.d)):+.2f} cm at the face's centre")
                print(f"  its points placed with the true pose: plane n={np.round(op.n, 6)} d={op.d:.4f}: estimate "
                      f"off by {ang_o:.4f} deg{off}")
                if tp is not None:
                    q = c_obs - (tp.plane.n @ c_obs - tp.plane.d) * tp.plane.n       # onto the true face
                    print(f"  offset at the centroid of the facade's measured points ({np.round(c_obs, 2)}; the "
                          f"face's centre {np.round(tp.centroid, 2)}): {100 * float(nd[:3] @ q - nd[3]):+.2f} cm")
            print(f"  |n|-1 = {np.linalg.norm(nd[:3]) - 1:.2e}, n_z = {nd[2]:.2e}, sigmas {np.round(d['constraint_plane_sigmas'].get(fid, []), 6)}")
            print(f"  initialised at epoch {d['constraint_init_epoch'].get(fid)}, active in "
                  f"{int(d['constraint_active'].sum())} of {res.epochs} epochs")
            if fac_pts:
                n_ref = np.asarray(tp.plane.n if tp is not None else model_plane.n, float)
                for lab, r in (("with", res), ("without", res_without)):
                    m, q = point_displacement(r, ds, fac_pts, n_ref)
                    print(f"  the estimated poses move the facade's measured points along its normal by mean "
                          f"{100 * m:+.2f} cm, RMS {100 * q:.2f} cm ({lab} the constraint)")
                print("  (a plane fitted to points moved by +x along the normal lies -x from the true face: the "
                      "offset at the points' centroid follows the poses' errors, whatever the plane estimator)")


if __name__ == "__main__":
    main()
