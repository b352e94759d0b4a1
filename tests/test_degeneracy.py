"""Degeneracy analysis: closed-form weak directions of simple plane configurations.

Geometry used below (world frame, platform at t, heading north: kappa = 90 deg, so body x = north, body
y = west). A point q = R p_b relative to the platform on a plane with normal n gives the row
[n, (q x n)^T E(theta)] / sigma, E = world_angular_rate_matrix: at kappa = 90 deg the Euler axes are
omega -> north, phi -> -east, kappa -> up.
- walls east/west (normals +-east) with points spread along north and up, plus the ground: a plane is
  invariant only under translations inside it and rotations about its normal; walls: north, up, rotation
  about east; ground: east, north, rotation about up -> intersection: north only.
- the same walls + ground seen only in the cross-section through the platform (a profile scanner, all
  points at north offset 0): rows [+-1,0,0 | 0, z, 0] and [0,0,1 | 0, -x, 0] in (rotation about east,
  north, up) -> unobserved: north, rotation about east (phi) and about up (kappa).
- walls only (spread): north, up, rotation about east (phi).
- ground only, any attitude: east, north, kappa (E's third column is the world up axis for every theta).
- a closed box around the platform: nothing; an empty epoch: all six.
"""
from __future__ import annotations

import numpy as np
import pytest

from georef_fg.conventions import POSE_PARAMETER_NAMES, Pose, euler_to_matrix
from georef_fg.estimators.base import Assignment
from georef_fg.evaluation.degeneracy import (DegeneracyConfig, analyse_epoch, analyse_information, analyse_run,
                                             format_axes, point_rows)

HEAD_NORTH = np.array([0.0, 0.0, np.pi / 2])
T0 = np.array([100.0, 200.0, 30.0])


def _rows_to_body(q: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """World offsets q (M,3) from the platform -> body-frame points."""
    return q @ euler_to_matrix(theta)  # R^T q for each row


def _wall_points(rng, east: float, n: int, north_span=(-20.0, 20.0), up_span=(-1.5, 8.0)) -> np.ndarray:
    return np.column_stack([np.full(n, east), rng.uniform(*north_span, n), rng.uniform(*up_span, n)])


def _ground_points(rng, n: int, north_span=(-20.0, 20.0)) -> np.ndarray:
    return np.column_stack([rng.uniform(-5, 5, n), rng.uniform(*north_span, n), np.full(n, -2.0)])


def _canyon(rng, n=200, north_span=(-20.0, 20.0), ground=True, walls=True):
    qs, ns = [], []
    if walls:
        for east, nx in ((6.0, -1.0), (-5.0, 1.0)):  # normals point into the street (sign is irrelevant)
            qs.append(_wall_points(rng, east, n, north_span))
            ns.append(np.tile([nx, 0.0, 0.0], (n, 1)))
    if ground:
        qs.append(_ground_points(rng, n, north_span))
        ns.append(np.tile([0.0, 0.0, 1.0], (n, 1)))
    q, normals = np.vstack(qs), np.vstack(ns)
    return _rows_to_body(q, HEAD_NORTH), normals, np.full(len(q), 0.02)


def test_rows_match_numerical_jacobian(rng):
    theta = np.array([0.1, -0.2, 0.7])
    P = rng.normal(size=(5, 3)) * 10
    n = rng.normal(size=(5, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = rng.normal(size=5)
    sigma = rng.uniform(0.01, 0.1, 5)

    def resid(x):
        return (np.einsum("ij,ij->i", n, x[:3] + P @ euler_to_matrix(x[3:]).T) - d) / sigma

    x0 = np.concatenate([T0, theta])
    h = 1e-6
    J = np.column_stack([(resid(x0 + h * e) - resid(x0 - h * e)) / (2 * h) for e in np.eye(6)])
    np.testing.assert_allclose(point_rows(P, n, sigma, T0, theta), J, rtol=1e-6, atol=1e-6)


def test_canyon_with_ground_leaves_only_north(rng):
    r = analyse_epoch(*_canyon(rng), T0, HEAD_NORTH)
    assert r.axes == ("north",)
    assert r.label == "north"
    assert len(r.weak) == 1 and r.weak[0].axes == ("north",)
    assert abs(r.weak[0].vector[1]) == pytest.approx(1.0, abs=1e-9)
    assert r.weak[0].sigma == np.inf and r.weak[0].eigenvalue == 0.0  # unobserved (round-off zero)
    assert r.eigenvalues[1] > 1.0  # every other direction is constrained


def test_profile_cross_section_leaves_north_phi_kappa(rng):
    # all points at north offset 0 (a profile scanner across the street)
    r = analyse_epoch(*_canyon(rng, north_span=(0.0, 0.0)), T0, HEAD_NORTH)
    assert r.label == "north;phi;kappa"
    assert len(r.weak) == 3


def test_walls_only_leave_north_up_phi(rng):
    r = analyse_epoch(*_canyon(rng, ground=False), T0, HEAD_NORTH)
    assert r.label == "north;up;phi"


def test_ground_only_any_attitude_leaves_east_north_kappa(rng):
    theta = np.array([0.05, -0.08, 1.2])
    q = _ground_points(rng, 300)
    r = analyse_epoch(_rows_to_body(q, theta), np.tile([0, 0, 1.0], (300, 1)), 0.02, T0, theta)
    assert r.label == "east;north;kappa"


def test_closed_box_constrains_everything(rng):
    qs, ns = [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            q = rng.uniform(-8, 8, (100, 3))
            q[:, axis] = sign * (5.0 + axis)
            qs.append(q)
            n = np.zeros((100, 3))
            n[:, axis] = -sign
            ns.append(n)
    theta = np.array([0.02, 0.03, 2.0])
    q = np.vstack(qs)
    r = analyse_epoch(_rows_to_body(q, theta), np.vstack(ns), 0.03, T0, theta)
    assert r.axes == () and r.label == "" and not r.is_degenerate
    assert r.eigenvalues[0] > 1.0


def test_empty_epoch_all_six():
    r = analyse_epoch(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), T0, HEAD_NORTH)
    assert r.axes == POSE_PARAMETER_NAMES
    assert r.label == "east;north;up;omega;phi;kappa"
    assert r.n_rows == 0 and len(r.weak) == 6


def test_threshold_is_the_minimum_information():
    # two wall points (normal east, heading 0) at body y = +-L, z = 0, sigma s: N is diagonal with
    # east: 2/s^2, kappa: 2 L^2/s^2 (rad^-2) -> sigma_east = s/sqrt(2), sigma_kappa = s/(L sqrt(2)) rad.
    s, L = 0.5, 0.5 / (np.sqrt(2) * np.deg2rad(2.0))  # sigma_kappa = 2 deg, sigma_east = 0.354 m
    P = np.array([[5.0, L, 0.0], [5.0, -L, 0.0]])
    n = np.array([[1.0, 0, 0], [1.0, 0, 0]])
    base = {"north", "up", "omega", "phi"}
    r1 = analyse_epoch(P, n, s, T0, np.zeros(3), DegeneracyConfig(sigma_max_orientation_deg=1.0))
    assert set(r1.axes) == base | {"kappa"}
    kappa_dir = [w for w in r1.weak if w.axes == ("kappa",)][0]
    assert kappa_dir.sigma == pytest.approx(2.0, rel=1e-9)  # 2 deg in units of the 1 deg minimum
    r3 = analyse_epoch(P, n, s, T0, np.zeros(3), DegeneracyConfig(sigma_max_orientation_deg=3.0))
    assert set(r3.axes) == base
    r_pos = analyse_epoch(P, n, s, T0, np.zeros(3), DegeneracyConfig(sigma_max_position_m=0.3,
                                                                        sigma_max_orientation_deg=3.0))
    assert set(r_pos.axes) == base | {"east"}  # sigma_east 0.354 m > 0.3 m


@pytest.mark.parametrize("L, expected", [(1.0 / np.deg2rad(1.0), ("east", "kappa")), (1.0, ("kappa",))])
def test_coupled_direction_names_depend_on_scaled_share(L, expected):
    # one wall (normal east, heading 0), points on the vertical line at body y = L: row [1,0,0 | 0, z, -L].
    # Null direction (besides north, up, omega): d_east = L d_kappa; scaled by (1 m, 1 deg) its components
    # are (L * 1deg_rad, 1): equal shares when L = 57.3 m, kappa-dominated for L = 1 m.
    z = np.linspace(-2, 8, 30)
    P = np.column_stack([np.full(30, 5.0), np.full(30, L), z])
    n = np.tile([1.0, 0, 0], (30, 1))
    r = analyse_epoch(P, n, 0.02, T0, np.zeros(3))
    assert set(r.axes) == {"north", "up", "omega"} | set(expected)
    coupled = [w for w in r.weak if "kappa" in w.axes]
    assert len(coupled) == 1 and coupled[0].axes == expected
    v = coupled[0].vector
    np.testing.assert_allclose(v[0] / v[5], L * np.deg2rad(1.0), rtol=1e-6)


def test_invalid_rows_are_skipped(rng):
    P, n, s = _canyon(rng)
    P2, n2, s2 = P.copy(), n.copy(), s.copy()
    P2[:5] = np.nan
    s2[5:10] = 0.0
    n2[10] = np.inf
    r_ref = analyse_epoch(P[11:], n[11:], s[11:], T0, HEAD_NORTH)
    r = analyse_epoch(P2, n2, s2, T0, HEAD_NORTH)
    assert r.n_rows == len(P) - 11
    np.testing.assert_allclose(r.information, r_ref.information)


def test_extra_information_removes_weakness(rng):
    prior = np.diag([0, 1.0 / 0.1**2, 0, 0, 0, 0])  # north known to 10 cm
    r = analyse_epoch(*_canyon(rng), T0, HEAD_NORTH, extra_information=prior)
    assert r.axes == ()


def test_information_symmetrised_and_units():
    N = np.diag([4.0, 0.25, 100.0, 1e6, 1e2, 1e4])  # sigma: 0.5, 2, 0.1 m; 0.057, 5.7, 0.57 deg
    assert analyse_information(N).axes == ("north", "phi")


def test_run_labels_and_summary(rng):
    canyon = _canyon(rng)
    a = Assignment(canyon[0], canyon[1], np.zeros(len(canyon[0])), canyon[2], np.zeros(len(canyon[0]), int),
                   ("w",), ("model",))
    poses = [Pose(T0, HEAD_NORTH), (T0, HEAD_NORTH), Pose(T0, HEAD_NORTH), (T0, HEAD_NORTH)]
    run = analyse_run([a, None, Assignment.empty(), canyon], poses)
    assert run.labels == ["north", "east;north;up;omega;phi;kappa", "east;north;up;omega;phi;kappa", "north"]
    assert run.epochs_per_axis == {"east": 2, "north": 4, "up": 2, "omega": 2, "phi": 2, "kappa": 2}
    assert run.summary() == {"epochs": 4, "degenerate_epochs": 4, "epochs_per_axis": run.epochs_per_axis}
    assert "4 of 4 epochs" in run.warning_text()
    with pytest.raises(ValueError):
        analyse_run([a], [])


def test_run_without_degeneracy_has_no_warning():
    assert analyse_run([], []).warning_text() is None
    assert format_axes(["kappa", "east"]) == "east;kappa"


def test_config_validation():
    with pytest.raises(ValueError):
        DegeneracyConfig(sigma_max_position_m=0.0)
    with pytest.raises(ValueError):
        DegeneracyConfig(axis_share=0.0)


def test_yaw_rotation_of_scene_and_pose_keeps_the_eigenvalues(rng):
    """Rotating world and pose about the vertical by a: n' = Rz n, theta' = theta + (0, 0, a); the rows become
    [n^T Rz^T, same rotational part] (E(theta') = Rz E(theta)), so N' = T N T^T, T = diag(Rz, I): same spectrum."""
    from georef_fg.conventions import rot_z

    theta = np.array([0.03, -0.02, 0.4])
    q = rng.uniform(-10, 10, (60, 3))
    n = rng.normal(size=(60, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    P = _rows_to_body(q, theta)
    a = 1.1
    theta2 = theta + np.array([0.0, 0.0, a])
    n2 = n @ rot_z(a).T
    r1 = analyse_epoch(P, n, 0.05, T0, theta)
    r2 = analyse_epoch(P, n2, 0.05, T0 + 5.0, theta2)
    np.testing.assert_allclose(r2.eigenvalues, r1.eigenvalues, rtol=1e-9)
    T = np.eye(6)
    T[:3, :3] = rot_z(a)
    np.testing.assert_allclose(r2.information, T @ r1.information @ T.T, rtol=1e-9, atol=1e-6)


def test_huge_information_does_not_hide_a_constrained_direction():
    # sigma 0.1 m on north (eigenvalue 100 in units of 1 m) next to 1e12 on the other axes (1e6 points at
    # 1 mm): constrained; "unobserved" (round-off zero) is only below 1e-14 of the largest eigenvalue
    N = np.diag([1e12, 100.0, 1e12, 1e12 / np.deg2rad(1.0) ** 2, 1e12, 1e12])
    r = analyse_information(N)
    assert r.axes == ()
    N[1, 1] = 0.25  # sigma 2 m: weak, with its finite sigma reported
    r = analyse_information(N)
    assert r.axes == ("north",) and r.weak[0].sigma == pytest.approx(2.0)
