"""Pipeline on a fake dataset with oracle estimators: epochs, results files, evaluation, resume, failures.

The fake dataset follows the Dataset contract of docs/TEAM.md (frame, scanners, iter_epochs, pose_info,
reference, truth, initial_pose); the estimators return the truth plus known offsets, so every metric has a
closed form.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from georef_fg.config import EstimationConfig
from georef_fg.conventions import Pose, euler_to_matrix
from georef_fg.crs import make_local_frame
from georef_fg.errors import ConfigError
from georef_fg.estimators.base import Assignment, EstimationResult
from georef_fg.evaluation.reference import reflector_positions
from georef_fg.evaluation.summary import evaluate_results_dir, format_summary_table
from georef_fg.io import results as rio
from georef_fg.pipeline import (calibrate_points, prepare_epochs, prepare_epochs_with_stats, run,
                                scenario_cache_key)

K = 60
RATE = 100.0
LEVER = np.array([-0.6, 0.3, 1.5])
OFFSET = np.array([0.02, -0.03, 0.06])


class FakeAssigner:
    def __init__(self):
        self.calls = 0

    def assign(self, points_b, pose, pose_cov):
        self.calls += 1
        return Assignment.empty()


@dataclass
class FakeDataset:
    root: Path
    frame: object
    epoch_times_s: np.ndarray
    truth_t: np.ndarray
    truth_th: np.ndarray
    nan_epochs: tuple[int, ...] = (3, 7)
    rate_hz: float = RATE
    name: str = "fake"
    metadata: dict = field(default_factory=lambda: {"seed": 5})
    model: object = None
    dtm: object = None
    estimation_config_path: Path | None = None

    def __post_init__(self):
        R = euler_to_matrix(np.radians([0.0, 0.0, 30.0]))
        self.scanners = [SimpleNamespace(id=0, name="a", R_bs=np.eye(3), t_bs=np.array([1.0, 0.0, 2.0]), file="a"),
                         SimpleNamespace(id=1, name="b", R_bs=R, t_bs=np.array([0.0, 0.5, 2.0]), file="b")]
        self.truth = SimpleNamespace(times_s=self.epoch_times_s, t=self.truth_t, theta=self.truth_th, kind="truth")
        rng = np.random.default_rng(8)
        self.pose_info = SimpleNamespace(times_s=self.epoch_times_s,
                                         t=self.truth_t + rng.normal(0, 0.5, self.truth_t.shape),
                                         theta=self.truth_th + rng.normal(0, 0.01, self.truth_th.shape),
                                         kind="artificial")
        rt = np.arange(-5, K + 5) / RATE  # the reference covers more than the epochs
        tt = np.column_stack([np.interp(rt, self.epoch_times_s, self.truth_t[:, i]) for i in range(3)])
        th = np.column_stack([np.interp(rt, self.epoch_times_s, self.truth_th[:, i]) for i in range(3)])
        self.reference = SimpleNamespace(times_s=rt, xyz=reflector_positions(tt, th, LEVER), lever_arm_b=LEVER)
        self.initial_pose = Pose(self.truth_t[0], self.truth_th[0])

    def iter_epochs(self, epochs=None):
        rng = np.random.default_rng(1)
        n = K if epochs is None else min(epochs, K)
        for k in range(n):
            pts = rng.uniform(-20, 20, (400, 3))
            sid = (np.arange(400) % 2).astype(int)
            if k in self.nan_epochs:
                pts[:3, 1] = np.nan
                pts[5, 0] = np.inf
            yield SimpleNamespace(index=k, time_s=float(self.epoch_times_s[k]), points_s=pts, scanner_id=sid)


def make_dataset(tmp_path) -> FakeDataset:
    t = np.arange(K) / RATE
    pos = np.column_stack([0.2 * t, 1.8 * t, np.full(K, 1.0)])
    th = np.column_stack([np.full(K, 0.01), np.full(K, -0.005), 1.2 + 0.1 * t])
    frame = make_local_frame("EPSG:25832+7837", np.array([477000.0, 5553000.0, 100.0]))
    return FakeDataset(root=tmp_path / "ds", frame=frame, epoch_times_s=t, truth_t=pos, truth_th=th)


class OracleEstimator:
    """Returns the truth + a constant position offset; sigma 5 cm; counts its runs."""

    def __init__(self, name, dataset, offset=OFFSET, sigma=0.05, with_smoothed=False):
        self.name, self.ds, self.offset, self.sigma, self.with_smoothed = name, dataset, offset, sigma, with_smoothed
        self.runs = 0

    def _result(self, name, epochs, offset):
        idx = np.array([e.index for e in epochs])
        cov = np.tile(np.diag([self.sigma ** 2] * 3 + [1e-8] * 3), (len(idx), 1, 1))
        return EstimationResult(name=name, times_s=np.array([e.time_s for e in epochs]),
                                positions=self.ds.truth_t[idx] + offset, euler_rad=self.ds.truth_th[idx],
                                covariances=cov, n_points=np.full(len(idx), 7), n_planes=np.full(len(idx), 2),
                                iterations=np.ones(len(idx), int), runtime_s=0.01,
                                assigned_plane_ids=tuple(frozenset({"f1", "f2", "dtm:5"}) for _ in idx))

    def run(self, epochs, ctx, progress=None):
        self.runs += 1
        assert ctx.dt_s == pytest.approx(1.0 / RATE)
        ctx.assigner.assign(epochs[0].points_b, ctx.initial.pose, np.eye(6))
        for _ in epochs:
            if progress is not None:
                progress(1)
        res = self._result(self.name, epochs, self.offset)
        if self.with_smoothed:
            sm = self._result(self.name + "-smoothed", epochs, self.offset / 2)
            res = EstimationResult(**{**res.__dict__, "diagnostics": {"smoothed": sm, "relinearized": 3}})
        return res


class BrokenEstimator:
    name = "broken"

    def run(self, epochs, ctx, progress=None):
        raise RuntimeError("matrix exploded")


def test_calibration_to_body_frame():
    ds = make_dataset(Path("/nonexistent"))
    p = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    b = calibrate_points(p, np.array([0, 1]), ds.scanners)
    np.testing.assert_allclose(b[0], [2.0, 0.0, 2.0])
    np.testing.assert_allclose(b[1], [np.cos(np.radians(30)), 0.5 + np.sin(np.radians(30)), 2.0], atol=1e-15)


def test_prepare_epochs_drops_nonfinite_subsamples_and_attaches_pose(tmp_path, caplog):
    ds = make_dataset(tmp_path)
    cfg = EstimationConfig()
    with caplog.at_level(logging.WARNING, logger="georef_fg.pipeline"):
        eps, stats = prepare_epochs_with_stats(ds, cfg, epochs=10)
    assert len(eps) == 10 and stats.epochs == 10
    assert stats.dropped_nonfinite == 2 * 4
    assert "dropped 8 non-finite" in caplog.text
    assert stats.median_points_captured == 400
    for e in eps:
        assert np.all(np.isfinite(e.points_b))
        assert e.points_b.shape[0] == e.scanner_id.shape[0] <= 400
        keys = np.floor(e.points_b / cfg.assignment.voxel_size_m).astype(int)
        assert len({tuple(k) for k in keys}) == e.points_b.shape[0]  # one point per voxel
        np.testing.assert_allclose(e.pose_obs.t, ds.pose_info.t[e.index])
        assert e.pose_obs.sigma_position_m == cfg.measurement.sigma_position_m
    no_pose = prepare_epochs(ds, EstimationConfig(use_pose_information=False), epochs=3)
    assert all(e.pose_obs is None for e in no_pose)


def test_run_writes_results_and_evaluates_closed_form(tmp_path):
    ds = make_dataset(tmp_path)
    out = tmp_path / "results"
    est_a = OracleEstimator("lkf", ds)
    est_b = OracleEstimator("isam2", ds, offset=-OFFSET, with_smoothed=True)
    res = run(ds, EstimationConfig(), [est_a, est_b, BrokenEstimator()], out, assigner=FakeAssigner())
    s = json.loads((out / "summary.json").read_text())
    assert set(s) >= {"dataset", "config", "version", "estimators", "preprocess_s"}
    assert list(s["estimators"]) == ["pose", "lkf", "isam2", "isam2-smoothed", "broken"]
    assert s["estimators"]["broken"]["error"] == "RuntimeError: matrix exploded"
    assert res.failed == {"broken": "RuntimeError: matrix exploded"}
    for name in ("pose", "lkf", "isam2", "isam2-smoothed"):
        for p in rio.trajectory_paths(out, name):
            assert p.is_file()
    lkf = s["estimators"]["lkf"]
    # reference errors are in project-CRS (UTM grid) axes: the local ENU offset rotated by the meridian
    # convergence (~0.23 deg here) and scaled by the grid scale (0.9996): |change| < |offset| * 0.005
    tol = np.linalg.norm(OFFSET) * 0.005
    for axis, v in zip(("east", "north", "up"), np.abs(OFFSET)):
        assert lkf["rmse_m"][axis] == pytest.approx(v, abs=tol)
    assert lkf["rmse_m"]["3d"] == pytest.approx(np.linalg.norm(OFFSET), abs=tol)
    assert lkf["truth_rmse_m"]["3d"] == pytest.approx(np.linalg.norm(OFFSET), abs=1e-5)
    assert s["estimators"]["isam2-smoothed"]["rmse_m"]["up"] == pytest.approx(OFFSET[2] / 2, abs=tol)
    assert lkf["reference_epochs"] == K
    assert lkf["epochs"] == K and lkf["mean_assigned_points"] == 7 and lkf["mean_assigned_planes"] == 2
    assert lkf["distinct_facades"] == 2 and lkf["distinct_dtm_cells"] == 1
    assert lkf["realtime_factor"] == pytest.approx(K / RATE / lkf["runtime_s"])
    assert lkf["mean_sigma_m"]["east"] == pytest.approx(0.05, rel=1e-6)
    assert lkf["nees"]["mean"] == pytest.approx(OFFSET @ OFFSET / 0.05 ** 2, rel=1e-3)
    assert s["estimators"]["isam2"]["diagnostics"] == {"relinearized": 3}
    assert s["estimators"]["pose"]["runtime_s"] == 0 and s["estimators"]["pose"]["realtime_factor"] is None
    d = s["dataset"]
    assert d["epochs"] == K and d["captured_points_median"] == 400 and d["rate_hz"] == RATE
    assert d["scanners"] == "1 x a, 1 x b"
    assert d["trajectory_source"] == "truth"
    assert d["trajectory_length_m"] == pytest.approx(np.hypot(0.2, 1.8) * (K - 1) / RATE, rel=1e-9)
    assert d["assigned_points_median"] == 7 and d["assigned_facades_distinct"] == 2
    cfg = s["config"]
    assert cfg["dataset_path"] == str((tmp_path / "ds").resolve())
    assert cfg["seed"] == 5 and cfg["frame"]["crs"] == "EPSG:25832+7837"
    assert cfg["estimation"]["assignment"]["voxel_size_m"] == 0.25
    assert s["versions"]["gtsam"] and s["versions"]["numpy"] and "git_revision" in s
    # trajectories are in the project CRS
    tab = rio.read_trajectory_csv(out / "trajectory_lkf.csv")
    np.testing.assert_allclose(tab.xyz, ds.frame.to_project(ds.truth_t + OFFSET), atol=1e-6)
    assert "NaN" not in (out / "summary.json").read_text()
    table = format_summary_table(s)
    assert "lkf" in table and "broken" in table and f"{100 * abs(OFFSET[2]):.2f}" in table


def test_evaluate_against_another_reference_file(tmp_path):
    ds = make_dataset(tmp_path)
    out = tmp_path / "r"
    run(ds, EstimationConfig(), [OracleEstimator("iekf", ds, offset=np.zeros(3))], out, assigner=FakeAssigner())
    s0 = rio.read_summary(out)
    assert s0["estimators"]["iekf"]["rmse_m"]["3d"] == pytest.approx(0.0, abs=1e-5)
    t, xyz = rio.read_reference_csv(out / "reference.csv")
    rio.write_reference_csv(tmp_path / "shifted.csv", t, xyz + np.array([0.05, 0.0, -0.02]))
    s1 = evaluate_results_dir(out, reference=tmp_path / "shifted.csv")
    # the shift is applied in project-CRS coordinates, so it is the error in project axes exactly
    assert s1["estimators"]["iekf"]["rmse_m"]["east"] == pytest.approx(0.05, abs=1e-5)
    assert s1["estimators"]["iekf"]["rmse_m"]["north"] == pytest.approx(0.0, abs=1e-5)
    assert s1["estimators"]["iekf"]["rmse_m"]["up"] == pytest.approx(0.02, abs=1e-5)
    assert rio.read_summary(out)["evaluation"]["reference"] == str(tmp_path / "shifted.csv")
    # run-time entries survive a re-evaluation
    assert s1["estimators"]["iekf"]["runtime_s"] == s0["estimators"]["iekf"]["runtime_s"]


def test_resume_skips_finished_estimators(tmp_path):
    ds = make_dataset(tmp_path)
    out = tmp_path / "r"
    a = OracleEstimator("lkf", ds)
    run(ds, EstimationConfig(), [a], out, assigner=FakeAssigner())
    run(ds, EstimationConfig(), [a], out, assigner=FakeAssigner(), resume=True)
    assert a.runs == 1
    run(ds, EstimationConfig(), [a], out, assigner=FakeAssigner(), resume=False)
    assert a.runs == 2
    # a changed config invalidates the checkpoint
    run(ds, EstimationConfig(use_pose_information=False), [a], out, assigner=FakeAssigner(), resume=True)
    assert a.runs == 3


def test_unknown_estimator_name_is_a_config_error(tmp_path):
    ds = make_dataset(tmp_path)
    with pytest.raises(ConfigError, match="unknown estimator 'kalman'"):
        run(ds, EstimationConfig(), ["kalman"], tmp_path / "r", assigner=FakeAssigner())


def test_nonfinite_epochs_are_left_out(tmp_path, caplog):
    ds = make_dataset(tmp_path)

    class HalfNaN(OracleEstimator):
        def run(self, epochs, ctx, progress=None):
            r = super().run(epochs, ctx, progress)
            pos = r.positions.copy()
            pos[5:8] = np.nan
            return EstimationResult(**{**r.__dict__, "positions": pos})

    with caplog.at_level(logging.WARNING):
        res = run(ds, EstimationConfig(), [HalfNaN("iekf", ds)], tmp_path / "r", assigner=FakeAssigner())
    assert res.summary["estimators"]["iekf"]["nonfinite_epochs"] == 3
    assert len(rio.read_trajectory_csv(tmp_path / "r" / "trajectory_iekf.csv")) == K - 3
    assert "non-finite" in caplog.text


def test_scenario_cache_key_changes_with_content_seed_and_epochs(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("name = 'a'\n")
    k = scenario_cache_key(p, 1, 100)
    assert k == scenario_cache_key(p, 1, 100)
    assert len({k, scenario_cache_key(p, 2, 100), scenario_cache_key(p, 1, None)}) == 3
    p.write_text("name = 'b'\n")
    assert scenario_cache_key(p, 1, 100) != k


def test_simulate_cached_reuses_and_never_keeps_a_half_dataset(tmp_path, monkeypatch):
    import georef_fg.sim.config as sim_config
    import georef_fg.sim.scenarios as sim_scenarios
    from georef_fg.pipeline import simulate_cached

    calls = []

    def fake_simulate(path, out, seed=None, epochs=None, progress=True):
        calls.append((seed, epochs))
        (Path(out) / "scans").mkdir(parents=True, exist_ok=True)
        if seed == 13:
            raise RuntimeError("killed")
        (Path(out) / "dataset.toml").write_text("name = 'x'\n")
        return Path(out)

    monkeypatch.setattr(sim_scenarios, "simulate", fake_simulate)
    monkeypatch.setattr(sim_config, "load_scenario", lambda p: SimpleNamespace(seed=7))
    sc = tmp_path / "s.toml"
    sc.write_text("x = 1\n")
    cache = tmp_path / ".cache"
    a = simulate_cached(sc, cache, epochs=10)
    b = simulate_cached(sc, cache, epochs=10)
    assert a == b and (a / "dataset.toml").is_file() and calls == [(7, 10)]
    simulate_cached(sc, cache, epochs=20)
    assert calls[-1] == (7, 20)
    with pytest.raises(RuntimeError):
        simulate_cached(sc, cache, epochs=10, seed=13)
    assert sorted(p.name for p in cache.iterdir()) == sorted([a.name, simulate_cached(sc, cache, 20).name])
    # a changed scenario replaces its stale cached dataset (same seed and epochs), keeps the others
    sc.write_text("x = 2\n")
    c = simulate_cached(sc, cache, epochs=10)
    assert c != a and not a.exists() and len(list(cache.iterdir())) == 2


def test_a_fresh_run_removes_stale_estimators(tmp_path):
    ds = make_dataset(tmp_path)
    out = tmp_path / "r"
    run(ds, EstimationConfig(), [OracleEstimator("lkf", ds), OracleEstimator("iekf", ds)], out,
        assigner=FakeAssigner())
    s = run(ds, EstimationConfig(), [OracleEstimator("lkf", ds)], out, assigner=FakeAssigner()).summary
    assert set(s["estimators"]) == {"pose", "lkf"}
    assert rio.list_trajectories(out) == ["lkf", "pose"]
    assert not (out / "covariance_iekf.npy").exists()


class WallAssigner:
    """Assigns every point: to one plane of normal east on even calls' epochs (a canyon: north, up and two
    angles unconstrained), to three orthogonal planes (round robin) otherwise; sigma 2 cm."""

    def __init__(self):
        self.calls = 0

    def assign(self, points_b, pose, pose_cov):
        self.calls += 1
        P = np.asarray(points_b, float)
        M = len(P)
        if int(round(float(np.abs(P).sum()) * 1e3)) % 2 == 0:
            nrm = np.tile([1.0, 0.0, 0.0], (M, 1))
        else:
            nrm = np.eye(3)[np.arange(M) % 3]
        return Assignment(P, nrm, np.zeros(M), np.full(M, 0.02), np.zeros(M, dtype=int), ("w",), ("model",))


class AssigningEstimator(OracleEstimator):
    """The oracle that assigns every epoch's own points_b (as the real estimators do); `copy` passes copies
    instead (nothing recognisable: the pipeline must re-assign at the estimated poses)."""

    def __init__(self, name, dataset, copy=False):
        super().__init__(name, dataset)
        self.copy = copy

    def run(self, epochs, ctx, progress=None):
        for ep in epochs:
            ctx.assigner.assign(ep.points_b.copy() if self.copy else ep.points_b, ctx.initial.pose, np.eye(6))
        return super().run(epochs, ctx, progress)


def test_degenerate_axes_column_summary_and_warning(tmp_path, caplog):
    from georef_fg.evaluation.degeneracy import analyse_run

    ds = make_dataset(tmp_path)
    out = tmp_path / "r"
    assigner = WallAssigner()
    with caplog.at_level(logging.WARNING):
        res = run(ds, EstimationConfig(), [AssigningEstimator("iekf", ds), AssigningEstimator("smoother", ds, True),
                                           NoPointsEstimator("lkf", ds)], out, assigner=assigner)
    # an independent analysis: the same assignments at the estimated poses
    epochs = prepare_epochs(ds, EstimationConfig())
    tr = res.results["iekf"]
    asg = [WallAssigner().assign(e.points_b, None, None) for e in epochs]
    expected = analyse_run(asg, list(zip(tr.positions, tr.euler_rad))).labels
    assert any(expected) and not all(expected)          # both kinds of epochs occur
    s = rio.read_summary(out)
    for name in ("iekf", "smoother"):
        labels = rio.read_trajectory_csv(out / f"trajectory_{name}.csv").degenerate_axes
        assert list(labels) == expected
        e = s["estimators"][name]
        assert e["degenerate_epochs"] == {ax: sum(ax in lab.split(";") for lab in labels)
                                          for ax in ("east", "north", "up", "omega", "phi", "kappa")}
        assert e["degenerate_epochs_total"] == sum(bool(lab) for lab in labels)
        assert f"{name}: {e['degenerate_epochs_total']} of {K} epochs" in caplog.text
    assert s["estimators"]["iekf"]["degenerate_epochs"]["north"] > 0
    assert s["estimators"]["iekf"]["degenerate_epochs"]["east"] == 0
    # iekf: K + 1 calls (the oracle also assigns epoch 0 once more); the smoother's K copies were not
    # recognised, its epoch 0 was (the oracle's call): the other K - 1 epochs re-assigned at its poses
    assert assigner.calls == (K + 1) + (K + 1) + (K - 1)
    for name in ("lkf", "pose"):   # no point observations: the column stays empty, no summary entry
        assert set(rio.read_trajectory_csv(out / f"trajectory_{name}.csv").degenerate_axes) == {""}
        assert "degenerate_epochs" not in s["estimators"][name]


class NoPointsEstimator(OracleEstimator):
    def _result(self, name, epochs, offset):
        r = super()._result(name, epochs, offset)
        z = np.zeros(len(epochs), dtype=int)
        return EstimationResult(**{**r.__dict__, "n_points": z, "n_planes": z, "assigned_plane_ids": ()})

    def run(self, epochs, ctx, progress=None):
        return self._result(self.name, epochs, self.offset)

