"""DTM cell-border buffer of the assignment (AssignmentConfig.dtm_cell_buffer_m, objectspace/assignment.py
step 3): a ground point is assigned to its DTM cell only when it lies at least the buffer (plan view) from the
cell's border. Checked against the distance computed independently from the grid geometry, on a regular world
grid and on a rotated project grid, and the kernel paths (fused, stage-wise) against the numpy reference."""
from __future__ import annotations

import math

import numpy as np
import pytest

from georef_fg._numba import NUMBA_AVAILABLE
from georef_fg.config import AssignmentConfig, MeasurementNoise
from georef_fg.conventions import Pose
from georef_fg.errors import ConfigError
from georef_fg.objectspace import assignment_kernels as ak
from georef_fg.objectspace.assignment import PlaneAssigner
from georef_fg.objectspace.dtm import DTM
from test_assignment_fast import near_facade_points, rotated_dtm, street_model

IDENTITY = Pose(np.zeros(3), np.zeros(3))


def regular_dtm() -> DTM:
    return DTM.from_function(lambda x, y: 0.02 * x - 0.01 * y, (-10.0, 20.0), (-15.0, 10.0), 1.0)


def border_distance_regular(xy: np.ndarray) -> np.ndarray:
    """Plan distance (m) to the nearest cell border of the 1 m grid with node [0,0] at (-10, -15)."""
    f = (xy - np.array([-10.0, -15.0])) % 1.0
    return np.minimum(f, 1.0 - f).min(axis=1)


def border_distance_rotated(xy: np.ndarray) -> np.ndarray:
    """The same for rotated_dtm(): nodes (-10, -15) + c (cos a, sin a) + r (-sin a, cos a), a = 3 deg, 1 m."""
    a = math.radians(3.0)
    d = xy - np.array([-10.0, -15.0])
    c = d[:, 0] * math.cos(a) + d[:, 1] * math.sin(a)
    r = -d[:, 0] * math.sin(a) + d[:, 1] * math.cos(a)
    f = np.column_stack([c, r]) % 1.0
    return np.minimum(f, 1.0 - f).min(axis=1)


def ground_points(dtm: DTM, rng: np.random.Generator, n: int = 4000) -> np.ndarray:
    xy = rng.uniform([-5.0, -8.0], [15.0, 5.0], (n, 2))
    z = dtm.height(xy)
    ok = np.isfinite(z)
    return np.column_stack([xy[ok], z[ok]])


@pytest.mark.parametrize("kind", ["regular", "rotated"])
@pytest.mark.parametrize("kernels", [False, True])
def test_only_points_inside_the_buffered_cells_are_assigned(kind, kernels):
    if kernels and not NUMBA_AVAILABLE:
        pytest.skip("numba not importable: the kernel path does not exist")
    rng = np.random.default_rng(11)
    dtm = regular_dtm() if kind == "regular" else rotated_dtm()
    dist = border_distance_regular if kind == "regular" else border_distance_rotated
    pw = ground_points(dtm, rng)
    in_cell = dtm.cell_id(pw[:, :2]) >= 0
    bd = dist(pw[:, :2])
    buf = 0.2
    pw, bd, in_cell = pw[np.abs(bd - buf) > 1e-6], bd[np.abs(bd - buf) > 1e-6], in_cell[np.abs(bd - buf) > 1e-6]
    noise = MeasurementNoise()
    cfg0 = AssignmentConfig(min_dtm_points_per_cell=1, dtm_cell_buffer_m=0.0)
    cfg = AssignmentConfig(min_dtm_points_per_cell=1, dtm_cell_buffer_m=buf)
    a0 = PlaneAssigner(None, dtm, cfg0, noise, kernels=kernels).assign(pw, IDENTITY, None)
    a = PlaneAssigner(None, dtm, cfg, noise, kernels=kernels).assign(pw, IDENTITY, None)
    # without the buffer every point in a valid cell is assigned (they lie on the DTM surface)
    assert a0.n_points == int(in_cell.sum())
    # with it exactly those at least `buf` from their cell's border
    expect = in_cell & (bd >= buf)
    got = np.zeros(len(pw), dtype=bool)
    key = {tuple(p): i for i, p in enumerate(pw)}
    got[[key[tuple(p)] for p in a.points_b]] = True
    np.testing.assert_array_equal(got, expect)
    # the share kept is the area share of the shrunk cell, (1 - 2 buf)^2 = 0.36, to sampling noise
    share = expect.sum() / in_cell.sum()
    assert abs(share - (1 - 2 * buf) ** 2) < 4 * math.sqrt(0.36 * 0.64 / in_cell.sum())


@pytest.mark.skipif(not NUMBA_AVAILABLE, reason="numba not importable: only the numpy path runs")
def test_buffer_kernel_paths_equal_numpy_path():
    """Street model + rotated project-grid DTM, buffer 0.25 m: the fused path (still taken with the buffer), the
    stage-wise kernel path and the numpy path give the same assignment and counts."""
    model, dtm = street_model(), rotated_dtm()
    rng = np.random.default_rng(3)
    pw = np.vstack([near_facade_points(model, rng), ground_points(dtm, rng, 1500)])
    noise = MeasurementNoise(sigma_ls_model_m=0.05, sigma_ls_dtm_m=0.1)
    cfg = AssignmentConfig(min_points_per_plane=3, min_dtm_points_per_cell=2, dtm_cell_buffer_m=0.25)
    ref = PlaneAssigner(model, dtm, cfg, noise, kernels=False)
    fused = PlaneAssigner(model, dtm, cfg, noise, kernels=True)
    stage = PlaneAssigner(model, dtm, cfg, noise, kernels=True)
    assert fused._fused is not None and ak.FusedAssigner.applies(fused)
    stage._fused = None
    n_dtm = 0
    for k, (sd_t, sd_r) in enumerate([(0.0, 0.0), (0.05, 0.1), (0.3, 0.5)]):
        truth = Pose(np.array([17.0, 3.0, 1.6]), np.array([0.01, -0.02, 0.3 + k]))
        pb = (pw - truth.t) @ truth.R
        pred = Pose(truth.t + rng.normal(0, sd_t, 3), truth.theta + rng.normal(0, np.radians(sd_r), 3))
        cov = None if k == 0 else np.diag([sd_t**2] * 3 + [np.radians(sd_r) ** 2] * 3)
        outs = [p.assign_with_stats(pb, pred, cov) for p in (ref, fused, stage)]
        for asg, st in outs[1:]:
            np.testing.assert_array_equal(asg.points_b, outs[0][0].points_b)
            np.testing.assert_array_equal(asg.plane_index, outs[0][0].plane_index)
            assert asg.plane_ids == outs[0][0].plane_ids and st == outs[0][1]
        n_dtm += outs[0][1].n_dtm_assigned
    assert n_dtm > 100                                # not vacuous


def test_buffer_of_half_a_cell_is_a_config_error():
    with pytest.raises(ConfigError, match="dtm_cell_buffer_m"):
        PlaneAssigner(None, regular_dtm(), AssignmentConfig(dtm_cell_buffer_m=0.5), MeasurementNoise())
