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
    assert study.seeds(2) == seeds[:2]                     # --realisations N: the first N of the study's seeds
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


def test_incomplete_estimator_is_left_out_and_reported():
    """An estimator that stopped early (complete = false) covers only part of the run: its row carries an
    'incomplete' error, the aggregates leave it out, the error count groups the tasks it happened in."""
    from georef_fg.studies.outputs import estimator_errors
    from georef_fg.studies.runner import _rows_from_summary

    task = {"variant": "v", "realisation": 0, "seed": 1, "swept": {}}
    rows = []
    for k, (stop, rmse) in enumerate(((101, 0.01), (107, 0.02), (None, 0.04))):
        est = {"rmse_m": {"east": rmse, "north": rmse, "up": rmse}, "complete": stop is None,
               "epochs": stop or 500, "runtime_s": 1.0,
               "diagnostics": {} if stop is None else {"error": f"update failed at epoch {stop}"}}
        rows += _rows_from_summary({**task, "realisation": k}, {"preprocess": {"epochs": 500},
                                                                "estimators": {"fixed-lag": est}})
    assert rows[0]["error"] == "incomplete: 101 of 500 epochs (update failed at epoch 101)"
    assert rows[2]["error"] is None and rows[2]["epochs"] == 500
    a = next(x for x in aggregate(rows) if x["metric"] == "rmse_east")
    assert a["n"] == 1 and a["mean"] == 0.04
    assert estimator_errors(rows) == {("fixed-lag", "incomplete: # of # epochs (update failed at epoch #)"): 2}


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


def _tasks(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(out.rglob(TASK_FILE))]


@pytest.mark.slow
def test_pose_realisations_share_the_scans(pool_run):
    """realise = "pose_information" (the default): one base simulation; per seed a dataset whose scans are
    links to the base's (same inode) and whose artificial pose differs; variants that differ only in
    estimation settings use the same realisation datasets."""
    from georef_fg.io.dataset import load_dataset

    study, res = pool_run
    assert load_study(study).settings.realise == "pose_information"
    out = res.out_dir
    tasks = _tasks(out)
    bases = {t["task"]["base_key"] for t in tasks}
    assert len(bases) == 1
    base = out / "datasets" / bases.pop()
    by_seed = {}
    for t in tasks:
        by_seed.setdefault(t["task"]["seed"], set()).add(t["task"]["sim_key"])
    assert len(by_seed) == 3 and all(len(k) == 1 for k in by_seed.values())   # base and tight share
    dirs = sorted(p for p in (out / "datasets").iterdir() if p.is_dir() and not p.name.startswith("."))
    assert len(dirs) == 1 + 3                                                  # base + 3 realisations
    ref = load_dataset(base)
    poses = []
    for keys in by_seed.values():
        ds = out / "datasets" / next(iter(keys))
        for sc in ref.scanners:
            a, b = (ds / sc.file).stat(), (base / sc.file).stat()
            assert (a.st_ino, a.st_dev) == (b.st_ino, b.st_dev) or (ds / sc.file).resolve() == (base / sc.file)
        for f in ("model.gml", "dtm.tif", "reference_laser_tracker.csv", "truth/trajectory.csv"):
            assert (ds / f).read_bytes() == (base / f).read_bytes()
        d = load_dataset(ds)
        assert np.array_equal(d.reference.xyz, ref.reference.xyz) and np.array_equal(d.truth.t, ref.truth.t)
        poses.append((d.pose_info.t, d.initial_pose.t))
        assert not np.array_equal(d.pose_info.t, ref.pose_info.t)
    for i in range(3):
        for j in range(i):
            assert np.abs(poses[i][0] - poses[j][0]).min() > 0.0               # every epoch re-drawn
            assert np.abs(poses[i][1] - poses[j][1]).min() > 0.0               # and the initial pose
    meta = load_dataset(out / "datasets" / next(iter(by_seed[min(by_seed)]))).metadata["realisation"]
    assert meta["pose_seed"] == min(by_seed) and meta["base_seed"] == 20201


@pytest.mark.slow
def test_cached_task_path_equals_plain_pipeline(pool_run, tmp_path):
    """What a worker runs (the base's parsed dataset, its prepared scans, the realisation's pose information)
    gives the same dataset, epochs and numbers as reading the realisation dataset on its own."""
    from georef_fg.io.dataset import load_dataset
    from georef_fg.pipeline import prepare_epochs_with_stats, run
    from georef_fg.sim.config import load_scenario
    from georef_fg.studies.runner import prepared_epochs, realised_dataset

    study, res = pool_run
    t = next(t for t in _tasks(res.out_dir) if t["task"]["variant"] == "tight" and t["task"]["realisation"] == 1)
    ds_dir = res.out_dir / "datasets" / t["task"]["sim_key"]
    base = res.out_dir / "datasets" / t["task"]["base_key"]
    plain = load_dataset(ds_dir, epochs=8)
    cached = realised_dataset(ds_dir, base, 8)
    for f in ("pose_info", "truth"):
        a, b = getattr(plain, f), getattr(cached, f)
        assert np.array_equal(a.times_s, b.times_s) and np.array_equal(a.t, b.t) and np.array_equal(a.theta, b.theta)
    assert plain.metadata == cached.metadata and plain.root == cached.root
    assert np.array_equal(plain.initial_pose.t, cached.initial_pose.t)
    assert np.array_equal(plain.initial_pose.theta, cached.initial_pose.theta)
    cfg = load_scenario(SCENARIO).estimation.model_copy(
        update={"measurement": load_scenario(SCENARIO).estimation.measurement.model_copy(
            update={"sigma_ls_model_m": 0.1})})
    e1, _ = prepare_epochs_with_stats(plain, cfg, 8)
    e2, _ = prepared_epochs(cached, base, cfg, 8)
    assert len(e1) == len(e2) == 8
    for x, y in zip(e1, e2):
        assert np.array_equal(x.points_b, y.points_b) and np.array_equal(x.scanner_id, y.scanner_id)
        assert np.array_equal(x.pose_obs.t, y.pose_obs.t) and np.array_equal(x.pose_obs.theta, y.pose_obs.theta)
        assert x.pose_obs.sigma_position_m == y.pose_obs.sigma_position_m
    r = run(plain, cfg, ["lkf", "iekf"], tmp_path / "plain", epochs=8)
    got = {row["estimator"]: row for row in t["rows"]}
    for name, e in r.summary["estimators"].items():
        for axis in ("east", "north", "up"):
            assert e["rmse_m"][axis] == got[name][f"rmse_{axis}"], (name, axis)


def test_pose_realisation_with_the_base_seed_is_the_simulation(tmp_path):
    """The re-draw is the simulator's: with seed = the scenario's seed it writes the base simulation's
    pose_information.csv, bad-epoch list and initial pose byte for byte; another seed changes every epoch's
    pose and the initial pose, and nothing else."""
    import tomllib

    from georef_fg.io.dataset import load_dataset
    from georef_fg.sim.config import load_scenario
    from georef_fg.sim.realisation import write_pose_realisation
    from georef_fg.sim.scenarios import simulate

    base = simulate(SCENARIO, tmp_path / "base", epochs=5, progress=False)
    cfg = load_scenario(SCENARIO)
    same = write_pose_realisation(base, cfg, SCENARIO, tmp_path / "same", cfg.seed)
    for f in ("pose_information.csv", "truth/artificial_bad_epochs.csv"):
        assert (same / f).read_bytes() == (base / f).read_bytes(), f
    docs = [tomllib.loads((d / "dataset.toml").read_text()) for d in (base, same)]
    assert docs[0]["initial_pose"] == docs[1]["initial_pose"]
    other = write_pose_realisation(base, cfg, SCENARIO, tmp_path / "other", 12345)
    a, b = load_dataset(base), load_dataset(other)
    assert b.n_epochs == 5 and np.all(np.abs(a.pose_info.t - b.pose_info.t) > 0)
    assert np.all(a.initial_pose.t != b.initial_pose.t)
    ta = tomllib.loads((other / "dataset.toml").read_text())
    for k in ("frame", "epochs", "scanners", "model", "dtm", "reference", "truth"):
        assert ta[k] == docs[0][k], k
    assert (other / "scans" / "riegl_left.laz").samefile(base / "scans" / "riegl_left.laz")


def test_dataset_keys_follow_what_the_simulation_depends_on(tmp_path):
    """Estimation sweeps reuse the datasets; pose-only simulation sweeps re-draw the poses on the same base;
    any other simulation value gets its own base; realise = "full" simulates per seed."""
    from georef_fg.studies.runner import make_tasks

    text = (STUDY + '[variants.wide_pose]\n"simulation.poses.artificial.sigma_position_m" = 2.0\n'
            '"simulation.poses.initial.sigma_scale" = 2.0\n'
            '[variants.wet]\n"simulation.world.effects.facade_offset_sigma_m" = 0.1\n'
            '"estimation.initial.position_m" = 0.3\n')
    study = load_study(_write(tmp_path, text))
    tasks = make_tasks(study, tmp_path / "out")
    by = {(t["variant"], t["realisation"]): t for t in tasks}
    for r in range(3):
        base, tight, wide, wet = (by[(v, r)] for v in ("base", "tight", "wide_pose", "wet"))
        assert base["sim_key"] == tight["sim_key"] and base["base_key"] == tight["base_key"]
        assert wide["base_key"] == base["base_key"] and wide["sim_key"] != base["sim_key"]
        assert wet["base_key"] != base["base_key"]
        assert wet["base_doc"]["simulation"]["world"]["effects"]["facade_offset_sigma_m"] == 0.1
        assert wet["base_doc"]["estimation"] == base["base_doc"]["estimation"]   # no estimation override
        assert wide["base_doc"] == base["base_doc"]                               # same simulated scans ...
        assert wide["sim_doc"]["simulation"]["poses"]["artificial"]["sigma_position_m"] == 2.0   # ... new poses
    assert len({by[("base", r)]["sim_key"] for r in range(3)}) == 3
    full = load_study(_write(tmp_path, text.replace("epochs = 8\n", 'epochs = 8\nrealise = "full"\n')))
    ft = {(t["variant"], t["realisation"]): t for t in make_tasks(full, tmp_path / "out2")}
    for r in range(3):
        assert ft[("base", r)]["sim_key"] == ft[("tight", r)]["sim_key"]
        assert ft[("wide_pose", r)]["sim_key"] != ft[("base", r)]["sim_key"]
        assert "base_key" not in ft[("base", r)]
    assert len({ft[("base", r)]["sim_key"] for r in range(3)}) == 3
    with pytest.raises(ConfigError, match="pose information"):
        load_study(_write(tmp_path, STUDY + '"simulation.poses.pose_information" = "none"\n'))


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


# ------------------------------------------------------------------------------------ crashing workers
def _square_or_die(x: int) -> int:
    if x == 3:
        os.kill(os.getpid(), signal.SIGSEGV)
    if x == 4:
        raise ValueError("four")
    return x * x


def test_crash_safe_pool_fails_only_the_dead_workers_task():
    """A worker that dies (SIGSEGV) fails its own future with WorkerCrashed (exit code -11); the other tasks,
    exceptions included, come back as from any executor, and the pool goes on with a new worker."""
    from georef_fg.studies.pool import CrashSafePool, WorkerCrashed

    with CrashSafePool(max_workers=2) as pool:
        futs = {x: pool.submit(_square_or_die, x) for x in range(8)}
        out = {}
        for x, f in futs.items():
            try:
                out[x] = f.result(timeout=120)
            except Exception as e:  # noqa: BLE001
                out[x] = e
        assert isinstance(out[3], WorkerCrashed) and out[3].exitcode == -signal.SIGSEGV
        assert "SIGSEGV" in str(out[3])
        assert isinstance(out[4], ValueError) and str(out[4]) == "four"
        assert {x: v for x, v in out.items() if x not in (3, 4)} == {x: x * x for x in (0, 1, 2, 5, 6, 7)}
        assert pool.crashes == 1
        assert pool.submit(_square_or_die, 9).result(timeout=60) == 81     # still usable after the crash


def test_start_attempt_charges_the_running_estimator(tmp_path):
    """Each start after an interrupted one charges the first estimator without a completion record; the
    second charge leaves it out, and the following estimators are charged from then on."""
    from georef_fg.studies.runner import ATTEMPTS_FILE, start_attempt

    task = {"task_dir": str(tmp_path / "t"), "estimators": ["lkf", "iekf", "isam2"], "variant": "v",
            "realisation": 0}
    ck = tmp_path / "t" / ".checkpoints"
    a1 = start_attempt(task)
    assert a1 == {"attempt": 1, "pid": os.getpid(), "previous_interrupted_in": None, "interrupted_in": {},
                  "skipped": []}
    ck.mkdir(parents=True)
    (ck / "lkf.json").write_text("{}")                    # lkf finished, then the worker died in iekf
    a2 = start_attempt(task)
    assert a2["previous_interrupted_in"] == "iekf" and a2["interrupted_in"] == {"iekf": 1} and not a2["skipped"]
    a3 = start_attempt(task)                              # died in iekf again
    assert a3["interrupted_in"] == {"iekf": 2} and a3["skipped"] == ["iekf"]
    a4 = start_attempt(task)                              # then in isam2 (iekf is left out)
    assert a4["previous_interrupted_in"] == "isam2" and a4["skipped"] == ["iekf"]
    assert a4["interrupted_in"] == {"iekf": 2, "isam2": 1} and a4["attempt"] == 4
    assert len(json.loads((tmp_path / "t" / ATTEMPTS_FILE).read_text())) == 4


CRASH_SITE = '''
import os
if os.environ.get("GEOREF_FG_TEST_CRASH_IEKF"):
    import signal
    from georef_fg.estimators import registry
    from georef_fg.estimators.iekf import IEKF

    class CrashingIEKF(IEKF):
        """The IEKF, except that it kills its process (SIGSEGV) when sigma_ls_model_m is 0.1 (variant tight)."""
        def run(self, epochs, ctx, progress=None):
            if ctx.config.measurement.sigma_ls_model_m == 0.1:
                os.kill(os.getpid(), signal.SIGSEGV)
            return super().run(epochs, ctx, progress=progress)

    registry.ESTIMATORS["iekf"] = "sitecustomize:CrashingIEKF"
'''


@pytest.mark.slow
def test_study_survives_an_estimator_that_kills_its_worker(pool_run, tmp_path, monkeypatch):
    """An estimator that segfaults its worker process in every task of one variant: the process pool
    replaces the worker and submits the task again; the task keeps the estimators that finished (lkf), the
    second death in iekf leaves iekf out (a row with the error), and every other number is the plain run's."""
    from georef_fg.studies.outputs import estimator_errors
    from georef_fg.studies.runner import CRASH_LIMIT

    study, res = pool_run
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(CRASH_SITE)    # imported at start-up by the spawned workers
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("GEOREF_FG_TEST_CRASH_IEKF", "1")
    out = tmp_path / "out"
    _copy_datasets(res.out_dir, out)
    with make_executor(workers=2) as ex:
        res5 = run_study(study, out, ex)
        assert ex.crashes == 3 * CRASH_LIMIT                 # 3 tight tasks, each killed twice in iekf
    assert not res5.failed and res5.executed == 6
    plain = {(r["variant"], r["seed"], r["estimator"]): r for r in res.rows}
    got = {(r["variant"], r["seed"], r["estimator"]): r for r in res5.rows}
    assert got.keys() == plain.keys()
    for k, r in got.items():
        if k[0] == "tight" and k[2] == "iekf":
            assert r["error"].startswith("left out: the task's worker process died") and r["rmse_3d"] is None
        else:
            assert r["error"] is None
            assert [r[m] for m in NUMBERS] == [plain[k][m] for m in NUMBERS], k
    assert estimator_errors(res5.rows) == {("iekf", "left out: the task's worker process died (or the study "
                                                    "was stopped) # times while running iekf"): 3}
    for t in _tasks(out):
        tight = t["task"]["variant"] == "tight"
        assert t["attempt"] == (1 + CRASH_LIMIT if tight else 1)
        assert t["interrupted_in"] == ({"iekf": CRASH_LIMIT} if tight else {})
    lkf_runs = [t for t in _tasks(out) if t["task"]["variant"] == "tight"]
    assert all(t["timings"]["estimators"]["lkf"] > 0 for t in lkf_runs)


def _sleep(s: float) -> float:
    time.sleep(s)
    return s


def test_crash_safe_pool_stops_its_workers_on_an_exception():
    """Leaving the pool by an exception (e.g. Ctrl-C) kills the busy workers and cancels what is queued
    instead of waiting for them."""
    from georef_fg.studies.pool import CrashSafePool

    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        with CrashSafePool(max_workers=1) as pool:
            running = pool.submit(_sleep, 60.0)
            queued = pool.submit(_sleep, 60.0)
            while not running.running():
                time.sleep(0.05)
            time.sleep(1.0)                               # the worker has started the task
            raise KeyboardInterrupt
    assert time.monotonic() - t0 < 30
    assert queued.cancelled()
    assert running.done() and not running.cancelled()
    assert "died" in str(running.exception())


@pytest.mark.slow
def test_resume_reruns_a_variant_whose_settings_changed(tmp_path, caplog):
    """Edit a variant's settings, then --resume: its tasks run again (warned), the unchanged variant's are
    kept -- not the old numbers under the new settings."""
    import logging

    text = STUDY.replace("realisations = 3", "realisations = 1")
    study = _write(tmp_path, text)
    out = tmp_path / "out"
    res = run_study(study, out, None)
    assert res.executed == 2 and not res.failed
    ids = {t["task"]["variant"]: t["run_id"] for t in _tasks(out)}
    _write(tmp_path, text.replace('sigma_ls_model_m" = 0.1', 'sigma_ls_model_m" = 0.05'))
    with caplog.at_level(logging.WARNING, logger="georef_fg.studies.runner"):
        res2 = run_study(study, out, None, resume=True)
    assert res2.executed == 1 and not res2.failed
    ids2 = {t["task"]["variant"]: t["run_id"] for t in _tasks(out)}
    assert ids2["base"] == ids["base"] and ids2["tight"] != ids["tight"]
    assert any("settings changed" in r.getMessage() for r in caplog.records)
    res3 = run_study(study, out, None, resume=True)          # now up to date: nothing to run
    assert res3.executed == 0
