"""Property tests of georef_fg.conventions: Euler <-> matrix <-> gtsam, wrap, orthonormalize, Jacobians."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from georef_fg.conventions import (Plane, Pose, euler_rate_jacobians, euler_to_matrix, from_gtsam_pose,
                                   matrix_to_euler, orthonormalize, rot_x, rot_y, rot_z, skew, to_gtsam_pose,
                                   world_angular_rate_matrix, wrap_angle)

GIMBAL_MARGIN = 1e-3  # rad away from phi = +-pi/2
angle = st.floats(-np.pi + 1e-9, np.pi - 1e-9, allow_nan=False)
pitch = st.floats(-np.pi / 2 + GIMBAL_MARGIN, np.pi / 2 - GIMBAL_MARGIN, allow_nan=False)
small = st.floats(-1e-6, 1e-6, allow_nan=False)
thetas = st.tuples(angle, pitch, angle).map(np.array)
coord = st.floats(-1e4, 1e4, allow_nan=False)
vec3 = st.tuples(coord, coord, coord).map(np.array)


def _angles_close(a, b, tol):
    return np.all(np.abs(wrap_angle(np.asarray(a) - np.asarray(b))) < tol)


def test_rotation_order_and_axes():
    th = np.array([0.1, -0.2, 0.3])
    assert np.allclose(euler_to_matrix(th), rot_z(0.3) @ rot_y(-0.2) @ rot_x(0.1))
    # body x forward with yaw 90 deg points north (world y)
    assert np.allclose(euler_to_matrix([0, 0, np.pi / 2]) @ [1, 0, 0], [0, 1, 0])
    # positive roll lifts the left (body y) axis up
    assert euler_to_matrix([0.1, 0, 0])[2, 1] > 0
    # positive pitch (right-handed about y) puts the nose (body x) down
    assert (euler_to_matrix([0, 0.1, 0]) @ [1, 0, 0])[2] < 0


@settings(max_examples=200, deadline=None)
@given(thetas)
def test_euler_matrix_round_trip(th):
    R = euler_to_matrix(th)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    back = matrix_to_euler(R)
    assert _angles_close(back, th, 1e-8)
    assert np.allclose(euler_to_matrix(back), R, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.tuples(small, small, small).map(np.array))
def test_near_identity(th):
    R = euler_to_matrix(th)
    assert np.allclose(R, np.eye(3) + skew(th), atol=1e-11)  # first order: R ~ I + [theta]x
    assert np.allclose(matrix_to_euler(R), th, atol=1e-14)


def test_batched_euler():
    rng = np.random.default_rng(7)
    th = np.column_stack([rng.uniform(-3, 3, 20), rng.uniform(-1.5, 1.5, 20), rng.uniform(-3, 3, 20)])
    R = euler_to_matrix(th)
    assert R.shape == (20, 3, 3)
    assert np.allclose(R[5], euler_to_matrix(th[5]))
    assert np.allclose(matrix_to_euler(R), th)


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle(a):
    w = wrap_angle(a)
    assert -np.pi <= w < np.pi
    k = (a - w) / (2 * np.pi)
    assert abs(k - round(k)) < 1e-9 * max(1.0, abs(a))


def test_wrap_angle_edges_and_arrays():
    assert wrap_angle(np.pi) == pytest.approx(-np.pi)
    assert wrap_angle(-np.pi) == pytest.approx(-np.pi)
    assert wrap_angle(0.0) == 0.0
    assert np.allclose(wrap_angle(np.array([3 * np.pi / 2, -3 * np.pi / 2])), [-np.pi / 2, np.pi / 2])


@settings(max_examples=100, deadline=None)
@given(thetas, st.floats(1e-6, 1e-2), st.integers(0, 2 ** 31 - 1))
def test_orthonormalize(th, eps, seed):
    R = euler_to_matrix(th)
    noisy = R + eps * np.random.default_rng(seed).normal(size=(3, 3))
    Q = orthonormalize(noisy)
    assert np.allclose(Q @ Q.T, np.eye(3), atol=1e-12) and np.linalg.det(Q) == pytest.approx(1.0)
    assert np.linalg.norm(Q - R) < 5 * eps * 3
    assert np.allclose(orthonormalize(R), R, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(thetas, vec3)
def test_gtsam_pose_round_trip(th, t):
    import gtsam

    pose = to_gtsam_pose(t, th)
    assert isinstance(pose, gtsam.Pose3)
    t2, th2 = from_gtsam_pose(pose)
    assert np.allclose(t2, t) and _angles_close(th2, th, 1e-8)
    # gtsam transforms body -> world exactly like Pose.transform
    p_b = np.array([1.0, -2.0, 0.5])
    assert np.allclose(pose.transformFrom(p_b), Pose(t, th).transform(p_b[None])[0], atol=1e-8)


@settings(max_examples=100, deadline=None)
@given(thetas)
def test_euler_rate_jacobians_vs_central_differences(th):
    h = 1e-6
    for i, J in enumerate(euler_rate_jacobians(th)):
        e = np.zeros(3)
        e[i] = h
        num = (euler_to_matrix(th + e) - euler_to_matrix(th - e)) / (2 * h)
        assert np.allclose(J, num, atol=1e-8)


@settings(max_examples=100, deadline=None)
@given(thetas)
def test_world_angular_rate_matrix_vs_numerical(th):
    """R(theta + d) ~= Exp(E d) R(theta): the rotation vector of R(theta+d) R(theta)^T, per column."""
    import gtsam

    E = world_angular_rate_matrix(th)
    h = 1e-6
    R0 = euler_to_matrix(th)
    num = np.empty((3, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        Rp = euler_to_matrix(th + e) @ R0.T
        Rm = euler_to_matrix(th - e) @ R0.T
        lp = gtsam.Rot3.Logmap(gtsam.Rot3(orthonormalize(Rp)))
        lm = gtsam.Rot3.Logmap(gtsam.Rot3(orthonormalize(Rm)))
        num[:, i] = (lp - lm) / (2 * h)
    assert np.allclose(E, num, atol=1e-7)


def test_plane_normalised_and_distance():
    p = Plane(np.array([0.0, 0.0, 2.0]), 4.0)
    assert np.allclose(p.n, [0, 0, 1]) and p.d == 2.0
    assert np.allclose(p.signed_distance(np.array([[0, 0, 3.0], [5, 5, 1.0]])), [1.0, -1.0])
    q = p.flipped()
    assert np.allclose(q.n, [0, 0, -1]) and q.d == -2.0
    fitted, rms = Plane.fit(np.array([[0, 0, 1.0], [1, 0, 1], [0, 1, 1], [1, 1, 1]]))
    assert rms == pytest.approx(0.0, abs=1e-12) and abs(fitted.n[2]) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        Plane(np.zeros(3), 1.0)


@settings(max_examples=50, deadline=None)
@given(thetas, st.tuples(small, small, small).map(np.array))
def test_euler_change_in_gtsam_tangent(th, d):
    """gtsam retracts on the right (R Exp(w_b)): a small Euler change d is w_b = R^T E d in the Rot3 tangent."""
    import gtsam

    R0 = gtsam.Rot3(orthonormalize(euler_to_matrix(th)))
    R1 = gtsam.Rot3(orthonormalize(euler_to_matrix(th + d)))
    w_b = euler_to_matrix(th).T @ world_angular_rate_matrix(th) @ d
    assert np.allclose(R0.localCoordinates(R1), w_b, atol=1e-11)
