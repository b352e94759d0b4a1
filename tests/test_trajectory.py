"""Trajectory CSV and TUM files: round trips, quaternions, bad time stamps."""
from __future__ import annotations

import numpy as np
import pytest

from georef_fg.conventions import euler_to_matrix, orthonormalize
from georef_fg.errors import DataError
from georef_fg.conventions import matrix_to_quaternion, quaternion_to_matrix
from georef_fg.io.trajectory import (read_trajectory_csv, read_tum,
                                     write_trajectory_csv, write_tum)


def _track(rng, k=50):
    times = 100.0 + np.cumsum(rng.uniform(0.05, 0.15, k))
    t = np.column_stack([327500 + rng.normal(0, 10, k), 5727500 + rng.normal(0, 10, k), 20 + rng.normal(0, 1, k)])
    theta = np.column_stack([rng.uniform(-0.3, 0.3, k), rng.uniform(-0.3, 0.3, k), rng.uniform(-np.pi, np.pi, k)])
    return times, t, theta


def test_csv_round_trip(tmp_path, rng):
    times, t, theta = _track(rng)
    sig = np.abs(rng.normal(0, 0.01, (len(times), 6)))
    n_points = rng.integers(0, 5000, len(times))
    p = write_trajectory_csv(tmp_path / "traj.csv", times, t, theta, sigmas=sig, extra={"n_points": n_points})
    header = p.read_text().splitlines()[0].split(",")
    assert header[:7] == ["time", "east", "north", "up", "omega_deg", "phi_deg", "kappa_deg"]
    assert header[7:] == ["sigma_east", "sigma_north", "sigma_up", "sigma_omega_deg", "sigma_phi_deg",
                          "sigma_kappa_deg", "n_points"]
    tr = read_trajectory_csv(p)
    assert np.allclose(tr.times_s, times, atol=1e-9) and np.allclose(tr.t, t, atol=1e-6)
    assert np.allclose(tr.theta, theta, atol=1e-10)
    assert np.allclose(tr.sigmas, sig, rtol=1e-5)
    assert tr.extra["n_points"].tolist() == n_points.tolist()


def test_csv_without_sigmas(tmp_path, rng):
    times, t, theta = _track(rng, 5)
    tr = read_trajectory_csv(write_trajectory_csv(tmp_path / "a.csv", times, t, theta))
    assert tr.sigmas is None and tr.extra == {} and len(tr) == 5


@pytest.mark.parametrize("bad_time, what", [(100.1, "duplicate"), (100.05, "non-monotonic")])
def test_csv_bad_times_name_file_and_line(tmp_path, bad_time, what):
    p = tmp_path / "bad.csv"
    p.write_text("time,east,north,up,omega_deg,phi_deg,kappa_deg\n"
                 "100.0,1,2,3,0,0,0\n100.1,1,2,3,0,0,0\n"
                 f"{bad_time},1,2,3,0,0,0\n100.3,1,2,3,0,0,0\n")
    with pytest.raises(DataError) as exc:
        read_trajectory_csv(p)
    assert str(exc.value).startswith(f"{p}: line 4: {what}")


def test_csv_missing_column_and_bad_number(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("time,east,north,omega_deg,phi_deg,kappa_deg\n1,2,3,4,5,6\n")
    with pytest.raises(DataError, match="missing column"):
        read_trajectory_csv(p)
    q = tmp_path / "n.csv"
    q.write_text("time,east,north,up,omega_deg,phi_deg,kappa_deg\n1,2,x,3,0,0,0\n")
    with pytest.raises(DataError, match="line 2"):
        read_trajectory_csv(q)
    r = tmp_path / "nan.csv"
    r.write_text("time,east,north,up,omega_deg,phi_deg,kappa_deg\n1,2,nan,3,0,0,0\n")
    with pytest.raises(DataError, match="line 2: NaN"):
        read_trajectory_csv(r)


def test_quaternions_match_gtsam(rng):
    import gtsam

    theta = rng.uniform(-3, 3, (200, 3))
    R = euler_to_matrix(theta)
    q = matrix_to_quaternion(R)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0) and np.all(q[:, 3] >= 0)
    assert np.allclose(quaternion_to_matrix(q), R, atol=1e-12)
    for i in range(0, 200, 20):
        g = gtsam.Rot3(orthonormalize(R[i])).toQuaternion()  # Eigen quaternion: w, x, y, z
        ref = np.array([g.x(), g.y(), g.z(), g.w()])
        ref *= np.sign(ref[3]) if ref[3] != 0 else 1.0
        assert np.allclose(q[i], ref, atol=1e-9)
    # the 180-degree branches
    for M in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        assert np.allclose(quaternion_to_matrix(matrix_to_quaternion(M)), M, atol=1e-12)


def test_tum_round_trip(tmp_path, rng):
    times, t, theta = _track(rng)
    theta[:, 1] = np.clip(theta[:, 1], -1.3, 1.3)
    p = write_tum(tmp_path / "t.tum", times, t, theta)
    first = [ln for ln in p.read_text().splitlines() if not ln.startswith("#")][0].split()
    assert len(first) == 8
    tr = read_tum(p)
    assert np.allclose(tr.times_s, times, atol=1e-9) and np.allclose(tr.t, t, atol=1e-6)
    assert np.allclose(euler_to_matrix(tr.theta), euler_to_matrix(theta), atol=1e-10)


def test_tum_bad_lines(tmp_path):
    p = tmp_path / "bad.tum"
    p.write_text("# comment\n1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match="line 3: duplicate"):
        read_tum(p)
    q = tmp_path / "short.tum"
    q.write_text("1.0 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match="line 1"):
        read_tum(q)
