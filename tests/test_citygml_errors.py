"""Bad building-model files: each one through the CLI in a subprocess -> exit 1, one line `error: <file>: ...`.

Small bad files are made in tmp_path from a valid one-building template, so every test changes one thing.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyproj
import pytest

from georef_fg.errors import CRSMismatchError, ModelFileError
from georef_fg.io.building_model import read_building_model

CLI = Path(sys.executable).with_name("georef-fg")

# a 10 x 6 x 4 m box, CityGML 2.0, rings counter-clockwise from outside, lod2Solid of xlinks
_RINGS = {
    "w1": "0 0 0 10 0 0 10 0 4 0 0 4 0 0 0",
    "w2": "10 0 0 10 6 0 10 6 4 10 0 4 10 0 0",
    "w3": "10 6 0 0 6 0 0 6 4 10 6 4 10 6 0",
    "w4": "0 6 0 0 0 0 0 0 4 0 6 4 0 6 0",
    "r1": "0 0 4 10 0 4 10 6 4 0 6 4 0 0 4",
    "g1": "0 0 0 0 6 0 10 6 0 10 0 0 0 0 0",
}
_KIND = {"w": "WallSurface", "r": "RoofSurface", "g": "GroundSurface"}


def citygml_text(srs: str | None = "EPSG:25832+7837", rings: dict[str, str] | None = None,
                 solid_refs: list[str] | None = None, offset=(327000.0, 5727000.0, 20.0), version="2.0") -> str:
    rings = dict(_RINGS if rings is None else rings)
    ox, oy, oz = offset

    def shift(pl: str) -> str:
        v = pl.split()
        out = []
        for i, t in enumerate(v):
            try:
                x = float(t) + (ox, oy, oz)[i % 3]
                out.append(repr(x))
            except ValueError:
                out.append(t)
        return " ".join(out)

    surfaces = []
    for pid, pl in rings.items():
        surfaces.append(f"""
      <bldg:boundedBy><bldg:{_KIND[pid[0]]} gml:id="S_{pid}"><bldg:lod2MultiSurface><gml:MultiSurface>
        <gml:surfaceMember><gml:Polygon gml:id="{pid}"><gml:exterior><gml:LinearRing>
          <gml:posList srsDimension="3">{shift(pl)}</gml:posList>
        </gml:LinearRing></gml:exterior></gml:Polygon></gml:surfaceMember>
      </gml:MultiSurface></bldg:lod2MultiSurface></bldg:{_KIND[pid[0]]}></bldg:boundedBy>""")
    refs = list(rings) if solid_refs is None else solid_refs
    solid = "".join(f'<gml:surfaceMember xlink:href="#{r}"/>' for r in refs)
    env = "" if srs is None else (f'<gml:boundedBy><gml:Envelope srsName="{srs}"><gml:lowerCorner>0 0 0'
                                  f'</gml:lowerCorner><gml:upperCorner>1 1 1</gml:upperCorner></gml:Envelope>'
                                  f'</gml:boundedBy>')
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<core:CityModel xmlns:core="http://www.opengis.net/citygml/{version}"
  xmlns:bldg="http://www.opengis.net/citygml/building/{version}" xmlns:gml="http://www.opengis.net/gml"
  xmlns:xlink="http://www.w3.org/1999/xlink">
  {env}
  <core:cityObjectMember>
    <bldg:Building gml:id="B1">
      <bldg:lod2Solid><gml:Solid><gml:exterior><gml:CompositeSurface>{solid}</gml:CompositeSurface>
      </gml:exterior></gml:Solid></bldg:lod2Solid>{''.join(surfaces)}
    </bldg:Building>
  </core:cityObjectMember>
</core:CityModel>
"""


def utm_scale(x: float, y: float) -> float:
    """Point scale factor k of EPSG:25832 at (x, y) (independent of our frame code)."""
    lon, lat = pyproj.Transformer.from_crs("EPSG:25832", "EPSG:4258", always_xy=True).transform(x, y)
    return float(pyproj.Proj("EPSG:25832").get_factors(lon, lat).meridional_scale)


def run_cli(path: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(CLI), "inspect", str(path), "--json", *extra], capture_output=True, text=True,
                          timeout=120)


def assert_one_line_error(res: subprocess.CompletedProcess, path: Path, *words: str) -> None:
    assert res.returncode == 1, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"error: {path}: "), lines[0]
    assert "Traceback" not in res.stderr
    for w in words:
        assert w.lower() in lines[0].lower(), lines[0]
    assert res.stdout == ""


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_template_is_valid(tmp_path):
    p = write(tmp_path, "ok.gml", citygml_text())
    res = run_cli(p)
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["buildings"] == 1 and info["surfaces"]["wall"] == 4 and info["polygons"]["roof"] == 1
    # areas are true areas in the local ENU frame: grid lengths / k (UTM point scale factor, ~30 ppm here)
    k = utm_scale(327005.0, 5727003.0)
    assert info["area_m2"]["wall"] == pytest.approx(2 * (40 + 24) / k, abs=2e-3)
    assert info["area_m2"]["roof"] == pytest.approx(60 / k**2, abs=2e-3)
    assert abs(60 / k**2 - 60) > 2e-3  # the scale factor matters at this tolerance
    assert info["crs"] == "EPSG:25832+7837"
    assert info["bounds"] == pytest.approx([327000, 5727000, 20, 327010, 5727006, 24], abs=1e-6)


@pytest.mark.parametrize("name, text, words", [
    ("empty.gml", "", ("XML",)),
    ("blank.gml", "   \n\n", ("XML",)),
    ("truncated.gml", citygml_text()[:1500], ("truncated",)),
    ("html.gml", "<html><body>not a city model</body></html>", ("not a CityGML",)),
    ("garbage.gml", "\x00\x01binary", ("not a CityGML",)),
])
def test_unreadable_xml(tmp_path, name, text, words):
    p = write(tmp_path, name, text)
    assert_one_line_error(run_cli(p), p, *words)


def test_no_srsname_needs_crs(tmp_path):
    p = write(tmp_path, "nosrs.gml", citygml_text(srs=None))
    assert_one_line_error(run_cli(p), p, "srsName", "--crs")
    res = run_cli(p, "--crs", "EPSG:25832+7837")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["crs"] == "EPSG:25832+7837"


def test_unknown_crs_name(tmp_path):
    p = write(tmp_path, "badcrs.gml", citygml_text(srs="urn:adv:crs:ETRS89_UTM99*DE_NOWHERE"))
    assert_one_line_error(run_cli(p), p, "unknown CRS")
    with pytest.raises(CRSMismatchError):
        read_building_model(p)


def test_crs_conflict_with_file(tmp_path):
    p = write(tmp_path, "ok.gml", citygml_text())
    res = run_cli(p, "--crs", "EPSG:3857")
    assert res.returncode == 1 and "mismatch" in res.stderr.lower() and len(res.stderr.strip().splitlines()) == 1


def test_degenerate_polygon(tmp_path):
    rings = dict(_RINGS, w5="0 0 0 5 0 0 0 0 0 5 0 0 0 0 0")  # two distinct vertices
    p = write(tmp_path, "degenerate.gml", citygml_text(rings=rings))
    assert_one_line_error(run_cli(p), p, "fewer than three distinct vertices", "w5")
    m = read_building_model(p, on_degenerate="skip")
    assert len(m.facades) == 6 and m.meta["skipped_degenerate"] == 1


def test_nonplanar_polygon_is_warned_and_skipped(tmp_path):
    rings = dict(_RINGS, w5="0 0 0 10 0 0 10 0 4 5 3 4 0 0 4 0 0 0")  # one vertex 3 m off the wall plane
    p = write(tmp_path, "nonplanar.gml", citygml_text(rings=rings))
    res = run_cli(p)
    assert res.returncode == 0, res.stderr
    assert "1 polygon(s) far from planar" in res.stderr and "Traceback" not in res.stderr
    info = json.loads(res.stdout)
    assert info["polygons"]["wall"] == 4 and info["max_planarity_residual_m"] < 1e-6


@pytest.mark.parametrize("bad", ["NaN", "inf", "-Infinity"])
def test_non_finite_coordinates(tmp_path, bad):
    rings = dict(_RINGS, r1=f"0 0 4 10 0 4 10 6 {bad} 0 6 4 0 0 4")
    p = write(tmp_path, "nan.gml", citygml_text(rings=rings))
    assert_one_line_error(run_cli(p), p, "NaN or infinite")


def test_bad_number(tmp_path):
    p = write(tmp_path, "num.gml", citygml_text().replace("10.0 5727000.0 24.0", "10.0 5727000.0 24.0x", 1))
    assert_one_line_error(run_cli(p), p, "bad coordinate")


def test_broken_xlink(tmp_path):
    p = write(tmp_path, "xlink.gml", citygml_text(solid_refs=list(_RINGS) + ["missing_polygon"]))
    assert_one_line_error(run_cli(p), p, "broken xlink", "#missing_polygon")


def test_duplicate_gml_id(tmp_path):
    text = citygml_text().replace('gml:id="w2"', 'gml:id="w1"')
    p = write(tmp_path, "dup.gml", text)
    assert_one_line_error(run_cli(p), p, "duplicate gml:id", "w1")


def test_2d_coordinates(tmp_path):
    text = citygml_text().replace('<gml:posList srsDimension="3">', '<gml:posList srsDimension="2">', 1)
    p = write(tmp_path, "flat.gml", text)
    assert_one_line_error(run_cli(p), p, "2D")


def test_missing_file_and_unknown_type(tmp_path):
    p = tmp_path / "nope.gml"
    res = run_cli(p)
    assert res.returncode == 1 and res.stderr.startswith(f"error: {p}: ")
    with pytest.raises(ModelFileError):
        read_building_model(p)


# ---- CityJSON -------------------------------------------------------------------------------------------------
def cityjson_doc(**over) -> dict:
    doc = {
        "type": "CityJSON", "version": "2.0",
        "transform": {"scale": [0.001, 0.001, 0.001], "translate": [327000.0, 5727000.0, 20.0]},
        "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/25832"},
        "vertices": [[0, 0, 0], [10000, 0, 0], [10000, 6000, 0], [0, 6000, 0],
                     [0, 0, 4000], [10000, 0, 4000], [10000, 6000, 4000], [0, 6000, 4000]],
        "CityObjects": {"B1": {"type": "Building", "geometry": [{
            "type": "Solid", "lod": "2.2",
            "boundaries": [[[[0, 3, 2, 1]], [[4, 5, 6, 7]], [[0, 1, 5, 4]], [[1, 2, 6, 5]], [[2, 3, 7, 6]],
                            [[3, 0, 4, 7]]]],
            "semantics": {"surfaces": [{"type": "GroundSurface"}, {"type": "RoofSurface"},
                                       {"type": "WallSurface"}], "values": [[0, 1, 2, 2, 2, 2]]}}]}},
    }
    doc.update(over)
    return doc


def test_cityjson_template_valid(tmp_path):
    p = write(tmp_path, "ok.city.json", json.dumps(cityjson_doc()))
    res = run_cli(p)
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["format"] == "CityJSON" and info["version"] == "2.0" and info["crs"] == "EPSG:25832"
    assert info["surfaces"] == {"wall": 1, "roof": 1, "ground": 1, "closure": 0, "other": 0}
    assert info["polygons"]["wall"] == 4
    assert info["area_m2"]["roof"] == pytest.approx(60.0 / utm_scale(327005.0, 5727003.0) ** 2, abs=1e-3)


def test_cityjson_vertex_index_out_of_range(tmp_path):
    d = cityjson_doc()
    d["CityObjects"]["B1"]["geometry"][0]["boundaries"][0][1] = [[4, 5, 6, 8]]
    p = write(tmp_path, "idx.city.json", json.dumps(d))
    assert_one_line_error(run_cli(p), p, "vertex index 8 out of range")


def test_cityjson_not_cityjson_truncated_nocrs_nan(tmp_path):
    p = write(tmp_path, "geo.json", json.dumps({"type": "FeatureCollection", "features": []}))
    assert_one_line_error(run_cli(p), p, "not a CityJSON")
    p = write(tmp_path, "trunc.city.json", json.dumps(cityjson_doc())[:200])
    assert_one_line_error(run_cli(p), p, "truncated")
    d = cityjson_doc()
    del d["metadata"]
    p = write(tmp_path, "nocrs.city.json", json.dumps(d))
    assert_one_line_error(run_cli(p), p, "referenceSystem", "--crs")
    d = cityjson_doc()
    d["vertices"][2] = [float("nan"), 0, 0]
    p = write(tmp_path, "nan.city.json", json.dumps(d))  # json.dumps writes NaN, which Python's json reads
    assert_one_line_error(run_cli(p), p, "NaN or infinite")


def test_cityjson_malformed_semantics(tmp_path):
    d = cityjson_doc()
    d["CityObjects"]["B1"]["geometry"][0]["semantics"]["values"] = [[0, 1]]   # fewer values than surfaces
    p = write(tmp_path, "sem.city.json", json.dumps(d))
    assert_one_line_error(run_cli(p), p, "malformed geometry")
    d = cityjson_doc()
    d["CityObjects"]["B1"]["geometry"][0]["semantics"]["values"] = [[0, 1, 7, 2, 2, 2]]
    p = write(tmp_path, "sem2.city.json", json.dumps(d))
    assert_one_line_error(run_cli(p), p, "semantics index 7 out of range")


# ---- absurd coordinates (fuzzing found them in CityJSON; the CityGML reader had the same gap) -----------------
@pytest.mark.parametrize("ring, words", [
    # a finite but absurd value: was accepted (the polygon dropped as non-planar, or the frame moved to 5e307)
    ("0 0 4 10 0 4 10 6 1e308 0 6 4 0 0 4", ("polygon r1 of building B1", "implausible coordinate z")),
    ("0 0 4 1e308 0 4 10 6 4 0 6 4 0 0 4", ("polygon r1", "implausible coordinate x")),
    ("0 0 4 10 0 4 10 -1.7e308 4 0 6 4 0 0 4", ("polygon r1", "implausible coordinate y")),
    # |z| < 1e8 but 5e7 m above the rest of the model: a corrupt far-off vertex
    ("0 0 4 10 0 4 10 6 5e7 0 6 4 0 0 4", ("spans", "far-off vertex z", "polygon r1")),
])
def test_absurd_coordinates(tmp_path, ring, words):
    p = write(tmp_path, "far.gml", citygml_text(rings=dict(_RINGS, r1=ring)))
    assert_one_line_error(run_cli(p), p, *words)
    with pytest.raises(ModelFileError) as e:
        read_building_model(p)
    assert e.value.source == str(p)


def test_absurd_coordinate_in_hole_and_pos(tmp_path):
    """The check covers interior rings and gml:pos lists, not only the exterior posList."""
    text = citygml_text().replace(
        '</gml:LinearRing></gml:exterior></gml:Polygon>',
        '</gml:LinearRing></gml:exterior><gml:interior><gml:LinearRing><gml:pos>2 0 1</gml:pos>'
        '<gml:pos>3 0 1</gml:pos><gml:pos>3 0 -3e9</gml:pos><gml:pos>2 0 1</gml:pos></gml:LinearRing>'
        '</gml:interior></gml:Polygon>', 1)
    p = write(tmp_path, "hole.gml", text)
    assert_one_line_error(run_cli(p), p, "polygon w1", "implausible coordinate z = -3e+09")


def test_default_frame_rejects_bad_bbox():
    """default_frame (shared by both readers): no OverflowError/inf origin for huge or non-finite bboxes."""
    from georef_fg.io.citygml import default_frame

    for lo, hi in [([-1.7e308] * 3, [1.7e308] * 3), ([0, 0, np.nan], [1, 1, 1]), ([0, 0, 0], [np.inf, 1, 1])]:
        with pytest.raises(ModelFileError) as e:
            default_frame("EPSG:25832", np.array(lo), np.array(hi), source="m.gml")
        assert e.value.source == "m.gml"
    f = default_frame("EPSG:25832", np.array([327000.2, 5727000.0, 20.4]), np.array([327010.0, 5727006.0, 24.0]))
    np.testing.assert_allclose(f.origin, [327005.0, 5727003.0, 20.0])


def test_frame_far_from_model(tmp_path):
    """A given frame more than 1e7 m from the model (wrong frame) is an error, not 10 000 km local coordinates."""
    from georef_fg.crs import make_local_frame

    p = write(tmp_path, "ok.gml", citygml_text())
    near = make_local_frame("EPSG:25832+7837", [327000.0, 5727000.0, 0.0])
    assert len(read_building_model(p, frame=near).facades) == 6
    far = make_local_frame("EPSG:25832+7837", [327000.0, 5727000.0, 2.0e7])
    with pytest.raises(ModelFileError, match="from the frame origin") as e:
        read_building_model(p, frame=far)
    assert e.value.source == str(p)
