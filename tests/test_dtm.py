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
    Image = pytest.importorskip("PIL.Image", reason="Pillow (a matplotlib dependency) reads the raw TIFF tags")
    # the raw files differ: PixelIsArea ties the pixel corner, PixelIsPoint the pixel centre (GTRasterTypeGeoKey)
    ta, tp = Image.open(pa).tag_v2, Image.open(pp).tag_v2
    assert ta[33922][3:5] == (99.5, 201.5) and tp[33922][3:5] == (100.0, 201.0)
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


def _project_dtm(rng, nx=60, ny=40, res=1.0):
    """A rough synthetic project-CRS grid read through a UTM frame (nodes not a regular world grid)."""
    frame = make_local_frame("EPSG:25832+7837", [327530.0, 5727520.0, 20.0])
    from georef_fg.io.dtm import _Grid, _grid_to_world

    H = 20.0 + 0.05 * np.arange(nx)[None, :] + rng.normal(0, 0.2, (ny, nx))
    H[5, 7] = np.nan
    return _grid_to_world(_Grid(327500.0, 5727500.0, res, H, None, "test"), frame, "test"), H


def test_project_grid_dtm_geometry(rng):
    dtm, H = _project_dtm(rng)
    # node (r, c) of the file is nodes[r, c]; heights exact there
    W = dtm.frame.to_local(np.array([[327500.0 + 11, 5727500.0 + 9, H[9, 11]]]))
    assert np.allclose(dtm.nodes[9, 11], W[0], atol=1e-9)
    assert dtm.height(W[:, :2])[0] == pytest.approx(W[0, 2], abs=1e-9)
    assert dtm.cell_id(W[:, :2] + [0.3, 0.2])[0] in (9 * 59 + 11, 9 * 59 + 10, 8 * 59 + 11)
    # the grid is rotated by the meridian convergence against the world axes
    step = dtm.nodes[0, 1, :2] - dtm.nodes[0, 0, :2]
    from georef_fg.crs import heading_convergence_rad

    # grid azimuth = true azimuth - gamma: grid east points at ENU angle -gamma (kappa_grid = kappa_true + gamma)
    assert np.arctan2(step[1], step[0]) == pytest.approx(-heading_convergence_rad(dtm.frame), abs=1e-5)
    # cells: planes of the exact world nodes, independent fit
    ids = np.array([0, 100, 1000, 2000])
    n, d = dtm.cell_planes(ids)
    for i, cid in enumerate(ids):
        plane, _ = Plane.fit(dtm.cell_corners([cid])[0])
        s = np.sign(plane.n[2])
        assert np.allclose(n[i], s * plane.n, atol=1e-9) and d[i] == pytest.approx(s * plane.d, abs=1e-9)
    # nodata: cells around node (5, 7) are -1, height NaN
    near = dtm.nodes[5, 7, :2] + [0.1, 0.1]
    assert dtm.cell_id(near[None])[0] == -1 and np.isnan(dtm.height(near[None])[0])
    # outside
    far = dtm.nodes[0, 0, :2] - [0.5, 0.5]
    assert dtm.cell_id(far[None])[0] == -1
    v, t = dtm.mesh()
    assert np.all(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])[:, 2] > 0)


def test_project_grid_patch_consistency(rng):
    """height() is the bilinear patch through the 4 world nodes: a point built from (u, v) comes back."""
    dtm, _ = _project_dtm(rng)
    ids = rng.integers(0, dtm.n_cells, 300)
    ids = ids[np.isfinite(dtm.cell_planes(ids)[1])]
    C = dtm.cell_corners(ids)  # (r,c), (r,c+1), (r+1,c+1), (r+1,c)
    u, v = rng.uniform(0.01, 0.99, (2, len(ids)))
    P = ((1 - u) * (1 - v))[:, None] * C[:, 0] + (u * (1 - v))[:, None] * C[:, 1] \
        + (u * v)[:, None] * C[:, 2] + ((1 - u) * v)[:, None] * C[:, 3]
    assert np.allclose(dtm.height(P[:, :2]), P[:, 2], atol=1e-9)
    assert np.array_equal(dtm.cell_id(P[:, :2]), ids)


def test_project_grid_gradient_vs_numerical(rng):
    dtm, _ = _project_dtm(rng)
    ids = rng.integers(0, dtm.n_cells, 50)
    C = dtm.cell_corners(ids)
    P = C.mean(axis=1)[:, :2]
    ok = np.isfinite(dtm.height(P))
    P = P[ok]
    h = 1e-5
    gx = (dtm.height(P + [h, 0]) - dtm.height(P - [h, 0])) / (2 * h)
    gy = (dtm.height(P + [0, h]) - dtm.height(P - [0, h])) / (2 * h)
    assert np.allclose(dtm.height_gradient(P), np.column_stack([gx, gy]), atol=1e-6)


def test_project_grid_geotiff_round_trip_is_exact(tmp_path, rng):
    dtm, H = _project_dtm(rng)
    p = write_geotiff(dtm, tmp_path / "p.tif")
    info = describe_dtm(p)
    assert info["shape"] == [40, 60] and info["bounds"][:2] == [327500.0, 5727500.0]
    assert info["nodata_cells"] == 1
    back = read_dtm(p, frame=dtm.frame)
    assert np.allclose(back.heights, dtm.heights, atol=1e-5, equal_nan=True)  # float32 file values
    assert np.allclose(back.nodes[..., :2], dtm.nodes[..., :2], atol=1e-9)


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
    h = tmp_path / "header.xyz"
    h.write_text("X Y Z\n" + _xyz_text().replace(" ", ";"))
    assert describe_dtm(h)["shape"] == [3, 4]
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
@pytest.mark.data
def test_slovenian_geotiff(data_dir):
    p = data_dir / "dtm" / "slovenia_TM1_564_146_dtm1m.tif"
    info = describe_dtm(p)
    assert info["crs"] == "EPSG:3794" and info["shape"] == [1000, 1000] and info["resolution_m"] == 1.0
    assert info["z_min"] == pytest.approx(255.0, abs=0.05) and info["z_max"] == pytest.approx(325.1, abs=0.06)
    assert info["nodata_cells"] == 0
    # pixel-is-area, bounds on half metres: nodes on whole metres
    assert info["bounds"][0] == 564000.0 and info["bounds"][4] == 146999.0


@pytest.mark.slow
@pytest.mark.data
def test_slovenian_geotiff_to_world(data_dir):
    """Every file node is converted exactly (no resampling): the DTM reproduces the file height at every node,
    including the tile corners, and the bilinear file surface between nodes to < 1 mm."""
    import rasterio

    p = data_dir / "dtm" / "slovenia_TM1_564_146_dtm1m.tif"
    dtm = read_dtm(p)
    assert dtm.frame.to_dict() == {"crs": "EPSG:3794", "origin": [564500.0, 146500.0, 255.0]}
    assert dtm.shape == (1000, 1000) and not dtm.is_regular_world_grid
    with rasterio.open(p) as ds:
        z = ds.read(1).astype(float)
    rng = np.random.default_rng(1)
    r, c = rng.integers(0, 1000, 5000), rng.integers(0, 1000, 5000)
    r[:4], c[:4] = [0, 0, 999, 999], [0, 999, 0, 999]  # the corners
    W = dtm.frame.to_local(np.column_stack([564000.0 + c, 146999.0 - r, z[r, c]]))
    assert np.max(np.abs(dtm.height(W[:, :2]) - W[:, 2])) < 1e-6
    file_grid = DTM(564000.0, 146000.0, 1.0, z[::-1])  # the file's own bilinear surface, project CRS
    Q = np.column_stack([rng.uniform(564000, 564999, 5000), rng.uniform(146000, 146999, 5000)])
    W = dtm.frame.to_local(np.column_stack([Q, file_grid.height(Q)]))
    assert np.max(np.abs(dtm.height(W[:, :2]) - W[:, 2])) < 1e-3
    assert np.all(dtm.cell_id(W[:, :2]) >= 0)


@pytest.mark.data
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


@pytest.mark.slow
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


@pytest.mark.data
def test_cli_slovenian(data_dir):
    res = _inspect(data_dir / "dtm" / "slovenia_TM1_564_146_dtm1m.tif")
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["kind"] == "dtm" and info["shape"] == [1000, 1000] and info["crs"] == "EPSG:3794"


@pytest.mark.slow
def test_bad_text_dtms(tmp_path):
    nan = tmp_path / "nan.xyz"
    nan.write_text("0 0 1\nnan 0 1\n0 1 1\n1 1 1\n")
    with pytest.raises(ModelFileError, match="NaN"):
        describe_dtm(nan)
    empty = tmp_path / "empty.xyz"
    empty.write_text("")
    with pytest.raises(ModelFileError, match="empty"):
        describe_dtm(empty)
    trixi = tmp_path / "t.txt"
    trixi.write_text("# Number of x values\n3\n# Number of y values\n2\n# x values\n0\n1\n2\n# y values\n0\n1\n"
                     "# z values\n1\n2\n3\n")
    with pytest.raises(ModelFileError, match="expected 3 x, 2 y and 6 z"):
        describe_dtm(trixi)
    for p in (nan, empty, trixi):
        _assert_one_line_error(_inspect(p), p)


def test_closed_form_smallest_eigenvector_vs_eigh(rng):
    from georef_fg.objectspace.dtm import _smallest_eigenvector

    Q = rng.normal(size=(500, 4, 3)) * [1.0, 1.0, 0.05]
    Q[:100, :, 2] = Q[:100, :, :2] @ [0.3, -0.2]  # exactly planar cells (smallest eigenvalue 0)
    C = np.einsum("mki,mkj->mij", Q - Q.mean(1, keepdims=True), Q - Q.mean(1, keepdims=True))
    n = _smallest_eigenvector(C)
    _, vecs = np.linalg.eigh(C)
    ref = vecs[:, :, 0]
    assert np.allclose(np.abs(np.einsum("mi,mi->m", n, ref)), 1.0, atol=1e-10)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    # isotropic and zero matrices fall back without NaN
    assert np.all(np.isfinite(_smallest_eigenvector(np.array([np.eye(3), np.zeros((3, 3))]))))
