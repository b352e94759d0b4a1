"""The real CityGML files of ../shared/data (counts from SOURCES.md), the writer round trip, AOI and LoD."""
from __future__ import annotations

import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from lxml import etree

from georef_fg.io.citygml import read_citygml, write_citygml
from georef_fg.objectspace.building import ring_area_vector

pytestmark = pytest.mark.data
CLI = Path(sys.executable).with_name("georef-fg")
NRW = "citygml/LoD2_32_327_5727_1_NW.gml"
LOD3 = "citygml/ingolstadt_lod3_4018155_v2.xml"


@pytest.fixture(scope="module")
def nrw(data_dir):
    return read_citygml(data_dir / NRW)


def test_nrw_cli_json(data_dir):
    res = subprocess.run([str(CLI), "inspect", str(data_dir / NRW), "--json"], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["format"] == "CityGML" and info["version"] == "1.0"
    assert info["crs"] == "EPSG:25832+7837"
    assert info["buildings"] == 156 and info["building_parts"] == 24
    assert info["surfaces"] == {"wall": 1014, "roof": 261, "ground": 169, "closure": 36, "other": 0}
    assert sum(info["polygons"].values()) == 1486
    # SOURCES.md: x 326999.5-327952.5, y 5727019.3-5727995.8, z 15.8-33.7 (rounded to 0.1 m)
    b = info["bounds"]
    np.testing.assert_allclose([b[0], b[3]], [326999.5, 327952.5], atol=0.05)
    np.testing.assert_allclose([b[1], b[4]], [5727019.3, 5727995.8], atol=0.05)
    np.testing.assert_allclose([b[2], b[5]], [15.8, 33.7], atol=0.05)
    assert 0 <= info["max_planarity_residual_m"] < 0.5
    assert set(info) == {"kind", "format", "version", "crs", "buildings", "building_parts", "surfaces", "polygons",
                         "area_m2", "bounds", "max_planarity_residual_m"}


def test_nrw_polygons_and_xlinks_counted_once(data_dir, nrw):
    """1486 polygons in the file, 1486 xlink references in the lod2Solids: each polygon is read once."""
    tree = etree.parse(str(data_dir / NRW))
    gml_polys = tree.findall(".//{*}Polygon")
    hrefs = [e for e in tree.iter() if e.get("{http://www.w3.org/1999/xlink}href")]
    assert len(gml_polys) == 1486 == len(hrefs) == len(nrw.facades)
    assert {p.get("{http://www.opengis.net/gml}id") for p in gml_polys} == {f.id for f in nrw.facades}
    assert {h.get("{http://www.w3.org/1999/xlink}href")[1:] for h in hrefs} == {f.id for f in nrw.facades}


def test_nrw_kinds_and_parts(nrw):
    assert nrw.n_buildings == 156 and nrw.n_building_parts == 24
    assert len(nrw.meta["parts"]) == 24
    # facade building_id is the Building or BuildingPart that owns it
    owners = {f.building_id for f in nrw.facades}
    assert set(nrw.meta["parts"]) <= owners
    assert nrw.crs.is_compound


def test_nrw_normals_outward_closed_shells(nrw):
    """Every NRW shell (Building or Part) is closed: with outward normals sum(A n) = 0 and volume > 0
    (divergence theorem); walls and closures vertical, grounds down. The file's ring orientation agrees."""
    by = defaultdict(list)
    for f in nrw.facades:
        by[f.building_id].append(f)
    for bid, fs in by.items():
        tot = sum(f.area_m2 for f in fs)
        s = sum(f.area_m2 * f.plane.n for f in fs)
        assert np.linalg.norm(s) < 1e-3 * tot, bid
        assert sum(f.area_m2 * f.plane.d for f in fs) / 3.0 > 0, bid
    for f in nrw.facades:
        if f.kind in ("wall", "closure"):
            assert abs(f.plane.n[2]) < 0.01
        if f.kind == "ground":
            assert f.plane.n[2] < -0.99
        assert ring_area_vector(f.polygon) @ f.plane.n > 0, f.id  # CityGML: CCW seen from outside


def test_nrw_closest_facade_brute_force(nrw, rng):
    """closest_facade vs brute force over all facades' triangles (float64 point-triangle distances)."""
    from georef_fg.objectspace.building import closest_point_on_triangles

    V, T, TF = nrw.mesh()
    lo, hi = nrw.bounds()[:3], nrw.bounds()[3:]
    P = rng.uniform(lo - 5, hi + 5, size=(60, 3))
    idx, cp, d = nrw.closest_facade(P)
    for k in range(len(P)):
        q = np.repeat(P[k:k + 1], len(T), axis=0)
        c = closest_point_on_triangles(q, V[T[:, 0]], V[T[:, 1]], V[T[:, 2]])
        dd = np.linalg.norm(q - c, axis=1)
        assert d[k] == pytest.approx(dd.min(), abs=1e-3)  # float32 scene picks the triangle, float64 refines
        assert dd[TF == idx[k]].min() == pytest.approx(dd.min(), abs=1e-3)
    # roof-only query never returns a wall
    idx_r, _, _ = nrw.closest_facade(P, kinds=("roof",))
    assert {nrw.facades[i].kind for i in idx_r} == {"roof"}


def test_nrw_areas_match_ground_footprints(nrw):
    """Closed shells with vertical walls: horizontal projection of the roofs = the ground area."""
    roof, ground = defaultdict(float), defaultdict(float)
    for f in nrw.facades:
        if f.kind == "roof":
            roof[f.building_id] += f.area_m2 * f.plane.n[2]
        elif f.kind == "ground":
            ground[f.building_id] += f.area_m2
    assert set(roof) == set(ground)
    for b in roof:
        assert roof[b] == pytest.approx(ground[b], rel=2e-3), b


def test_nrw_aoi_crop(data_dir, nrw):
    aoi = (327600.0, 5727250.0, 327800.0, 5727450.0)
    m = read_citygml(data_dir / NRW, aoi=aoi, frame=nrw.frame)
    assert 0 < m.n_buildings < nrw.n_buildings
    P = nrw.frame.to_project(np.vstack([f.polygon for f in m.facades]))
    # every kept building's bbox touches the AOI; buildings outside are gone
    by = defaultdict(list)
    for f in m.facades:
        by[f.building_id].append(nrw.frame.to_project(f.polygon))
    for rings in by.values():
        Q = np.vstack(rings)
        assert Q[:, 0].max() >= aoi[0] - 1e-6 and Q[:, 0].min() <= aoi[2] + 1e-6
        assert Q[:, 1].max() >= aoi[1] - 1e-6 and Q[:, 1].min() <= aoi[3] + 1e-6
    assert P[:, 0].min() > aoi[0] - 100 and P[:, 0].max() < aoi[2] + 100
    # count independently: top-level buildings of the full model whose bbox meets the AOI
    top = defaultdict(list)
    for f in nrw.facades:
        top[nrw.meta["parts"].get(f.building_id, f.building_id)].append(nrw.frame.to_project(f.polygon))
    expect = 0
    for rings in top.values():
        Q = np.vstack(rings)
        expect += bool(Q[:, 0].max() >= aoi[0] and Q[:, 0].min() <= aoi[2] and Q[:, 1].max() >= aoi[1]
                       and Q[:, 1].min() <= aoi[3])
    assert m.n_buildings == expect


def test_writer_round_trip(tmp_path, nrw):
    out = write_citygml(nrw, tmp_path / "rt.gml")
    m2 = read_citygml(out, frame=nrw.frame)
    assert m2.meta["version"] == "2.0" and m2.crs.equals(nrw.crs)
    assert (m2.n_buildings, m2.n_building_parts) == (156, 24)
    assert m2.meta["surfaces"] == nrw.meta["surfaces"]
    assert len(m2.facades) == len(nrw.facades)
    for f in nrw.facades:
        g = m2.facade(f.id)
        assert (g.kind, g.building_id) == (f.kind, f.building_id)
        np.testing.assert_allclose(np.sort(g.polygon, axis=0), np.sort(f.polygon, axis=0), atol=2e-4)
        np.testing.assert_allclose(g.plane.n, f.plane.n, atol=1e-4)
        # written rings follow the outward normal (right-hand rule)
        assert ring_area_vector(g.polygon) @ g.plane.n > 0


def test_lod3_file(data_dir):
    m = read_citygml(data_dir / LOD3)
    assert m.meta["version"] == "2.0"
    from georef_fg.crs import crs_short_name

    assert crs_short_name(m.crs) == "EPSG:32632"
    assert m.n_buildings == 1 and m.n_building_parts == 0
    # SOURCES.md: 62 WallSurface, 8 RoofSurface, 1 GroundSurface, 16 Window, 1 Door, 246 gml:Polygon;
    # also 92 OuterCeilingSurface + 12 OuterFloorSurface in the file -> "other" = 92 + 12 + 16 + 1
    assert m.meta["surfaces"] == {"wall": 62, "roof": 8, "ground": 1, "closure": 0, "other": 121}
    assert len(m.facades) == 246
    kinds = [f.kind for f in m.facades]
    assert kinds.count("roof") == 8 and kinds.count("ground") == 1
    # the 16 gml:interior rings (window holes) are kept as holes
    assert sum(len(f.holes) for f in m.facades) == 16
    tree = etree.parse(str(data_dir / LOD3))
    assert len(tree.findall(".//{*}interior")) == 16
    for f in m.facades:
        if f.holes:
            ext = abs(ring_area_vector(f.polygon) @ f.plane.n)
            assert f.area_m2 == pytest.approx(ext - sum(abs(ring_area_vector(h) @ f.plane.n) for h in f.holes))
    ground = [f for f in m.facades if f.kind == "ground"][0]
    assert ground.plane.n[2] < -0.99
    roofs = [f for f in m.facades if f.kind == "roof"]
    assert all(f.plane.n[2] > 0 for f in roofs)
