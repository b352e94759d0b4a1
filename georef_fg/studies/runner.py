"""Run a study: one task per (variant, realisation) behind the concurrent.futures.Executor interface.

Executors: a local process pool (default), Dask with a running scheduler (`scheduler="tcp://host:port"`) or a
Dask LocalCluster (`dask_local=N`). Workers get plain dicts (no live objects), write their results to the
study folder (`tasks/<variant>/r<NNN>/`, finished when its `task.json` exists) and return small summaries.
Datasets are simulated once per (simulation settings, seed, epochs) into `datasets/<key>/` and parsed once
per worker process (cached). `resume=True` skips every task whose task.json exists.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
import uuid
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterator

from georef_fg.errors import ConfigError, GeorefError
from georef_fg.studies.config import (Study, load_study, scenario_doc_for, simulation_key,
                                      validate_scenario_doc)

log = logging.getLogger(__name__)

TASK_FILE = "task.json"


@dataclass(frozen=True)
class StudyResult:
    out_dir: Path
    rows: list[dict[str, Any]]
    aggregates: list[dict[str, Any]]
    executed: int            # tasks run now (not resumed)
    failed: list[str]


# ------------------------------------------------------------------------------------------------ tasks
def make_tasks(study: Study, out_dir: Path, realisations: int | None = None,
               epochs: int | None = None) -> list[dict[str, Any]]:
    """The task dicts (JSON-able): one per (variant, realisation)."""
    seeds = study.seeds(realisations)
    ep = epochs if epochs is not None else study.settings.epochs
    tasks = []
    for vi, v in enumerate(study.variants):
        doc = scenario_doc_for(study, v)
        resolved = validate_scenario_doc(doc, str(study.path)).model_dump(mode="json")   # defaults filled in
        for r, seed in enumerate(seeds):
            tasks.append({
                "study": study.settings.name, "variant": v.name, "variant_index": vi, "realisation": r,
                "seed": seed, "epochs": ep, "estimators": list(study.settings.estimators),
                "swept": v.swept, "overrides": v.overrides, "scenario_doc": doc,
                "scenario_path": str(study.scenario_path), "out_dir": str(out_dir),
                "sim_key": simulation_key(study, v, seed, ep),
                "run_key": hashlib.sha256(json.dumps({"doc": resolved, "seed": seed, "epochs": ep,
                                                      "est": list(study.settings.estimators)},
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


def ensure_dataset(task: dict[str, Any]) -> Path:
    """The task's simulated dataset (simulated now unless another task did it; written to a temporary
    folder that is renamed when complete, so concurrent workers and killed runs never see half a dataset)."""
    from georef_fg.sim.scenarios import simulate, toml_dumps

    out = Path(task["out_dir"])
    target = out / "datasets" / task["sim_key"]
    if (target / "dataset.toml").is_file():
        return target
    scen_dir = out / "scenarios"
    scen_dir.mkdir(parents=True, exist_ok=True)
    scen = scen_dir / f"{task['sim_key']}.toml"
    if not scen.is_file():
        doc = _absolutise_paths(json.loads(json.dumps(task["scenario_doc"])), Path(task["scenario_path"]))
        tmp_s = scen.with_name(f".{scen.name}.{uuid.uuid4().hex}")
        tmp_s.write_text(toml_dumps(doc) + "\n")
        os.replace(tmp_s, scen)
    tmp = target.parent / f".{target.name}.{uuid.uuid4().hex}.partial"
    written = Path(simulate(scen, tmp, seed=task["seed"], epochs=task["epochs"], progress=False))
    try:
        os.rename(written, target)
    except OSError:  # another worker finished the same dataset first
        shutil.rmtree(written, ignore_errors=True)
        if not (target / "dataset.toml").is_file():
            raise
    return target


@lru_cache(maxsize=4)
def _cached_dataset(path: str, epochs: int | None):
    """The parsed dataset (model, DTM, tracks), once per worker process and dataset."""
    from georef_fg.io.dataset import load_dataset

    return load_dataset(Path(path), epochs=epochs)


def _rows_from_summary(task: dict[str, Any], summary: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    for name, e in (summary.get("estimators") or {}).items():
        r = e.get("rmse_m") or {}
        rows.append({"variant": task["variant"], "realisation": task["realisation"], "seed": task["seed"],
                     "estimator": name, **{f"swept.{k}": v for k, v in task["swept"].items()},
                     "rmse_east": r.get("east"), "rmse_north": r.get("north"), "rmse_up": r.get("up"),
                     "rmse_horizontal": r.get("horizontal"), "rmse_3d": r.get("3d"),
                     "nees_share_95": e.get("nees_share_95"), "runtime_s": e.get("runtime_s"),
                     "error": e.get("error")})
    return rows


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """Worker entry point: simulate (cached), run the estimators, write task.json; returns its content.
    A finished task (task.json present) is returned as it is, without running anything."""
    task_dir = Path(task["task_dir"])
    done = task_dir / TASK_FILE
    if done.is_file():
        return json.loads(done.read_text())
    from georef_fg.io.results import atomic_write_text
    from georef_fg.pipeline import run

    t0 = time.perf_counter()
    ds_path = ensure_dataset(task)
    dataset = _cached_dataset(str(ds_path), task["epochs"])
    cfg = validate_scenario_doc(task["scenario_doc"], task["scenario_path"]).estimation
    try:
        res = run(dataset, cfg, task["estimators"], task_dir, epochs=task["epochs"], progress=False,
                  dataset_path=ds_path, seed=task["seed"])
        summary, error = res.summary, None
    except GeorefError as e:
        summary, error = {"estimators": {}}, str(e)
    for p in list(task_dir.glob("covariance_*.npy")) + list(task_dir.glob("trajectory_*.tum")):
        p.unlink(missing_ok=True)   # large; the CSVs and summary.json stay
    shutil.rmtree(task_dir / ".checkpoints", ignore_errors=True)
    out = {"task": {k: v for k, v in task.items() if k != "scenario_doc"}, "rows": _rows_from_summary(task, summary),
           "error": error, "wall_s": time.perf_counter() - t0, "pid": os.getpid(), "run_id": uuid.uuid4().hex}
    atomic_write_text(done, json.dumps(out, indent=1, allow_nan=False, default=str))
    return out


# -------------------------------------------------------------------------------------------- executors
@contextmanager
def make_executor(scheduler: str | None = None, dask_local: int | None = None,
                  workers: int | None = None) -> Iterator[Executor]:
    """A concurrent.futures.Executor: Dask client on `scheduler`, a Dask LocalCluster of `dask_local`
    workers (one thread each), or a local process pool of `workers` (default: CPU count)."""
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
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=workers or os.cpu_count() or 1,
                                 mp_context=mp.get_context("spawn")) as ex:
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
    (out / "plan.json").write_text(json.dumps({"study": str(study.path), "tasks": [
        {k: v for k, v in t.items() if k != "scenario_doc"} for t in tasks]}, indent=1, default=str))
    # tasks with the same effective scenario, seed and estimators (e.g. a one-at-a-time sweep passing through
    # the base value) are run once; the others get a copy of its rows
    groups: dict[str, list[dict[str, Any]]] = {}
    for t in tasks:
        groups.setdefault(t["run_key"], []).append(t)
    todo = [m[0] for m in groups.values() if not any(_finished(t) for t in m)]
    log.info("%d tasks (%d distinct runs), %d to run", len(tasks), len(groups), len(todo))
    executed = 0
    if todo:
        with (_nullcontext(executor) if executor is not None else make_executor()) as ex:
            futures = {ex.submit(run_task, t): t for t in todo}
            bar = _bar(progress, len(todo), study.settings.name)
            try:
                for f in as_completed(futures):
                    t = futures[f]
                    try:
                        f.result()
                        executed += 1
                    except Exception as e:  # noqa: BLE001 - one task must not lose the study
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
    aggregates = write_outputs(out, study, tasks, rows, failed)
    return StudyResult(out, rows, aggregates, executed, failed)


def _finished(task: dict[str, Any]) -> bool:
    return (Path(task["task_dir"]) / TASK_FILE).is_file()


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
    out = {"task": {k: v for k, v in task.items() if k != "scenario_doc"}, "rows": rows, "error": d.get("error"),
           "wall_s": 0.0, "pid": os.getpid(), "run_id": uuid.uuid4().hex, "same_run_as": source["task_dir"]}
    atomic_write_text(Path(task["task_dir"]) / TASK_FILE, json.dumps(out, indent=1, allow_nan=False, default=str))


def estimator_errors(rows: list[dict[str, Any]]) -> dict[tuple[str, str], int]:
    """(estimator, error message) -> number of tasks in which that estimator failed so."""
    out: dict[tuple[str, str], int] = {}
    for r in rows:
        if r.get("error"):
            k = (r["estimator"], str(r["error"]))
            out[k] = out.get(k, 0) + 1
    return out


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
    from georef_fg.studies.outputs import format_aggregates

    with make_executor(scheduler, dask_local, workers) as ex:
        res = run_study(study, out, ex, realisations=realisations, epochs=epochs, resume=resume,
                        progress=progress)
    print(format_aggregates(res.aggregates))
    for (est, err), n in estimator_errors(res.rows).items():
        print(f"warning: {est} failed in {n} task(s): {err}")
    print(f"study written to {res.out_dir} (study.json, study.csv, aggregates.csv, study.html); "
          f"{res.executed} tasks run now")
    if res.failed:
        raise GeorefError("; ".join(res.failed[:5]) + (" ..." if len(res.failed) > 5 else ""),
                          res.out_dir / "study.json")
    return res
