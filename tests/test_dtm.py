"""DTM grid (bilinear height, cells, planes, mesh) and DTM files (GeoTIFF, XYZ, Trixi text)."""
from __future__ import annotations

import gzip
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyproj
import pytest

from georef_fg.conventions import Plane
from georef_fg.crs import make_local_frame
from georef_fg.errors import CRSMismatchError, ModelFileError
from georef_fg.io.dtm import describe_dtm, read_dtm, write_geotiff
from georef_fg.objectspace.dtm import DTM

CLI = Path(sys.executable).parent / "georef-fg"


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    monkeypatch.setenv("PROJ_NETWORK", "OFF")
    pyproj.network.set_network_enabled(False)


def bilinear_fn(x, y):
    return 3.0 + 0.1 * x - 0.05 * y + 0.002 * x * y


def test_bilinear_height_reproduces_a_bilinear_function(rng):
    dtm = DTM.from_function(bilinear_fn, (0, 20), (0, 10), 1.0)
    assert dtm.shape == (11, 21) and dtm.n_cells == 200
    xy = rng.uniform([0, 0], [20, 10], (500, 2))
    assert np.allclose(dtm.height(xy), bilinear_fn(xy[:, 0], xy[:, 1]), atol=1e-12)
    # nodes and the far edges are inside
    assert dtm.height(np.array([[20.0, 10.0]]))[0] == pytest.approx(bilinear_fn(20, 10))
    out = dtm.height(np.array([[-0.01, 5], [5, 10.01], [np.nan, 1.0]]))
    assert np.all(np.isnan(out))


def test_height_gradient_vs_numerical(rng):
    dtm = DTM.from_function(lambda x, y: np.sin(x / 3) + np.cos(y / 4), (0, 20), (0, 10), 1.0)
    xy = rng.uniform([0.5, 0.5], [19.5, 9.5], (50, 2))
    # keep away from cell edges, where the bilinear surface has kinks
    xy = np.floor(xy) + 0.2 + 0.6 * (xy - np.floor(xy))
    h = 1e-6
    gx = (dtm.height(xy + [h, 0]) - dtm.height(xy - [h, 0])) / (2 * h)
    gy = (dtm.height(xy + [0, h]) - dtm.height(xy - [0, h])) / (2 * h)
    assert np.allclose(dtm.height_gradient(xy), np.column_stack([gx, gy]), atol=1e-6)


def test_cell_id_and_nodata():
    H = np.arange(12.0).reshape(3, 4)
    H[0, 0] = np.nan
    dtm = DTM(10.0, 20.0, 2.0, H)
    ids = dtm.cell_id(np.array([[11.0, 21.0], [13.0, 21.0], [15.5, 23.5], [16.0, 24.0], [9.0, 21.0]]))
    assert ids.tolist() == [-1, 1, 5, 5, -1]  # cell 0 touches the nodata node; (16,24) is the last node
    assert np.isnan(dtm.height(np.array([[11.0, 21.0]])))[0]
    assert dtm.height(np.array([[13.0, 21.0]]))[0] == pytest.approx(np.mean([1, 2, 5, 6]))


def test_cell_planes_match_an_independent_fit(rng):
    dtm = DTM.from_function(lambda x, y: rng.normal(0, 0.3, x.shape) + 0.2 * x, (0, 5), (0, 4), 1.0)
    ids = np.arange(dtm.n_cells)
    n, d = dtm.cell_planes(ids)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0) and np.all(n[:, 2] > 0)
    for i in ids:
        plane, _ = Plane.fit(dtm.cell_corners([i])[0])
        sign = np.sign(plane.n[2])
        assert np.allclose(n[i], sign * plane.n, atol=1e-9)
        assert d[i] == pytest.approx(sign * plane.d, abs=1e-9)


def test_cell_plane_of_a_planar_cell_is_exact():
    dtm = DTM.from_function(lambda x, y: 1.0 + 0.5 * x + 0.25 * y, (0, 3), (0, 3), 1.0)
    n, d = dtm.cell_planes([4])
    expected = np.array([-0.5, -0.25, 1.0]) / np.linalg.norm([-0.5, -0.25, 1.0])
    assert np.allclose(n[0], expected)
    assert d[0] == pytest.approx(expected[2] * 1.0)


def test_mesh_is_upward_and_covers_valid_cells():
    H = np.zeros((4, 5))
    H[3, 4] = np.nan
    dtm = DTM(0.0, 0.0, 1.0, H)
    v, t, cell = dtm.mesh_with_cells()
    assert len(v) == 19 and len(t) == 2 * (12 - 1)
    e1, e2 = v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]
    normal = np.cross(e1, e2)
    assert np.all(normal[:, 2] > 0)
    assert np.allclose(0.5 * np.linalg.norm(normal, axis=1).sum(), 11.0)
    assert 11 not in cell  # the cell touching the nodata node
    V, T = dtm.mesh()
    assert V.shape == v.shape and T.shape == t.shape


def test_dtm_pickles(rng):
    import pickle

    dtm = DTM.from_function(bilinear_fn, (0, 4), (0, 4), 1.0, frame=make_local_frame("LOCAL", [0, 0, 0]))
    dtm.mesh()
    back = pickle.loads(pickle.dumps(dtm))
    assert np.array_equal(back.heights, dtm.heights, equal_nan=True) and back.frame == dtm.frame


# --- GeoTIFF -----------------------------------------------------------------------------------------
def _write_tif(path, z, x_left, y_top, res, crs="EPSG:25832", tags=None, nodata=None):
    import rasterio
    from rasterio.transform import from_origin

    with rasterio.open(path, "w", driver="GTiff", width=z.shape[1], height=z.shape[0], count=1,
                       dtype="float32", crs=crs, transform=from_origin(x_left, y_top, res, res),
                       nodata=nodata) as ds:
        ds.write(z.astype(np.float32), 1)
        if tags:
            ds.update_tags(**tags)


def test_geotiff_nodes_are_pixel_centres_and_nodata_is_nan(tmp_path):
    z = np.arange(12, dtype=float).reshape(3, 4)
    z[1, 2] = -9999
    p = tmp_path / "a.tif"
    _write_tif(p, z, 1000.0, 2003.0, 1.0, crs="LOCAL" if False else None, nodata=-9999)
    # no CRS: an error unless given
    with pytest.raises(ModelFileError, match="without CRS"):
        read_dtm(p)
    frame = make_local_frame("LOCAL", [1000.0, 2000.0, 0.0])
    dtm = read_dtm(p, crs="LOCAL", frame=frame)
    # first file row is the north row: node (r=0) of the DTM is the last file row, at pixel centres
    assert dtm.x0 == pytest.approx(0.5) and dtm.y0 == pytest.approx(0.5)
    assert dtm.heights[0].tolist() == z[2].tolist()
    assert np.isnan(dtm.heights[1, 2])
    info = describe_dtm(p, crs="LOCAL")
    assert info["nodata_cells"] == 1 and info["shape"] == [3, 4]
    assert info["bounds"][:2] == [1000.5, 2000.5]


def test_geotiff_pixel_is_point(tmp_path):
    """A PixelIsPoint GeoTIFF written through GDAL: rasterio's transform is normalised to pixel corners,
    so the node is again the pixel centre of that transform; both conventions give the same nodes."""
    z = np.arange(6, dtype=float).reshape(2, 3)
    pa, pp = tmp_path / "area.tif", tmp_path / "point.tif"
    _write_tif(pa, z, 99.5, 201.5, 1.0, tags={"AREA_OR_POINT": "Area"})
    _write_tif(pp, z, 99.5, 201.5, 1.0, tags={"AREA_OR_POINT": "Point"})
    a, b = describe_dtm(pa), describe_dtm(pp)
    assert a["bounds"] == b["bounds"] == [100.0, 200.0, 0.0, 102.0, 201.0, 5.0]
    assert b["area_or_point"] == "Point"


def test_geotiff_round_trip_local_frame_is_exact(tmp_path, rng):
    frame = make_local_frame("LOCAL", [500.0, 800.0, 30.0])
    dtm = DTM.from_function(lambda x, y: 0.1 * x + np.sin(y / 5), (-20, 20), (-10, 10), 0.5, frame=frame)
    p = write_geotiff(dtm, tmp_path / "t.tif", crs=None)
    back = read_dtm(p, crs="LOCAL", frame=frame)
    assert back.shape == dtm.shape and back.x0 == pytest.approx(dtm.x0) and back.y0 == pytest.approx(dtm.y0)
    assert np.allclose(back.heights, dtm.heights, atol=1e-4)  # float32 of ~30 m values


def test_geotiff_round_trip_projected_frame(tmp_path, rng):
    """World-frame DTM -> project-CRS GeoTIFF -> world-frame DTM (two exact-frame resamplings)."""
    frame = make_local_frame("EPSG:25832+7837", [327500.0, 5727500.0, 20.0])
    f = lambda x, y: 0.02 * x - 0.01 * y + 0.5 * np.sin(x / 40.0)  # noqa: E731
    dtm = DTM.from_function(f, (-200, 200), (-150, 150), 1.0, frame=frame)
    p = write_geotiff(dtm, tmp_path / "t.tif")
    info = describe_dtm(p)
    assert info["crs"] == "EPSG:25832+7837" and info["resolution_m"] == 1.0
    back = read_dtm(p, frame=frame)
    xy = rng.uniform([-190, -140], [190, 140], (2000, 2))
    err = back.height(xy) - dtm.height(xy)
    assert np.nanmax(np.abs(err)) < 2e-3 and np.isfinite(err).all()


def test_crs_mismatch_between_dtm_and_frame(tmp_path):
    p = tmp_path / "m.tif"
    _write_tif(p, np.zeros((3, 3)), 0.0, 3.0, 1.0, crs="EPSG:25833")
    with pytest.raises(CRSMismatchError):
        read_dtm(p, frame=make_local_frame("EPSG:25832+7837", [1, 1, 0]))


# --- XYZ and Trixi ---------------------------------------------------------------------------------------
def _xyz_text(nx=4, ny=3, res=1.0, x0=357000.0, y0=5646000.0):
    lines = []
    for j in range(ny - 1, -1, -1):  # DGM1 order: north row first, x fastest
        for i in range(nx):
            x, y = x0 + i * res, y0 + j * res
            lines.append(f"{x:.2f} {y:.2f} {bilinear_fn(i, j):.3f}")
    return "\n".join(lines) + "\n"


def test_xyz_and_gz(tmp_path):
    p = tmp_path / "dgm1.xyz"
    p.write_text(_xyz_text())
    q = tmp_path / "dgm1.xyz.gz"
    with gzip.open(q, "wt") as fh:
        fh.write(_xyz_text())
    for path in (p, q):
        info = describe_dtm(path)
        assert info["shape"] == [3, 4] and info["resolution_m"] == 1.0 and info["crs"] is None
        assert info["bounds"] == [357000.0, 5646000.0, info["z_min"], 357003.0, 5646002.0, info["z_max"]]
        dtm = read_dtm(path, crs="EPSG:25832")
        assert dtm.frame.to_dict()["crs"] == "EPSG:25832"
    with pytest.raises(ModelFileError, match="no CRS"):
        read_dtm(p)


def test_xyz_irregular_grid_rejected(tmp_path):
    p = tmp_path / "bad.xyz"
    p.write_text("0 0 1\n1 0 1\n2.5 0 1\n0 1 1\n1 1 1\n2.5 1 1\n")
    with pytest.raises(ModelFileError, match="irregular grid"):
        describe_dtm(p)


def test_trixi_layout(tmp_path):
    text = "# Number of x values\n3\n# Number of y values\n2\n# x values\n0.0\n10.0\n20.0\n" \
           "# y values\n110.0\n100.0\n# z values\n1\n2\n3\n4\n5\n6\n"
    p = tmp_path / "t.txt"
    p.write_text(text)
    dtm = read_dtm(p, frame=make_local_frame("LOCAL", [0.0, 100.0, 0.0]), crs="LOCAL")
    # first z row belongs to the first y value (110, the northern one)
    assert dtm.heights.tolist() == [[4.0, 5.0, 6.0], [1.0, 2.0, 3.0]]
    assert dtm.resolution_m == 10.0


# --- real files ------------------------------------------------------------------------------------------
def test_slovenian_geotiff(data_dir):
    p = data_dir / "dtm" / "slovenia_TM1_564_146_dtm1m.tif"
    info = describe_dtm(p)
    assert info["crs"] == "EPSG:3794" and info["shape"] == [1000, 1000] and info["resolution_m"] == 1.0
    assert info["z_min"] == pytest.approx(255.0, abs=0.05) and info["z_max"] == pytest.approx(325.1, abs=0.06)
    assert info["nodata_cells"] == 0
    # pixel-is-area, bounds on half metres: nodes on whole metres
    assert info["bounds"][0] == 564000.0 and info["bounds"][4] == 146999.0


@pytest.mark.slow
def test_slovenian_geotiff_to_world(data_dir):
    import rasterio

    p = data_dir / "dtm" / "slovenia_TM1_564_146_dtm1m.tif"
    dtm = read_dtm(p)
    assert dtm.frame.to_dict() == {"crs": "EPSG:3794", "origin": [564500.0, 146500.0, 255.0]}
    with rasterio.open(p) as ds:
        z = ds.read(1).astype(float)
    # a file node on a world node (the origin) is exact; others are bilinear resamplings
    W = dtm.frame.to_local(np.array([[564500.0, 146500.0, z[499, 500]]]))
    assert dtm.height(W[:, :2])[0] == pytest.approx(W[0, 2], abs=1e-6)
    rng = np.random.default_rng(1)
    r, c = rng.integers(0, 1000, 5000), rng.integers(0, 1000, 5000)
    W = dtm.frame.to_local(np.column_stack([564000.0 + c, 146999.0 - r, z[r, c]]))
    e = W[:, 2] - dtm.height(W[:, :2])
    e = e[np.isfinite(e)]
    assert len(e) > 4900 and np.sqrt(np.mean(e ** 2)) < 0.05


def test_nrw_trixi_file(data_dir):
    p = data_dir / "dtm" / "nrw_dgm1_32_357_5646_decimated20m_trixi.txt"
    info = describe_dtm(p, crs="EPSG:25832")
    assert info["shape"] == [50, 50] and info["resolution_m"] == 20.0 and info["crs"] == "EPSG:25832"
    assert info["z_min"] == pytest.approx(39.01) and info["z_max"] == pytest.approx(50.33)
    assert info["bounds"][:2] == [357000.0, 5646019.0]
    dtm = read_dtm(p, crs="EPSG:25832")
    values = [float(v) for v in p.read_text().split("# z values")[1].split()]
    z = np.array(values).reshape(50, 50)  # row j = y_j (north first), x fastest
    W = dtm.frame.to_local(np.array([[357000.0 + 20 * 25, 5646999.0 - 20 * 20, z[20, 25]]]))
    assert dtm.height(W[:, :2])[0] == pytest.approx(W[0, 2], abs=0.05)


# --- CLI -------------------------------------------------------------------------------------------------
def _inspect(path, *extra):
    return subprocess.run([str(CLI), "inspect", str(path), "--json", *extra], capture_output=True, text=True,
                          timeout=120, env={"PROJ_NETWORK": "OFF", "PATH": "/usr/bin:/bin"})


def _assert_one_line_error(res, path):
    assert res.returncode == 1, res.stderr + res.stdout
    lines = [ln for ln in (res.stderr + res.stdout).strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: "), lines
    assert "Traceback" not in res.stderr


def test_cli_geotiff_without_crs(tmp_path):
    p = tmp_path / "nocrs.tif"
    _write_tif(p, np.zeros((3, 3)), 0.0, 3.0, 1.0, crs=None)
    _assert_one_line_error(_inspect(p), p)
    ok = _inspect(p, "--crs", "EPSG:25832")
    assert ok.returncode == 0 and json.loads(ok.stdout)["crs"] == "EPSG:25832"


def test_cli_irregular_xyz(tmp_path):
    p = tmp_path / "bad.xyz"
    p.write_text("0 0 1\n1 0 1\n2.5 0 1\n0 1 1\n1 1 1\n2.5 1 1\n")
    res = _inspect(p)
    _assert_one_line_error(res, p)
    assert "irregular grid" in res.stderr


def test_cli_unknown_crs(tmp_path):
    p = tmp_path / "a.xyz"
    p.write_text(_xyz_text())
    _assert_one_line_error(_inspect(p, "--crs", "urn:adv:crs:NOPE"), p)


def test_cli_slovenian(data_dir):
    res = _inspect(data_dir / "dtm" / "slovenia_TM1_564_146_dtm1m.tif")
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["kind"] == "dtm" and info["shape"] == [1000, 1000] and info["crs"] == "EPSG:3794"
