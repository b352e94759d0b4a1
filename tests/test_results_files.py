"""Results files: exact CSV/TUM formats, quaternion order, round trips, atomic writes, no NaN."""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from georef_fg.conventions import euler_to_matrix
from georef_fg.errors import DataError
from georef_fg.io import results as rio


def _table(K=5, rng=None):
    rng = rng or np.random.default_rng(3)
    th = rng.uniform(-0.5, 0.5, (K, 3))
    th[:, 2] = rng.uniform(-3.0, 3.0, K)
    cov = np.zeros((K, 6, 6))
    for k in range(K):
        cov[k] = np.diag(rng.uniform(1e-6, 1e-2, 6))
    xyz = np.column_stack([rng.uniform(400000, 600000, K), rng.uniform(5.7e6, 5.8e6, K), rng.uniform(50, 120, K)])
    return rio.trajectory_table(np.arange(K) * 0.01 + 1234.5, xyz, th, cov, rng.integers(0, 900, K),
                                rng.integers(0, 40, K)), th, cov


def test_csv_header_and_row_format(tmp_path):
    tab = rio.trajectory_table(np.array([0.5]), np.array([[500000.123456, 5700000.5, 100.25]]),
                               np.radians([[1.0, -2.0, 90.0]]),
                               np.diag([0.01, 0.04, 0.09, np.radians(0.1) ** 2, np.radians(0.2) ** 2,
                                        np.radians(0.3) ** 2])[None], np.array([812]), np.array([17]))
    p = rio.write_trajectory_csv(tmp_path / "trajectory_x.csv", tab)
    lines = p.read_text().splitlines()
    # ARCHITECTURE.md's 15 columns first and in order, then the degeneracy labels and the robustness counts
    # (empty: not analysed / not available)
    assert lines[0] == ("time,east,north,up,omega_deg,phi_deg,kappa_deg,sigma_east,sigma_north,sigma_up,"
                        "sigma_omega_deg,sigma_phi_deg,sigma_kappa_deg,n_points,n_planes,degenerate_axes,"
                        "n_rejected,n_downweighted")
    assert tuple(lines[0].split(",")[:15]) == rio.TRAJECTORY_COLUMNS
    v = lines[1].split(",")
    assert len(v) == 18 and v[15:] == ["", "", ""]
    assert v[0] == "0.500000" and v[1] == "500000.123456" and v[2] == "5700000.500000"
    assert float(v[4]) == pytest.approx(1.0, abs=1e-9) and float(v[6]) == pytest.approx(90.0, abs=1e-9)
    assert [float(x) for x in v[7:13]] == pytest.approx([0.1, 0.2, 0.3, 0.1, 0.2, 0.3], rel=1e-6)
    assert v[13:15] == ["812", "17"]


def test_csv_round_trip(tmp_path):
    tab, th, cov = _table(50)
    p = rio.write_trajectory_csv(tmp_path / "t.csv", tab)
    back = rio.read_trajectory_csv(p)
    np.testing.assert_allclose(back.times_s, tab.times_s, atol=1e-6)
    np.testing.assert_allclose(back.xyz, tab.xyz, atol=1e-6)
    np.testing.assert_allclose(back.euler_deg, np.degrees(th), atol=1e-9)
    np.testing.assert_allclose(back.sigmas[:, :3], np.sqrt(np.diagonal(cov, axis1=1, axis2=2))[:, :3], rtol=1e-6)
    np.testing.assert_array_equal(back.n_points, tab.n_points)
    np.testing.assert_array_equal(back.n_planes, tab.n_planes)


def test_tum_format_and_quaternion_order(tmp_path):
    tab = rio.trajectory_table(np.array([10.0]), np.array([[1.0, 2.0, 3.0]]), np.radians([[0.0, 0.0, 90.0]]), None)
    p = rio.write_tum(tmp_path / "a.tum", tab)
    line = p.read_text().strip()
    vals = line.split(" ")
    assert len(vals) == 8
    # t tx ty tz qx qy qz qw: a yaw of 90 deg is (0, 0, sin 45, cos 45)
    np.testing.assert_allclose([float(x) for x in vals], [10, 1, 2, 3, 0, 0, math.sqrt(0.5), math.sqrt(0.5)],
                               atol=1e-12)


def test_tum_round_trip_and_quaternion_matches_rotation(tmp_path):
    tab, th, _ = _table(200, np.random.default_rng(11))
    q = rio.matrix_to_quaternion(euler_to_matrix(th))
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(rio.quaternion_to_matrix(q), euler_to_matrix(th), atol=1e-12)
    p = rio.write_tum(tmp_path / "b.tum", tab)
    t, xyz, eul = rio.read_tum(p)
    np.testing.assert_allclose(t, tab.times_s, atol=1e-6)
    np.testing.assert_allclose(xyz, tab.xyz, atol=1e-6)
    np.testing.assert_allclose(euler_to_matrix(eul), euler_to_matrix(th), atol=1e-10)


def test_quaternion_of_near_180_degree_rotations():
    th = np.array([[np.pi - 1e-9, 0.0, 0.0], [0.0, 0.0, np.pi], [0.3, -0.2, -np.pi + 1e-12]])
    R = euler_to_matrix(th)
    np.testing.assert_allclose(rio.quaternion_to_matrix(rio.matrix_to_quaternion(R)), R, atol=1e-12)


def test_nan_is_refused_and_json_has_no_nan(tmp_path):
    tab, _, _ = _table(3)
    xyz = tab.xyz.copy()
    xyz[1, 2] = np.nan
    bad = rio.TrajectoryTable(tab.times_s, xyz, tab.euler_deg, tab.sigmas, tab.n_points, tab.n_planes)
    with pytest.raises(DataError, match="row 1"):
        rio.write_trajectory_csv(tmp_path / "x.csv", bad)
    assert not (tmp_path / "x.csv").exists()
    rio.write_summary(tmp_path, {"a": float("nan"), "b": np.float64(np.inf), "c": np.arange(2), "d": (1, 2.5)})
    text = (tmp_path / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": None, "c": [0, 1], "d": [1, 2.5]}
    assert rio.read_summary(tmp_path)["d"] == [1, 2.5]


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "summary.json"
    target.write_text("old")

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(rio.os, "replace", boom)
    with pytest.raises(OSError):
        rio.atomic_write_text(target, "new")
    monkeypatch.undo()
    assert target.read_text() == "old"
    assert sorted(os.listdir(tmp_path)) == ["summary.json"]  # no temporary file left behind


def test_reference_csv_round_trip_and_errors(tmp_path):
    t = np.array([0.0, 0.01, 0.02])
    xyz = np.array([[500000.0, 5.7e6, 100.0], [500000.01, 5.7e6 + 0.02, 100.0], [500000.02, 5.7e6 + 0.04, 100.1]])
    p = rio.write_reference_csv(tmp_path / "reference.csv", t, xyz)
    assert p.read_text().splitlines()[0] == "time,east,north,up"
    t2, x2 = rio.read_reference_csv(p)
    np.testing.assert_allclose(t2, t)
    np.testing.assert_allclose(x2, xyz, atol=1e-6)
    (tmp_path / "bad.csv").write_text("time,x,y,z\n0,1,2,3\n1,1,2,3\n")
    with pytest.raises(DataError, match="missing column"):
        rio.read_reference_csv(tmp_path / "bad.csv")
    with pytest.raises(DataError, match="not found"):
        rio.read_reference_csv(tmp_path / "none.csv")


def test_covariances_round_trip_and_listing(tmp_path):
    _, _, cov = _table(4)
    rio.write_covariances(tmp_path / "covariance_iekf.npy", cov)
    np.testing.assert_array_equal(rio.read_covariances(tmp_path / "covariance_iekf.npy"), cov)
    assert rio.read_covariances(tmp_path / "nothing.npy") is None
    for n in ("lkf", "isam2-smoothed"):
        (tmp_path / f"trajectory_{n}.csv").write_text("x")
    assert rio.list_trajectories(tmp_path) == ["isam2-smoothed", "lkf"]


def test_atomic_write_honours_the_umask(tmp_path):
    """mkstemp creates 0600 files; results must get the ordinary permissions (0666 & ~umask)."""
    import os
    import stat

    from georef_fg.io.results import atomic_write_text

    mask = os.umask(0o022)
    os.umask(mask)
    p = atomic_write_text(tmp_path / "x.json", "{}")
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask
