"""Fault injection (issue 8 item 1): each fault does what its config says, checked in closed form on the
generated dataset against the clean dataset of the same seed; defaults change nothing."""
from __future__ import annotations

import hashlib
import math
import re
from pathlib import Path

import numpy as np
import pytest

from georef_fg.conventions import euler_to_matrix
from georef_fg.errors import ConfigError
from georef_fg.io.dataset import load_dataset
from georef_fg.sim import faults
from georef_fg.sim.config import FaultsConfig
from georef_fg.sim.scenarios import simulate
from georef_fg.sim.world import polygon_normal

REPO = Path(__file__).resolve().parents[1]
BASE = REPO / "scenarios" / "urban_canyon_artificial.toml"
EPOCHS = 4
FAULTS = """
[simulation.faults]
clutter_share = 0.2
clutter_kind = "scatter"
clutter_offset_m = [0.2, 1.0]
missing_building = "UC_E02"
moved_facade = "UC_W00_wall0"
moved_facade_m = 0.5
tilted_facade = "UC_W01_wall0"
tilted_facade_deg = 2.0
pose_outlier_m = [100.0, -20.0, 5.0]
pose_outlier_start_s = 0.01
pose_outlier_duration_s = 0.02
"""


def _scenario(tmp: Path, name: str, faults_text: str) -> Path:
    s = BASE.read_text().replace("[estimation]\n", faults_text + "\n[estimation]\n", 1)
    s = re.sub(r"^epochs = \d+", "epochs = 20", s, flags=re.M)
    p = tmp / f"{name}.toml"
    p.write_text(s)
    return p


def _hashes(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    clean = simulate(_scenario(tmp, "clean", ""), tmp / "clean", epochs=EPOCHS, progress=False)
    bad = simulate(_scenario(tmp, "bad", FAULTS), tmp / "bad", epochs=EPOCHS, progress=False)
    return load_dataset(clean), load_dataset(bad), FaultsConfig(
        clutter_share=0.2, clutter_kind="scatter", missing_building="UC_E02", moved_facade="UC_W00_wall0", moved_facade_m=0.5,
        tilted_facade="UC_W01_wall0", tilted_facade_deg=2.0, pose_outlier_m=(100.0, -20.0, 5.0),
        pose_outlier_start_s=0.01, pose_outlier_duration_s=0.02)


def test_default_faults_inactive_and_explicit_defaults_identical(tmp_path):
    assert not FaultsConfig().active and FaultsConfig(clutter_share=0.1).active
    (tmp_path / "sa").mkdir()
    (tmp_path / "sb").mkdir()        # same scenario file name (it is recorded in dataset.toml)
    a = simulate(_scenario(tmp_path / "sa", "s", ""), tmp_path / "a", epochs=2, progress=False)
    b = simulate(_scenario(tmp_path / "sb", "s", "[simulation.faults]\nclutter_share = 0.0\nmoved_facade_m = 0.0\n"),
                 tmp_path / "b", epochs=2, progress=False)
    assert _hashes(a) == _hashes(b)
    assert "faults" not in (a / "dataset.toml").read_text()


def test_moved_facade_shifts_plane_along_normal(pair):
    clean, bad, fc = pair
    f0, f1 = clean.model.facade(fc.moved_facade), bad.model.facade(fc.moved_facade)
    # tolerances: the model goes through CityGML in the project CRS (coordinates to ~1e-5 m)
    assert np.allclose(f0.plane.n, f1.plane.n, atol=1e-5)
    assert f1.plane.d - f0.plane.d == pytest.approx(fc.moved_facade_m, abs=1e-4)   # n outward: +0.5 m
    others = [f.id for f in bad.model.facades if f.id not in (fc.moved_facade, fc.tilted_facade)]
    for fid in others:
        assert np.allclose(clean.model.facade(fid).polygon, bad.model.facade(fid).polygon, atol=1e-6)


def test_tilted_facade_rotates_about_bottom_edge(pair):
    clean, bad, fc = pair
    p0, p1 = clean.model.facade(fc.tilted_facade), bad.model.facade(fc.tilted_facade)
    ang = math.degrees(math.acos(np.clip(np.dot(p0.plane.n, p1.plane.n), -1, 1)))
    assert ang == pytest.approx(fc.tilted_facade_deg, abs=1e-3)   # CityGML round trip, see above
    a, b = p0.polygon, p1.polygon
    z0 = a[:, 2].min()
    bottom = np.abs(a[:, 2] - z0) < 1e-6
    assert np.allclose(a[bottom], b[bottom], atol=1e-4)            # bottom edge unchanged
    h = a[:, 2] - z0                                                 # top leans outward by h sin(tilt)
    out = (b - a) @ p0.plane.n
    assert np.allclose(out, h * math.sin(math.radians(fc.tilted_facade_deg)), atol=1e-4)


def test_missing_building_only_in_model(pair):
    clean, bad, fc = pair
    # the building and its BuildingParts (bays are named <parent>_bay<k>)
    gone = {f.id for f in clean.model.facades if f.building_id == "UC_E02" or f.building_id.startswith("UC_E02_")}
    assert gone and not gone & {f.id for f in bad.model.facades}
    assert len(bad.model.facades) == len(clean.model.facades) - len(gone)
    # the true world (what the scanners see) still has the building
    assert (clean.root / "truth" / "true_world.ply").read_bytes() == (bad.root / "truth" / "true_world.ply").read_bytes()


def test_pose_outlier_burst_exact_offset(pair):
    clean, bad, fc = pair
    t = clean.pose_info.times_s
    mask = (t >= fc.pose_outlier_start_s - 1e-9) & (t < fc.pose_outlier_start_s + fc.pose_outlier_duration_s - 1e-9)
    assert mask.sum() == 2 and list(np.flatnonzero(mask)) == [1, 2]
    d = bad.pose_info.t - clean.pose_info.t
    assert np.allclose(d[mask], fc.pose_outlier_m, atol=1e-6)
    assert np.allclose(d[~mask], 0.0, atol=1e-9)
    assert np.allclose(bad.pose_info.theta, clean.pose_info.theta)
    assert np.allclose(bad.truth.t, clean.truth.t)
    assert bad.metadata["faults"]["pose_outlier_epochs"] == [1, 2]


def test_pose_outlier_mask_boundaries():
    fc = FaultsConfig(pose_outlier_m=(1.0, 0, 0), pose_outlier_start_s=1.0, pose_outlier_duration_s=0.5)
    t = np.array([0.99, 1.0, 1.2, 1.49, 1.5])
    assert faults.pose_outlier_mask(t, fc).tolist() == [False, True, True, True, False]
    assert not faults.pose_outlier_mask(t, FaultsConfig(pose_outlier_duration_s=1.0)).any()   # zero offset


def _world_points(ds, ep):
    T = ds.truth
    R = euler_to_matrix(T.theta[ep.index])
    out = np.empty_like(ep.points_s)
    for sc in ds.scanners:
        s = ep.scanner_id == sc.id
        out[s] = (ep.points_s[s] @ sc.R_bs.T + sc.t_bs) @ R.T + T.t[ep.index]
    return out


def test_clutter_points_in_front_of_facades(pair):
    clean, bad, fc = pair
    walls = clean.model.select(("wall",))
    normals = np.array([f.plane.n for f in walls.facades])
    total = 0
    for ec, eb in zip(clean.iter_epochs(), bad.iter_epochs()):
        R = euler_to_matrix(clean.truth.theta[ec.index])
        for sc in clean.scanners:
            pc = _world_points(clean, ec)[ec.scanner_id == sc.id]
            pb = _world_points(bad, eb)[eb.scanner_id == sc.id]
            n_extra = int(round(fc.clutter_share * len(pc)))
            assert len(pb) == len(pc) + n_extra                      # 20 % extra points
            total += n_extra
            # the clean points are all still there (clutter is added, nothing removed)
            key = lambda p: set(map(tuple, np.round(p, 3)))          # noqa: E731
            kc, kb = key(pc), key(pb)
            assert kc <= kb
            extra = np.array([p for p in np.round(pb, 3) if tuple(p) not in kc])
            assert len(extra) >= 0.95 * n_extra                      # (a few may duplicate by chance)
            # each clutter point = a clean point near a wall + d * normal (sensor side), d in the offset range
            idx, _, dist = walls.closest_facade(pc)
            near = dist <= fc.clutter_near_facade_m
            P, N = pc[near], normals[idx[near]]
            o = clean.truth.t[ec.index] + R @ sc.t_bs
            side = np.sign(np.einsum("ij,ij->i", o - P, N))
            for q in extra[:200]:
                D = q - P
                along = np.einsum("ij,ij->i", D, N) * side
                resid = np.linalg.norm(D - (along * side)[:, None] * N, axis=1)
                j = np.argmin(resid)
                assert resid[j] < 3e-3
                assert fc.clutter_offset_m[0] - 3e-3 <= along[j] <= fc.clutter_offset_m[1] + 3e-3
    assert bad.metadata["faults"]["clutter_points_written"] == total


def test_fault_config_errors(tmp_path):
    for text, msg in (("[simulation.faults]\nmoved_facade_m = 0.5\n", "moved_facade"),
                      ("[simulation.faults]\nmoved_facade = 'nope'\nmoved_facade_m = 0.5\n", "nope"),
                      ("[simulation.faults]\nmissing_building = 'nope'\n", "missing_building"),
                      ("[simulation.faults]\nclutter_shar = 0.2\n", "clutter_shar")):
        p = _scenario(tmp_path, "e", text)
        with pytest.raises(ConfigError, match=msg):
            simulate(p, tmp_path / "e", epochs=1, progress=False)


def test_polygon_helpers_closed_form():
    poly = np.array([[0.0, 0, 0], [4, 0, 0], [4, 0, 3], [0, 0, 3]])   # CCW seen from -y: normal -y
    n = polygon_normal(poly)
    assert np.allclose(n, [0, -1, 0])
    assert np.allclose(faults.moved_polygon(poly, n, 0.5) - poly, [[0, -0.5, 0]] * 4)
    t = faults.tilted_polygon(poly, n, 10.0)
    assert np.allclose(t[:2], poly[:2])
    assert np.allclose(t[2], [4, -3 * math.sin(math.radians(10)), 3 * math.cos(math.radians(10))])


def test_add_clutter_unit_share_of_facade():
    """One wall x = 5 (normal -x towards a scanner at the origin), 100 points on it and 100 far away."""
    from georef_fg.objectspace.building import build_model, facade_from_rings

    wall = facade_from_rings("w", "wall", "b", [[5, -10, 0], [5, 10, 0], [5, 10, 10], [5, -10, 10]])
    model = build_model([wall], orient=False)
    rng = np.random.default_rng(1)
    on = np.column_stack([np.full(100, 5.0), rng.uniform(-5, 5, 100), rng.uniform(1, 9, 100)])
    far = np.column_stack([np.full(100, -20.0), rng.uniform(-5, 5, 100), rng.uniform(1, 9, 100)])
    pts, frac = np.concatenate([on, far]), np.linspace(0, 1, 200)
    I, z = np.eye(3), np.zeros(3)
    for share_of, expect in (("all", 40), ("facade", 20)):
        fc = FaultsConfig(clutter_share=0.2, clutter_share_of=share_of, clutter_kind="scatter")
        p2, f2, n = faults.add_clutter(pts, frac, I, z, z, I, model, fc, np.random.default_rng(2))
        assert n == expect and len(p2) == 200 + expect
        assert np.all(np.diff(f2) >= 0)                                  # times stay sorted
        extra = np.array([p for p in p2 if not np.any(np.all(np.isclose(pts, p), axis=1))])
        assert len(extra) == expect
        assert np.all((extra[:, 0] >= 5 - 1.0 - 1e-9) & (extra[:, 0] <= 5 - 0.2 + 1e-9))   # in front, sensor side
        assert np.all(np.isin(np.round(extra[:, 1:], 9), np.round(on[:, 1:], 9)).all(axis=1))  # seeded on the wall


# ------------------------------------------------------------------------------------------------------------
# clutter objects (clutter_kind = "objects", the default): panels in front of the walls occlude rays
# ------------------------------------------------------------------------------------------------------------
OBJECTS = """
[simulation.faults]
clutter_share = 0.2
clutter_offset_m = [0.2, 1.0]
"""


@pytest.fixture(scope="module")
def objects_pair(tmp_path_factory):
    from georef_fg.sim.config import load_scenario
    from georef_fg.sim.scenarios import build_world, building_model, rng_for

    tmp = tmp_path_factory.mktemp("clutter_objects")
    clean = simulate(_scenario(tmp, "clean", ""), tmp / "clean", epochs=EPOCHS, progress=False)
    scen = _scenario(tmp, "obj", OBJECTS)
    bad = load_dataset(simulate(scen, tmp / "obj", epochs=EPOCHS, progress=False))
    cfg = load_scenario(scen)
    world = build_world(cfg, cfg.seed, scen, bad.frame)
    objs = faults.ClutterObjects(building_model(world, bad.frame, "x").select(("wall",)), cfg.simulation.faults,
                                 rng_for(cfg.seed, "fault_clutter_objects"))
    objs.set_coverage(bad.metadata["faults"]["clutter_coverage"])
    return load_dataset(clean), bad, cfg.simulation.faults, objs


def _panel_distance(objs, q):
    """(N,) for world points q (N,3): distance to the nearest ACTIVE panel rectangle (m)."""
    C = objs.corners[objs.active]
    o, e1, e2 = C[:, 0], C[:, 1] - C[:, 0], C[:, 3] - C[:, 0]
    L1, L2 = np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1)
    u1, u2 = e1 / L1[:, None], e2 / L2[:, None]
    n = np.cross(u1, u2)
    D = q[:, None, :] - o[None]
    a = np.clip(np.einsum("pkj,kj->pk", D, u1), 0, L1)
    b = np.clip(np.einsum("pkj,kj->pk", D, u2), 0, L2)
    off = np.einsum("pkj,kj->pk", D, n)
    inplane = D - a[..., None] * u1 - b[..., None] * u2 - off[..., None] * n
    return np.sqrt(np.min(off ** 2 + np.einsum("pkj,pkj->pk", inplane, inplane), axis=1))


def test_clutter_objects_replace_points_on_their_rays(objects_pair):
    """Objects occlude: per scanner and epoch the same number of points as the clean scan; a changed point lies
    on the clean point's ray (same scanner-frame direction), nearer to the sensor, on an active panel; the share
    of changed points is the one written to the metadata."""
    clean, bad, fc, objs = objects_pair
    changed = total = 0
    for ec, eb in zip(clean.iter_epochs(), bad.iter_epochs()):
        assert len(ec.points_s) == len(eb.points_s) and np.array_equal(ec.scanner_id, eb.scanner_id)
        pc, pb = np.asarray(ec.points_s), np.asarray(eb.points_s)
        rc, rb = np.linalg.norm(pc, axis=1), np.linalg.norm(pb, axis=1)
        ch = np.abs(rc - rb) > 1e-3
        assert ch.any()
        # same direction (LAZ quantisation 1e-4 m: direction to ~1e-5 at ranges >= 2 m)
        cosang = np.einsum("ij,ij->i", pc[ch], pb[ch]) / (rc[ch] * rb[ch])
        assert np.all(cosang > 1 - 1e-8)
        assert np.all(rb[ch] < rc[ch] - faults.OCCLUSION_MARGIN_M + 0.03)    # nearer (+ 5 mm range noise)
        qw = _world_points(bad, eb)[ch]
        assert np.all(_panel_distance(objs, qw[:400]) < 0.025)              # on an active panel (3 sigma noise)
        changed += int(ch.sum())
        total += len(pb)
    assert changed == bad.metadata["faults"]["clutter_points_written"]
    assert bad.metadata["faults"]["clutter_share_written"] == pytest.approx(changed / total)


def test_clutter_objects_in_front_of_walls_and_persistent():
    """Panels: parallel to their wall, U(offset) in front of it along the outward normal, inside the wall's
    extent; nested coverages (a larger coverage keeps every panel of a smaller one); share_of = "facade" sets
    the coverage to the share; the calibration finds the coverage for a target share of the pilot rays."""
    from georef_fg.objectspace.building import build_model, facade_from_rings

    wall = facade_from_rings("w", "wall", "b", [[5, -10, 0], [5, -10, 10], [5, 10, 10], [5, 10, 0]])
    model = build_model([wall], orient=False)          # normal -x: the outside is x < 5
    n = model.facades[0].plane.n
    assert np.allclose(n, [-1, 0, 0])
    fc = FaultsConfig(clutter_share=0.3, clutter_share_of="facade", clutter_offset_m=(0.2, 1.0))
    objs = faults.ClutterObjects(model, fc, np.random.default_rng(5))
    assert objs.coverage == pytest.approx(0.3)
    C = objs.corners
    x = C[..., 0]
    assert np.allclose(x, x[:, :1])                                 # each panel parallel to the wall
    assert np.all((5 - x[:, 0] >= 0.2) & (5 - x[:, 0] <= 1.0))      # 0.2 .. 1 m in front (outside)
    assert np.all((C[..., 1] >= -10 - 1e-9) & (C[..., 1] <= 10 + 1e-9) & (C[..., 2] >= -1e-9)
                  & (C[..., 2] <= 10 + 1e-9))
    area = np.linalg.norm(C[:, 1] - C[:, 0], axis=1) * np.linalg.norm(C[:, 3] - C[:, 0], axis=1)
    assert area.sum() == pytest.approx(200.0)                        # the cells tile the wall
    a1 = objs.active.copy()
    objs.set_coverage(0.6)
    assert np.all(objs.active[a1])                                   # nested
    # rays from x = 0 to a grid of wall points: occluded share = covered share of the wall (panels in front
    # of a wall seen head-on from 5 m: the shadow is the panel scaled by 5 / (5 - d), so a bit more)
    yy, zz = np.meshgrid(np.linspace(-9.9, 9.9, 100), np.linspace(0.1, 9.9, 50))
    P = np.column_stack([np.full(yy.size, 5.0), yy.ravel(), zz.ravel()])
    O = np.tile([0.0, 0.0, 5.0], (len(P), 1))
    D = P - O
    R = np.linalg.norm(D, axis=1)
    D /= R[:, None]
    c = objs.calibrate([(O, D, R)], 0.25)

    def share() -> float:
        return float(np.mean(objs.occluded_range(O, D) < R - faults.OCCLUSION_MARGIN_M))

    # the smallest coverage reaching the share: one panel less stays below (a panel shadows <= 5 % here)
    assert 0.25 <= share() < 0.30
    covered = area[objs.active].sum() / 200.0
    assert 0.15 < covered < 0.30 and objs.coverage == c              # about the occluded share
    objs.set_coverage(c - 1e-6)
    assert share() < 0.25
    with pytest.raises(ConfigError, match="clutter_share"):
        faults.ClutterObjects(model, FaultsConfig(clutter_share=1.5), np.random.default_rng(0))
