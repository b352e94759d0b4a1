"""Diagnose the point -> plane assignment of a simulated dataset at the TRUE pose, epoch window by window.

For every window of epochs (default 0.5 s) the epochs are replayed with the true pose (dataset.truth) and the
pose covariance the filter would predict (diagonal, --sigma-* options), through the same PlaneAssigner the
estimators use. Per assigned plane the table lists: points (per epoch), the plane normal's along-track /
cross-track / up components, the mean and spread of the signed residuals at the TRUE pose (a non-zero mean
is a model-vs-world bias that pulls the estimate), the along-track information share (sum (n.u)^2/sigma^2)
and the along-track pull (the along-track shift a single-epoch least-squares solution gets from this plane's
biases, sum(n.u r)/sum over all planes of (n.u)^2 sigma^-2), and which true-world object the points hit
(terrain, wall, roof, detail = recess/protrusion/window reveal, clutter = parked cars, posts, bins), found as
the label of the nearest true-mesh triangle (the world is rebuilt from the scenario and seed); in a dataset with
clutter objects (issue 8, [simulation.faults] clutter_kind = "objects") points within 3 cm of an active clutter
panel are labelled "fault" (the panels are rebuilt from the scenario, seed and the coverage in the metadata).
--occluder-test / --consensus replay with the robust gates of objectspace/robust_gates.py.

Usage:
  .venv/bin/python tools/diagnose_assignment.py scenarios/urban_canyon_artificial.toml \
      --dataset /tmp/ha/.cache/urban_canyon_artificial-s20201-eall-... --t0 10 --t1 13 [--window 0.5]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

LABELS = ("terrain", "wall", "roof", "detail", "clutter", "vegetation", "interior", "unmodelled", "fault")


def _true_world_labels(scenario: Path, dataset):
    """(closest(points_w) -> label index (N,) and distance (N,)) on the true world mesh, or None."""
    from georef_fg._o3d import o3d
    from georef_fg.sim import world as worlds  # noqa: F401
    from georef_fg.sim.config import load_scenario
    from georef_fg.sim.scenarios import build_world

    cfg = load_scenario(scenario)
    seed = int(dataset.metadata.get("seed", cfg.seed))
    w = build_world(cfg, seed, scenario, dataset.frame)
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.asarray(w.true_vertices, np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.asarray(w.true_triangles, np.int32))
    scene.add_triangles(mesh)
    labels = np.asarray(w.true_labels)
    panels = None
    meta = (dataset.metadata or {}).get("faults") or {}
    fc = cfg.simulation.faults
    if fc.clutter_share > 0 and fc.clutter_kind == "objects" and meta.get("clutter_coverage"):
        from georef_fg.sim import faults
        from georef_fg.sim.scenarios import building_model, rng_for

        objs = faults.ClutterObjects(building_model(w, dataset.frame, "clutter").select(("wall",)), fc,
                                     rng_for(seed, "fault_clutter_objects"), scenario)
        objs.set_coverage(float(meta["clutter_coverage"]))
        C = objs.corners[objs.active].astype(np.float32)
        if len(C):
            q = 4 * np.arange(len(C))[:, None]
            panels = o3d.t.geometry.RaycastingScene()
            panels.add_triangles(o3d.core.Tensor(C.reshape(-1, 3)),
                                 o3d.core.Tensor(np.concatenate([q + [0, 1, 2], q + [0, 2, 3]]).astype(np.uint32)))

    def closest(pw: np.ndarray):
        r = scene.compute_closest_points(o3d.core.Tensor(np.asarray(pw, np.float32)))
        tri = r["primitive_ids"].numpy().astype(np.int64)
        d = np.linalg.norm(r["points"].numpy() - pw, axis=1)
        lab = labels[tri]
        if panels is not None:
            rp = panels.compute_closest_points(o3d.core.Tensor(np.asarray(pw, np.float32)))
            on = np.linalg.norm(rp["points"].numpy() - pw, axis=1) < 0.03
            lab = np.where(on, LABELS.index("fault"), lab)
        return lab, d
    return closest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenario", type=Path)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--t0", type=float, default=10.0)
    ap.add_argument("--t1", type=float, default=13.0)
    ap.add_argument("--window", type=float, default=0.5, help="s per table")
    ap.add_argument("--step", type=int, default=5, help="use every step-th epoch")
    ap.add_argument("--sigma-pos", type=float, default=0.02, help="predicted position sigma (m)")
    ap.add_argument("--sigma-rot-deg", type=float, default=0.02, help="predicted attitude sigma (deg)")
    ap.add_argument("--offset-along", type=float, default=0.0,
                    help="shift the pose along the track by this much (m), e.g. to replay a slipped prediction")
    ap.add_argument("--max-surface-angle", type=float, default=None,
                    help="override assignment.max_surface_angle_deg (90: surface test off)")
    ap.add_argument("--no-world", action="store_true", help="skip the true-world labels (faster)")
    ap.add_argument("--occluder-test", action="store_true", help="assignment.occluder_test = true")
    ap.add_argument("--consensus", action="store_true", help="assignment.facade_consensus = true")
    a = ap.parse_args(argv)

    from georef_fg.conventions import Pose
    from georef_fg.io.dataset import load_dataset
    from georef_fg.objectspace.assignment import PlaneAssigner
    from georef_fg.pipeline import load_run_config, prepare_epochs

    ds = load_dataset(a.dataset)
    cfg = load_run_config(ds, a.scenario, None)
    times = np.asarray(ds.epoch_times_s)
    k1 = int(np.searchsorted(times, a.t1)) + 1
    epochs = [e for e in prepare_epochs(ds, cfg, k1) if a.t0 <= e.time_s <= a.t1][:: a.step]
    if a.max_surface_angle is not None:
        cfg = cfg.model_copy(update={"assignment": cfg.assignment.model_copy(
            update={"max_surface_angle_deg": a.max_surface_angle})})
    upd = {k: True for k, on in (("occluder_test", a.occluder_test), ("facade_consensus", a.consensus)) if on}
    if upd:
        cfg = cfg.model_copy(update={"assignment": cfg.assignment.model_copy(update=upd)})
    asg = PlaneAssigner.from_config(ds.model, ds.dtm, cfg)
    if cfg.assignment.facade_consensus:
        from georef_fg.objectspace.robust_gates import ConsensusAssigner

        asg = ConsensusAssigner(asg, cfg.assignment)
    tr = ds.truth
    closest = None if a.no_world else _true_world_labels(a.scenario, ds)
    sp, sr = a.sigma_pos, np.radians(a.sigma_rot_deg)
    C = np.diag([sp * sp] * 3 + [sr * sr] * 3)

    rows: dict[str, dict] = {}
    win_start = None
    n_ep = 0
    npts_all: list[int] = []
    facades_all: set[str] = set()

    def flush(t_a, t_b):
        if not rows:
            return
        info_tot = sum(r["info"] for r in rows.values())
        print(f"\n=== {t_a:6.2f}-{t_b:6.2f} s: {n_ep} epochs, planes with points: {len(rows)}, "
              f"along-track info sum {info_tot / n_ep:.1f} m^-2/epoch ===")
        print(f"{'plane':24s} {'pts/ep':>7s} {'n_al':>6s} {'n_cr':>6s} {'n_up':>6s} {'mean r cm':>9s} "
              f"{'std cm':>7s} {'info%':>6s} {'pull cm':>8s}  hits")
        for pid, r in sorted(rows.items(), key=lambda kv: -abs(kv[1]["pull"])):
            if pid.startswith("dtm:"):
                continue
            s = np.concatenate(r["s"])
            lab = np.concatenate(r["lab"]) if r["lab"] else np.zeros(0, int)
            hits = " ".join(f"{LABELS[i]}:{np.mean(lab == i) * 100:.0f}%" for i in range(len(LABELS))
                            if lab.size and np.any(lab == i))
            print(f"{pid:24s} {len(s) / n_ep:7.1f} {r['n'][0]:6.3f} {r['n'][1]:6.3f} {r['n'][2]:6.3f} "
                  f"{s.mean() * 100:9.1f} {s.std() * 100:7.1f} {r['info'] / info_tot * 100:6.1f} "
                  f"{r['pull'] / info_tot * 100:8.1f}  {hits}")
        dt = [r for p, r in rows.items() if p.startswith("dtm:")]
        if dt:
            s = np.concatenate([np.concatenate(r["s"]) for r in dt])
            info = sum(r["info"] for r in dt)
            pull = sum(r["pull"] for r in dt)
            lab = np.concatenate([np.concatenate(r["lab"]) for r in dt if r["lab"]]) if closest else np.zeros(0)
            hits = " ".join(f"{LABELS[i]}:{np.mean(lab == i) * 100:.0f}%" for i in range(len(LABELS))
                            if lab.size and np.any(lab == i))
            print(f"{'DTM (' + str(len(dt)) + ' cells)':24s} {len(s) / n_ep:7.1f} {'':6s} {'':6s} {'':6s} "
                  f"{s.mean() * 100:9.1f} {s.std() * 100:7.1f} {info / info_tot * 100:6.1f} "
                  f"{pull / info_tot * 100:8.1f}  {hits}")
        print(f"sum of pulls (single-epoch along-track bias): "
              f"{sum(r['pull'] for r in rows.values()) / info_tot * 100:.1f} cm")
        rows.clear()

    for e in epochs:
        i = int(np.argmin(np.abs(np.asarray(tr.times_s) - e.time_s)))
        t, th = np.asarray(tr.t[i], float), np.asarray(tr.theta[i], float)
        k = th[2]
        along = np.array([np.cos(k), np.sin(k), 0.0])
        cross = np.array([-np.sin(k), np.cos(k), 0.0])
        pose = Pose(t + a.offset_along * along, th)
        if win_start is None:
            win_start = e.time_s
        if e.time_s >= win_start + a.window:
            flush(win_start, e.time_s)
            win_start, n_ep = e.time_s, 0
        n_ep += 1
        res = asg.assign(e.points_b, pose, C)
        pw_true = Pose(t, th).transform(res.points_b) if hasattr(Pose, "transform") else \
            res.points_b @ Pose(t, th).R.T + t
        r_true = np.einsum("ij,ij->i", pw_true, res.normals) - res.offsets
        lab = closest(pw_true)[0] if closest else None
        npts_all.append(len(res.points_b))
        for j, pid in enumerate(res.plane_ids):
            m = res.plane_index == j
            if not pid.startswith("dtm:"):
                facades_all.add(pid)
            n = res.normals[m][0]
            na = float(n @ along)
            w = 1.0 / res.sigma_m[m] ** 2
            r = rows.setdefault(pid, {"s": [], "lab": [], "info": 0.0, "pull": 0.0,
                                      "n": (na, float(n @ cross), float(n[2]))})
            r["s"].append(r_true[m])
            if lab is not None:
                r["lab"].append(lab[m])
            r["info"] += float(np.sum(w) * na * na)
            # LS along-track shift x minimising sum w (r + na x)^2 -> pull numerator -sum w na r
            r["pull"] += float(-np.sum(w * na * r_true[m]))
    flush(win_start, epochs[-1].time_s if epochs else 0.0)
    if npts_all:
        print(f"\nassigned points per epoch: median {np.median(npts_all):.0f}; distinct facades: {len(facades_all)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
