"""Studies: validation, seeds, process pool vs Dask (LocalCluster and a scheduler with two workers), resume."""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from georef_fg.errors import ConfigError
from georef_fg.studies.config import load_study
from georef_fg.studies.outputs import aggregate
from georef_fg.studies.runner import TASK_FILE, make_executor, run_study

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "urban_canyon_artificial.toml"
BIN = Path(sys.executable).parent

STUDY = f"""
[study]
name = "mini"
scenario = "{SCENARIO}"
estimators = ["lkf", "iekf"]
realisations = 3
master_seed = 7
epochs = 8

[variants.base]
[variants.tight]
"estimation.measurement.sigma_ls_model_m" = 0.1
"""
NUMBERS = ("rmse_east", "rmse_north", "rmse_up", "rmse_3d", "nees_share_95")


def _write(tmp: Path, text: str = STUDY) -> Path:
    p = tmp / "study.toml"
    p.write_text(text)
    return p


def _numbers(rows):
    return sorted((r["variant"], r["seed"], r["estimator"], *[r[k] for k in NUMBERS]) for r in rows)


def test_study_validation_and_seeds(tmp_path):
    study = load_study(_write(tmp_path))
    assert [v.name for v in study.variants] == ["base", "tight"]
    seeds = study.seeds()
    expect = [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(7).spawn(3)]
    assert seeds == expect and len(set(seeds)) == 3
    sweep = STUDY + '\n[sweeps]\n"estimation.assignment.gate_k_sigma" = [2.0, 3.0]\n'
    s2 = load_study(_write(tmp_path, sweep))
    assert [v.name for v in s2.variants] == ["base__gate_k_sigma=2.0", "base__gate_k_sigma=3.0",
                                             "tight__gate_k_sigma=2.0", "tight__gate_k_sigma=3.0"]
    assert s2.variants[3].overrides == {"estimation.measurement.sigma_ls_model_m": 0.1,
                                        "estimation.assignment.gate_k_sigma": 3.0}
    with pytest.raises(ConfigError, match="estimation.measurement.sigma_typo"):
        load_study(_write(tmp_path, STUDY + '"estimation.measurement.sigma_typo" = 1.0\n'))
    with pytest.raises(ConfigError, match="sigma_ls_model_m"):      # validated as a scenario: must be > 0
        load_study(_write(tmp_path, STUDY.replace("= 0.1", "= -1.0")))
    with pytest.raises(ConfigError, match="unknown estimator"):
        load_study(_write(tmp_path, STUDY.replace('"iekf"]', '"iekff"]')))


def test_aggregate_closed_form():
    rows = [{"variant": "a", "estimator": "lkf", "rmse_east": x, "rmse_north": None, "rmse_up": None,
             "rmse_horizontal": None, "rmse_3d": None, "nees_share_95": None, "runtime_s": 1.0}
            for x in (1.0, 2.0, 3.0, 4.0)]
    a = next(x for x in aggregate(rows) if x["metric"] == "rmse_east")
    assert a["n"] == 4 and a["mean"] == 2.5 and a["median"] == 2.5
    assert a["std"] == pytest.approx(np.std([1, 2, 3, 4], ddof=1))
    assert a["p2_5"] == pytest.approx(np.percentile([1, 2, 3, 4], 2.5))


@pytest.fixture(scope="module")
def pool_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("study_pool")
    study = _write(tmp)
    with make_executor(workers=2) as ex:
        res = run_study(study, tmp / "out", ex)
    return study, res


@pytest.mark.slow
def test_pool_and_dask_local_cluster_identical(pool_run, tmp_path):
    study, res = pool_run
    assert not res.failed and res.executed == 6
    assert len(res.rows) == 6 * 3                          # pose + lkf + iekf per task
    out = res.out_dir
    for f in ("study.json", "study.csv", "aggregates.csv", "study.html", "figures/boxes.png"):
        assert (out / f).is_file(), f
    doc = json.loads((out / "study.json").read_text())
    assert doc["seeds"] == sorted(load_study(study).seeds())
    with make_executor(dask_local=2) as ex:
        res2 = run_study(study, tmp_path / "out", ex)
    assert not res2.failed
    assert _numbers(res2.rows) == _numbers(res.rows)       # bit-identical, independent simulations


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _copy_datasets(src: Path, dst: Path) -> None:
    """Reuse the simulated datasets (the executor, not the simulator, is under test here)."""
    dst.mkdir(parents=True)
    shutil.copytree(src / "datasets", dst / "datasets")
    shutil.copytree(src / "scenarios", dst / "scenarios")


@pytest.mark.slow
def test_dask_scheduler_with_two_workers(pool_run, tmp_path):
    study, res = pool_run
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen([str(BIN / "dask"), "worker", addr, "--nworkers", "1", "--nthreads", "1",
                                           "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          env=env))
        from distributed import Client

        with Client(addr, timeout=60) as c:
            c.wait_for_workers(2, timeout=120)
            assert len(c.scheduler_info()["workers"]) == 2
        out = tmp_path / "out"
        _copy_datasets(res.out_dir, out)
        with make_executor(scheduler=addr) as ex:
            res3 = run_study(study, out, ex)
        assert not res3.failed and res3.executed == 6
        assert _numbers(res3.rows) == _numbers(res.rows)
        pids = {json.loads(p.read_text())["pid"] for p in out.rglob(TASK_FILE)}
        assert os.getpid() not in pids                     # ran in the dask workers
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


@pytest.mark.slow
def test_resume_after_kill(pool_run, tmp_path):
    study, res = pool_run
    out = tmp_path / "out"
    _copy_datasets(res.out_dir, out)
    cmd = [str(BIN / "georef-fg"), "study", str(study), "--out", str(out), "--workers", "1", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                            env={**os.environ, "MPLBACKEND": "Agg"})
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and len(list(out.rglob(TASK_FILE))) < 2 and proc.poll() is None:
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGKILL)                # the study and its pool workers
    finally:
        proc.wait(timeout=30)
    finished = {p: json.loads(p.read_text())["run_id"] for p in out.rglob(TASK_FILE)}
    assert 2 <= len(finished) < 6, "the kill must land mid-way"
    assert not (out / "study.json").exists()
    with pytest.raises(ConfigError, match="--resume"):
        run_study(study, out)
    with make_executor(workers=2) as ex:
        res4 = run_study(study, out, ex, resume=True)
    assert res4.executed == 6 - len(finished)
    for p, run_id in finished.items():                     # finished tasks were not run again
        assert json.loads(p.read_text())["run_id"] == run_id
    assert _numbers(res4.rows) == _numbers(res.rows)


class _FakeExecutor:
    """Records the submitted tasks and finishes each with a task.json of known numbers (no simulation)."""

    def __init__(self):
        self.submitted = []

    def submit(self, fn, task):
        from concurrent.futures import Future

        from georef_fg.io.results import atomic_write_text

        self.submitted.append(task)
        row = {"variant": task["variant"], "realisation": task["realisation"], "seed": task["seed"],
               "estimator": "lkf", **{f"swept.{k}": v for k, v in task["swept"].items()},
               **{k: float(task["seed"] % 97) for k in NUMBERS}, "runtime_s": 1.0, "error": None}
        atomic_write_text(Path(task["task_dir"]) / TASK_FILE,
                          json.dumps({"task": {}, "rows": [row], "error": None, "run_id": "x", "pid": 0}))
        f = Future()
        f.set_result({})
        return f


def test_identical_runs_are_run_once(tmp_path):
    """A one-at-a-time sweep through the scenario's own value duplicates the base run: it is run once and
    its rows are copied, relabelled with the variant and the swept value."""
    text = (STUDY.replace('[variants.tight]\n"estimation.measurement.sigma_ls_model_m" = 0.1\n', "")
            .replace("epochs = 8\n", 'epochs = 8\nsweep_mode = "one_at_a_time"\n')
            + '\n[sweeps]\n"estimation.measurement.sigma_ls_model_m" = [0.1, 0.2]\n'
            '"estimation.measurement.sigma_ls_dtm_m" = [0.3, 0.6]\n')
    study = load_study(_write(tmp_path, text))
    assert len(study.variants) == 4                        # 0.2 and 0.3 are the scenario's values: same run
    ex = _FakeExecutor()
    res = run_study(study.path, tmp_path / "out", ex)
    assert len(ex.submitted) == 3 * 3                      # 3 distinct runs x 3 realisations
    assert res.executed == 9 and len(res.rows) == 12
    by = {(r["variant"], r["seed"]): r for r in res.rows}
    for seed in study.seeds():
        a = by[("base__sigma_ls_model_m=0.2", seed)]
        b = by[("base__sigma_ls_dtm_m=0.3", seed)]
        assert a["rmse_3d"] == b["rmse_3d"]
        assert a["swept.estimation.measurement.sigma_ls_model_m"] == 0.2
        assert b["swept.estimation.measurement.sigma_ls_dtm_m"] == 0.3
        assert "swept.estimation.measurement.sigma_ls_model_m" not in b
