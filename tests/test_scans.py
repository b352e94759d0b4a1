"""LAS/LAZ and PLY scans: round trips, CRS and units, GPS time, NaN, real Autzen file, CLI errors."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyproj
import pytest

from georef_fg.errors import DataError
from georef_fg.io.scans import describe_scan, iter_scan_chunks, read_scan, write_scan_laz, write_scan_ply

CLI = Path(sys.executable).parent / "georef-fg"


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    monkeypatch.setenv("PROJ_NETWORK", "OFF")
    pyproj.network.set_network_enabled(False)


def _points(rng, n=2000, centre=(327500.0, 5727500.0, 20.0)):
    return rng.uniform(-50, 50, (n, 3)) + np.asarray(centre)


def test_laz_round_trip_keeps_utm_to_scale(tmp_path, rng):
    P = _points(rng)
    t = 1000.0 + np.arange(len(P)) * 1e-4
    sid = np.arange(len(P)) % 3
    p = tmp_path / "s.laz"
    assert write_scan_laz(p, P, t, sid, crs="urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH") == len(P)
    s = read_scan(p, require_gps_time=True)
    assert np.max(np.abs(s.points - P)) <= 0.5e-4 + 1e-9  # half the 0.1 mm scale
    assert np.allclose(s.gps_time, t, atol=1e-9) and s.scanner_id.tolist() == sid.tolist()
    assert s.crs.equals(pyproj.CRS("EPSG:25832+7837")) and s.unit_factor == 1.0
    info = describe_scan(p)
    assert info["points"] == len(P) and info["crs"] == "EPSG:25832+7837"
    assert info["has_gps_time"] and info["scanner_ids"] == [0, 1, 2]
    assert np.allclose(info["bounds"], np.r_[P.min(0), P.max(0)], atol=1e-4)


def test_laz_nan_rows_dropped_and_chunks(tmp_path, rng):
    P = _points(rng, 1000)
    P[[3, 500]] = np.nan
    p = tmp_path / "n.laz"
    assert write_scan_laz(p, P, np.arange(1000.0), 7) == 998
    chunks = list(iter_scan_chunks(p, 300))
    assert [len(c) for c in chunks] == [300, 300, 300, 98]
    allp = np.vstack([c.points for c in chunks])
    assert np.allclose(allp, P[np.isfinite(P).all(1)], atol=1e-4)
    assert set(np.concatenate([c.scanner_id for c in chunks])) == {7}


def test_las_without_gps_time(tmp_path, rng):
    import laspy

    header = laspy.LasHeader(point_format=0, version="1.2")
    las = laspy.LasData(header)
    P = _points(rng, 10)
    las.x, las.y, las.z = P.T
    p = tmp_path / "notime.las"
    las.write(str(p))
    s = read_scan(p)
    assert s.gps_time is None and len(s) == 10
    with pytest.raises(DataError, match="no GPS time") as exc:
        read_scan(p, require_gps_time=True)
    assert str(exc.value).startswith(str(p))
    assert describe_scan(p)["has_gps_time"] is False


def test_ply_round_trip(tmp_path, rng):
    P = _points(rng, 100)
    P[4] = np.nan
    p = write_scan_ply(tmp_path / "s.ply", P, np.arange(100.0), np.arange(100) % 2)
    s = read_scan(p, require_gps_time=True)
    assert np.array_equal(s.points, P, equal_nan=True)  # float64: exact
    assert s.scanner_id.tolist() == (np.arange(100) % 2).tolist()
    info = describe_scan(p)
    assert info["nan_points"] == 1 and info["points"] == 100


def test_broken_files(tmp_path):
    bad = tmp_path / "junk.laz"
    bad.write_bytes(b"this is not a las file at all" * 10)
    with pytest.raises(DataError):
        read_scan(bad)
    ply = tmp_path / "junk.ply"
    ply.write_text("hello")
    with pytest.raises(DataError):
        read_scan(ply)


def test_truncated_laz(tmp_path, rng):
    p = tmp_path / "t.laz"
    write_scan_laz(p, _points(rng, 50000), np.arange(50000.0), 1)
    data = p.read_bytes()
    q = tmp_path / "trunc.laz"
    q.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError):
        read_scan(q)


@pytest.mark.slow
@pytest.mark.data
def test_autzen_feet_converted(data_dir):
    import laspy

    p = data_dir / "pointcloud" / "autzen_trim.laz"
    s = read_scan(p, require_gps_time=True)
    assert len(s) == 110_000 and s.unit_factor == pytest.approx(0.3048) and s.units == "foot"
    raw = laspy.read(str(p))
    assert np.allclose(s.points[:, 0], np.asarray(raw.x) * 0.3048)
    assert np.allclose(s.points[:, 2], np.asarray(raw.z) * 0.3048)
    # the returned CRS has metre axes and describes the same place
    assert s.crs.axis_info[0].unit_name == "metre"
    feet = pyproj.CRS(raw.header.parse_crs())
    a = pyproj.Transformer.from_crs(feet, 4326, always_xy=True).transform(raw.x[0], raw.y[0])
    b = pyproj.Transformer.from_crs(s.crs, 4326, always_xy=True).transform(*s.points[0, :2])
    assert np.allclose(a, b, atol=1e-9)
    info = describe_scan(p)
    assert info["points"] == 110_000 and info["has_gps_time"] and "foot" in info["units"]
    assert info["bounds"][2] == pytest.approx(406.26 * 0.3048) and info["bounds"][5] == pytest.approx(520.51 * 0.3048)


def _inspect(path, *extra):
    return subprocess.run([str(CLI), "inspect", str(path), "--json", *extra], capture_output=True, text=True,
                          timeout=120, env={"PROJ_NETWORK": "OFF", "PATH": "/usr/bin:/bin"})


@pytest.mark.slow
@pytest.mark.data
def test_cli_autzen(data_dir):
    res = _inspect(data_dir / "pointcloud" / "autzen_trim.laz")
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["kind"] == "scan" and info["points"] == 110_000 and info["scanner_ids"] == [7326]


def test_cli_broken_scan(tmp_path):
    p = tmp_path / "junk.las"
    p.write_bytes(b"\x00" * 100)
    res = _inspect(p)
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {p}: ") and "Traceback" not in res.stderr


@pytest.mark.parametrize("epsg, factor", [(25832, 1.0), (2994, 0.3048)])
def test_las12_geotiff_keys_crs_and_units(tmp_path, rng, epsg, factor):
    """LAS 1.2 carries the CRS as GeoTIFF keys (laspy writes ProjectedCSTypeGeoKey); a feet CRS is converted."""
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.add_crs(pyproj.CRS.from_epsg(epsg))
    header.scales = np.array([0.001] * 3)
    header.offsets = np.array([1000.0, 2000.0, 0.0])
    las = laspy.LasData(header)
    P = rng.uniform(0, 100, (20, 3)) + [1000.0, 2000.0, 0.0]
    las.x, las.y, las.z = P.T
    las.gps_time = np.arange(20.0)
    p = tmp_path / f"k{epsg}.las"
    las.write(str(p))
    assert not any("Wkt" in type(v).__name__ for v in laspy.read(str(p)).header.vlrs)
    s = read_scan(p, require_gps_time=True)
    assert s.unit_factor == pytest.approx(factor)
    assert np.allclose(s.points, P * factor, atol=1e-3 * factor)
    assert s.crs.axis_info[0].unit_name == "metre"
    if factor == 1.0:
        assert s.crs.to_epsg() == epsg
    else:  # same place in both unit systems
        a = pyproj.Transformer.from_crs(epsg, 4326, always_xy=True).transform(P[0, 0], P[0, 1])
        b = pyproj.Transformer.from_crs(s.crs, 4326, always_xy=True).transform(*s.points[0, :2])
        assert np.allclose(a, b, atol=1e-8)
