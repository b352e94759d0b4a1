"""CityGML reader rules on hand-made files: versions, parts, xlinks, duplicates, LoD choice, GML encodings."""
from __future__ import annotations

import numpy as np
import pytest

from georef_fg.crs import local_crs, make_local_frame
from georef_fg.errors import ModelFileError
from georef_fg.io.citygml import read_citygml, write_citygml
from georef_fg.objectspace.building import build_model, facade_from_rings

HEAD = """<?xml version="1.0" encoding="UTF-8"?>
<CityModel xmlns="http://www.opengis.net/citygml/{v}" xmlns:bldg="http://www.opengis.net/citygml/building/{v}"
  xmlns:gml="http://www.opengis.net/gml" xmlns:xlink="http://www.w3.org/1999/xlink">
<gml:boundedBy><gml:Envelope srsName="urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH"><gml:lowerCorner>0 0 0</gml:lowerCorner>
<gml:upperCorner>1 1 1</gml:upperCorner></gml:Envelope></gml:boundedBy>
"""
TAIL = "</CityModel>\n"
O = np.array([327000.0, 5727000.0, 20.0])


def pl(*xyz) -> str:
    P = np.asarray(xyz, float).reshape(-1, 3) + O
    P = np.vstack([P, P[:1]])
    return " ".join(repr(float(v)) for v in P.reshape(-1))


def poly(pid: str, ring: str, holes: tuple[str, ...] = ()) -> str:
    hs = "".join(f"<gml:interior><gml:LinearRing><gml:posList>{h}</gml:posList></gml:LinearRing></gml:interior>"
                 for h in holes)
    idattr = f' gml:id="{pid}"' if pid else ""
    return (f"<gml:Polygon{idattr}><gml:exterior><gml:LinearRing><gml:posList srsDimension=\"3\">{ring}"
            f"</gml:posList></gml:LinearRing></gml:exterior>{hs}</gml:Polygon>")


def surface(kind: str, sid: str, *polys: str, lod: int = 2) -> str:
    members = "".join(f"<gml:surfaceMember>{p}</gml:surfaceMember>" for p in polys)
    return (f"<bldg:boundedBy><bldg:{kind} gml:id=\"{sid}\"><bldg:lod{lod}MultiSurface><gml:MultiSurface>"
            f"{members}</gml:MultiSurface></bldg:lod{lod}MultiSurface></bldg:{kind}></bldg:boundedBy>")


BOX = {  # 10 x 6 x 4, CCW from outside
    "s": (0, 0, 0, 10, 0, 0, 10, 0, 4, 0, 0, 4), "e": (10, 0, 0, 10, 6, 0, 10, 6, 4, 10, 0, 4),
    "n": (10, 6, 0, 0, 6, 0, 0, 6, 4, 10, 6, 4), "w": (0, 6, 0, 0, 0, 0, 0, 0, 4, 0, 6, 4),
    "r": (0, 0, 4, 10, 0, 4, 10, 6, 4, 0, 6, 4), "g": (0, 0, 0, 0, 6, 0, 10, 6, 0, 10, 0, 0),
}
KIND = {"s": "WallSurface", "e": "WallSurface", "n": "WallSurface", "w": "WallSurface", "r": "RoofSurface",
        "g": "GroundSurface"}


def box_surfaces(prefix: str, dx: float = 0.0) -> str:
    out = []
    for k, c in BOX.items():
        c = np.asarray(c, float).reshape(-1, 3) + [dx, 0, 0]
        out.append(surface(KIND[k], f"{prefix}S{k}", poly(f"{prefix}P{k}", pl(*c.reshape(-1)))))
    return "".join(out)


def write(tmp_path, body: str, v: str = "1.0", name: str = "m.gml"):
    p = tmp_path / name
    p.write_text(HEAD.format(v=v) + body + TAIL, encoding="utf-8")
    return p


@pytest.mark.parametrize("v", ["1.0", "2.0"])
def test_versions_and_default_namespace(tmp_path, v):
    p = write(tmp_path, f"<cityObjectMember><bldg:Building gml:id='B'>{box_surfaces('a')}</bldg:Building>"
                        "</cityObjectMember>", v=v)
    m = read_citygml(p)
    assert m.meta["version"] == v and m.n_buildings == 1 and len(m.facades) == 6
    assert m.meta["surfaces"] == {"wall": 4, "roof": 1, "ground": 1, "closure": 0, "other": 0}
    # default frame: bbox centre rounded to 1 m, z = min height
    np.testing.assert_allclose(m.frame.origin, [327005.0, 5727003.0, 20.0])


def test_building_part_and_solid_copy_not_double_counted(tmp_path):
    """A part; the lod2Solid repeats the ground polygon inline (different id) -> dropped as a duplicate;
    a polygon only in the solid, referenced from a RoofSurface by xlink, takes the roof kind."""
    solid_poly = poly("solidonly", pl(0, 0, 4, 10, 0, 4, 10, 6, 4, 0, 6, 4))
    ground_copy = poly("groundcopy", pl(*BOX["g"]))
    body = "".join(surface(KIND[k], f"S{k}", poly(f"P{k}", pl(*c))) for k, c in BOX.items() if k != "r")
    roof_ref = ("<bldg:boundedBy><bldg:RoofSurface gml:id='Sr'><bldg:lod2MultiSurface><gml:MultiSurface>"
                "<gml:surfaceMember xlink:href='#solidonly'/></gml:MultiSurface></bldg:lod2MultiSurface>"
                "</bldg:RoofSurface></bldg:boundedBy>")
    solid = ("<bldg:lod2Solid><gml:Solid><gml:exterior><gml:CompositeSurface>"
             + "".join(f"<gml:surfaceMember xlink:href='#P{k}'/>" for k in "senw")
             + f"<gml:surfaceMember>{solid_poly}</gml:surfaceMember><gml:surfaceMember>{ground_copy}"
             "</gml:surfaceMember></gml:CompositeSurface></gml:exterior></gml:Solid></bldg:lod2Solid>")
    part = (f"<bldg:consistsOfBuildingPart><bldg:BuildingPart gml:id='BP'>{box_surfaces('q', dx=10)}"
            "</bldg:BuildingPart></bldg:consistsOfBuildingPart>")
    p = write(tmp_path, f"<cityObjectMember><bldg:Building gml:id='B'>{solid}{body}{roof_ref}{part}"
                        "</bldg:Building></cityObjectMember>")
    m = read_citygml(p)
    assert m.n_buildings == 1 and m.n_building_parts == 1 and m.meta["parts"] == {"BP": "B"}
    assert m.meta["duplicates_dropped"] == 1
    ids = {f.id for f in m.facades}
    assert "groundcopy" not in ids and m.facade("solidonly").kind == "roof"
    assert len(m.facades) == 12
    assert {f.building_id for f in m.facades} == {"B", "BP"}
    assert m.facade("solidonly").plane.n[2] == pytest.approx(1.0)


def test_highest_lod_and_explicit_lod(tmp_path):
    lod1 = ("<bldg:lod1Solid><gml:Solid><gml:exterior><gml:CompositeSurface>"
            + "".join(f"<gml:surfaceMember>{poly('L1' + k, pl(*c))}</gml:surfaceMember>" for k, c in BOX.items())
            + "</gml:CompositeSurface></gml:exterior></gml:Solid></bldg:lod1Solid>")
    p = write(tmp_path, f"<cityObjectMember><bldg:Building gml:id='B'>{lod1}{box_surfaces('a')}</bldg:Building>"
                        "</cityObjectMember>")
    m = read_citygml(p)
    assert len(m.facades) == 6 and all(not f.id.startswith("L1") for f in m.facades)
    m1 = read_citygml(p, lod=1)
    assert len(m1.facades) == 6 and all(f.id.startswith("L1") and f.kind == "other" for f in m1.facades)


def test_pos_and_coordinates_encodings_holes_and_missing_ids(tmp_path):
    P = np.asarray(BOX["s"], float).reshape(-1, 3) + O
    P = np.vstack([P, P[:1]])
    pos = "".join(f"<gml:pos>{x} {y} {z}</gml:pos>" for x, y, z in P)
    coords = " ".join(f"{x},{y},{z}" for x, y, z in P)
    hole = pl(2, 0, 1, 2, 0, 3, 4, 0, 3, 4, 0, 1)
    body = (surface("WallSurface", "A", f"<gml:Polygon><gml:exterior><gml:LinearRing>{pos}</gml:LinearRing>"
                    "</gml:exterior></gml:Polygon>")
            + surface("WallSurface", "Bw", f"<gml:Polygon gml:id='c'><gml:outerBoundaryIs><gml:LinearRing>"
                      f"<gml:coordinates>{coords}</gml:coordinates></gml:LinearRing></gml:outerBoundaryIs>"
                      "</gml:Polygon>")
            + surface("WallSurface", "C", poly("h", pl(*BOX["s"]), holes=(hole,))))
    p = write(tmp_path, f"<cityObjectMember><bldg:Building gml:id='B'>{body}</bldg:Building></cityObjectMember>")
    m = read_citygml(p)
    assert len(m.facades) == 3
    assert m.facades[0].id == "A_poly0"            # no gml:id -> surface id + index
    np.testing.assert_allclose(m.facades[0].polygon, m.facade("c").polygon)
    assert m.facade("h").area_m2 == pytest.approx(m.facade("c").area_m2 - 4.0, rel=1e-4)


def test_planarity_tolerance_and_degenerate_skip(tmp_path):
    warped = poly("warp", pl(0, 0, 0, 10, 0, 0, 10, 0.3, 4, 0, 0, 4))   # 0.3 m out of plane -> residual ~0.075
    p = write(tmp_path, "<cityObjectMember><bldg:Building gml:id='B'>"
                        + surface("WallSurface", "W", warped) + "</bldg:Building></cityObjectMember>")
    assert len(read_citygml(p).facades) == 1
    m = read_citygml(p, planarity_tol_m=0.01)
    assert len(m.facades) == 0 and m.meta["skipped_nonplanar"] == 1


def test_aoi_and_non_building_members_cleared(tmp_path):
    body = "".join(f"<cityObjectMember><bldg:Building gml:id='B{i}'>{box_surfaces(f'b{i}', dx=30.0 * i)}"
                   "</bldg:Building></cityObjectMember>" for i in range(5))
    body += "<cityObjectMember><Other gml:id='x'/></cityObjectMember>"
    p = write(tmp_path, body)
    m = read_citygml(p, aoi=(O[0] + 55, O[1] - 1, O[0] + 95, O[1] + 1))
    assert m.n_buildings == 2 and {f.building_id for f in m.facades} == {"B2", "B3"}


def test_write_local_frame_model(tmp_path, rng):
    """The simulator's use: a procedural model in a LOCAL frame written and read back."""
    frame = make_local_frame(local_crs(), [0.0, 0.0, 0.0])
    fs = []
    for k, c in BOX.items():
        ring = np.asarray(c, float).reshape(-1, 3)
        if rng.random() < 0.5:
            ring = ring[::-1]
        fs.append(facade_from_rings(f"f_{k}", {"W": "wall", "R": "roof", "G": "ground"}[KIND[k][0]], "sim1", ring))
    model = build_model(fs, frame=frame, n_buildings=1)
    out = write_citygml(model, tmp_path / "sim.gml")
    back = read_citygml(out)
    assert back.frame is not None and back.n_buildings == 1
    assert back.meta["surfaces"] == {"wall": 4, "roof": 1, "ground": 1, "closure": 0, "other": 0}
    for f in model.facades:
        g = back.facade(f.id)
        np.testing.assert_allclose(g.plane.n, f.plane.n, atol=1e-9)
        np.testing.assert_allclose(np.sort(g.polygon + back.frame.origin, axis=0),
                                   np.sort(f.polygon, axis=0), atol=1e-4)


def test_writer_needs_no_frame_but_a_crs(tmp_path, rng):
    fs = [facade_from_rings("a", "wall", "b", [(0, 0, 0), (1, 0, 0), (1, 0, 1)])]
    model = build_model(fs, crs=None)
    out = write_citygml(model, tmp_path / "x.gml")  # no frame, no CRS -> LOCAL
    assert "LOCAL" in out.read_text()
    with pytest.raises(ModelFileError):
        read_citygml(tmp_path / "missing.gml")
