"""Epoch checkpoints (georef_fg.checkpoint): the file format, refusal of foreign or damaged checkpoints, and exact
resumption of the LKF and the IEKF (with a constraint facade and the innovation gate) after a simulated crash,
alone and through pipeline.run(resume=True). The command-line kill -9 test is tests/test_resume_kill.py."""
from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from georef_fg import checkpoint as ckm
from georef_fg import pipeline
from georef_fg.checkpoint import EpochCheckpoint, open_checkpoint, remove_stale_temporaries
from georef_fg.estimators.iekf import IEKF
from georef_fg.estimators.lkf import LKF
from georef_fg.io import results as rio
from georef_fg.io.dataset import load_dataset
from georef_fg.sim.scenarios import simulate

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "scenarios" / "urban_canyon_artificial.toml"
EPOCHS = 80
CONSTRAINT = "UC_W00_wall0"


class Killed(BaseException):
    """Stands in for SIGKILL inside the process (not an Exception: nothing catches it)."""


class CrashingCheckpoint(EpochCheckpoint):
    """Dies right after its n-th checkpoint was written completely."""

    def __init__(self, *a, crash_after: int, **kw) -> None:
        super().__init__(*a, **kw)
        self.crash_after = crash_after

    def save(self, done, outputs, state) -> None:
        super().save(done, outputs, state)
        if self.n_saved == self.crash_after:
            raise Killed(done)


# --------------------------------------------------------------------------------------------- file format
def _outputs(K: int) -> dict:
    return {"v": np.full(K, np.nan), "m": np.zeros((K, 2, 2)), "flag": np.zeros(K, dtype=bool),
            "ids": [], "notes": []}


def _fill(out: dict, k: int) -> None:
    out["v"][k] = 0.1 * k + 1e-17 * k          # values that JSON text would not keep exactly
    out["m"][k] = np.array([[k, 1.0 / 3.0], [np.pi, -k]])
    out["flag"][k] = k % 2 == 0
    out["ids"].append(frozenset({f"f{k}", "dtm:3"}) if k % 3 else frozenset())   # sets of str: fast path
    out["notes"].append({"k": k, "set": frozenset({k, -k}), "none": None})         # anything else: generic


def _state(k: int) -> dict:
    return {"x": np.arange(4.0) / 7.0 + k, "t_prev": None if k == 0 else k * 0.01, "plane_ids": ["a", "b"],
            "init_epoch": {"a": k}, "n": k}


def test_save_load_round_trip_chunks_and_due(tmp_path):
    K, every = 10, 3
    ck = EpochCheckpoint(tmp_path, "est", "fp", every, K, extra={"t": np.zeros((K, 3))})
    assert [d for d in range(K + 1) if ck.due(d)] == [3, 6, 9]
    out = _outputs(K)
    for k in range(8):                                   # "killed" after epoch 8: checkpoints at 3 and 6
        _fill(out, k)
        ck.extra["t"][k] = k
        if ck.due(k + 1):
            ck.save(k + 1, out, _state(k + 1))
    assert ck.n_saved == 2 and ck.saved_upto == 6
    chunks = sorted(p.name for p in tmp_path.glob("est.epochs-*.npz"))
    assert chunks == ["est.epochs-00000000-00000003.npz", "est.epochs-00000003-00000006.npz"]
    with np.load(tmp_path / chunks[1], allow_pickle=False) as z:  # a chunk holds only its own epochs
        assert z["o:v"].shape == (3,) and z["x:t"].shape == (3, 3)
    man = json.loads((tmp_path / "est.checkpoint.json").read_text())
    assert man["epochs_done"] == 6 and man["epochs_total"] == K and [c["end"] for c in man["chunks"]] == [3, 6]

    ck2 = EpochCheckpoint(tmp_path, "est", "fp", every, K, extra={"t": np.full((K, 3), -1.0)})
    assert ck2.load() and ck2.start == 6
    ck2.restore_extra()
    back = _outputs(K)
    assert ck2.restore(back) == 6
    ref = _outputs(K)
    for k in range(6):
        _fill(ref, k)
    assert np.array_equal(back["v"][:6], ref["v"][:6]) and np.isnan(back["v"][6:]).all()
    assert np.array_equal(back["m"][:6], ref["m"][:6]) and np.array_equal(back["flag"][:6], ref["flag"][:6])
    assert back["ids"] == ref["ids"][:6] and back["notes"] == ref["notes"][:6]
    assert np.array_equal(ck2.extra["t"][:6], np.repeat(np.arange(6.0)[:, None], 3, axis=1))
    assert (ck2.extra["t"][6:] == -1).all()
    st = ck2.state
    assert np.array_equal(st["x"], _state(6)["x"]) and st["t_prev"] == 0.06 and st["n"] == 6
    assert st["plane_ids"] == ["a", "b"] and st["init_epoch"] == {"a": 6}
    # continuing appends the next chunk only
    for k in range(6, 9):
        _fill(back, k)
        if ck2.due(k + 1):
            ck2.save(k + 1, back, _state(k + 1))
    assert [c["file"] for c in json.loads((tmp_path / "est.checkpoint.json").read_text())["chunks"]][-1] \
        == "est.epochs-00000006-00000009.npz"
    ck2.clear()
    assert not list(tmp_path.iterdir())


def _written(tmp_path, parts, K=9, every=3, upto=6) -> None:
    ck = open_checkpoint(tmp_path, "est", parts, every, K, resume=False)
    out = _outputs(K)
    for k in range(upto):
        _fill(out, k)
        if ck.due(k + 1):
            ck.save(k + 1, out, _state(k + 1))


PARTS = {"run": "r1", "code": "c1", "epochs": "e1", "dataset_files": None, "estimator": "est"}


def test_checkpoint_of_another_run_is_refused_naming_the_difference(tmp_path, caplog):
    _written(tmp_path, PARTS)
    with caplog.at_level(logging.WARNING, logger="georef_fg.checkpoint"):
        ck = open_checkpoint(tmp_path, "est", {**PARTS, "epochs": "e2"}, 3, 9, resume=True)
    assert ck.start == 0 and ck.state is None
    assert "refused" in caplog.text and "differs in: epochs" in caplog.text and "starts at epoch 0" in caplog.text
    assert not list(tmp_path.glob("est.*"))                 # the foreign checkpoint is gone
    _written(tmp_path, PARTS)
    assert open_checkpoint(tmp_path, "est", PARTS, 3, 9, resume=True).start == 6
    _written(tmp_path, PARTS)
    assert open_checkpoint(tmp_path, "est", PARTS, 3, 12, resume=True).start == 0   # other epoch count


@pytest.mark.parametrize("damage", ["flip_chunk", "truncate_chunk", "missing_chunk", "broken_manifest",
                                    "other_format"])
def test_damaged_checkpoint_is_refused_never_raises(tmp_path, caplog, damage):
    _written(tmp_path, PARTS)
    chunk = tmp_path / "est.epochs-00000003-00000006.npz"
    man = tmp_path / "est.checkpoint.json"
    if damage == "flip_chunk":
        b = bytearray(chunk.read_bytes())
        b[len(b) // 2] ^= 0x40
        chunk.write_bytes(bytes(b))
    elif damage == "truncate_chunk":
        chunk.write_bytes(chunk.read_bytes()[:50])
    elif damage == "missing_chunk":
        chunk.unlink()
    elif damage == "broken_manifest":
        man.write_text(man.read_text()[:40])
    else:
        man.write_text(json.dumps({**json.loads(man.read_text()), "format": "something else"}))
    with caplog.at_level(logging.WARNING, logger="georef_fg.checkpoint"):
        ck = open_checkpoint(tmp_path, "est", PARTS, 3, 9, resume=True)
    assert ck.start == 0 and "refused" in caplog.text


def test_chunk_without_manifest_entry_and_temporaries_are_removed(tmp_path):
    _written(tmp_path, PARTS, upto=4)                       # manifest: [0, 3)
    stray = tmp_path / "est.epochs-00000003-00000006.npz"   # killed after the chunk, before the manifest
    stray.write_bytes((tmp_path / "est.epochs-00000000-00000003.npz").read_bytes())
    tmp = tmp_path / ".est.checkpoint.json.abc123.tmp"      # killed inside an atomic write
    tmp.write_text("{")
    assert remove_stale_temporaries(tmp_path) == 1 and not tmp.exists()
    ck = open_checkpoint(tmp_path, "est", PARTS, 3, 9, resume=True)
    assert ck.start == 3 and not stray.exists()


def test_null_checkpoint_and_bad_names():
    assert ckm.checkpoint_of(object()) is ckm.NO_CHECKPOINT
    assert ckm.NO_CHECKPOINT.restore({"a": np.zeros(3)}) == 0 and not ckm.NO_CHECKPOINT.due(5)
    with pytest.raises(ValueError):
        EpochCheckpoint(".", "../evil", "fp", 3, 9)
    with pytest.raises(ValueError):
        EpochCheckpoint(".", "est", "fp", -1, 9)


# ----------------------------------------------------------------------------------- estimators, exactly
@pytest.fixture(scope="module")
def canyon(tmp_path_factory):
    """80 epochs of the urban canyon (artificial pose): dataset, epochs, assigner, context of the IEKF with the
    constraint facade UC_W00_wall0 and the innovation gate (k = 3)."""
    root = tmp_path_factory.mktemp("ck")
    ds_dir = Path(simulate(SCENARIO, root / "dataset", epochs=EPOCHS, progress=False))
    ds = load_dataset(ds_dir)
    cfg = pipeline.load_run_config(ds, None, None)
    cfg = cfg.model_copy(update={
        "constraints": cfg.constraints.model_copy(update={"facades": (CONSTRAINT,)}),
        "iekf": cfg.iekf.model_copy(update={"innovation_gate_k": 3.0}),
        "checkpoint_every_epochs": 20})
    epochs = pipeline.prepare_epochs(ds, cfg)
    assigner = pipeline.get_assigner(ds, cfg)
    ctx = pipeline.make_context(ds, cfg, assigner, pipeline.epoch_interval(ds, epochs))
    return ds_dir, ds, cfg, epochs, ctx


class CountingAssigner:
    def __init__(self, inner, epochs):
        self.inner, self.index = inner, {id(e.points_b): k for k, e in enumerate(epochs)}
        self.epochs_called: list[int] = []

    def assign(self, points_b, pose, cov):
        self.epochs_called.append(self.index[id(points_b)])
        return self.inner.assign(points_b, pose, cov)


def _assert_same_result(a, b) -> None:
    for f in ("times_s", "positions", "euler_rad", "covariances", "n_points", "n_planes", "iterations"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f          # bit-identical, not just close
    assert a.assigned_plane_ids == b.assigned_plane_ids
    assert a.diagnostics.keys() == b.diagnostics.keys()
    for k, v in a.diagnostics.items():
        if isinstance(v, np.ndarray):
            assert np.array_equal(v, b.diagnostics[k]), k
        else:
            assert v == b.diagnostics[k], k


@pytest.mark.parametrize("make", [LKF, IEKF], ids=["lkf", "iekf"])
def test_estimator_resumed_after_crash_is_bit_identical(canyon, tmp_path, make):
    _, _, cfg, epochs, ctx = canyon
    every, K = 20, len(epochs)
    ref = make().run(epochs, ctx)
    est = make()
    dead = CrashingCheckpoint(tmp_path, est.name, "fp", every, K, crash_after=2)
    with pytest.raises(Killed):
        est.run(epochs, replace(ctx, checkpoint=dead))
    ck = EpochCheckpoint(tmp_path, est.name, "fp", every, K)
    assert ck.load() and ck.start == 2 * every
    counting = CountingAssigner(ctx.assigner, epochs)
    res = make().run(epochs, replace(ctx, checkpoint=ck, assigner=counting))
    _assert_same_result(ref, res)
    if est.name == "iekf":
        assert ck.state["plane_ids"] == [CONSTRAINT]      # the plane state was part of the checkpoint
        assert ref.diagnostics["n_pose_blocks_gated"].sum() > 0   # the gate acted (its outputs are restored)
        assert min(counting.epochs_called) == ck.start    # nothing before the checkpoint was recomputed
    assert res.runtime_s >= ck.runtime_before_s


# ----------------------------------------------------------------------------------------------- pipeline
def _strip(o):
    if isinstance(o, dict):
        return {k: _strip(v) for k, v in o.items() if k not in {
            "runtime_s", "estimator_runtime_s", "realtime_factor", "degeneracy_s", "preprocess_s",
            "resumed_from_epoch", "checkpoint_s", "reference"}}
    if isinstance(o, list):
        return [_strip(v) for v in o]
    return o


def test_pipeline_resume_after_crash_identical_and_config_change_refused(canyon, tmp_path, monkeypatch, caplog):
    ds_dir, ds, cfg, _, _ = canyon
    ests = ["lkf", "iekf"]
    pipeline.run(ds, cfg, ests, tmp_path / "a", dataset_path=ds_dir)

    real_save = EpochCheckpoint.save

    def dying_save(self, done, outputs, state):
        real_save(self, done, outputs, state)
        if self.name == "iekf" and done == 40:
            raise Killed(done)

    monkeypatch.setattr(EpochCheckpoint, "save", dying_save)
    out = tmp_path / "b"
    with pytest.raises(Killed):
        pipeline.run(ds, cfg, ests, out, dataset_path=ds_dir)
    assert not (out / rio.SUMMARY_FILE).exists()
    assert not (out / "trajectory_iekf.csv").exists()
    monkeypatch.setattr(EpochCheckpoint, "save", real_save)
    res = pipeline.run(ds, cfg, ests, out, dataset_path=ds_dir, resume=True)
    assert res.summary["estimators"]["iekf"]["resumed_from_epoch"] == 40
    assert "lkf" not in res.results                          # finished before the crash: kept
    for p in sorted((tmp_path / "a").glob("*_*.*")):
        assert p.read_bytes() == (out / p.name).read_bytes(), p.name
    sa = json.loads((tmp_path / "a" / rio.SUMMARY_FILE).read_text())
    sb = json.loads((out / rio.SUMMARY_FILE).read_text())
    assert _strip(sa) == _strip(sb)
    assert not list((out / ".checkpoints").glob("*.npz"))    # finished: no epoch checkpoints left

    # a checkpoint of another configuration is refused (warning), the estimator starts at epoch 0
    monkeypatch.setattr(EpochCheckpoint, "save", dying_save)
    with pytest.raises(Killed):
        pipeline.run(ds, cfg, ests, tmp_path / "c", dataset_path=ds_dir)
    monkeypatch.setattr(EpochCheckpoint, "save", real_save)
    cfg2 = cfg.model_copy(update={"iekf": cfg.iekf.model_copy(update={"innovation_gate_k": 4.0})})
    with caplog.at_level(logging.WARNING, logger="georef_fg.checkpoint"):
        r2 = pipeline.run(ds, cfg2, ["iekf"], tmp_path / "c", dataset_path=ds_dir, resume=True)
    assert "refused" in caplog.text and "differs in: run" in caplog.text
    assert r2.summary["estimators"]["iekf"]["resumed_from_epoch"] == 0
    fresh = pipeline.run(ds, cfg2, ["iekf"], tmp_path / "d", dataset_path=ds_dir)
    assert (tmp_path / "c" / "trajectory_iekf.csv").read_bytes() == \
        (tmp_path / "d" / "trajectory_iekf.csv").read_bytes()
    assert fresh.summary["estimators"]["iekf"]["resumed_from_epoch"] == 0
