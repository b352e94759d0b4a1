"""PlaneAssigner on a box building (20 m x 10 m x 10 m) with a flat DTM: closed-form expectations."""
from __future__ import annotations

import numpy as np
import pytest

from georef_fg.config import AssignmentConfig, MeasurementNoise
from georef_fg.conventions import Pose, euler_to_matrix, matrix_to_euler, world_angular_rate_matrix
from georef_fg.errors import ConfigError
from georef_fg.estimators.base import Assignment
from georef_fg.objectspace.assignment import (
    PlaneAssigner,
    PolygonIndex,
    group_median,
    predicted_sigma,
    robust_inliers,
)
from georef_fg.objectspace.building import build_model, facade_from_rings
from georef_fg.objectspace.dtm import DTM

X1, Y1, H = 20.0, 10.0, 10.0
POSE = Pose(np.array([10.0, -8.0, 1.5]), np.array([0.01, 0.02, 0.3]))
POSE0 = Pose(np.array([10.0, -8.0, 1.5]), np.zeros(3))  # theta = 0 for closed forms
SMALL_COV = np.diag([0.01**2] * 3 + [np.radians(0.01) ** 2] * 3)
NO_MAD = dict(mad_k=1e6)  # isolates the gate from the robust test


def box_facades(x0=0.0, y0=0.0, x1=X1, y1=Y1, h=H, bid="b", transform=None):
    """Walls w0 (south, y=y0), w1 (east), w2 (north), w3 (west), roof r, ground g; optional rigid transform."""
    c = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    rings = []
    for i in range(4):
        (ax, ay), (bx, by) = c[i], c[(i + 1) % 4]
        rings.append((f"{bid}_w{i}", "wall", [(ax, ay, 0), (bx, by, 0), (bx, by, h), (ax, ay, h)]))
    rings.append((f"{bid}_r", "roof", [(x, y, h) for x, y in c]))
    rings.append((f"{bid}_g", "ground", [(x, y, 0) for x, y in c[::-1]]))
    out = []
    for fid, kind, ring in rings:
        R = np.asarray(ring, dtype=float)
        if transform is not None:
            R = transform(R)
        out.append(facade_from_rings(fid, kind, bid, R))
    return out


@pytest.fixture(scope="module")
def model():
    return build_model(box_facades())


@pytest.fixture(scope="module")
def dtm():
    return DTM.from_function(lambda X, Y: 0.0 * X, (-20.0, 40.0), (-20.0, 30.0), 1.0)


def wall_points(model, fid, n, rng, noise=0.0, margin=0.5, offset=0.0):
    """n world points on facade fid (a vertical rectangle) at least `margin` from its edges, plus
    `offset` + N(0, noise) along the outward normal."""
    f = model.facade(fid)
    a, b = f.polygon[0], f.polygon[1]
    L = np.linalg.norm(b - a)
    t = rng.uniform(margin, L - margin, n) / L
    z = rng.uniform(margin, H - margin, n)
    p = a + t[:, None] * (b - a)
    p[:, 2] = z
    return p + f.plane.n * (offset + rng.normal(0.0, noise, n) if noise else offset + np.zeros(n))[:, None]


def to_body(pose, pw):
    return (np.asarray(pw) - pose.t) @ pose.R


def assigner(model, dtm=None, noise=None, **cfg):
    """The assigner of these tests. Their points lie on all faces of the box, most of them hidden from the one
    pose outside it, so the line-of-sight test (step 7, tests/test_visibility.py) is off unless asked for."""
    cfg.setdefault("line_of_sight_test", False)
    return PlaneAssigner(model, dtm, AssignmentConfig(**cfg), noise or MeasurementNoise(
        sigma_ls_model_m=0.02, sigma_ls_dtm_m=0.05))


def labels_of(asg: Assignment, pts_b: np.ndarray) -> np.ndarray:
    """Plane id per input point ('' = not assigned), by matching the returned body points."""
    out = np.full(len(pts_b), "", dtype=object)
    lut = {tuple(p): i for i, p in enumerate(pts_b)}
    for p, k in zip(asg.points_b, asg.plane_index):
        out[lut[tuple(p)]] = asg.plane_ids[k]
    return out


def test_walls_and_ground_go_to_their_planes(model, dtm, rng):
    pw, truth = [], []
    for fid in ("b_w0", "b_w1", "b_w2", "b_w3"):
        pw.append(wall_points(model, fid, 300, rng, noise=0.01))
        truth += [fid] * 300
    g = np.column_stack([rng.uniform(2.0, 8.0, 600), rng.uniform(-5.0, -2.0, 600), rng.normal(0.0, 0.01, 600)])
    pw.append(g)
    cells = dtm.cell_id(g[:, :2])
    truth += [f"dtm:{c}" for c in cells]
    pw = np.vstack(pw)
    pb = to_body(POSE, pw)
    a = assigner(model, dtm)
    asg = a.assign(pb, POSE, SMALL_COV)
    lab = labels_of(asg, pb)
    truth = np.array(truth, dtype=object)
    assigned = lab != ""
    assert np.all(lab[assigned] == truth[assigned])          # never a wrong plane
    # losses only from the 3-sigma MAD test (scale floored at 1 cm, noise 1 cm): expected 0.27 %
    assert assigned.mean() > 0.985
    assert asg.n_rejected == len(pb) - asg.n_points
    # plane parameters, kinds, sigma classes
    for k, pid in enumerate(asg.plane_ids):
        m = asg.plane_index == k
        if pid.startswith("dtm:"):
            assert asg.plane_kind[k] == "dtm"
            np.testing.assert_allclose(asg.normals[m], [[0, 0, 1]] * m.sum(), atol=1e-12)
            np.testing.assert_allclose(asg.offsets[m], 0.0, atol=1e-12)
            assert np.all(asg.sigma_m[m] == 0.05)
        else:
            f = model.facade(pid)
            assert asg.plane_kind[k] == "model"
            np.testing.assert_allclose(asg.normals[m], np.tile(f.plane.n, (m.sum(), 1)))
            np.testing.assert_allclose(asg.offsets[m], f.plane.d)
            assert np.all(asg.sigma_m[m] == 0.02)
    # grouped by plane: model facades first, then DTM cells in increasing cell id
    assert np.all(np.diff(asg.plane_index) >= 0)
    kinds = list(asg.plane_kind)
    assert kinds == sorted(kinds, key=lambda s: s == "dtm")
    cell_ids = [int(p[4:]) for p in asg.plane_ids if p.startswith("dtm:")]
    assert cell_ids == sorted(cell_ids) and len(cell_ids) == 18
    assert a.last_stats.n_model_planes == 4 and a.last_stats.n_dtm_planes == 18


def test_clutter_two_metres_off_the_wall_is_rejected(model, dtm, rng):
    good = wall_points(model, "b_w0", 200, rng, noise=0.01)
    clutter = wall_points(model, "b_w0", 100, rng, noise=0.05, offset=2.0)    # 2 m in front, z in 0.5..9.5
    clutter = clutter[clutter[:, 2] > 1.5]                                     # well above the DTM gate
    pb = to_body(POSE, np.vstack([good, clutter]))
    asg = assigner(model, dtm).assign(pb, POSE, SMALL_COV)
    lab = labels_of(asg, pb)
    assert np.all(lab[len(good):] == "")
    assert (lab[:len(good)] == "b_w0").mean() > 0.98


def test_points_beyond_or_near_polygon_edges_are_rejected(model, rng):
    """South wall y = 0, x in [0, 20], z in [0, 10], buffer 0.2 m: closed-form inside/outside."""
    inliers = wall_points(model, "b_w0", 50, rng, margin=1.0)
    xs = np.array([-0.5, -0.1, 0.1, 0.19, 0.21, 0.5, 19.5, 19.79, 19.85, 20.3, 10.0, 10.0, 10.0, 10.0])
    zs = np.array([5.0] * 10 + [0.1, 0.25, 9.85, 9.7])
    expect = np.array([0, 0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 1, 0, 1], dtype=bool)
    probe = np.column_stack([xs, np.zeros_like(xs), zs])
    pb = to_body(POSE, np.vstack([inliers, probe]))
    asg = assigner(model, None, **NO_MAD).assign(pb, POSE, SMALL_COV)
    lab = labels_of(asg, pb)
    assert np.all(lab[:50] == "b_w0")
    np.testing.assert_array_equal(lab[50:] == "b_w0", expect)
    assert np.all(lab[50:][~expect] == "")


def test_polygon_index_with_hole_closed_form():
    """A 10 x 6 wall (x in [0,10], z in [0,6]) with a 2 x 2 window hole at x in [4,6], z in [2,4]."""
    f = facade_from_rings("w", "wall", "b", [(0, 0, 0), (10, 0, 0), (10, 0, 6), (0, 0, 6)],
                          holes=[[(4, 0, 2), (4, 0, 4), (6, 0, 4), (6, 0, 2)]])
    idx = PolygonIndex([f])
    g = np.random.default_rng(3)
    x, z = g.uniform(-1, 11, 4000), g.uniform(-1, 7, 4000)
    pts = np.column_stack([x, g.normal(0, 0.3, 4000), z])      # off the plane: projection is what counts
    for buf in (0.0, 0.2, 0.5):
        in_outer = (x >= buf) & (x <= 10 - buf) & (z >= buf) & (z <= 6 - buf)
        # outside the hole grown by buf (a rounded square: distance to the hole rectangle >= buf)
        dx = np.maximum(np.maximum(4 - x, x - 6), 0.0)
        dz = np.maximum(np.maximum(2 - z, z - 4), 0.0)
        out_hole = np.hypot(dx, dz) >= buf if buf > 0 else ~((x > 4) & (x < 6) & (z > 2) & (z < 4))
        expect = in_outer & out_hole
        got = idx.inside(pts, np.zeros(4000, dtype=int), buf)
        margin = np.minimum.reduce([np.abs(x - buf), np.abs(x - 10 + buf), np.abs(z - buf), np.abs(z - 6 + buf),
                                    np.abs(np.hypot(dx, dz) - buf)])
        clear = margin > 1e-9
        np.testing.assert_array_equal(got[clear], expect[clear])


def test_mad_removes_injected_outliers(model, rng):
    # sigma_LS 0.2 m (canyon): gate 3*0.2 + 0.15 = 0.75 m, so outliers at 0.4 m pass the gate
    good = wall_points(model, "b_w0", 300, rng, noise=0.01)
    bad = wall_points(model, "b_w0", 15, rng, offset=0.4)
    pb = to_body(POSE, np.vstack([good, bad]))
    a = assigner(model, None, noise=MeasurementNoise(sigma_ls_model_m=0.2))
    asg = a.assign(pb, POSE, SMALL_COV)
    lab = labels_of(asg, pb)
    assert np.all(lab[300:] == "")
    assert (lab[:300] == "b_w0").mean() > 0.98
    assert a.last_stats.n_model_polygon == 315 and a.last_stats.n_mad_rejected >= 15
    # without the robust test they would all be in
    asg2 = assigner(model, None, noise=MeasurementNoise(sigma_ls_model_m=0.2), **NO_MAD).assign(pb, POSE, SMALL_COV)
    assert asg2.n_points == 315


def _probe_gate(model, pose, cov, sigma_ls, k=3.0, allowance=0.15, max_gate=1.0, rng=None):
    """Points on the south wall offset to just inside / just outside their closed-form gate (theta = 0):
    sigma^2 = s_t^2 + (n^T Gx p_b)^2 s_omega^2 + (n^T Gz p_b)^2 s_kappa^2 + s_LS^2, n = (0,-1,0):
    n^T Gx p_b = p_b,z, n^T Gz p_b = -p_b,x."""
    base = wall_points(model, "b_w0", 40, rng, margin=1.0)
    pb0 = to_body(pose, base)
    var = cov[1, 1] + pb0[:, 2] ** 2 * cov[3, 3] + pb0[:, 0] ** 2 * cov[5, 5] + sigma_ls**2
    gate = np.minimum(k * np.sqrt(var) + allowance, max_gate)
    n = np.array([0.0, -1.0, 0.0])
    inside = base + n * (gate - 0.002)[:, None]
    outside = base + n * (gate + 0.002)[:, None]
    return to_body(pose, np.vstack([inside, outside])), gate


@pytest.mark.parametrize("cov_diag", [
    [0, 0, 0, 0, 0, 0],
    [0.1**2, 0.1**2, 0.1**2, 0.0, 0.0, 0.01**2],
    [0.05**2, 0.05**2, 0.05**2, 0.004**2, 0.0, 0.0],
    [1.0, 1.0, 1.0, 0.0, 0.0, 0.0],          # capped at max_gate_m
])
def test_gate_widens_with_pose_covariance_as_derived(model, rng, cov_diag):
    cov = np.diag(cov_diag)
    noise = MeasurementNoise(sigma_ls_model_m=0.017)
    pb, gate = _probe_gate(model, POSE0, cov, 0.017, rng=rng)
    asg = PlaneAssigner(model, None, AssignmentConfig(**NO_MAD), noise).assign(pb, POSE0, cov)
    lab = labels_of(asg, pb)
    np.testing.assert_array_equal(lab[:40], "b_w0")
    np.testing.assert_array_equal(lab[40:], "")
    if cov_diag[0] == 1.0:
        np.testing.assert_allclose(gate, 1.0)
    # the gate grows monotonically with the covariance
    if cov.any():
        assert np.all(gate > 3 * 0.017 + 0.15)


def test_dtm_gate_floor_and_widening(model, dtm, rng):
    xy = np.column_stack([rng.uniform(2.0, 8.0, 400), rng.uniform(-5.0, -2.0, 400)])
    noise = MeasurementNoise(sigma_ls_model_m=0.02, sigma_ls_dtm_m=0.05)
    cfg = AssignmentConfig(**NO_MAD, dtm_gate_m=0.5)   # sigma_LS_DTM is not part of the DTM gate
    for cov, gate in [(np.zeros((6, 6)), 0.5),                                        # floor: 3*0.05 < 0.5
                      (np.diag([0.3**2] * 3 + [0.0] * 3), 3 * 0.3),                  # k*sigma_pose
                      (np.diag([1.0] * 3 + [0.0] * 3), 1.0)]:                        # max_gate_m
        z = np.where(np.arange(400) % 2 == 0, gate - 0.01, gate + 0.01)
        pb = to_body(POSE0, np.column_stack([xy, z]))
        asg = PlaneAssigner(model, dtm, cfg, noise).assign(pb, POSE0, cov)
        lab = labels_of(asg, pb)
        assert np.all(lab[0::2] != "") and np.all(lab[1::2] == "")
        assert all(p.startswith("dtm:") for p in lab[0::2])


def test_rigid_motion_of_scene_and_pose_leaves_assignment_unchanged(model, rng):
    pw = np.vstack([wall_points(model, f, 150, rng, noise=0.02, margin=0.0) for f in ("b_w0", "b_w1", "b_w3")]
                   + [wall_points(model, "b_w0", 60, rng, noise=0.3, offset=0.6),  # around the gate
                      rng.uniform([-3, -3, 0], [23, 13, 12], (200, 3))])           # anywhere
    pose = POSE
    cov = np.diag([0.1**2, 0.05**2, 0.08**2, np.radians(0.3) ** 2, np.radians(0.2) ** 2, np.radians(0.5) ** 2])
    cov[0, 5] = cov[5, 0] = 0.3 * np.sqrt(cov[0, 0] * cov[5, 5])
    pb = to_body(pose, pw)
    noise = MeasurementNoise(sigma_ls_model_m=0.05)
    cfg = AssignmentConfig(use_roofs=True, line_of_sight_test=False)   # points on every face: most hidden
    ref = PlaneAssigner(model, None, cfg, noise).assign(pb, pose, cov)

    RT = euler_to_matrix([0.4, -0.3, 2.1])
    tT = np.array([512.3, -77.7, 31.0])
    moved = build_model(box_facades(transform=lambda P: P @ RT.T + tT))
    R2 = RT @ pose.R
    pose2 = Pose(RT @ pose.t + tT, matrix_to_euler(R2))
    G = np.linalg.solve(world_angular_rate_matrix(pose2.theta), RT @ world_angular_rate_matrix(pose.theta))
    M = np.zeros((6, 6))
    M[:3, :3], M[3:, 3:] = RT, G
    cov2 = M @ cov @ M.T
    got = PlaneAssigner(moved, None, cfg, noise).assign(pb, pose2, cov2)

    assert ref.n_points > 300
    np.testing.assert_array_equal(got.points_b, ref.points_b)
    np.testing.assert_array_equal(got.plane_index, ref.plane_index)
    assert got.plane_ids == ref.plane_ids and got.plane_kind == ref.plane_kind
    np.testing.assert_allclose(got.normals, ref.normals @ RT.T, atol=1e-9)
    np.testing.assert_allclose(got.offsets, ref.offsets + ref.normals @ RT.T @ tT, atol=1e-8)
    # the predicted sigmas themselves are invariant
    s1 = predicted_sigma(pb, pose, cov, model.facade("b_w0").plane.n)
    s2 = predicted_sigma(pb, pose2, cov2, moved.facade("b_w0").plane.n)
    np.testing.assert_allclose(s2, s1, rtol=1e-9)


def test_translation_with_dtm_leaves_assignment_unchanged(model, dtm, rng):
    g = np.column_stack([rng.uniform(2.0, 8.0, 300), rng.uniform(-5.0, -2.0, 300), rng.normal(0.0, 0.02, 300)])
    pw = np.vstack([wall_points(model, "b_w0", 200, rng, noise=0.01), g])
    pb = to_body(POSE, pw)
    ref = assigner(model, dtm).assign(pb, POSE, SMALL_COV)
    tT = np.array([300.0, -200.0, 45.0])   # whole DTM cells: the cell ids stay
    moved = build_model(box_facades(transform=lambda P: P + tT))
    dtm2 = DTM(dtm.x0 + tT[0], dtm.y0 + tT[1], dtm.resolution_m, dtm.heights + tT[2])
    got = assigner(moved, dtm2).assign(pb, Pose(POSE.t + tT, POSE.theta), SMALL_COV)
    np.testing.assert_array_equal(got.points_b, ref.points_b)
    np.testing.assert_array_equal(got.plane_index, ref.plane_index)
    assert got.plane_ids == ref.plane_ids and any(p.startswith("dtm:") for p in ref.plane_ids)


def test_empty_and_nonfinite_input(model, dtm):
    a = assigner(model, dtm)
    e = a.assign(np.zeros((0, 3)), POSE, SMALL_COV)
    ref = Assignment.empty()
    assert e.n_points == 0 and e.plane_ids == () and e.n_rejected == 0
    for name in ("points_b", "normals", "offsets", "sigma_m", "plane_index"):
        assert getattr(e, name).shape == getattr(ref, name).shape
    nan = a.assign(np.full((7, 3), np.nan), POSE, SMALL_COV)
    assert nan.n_points == 0 and nan.n_rejected == 7 and a.last_stats.n_nonfinite == 7
    far = a.assign(np.array([[500.0, 500.0, 500.0]] * 4), POSE, SMALL_COV)   # nothing near
    assert far.n_points == 0 and far.n_rejected == 4


def test_nonfinite_points_are_dropped_not_propagated(model, rng):
    pw = wall_points(model, "b_w1", 50, rng, noise=0.01)
    pb = to_body(POSE, pw)
    pb[[3, 17], 1] = np.nan
    a = assigner(model)
    asg = a.assign(pb, POSE, SMALL_COV)
    assert np.all(np.isfinite(asg.points_b)) and asg.n_points >= 46 and a.last_stats.n_nonfinite == 2
    assert asg.n_rejected == 50 - asg.n_points


def test_roofs_only_when_configured(model, rng):
    xy = np.column_stack([rng.uniform(1, 19, 100), rng.uniform(1, 9, 100)])
    roof = np.column_stack([xy, H + rng.normal(0, 0.01, 100)])
    pb = to_body(POSE, roof)
    assert assigner(model).assign(pb, POSE, SMALL_COV).n_points == 0
    asg = assigner(model, use_roofs=True).assign(pb, POSE, SMALL_COV)
    assert asg.plane_ids == ("b_r",) and asg.n_points >= 97


def test_constraint_facades_kind_and_unknown_id(model, rng):
    pw = np.vstack([wall_points(model, f, 60, rng, noise=0.01) for f in ("b_w0", "b_w3")])
    pb = to_body(POSE, pw)
    a = PlaneAssigner(model, None, AssignmentConfig(line_of_sight_test=False), MeasurementNoise(),
                      constraint_facades=("b_w3",))   # b_w3 faces away from the pose
    asg = a.assign(pb, POSE, SMALL_COV)
    kinds = dict(zip(asg.plane_ids, asg.plane_kind))
    assert kinds == {"b_w0": "model", "b_w3": "constraint"}
    with pytest.raises(ConfigError, match="b_w9"):
        PlaneAssigner(model, None, AssignmentConfig(), MeasurementNoise(), constraint_facades=("b_w9",))


def test_minimum_points_per_plane_and_per_cell(model, dtm, rng):
    pw = np.vstack([wall_points(model, "b_w0", 40, rng, noise=0.005), wall_points(model, "b_w1", 4, rng),
                    np.array([[5.5, -3.5, 0.0], [5.2, -3.3, 0.01]])])        # 2 points in one DTM cell
    pb = to_body(POSE, pw)
    a = assigner(model, dtm, min_points_per_plane=5, min_dtm_points_per_cell=3)
    asg = a.assign(pb, POSE, SMALL_COV)
    assert asg.plane_ids == ("b_w0",)
    assert a.last_stats.n_small_plane_rejected == 6
    asg = assigner(model, dtm, min_points_per_plane=4, min_dtm_points_per_cell=2).assign(pb, POSE, SMALL_COV)
    assert set(asg.plane_ids) == {"b_w0", "b_w1", f"dtm:{int(dtm.cell_id(np.array([[5.5, -3.5]]))[0])}"}


def test_dtm_off_by_config(model, dtm, rng):
    g = np.column_stack([rng.uniform(2.0, 8.0, 100), rng.uniform(-5.0, -2.0, 100), np.zeros(100)])
    pb = to_body(POSE, g)
    assert assigner(model, dtm).assign(pb, POSE, SMALL_COV).n_points > 0
    assert assigner(model, dtm, use_dtm=False).assign(pb, POSE, SMALL_COV).n_points == 0


def test_group_median_and_robust_inliers_against_numpy(rng):
    g = rng.integers(0, 7, 500)
    x = rng.normal(0, 1, 500) + g
    med = group_median(x, g, 9)
    for k in range(7):
        assert med[k] == pytest.approx(np.median(x[g == k]), abs=1e-15)
    assert np.isnan(med[7]) and np.isnan(med[8])
    keep = robust_inliers(x, g, 9, 2.5, floor_m=0.0)
    for k in range(7):
        xk = x[g == k]
        m = np.median(xk)
        mad = np.median(np.abs(xk - m))
        np.testing.assert_array_equal(keep[g == k], np.abs(xk - m) <= 2.5 * 1.4826 * mad)
    # the floor protects an exact (noise-free) plane
    assert robust_inliers(np.full(10, 0.3) + 1e-12 * np.arange(10), np.zeros(10, int), 1, 3.0).all()


def test_attitude_error_does_not_cut_the_far_patch_of_a_wall(rng):
    """A 60 m wall seen at ~5 m and ~50 m; the prediction's yaw is off by its own sigma (0.2 deg): the far
    patch's distances shift by ~50 m * 0.0035 = 17 cm. Both patches stay, clutter 40 cm off the near patch
    is still removed by the MAD test."""
    long_model = build_model(box_facades(x1=60.0))
    true = Pose(np.array([5.0, -5.0, 1.5]), np.zeros(3))
    near = np.column_stack([rng.uniform(3, 8, 100), rng.normal(0, 0.005, 100), rng.uniform(2, 8, 100)])
    far = np.column_stack([rng.uniform(50, 55, 40), rng.normal(0, 0.005, 40), rng.uniform(2, 8, 40)])
    clutter = np.column_stack([rng.uniform(3, 8, 5), np.full(5, -0.4), rng.uniform(2, 8, 5)])
    pb = to_body(true, np.vstack([near, far, clutter]))
    sk = np.radians(0.2)
    pred = Pose(true.t, np.array([0.0, 0.0, sk]))
    cov = np.diag([0.005**2] * 3 + [np.radians(0.01) ** 2] * 2 + [sk**2])
    asg = assigner(long_model, None).assign(pb, pred, cov)
    lab = labels_of(asg, pb)
    assert (lab[:140] == "b_w0").mean() > 0.98
    assert np.all(lab[140:] == "")
    # the far patch really is offset beyond the plain MAD band
    s = -(pred.transform(pb)[:, 1])
    assert abs(np.median(s[100:140]) - np.median(s[:100])) > 0.1


def test_model_without_facades_assigns_ground_only_and_from_config(dtm, rng):
    from georef_fg.config import EstimationConfig
    from georef_fg.objectspace.building import BuildingModel

    g = np.column_stack([rng.uniform(2.0, 8.0, 200), rng.uniform(-5.0, -2.0, 200), rng.normal(0.0, 0.01, 200)])
    pb = to_body(POSE, g)
    a = PlaneAssigner.from_config(BuildingModel([]), dtm, EstimationConfig())
    asg = a.assign(pb, POSE, SMALL_COV)
    assert asg.n_points > 190 and set(asg.plane_kind) == {"dtm"}
    assert np.all(asg.sigma_m == EstimationConfig().measurement.sigma_ls_dtm_m)
