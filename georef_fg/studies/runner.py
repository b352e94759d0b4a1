"""Run a study: one task per (variant, realisation) behind the concurrent.futures.Executor interface.

Executors: a local process pool (default), Dask with a running scheduler (`scheduler="tcp://host:port"`) or a
Dask LocalCluster (`dask_local=N`). Workers get plain dicts (no live objects), write their results to the
study folder (`tasks/<variant>/r<NNN>/`, finished when its `task.json` exists) and return small summaries.
Datasets (`datasets/<key>/`): with realise = "pose_information" (default) one base dataset per simulation
configuration (the scenario's seed) and per task a realisation dataset of links to it with re-drawn pose
information (georef_fg.sim.realisation); with realise = "full" one simulation per (simulation settings, seed,
epochs). The base dataset's model, DTM and tracks are parsed once per worker process (cached).
`resume=True` skips every task whose task.json exists with the same run key (settings changed since: run
again).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
import uuid
from concurrent.futures import FIRST_COMPLETED, Executor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from georef_fg.errors import ConfigError, GeorefError
from georef_fg.studies.config import (Study, base_key, load_study, realisation_key, scenario_doc_for,
                                      simulation_doc, simulation_key, validate_scenario_doc)

log = logging.getLogger(__name__)

TASK_FILE = "task.json"
#: Journal of a task's starts (task folder): where each earlier start was interrupted, what is left out.
ATTEMPTS_FILE = "attempts.json"
#: An estimator during which a task's worker died (or the study was stopped) this many times is left out of
#: the task's next start (a row with an error instead), so that a crashing estimator (e.g. a segmentation
#: fault in a compiled library) cannot stop the study or lose the task's other estimators.
CRASH_LIMIT = 2


@dataclass(frozen=True)
class StudyResult:
    out_dir: Path
    rows: list[dict[str, Any]]
    aggregates: list[dict[str, Any]]
    executed: int            # tasks run now (not resumed)
    failed: list[str]
    timings: list[dict[str, Any]] = field(default_factory=list)   # per run task (collect_timings)


# ------------------------------------------------------------------------------------------------ tasks
#: Task keys too large for plan.json / task.json (scenario documents).
_DOC_KEYS = ("scenario_doc", "sim_doc", "base_doc")


def _small(task: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in task.items() if k not in _DOC_KEYS}


def make_tasks(study: Study, out_dir: Path, realisations: int | None = None,
               epochs: int | None = None) -> list[dict[str, Any]]:
    """The task dicts (JSON-able): one per (variant, realisation).

    realise = "full": `sim_key`/`sim_doc` name the dataset simulated with the task's seed.
    realise = "pose_information": `base_key`/`base_doc`/`base_seed` name the base dataset (simulated once with
    the scenario's seed), `sim_key` the realisation dataset (the base's files linked, the pose information
    drawn with the task's seed; `sim_doc` is the variant's simulation document it is drawn from).
    """
    seeds = study.seeds(realisations)
    ep = epochs if epochs is not None else study.settings.epochs
    mode = study.settings.realise
    tasks = []
    for vi, v in enumerate(study.variants):
        doc = scenario_doc_for(study, v)
        resolved = validate_scenario_doc(doc, str(study.path)).model_dump(mode="json")   # defaults filled in
        sim_doc = simulation_doc(study, v.simulation_overrides)
        base = {}
        if mode == "pose_information":
            base_doc = simulation_doc(study, v.world_overrides)
            base = {"base_key": base_key(study, v, ep), "base_doc": base_doc,
                    "base_seed": int(validate_scenario_doc(base_doc, str(study.path)).seed)}
        for r, seed in enumerate(seeds):
            tasks.append({
                "study": study.settings.name, "variant": v.name, "variant_index": vi, "realisation": r,
                "seed": seed, "epochs": ep, "estimators": list(study.settings.estimators),
                "swept": v.swept, "overrides": v.overrides, "scenario_doc": doc, "sim_doc": sim_doc,
                "scenario_path": str(study.scenario_path), "out_dir": str(out_dir), "realise": mode, **base,
                "sim_key": (realisation_key(study, v, seed, ep) if mode == "pose_information"
                            else simulation_key(study, v, seed, ep)),
                "run_key": hashlib.sha256(json.dumps({"doc": resolved, "seed": seed, "epochs": ep,
                                                      "realise": mode, "est": list(study.settings.estimators)},
                                                     sort_keys=True, default=str).encode()).hexdigest()[:16],
                "task_dir": str(out_dir / "tasks" / v.name / f"r{r:03d}"),
            })
    return tasks


def _absolutise_paths(doc: dict[str, Any], scenario_path: Path) -> dict[str, Any]:
    """Scenario-relative file names (the CityGML world's model_path) made absolute for a copied scenario."""
    world = (doc.get("simulation") or {}).get("world") or {}
    mp = world.get("model_path")
    if isinstance(mp, str) and not mp.startswith("$") and not Path(mp).is_absolute():
        world["model_path"] = str((scenario_path.parent / mp).resolve())
    return doc


def _simulated(out: Path, key: str, doc: dict[str, Any], scenario_path: Path, seed: int,
               epochs: int | None) -> Path:
    """datasets/<key>/ simulated from `doc` with `seed` unless another task did it; written to a temporary
    folder that is renamed when complete, so concurrent workers and killed runs never see half a dataset.
    Workers that need the same dataset at the same time (e.g. the one base of a pose-realisation study) wait
    for the one that simulates it (an advisory lock file beside it) instead of simulating it twice."""
    target = out / "datasets" / key
    if (target / "dataset.toml").is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with _file_lock(target.parent / f".{key}.lock"):
        if (target / "dataset.toml").is_file():
            return target
        return _simulate_into(out, target, key, doc, scenario_path, seed, epochs)


@contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: the rename below still keeps datasets whole
        yield
        return
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _simulate_into(out: Path, target: Path, key: str, doc: dict[str, Any], scenario_path: Path, seed: int,
                   epochs: int | None) -> Path:
    from georef_fg.sim.scenarios import simulate, toml_dumps

    scen_dir = out / "scenarios"
    scen_dir.mkdir(parents=True, exist_ok=True)
    scen = scen_dir / f"{key}.toml"
    if not scen.is_file():
        doc = _absolutise_paths(json.loads(json.dumps(doc)), scenario_path)
        tmp_s = scen.with_name(f".{scen.name}.{uuid.uuid4().hex}")
        tmp_s.write_text(toml_dumps(doc) + "\n")
        os.replace(tmp_s, scen)
    tmp = target.parent / f".{target.name}.{uuid.uuid4().hex}.partial"
    written = Path(simulate(scen, tmp, seed=seed, epochs=epochs, progress=False))
    try:
        os.rename(written, target)
    except OSError:  # another worker finished the same dataset first
        shutil.rmtree(written, ignore_errors=True)
        if not (target / "dataset.toml").is_file():
            raise
    return target


def ensure_dataset(task: dict[str, Any], timings: dict[str, float] | None = None) -> tuple[Path, Path | None]:
    """(the task's dataset, its base dataset or None), made now unless another task did it.

    realise = "full": the scenario simulated with the task's seed. realise = "pose_information": the base
    dataset (simulated once, the scenario's seed) and the realisation dataset beside it (links + the pose
    information re-drawn with the task's seed, georef_fg.sim.realisation). `timings` gets simulate_s and
    realise_s (0 when the dataset existed)."""
    timings = {} if timings is None else timings
    out = Path(task["out_dir"])
    scen_path = Path(task["scenario_path"])
    t0 = time.perf_counter()
    if task.get("realise", "full") == "full":
        ds = _simulated(out, task["sim_key"], task.get("sim_doc", task["scenario_doc"]), scen_path, task["seed"],
                        task["epochs"])
        timings["simulate_s"] = time.perf_counter() - t0
        return ds, None
    from georef_fg.sim.realisation import write_pose_realisation

    base = _simulated(out, task["base_key"], task["base_doc"], scen_path, task["base_seed"], task["epochs"])
    t1 = time.perf_counter()
    timings["simulate_s"] = t1 - t0
    target = out / "datasets" / task["sim_key"]
    if not (target / "dataset.toml").is_file():
        cfg = validate_scenario_doc(task["sim_doc"], task["scenario_path"])
        write_pose_realisation(base, cfg, scen_path, target, task["seed"], base_seed=task["base_seed"])
    timings["realise_s"] = time.perf_counter() - t1
    return target, base


@lru_cache(maxsize=4)
def _cached_dataset(path: str, epochs: int | None):
    """The parsed dataset (model, DTM, tracks), once per worker process and dataset."""
    from georef_fg.io.dataset import load_dataset

    return load_dataset(Path(path), epochs=epochs)


def realised_dataset(path: Path, base: Path, epochs: int | None):
    """A realisation dataset read on top of its base's parsed one (model, DTM, scanners, reference, truth
    and initial pose cached per worker): only its pose information and metadata are read. Gives the same
    Dataset as load_dataset(path, epochs) (tests/test_studies.py), without re-parsing the model."""
    import dataclasses
    import tomllib

    from georef_fg.conventions import Pose
    from georef_fg.io.dataset import DATASET_FILE, read_pose_csv

    b = _cached_dataset(str(base), epochs)
    with (Path(path) / DATASET_FILE).open("rb") as fh:
        doc = tomllib.load(fh)
    pi = doc["pose_information"]
    track = read_pose_csv(Path(path) / pi["file"], b.frame, str(pi.get("kind", "gnss_imu")))
    dt = 1.0 / b.rate_hz if b.rate_hz else (float(np.median(np.diff(b.epoch_times_s)))
                                            if b.n_epochs > 1 else 1.0)
    keep = track.times_s <= float(b.epoch_times_s[-1]) + 0.5 * dt
    track = dataclasses.replace(track, times_s=track.times_s[keep], t=track.t[keep], theta=track.theta[keep])
    meta = {k: v for k, v in (doc.get("metadata") or {}).items() if not k.startswith("initial_")}
    meta.update({k: v for k, v in b.metadata.items() if k.startswith("initial_")})   # velocities: the base's
    ip = doc["initial_pose"]
    initial = Pose(b.frame.to_local(np.asarray(ip["position"], float)), np.radians(np.asarray(ip["theta_deg"], float)))
    est = doc.get("estimation", {}).get("file")
    return dataclasses.replace(b, root=Path(path), pose_info=track, metadata=meta, initial_pose=initial,
                               estimation_config_path=None if est is None else Path(path) / est)


_PREPARED: dict[tuple[str, int | None, float], tuple[list[Any], Any]] = {}


def prepared_epochs(dataset: Any, base: Path, cfg: Any, epochs: int | None) -> tuple[list[Any], Any]:
    """pipeline.prepare_epochs_with_stats(dataset, cfg, epochs) for a realisation dataset: the scan part
    (read, calibrate, voxel-subsample; ~5 s for the canyon) is done once per worker and base dataset, the
    realisation's pose information is attached per task the way prepare_epochs_with_stats does it. Equal to
    the uncached call (tests/test_studies.py). PreprocessStats.preprocess_s: the time spent now."""
    import dataclasses

    from georef_fg.config import deg
    from georef_fg.estimators.base import PoseObservation
    from georef_fg.pipeline import _pose_track_at, prepare_epochs_with_stats

    t0 = time.perf_counter()
    key = (str(base), epochs, float(cfg.assignment.voxel_size_m))
    if key not in _PREPARED:
        if len(_PREPARED) >= 2:
            _PREPARED.pop(next(iter(_PREPARED)))
        no_pose = cfg.model_copy(update={"use_pose_information": False})
        _PREPARED[key] = prepare_epochs_with_stats(_cached_dataset(str(base), epochs), no_pose, epochs)
    eps, stats = _PREPARED[key]
    if cfg.use_pose_information and getattr(dataset, "pose_info", None) is not None and eps:
        pose_t, pose_th = _pose_track_at(dataset.pose_info, np.array([e.time_s for e in eps], dtype=float))
        sp, so = cfg.measurement.sigma_position_m, deg(cfg.measurement.sigma_orientation_deg)
        eps = [dataclasses.replace(e, pose_obs=PoseObservation(t=pose_t[k].copy(), theta=pose_th[k].copy(),
                                                               sigma_position_m=sp, sigma_orientation_rad=so))
               for k, e in enumerate(eps)]
    else:
        eps = list(eps)
    return eps, dataclasses.replace(stats, preprocess_s=time.perf_counter() - t0)


def _rows_from_summary(task: dict[str, Any], summary: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per estimator of a task's summary. An estimator that stopped early (complete = false: its
    RMSE covers only the epochs before it stopped) gets an `error` ("incomplete: ..."), so that it is left
    out of the aggregates like a failed one and reported."""
    rows = []
    n_epochs = (summary.get("preprocess") or {}).get("epochs")
    for name, e in (summary.get("estimators") or {}).items():
        r = e.get("rmse_m") or {}
        error = e.get("error")
        if error is None and e.get("complete") is False:
            why = (e.get("diagnostics") or {}).get("error") or "stopped early"
            error = f"incomplete: {e.get('epochs')} of {n_epochs} epochs ({why})"
        rows.append({"variant": task["variant"], "realisation": task["realisation"], "seed": task["seed"],
                     "estimator": name, **{f"swept.{k}": v for k, v in task["swept"].items()},
                     "rmse_east": r.get("east"), "rmse_north": r.get("north"), "rmse_up": r.get("up"),
                     "rmse_horizontal": r.get("horizontal"), "rmse_3d": r.get("3d"),
                     "nees_share_95": e.get("nees_share_95"), "runtime_s": e.get("runtime_s"),
                     "epochs": e.get("epochs"), "error": error})
    return rows


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """Worker entry point: simulate or realise the dataset (cached), run the estimators, write task.json;
    returns its content. A finished task (task.json present, same run key) is returned as it is, without
    running anything; a stale one (other settings) is removed and run again.

    task.json: the task (without its scenario documents), the rows, error, wall_s, pid, run_id and `timings`
    (s): simulate_s, realise_s, load_s (dataset parse, ~0 when cached), preprocess_s, estimators {name:
    runtime}, run_s (pipeline.run in all), wall_s. The task folder keeps summary.json and the trajectory CSVs
    (no covariances, TUM files, checkpoints; the pipeline writes no figures, clouds or report). Left out
    because a study uses neither: epoch checkpoints and the per-epoch degeneracy analysis."""
    task_dir = Path(task["task_dir"])
    done = task_dir / TASK_FILE
    if done.is_file():
        if _finished(task, warn=False):
            return json.loads(done.read_text())
        shutil.rmtree(task_dir)          # stale: left by other settings of this task (run_study warned)
    from georef_fg.io.results import atomic_write_text
    from georef_fg.pipeline import run

    t0 = time.perf_counter()
    timings: dict[str, Any] = {}
    attempt = start_attempt(task)
    ds_path, base = ensure_dataset(task, timings)
    t1 = time.perf_counter()
    dataset = (_cached_dataset(str(ds_path), task["epochs"]) if base is None
               else realised_dataset(ds_path, base, task["epochs"]))
    t2 = time.perf_counter()
    timings["load_s"] = t2 - t1
    cfg = validate_scenario_doc(task["scenario_doc"], task["scenario_path"]).estimation
    if getattr(cfg, "checkpoint_every_epochs", 0):   # a task is resumed whole: no epoch checkpoints
        cfg = cfg.model_copy(update={"checkpoint_every_epochs": 0})
    try:
        prepared = None if base is None else prepared_epochs(dataset, base, cfg, task["epochs"])
        names = [e for e in task["estimators"] if e not in attempt["skipped"]]
        if names:
            # resume: a start after an interrupted one keeps the estimators that one finished (pipeline
            # completion records in .checkpoints/), the first start begins afresh
            res = run(dataset, cfg, names, task_dir, epochs=task["epochs"], progress=False,
                      dataset_path=ds_path, seed=task["seed"], prepared=prepared, degeneracy=False,
                      resume=attempt["attempt"] > 1)
            summary, error = res.summary, None
        else:
            summary, error = {"estimators": {}}, None
    except GeorefError as e:
        summary, error = {"estimators": {}}, str(e)
    for name in attempt["skipped"]:
        n = attempt["interrupted_in"][name]
        summary["estimators"][name] = {"error": f"left out: the task's worker process died (or the study was "
                                                f"stopped) {n} times while running {name}"}
    timings["run_s"] = time.perf_counter() - t2
    timings["preprocess_s"] = summary.get("preprocess_s")
    timings["estimators"] = {k: e.get("runtime_s") for k, e in summary["estimators"].items() if k != "pose"}
    for p in list(task_dir.glob("covariance_*.npy")) + list(task_dir.glob("trajectory_*.tum")):
        p.unlink(missing_ok=True)   # large; the CSVs and summary.json stay
    shutil.rmtree(task_dir / ".checkpoints", ignore_errors=True)
    timings["wall_s"] = time.perf_counter() - t0
    out = {"task": _small(task), "rows": _rows_from_summary(task, summary), "error": error,
           "wall_s": timings["wall_s"], "timings": timings, "pid": os.getpid(), "run_id": uuid.uuid4().hex,
           "attempt": attempt["attempt"], "interrupted_in": attempt["interrupted_in"]}
    atomic_write_text(done, json.dumps(out, indent=1, allow_nan=False, default=str))
    return out


def start_attempt(task: dict[str, Any]) -> dict[str, Any]:
    """Record a start of the task in its ATTEMPTS_FILE and return it: {attempt (1, 2, ...), interrupted_in
    {estimator: times}, skipped [estimators left out]}.

    A start that finds an earlier start (no task.json: that one's process died or the study was stopped)
    charges the interruption to the first of the task's estimators, in order, that has no completion record
    (the pipeline writes one per finished estimator) and is not left out already: the estimator it was
    running. An estimator charged CRASH_LIMIT times is left out from then on."""
    from georef_fg.io.results import atomic_write_text
    from georef_fg.pipeline import CHECKPOINT_DIR

    task_dir = Path(task["task_dir"])
    task_dir.mkdir(parents=True, exist_ok=True)
    path = task_dir / ATTEMPTS_FILE
    try:
        journal = json.loads(path.read_text()) if path.is_file() else []
    except (OSError, json.JSONDecodeError):
        journal = []
    last = journal[-1] if journal else {"interrupted_in": {}, "skipped": []}
    counts = dict(last.get("interrupted_in") or {})
    skipped = list(last.get("skipped") or [])
    at = None
    if journal:
        ck = task_dir / CHECKPOINT_DIR
        at = next((e for e in task["estimators"] if e not in skipped and not (ck / f"{e}.json").is_file()), None)
        if at is not None:
            counts[at] = counts.get(at, 0) + 1
            if counts[at] >= CRASH_LIMIT:
                skipped.append(at)
                log.warning("task %s/r%03d: %s left out (interrupted %d times in it)", task["variant"],
                            task["realisation"], at, counts[at])
    entry = {"attempt": len(journal) + 1, "pid": os.getpid(), "previous_interrupted_in": at,
             "interrupted_in": counts, "skipped": skipped}
    atomic_write_text(path, json.dumps(journal + [entry], indent=1))
    return entry


# -------------------------------------------------------------------------------------------- executors
@contextmanager
def make_executor(scheduler: str | None = None, dask_local: int | None = None,
                  workers: int | None = None) -> Iterator[Executor]:
    """A concurrent.futures.Executor: Dask client on `scheduler`, a Dask LocalCluster of `dask_local`
    workers (one thread each), or a local process pool of `workers` (default: CPU count; a CrashSafePool: a
    worker that dies fails only its own task, which run_study then submits again)."""
    if scheduler is not None or dask_local is not None:
        try:
            from distributed import Client, LocalCluster
        except ImportError as e:  # pragma: no cover - dask is an extra
            raise ConfigError(f"Dask is not installed ({e}); pip install 'georef_fg[studies]'", "--scheduler")
        cluster = None
        if scheduler is not None:
            client = Client(scheduler, timeout=30)
        else:
            cluster = LocalCluster(n_workers=int(dask_local), threads_per_worker=1, processes=True,
                                   dashboard_address=None)
            client = Client(cluster)
        try:
            yield client.get_executor()
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    else:
        from georef_fg.studies.pool import CrashSafePool

        with CrashSafePool(max_workers=workers or os.cpu_count() or 1) as ex:
            yield ex


# --------------------------------------------------------------------------------------------------- run
def collect_rows(out_dir: Path, tasks: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[str]]:
    rows, failed = [], []
    for t in tasks:
        p = Path(t["task_dir"]) / TASK_FILE
        if not p.is_file():
            failed.append(f"{t['variant']}/r{t['realisation']:03d}: not finished")
            continue
        d = json.loads(p.read_text())
        if d.get("error"):
            failed.append(f"{t['variant']}/r{t['realisation']:03d}: {d['error']}")
        rows.extend(d["rows"])
    return rows, failed


def collect_timings(tasks: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per run task (not the copies of identical runs): variant, realisation and its task.json timings
    flattened (simulate_s, realise_s, load_s, preprocess_s, <estimator>_s, run_s, wall_s)."""
    out = []
    for t in tasks:
        p = Path(t["task_dir"]) / TASK_FILE
        if not p.is_file():
            continue
        d = json.loads(p.read_text())
        tm = d.get("timings")
        if not tm or d.get("same_run_as"):
            continue
        row = {"variant": t["variant"], "realisation": t["realisation"], "pid": d.get("pid")}
        row.update({k: v for k, v in tm.items() if k != "estimators"})
        row.update({f"{k}_s": v for k, v in (tm.get("estimators") or {}).items()})
        out.append(row)
    return out


def run_study(study_path: str | Path, out_dir: str | Path, executor: Executor | None = None, *,
              realisations: int | None = None, epochs: int | None = None, resume: bool = False,
              progress: bool = False) -> StudyResult:
    """Run (or resume) a study into out_dir; writes study.json, study.csv, aggregates, figures, study.html."""
    from georef_fg.studies.outputs import write_outputs

    study = load_study(study_path)
    out = Path(out_dir).resolve()
    tasks = make_tasks(study, out, realisations, epochs)
    tasks_dir = out / "tasks"
    if tasks_dir.exists() and any(tasks_dir.rglob(TASK_FILE)) and not resume:
        raise ConfigError("the study folder holds finished tasks: use --resume to continue, or another --out",
                          out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "plan.json").write_text(json.dumps({"study": str(study.path), "realise": study.settings.realise,
                                               "tasks": [_small(t) for t in tasks]}, indent=1, default=str))
    # tasks with the same effective scenario, seed and estimators (e.g. a one-at-a-time sweep passing through
    # the base value) are run once; the others get a copy of its rows
    groups: dict[str, list[dict[str, Any]]] = {}
    for t in tasks:
        groups.setdefault(t["run_key"], []).append(t)
    # realisation by realisation (all variants of r before r + 1): a study stopped early holds whole
    # realisations, which `--resume --realisations N` can summarise (realisation r's seed does not depend on N)
    todo = sorted((m[0] for m in groups.values() if not any(_finished(t) for t in m)),
                  key=lambda t: (t["realisation"], t["variant_index"]))
    log.info("%d tasks (%d distinct runs), %d to run", len(tasks), len(groups), len(todo))
    executed = 0
    if todo:
        with (_nullcontext(executor) if executor is not None else make_executor()) as ex:
            futures = {ex.submit(run_task, t): t for t in todo}
            starts = {t["task_dir"]: 1 for t in todo}
            bar = _bar(progress, len(todo), study.settings.name)
            try:
                while futures:
                    done, _ = wait(futures, return_when=FIRST_COMPLETED)
                    for f in done:
                        t = futures.pop(f)
                        try:
                            f.result()
                            executed += 1
                        except Exception as e:  # noqa: BLE001 - one task must not lose the study
                            limit = CRASH_LIMIT * len(t["estimators"]) + 1
                            if _worker_died(e) and starts[t["task_dir"]] < limit:
                                # run_task resumes it and leaves out an estimator that keeps killing it
                                starts[t["task_dir"]] += 1
                                log.warning("task %s/r%03d: %s; submitted again", t["variant"], t["realisation"],
                                            e)
                                try:
                                    futures[ex.submit(run_task, t)] = t
                                    continue
                                except Exception as e2:  # noqa: BLE001 - e.g. a broken foreign executor
                                    e = e2
                            log.error("task %s/r%03d failed: %s", t["variant"], t["realisation"], e)
                        bar.update(1)
            finally:
                bar.close()
    for members in groups.values():
        src = next((t for t in members if _finished(t)), None)
        if src is not None:
            for t in members:
                if not _finished(t):
                    complete_duplicate(t, src)
    rows, failed = collect_rows(out, tasks)
    timings = collect_timings(tasks)
    aggregates = write_outputs(out, study, tasks, rows, failed, timings)
    return StudyResult(out, rows, aggregates, executed, failed, timings)


def _worker_died(e: BaseException) -> bool:
    """The task's worker process died (CrashSafePool, a broken ProcessPoolExecutor, Dask's KilledWorker)."""
    from concurrent.futures.process import BrokenProcessPool

    from georef_fg.studies.pool import WorkerCrashed

    return isinstance(e, (WorkerCrashed, BrokenProcessPool)) or type(e).__name__ == "KilledWorker"


def _finished(task: dict[str, Any], warn: bool = True) -> bool:
    """A task.json of THIS task: the same run_key (effective scenario, seed, epochs, estimators). One left by
    an earlier version of the study file (a variant's settings changed, then --resume) is stale: the task is
    run again (warned), not silently kept."""
    f = Path(task["task_dir"]) / TASK_FILE
    if not f.is_file():
        return False
    try:
        old = (json.loads(f.read_text()).get("task") or {}).get("run_key")
    except (OSError, ValueError):
        old = None
    if old is not None and old != task["run_key"]:
        if warn:
            log.warning("task %s/r%03d: its settings changed since it ran (run key %s, now %s): run again",
                        task["variant"], task["realisation"], old, task["run_key"])
        return False
    return True


def complete_duplicate(task: dict[str, Any], source: dict[str, Any]) -> None:
    """task.json of `task` from the finished `source` task with the same run_key (rows relabelled)."""
    from georef_fg.io.results import atomic_write_text

    d = json.loads((Path(source["task_dir"]) / TASK_FILE).read_text())
    rows = []
    for r in d["rows"]:
        r = {k: v for k, v in r.items() if not k.startswith("swept.")}
        r.update(variant=task["variant"], realisation=task["realisation"], seed=task["seed"],
                 **{f"swept.{k}": v for k, v in task["swept"].items()})
        rows.append(r)
    out = {"task": _small(task), "rows": rows, "error": d.get("error"),
           "wall_s": 0.0, "pid": os.getpid(), "run_id": uuid.uuid4().hex, "same_run_as": source["task_dir"]}
    atomic_write_text(Path(task["task_dir"]) / TASK_FILE, json.dumps(out, indent=1, allow_nan=False, default=str))


@contextmanager
def _nullcontext(x):
    yield x


def _bar(enabled: bool, total: int, desc: str):
    if enabled:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit="task")

    class _Null:
        def update(self, n=1):
            pass

        def close(self):
            pass

    return _Null()


def run_study_from_cli(study: Path, out: Path, scheduler: str | None = None, dask_local: int | None = None,
                       workers: int | None = None, realisations: int | None = None, epochs: int | None = None,
                       resume: bool = False, progress: bool = True) -> StudyResult:
    """`georef-fg study`: run, then print the aggregate table and the paths."""
    from georef_fg.studies.outputs import estimator_errors, format_aggregates, format_timings, timing_medians

    with make_executor(scheduler, dask_local, workers) as ex:
        res = run_study(study, out, ex, realisations=realisations, epochs=epochs, resume=resume,
                        progress=progress)
    print(format_aggregates(res.aggregates))
    print(format_timings(timing_medians(res.timings)))
    for (est, err), n in estimator_errors(res.rows).items():
        print(f"warning: {est} failed in {n} task(s): {err}")
    print(f"study written to {res.out_dir} (study.json, study.csv, aggregates.csv, study.html); "
          f"{res.executed} tasks run now")
    if res.failed:
        raise GeorefError("; ".join(res.failed[:5]) + (" ..." if len(res.failed) > 5 else ""),
                          res.out_dir / "study.json")
    return res
