"""The real CityJSON files (Zurich 1.1, 3D BAG 2.0 multi-LoD, Den Haag 1.1) and CityJSON features."""
from __future__ import annotations

import json
from collections import Counter, defaultdict

import numpy as np
import pyproj
import pytest

from georef_fg.io.building_model import read_building_model, sniff_model_format
from georef_fg.io.cityjson import crs_from_reference_system, read_cityjson
from georef_fg.io.model_stats import describe_building_model
from georef_fg.objectspace.building import ring_area_vector

ZURICH = "cityjson/zurich_subset_lod2.city.json"
BAG = "cityjson/3dbag_denbosch_multi_lod.city.json"
DENHAAG = "cityjson/denhaag_DH_01_subs.city.json"


def _semantic_counts(doc, lod_pick):
    """Independent count of semantic surface objects of the chosen geometries, straight from the JSON."""
    c = Counter()
    for o in doc["CityObjects"].values():
        for g in o.get("geometry", []):
            if lod_pick(str(g.get("lod"))):
                for s in (g.get("semantics") or {}).get("surfaces", []):
                    c[s["type"]] += 1
    return c


@pytest.fixture(scope="module")
def zurich(data_dir):
    return read_cityjson(data_dir / ZURICH)


@pytest.mark.data
def test_zurich(data_dir, zurich):
    from georef_fg.io.model_stats import model_statistics

    info = model_statistics(zurich)
    assert info["format"] == "CityJSON" and info["version"] == "1.1" and info["crs"] == "EPSG:2056"
    assert info["buildings"] == 49 and info["building_parts"] == 161
    assert info["surfaces"] == {"wall": 1340, "roof": 644, "ground": 54, "closure": 0, "other": 0}
    # heights 395.8-620.9 m (SOURCES.md)
    assert info["bounds"][2] == pytest.approx(395.8, abs=0.05) and info["bounds"][5] == pytest.approx(620.9, abs=0.05)
    doc = json.loads((data_dir / ZURICH).read_text())
    assert len(doc["vertices"]) == 3670
    # polygons: one per MultiSurface surface; vertex coordinates = integer * scale + translate
    n_surf = sum(len(g["boundaries"]) for o in doc["CityObjects"].values() for g in o.get("geometry", []))
    assert sum(info["polygons"].values()) == n_surf
    X = np.asarray(doc["vertices"], float) * doc["transform"]["scale"] + doc["transform"]["translate"]
    used = sorted({i for o in doc["CityObjects"].values() for g in o.get("geometry", [])
                   for s in g["boundaries"] for r in s for i in r})
    np.testing.assert_allclose(info["bounds"][:3], X[used].min(axis=0), atol=1e-3)
    np.testing.assert_allclose(info["bounds"][3:], X[used].max(axis=0), atol=1e-3)


@pytest.mark.data
def test_zurich_orientation_and_parts(data_dir, zurich):
    m = zurich
    # CityJSON rings are counter-clockwise seen from outside; the outward test agrees for every polygon
    assert all(ring_area_vector(f.polygon) @ f.plane.n > 0 for f in m.facades)
    assert all(f.plane.n[2] > 0 for f in m.facades if f.kind == "roof")
    # all geometry lives in BuildingParts, whose parent Buildings exist
    doc = json.loads((data_dir / ZURICH).read_text())
    assert {f.building_id for f in m.facades} <= {k for k, o in doc["CityObjects"].items()
                                                  if o["type"] == "BuildingPart"}
    assert set(m.meta["parts"].values()) <= {k for k, o in doc["CityObjects"].items() if o["type"] == "Building"}


@pytest.mark.data
def test_3dbag_multi_lod(data_dir):
    doc = json.loads((data_dir / BAG).read_text())
    with pytest.raises(Exception, match="referenceSystem"):
        read_cityjson(data_dir / BAG)
    m = read_cityjson(data_dir / BAG, crs="EPSG:7415")
    assert m.meta["version"] == "2.0" and m.meta["lods"] == ["2.2"]   # highest <= 2.x by default
    assert m.n_buildings == 10 and m.n_building_parts == 0
    assert m.meta["surfaces"] == {"wall": 15, "roof": 10, "ground": 10, "closure": 0, "other": 0}
    c = _semantic_counts(doc, lambda lod: lod == "2.2")
    assert (c["WallSurface"], c["RoofSurface"], c["GroundSurface"]) == (15, 10, 10)
    n22 = sum(len(sh) for o in doc["CityObjects"].values() for g in o["geometry"] if g["lod"] == "2.2"
              for sh in g["boundaries"])
    assert len(m.facades) == n22
    # closed Solids: sum(A n) = 0 and positive volume per building
    by = defaultdict(list)
    for f in m.facades:
        by[f.building_id].append(f)
    for fs in by.values():
        tot = sum(f.area_m2 for f in fs)
        assert np.linalg.norm(sum(f.area_m2 * f.plane.n for f in fs)) < 1e-6 * tot
        assert sum(f.area_m2 * f.plane.d for f in fs) > 0
    # an explicit LoD; "1" picks the highest 1.x (1.3)
    m12 = read_cityjson(data_dir / BAG, crs="EPSG:7415", lod="1.2")
    assert m12.meta["lods"] == ["1.2"] and m12.meta["surfaces"]["wall"] == 0
    assert {f.kind for f in m12.facades} == {"other"}  # no semantics at lod 1.2
    n12 = sum(len(sh) for o in doc["CityObjects"].values() for g in o["geometry"] if g["lod"] == "1.2"
              for sh in g["boundaries"])
    assert len(m12.facades) == n12
    assert read_cityjson(data_dir / BAG, crs="EPSG:7415", lod=1).meta["lods"] == ["1.3"]


@pytest.mark.data
def test_denhaag(data_dir):
    info = describe_building_model(data_dir / DENHAAG, crs="EPSG:7415")
    assert info["version"] == "1.1" and info["crs"] == "EPSG:28992+5709"
    assert info["buildings"] == 4 and info["building_parts"] == 8
    assert info["surfaces"] == {"wall": 48, "roof": 13, "ground": 9, "closure": 0, "other": 0}
    assert info["polygons"] == {"wall": 48, "roof": 13, "ground": 9, "closure": 0, "other": 0}
    m = read_building_model(data_dir / DENHAAG, crs="EPSG:28992+5709")
    by = defaultdict(list)
    for f in m.facades:
        by[f.building_id].append(f)
    for fs in by.values():
        tot = sum(f.area_m2 for f in fs)
        assert np.linalg.norm(sum(f.area_m2 * f.plane.n for f in fs)) < 1e-3 * tot


def test_sniff_and_reference_system(tmp_path):
    assert crs_from_reference_system("https://www.opengis.net/def/crs/EPSG/0/2056") == "EPSG:2056"
    assert crs_from_reference_system("urn:ogc:def:crs:EPSG::7415") == "EPSG:7415"
    assert crs_from_reference_system(None) is None
    p = tmp_path / "x.json"
    p.write_text('  {"type": "CityJSON"}')
    assert sniff_model_format(p) == "cityjson"
    p.write_text('\n<?xml version="1.0"?><a/>')
    assert sniff_model_format(p) == "citygml"


def test_cityjson_multisolid_parts_holes_seq(tmp_path):
    """Hand-made CityJSON 1.0: MultiSolid + BuildingPart (1.0 'parent'), a hole, no transform; and the same
    content as CityJSONSeq."""
    V0 = [[0, 0, 0], [10, 0, 0], [10, 6, 0], [0, 6, 0], [0, 0, 4], [10, 0, 4], [10, 6, 4], [0, 6, 4],
          [2, 0, 1], [4, 0, 1], [4, 0, 3], [2, 0, 3]]
    V = [[x + 327000.0, y + 5727000.0, z + 20.0] for x, y, z in V0]
    box = [[[0, 3, 2, 1]], [[4, 5, 6, 7]], [[0, 1, 5, 4], [8, 11, 10, 9]], [[1, 2, 6, 5]], [[2, 3, 7, 6]],
           [[3, 0, 4, 7]]]
    doc = {"type": "CityJSON", "version": "1.0", "metadata": {"referenceSystem": "urn:ogc:def:crs:EPSG::25832"},
           "vertices": V, "CityObjects": {
               "B": {"type": "Building", "children": ["P"], "geometry": []},
               "P": {"type": "BuildingPart", "parent": "B", "geometry": [{
                   "type": "MultiSolid", "lod": 2, "boundaries": [[box]],
                   "semantics": {"surfaces": [{"type": "GroundSurface"}, {"type": "RoofSurface"},
                                              {"type": "WallSurface"}, {"type": "Door"}],
                                 "values": [[[0, 1, 2, 2, 2, 2]]]}}]}}}
    p = tmp_path / "ms.city.json"
    p.write_text(json.dumps(doc))
    m = read_building_model(p)
    assert m.n_buildings == 1 and m.n_building_parts == 1 and m.meta["parts"] == {"P": "B"}
    assert m.meta["surfaces"] == {"wall": 1, "roof": 1, "ground": 1, "closure": 0, "other": 1}
    holed = [f for f in m.facades if f.holes]
    # a vertical wall: grid length / k (UTM point scale, pyproj) times the height; horizontal lengths in the
    # ENU frame grow by (1 + h/R) at height h (~22 m here) over the ellipsoid the grid is defined on
    lon, lat = pyproj.Transformer.from_crs("EPSG:25832", "EPSG:4258", always_xy=True).transform(327005.0, 5727000.0)
    k = pyproj.Proj("EPSG:25832").get_factors(lon, lat).meridional_scale
    assert len(holed) == 1 and holed[0].area_m2 == pytest.approx((40.0 - 4.0) / k * (1 + 22.0 / 6.371e6), rel=1e-6)
    # CityJSONSeq: header + one feature with its own vertices
    head = {k: v for k, v in doc.items() if k not in ("CityObjects", "vertices")}
    feat = {"type": "CityJSONFeature", "id": "B", "CityObjects": doc["CityObjects"], "vertices": V}
    q = tmp_path / "ms.city.jsonl"
    q.write_text(json.dumps(head) + "\n" + json.dumps(feat) + "\n")
    m2 = read_building_model(q)
    assert [f.id for f in m2.facades] == [f.id for f in m.facades]
