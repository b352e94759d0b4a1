"""Realisations of the pose information on a simulated dataset: the world, trajectory, scans and laser-tracker
reference stay those of one simulation, only the pose information (thesis Eq. 5.21/5.22) is drawn anew.

A Monte Carlo study of the artificial pose ("many seeded realisations of the artificial pose", issue 7) needs
no new scans per realisation: `write_pose_realisation(base_dir, cfg, scenario_path, out_dir, seed)` writes a
dataset directory (docs/dataset-format.md) whose every file is a hard link to the base dataset's (a symbolic
link where hard links are impossible), except `pose_information.csv`, `truth/artificial_bad_epochs.csv` and
`dataset.toml`. It reads like any dataset (`load_dataset`).

The draw is the simulator's own (georef_fg.sim.scenarios.simulate): the true trajectory is rebuilt from the
scenario with the base seed (world + platform, ~0.1 s for the urban canyon), the Riegl pose from it with
`rng_for(base_seed, "riegl")`, then
- pose_information = "artificial": `poses.artificial_pose(riegl, cfg.artificial, rng_for(seed, "artificial"))`
  (the same streams as a full simulation with `seed` uses for the artificial noise, on the base's Riegl pose);
- pose_information = "riegl": `poses.riegl_pose(truth, cfg.riegl, rng_for(seed, "riegl"))` (the systematic
  deviation is deterministic; its white noise is drawn anew);
then the configured pose-outlier fault, if any. The initial pose given to the estimators (`[initial_pose]`,
truth at epoch 0 + N(0, Sigma_xx,0)) is drawn anew too, with `rng_for(seed, "initial")`: it is an input of
the estimators like the pose information, and one fixed draw would bias every realisation's filter start
alike. With seed == base_seed the pose_information.csv and the initial pose are the base simulation's
byte for byte (tests/test_studies.py checks it). The scans, the model, the DTM and the laser-tracker
reference are the base's.
"""
from __future__ import annotations

import json
import os
import shutil
import tomllib
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from georef_fg.errors import ConfigError, DataError
from georef_fg.sim import faults as simfaults, poses
from georef_fg.sim.config import ScenarioConfig

#: Files of a realisation dataset written anew; every other file of the base dataset is linked.
OWN_FILES = ("dataset.toml", "pose_information.csv", "truth/artificial_bad_epochs.csv")
#: Dotted scenario keys that change only what a realisation re-draws (pose information, initial pose), not the
#: world, trajectory, scans or reference.
POSE_ONLY_KEYS = ("simulation.poses.pose_information", "simulation.poses.artificial", "simulation.poses.riegl",
                  "simulation.poses.initial")


def is_pose_only_key(key: str) -> bool:
    """True for a dotted scenario key that only the pose information depends on (POSE_ONLY_KEYS or below)."""
    return any(key == k or key.startswith(k + ".") for k in POSE_ONLY_KEYS)


_TRAJECTORIES: dict[tuple[str, str, int], tuple[Any, Any]] = {}


def _trajectory(cfg: ScenarioConfig, scenario_path: str, base_seed: int) -> tuple[Any, Any]:
    """(frame, full true trajectory) of the scenario with the base seed, cached per process (a few entries)
    by what they depend on: frame, world, platform, scenario path (a CityGML world's file), seed."""
    from georef_fg.crs import make_local_frame
    from georef_fg.sim.scenarios import build_trajectory, build_world

    sim = cfg.simulation
    key = (json.dumps({"frame": sim.frame.model_dump(mode="json"), "world": sim.world.model_dump(mode="json"),
                       "platform": sim.platform.model_dump(mode="json")}, sort_keys=True),
           scenario_path, int(base_seed))
    if key not in _TRAJECTORIES:
        frame = make_local_frame(sim.frame.crs, sim.frame.origin)
        world = build_world(cfg, base_seed, Path(scenario_path), frame)
        if len(_TRAJECTORIES) >= 8:
            _TRAJECTORIES.pop(next(iter(_TRAJECTORIES)))
        _TRAJECTORIES[key] = (frame, build_trajectory(cfg, base_seed, world, frame, Path(scenario_path)))
    return _TRAJECTORIES[key]


@dataclass(frozen=True)
class PoseRealisation:
    """What one realisation draws: frame (the scenario's LocalFrame), pose information (PoseSeries of all
    epochs, world frame), its kind, and the initial pose given to the estimators (t0 (3,) world m, theta0 (3,)
    rad)."""

    frame: Any
    pose_information: poses.PoseSeries
    kind: str
    t0: np.ndarray
    theta0: np.ndarray


def redraw_pose_information(cfg: ScenarioConfig, scenario_path: str | Path, seed: int,
                            base_seed: int | None = None) -> PoseRealisation:
    """The pose information and the initial pose of realisation `seed` on the world and trajectory of
    `base_seed` (default: the scenario's seed), drawn as georef_fg.sim.scenarios.simulate draws them (the
    initial pose: truth at epoch 0 + N(0, Sigma_xx,0 * sigma_scale) with rng_for(seed, "initial"), or the
    truth / the given pose by simulation.poses.initial.mode). ConfigError when the scenario has no pose
    information."""
    from georef_fg.sim.scenarios import rng_for

    sim = cfg.simulation
    kind = sim.poses.pose_information
    if kind == "none":
        raise ConfigError("simulation.poses.pose_information is 'none': there is no pose information to "
                          "realise (use realise = \"full\")", scenario_path)
    base_seed = cfg.seed if base_seed is None else int(base_seed)
    frame, traj = _trajectory(cfg, str(Path(scenario_path).resolve()), base_seed)
    if kind == "riegl":
        src = poses.riegl_pose(traj, sim.poses.riegl, rng_for(int(seed), "riegl"))
    else:
        riegl = poses.riegl_pose(traj, sim.poses.riegl, rng_for(base_seed, "riegl"))
        src = poses.artificial_pose(riegl, sim.poses.artificial, rng_for(int(seed), "artificial"))
    ini = sim.poses.initial
    given = None
    if ini.mode == "given":
        if ini.position is None or ini.theta_deg is None:
            raise ConfigError("simulation.poses.initial: mode 'given' needs position and theta_deg", scenario_path)
        given = frame.to_local(np.asarray(ini.position, float))
    t0, th0 = poses.initial_pose(traj, ini, cfg.estimation.initial, rng_for(int(seed), "initial"), given)
    return PoseRealisation(frame, simfaults.apply_pose_outliers(src, sim.faults), kind, np.asarray(t0, float),
                           np.asarray(th0, float))


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:               # another file system, or links not permitted: a symbolic link
        os.symlink(src.resolve(), dst)


def write_pose_realisation(base_dir: str | Path, cfg: ScenarioConfig, scenario_path: str | Path,
                           out_dir: str | Path, seed: int, base_seed: int | None = None) -> Path:
    """A dataset directory `out_dir`: the base dataset with the pose information of realisation `seed`.

    base_dir: a complete simulated dataset of `cfg` (same world, platform, scanners, reference) with
    `base_seed` (default cfg.seed); its epoch count is kept. Written into a temporary sibling folder renamed
    when complete (an existing complete `out_dir` is returned as it is). Returns out_dir.
    """
    from georef_fg.io.dataset import DATASET_FILE, write_pose_csv
    from georef_fg.sim.scenarios import toml_dumps

    base, out = Path(base_dir).resolve(), Path(out_dir)
    if (out / DATASET_FILE).is_file():
        return out
    src_toml = base / DATASET_FILE
    if not src_toml.is_file():
        raise DataError(f"no {DATASET_FILE}: not a complete dataset", base)
    with src_toml.open("rb") as fh:
        doc = tomllib.load(fh)
    K = int(doc["epochs"]["count"])
    real = redraw_pose_information(cfg, scenario_path, seed, base_seed)
    frame, series, kind = real.frame, real.pose_information, real.kind
    if len(series.times_s) < K:
        raise DataError(f"the base dataset has {K} epochs, the scenario only {len(series.times_s)}", src_toml)
    times = np.asarray(series.times_s[:K], float)
    ds_times = float(doc["epochs"].get("start_time_s", 0.0)) + np.arange(K) / float(doc["epochs"]["rate_hz"])
    if not np.allclose(times, ds_times, rtol=0.0, atol=1e-9):
        raise DataError("the scenario's epoch times differ from the base dataset's (another scenario?)", src_toml)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.{uuid.uuid4().hex}.partial"
    try:
        for p in sorted(base.rglob("*")):
            rel = p.relative_to(base).as_posix()
            if p.is_file() and rel not in OWN_FILES:
                _link(p, tmp / rel)
        (tmp / "truth").mkdir(parents=True, exist_ok=True)
        write_pose_csv(tmp / "pose_information.csv", frame, times, series.t[:K], series.theta[:K])
        doc["pose_information"] = {"file": "pose_information.csv", "kind": kind}
        if kind == "artificial":
            np.savetxt(tmp / "truth" / "artificial_bad_epochs.csv", np.flatnonzero(series.bad_epochs[:K]),
                       fmt="%d", header="epoch", comments="")
        ip = doc.setdefault("initial_pose", {})
        ip["position"] = [float(v) for v in frame.to_project(real.t0)]
        ip["theta_deg"] = [float(v) for v in np.degrees(real.theta0)]
        ip["source"] = cfg.simulation.poses.initial.mode
        meta = doc.setdefault("metadata", {})
        meta["realisation"] = {"base_dataset": str(base), "base_seed": int(meta.get("seed", cfg.seed)
                                                                          if base_seed is None else base_seed),
                               "pose_seed": int(seed), "redrawn": f"pose_information ({kind}), initial_pose",
                               "linked": "all other files are hard (or symbolic) links to the base dataset's"}
        (tmp / DATASET_FILE).write_text(toml_dumps(doc) + "\n")
        try:
            os.rename(tmp, out)
        except OSError:          # another worker finished the same realisation first
            if not (out / DATASET_FILE).is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out
