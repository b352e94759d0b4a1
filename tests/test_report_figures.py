"""Figure helpers against closed forms, and every plot function on short and degenerate inputs."""
from __future__ import annotations

import numpy as np
import pytest

from georef_fg.report import figures as F
from georef_fg.report.data import cumulative_rmse


def test_cumulative_rmse_closed_form_and_nan():
    e = np.array([[3.0, 0, 0], [np.nan, 0, 0], [4.0, 0, 0], [0.0, 0, 0]])
    c = cumulative_rmse(e)
    np.testing.assert_allclose(c[:, 0], [3.0, 3.0, np.sqrt(12.5), np.sqrt(25 / 3)])
    assert np.isnan(cumulative_rmse(np.full((2, 3), np.nan))).all()


def test_running_mean_and_noise_detection(rng):
    t = np.arange(1000) * 0.01
    v = 2.0 * t
    r = F.running_mean(t, v, 0.21)                       # 21 samples, centred: exact inside
    np.testing.assert_allclose(r[50:-50], v[50:-50], atol=1e-9)
    assert F.running_mean(t[:5], v[:5], 1.0).shape == (5,)
    white = rng.normal(size=1000)
    assert F.is_noisy(white)
    assert not F.is_noisy(np.cumsum(white))              # a random walk is smooth enough for a line
    assert not F.is_noisy(white[:100])                   # short series stay lines


@pytest.mark.slow
@pytest.mark.parametrize("K", [1, 3, 600])
def test_every_plot_writes_a_png(tmp_path, rng, K):
    t = 100.0 + np.arange(K) * 0.01
    err = rng.normal(0, 0.05, (K, 3))
    err[0] = np.nan                                     # no reference at the first epoch
    sig = np.full((K, 3), 0.05)
    pos = np.column_stack([np.zeros(K), np.linspace(0, 5, K), np.zeros(K)])
    eul = rng.normal(0, 1.0, (K, 3))
    planes = rng.integers(0, 30, K)
    paths = [
        F.plot_plan_view(tmp_path / "plan.png", {"iekf": pos}, None, None, pos[:, :2], pose_xy=pos[:, :2] + 1),
        F.plot_point_clouds(tmp_path / "cl.png", rng.normal(size=(50, 3)), rng.normal(size=(10, 3))),
        F.plot_point_clouds(tmp_path / "clp.png", rng.normal(size=(50, 3)), None, view="plan"),
        F.plot_pose_change(tmp_path / "pc.png", t, pos, eul, sig, np.full((K, 3), 0.1), planes, "iekf"),
        F.plot_pose_change(tmp_path / "pc2.png", t, pos, eul, sig, np.full((K, 3), 0.1), None, "pose"),
        F.plot_reference_deviation(tmp_path / "dev.png", {"pose": (t, err), "lkf": (t, err / 2)}),
        F.plot_cumulative_rmse(tmp_path / "cr.png", {"iekf": (t, cumulative_rmse(err)),
                                                     "lkf": (t, 50 * cumulative_rmse(err))},
                               (t, planes > 10, "constraint active", True)),
        F.plot_error_bands(tmp_path / "eb.png", {"isam2": (t, err, sig), "smoother": (t, err / 2, sig / 2)}),
        F.plot_nees(tmp_path / "nees.png", {"iekf": (t, np.sum((err / sig) ** 2, axis=1))}, 3, (0.22, 9.35)),
        F.plot_degeneracy(tmp_path / "deg.png", {"iekf": (t, np.where(planes > 10, "", "north;kappa")),
                                                 "isam2": (t, [""] * K)}),
    ]
    for p in paths:
        assert p.is_file() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_style_is_fixed_per_estimator():
    assert F.style("iekf")["color"] != F.style("lkf")["color"]
    assert F.style("iekf") == F.style("iekf", 5)
    assert F.style("unknown-thing", 0)["color"] in F.OKABE_ITO.values()


def test_weak_axis_matrix_and_runs():
    W = F.weak_axis_matrix(["", "north;kappa", "north", "", "east;north;up;omega;phi;kappa"])
    assert W.shape == (6, 5)
    np.testing.assert_array_equal(W[1], [False, True, True, False, True])      # north
    np.testing.assert_array_equal(W[5], [False, True, False, False, True])     # kappa
    assert W[:, 4].all() and not W[:, 0].any() and not W[:, 3].any()
    a, b = F._runs(W[1])
    assert a.tolist() == [1, 4] and b.tolist() == [3, 5]
    assert F.weak_axis_matrix([]).shape == (6, 0)
