"""Memory of the incremental loops' outputs (issue 5, "memory flat"): the compact per-epoch stores of
graph.builder (EpochRecords, PoseEstimates, PlaneIdSets) give back exactly what was stored, their size per epoch
is the closed-form row size, the fixed-lag smoother keeps the filtered estimates only for the window; and the
final-window output of the fixed-lag smoother turns a failure into an EstimationError (issue 5 item 6)."""
from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

from georef_fg.estimators import fixed_lag
from georef_fg.estimators.fixed_lag import FixedLagSmoother
from georef_fg.estimators.graph import builder as bld
from georef_fg.estimators.graph import incremental as inc
from georef_fg.estimators.graph.builder import (EpochRecord, EpochRecords, PlaneIdSets, PoseEstimates,
                                                make_result)
from georef_fg.estimators.graph.keys import X, key_name
from test_graph_synthetic import make_config, make_ctx, make_scene

ROW_ESTIMATE = 8 * (3 + 3 + 36) + 1          # t, theta, cov float64 + the "set" flag
ROW_RECORD = 8 * 5                           # time, n_points, n_planes, n_rejected, ids_end


def _estimate(rng):
    C = rng.normal(size=(6, 6))
    return rng.normal(size=3), rng.normal(size=3), C @ C.T


def _records(n, rng, vocab=40):
    ids = [f"f{i}" for i in range(vocab)] + [f"dtm:{i}" for i in range(vocab)]
    out = []
    for k in range(n):
        m = int(rng.integers(0, 12))
        sel = frozenset(ids[j] for j in rng.choice(len(ids), size=m, replace=False))
        out.append(EpochRecord(0.01 * k + 1e-3 * rng.random(), int(rng.integers(0, 3000)), len(sel), sel,
                               int(rng.integers(0, 50))))
    return out


def test_pose_estimates_round_trip_across_chunks():
    rng = np.random.default_rng(1)
    vals = [_estimate(rng) for _ in range(11)]
    p = PoseEstimates(chunk=4)
    for v in vals:
        p.append(v)
    assert len(p) == 11 and 3 in p and 11 not in p and -1 not in p
    for k, v in enumerate(vals):
        got = p[k]
        for a, b in zip(got, v):
            np.testing.assert_array_equal(a, b)
    got = p[-1]
    np.testing.assert_array_equal(got[2], vals[-1][2])
    t, th, C = p.arrays()
    np.testing.assert_array_equal(t, np.array([v[0] for v in vals]))
    np.testing.assert_array_equal(C, np.array([v[2] for v in vals]))
    got = list(p)                                         # iteration (zip(*filtered) in the callers)
    assert len(got) == 11 and all(np.array_equal(a[1], b[1]) for a, b in zip(got, vals))
    got[0][0][:] = 0.0                                    # [k] gives copies: the store is unchanged
    np.testing.assert_array_equal(p[0][0], vals[0][0])
    assert p.nbytes == 11 * ROW_ESTIMATE


def test_pose_estimates_as_dict_holes_and_release():
    rng = np.random.default_rng(2)
    v = [_estimate(rng) for _ in range(10)]
    p = PoseEstimates(chunk=4)
    p[0], p[1], p[5] = v[0], v[1], v[5]                   # out of order, with holes (the `leaving` use)
    assert len(p) == 6 and 5 in p and 2 not in p
    assert p.missing().tolist() == [2, 3, 4] and p.missing(8).tolist() == [2, 3, 4, 6, 7]
    with pytest.raises(KeyError):
        p[3]
    with pytest.raises(KeyError):
        p.arrays()
    got = p.setdefault(3, v[3])
    np.testing.assert_array_equal(got[0], v[3][0])
    np.testing.assert_array_equal(p.setdefault(3, v[9])[0], v[3][0])   # present: kept
    for k in (2, 4):
        p[k] = v[k]
    np.testing.assert_array_equal(p.arrays()[1], np.array([x[1] for x in v[:6]]))
    p.release_below(5)                                    # frees chunk 0 (rows 0..3) only
    assert p.nbytes == 2 * ROW_ESTIMATE
    with pytest.raises(IndexError):
        p[2]
    np.testing.assert_array_equal(p[4][2], v[4][2])
    assert p.missing().tolist() == []                    # released rows count as set


def test_epoch_records_round_trip_and_plane_id_sets():
    rng = np.random.default_rng(3)
    recs = _records(23, rng)
    store = EpochRecords(chunk=5)
    for r in recs:
        store.append(r)
    assert len(store) == 23
    assert [store[k] for k in range(23)] == recs and list(store) == recs and store[3:7] == recs[3:7]
    assert store[-1] == recs[-1]
    np.testing.assert_array_equal(store.column("time_s"), [r.time_s for r in recs])
    np.testing.assert_array_equal(store.column("n_rejected", 10), [r.n_rejected for r in recs[:10]])
    sets = store.plane_id_sets()
    ref = tuple(r.plane_ids for r in recs)
    assert sets == ref and ref == sets and tuple(sets) == ref and len(sets) == 23
    assert sets[4] == ref[4] and sets[-2] == ref[-2] and sets[2:9] == ref[2:9]
    assert sets != ref[:-1] and sets != ref[:-1] + (frozenset({"other"}),)
    assert sets.union() == frozenset().union(*ref) == set().union(*sets)
    assert pickle.loads(pickle.dumps(sets)) == ref
    assert store.plane_id_sets(7) == ref[:7]
    assert PlaneIdSets.from_sets(ref) == sets
    n_ids = sum(len(r.plane_ids) for r in recs)
    vocab = len(frozenset().union(*ref))
    assert store.nbytes - 4 * n_ids - 23 * ROW_RECORD < 200 * vocab + 5000     # rows + codes + the vocabulary
    store.append(EpochRecord(1.0, 0, 0, frozenset(), 0))                     # an empty set
    assert store[23].plane_ids == frozenset() and store.plane_id_sets()[23] == frozenset()


def test_make_result_from_compact_records_equals_list_path():
    rng = np.random.default_rng(4)
    recs = _records(9, rng)
    est = [_estimate(rng) for _ in range(9)]
    store = EpochRecords(chunk=4)
    for r in recs:
        store.append(r)
    t, th, C = (list(x) for x in zip(*est))
    a = make_result("x", recs, t, th, C, [1] * 9, 1.0, True, {})
    b = make_result("x", store, np.array(t), np.array(th), np.array(C), [1] * 9, 1.0, True, {})
    c = make_result("x", store, t[:7], th[:7], C[:7], [1] * 9, 1.0, False, {})    # K = len(t) < records
    for f in ("times_s", "positions", "euler_rad", "covariances", "n_points", "n_planes", "iterations"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        np.testing.assert_array_equal(getattr(c, f), getattr(a, f)[:7])
        assert getattr(a, f).dtype == getattr(b, f).dtype
    assert a.assigned_plane_ids == b.assigned_plane_ids == tuple(r.plane_ids for r in recs)
    assert c.assigned_plane_ids == tuple(r.plane_ids for r in recs[:7]) and c.epochs == 7


def _capture_run(monkeypatch):
    held = {}
    orig = fixed_lag.run_incremental

    def run(*a, **kw):
        held["run"] = r = orig(*a, **kw)
        return r

    monkeypatch.setattr(fixed_lag, "run_incremental", run)
    return held


def test_fixed_lag_stores_outputs_compactly(monkeypatch):
    """Per epoch the run holds one record row, one leaving-estimate row and the plane-id codes; the filtered
    estimates only for the chunks not yet below the window (so their memory does not grow with the run)."""
    monkeypatch.setattr(bld, "OUTPUT_CHUNK_EPOCHS", 8)
    K, dt, lag = 90, 0.1, 0.5                                # window: 6 epochs
    scene = make_scene(K=K, dt=dt, sigma_points=0.01, seed=5, pose_obs_sigma=(0.3, 0.01))
    ctx = make_ctx(scene, make_config(fixed_lag_s=lag), t0=scene.truth_t[0] + 0.05)
    held = _capture_run(monkeypatch)
    res = FixedLagSmoother().run(scene.epochs, ctx)
    r = held["run"]
    assert res.complete and res.epochs == K
    assert isinstance(r.records, EpochRecords) and isinstance(r.leaving, PoseEstimates)
    assert r.leaving.nbytes == K * ROW_ESTIMATE
    n_ids = sum(len(s) for s in res.assigned_plane_ids)
    assert 0 < r.records.nbytes - K * ROW_RECORD - 4 * n_ids < 2000          # + the few plane ids' strings
    # filtered: the rows of the chunks holding the last window (+ the newest chunk), never the whole run
    assert r.filtered.nbytes <= 3 * 8 * ROW_ESTIMATE < K * ROW_ESTIMATE
    with pytest.raises(IndexError):
        r.filtered[0]
    # the outputs: each epoch's estimate when it left the window, the final window's at the end
    t, th, C = r.leaving.arrays()
    np.testing.assert_array_equal(res.positions, t)
    np.testing.assert_array_equal(res.covariances, C)
    assert np.max(np.abs(res.positions - scene.truth_t)) < 0.05


def test_final_window_failure_is_an_estimation_error(monkeypatch):
    """A failure in the final-window output loop (here an IndexError from the backend, as a missing key would
    raise) becomes an EstimationError naming the epoch and variable; the run is incomplete, the epochs that left
    the window keep their smoothed output, the others get their filtered estimate."""
    K, dt, lag = 30, 0.1, 0.5
    scene = make_scene(K=K, dt=dt, sigma_points=0.01, seed=6, pose_obs_sigma=(0.3, 0.01))
    scene.epochs = [dataclasses.replace(ep, index=100 + k)   # epoch indices that differ from the positions
                    for k, ep in enumerate(scene.epochs)]
    ctx = make_ctx(scene, make_config(fixed_lag_s=lag), t0=scene.truth_t[0] + 0.05)
    clean = FixedLagSmoother().run(scene.epochs, ctx)
    assert clean.complete

    state = {"done": 0, "fail_at": None}
    orig_make = inc.make_backend

    def make_backend(*a, **kw):
        be = orig_make(*a, **kw)
        marginal = be.marginal

        def failing(key):
            if state["done"] == K:                        # only in the final-window loop
                state["fail_at"] = key
                raise IndexError("key not found in the Bayes tree")
            return marginal(key)

        be.marginal = failing
        return be

    def progress(m):
        state["done"] += m

    monkeypatch.setattr(inc, "make_backend", make_backend)
    held = _capture_run(monkeypatch)
    res = FixedLagSmoother().run(scene.epochs, ctx, progress)
    r = held["run"]
    j = int(gtsam_index(state["fail_at"]))
    assert state["fail_at"] == X(j) and 0 < j < K
    err = r.error
    assert err is not None and err.epoch == scene.epochs[j].index == 100 + j and err.variable == key_name(X(j))
    msg = res.diagnostics["error"]
    assert f"epoch {100 + j}" in msg and f"variable x{j}" in msg and "final-window" in msg
    assert not res.complete and res.epochs == K
    np.testing.assert_array_equal(res.positions[:j], clean.positions[:j])       # left the window: smoothed
    np.testing.assert_array_equal(res.covariances[:j], clean.covariances[:j])
    t_f, _, C_f = zip(*[r.filtered[k] for k in range(j, K)])
    np.testing.assert_array_equal(res.positions[j:], np.array(t_f))              # the rest: filtered
    np.testing.assert_array_equal(res.covariances[j:], np.array(C_f))
    assert np.all(np.isfinite(res.positions))
    assert not np.array_equal(res.positions[j:-1], clean.positions[j:-1])        # (smoothed != filtered)


def gtsam_index(key: int) -> int:
    import gtsam

    return gtsam.Symbol(int(key)).index()
