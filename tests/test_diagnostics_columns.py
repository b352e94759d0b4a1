"""Per-epoch robustness diagnostics in the results (issue 8): the `n_rejected` and `n_downweighted` columns of
trajectory_<name>.csv and their sums in summary.json.

- georef_fg.estimators.graph.robust_weights against closed-form Huber / Cauchy weights of known residuals;
- the CSV columns: round trip, files without them (older 15/16-column files), bad values;
- runs of a 60-epoch urban canyon without any noise or model error (world = model, noise-free scans, exact pose
  information and start pose) and of the same canyon with injected faults (20 % clutter, facade UC_W00_wall0
  moved by 0.5 m, a 100 m pose-information burst of 0.1 s), all with the robust settings: nothing is
  down-weighted on the clean run, the pose burst is down-weighted in every one of its epochs, clutter raises
  the rejected points, and the columns obey the closed-form bookkeeping of every epoch.
"""
from __future__ import annotations

import math
import re
from pathlib import Path

import gtsam
import numpy as np
import pytest

from georef_fg import pipeline
from georef_fg.errors import DataError
from georef_fg.estimators.graph import factors as fac
from georef_fg.estimators.graph import robust_weights as rw
from georef_fg.estimators.graph.keys import X
from georef_fg.io import results as rio
from georef_fg.io.dataset import load_dataset
from georef_fg.sim.scenarios import simulate

REPO = Path(__file__).resolve().parents[1]
BASE = REPO / "scenarios" / "urban_canyon_artificial.toml"
EPOCHS = 60
BURST = (0.2, 0.1)                     # pose-information outlier burst: start (s), duration (s): epochs 20..29
ESTIMATORS = ["iekf", "isam2", "fixed-lag", "smoother"]


# ------------------------------------------------------------------------------------- robust weights
def _factor(e: np.ndarray, sigma: float, kernel: str, k: float):
    """A point-plane factor on X(3) whose residuals at the identity pose are exactly e (points on the x axis,
    normal x, offset 0)."""
    n = e.size
    pts = np.column_stack([e, np.zeros(n), np.zeros(n)])
    return fac.point_plane_factor(X(3), pts, np.tile([1.0, 0.0, 0.0], (n, 1)), np.zeros(n), np.full(n, sigma),
                                  kernel, k)


@pytest.mark.parametrize("kernel", ["huber", "cauchy"])
def test_downweighted_iff_whitened_norm_beyond_the_kernel_threshold(kernel):
    vals = gtsam.Values()
    vals.insert(X(3), gtsam.Pose3())
    k, sigma, n = 1.345, 0.2, 9
    kg = k * math.sqrt(n)                    # the group threshold of factors.robust_noise
    base = np.linspace(-1.0, 1.0, n)
    base /= np.linalg.norm(base / sigma)     # whitened norm 1
    for r in (0.5 * kg, 0.99 * kg, 1.01 * kg, 3.0 * kg):
        f = _factor(base * r, sigma, kernel, k)
        w, limit = rw.factor_weight(f, vals)
        expected = min(1.0, kg / r) if kernel == "huber" else 1.0 / (1.0 + (r / kg) ** 2)
        assert w == pytest.approx(expected, rel=1e-9)
        assert rw.is_downweighted(f, vals) == (r > kg)
    gaussian = _factor(base * 10 * kg, sigma, "none", k)
    assert rw.factor_weight(gaussian, vals) is None and not rw.is_downweighted(gaussian, vals)


def test_count_per_epoch_uses_the_pose_key():
    vals = gtsam.Values()
    for j in range(4):
        vals.insert(X(j), gtsam.Pose3())
    e = np.array([1.0, -1.0, 2.0, 0.5, -2.0])
    g = gtsam.NonlinearFactorGraph()
    g.add(_factor(e, 0.01, "huber", 1.345))      # far beyond: X(3)
    g.add(_factor(e, 100.0, "huber", 1.345))     # inside: X(3)
    g.add(_factor(e, 0.01, "none", 1.345))       # Gaussian: never counted
    f = fac.point_plane_factor(X(1), np.array([[5.0, 0, 0]] * 5), np.tile([1.0, 0, 0], (5, 1)), np.zeros(5),
                               np.full(5, 0.01), "cauchy", 1.0)
    g.add(f)
    assert rw.count_per_epoch(rw.graph_factors(g), vals, 4).tolist() == [0, 1, 0, 1]
    from georef_fg.config import GraphConfig

    assert rw.count_graph(g, vals, 4, GraphConfig()).tolist() == [0, 0, 0, 0]     # no robust settings: zeros


# ----------------------------------------------------------------------------------------- CSV columns
def _table(K=4, rej=True, down=True):
    return rio.trajectory_table(np.arange(K) * 0.01, np.zeros((K, 3)) + [364560.0, 5621380.0, 55.0],
                                np.zeros((K, 3)), np.tile(np.eye(6) * 1e-4, (K, 1, 1)), np.arange(K), np.ones(K),
                                None, np.array([3, 0, 7, 1]) if rej else None,
                                np.array([0, 2, 0, 1]) if down else None)


def test_count_columns_round_trip_and_old_files(tmp_path):
    p = tmp_path / "trajectory_x.csv"
    rio.write_trajectory_csv(p, _table())
    header = p.read_text().splitlines()[0].split(",")
    assert header[:15] == list(rio.TRAJECTORY_COLUMNS) and header[15:] == ["degenerate_axes", "n_rejected",
                                                                           "n_downweighted"]
    t = rio.read_trajectory_csv(p)
    assert t.n_rejected.tolist() == [3, 0, 7, 1] and t.n_downweighted.tolist() == [0, 2, 0, 1]
    rio.write_trajectory_csv(p, _table(rej=False, down=False))          # estimators without them: empty
    assert p.read_text().splitlines()[1].endswith(",,,")
    t = rio.read_trajectory_csv(p)
    assert t.n_rejected is None and t.n_downweighted is None
    lines = p.read_text().splitlines()                                   # a file of the 16-column format
    old = [",".join(ln.split(",")[:16]) for ln in lines]
    p.write_text("\n".join(old) + "\n")
    t = rio.read_trajectory_csv(p)
    assert t.n_rejected is None and len(t) == 4 and t.degenerate_axes == ("",) * 4


@pytest.mark.parametrize("bad", ["2.5", "-1", "x"])
def test_bad_count_values_are_data_errors(tmp_path, bad):
    p = tmp_path / "trajectory_x.csv"
    rio.write_trajectory_csv(p, _table())
    lines = p.read_text().splitlines()
    parts = lines[2].split(",")
    parts[16] = bad
    lines[2] = ",".join(parts)
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match="n_rejected"):
        rio.read_trajectory_csv(p)


def test_partly_empty_or_negative_counts_are_refused(tmp_path):
    p = tmp_path / "trajectory_x.csv"
    rio.write_trajectory_csv(p, _table())
    text = p.read_text().splitlines()
    parts = text[1].split(",")
    parts[17] = ""
    text[1] = ",".join(parts)
    p.write_text("\n".join(text) + "\n")
    with pytest.raises(DataError, match="n_downweighted"):
        rio.read_trajectory_csv(p)
    bad = _table()
    with pytest.raises(DataError, match="negative"):
        rio.write_trajectory_csv(p, rio.TrajectoryTable(**{**bad.__dict__, "n_rejected": np.array([0, -1, 0, 0])}))


# ----------------------------------------------------------------------------------- clean and faulted
CLEAN = """
[simulation.world.effects]
facade_offset_sigma_m = 0.0
facade_tilt_sigma_deg = 0.0
window_recess_m = 0.0
balcony_probability = 0.0
roof_overhang_m = 0.0
terrain_roughness_sigma_m = 0.0
curb_height_m = 0.0
sidewalk_width_m = 0.0
parked_cars = 0
clutter_objects = 0
window_interior_probability = 0.0
entrance_recess_probability = 0.0
loggia_probability = 0.0
oriel_probability = 0.0
shop_front_probability = 0.0
downpipe_probability = 0.0
bicycles = 0
trees = 0
bushes = 0
"""
EXACT_POSE = """
[simulation.poses.riegl]
deviation_start_m = [0.0, 0.0, 0.0]
deviation_end_m = [0.0, 0.0, 0.0]
jump_m = [0.0, 0.0, 0.0]
orientation_drift_deg = [0.0, 0.0, 0.0]
noise_position_m = 0.0
noise_orientation_deg = 0.0

[simulation.poses.initial]
mode = "truth"
"""
FAULTS = f"""
[simulation.faults]
clutter_share = 0.2
moved_facade = "UC_W00_wall0"
moved_facade_m = 0.5
pose_outlier_m = [100.0, 0.0, 0.0]
pose_outlier_start_s = {BURST[0]}
pose_outlier_duration_s = {BURST[1]}
"""
ROBUST = """
[estimation.iekf]
innovation_gate_k = 3.0

[estimation.graph]
robust_kernel = "huber"
robust_pose_prior = true
"""


def _scenario(tmp: Path, name: str, faults: str) -> Path:
    s = BASE.read_text()
    s = re.sub(r"^epochs = \d+", f"epochs = {EPOCHS}", s, flags=re.M)
    s = re.sub(r"^range_noise_m = .*$", "range_noise_m = 0.0", s, flags=re.M)
    s = re.sub(r"^angle_noise_deg = .*$", "angle_noise_deg = 0.0", s, flags=re.M)
    s = s.replace('pose_information = "artificial"', 'pose_information = "riegl"')
    s = s.replace('kind = "urban_canyon"', 'kind = "urban_canyon"\n' + CLEAN, 1)
    s = s.replace("[estimation]\n", EXACT_POSE + faults + "\n" + ROBUST + "\n[estimation]\n", 1)
    p = tmp / f"{name}.toml"
    p.write_text(s)
    return p


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("diag")
    out = {}
    for name, faults in (("clean", ""), ("faulted", FAULTS)):
        sc = _scenario(tmp, name, faults)
        ds_dir = Path(simulate(sc, tmp / f"ds_{name}", progress=False))
        ds = load_dataset(ds_dir)
        cfg = pipeline.load_run_config(ds, sc, None)
        res = pipeline.run(ds, cfg, ESTIMATORS, tmp / f"out_{name}", dataset_path=ds_dir)
        epochs = pipeline.prepare_epochs(ds, cfg)
        out[name] = (res, tmp / f"out_{name}", np.array([e.points_b.shape[0] for e in epochs]),
                     np.array([e.time_s for e in epochs]))
    return out


NAMES = ["iekf", "isam2", "isam2-smoothed", "fixed-lag", "smoother"]


def _cols(out_dir: Path, name: str):
    return rio.read_trajectory_csv(out_dir / f"trajectory_{name}.csv")


def test_clean_noise_free_run_downweights_nothing(runs):
    res, out, n_in, _ = runs["clean"]
    for name in NAMES:
        t = _cols(out, name)
        e = res.summary["estimators"][name]
        assert t.n_downweighted is not None and t.n_downweighted.tolist() == [0] * EPOCHS, name
        assert e["downweighted_total"] == 0 and e["downweighted_epochs"] == 0, name
        assert e["rejected_points_total"] == int(t.n_rejected.sum()), name
    assert _cols(out, "pose").n_rejected is None          # the pose information assigns no points


def test_faults_are_counted_where_they_must_be(runs):
    res_c, out_c, n_in_c, _ = runs["clean"]
    res, out, n_in, times = runs["faulted"]
    burst = (times >= BURST[0] - 1e-9) & (times < BURST[0] + BURST[1] - 1e-9)
    assert burst.sum() == 10
    for name in NAMES:
        t = _cols(out, name)
        e = res.summary["estimators"][name]
        # the 100 m pose outlier is down-weighted (graph: robust pose prior) / gated (IEKF) in every burst epoch
        assert np.all(t.n_downweighted[burst] >= 1), (name, t.n_downweighted[burst])
        assert e["downweighted_total"] == int(t.n_downweighted.sum()) >= burst.sum(), name
        assert e["downweighted_epochs"] == int(np.count_nonzero(t.n_downweighted)), name
        assert e["rejected_points_total"] == int(t.n_rejected.sum()), name
        # clutter: more points rejected than on the clean run (clutter and the moved facade's points)
        assert t.n_rejected.sum() > _cols(out_c, name).n_rejected.sum(), name
    # bookkeeping of every epoch, in closed form: input points = used + gated + rejected (IEKF) and
    # = assigned + rejected (graph estimators, which remove no rows)
    for run_ in ("clean", "faulted"):
        res_, out_, n_in_, _ = runs[run_]
        t = _cols(out_, "iekf")
        gated = res_.results["iekf"].diagnostics["n_gated"]
        pose_blocks = res_.results["iekf"].diagnostics["n_pose_blocks_gated"]
        assert np.array_equal(t.n_points + gated + t.n_rejected, n_in_), run_
        assert np.array_equal(t.n_downweighted, gated + pose_blocks), run_
        for name in ("isam2", "fixed-lag"):
            t = _cols(out_, name)
            assert np.array_equal(t.n_points + t.n_rejected, n_in_), (run_, name)
    # the IEKF's gate acts on the pose burst (position block) and on nothing else of the pose information
    pb = res.results["iekf"].diagnostics["n_pose_blocks_gated"]
    assert np.all(pb[burst] >= 1)
