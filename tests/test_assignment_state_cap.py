"""The assignment's gate cap raised by the state's own uncertainty (`max_state_gate_m`; objectspace/assignment.py
"Gate cap", docs/decisions.md #24): closed-form cap, points between the plain and the raised cap, the wrappers
and the estimators' first epoch."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from georef_fg.config import AssignmentConfig, MeasurementNoise
from georef_fg.estimators.base import assign_with_cap, state_gate_cap
from georef_fg.objectspace.assignment import PlaneAssigner
from georef_fg.objectspace.building import build_model

sys.path.insert(0, str(Path(__file__).parent))
from test_assignment import NO_MAD, POSE0, box_facades, labels_of, to_body, wall_points  # noqa: E402

NOISE = MeasurementNoise(sigma_ls_model_m=0.017)
COV = np.diag([0.5**2] * 3 + [math.radians(0.2) ** 2] * 3)   # Sigma_xx,0 of Table 5.2 (pose part)


@pytest.fixture(scope="module")
def model():
    return build_model(box_facades())


def _assigner(model, **cfg):
    return PlaneAssigner(model, None, AssignmentConfig(**{**NO_MAD, **cfg}), NOISE)


@pytest.mark.parametrize("sig,expected", [(0.5, 1.5), (0.3, 1.1), (0.1, None), (0.001, None)])
def test_cap_closed_form(model, sig, expected):
    """cap = min(max_state_gate_m, 3 sigma + 0.15) rounded up to 0.1 m; None where it is <= max_gate_m."""
    a = _assigner(model, max_gate_m=0.5, max_state_gate_m=1.5)
    C = np.diag([sig**2, (0.5 * sig) ** 2, (0.2 * sig) ** 2])     # largest eigenvalue on east
    cap = a.gate_cap_for_state(C)
    if expected is None:
        assert cap is None
    else:
        assert cap == pytest.approx(expected, abs=1e-12)
    # a rotated covariance has the same largest eigenvalue
    c, s = math.cos(0.7), math.sin(0.7)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert a.gate_cap_for_state(R @ C @ R.T) == cap


def test_off_and_unknown_assigners(model):
    assert _assigner(model, max_state_gate_m=0.0).gate_cap_for_state(np.eye(3)) is None
    assert _assigner(model, max_state_gate_m=0.0)._raised == {}
    assert _assigner(model).gate_cap_for_state(np.eye(3)) == 1.5          # on by default
    assert state_gate_cap(object(), np.eye(3)) is None
    assert state_gate_cap(_assigner(model, max_state_gate_m=2.0), None) is None


def test_points_between_plain_and_raised_cap(model, rng):
    """Points 0.8 m in front of the south wall: outside the 0.5 m cap, inside the raised one (1.5 m), with the
    start's 0.5 m pose sigma (3 sigma + allowance = 1.65 m > both caps)."""
    a = _assigner(model, max_gate_m=0.5, max_state_gate_m=1.5)
    pw = wall_points(model, "b_w0", 60, rng, margin=1.0, offset=0.8)
    pb = to_body(POSE0, pw)
    plain = labels_of(a.assign(pb, POSE0, COV), pb)
    np.testing.assert_array_equal(plain, "")
    cap = state_gate_cap(a, COV[0:3, 0:3])
    assert cap == pytest.approx(1.5)
    raised = a.assign(pb, POSE0, COV, gate_cap_m=cap)
    np.testing.assert_array_equal(labels_of(raised, pb), "b_w0")
    # the same as an assigner built with that cap
    ref = _assigner(model, max_gate_m=1.5).assign(pb, POSE0, COV)
    np.testing.assert_array_equal(raised.points_b, ref.points_b)
    np.testing.assert_array_equal(raised.plane_index, ref.plane_index)
    assert a.last_stats == _assigner(model, max_gate_m=1.5).assign_with_stats(pb, POSE0, COV)[1]
    # one assigner per cap, built in the constructor and kept
    n = len(a._raised)
    a.assign(pb, POSE0, COV, gate_cap_m=cap)
    assert len(a._raised) == n == 10                     # 0.6, 0.7, ..., 1.5
    # a cap not above max_gate_m is the plain assignment
    np.testing.assert_array_equal(labels_of(a.assign(pb, POSE0, COV, gate_cap_m=0.5), pb), "")


def test_assign_with_cap_omits_the_keyword_when_off():
    class Double:
        def assign(self, points_b, pose, pose_cov):
            return "plain"
    assert assign_with_cap(Double(), np.zeros((1, 3)), POSE0, COV, None) == "plain"
    with pytest.raises(TypeError):
        assign_with_cap(Double(), np.zeros((1, 3)), POSE0, COV, 1.0)


# ------------------------------------------------------------------------------ estimators pass the cap
class CapSpy:
    """The synthetic scene's exact assigner, plus a real PlaneAssigner's gate_cap_for_state; records the cap of
    every call."""

    def __init__(self, inner, real):
        self.inner, self.real, self.caps = inner, real, []

    def gate_cap_for_state(self, state_cov):
        return self.real.gate_cap_for_state(state_cov)

    def assign(self, points_b, pose, pose_cov, gate_cap_m=None):
        self.caps.append(gate_cap_m)
        return self.inner.assign(points_b, pose, pose_cov)


@pytest.mark.parametrize("name", ["iekf", "isam2", "isam2-gtsam", "fixed-lag"])
def test_estimators_raise_the_cap_at_the_start_only(model, name):
    """Sigma_xx,0 = 0.5 m: the first epoch gets 3 * 0.5 + 0.15 -> min(1.5, 1.65) = 1.5 m; once the planes have
    fixed the pose (sigma of mm) no epoch does. The same in the IEKF and every graph backend."""
    from dataclasses import replace

    from georef_fg.estimators.fixed_lag import FixedLagSmoother
    from georef_fg.estimators.iekf import IEKF
    from georef_fg.estimators.isam2_filter import ISAM2Filter
    from test_graph_synthetic import make_config, make_ctx, make_scene

    scene = make_scene(K=12)
    cfg = make_config()
    cfg = cfg.model_copy(update={"assignment": cfg.assignment.model_copy(
        update={"max_gate_m": 0.5, "max_state_gate_m": 1.5})})
    spy = CapSpy(scene.assigner, _assigner(model, max_gate_m=0.5, max_state_gate_m=1.5))
    ctx = replace(make_ctx(scene, cfg), assigner=spy)
    est = {"iekf": lambda: IEKF(), "isam2": lambda: ISAM2Filter(),
           "isam2-gtsam": lambda: ISAM2Filter(fused=False), "fixed-lag": lambda: FixedLagSmoother()}[name]()
    est.run(scene.epochs, ctx)
    assert len(spy.caps) >= len(scene.epochs)
    assert spy.caps[0] == pytest.approx(1.5)
    assert all(c is None for c in spy.caps[1:]), spy.caps


def test_every_possible_cap_is_built_in_the_constructor(model):
    a = _assigner(model, max_gate_m=0.5, max_state_gate_m=1.05)
    assert sorted(a._raised) == pytest.approx([0.6, 0.7, 0.8, 0.9, 1.0, 1.05])
    rng = np.random.default_rng(3)
    for s in rng.uniform(0.0, 1.0, 200):
        cap = a.gate_cap_for_state(np.eye(3) * s**2)
        assert cap is None or round(cap, 6) in a._raised
    assert _assigner(model, max_gate_m=0.5, max_state_gate_m=0.5)._raised == {}


def test_cap_trace_shortcut_equals_the_eigenvalue_rule(model):
    """gate_cap_for_state skips the eigen-decomposition when even the trace (>= the largest eigenvalue) gives
    no raise: on random covariances of every scale around the threshold it returns what the largest
    eigenvalue itself gives."""
    rng = np.random.default_rng(24)
    a = _assigner(model, max_gate_m=0.5, max_state_gate_m=1.5)
    cfg = a.cfg
    n_raised = n_none = 0
    for _ in range(400):
        A = rng.normal(size=(3, 3)) * rng.uniform(0.01, 0.2)
        C = A @ A.T
        lam = float(np.linalg.eigvalsh(C)[-1])
        cap = min(cfg.max_state_gate_m, cfg.gate_k_sigma * math.sqrt(lam) + cfg.generalisation_allowance_m)
        want = None if cap <= cfg.max_gate_m + 1e-9 else min(cfg.max_state_gate_m, math.ceil(cap / 0.1 - 1e-9) * 0.1)
        got = a.gate_cap_for_state(C)
        assert (got is None and want is None) or got == pytest.approx(want, abs=1e-12)
        n_raised += got is not None
        n_none += got is None
    assert n_raised > 50 and n_none > 50
