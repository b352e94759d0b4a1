"""Crash safety through the command line (issue 8 must-show): `kill -9` at a seeded random epoch, then
`georef-fg run --resume`, gives the same summary.json numbers, trajectories and covariances as an uninterrupted
run; a killed run never leaves a summary.json.

One chain on a 300-epoch urban canyon (lkf, iekf, isam2 + isam2-smoothed, epoch checkpoints every 20 epochs):
1. SIGKILL while the IEKF runs, a seeded random 0-30 ms after its checkpoint of a seeded random epoch was
   written (polled every 2 ms);
2. `--resume`, SIGKILL again while the iSAM2 filter runs (a seeded random delay after the IEKF finished):
   the IEKF must have continued from its checkpoint, the iSAM2 filter restarts (decisions.md #14);
3. `--resume` to the end; compared with the uninterrupted run file by file and number by number.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from georef_fg.sim.scenarios import simulate

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "scenarios" / "urban_canyon_artificial.toml"
EPOCHS = 300
EVERY = 20
ESTIMATORS = "lkf,iekf,isam2"
SEED = 20201
#: summary keys that are wall times (or derived from them) or say where a run resumed: everything else must match
TIMING_KEYS = frozenset({"runtime_s", "estimator_runtime_s", "realtime_factor", "degeneracy_s", "preprocess_s",
                         "smoothing_s", "filter_runtime_s", "resumed_from_epoch", "checkpoint_s"})

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return Path(simulate(SCENARIO, tmp_path_factory.mktemp("kill") / "dataset", epochs=EPOCHS, progress=False))


def _cmd(dataset: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "georef_fg.cli", "-v", "run", str(dataset), "--out", str(out),
            "--estimators", ESTIMATORS, "--checkpoint-every", str(EVERY), "--no-report", "--quiet", *extra]


def _env() -> dict[str, str]:
    return {**os.environ, "MPLBACKEND": "Agg", "PYTHONUNBUFFERED": "1"}


def _run(cmd: list[str], log: Path) -> None:
    with log.open("w") as fh:
        rc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, env=_env(), timeout=600).returncode
    assert rc == 0, log.read_text()[-3000:]


def _run_and_kill(cmd: list[str], log: Path, kill_when, timeout_s: float = 600.0) -> None:
    """Start `cmd`, poll kill_when() every ~2 ms, SIGKILL the process as soon as it is true."""
    with log.open("w") as fh:
        p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=_env())
        t0 = time.monotonic()
        try:
            while p.poll() is None:
                if kill_when():
                    os.kill(p.pid, signal.SIGKILL)
                    p.wait()
                    return
                if time.monotonic() - t0 > timeout_s:
                    raise AssertionError("the run neither finished nor reached the kill point")
                time.sleep(0.002)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
    raise AssertionError(f"the run finished (rc {p.returncode}) before the kill point:\n{log.read_text()[-2000:]}")


def _epochs_done(manifest: Path) -> int:
    try:
        return int(json.loads(manifest.read_text())["epochs_done"])
    except (OSError, ValueError, KeyError):      # not there yet
        return 0


def _numbers(obj, path=""):
    """Flattened (key path, value) leaves of a summary, without TIMING_KEYS."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k not in TIMING_KEYS:
                yield from _numbers(v, f"{path}/{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _numbers(v, f"{path}/{i}")
    else:
        yield path, obj


def test_kill9_then_resume_gives_identical_results(dataset, tmp_path):
    rng = np.random.default_rng(SEED)
    target = int(rng.integers(1, 9)) * EVERY            # kill after the IEKF checkpoint of epoch 20 .. 160 ...
    jitter_s = float(rng.uniform(0.0, 0.03))             # ... and this much later (a few more epochs)
    delay_s = float(rng.uniform(0.05, 0.35))             # kill this long after the iSAM2 filter started

    ref, out = tmp_path / "uninterrupted", tmp_path / "killed"
    t_ref = time.perf_counter()
    _run(_cmd(dataset, ref), tmp_path / "ref.log")
    t_ref = time.perf_counter() - t_ref
    t_chain = time.perf_counter()

    # 1. kill -9 inside the IEKF, shortly after its checkpoint of epoch >= target
    manifest = out / ".checkpoints" / "iekf.checkpoint.json"
    reached: list[float] = []

    def in_iekf() -> bool:
        if not reached and _epochs_done(manifest) >= target:
            reached.append(time.monotonic())
        return bool(reached) and time.monotonic() - reached[0] >= jitter_s

    _run_and_kill(_cmd(dataset, out), tmp_path / "kill1.log", in_iekf)
    done1 = _epochs_done(manifest)
    assert target <= done1 < EPOCHS
    assert not (out / "summary.json").exists(), "a killed run left a summary.json"
    assert (out / ".checkpoints" / "lkf.json").is_file()            # finished before the kill ...
    assert not (out / ".checkpoints" / "iekf.json").exists()        # ... the IEKF was killed mid-run
    assert not list(out.glob("trajectory_iekf*")), "a killed estimator left a trajectory that looks complete"

    # 2. resume, kill -9 again inside the iSAM2 filter
    started: list[float] = []

    def in_isam2() -> bool:
        if not (out / ".checkpoints" / "iekf.json").is_file():
            return False
        if not started:
            started.append(time.monotonic())
        return time.monotonic() - started[0] >= delay_s

    _run_and_kill(_cmd(dataset, out, "--resume"), tmp_path / "kill2.log", in_isam2)
    log2 = (tmp_path / "kill2.log").read_text()
    assert f"iekf: resuming from its checkpoint after epoch {done1} of {EPOCHS}" in log2
    assert "lkf: resumed from its checkpoint" in log2
    assert not (out / "summary.json").exists(), "a killed run left a summary.json"
    assert not (out / ".checkpoints" / "isam2.json").exists(), "the iSAM2 filter finished before the kill"
    assert not (out / ".checkpoints" / "iekf.checkpoint.json").exists()   # removed once the IEKF finished

    # 3. resume to the end
    _run(_cmd(dataset, out, "--resume"), tmp_path / "resume.log")
    t_chain = time.perf_counter() - t_chain
    log3 = (tmp_path / "resume.log").read_text()
    assert "iekf: resumed from its checkpoint" in log3            # finished in step 2: kept
    assert "isam2: resumed from its checkpoint" not in log3       # killed in step 2: run again from epoch 0

    # every results file identical, byte for byte (trajectories incl. degenerate_axes and the counts, TUM,
    # covariances, reference, truth)
    names = sorted(p.name for p in ref.iterdir() if p.is_file() and p.name != "summary.json")
    assert names == sorted(p.name for p in out.iterdir() if p.is_file() and p.name != "summary.json")
    assert {"trajectory_iekf.csv", "trajectory_isam2.csv", "trajectory_isam2-smoothed.csv",
            "covariance_iekf.npy"} <= set(names)
    for n in names:
        assert (ref / n).read_bytes() == (out / n).read_bytes(), n

    # every number (and string) of summary.json identical, except wall times and the output folder's path
    s_ref = json.loads((ref / "summary.json").read_text())
    s_out = json.loads((out / "summary.json").read_text())
    assert list(s_ref["estimators"]) == list(s_out["estimators"])
    a, b = dict(_numbers(s_ref)), dict(_numbers(s_out))
    assert a.keys() == b.keys()
    n_numbers = 0
    for key, va in a.items():
        vb = b[key]
        if isinstance(va, str):
            assert va.replace(str(ref), "<out>") == vb.replace(str(out), "<out>"), key
            continue
        if isinstance(va, (int, float)) and not isinstance(va, bool):
            n_numbers += 1
            assert isinstance(vb, type(va)) and (va == vb or (math.isnan(va) and math.isnan(vb))), (key, va, vb)
        else:
            assert va == vb, key
    assert n_numbers > 300
    assert s_out["estimators"]["iekf"]["resumed_from_epoch"] == done1
    assert s_out["estimators"]["isam2"]["resumed_from_epoch"] == 0
    print(f"kill/resume chain {t_chain:.1f} s, uninterrupted run {t_ref:.1f} s; IEKF killed after epoch {done1}")
