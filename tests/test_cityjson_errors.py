"""Malformed CityJSON values (wrong JSON types, absurd coordinates) through the CLI in a subprocess:
exit 1, one line `error: <file>: ...`, no traceback. Each file changes one member of the valid template of
tests/test_citygml_errors.py (a 10 x 6 x 4 m box in EPSG:25832, scale 1 mm)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from georef_fg.errors import ModelFileError
from georef_fg.io.cityjson import read_cityjson
from test_citygml_errors import assert_one_line_error, cityjson_doc, run_cli, write


def _with(path: tuple, value):
    """Template with doc[path[0]][path[1]]... = value (a missing last key is created)."""
    d = cityjson_doc()
    node = d
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return d


B1 = ("CityObjects", "B1")


@pytest.mark.parametrize("name, doc, words", [
    # absurd but finite coordinates: 1e308 vertex (x scale 1e-3 = 1e305 m), 1e14 mm = 1e11 m
    ("v1e308", _with(("vertices", 2), [1e308, 0, 0]), ("vertex 2", "implausible coordinate x = 1e+305")),
    ("v1e14", _with(("vertices", 6), [0, 10**14, 0]), ("vertex 6", "implausible coordinate y")),
    # within 1e8 m, but 5e7 m from the other vertices: a corrupt far-off vertex
    ("vfar", _with(("vertices", 7), [0, 0, 5 * 10**10]), ("far-off vertex 7", "z = 5e+07")),
    ("translate-far", _with(("transform", "translate"), [1e308, 5727000.0, 20.0]), ("implausible coordinate",)),
    ("translate-scalar", _with(("transform", "translate"), 1e308), ("transform.translate", "3 finite numbers")),
    ("translate-huge-int", _with(("transform", "translate"), [10**400, 0, 0]), ("transform.translate",)),
    ("translate-str", _with(("transform", "translate"), ["327000", 5727000.0, 20.0]), ("transform.translate",)),
    ("scale-short", _with(("transform", "scale"), [0.001, 0.001]), ("transform.scale",)),
    ("scale-zero", _with(("transform", "scale"), [0.001, 0.0, 0.001]), ("transform.scale", "zero")),
    ("scale-overflow", _with(("transform", "scale"), [1e305, 1e305, 1e305]), ("NaN or infinite", "vertex 1")),
    ("transform-list", _with(("transform",), [[0.001] * 3, [0.0] * 3]), ("'transform' must be an object",)),
    ("vertices-object", _with(("vertices",), {"0": [0, 0, 0]}), ("'vertices' must be an array",)),
    ("vertices-width", _with(("vertices", 3), [0, 6000, 0, 1]), ("bad 'vertices'", "vertex 3")),
    ("vertices-str", _with(("vertices", 3), ["0", "6000", "0"]), ("bad 'vertices'", "vertex 3")),
    ("vertices-null", _with(("vertices", 3), [0, None, 0]), ("bad 'vertices'", "vertex 3")),
    ("vertices-huge-int", _with(("vertices", 3), [0, 10**30, 0]), ("vertex 3", "integer too large")),
    ("type-list", _with(B1 + ("type",), ["Building"]), ("'B1'", "'type'", "must be a string")),
    ("type-missing", {**cityjson_doc(), "CityObjects": {"B1": {"geometry": []}}}, ("'B1'", "no 'type'")),
    ("parents-int", _with(B1 + ("parents",), -1), ("'B1'", "'parents'")),
    ("parents-object", _with(B1 + ("parents",), {"type": "Building"}), ("'B1'", "'parents'")),
    ("parents-ints", _with(B1 + ("parents",), [0]), ("'B1'", "'parents'")),
    ("geometry-object", _with(B1 + ("geometry",), {"type": "Solid"}), ("'B1'", "'geometry' must be an array")),
    ("geometry-items", _with(B1 + ("geometry",), ["Solid"]), ("'B1'", "'geometry' must be an array")),
    ("refsys-list", _with(("metadata", "referenceSystem"), ["EPSG:25832"]), ("metadata.referenceSystem",)),
])
def test_cityjson_malformed_member(tmp_path, name, doc, words):
    p = write(tmp_path, f"{name}.city.json", json.dumps(doc))
    assert_one_line_error(run_cli(p), p, *words)
    with pytest.raises(ModelFileError) as e:
        read_cityjson(p)
    assert e.value.source == str(p)


def test_cityjson_building_part_with_parents_is_read(tmp_path):
    """The checks accept valid `parents` (a list of ids) and a null geometry."""
    d = cityjson_doc()
    part = dict(d["CityObjects"]["B1"], type="BuildingPart", parents=["B1"])
    d["CityObjects"] = {"B1": {"type": "Building", "children": ["P1"], "geometry": None}, "P1": part}
    p = write(tmp_path, "parts.city.json", json.dumps(d))
    m = read_cityjson(p)
    assert (m.n_buildings, m.n_building_parts) == (1, 1)
    assert m.meta["parts"] == {"P1": "B1"} and len(m.facades) == 6
    # the default frame: bbox centre (327005, 5727003) rounded, z = min height 20; local coords within 5.1 m
    np.testing.assert_allclose(m.frame.origin, [327005.0, 5727003.0, 20.0])
    assert max(np.abs(f.polygon).max() for f in m.facades) < 5.2


def _seq_lines(*features) -> str:
    head = {k: v for k, v in cityjson_doc().items() if k not in ("CityObjects", "vertices")}
    head.update(CityObjects={}, vertices=[])
    return "\n".join(json.dumps(x) for x in (head, *features)) + "\n"


def _feature(**over) -> dict:
    d = cityjson_doc()
    f = {"type": "CityJSONFeature", "id": "B1", "CityObjects": d["CityObjects"], "vertices": d["vertices"]}
    f.update(over)
    return f


# `georef-fg inspect` takes the `.json` suffix; the reader recognises CityJSONSeq by content
def test_cityjson_seq_template_valid(tmp_path):
    p = write(tmp_path, "ok.city.json", _seq_lines(_feature()))
    res = run_cli(p)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["polygons"]["wall"] == 4


@pytest.mark.parametrize("name, feature, words", [
    ("line-list", [1, 2, 3], ("CityJSONSeq line 2", "'list'")),
    ("vertices-int", _feature(vertices=7), ("CityJSONSeq line 2", "'vertices' must be an array")),
    ("objects-list", _feature(CityObjects=[]), ("CityJSONSeq line 2", "'CityObjects' must be an object")),
    ("object-str", _feature(CityObjects={"B1": "Building"}), ("'B1'", "not a JSON object")),
    ("geometry-int", _feature(CityObjects={"B1": {"type": "Building", "geometry": 3}}), ("'geometry'",)),
    ("far-vertex", _feature(vertices=[[0, 0, 0]] * 7 + [[10**15, 0, 0]]), ("vertex 7", "implausible")),
])
def test_cityjson_seq_malformed(tmp_path, name, feature, words):
    p = write(tmp_path, f"{name}.city.json", _seq_lines(feature))
    assert_one_line_error(run_cli(p), p, *words)
    with pytest.raises(ModelFileError) as e:
        read_cityjson(p.rename(p.with_suffix(".jsonl")))
    assert e.value.source == str(p.with_suffix(".jsonl"))
