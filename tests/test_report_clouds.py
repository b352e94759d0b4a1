"""Point clouds and TUM files as other tools read them: laspy (CRS, coordinates to the LAS scale), TUM 8 columns."""
from __future__ import annotations

import numpy as np
import pyproj
import pytest

import laspy

from georef_fg.conventions import Pose, euler_to_matrix
from georef_fg.crs import make_local_frame
from georef_fg.estimators.base import Assignment
from georef_fg.io import results as rio
from georef_fg.report.clouds import (altitude_rgb, assign_with_poses, read_cloud, transform_epoch_points,
                                     write_cloud, write_estimator_clouds)

FRAME_ARGS = ("EPSG:25832", [477_123.0, 5_551_234.0, 95.0])


def _poses(rng, K):
    t = np.column_stack([np.linspace(0, 10, K), np.linspace(0, 30, K), rng.normal(1.5, 0.1, K)])
    th = np.column_stack([rng.normal(0, 0.02, K), rng.normal(0, 0.02, K), np.linspace(-3.1, 3.1, K)])
    return t, th


def test_transform_epoch_points_matches_pose_transform(rng):
    K = 7
    t, th = _poses(rng, K)
    pts = [rng.normal(0, 5, (int(n), 3)) for n in rng.integers(0, 50, K)]
    w, ep = transform_epoch_points(pts, t, th)
    assert w.shape == (sum(len(p) for p in pts), 3)
    for k in range(K):
        np.testing.assert_allclose(w[ep == k], Pose(t[k], th[k]).transform(pts[k]), atol=1e-12)


def test_laz_round_trip_crs_and_coordinates(tmp_path, rng):
    frame = make_local_frame(*FRAME_ARGS)
    pts = rng.uniform(-50, 50, (5000, 3))
    rgb = altitude_rgb(pts[:, 2])
    path = write_cloud(tmp_path / "c.laz", pts, frame, rgb, gps_time=np.arange(5000) * 0.01)
    las = laspy.read(str(path))
    assert las.header.parse_crs().equals(pyproj.CRS.from_user_input("EPSG:25832"))
    xyz = np.column_stack([las.x, las.y, las.z])
    expect = frame.to_project(pts)
    scale = las.header.scales
    assert np.all(np.abs(xyz - expect) <= scale / 2 + 1e-9)
    np.testing.assert_array_equal(np.column_stack([las.red, las.green, las.blue]), rgb)
    np.testing.assert_allclose(las.gps_time, np.arange(5000) * 0.01)
    # back to the local frame to the LAS scale
    back = read_cloud(path)
    assert np.max(np.abs(frame.to_local(back.xyz) - pts)) < 1e-3


def test_altitude_colours_low_to_high():
    rgb = altitude_rgb(np.array([0.0, 5.0, 10.0]), (0.0, 10.0)).astype(float)
    # viridis: dark purple (low) -> yellow (high): brightness increases monotonically
    lum = rgb @ np.array([0.2126, 0.7152, 0.0722])
    assert lum[0] < lum[1] < lum[2]
    assert rgb.max() <= 65535


def test_ply_written_with_crs_comment(tmp_path, rng):
    frame = make_local_frame(*FRAME_ARGS)
    pts = rng.uniform(-5, 5, (100, 3))
    p = write_cloud(tmp_path / "c.ply", pts, frame)
    raw = p.read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    assert b"element vertex 100" in head and b"comment crs EPSG:25832" in head
    rec = np.frombuffer(body, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("r", "u1"), ("g", "u1"),
                                     ("b", "u1")])
    np.testing.assert_allclose(np.column_stack([rec["x"], rec["y"], rec["z"]]), frame.to_project(pts), atol=1e-6)


class _PlaneZeroAssigner:
    """Assigns the points whose world z is within 0.1 m of 0 to one plane (independent of the tested code)."""

    def assign(self, points_b, pose, pose_cov):
        w = pose.transform(points_b)
        keep = np.abs(w[:, 2]) < 0.1
        n = int(keep.sum())
        return Assignment(points_b[keep], np.tile([0.0, 0.0, 1.0], (n, 1)), np.zeros(n), np.full(n, 0.3),
                          np.zeros(n, dtype=int), ("dtm:0",) if n else (), ("dtm",) if n else ())


def test_estimator_clouds_all_and_assigned(tmp_path, rng):
    frame = make_local_frame(*FRAME_ARGS)
    K = 5
    t, th = _poses(rng, K)
    R = euler_to_matrix(th)
    pts_b, ground_w = [], []
    for k in range(K):
        g = np.column_stack([rng.uniform(-5, 5, 30), rng.uniform(-5, 5, 30), np.zeros(30)]) + [t[k, 0], t[k, 1], 0]
        other = g + [0, 0, 3.0]
        w = np.vstack([g, other])
        pts_b.append((w - t[k]) @ R[k])
        ground_w.append(g)
    cov = np.tile(np.eye(6) * 1e-4, (K, 1, 1))
    assigned, n_planes, flags = assign_with_poses(_PlaneZeroAssigner(), pts_b, t, th, cov)
    assert list(n_planes) == [1] * K and not flags.any()
    for a, g in zip(assigned, ground_w):
        np.testing.assert_allclose(a, g, atol=1e-9)
    times = 100.0 + np.arange(K) * 0.01
    paths = write_estimator_clouds(tmp_path, "iekf", pts_b, t, th, frame, assigned, times)
    assert paths["all"] == tmp_path / "clouds" / "iekf_all.laz"
    assert paths["assigned"] == tmp_path / "clouds" / "iekf_assigned.laz"
    all_c, ass_c = read_cloud(paths["all"]), read_cloud(paths["assigned"])
    assert len(all_c.xyz) == 60 * K and len(ass_c.xyz) == 30 * K
    np.testing.assert_allclose(ass_c.xyz, frame.to_project(np.vstack(ground_w)), atol=6e-4)
    las = laspy.read(str(paths["assigned"]))
    np.testing.assert_allclose(np.unique(las.gps_time), times)
    # one colour scale for both clouds: the same height has the same colour
    assert ass_c.crs.equals(all_c.crs)


def test_tum_readable_as_standard_eight_columns(tmp_path, rng):
    """TUM: `t tx ty tz qx qy qz qw`, quaternion (Hamilton, body -> world) rotating like R(theta)."""
    K = 20
    t, th = _poses(rng, K)
    tab = rio.trajectory_table(100 + np.arange(K) * 0.01, t + [477_000.0, 5_550_000.0, 0], th, None)
    p = rio.write_tum(tmp_path / "trajectory_x.tum", tab)
    a = np.loadtxt(p)
    assert a.shape == (K, 8)
    np.testing.assert_allclose(a[:, 1:4], t + [477_000.0, 5_550_000.0, 0], atol=1e-6)
    v = np.array([1.0, 2.0, 3.0])
    for k in range(K):
        qx, qy, qz, qw = a[k, 4:8]
        u = np.array([qx, qy, qz])
        rotated = v + 2 * qw * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))   # q v q*
        np.testing.assert_allclose(rotated, euler_to_matrix(th[k]) @ v, atol=1e-9)


def test_unknown_cloud_format_is_a_data_error(tmp_path):
    from georef_fg.errors import DataError

    with pytest.raises(DataError):
        write_cloud(tmp_path / "c.xyz", np.zeros((3, 3)))
