"""State layout, constant-velocity system model and process noise (Table 5.2)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from georef_fg.config import InitialSigmas, ProcessNoise
from georef_fg.conventions import Pose
from georef_fg.estimators.base import InitialState
from georef_fg.estimators.state import (KINEMATIC_DIM, StateLayout, SystemModel, effective_dt, grow,
                                        initial_covariance, initial_state, pose_observation_matrix,
                                        pose_residual, process_noise, transition_matrix)


def test_layout_slices_are_disjoint_and_cover_the_state():
    lay = StateLayout().with_plane("a").with_plane("b")
    assert lay.dim == 12 + 8
    idx = np.concatenate([np.arange(lay.dim)[s] for s in (lay.pos, lay.rot, lay.vel, lay.angvel,
                                                          lay.plane(0), lay.plane(1))])
    assert sorted(idx.tolist()) == list(range(lay.dim))
    assert lay.normal(1) == slice(16, 19) and lay.offset(1) == 19
    assert lay.plane_index("b") == 1 and lay.has_plane("a") and not lay.has_plane("c")
    with pytest.raises(ValueError):
        lay.with_plane("a")
    with pytest.raises(IndexError):
        lay.plane(2)
    assert lay.angle_mask()[lay.rot].all() and lay.angle_mask().sum() == 3


def test_transition_moves_pose_by_velocity_and_keeps_planes():
    lay = StateLayout().with_plane("p")
    x = np.arange(lay.dim, dtype=float)
    F = transition_matrix(lay, 0.1)
    y = F @ x
    np.testing.assert_allclose(y[lay.pos], x[lay.pos] + 0.1 * x[lay.vel])
    np.testing.assert_allclose(y[lay.rot], x[lay.rot] + 0.1 * x[lay.angvel])
    np.testing.assert_array_equal(y[lay.vel], x[lay.vel])
    np.testing.assert_array_equal(y[lay.plane(0)], x[lay.plane(0)])


def test_diagonal_process_noise_is_table_5_2_per_epoch():
    lay = StateLayout().with_plane("p")
    cfg = ProcessNoise()          # urban canyon: 0.2 cm, 2.0 mdeg, 0.5 cm/s, 5.0 mdeg/s, plane 1e-5
    Q = process_noise(lay, cfg, 0.01, 0.01)
    d = np.diag(Q)
    np.testing.assert_allclose(d[lay.pos], 0.002**2)
    np.testing.assert_allclose(d[lay.rot], (0.002 * math.pi / 180) ** 2)
    np.testing.assert_allclose(d[lay.vel], 0.005**2)
    np.testing.assert_allclose(d[lay.angvel], (0.005 * math.pi / 180) ** 2)
    np.testing.assert_allclose(d[lay.plane(0)], 1e-10)
    assert np.count_nonzero(Q - np.diag(d)) == 0
    # a gap of two epochs doubles the random-walk variance
    np.testing.assert_allclose(process_noise(lay, cfg, 0.02, 0.01), 2 * Q)


def test_white_acceleration_noise_equals_integrated_continuous_model():
    lay = StateLayout()
    cfg = ProcessNoise(form="white_acceleration")
    dt = 0.1
    Q = process_noise(lay, cfg, dt, dt)
    # independent: Q = int_0^dt Phi(s) G q G^T Phi(s)^T ds, numerically (midpoint rule)
    q_t = cfg.velocity_mps**2 / dt
    q_r = (cfg.angular_velocity_degps * math.pi / 180) ** 2 / dt
    Qn = np.zeros((12, 12))
    n = 4000
    Gq = np.zeros((12, 12))
    Gq[lay.vel, lay.vel] = q_t * np.eye(3)
    Gq[lay.angvel, lay.angvel] = q_r * np.eye(3)
    for s in (np.arange(n) + 0.5) * dt / n:
        Phi = transition_matrix(lay, s)
        Qn += Phi @ Gq @ Phi.T * dt / n
    np.testing.assert_allclose(Q, Qn, rtol=1e-6, atol=1e-20)
    np.testing.assert_allclose(np.linalg.eigvalsh(Q).min() > 0, True)


def test_initial_state_and_covariance_convert_degrees():
    init = InitialState(Pose(np.array([1.0, 2, 3]), np.array([0.1, -0.2, 3.5])), np.array([1.0, 0, 0]),
                        np.array([0, 0, 0.01]))
    lay = StateLayout()
    x = initial_state(lay, init)
    np.testing.assert_allclose(x[lay.rot], [0.1, -0.2, 3.5 - 2 * math.pi])   # wrapped into [-pi, pi)
    np.testing.assert_allclose(x[lay.vel], [1, 0, 0])
    P = initial_covariance(lay, InitialSigmas())
    np.testing.assert_allclose(np.sqrt(np.diag(P))[lay.rot], 0.2 * math.pi / 180)
    np.testing.assert_allclose(np.sqrt(np.diag(P))[lay.angvel], 1.0 * math.pi / 180)
    np.testing.assert_allclose(np.sqrt(np.diag(P))[lay.pos], 0.5)
    np.testing.assert_allclose(np.sqrt(np.diag(P))[lay.vel], 1.0)


def test_pose_residual_wraps_angles():
    r = pose_residual([1, 1, 1], [math.pi - 0.01, 0, 0], [0, 0, 0], [-math.pi + 0.01, 0, 0])
    np.testing.assert_allclose(r, [1, 1, 1, -0.02, 0, 0], atol=1e-12)
    H = pose_observation_matrix(StateLayout().with_plane("x"))
    assert H.shape == (6, 16) and H.sum() == 6


def test_predict_is_f_p_ft_plus_q_and_dt_rule():
    lay = StateLayout()
    sm = SystemModel(ProcessNoise(), 0.01)
    rng = np.random.default_rng(3)
    x = rng.normal(size=12)
    A = rng.normal(size=(12, 12))
    P = A @ A.T
    xp, Pp = sm.predict(lay, x, P, 0.01)
    F, Q = transition_matrix(lay, 0.01), process_noise(lay, ProcessNoise(), 0.01, 0.01)
    np.testing.assert_allclose(xp, F @ x, atol=1e-15)
    np.testing.assert_allclose(Pp, F @ P @ F.T + Q, atol=1e-12)
    assert effective_dt(1.0, 1.01, 0.01) == 0.01            # rounding of epoch times -> nominal
    assert effective_dt(1.0, 1.03, 0.01) == pytest.approx(0.03)
    assert effective_dt(1.0, 1.0, 0.01) == 0.01


def test_grow_appends_plane_with_cross_covariance():
    lay = StateLayout()
    x, P = np.zeros(12), np.eye(12)
    cross = np.arange(48, dtype=float).reshape(4, 12) * 1e-3
    new, xn, Pn = grow(lay, x, P, "f1", np.array([1.0, 0, 0, 5]), cross, 2 * np.eye(4))
    assert new.plane_ids == ("f1",) and xn.shape == (16,) and Pn.shape == (16, 16)
    np.testing.assert_array_equal(Pn[new.plane(0), :KINEMATIC_DIM], cross)
    np.testing.assert_array_equal(Pn[:KINEMATIC_DIM, new.plane(0)], cross.T)
    np.testing.assert_array_equal(xn[new.plane(0)], [1, 0, 0, 5])
