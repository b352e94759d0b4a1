"""CRS lookup, local ENU frame, convergence, geoid guard, CRS mismatch."""
from __future__ import annotations

import math
import pickle

import numpy as np
import pyproj
import pytest

from georef_fg.crs import (LocalFrame, MissingGridError, check_same_crs, crs_short_name,
                           ellipsoidal_to_project_height, heading_convergence_rad, make_local_frame,
                           resolve_crs)
from georef_fg.errors import CRSMismatchError, GeorefError


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    monkeypatch.setenv("PROJ_NETWORK", "OFF")
    pyproj.network.set_network_enabled(False)


@pytest.mark.parametrize("name, expected", [
    ("urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH", "EPSG:25832+7837"),
    ("urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH*GCG2016", "EPSG:25832+7837"),
    ("urn:adv:crs:ETRS89_UTM33*DE_DHHN2016_NH", "EPSG:25833+7837"),
    ("urn:adv:crs:ETRS89_UTM32*DE_DHHN92_NH", "EPSG:25832+5783"),
    ("urn:adv:crs:ETRS89_UTM32", "EPSG:25832"),
    ("urn:adv:crs:ETRS89_UTM33", "EPSG:25833"),
    ("urn:ogc:def:crs,crs:EPSG:6.12:25832,crs:EPSG:6.12:5783", "EPSG:25832+5783"),
    ("urn:ogc:def:crs:EPSG::25832", "EPSG:25832"),
    ("EPSG:3794", "EPSG:3794"),
    ("epsg:25832 + 7837", "EPSG:25832+7837"),
    ("EPSG:25832+7837", "EPSG:25832+7837"),
    (25832, "EPSG:25832"),
    ("2056", "EPSG:2056"),
    ("LOCAL", "LOCAL"),
])
def test_resolve_crs_names(name, expected):
    crs = resolve_crs(name)
    assert isinstance(crs, pyproj.CRS)
    assert crs_short_name(crs) == expected


def test_adv_compound_is_the_epsg_compound():
    a = resolve_crs("urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH*GCG2016")
    assert a.is_compound and a.equals(pyproj.CRS("EPSG:25832+7837"))
    assert resolve_crs(a) is a


@pytest.mark.parametrize("name", ["urn:adv:crs:ETRS89_UTM99*DE_DHHN2016_NH", "urn:adv:crs:ETRS89_UTM32*FOO",
                                  "EPSG:99999999", "not a crs", "", 3.5])
def test_unknown_crs_names_the_source(name):
    with pytest.raises(CRSMismatchError) as exc:
        resolve_crs(name, source="model.gml")
    assert isinstance(exc.value, GeorefError)
    assert str(exc.value).startswith("model.gml: ")


def test_local_frame_origin_and_round_trip(rng):
    f = make_local_frame("EPSG:25832+7837", [327500.0, 5727500.0, 20.0])
    assert np.allclose(f.to_local(f.origin), 0.0, atol=1e-9)
    P = f.origin + rng.uniform(-1000, 1000, (20000, 3)) * [1, 1, 0.05]
    L = f.to_local(P)
    back = f.to_project(L)
    assert np.max(np.abs(back - P)) < 1e-4  # 0.1 mm
    # heights straight above the origin are unchanged differences
    assert f.to_local(f.origin + [0, 0, 10.0])[2] == pytest.approx(10.0, abs=1e-6)
    # single point in, single point out
    assert f.to_local(P[0]).shape == (3,)


def test_local_frame_distances_are_true_distances():
    """UTM grid distances are scaled by k (~0.99997 at 327.5 km E): ENU removes that scale.

    Independent check: the geodesic length (pyproj.Geod) of a 100 m grid line at the origin height."""
    f = make_local_frame("EPSG:25832", [327500.0, 5727500.0, 0.0])
    a, b = f.to_local([[327500.0, 5727500.0, 0.0], [327600.0, 5727500.0, 0.0]])
    to_geo = pyproj.Transformer.from_crs(25832, 4258, always_xy=True)
    lon1, lat1 = to_geo.transform(327500.0, 5727500.0)
    lon2, lat2 = to_geo.transform(327600.0, 5727500.0)
    _, _, s = pyproj.Geod(ellps="GRS80").inv(lon1, lat1, lon2, lat2)
    k = pyproj.Proj(pyproj.CRS(25832)).get_factors(lon1, lat1).meridional_scale
    assert np.linalg.norm(b - a) == pytest.approx(s, abs=1e-4)
    assert s == pytest.approx(100.0 / k, abs=2e-3)
    assert abs(s - 100.0) > 2e-3  # the grid scale really matters at this level


def test_local_frame_pickle_dict_and_equality():
    f = make_local_frame("urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH", [327500.0, 5727500.0, 20.0])
    f.to_local([[327400.0, 5727400.0, 21.0]])  # fill the transformer cache
    g = pickle.loads(pickle.dumps(f))
    assert g == f and hash(g) == hash(f)
    d = f.to_dict()
    assert d == {"crs": "EPSG:25832+7837", "origin": [327500.0, 5727500.0, 20.0]}
    h = LocalFrame.from_dict(d)
    assert h == f
    P = np.array([[327000.0, 5727000.0, 30.0]])
    assert np.array_equal(g.to_local(P), f.to_local(P))
    with pytest.raises(CRSMismatchError):
        LocalFrame.from_dict({"crs": "EPSG:25832"}, source="dataset.toml")


def test_local_engineering_frame_is_identity_plus_offset(rng):
    f = make_local_frame("LOCAL", [100.0, 200.0, 5.0])
    P = rng.normal(size=(10, 3)) * 50
    assert np.allclose(f.to_local(P), P - [100, 200, 5])
    assert np.allclose(f.to_project(f.to_local(P)), P)
    assert f.is_local and heading_convergence_rad(f) == 0.0
    assert pickle.loads(pickle.dumps(f)) == f
    assert LocalFrame.from_dict(f.to_dict()) == f


def test_heading_convergence_matches_grid_azimuth_of_true_north():
    f = make_local_frame("EPSG:25832", [327500.0, 5727500.0, 0.0])
    gamma = heading_convergence_rad(f)
    # closed form for TM: gamma ~ (lon - lon0) sin(lat)
    lon, lat = f.origin_lonlat()
    assert gamma == pytest.approx(math.radians(lon - 9.0) * math.sin(math.radians(lat)), rel=2e-3)
    # grid azimuth = true azimuth - gamma: step 1e-4 deg north and look at it in the grid
    tr = pyproj.Transformer.from_crs(4258, 25832, always_xy=True)
    x0, y0 = tr.transform(lon, lat)
    x1, y1 = tr.transform(lon, lat + 1e-4)
    grid_azimuth = math.atan2(x1 - x0, y1 - y0)
    assert grid_azimuth == pytest.approx(0.0 - gamma, abs=1e-6)
    # the ENU north axis is true north at the origin: project the ENU north direction into the grid
    a, b = f.to_project([[0.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    assert math.atan2(b[0] - a[0], b[1] - a[1]) == pytest.approx(-gamma, abs=1e-6)


def test_geoid_guard_names_the_missing_grid():
    with pytest.raises(MissingGridError) as exc:
        ellipsoidal_to_project_height(6.5, 51.7, 100.0, "EPSG:25832+7837", source="gnss.csv")
    msg = str(exc.value)
    assert msg.startswith("gnss.csv: ") and "de_bkg_gcg2016.tif" in msg
    assert isinstance(exc.value, GeorefError)


def test_geoid_guard_with_undulation_or_ballpark():
    P = ellipsoidal_to_project_height([6.5], [51.7], [100.0], "EPSG:25832+7837", geoid_undulation_m=46.9)
    x, y = pyproj.Transformer.from_crs(4258, 25832, always_xy=True).transform(6.5, 51.7)
    assert np.allclose(P, [[x, y, 53.1]], atol=1e-6)
    Q = ellipsoidal_to_project_height([6.5], [51.7], [100.0], "EPSG:25832+7837", allow_ballpark=True)
    assert np.allclose(Q[0, :2], [x, y], atol=1e-6) and Q[0, 2] == pytest.approx(100.0)
    R = ellipsoidal_to_project_height([6.5], [51.7], [100.0], "EPSG:25832")  # 2D: no height conversion
    assert R[0, 2] == 100.0


def test_check_same_crs():
    a = resolve_crs("urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH")
    check_same_crs(a, pyproj.CRS("EPSG:25832+7837"), "model.gml", "dtm.tif")
    check_same_crs(a, pyproj.CRS("EPSG:25832"), "model.gml", "dgm1.tif")  # 2D DTM with the same horizontal
    with pytest.raises(CRSMismatchError) as exc:
        check_same_crs(a, pyproj.CRS("EPSG:25833"), "model.gml", "dtm.tif")
    assert "model.gml" in str(exc.value) and "dtm.tif" in str(exc.value)
    with pytest.raises(CRSMismatchError):
        check_same_crs(a, pyproj.CRS("EPSG:25832"), "model.gml", "dgm1.tif", allow_missing_vertical=False)
    with pytest.raises(CRSMismatchError):
        check_same_crs(a, None, "model.gml", "scan.laz")
