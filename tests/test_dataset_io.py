"""The dataset on disk: round trip through the real formats, streaming epochs, errors naming the file."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from georef_fg._o3d import o3d
from georef_fg.conventions import euler_to_matrix
from georef_fg.crs import make_local_frame
from georef_fg.errors import DataError, GeorefError
from georef_fg.io.dataset import describe_dataset, load_dataset
from georef_fg.sim import scenarios as S
from georef_fg.sim.config import load_scenario

SCEN = Path(__file__).resolve().parents[1] / "scenarios" / "urban_canyon_riegl.toml"
EPOCHS = 12


@pytest.fixture(scope="module")
def canyon(tmp_path_factory):
    import os

    os.environ["PROJ_NETWORK"] = "OFF"
    d = S.simulate(SCEN, tmp_path_factory.mktemp("ds") / "canyon", epochs=EPOCHS, progress=False)
    cfg = load_scenario(SCEN)
    frame = make_local_frame(cfg.simulation.frame.crs, cfg.simulation.frame.origin)
    w = S.build_world(cfg, cfg.seed, SCEN, frame)
    tr = S.build_trajectory(cfg, cfg.seed, w, frame, SCEN)
    return d, w, tr


def test_round_trip_model_dtm_trajectories(canyon):
    d, w, tr = canyon
    ds = load_dataset(d)
    assert ds.n_epochs == EPOCHS and ds.rate_hz == 100.0
    surf = {s.id: s for s in w.surfaces}
    assert {f.id for f in ds.model.facades} == set(surf)
    err = max(np.abs(f.polygon - surf[f.id].polygon).max() for f in ds.model.facades)
    assert err < 2e-4                                   # 0.1 mm CityGML precision + CRS round trip
    assert ds.metadata["constraint_facade_candidates"] == ["UC_W00_wall0"]
    wall = ds.model.facade("UC_W00_wall0")
    street = np.array([np.sin(np.radians(8.0)), np.cos(np.radians(8.0)), 0.0])
    assert abs(wall.plane.n @ street) < 1e-5          # parallel to the street
    # DTM: nodes of the model DTM away from the curbs come back to < 1 mm after two resamplings
    xy = np.array([[0.0, 10.0], [3.0, 30.0], [-2.0, 45.0]])
    from georef_fg.objectspace.dtm import DTM

    ref = DTM(w.dtm_x0, w.dtm_y0, 1.0, w.dtm_heights).height(xy)
    np.testing.assert_allclose(ds.dtm.height(xy), ref, atol=1e-3)
    np.testing.assert_allclose(ds.truth.t, tr.t[:EPOCHS], atol=1e-5)
    np.testing.assert_allclose(ds.truth.theta, tr.theta[:EPOCHS], atol=1e-8)
    dev = ds.pose_info.t - ds.truth.t
    # Riegl pose at the start: east and up a few cm, north a constant ~10 cm (RieglPoseConfig, decisions.md 13)
    assert np.abs(dev[:, [0, 2]]).max() < 0.06 and np.abs(dev[:, 1] - 0.10).max() < 0.02
    R = euler_to_matrix(tr.theta[:EPOCHS])
    ccr = tr.t[:EPOCHS] + R @ ds.reference.lever_arm_b
    assert np.abs(ds.reference.xyz - ccr).max() < 0.006
    assert np.linalg.norm(ds.initial_pose.t - tr.t[0]) < 3.0
    assert len(ds.metadata["initial_velocity_mps"]) == 3
    assert ds.estimation_config_path is not None
    from georef_fg.config import load_estimation_config

    assert load_estimation_config(ds.estimation_config_path) == load_scenario(SCEN).estimation


def test_points_lie_on_the_true_world(canyon):
    """Scanner frame -> body (calibration) -> world (truth pose) must land on the true mesh (mm noise)."""
    d, w, tr = canyon
    ds = load_dataset(d)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(w.true_vertices.astype(np.float32)),
                        o3d.core.Tensor(w.true_triangles.astype(np.uint32)))
    total = 0
    for ep in ds.iter_epochs(with_gps_time=True):
        assert np.all((ep.gps_time >= ds.epoch_times_s[ep.index]) & (ep.gps_time < ds.epoch_times_s[ep.index] + 0.01))
        pb = np.empty_like(ep.points_s)
        for sc in ds.scanners:
            m = ep.scanner_id == sc.id
            pb[m] = ep.points_s[m] @ sc.R_bs.T + sc.t_bs
        pw = pb @ euler_to_matrix(ds.truth.theta[ep.index]).T + ds.truth.t[ep.index]
        dist = scene.compute_distance(o3d.core.Tensor(pw.astype(np.float32))).numpy()
        assert np.median(dist) < 0.006 and np.quantile(dist, 0.99) < 0.03
        assert set(np.unique(ep.scanner_id)) == {0, 1}
        total += len(pw)
    assert total == ds.metadata["points_written"]


def test_iter_epochs_limit_and_load_epochs(canyon):
    d, _, _ = canyon
    ds = load_dataset(d, epochs=5)
    assert ds.n_epochs == 5 and len(ds.truth.times_s) == 5 and len(ds.pose_info.times_s) == 5
    assert [e.index for e in ds.iter_epochs()] == [0, 1, 2, 3, 4]
    assert [e.index for e in load_dataset(d).iter_epochs(3)] == [0, 1, 2]


def test_describe_dataset(canyon):
    d, _, _ = canyon
    info = describe_dataset(d)
    assert info["epochs"] == EPOCHS and info["platform"] == "car"
    assert info["scanners"] == "2 x Riegl VQ-250"
    assert info["duration_s"] == pytest.approx((EPOCHS - 1) / 100)
    assert 4000 < info["captured_points_median"] < 6000
    assert 600 < info["subsampled_points_median"] < 1000


def _copy(d: Path, tmp: Path) -> Path:
    c = tmp / "copy"
    shutil.copytree(d, c)
    return c


@pytest.mark.parametrize("name", ["dtm.tif", "model.gml", "pose_information.csv", "scans/riegl_right.laz",
                                  "reference_laser_tracker.csv"])
def test_missing_file_is_named(canyon, tmp_path, name):
    c = _copy(canyon[0], tmp_path)
    (c / name).unlink()
    with pytest.raises(DataError) as ei:
        load_dataset(c)
    assert ei.value.source.endswith(name)


def test_not_a_dataset(tmp_path):
    with pytest.raises(DataError, match="dataset.toml"):
        load_dataset(tmp_path)


def test_non_monotonic_pose_times_named(canyon, tmp_path):
    c = _copy(canyon[0], tmp_path)
    p = c / "pose_information.csv"
    lines = p.read_text().splitlines()
    lines[3], lines[4] = lines[4], lines[3]
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as ei:
        load_dataset(c)
    assert ei.value.source == str(p) and "monotonic" in ei.value.message


def test_non_monotonic_reference_times_named(canyon, tmp_path):
    c = _copy(canyon[0], tmp_path)
    p = c / "reference_laser_tracker.csv"
    lines = p.read_text().splitlines()
    lines[5] = lines[2]
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as ei:
        load_dataset(c)
    assert ei.value.source == str(p)


def test_unsorted_scan_times_named(canyon, tmp_path):
    from georef_fg.io.scans import write_scan_laz

    c = _copy(canyon[0], tmp_path)
    p = c / "scans" / "riegl_left.laz"
    write_scan_laz(p, np.random.default_rng(0).normal(size=(50, 3)), gps_time=np.linspace(0.1, 0.0, 50),
                   scanner_id=0)
    ds = load_dataset(c)
    with pytest.raises(DataError) as ei:
        list(ds.iter_epochs())
    assert ei.value.source == str(p)


def test_bad_toml_key_named(canyon, tmp_path):
    c = _copy(canyon[0], tmp_path)
    p = c / "dataset.toml"
    p.write_text(p.read_text().replace('[dtm]\nfile = "dtm.tif"', "[dtm]\nfiel = 1"))
    with pytest.raises(DataError) as ei:
        load_dataset(c)
    assert "dtm.file" in ei.value.message and ei.value.source == str(p)


def test_broken_toml(tmp_path):
    (tmp_path / "dataset.toml").write_text("this is = = not toml")
    with pytest.raises(GeorefError):
        load_dataset(tmp_path)


def test_epoch_file_and_matrix_calibration_variants(canyon, tmp_path):
    """A real campaign may list epoch times in a file and give R_bs as a matrix: same dataset."""
    c = _copy(canyon[0], tmp_path)
    ref = load_dataset(canyon[0])
    times = ref.epoch_times_s
    (c / "epochs.csv").write_text("time\n" + "\n".join(f"{t:.6f}" for t in times) + "\n")
    p = c / "dataset.toml"
    text = p.read_text()
    a = text.index("[epochs]")
    b = text.index("[model]")
    text = text[:a] + '[epochs]\nfile = "epochs.csv"\n\n' + text[b:]
    R = ref.scanners[0].R_bs
    rows = ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in R)
    text = text.replace("boresight_deg = [0.0, 45.0, 30.0]", f"R_bs = [{rows}]", 1)
    p.write_text(text)
    ds = load_dataset(c)
    assert ds.rate_hz is None
    np.testing.assert_allclose(ds.epoch_times_s, times, atol=1e-6)
    np.testing.assert_allclose(ds.scanners[0].R_bs, R, atol=1e-15)
    n_ref = [len(e.points_s) for e in ref.iter_epochs()]
    assert [len(e.points_s) for e in ds.iter_epochs()] == n_ref
    # non-monotonic epoch file
    (c / "epochs.csv").write_text("time\n0.0\n0.02\n0.01\n")
    with pytest.raises(DataError) as ei:
        load_dataset(c)
    assert ei.value.source == str(c / "epochs.csv")


def _epoch_sets(ds):
    """Per epoch: the points (scanner frame) with their scanner id, rows sorted (order-free comparison)."""
    out = []
    for e in ds.iter_epochs(with_gps_time=True):
        a = np.column_stack([e.scanner_id, e.gps_time, e.points_s])
        out.append(a[np.lexsort(a.T[::-1])])
    return out


def test_scanners_sharing_one_file_read_once(canyon, tmp_path):
    """One LAZ of both scanners (point_source_id = scanner id), listed by both [[scanners]]: the same epochs as
    the split files -- every point once, not once per scanner that lists the file."""
    from georef_fg.io.scans import read_scan, write_scan_laz

    c = _copy(canyon[0], tmp_path)
    parts = [read_scan(c / "scans" / f"{n}.laz", require_gps_time=True) for n in ("riegl_left", "riegl_right")]
    t = np.concatenate([p.gps_time for p in parts])
    o = np.argsort(t, kind="stable")
    write_scan_laz(c / "scans" / "both.laz", np.concatenate([p.points for p in parts])[o], gps_time=t[o],
                   scanner_id=np.concatenate([p.scanner_id for p in parts])[o])
    p = c / "dataset.toml"
    text = p.read_text().replace('"scans/riegl_left.laz"', '"scans/both.laz"').replace(
        '"scans/riegl_right.laz"', '"scans/both.laz"')
    p.write_text(text)
    ref, got = _epoch_sets(load_dataset(canyon[0])), _epoch_sets(load_dataset(c))
    assert len(got) == len(ref) == EPOCHS
    assert sum(len(a) for a in got) == sum(len(a) for a in ref) > 0
    for a, b in zip(got, ref):
        np.testing.assert_allclose(a, b, atol=2e-4)          # LAZ scale 1e-4 m


def test_shared_file_without_scanner_ids_is_an_error(canyon, tmp_path):
    """A shared PLY whose points carry no scanner id: which scanner measured them is unknown -> named error."""
    from georef_fg.io.scans import write_scan_ply

    c = _copy(canyon[0], tmp_path)
    ds0 = load_dataset(c)
    t0 = float(ds0.epoch_times_s[0])
    write_scan_ply(c / "scans" / "both.ply", np.random.default_rng(3).normal(size=(40, 3)) + [10.0, 0, 0],
                   gps_time=np.linspace(t0, t0 + 0.05, 40))
    p = c / "dataset.toml"
    p.write_text(p.read_text().replace('"scans/riegl_left.laz"', '"scans/both.ply"').replace(
        '"scans/riegl_right.laz"', '"scans/both.ply"'))
    with pytest.raises(DataError) as ei:
        list(load_dataset(c).iter_epochs())
    assert ei.value.source.endswith("both.ply") and "scanner id" in ei.value.message
