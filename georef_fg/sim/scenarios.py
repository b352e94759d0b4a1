"""Scenario -> dataset directory: build the world, fly/drive the platform, scan, derive poses, write files.

`simulate(scenario_path, out_dir, seed=None, epochs=None, progress=True) -> Path` writes the dataset format
of docs/dataset-format.md (the same a real campaign would bring). The scans are written epoch by epoch
(memory stays flat); every random draw comes from a Generator derived from (seed, purpose[, epoch]), so the
same seed gives byte-identical files and a dataset with --epochs N is the prefix of the full one.
"""
from __future__ import annotations

import logging
import math
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from georef_fg.conventions import euler_to_matrix
from georef_fg.errors import ConfigError
from georef_fg.sim import faults as simfaults, platforms, poses, world as worlds
from georef_fg.sim.config import (CityGMLWorld, InnerCourtyardWorld, ScenarioConfig, UrbanCanyonWorld,
                                  load_scenario, resolve_model_path)
from georef_fg.sim.scanners import RayCaster, SimScanner, measure_epoch

log = logging.getLogger(__name__)

SIM_VERSION = "1"
SCANNER_TYPES = {"riegl_vq250": "Riegl VQ-250", "vlp16": "Velodyne VLP-16"}


def rng_for(seed: int, purpose: str, *extra: int) -> np.random.Generator:
    """Independent, reproducible stream per purpose (and e.g. epoch)."""
    return np.random.default_rng([int(seed), zlib.crc32(purpose.encode()), *[int(e) for e in extra]])


# ------------------------------------------------------------------------------------------ TOML output

def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return repr(f)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v)} to TOML")


def toml_dumps(d: dict, prefix: str = "") -> str:
    """Minimal TOML writer: scalars, arrays, nested tables, arrays of tables (dict lists); None is skipped."""
    lines: list[str] = []
    scalars = {k: v for k, v in d.items() if v is not None and not isinstance(v, dict)
               and not (isinstance(v, list) and v and isinstance(v[0], dict))}
    for k, v in scalars.items():
        lines.append(f"{k} = {_toml_value(v)}")
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            lines.append(f"\n[{name}]")
            body = toml_dumps(v, name + ".")
            if body:
                lines.append(body)
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines.append(f"\n[[{name}]]")
                lines.append(toml_dumps(item, name + "."))
    return "\n".join(x for x in lines if x != "")


# -------------------------------------------------------------------------------------------- building

def build_world(cfg: ScenarioConfig, seed: int, scenario_path: Path, frame: Any) -> worlds.World:
    w = cfg.simulation.world
    rng = rng_for(seed, "world")
    if isinstance(w, UrbanCanyonWorld):
        return worlds.urban_canyon(w, rng)
    if isinstance(w, InnerCourtyardWorld):
        return worlds.inner_courtyard(w, rng)
    if isinstance(w, CityGMLWorld):
        from georef_fg.sim.realworld import citygml_world

        return citygml_world(w, resolve_model_path(w, scenario_path), cfg.simulation.platform, frame, rng)
    raise ConfigError(f"unknown world kind {w!r}", scenario_path)  # pragma: no cover


def build_trajectory(cfg: ScenarioConfig, seed: int, world: worlds.World, frame: Any,
                     scenario_path: Path) -> platforms.Trajectory:
    pc = cfg.simulation.platform
    rng = rng_for(seed, "platform")
    if world.kind == "urban_canyon":
        return platforms.car_on_street(pc, world, rng)
    if world.kind == "inner_courtyard":
        return platforms.drone_in_yard(pc, world, rng)
    if not pc.waypoints or len(pc.waypoints) < 2:
        raise ConfigError("simulation.platform.waypoints: at least two waypoints needed for a citygml world",
                          scenario_path)
    wp = np.array([[x, y, frame.origin[2]] for x, y in pc.waypoints], float)
    return platforms.car_on_waypoints(pc, world, frame.to_local(wp)[:, :2], rng)


def building_model(world: worlds.World, frame: Any, source: str):
    """World surfaces -> H1's BuildingModel (BuildingParts of jutties recorded in meta['parts'])."""
    from georef_fg.objectspace.building import build_model, facade_from_rings

    if "model" in world.info:          # a real model: written back as read (clipped to the AOI)
        return world.info["model"]
    facades = [facade_from_rings(s.id, s.kind, s.building_id, s.polygon) for s in world.surfaces]
    parts = {b.id: b.parent_id for b in world.buildings if b.parent_id is not None}
    return build_model(facades, frame=frame, source=source,
                       n_buildings=len([b for b in world.buildings if b.parent_id is None]),
                       n_building_parts=len(parts), meta={"parts": parts}, orient=False)


def simulate(scenario_path: str | Path, out_dir: str | Path, seed: int | None = None, epochs: int | None = None,
             progress: bool = True) -> Path:
    """Simulate a scenario into `out_dir` (created; existing dataset files are overwritten). Returns out_dir."""
    from georef_fg.crs import make_local_frame
    from georef_fg.io.citygml import write_citygml
    from georef_fg.io.dataset import (DATASET_FILE, FORMAT, FORMAT_VERSION, LazStreamWriter,
                                      write_mesh_ply, write_pose_csv, write_reference_csv)
    from georef_fg.io.dtm import write_geotiff
    from georef_fg.objectspace.dtm import DTM

    scenario_path = Path(scenario_path)
    cfg = load_scenario(scenario_path)
    seed = cfg.seed if seed is None else int(seed)
    sim = cfg.simulation
    K_full = sim.platform.epochs
    K = K_full if epochs is None else int(epochs)
    if not 1 <= K <= K_full:
        raise ConfigError(f"epochs: must be between 1 and {K_full}, got {epochs}", scenario_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / DATASET_FILE).unlink(missing_ok=True)   # written last: marks a complete dataset
    stale = [out / n for n in ("model.gml", "dtm.tif", "pose_information.csv", "reference_laser_tracker.csv",
                               "estimation.toml")]
    stale += list((out / "scans").glob("*.laz")) + list((out / "truth").glob("*"))
    for p in stale:          # files of an earlier simulation into the same folder
        if p.is_file():
            p.unlink()
    frame = make_local_frame(sim.frame.crs, sim.frame.origin)

    world = build_world(cfg, seed, scenario_path, frame)
    traj_full = build_trajectory(cfg, seed, world, frame, scenario_path)
    riegl = poses.riegl_pose(traj_full, sim.poses.riegl, rng_for(seed, "riegl"))
    art = poses.artificial_pose(riegl, sim.poses.artificial, rng_for(seed, "artificial"))
    tracker = poses.laser_tracker(traj_full, sim.poses.tracker, rng_for(seed, "tracker"))
    given = None
    if sim.poses.initial.mode == "given":
        if sim.poses.initial.position is None or sim.poses.initial.theta_deg is None:
            raise ConfigError("simulation.poses.initial: mode 'given' needs position and theta_deg", scenario_path)
        given = frame.to_local(np.asarray(sim.poses.initial.position, float))
    t0, th0 = poses.initial_pose(traj_full, sim.poses.initial, cfg.estimation.initial, rng_for(seed, "initial"),
                                 given)
    traj = traj_full.head(K)

    # --- model and DTM (through the geodata writers; read back by load_dataset)
    fc = sim.faults
    model = building_model(simfaults.apply_model_faults(world, fc, scenario_path), frame,
                           f"simulated {world.kind}")
    write_citygml(model, out / "model.gml")
    dtm = DTM(world.dtm_x0, world.dtm_y0, world.dtm_resolution_m, world.dtm_heights, frame, "simulated")
    write_geotiff(dtm, out / "dtm.tif")
    keep = world.true_labels != worlds.LABEL_TERRAIN
    write_mesh_ply(out / "truth" / "true_world.ply", world.true_vertices, world.true_triangles[keep])
    true_file = "truth/true_world.ply"

    # --- trajectories
    (out / "truth").mkdir(exist_ok=True)
    write_pose_csv(out / "truth" / "trajectory.csv", frame, traj.times_s, traj.t, traj.theta)
    kind = sim.poses.pose_information
    doc: dict[str, Any] = {"format": FORMAT, "format_version": FORMAT_VERSION, "name": cfg.name,
                           "platform": sim.platform.kind, "description": cfg.description,
                           "frame": frame.to_dict(),
                           "epochs": {"rate_hz": sim.platform.rate_hz, "count": K,
                                      "start_time_s": sim.platform.start_time_s},
                           "model": {"file": "model.gml"}, "dtm": {"file": "dtm.tif"}}
    scanners = [SimScanner.from_config(i, s) for i, s in enumerate(sim.scanners)]
    doc["scanners"] = [{"id": sc.id, "name": sc.cfg.name, "type": SCANNER_TYPES[sc.cfg.type],
                        "file": f"scans/{sc.cfg.name}.laz", "lever_arm_m": list(sc.cfg.lever_arm_m),
                        "boresight_deg": list(sc.cfg.boresight_deg)} for sc in scanners]
    if kind != "none":
        src = simfaults.apply_pose_outliers(riegl if kind == "riegl" else art, fc)
        write_pose_csv(out / "pose_information.csv", frame, src.times_s[:K], src.t[:K], src.theta[:K])
        doc["pose_information"] = {"file": "pose_information.csv", "kind": kind}
        if kind == "artificial":
            np.savetxt(out / "truth" / "artificial_bad_epochs.csv", np.flatnonzero(art.bad_epochs[:K]),
                       fmt="%d", header="epoch", comments="")
    if sim.poses.tracker.enabled:
        write_reference_csv(out / "reference_laser_tracker.csv", frame, traj.times_s, tracker[:K])
        doc["reference"] = {"file": "reference_laser_tracker.csv", "kind": "laser_tracker",
                            "lever_arm_m": list(sim.poses.tracker.lever_arm_m)}
    doc["truth"] = {"file": "truth/trajectory.csv", "simulation_only": True}
    doc["initial_pose"] = {"position": [float(v) for v in frame.to_project(t0)],
                           "theta_deg": [float(v) for v in np.degrees(th0)],
                           "velocity_mps": [float(v) for v in traj_full.velocity[0]],
                           "angular_velocity_degps": [float(v) for v in np.degrees(traj_full.theta_rate[0])],
                           "source": sim.poses.initial.mode}
    est_text = toml_dumps({"estimation": cfg.estimation.model_dump(mode="json")})
    (out / "estimation.toml").write_text(est_text + "\n")
    doc["estimation"] = {"file": "estimation.toml"}

    # --- scans, epoch by epoch
    (out / "scans").mkdir(exist_ok=True)
    caster = RayCaster(world.true_vertices, world.true_triangles)
    writers = [LazStreamWriter(out / "scans" / f"{sc.cfg.name}.laz", sim.laz_scale_m) for sc in scanners]
    dt = 1.0 / sim.platform.rate_hz
    counts = np.zeros(K, dtype=np.int64)
    n_clutter = 0
    walls = None
    if fc.clutter_share > 0:      # seeded at the unfaulted model's walls (close to the true ones)
        walls = simfaults.clutter_source(building_model(world, frame, "clutter").select(("wall",)), fc,
                                         rng_for(seed, "fault_clutter_objects"), scenario_path)
        if isinstance(walls, simfaults.ClutterObjects) and walls.coverage is None:   # share of all points:
            n_full = len(traj_full.t)                    # calibrated on pilot epochs of the whole drive
            pilot = np.unique(np.linspace(0, n_full - 1, min(n_full, simfaults.PILOT_EPOCHS)).astype(int))
            walls.calibrate([simfaults.epoch_rays(
                measure_epoch(caster, scanners, traj_full.t[k], traj_full.theta[k], rng_for(seed, "scan", k)),
                scanners, traj_full.t[k], euler_to_matrix(traj_full.theta[k])) for k in pilot], fc.clutter_share)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=K, desc=f"simulate {cfg.name}", unit="epoch", leave=False)
    try:
        for k in range(K):
            res = measure_epoch(caster, scanners, traj.t[k], traj.theta[k], rng_for(seed, "scan", k))
            if walls is not None:
                R_k = euler_to_matrix(traj.theta[k])
                r_c = rng_for(seed, "fault_clutter", k)
                res2 = []
                for sc, (p, frac) in zip(scanners, res):
                    p, frac, n = simfaults.add_clutter(p, frac, sc.R_bs, sc.t_bs, traj.t[k], R_k, walls, fc, r_c,
                                                       sc.cfg.range_noise_m)
                    n_clutter += n
                    res2.append((p, frac))
                res = res2
            for w, sc, (p, frac) in zip(writers, scanners, res):
                w.write(p, traj.times_s[k] + frac * dt, sc.id)
                counts[k] += len(p)
            if bar is not None:
                bar.update(1)
    finally:
        for w in writers:
            w.close()
        if bar is not None:
            bar.close()

    doc["metadata"] = {"simulated": True, "simulator_version": SIM_VERSION, "scenario": scenario_path.name,
                       "seed": seed, "world": world.kind, "true_world_file": true_file,
                       "constraint_facade_candidates": list(world.constraint_facades),
                       "points_written": int(counts.sum()),
                       "motion_distortion": False,
                       "note": "all points of an epoch are measured from the epoch's pose (no motion "
                               "distortion); truth/ is simulation-only"}
    if fc.active:               # only then: datasets without faults stay byte-identical
        mask = simfaults.pose_outlier_mask(traj.times_s, fc)
        doc["metadata"]["faults"] = {**fc.model_dump(mode="json"), "clutter_points_written": int(n_clutter),
                                     "clutter_share_written": float(n_clutter / max(int(counts.sum()), 1)),
                                     "clutter_coverage": float(getattr(walls, "coverage", None) or 0.0),
                                     "pose_outlier_epochs": [int(i) for i in np.flatnonzero(mask)]}
    (out / DATASET_FILE).write_text(toml_dumps(doc) + "\n")
    log.info("simulated %s: %d epochs, %d points, into %s", cfg.name, K, int(counts.sum()), out)
    return out
