"""Minimal reproducers of the reader bugs the fuzzing found (tests/test_fuzz_readers.py, tests/test_fuzz_dataset.py).

Fixed ones are plain regression tests. A newly found bug may be registered as `xfail(strict=True)` plus an entry in
test_fuzz_readers.KNOWN_BUGS until it is fixed; there are none open now.
"""
from __future__ import annotations

import gzip
import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from georef_fg.errors import DataError, GeorefError, ModelFileError
from test_fuzz_readers import MAX_LOCAL_M, hard_deadline

ENV = {**os.environ, "PROJ_NETWORK": "OFF"}


def _trixi(data_dir: Path) -> str:
    return (data_dir / "dtm" / "nrw_dgm1_32_357_5646_decimated20m_trixi.txt").read_text()


# ---------------------------------------------------------------------------------------------------------
# fixed in io/dtm.py (H2)
# ---------------------------------------------------------------------------------------------------------
def test_corrupt_gzip_xyz_is_a_model_file_error(tmp_path):
    from georef_fg.io.dtm import read_dtm

    raw = bytearray(gzip.compress(b"0 0 1\n1 0 1\n0 1 1\n1 1 1\n", mtime=0))
    raw[10] ^= 0xFF  # first deflate block header: zlib.error ("invalid code lengths set"), not OSError
    p = tmp_path / "grid.xyz.gz"
    p.write_bytes(bytes(raw))
    with pytest.raises(ModelFileError, match="decompressing") as e:
        read_dtm(p, crs="EPSG:25832")
    assert e.value.source == str(p)


def test_trixi_count_inf(data_dir, tmp_path):
    from georef_fg.io.dtm import describe_dtm, read_dtm

    p = tmp_path / "trixi.txt"
    p.write_text(_trixi(data_dir).replace("\n50\n", "\ninf\n", 1))  # int(float('inf')): OverflowError
    for fn in (read_dtm, describe_dtm):
        with pytest.raises(ModelFileError):
            fn(p, crs="EPSG:25832")


def test_trixi_nan_axis_value(data_dir, tmp_path):
    from georef_fg.io.dtm import describe_dtm, read_dtm

    p = tmp_path / "trixi.txt"
    p.write_text(_trixi(data_dir).replace("\n5.646979e6\n", "\nnan\n", 1))  # passed the regular-grid test
    with pytest.raises(ModelFileError) as e:
        read_dtm(p, crs="EPSG:25832")
    assert e.value.source == str(p)  # was a CRSMismatchError without source (NaN frame origin)
    with pytest.raises(ModelFileError):
        describe_dtm(p)


@pytest.mark.parametrize("kind", ["trixi", "xyz"])
def test_infinite_height(data_dir, tmp_path, kind):
    from georef_fg.io.dtm import describe_dtm, read_dtm

    if kind == "trixi":
        p = tmp_path / "trixi.txt"
        p.write_text(_trixi(data_dir).replace("\n46.92\n", "\ninf\n", 1))
    else:
        p = tmp_path / "grid.xyz"
        p.write_text("0 0 1\n1 0 inf\n0 1 1\n1 1 1\n")
    for fn in (read_dtm, describe_dtm):  # describe gave z_max = inf
        with pytest.raises(ModelFileError):
            fn(p, crs="EPSG:25832")


# ---------------------------------------------------------------------------------------------------------
# fixed in crs.py (H2)
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("origin", [[1.0, "x", 2.0], [1.0, {}, 2.0], [[1.0], 2.0, 3.0], float("nan")])
def test_frame_from_dict_bad_origin(origin):
    from georef_fg.crs import LocalFrame
    from georef_fg.errors import CRSMismatchError

    with pytest.raises(CRSMismatchError) as e:  # was ValueError / TypeError / an error without source
        LocalFrame.from_dict({"crs": "EPSG:25832", "origin": origin}, source="dataset.toml")
    assert e.value.source == "dataset.toml"


# ---------------------------------------------------------------------------------------------------------
# fixed in io/scans.py (H2)
# ---------------------------------------------------------------------------------------------------------
def _autzen(data_dir: Path) -> bytearray:
    return bytearray((data_dir / "pointcloud" / "autzen_trim.laz").read_bytes())


def test_laz_corrupt_chunk_count_does_not_abort(data_dir, tmp_path):
    """lazrs allocated the corrupt chunk count unchecked: 'memory allocation of 55 GB failed', process abort.
    Run in a subprocess so that a regression fails this test instead of killing the session."""
    raw = _autzen(data_dir)
    start = struct.unpack_from("<I", raw, 96)[0]
    table = struct.unpack_from("<q", raw, start)[0]
    struct.pack_into("<I", raw, table + 4, 0xCDB4A1B7)  # number_of_chunks
    p = tmp_path / "chunks.laz"
    p.write_bytes(bytes(raw))
    code = ("import sys\nfrom georef_fg.io.scans import read_scan\nfrom georef_fg.errors import DataError\n"
            "try:\n    read_scan(sys.argv[1])\nexcept DataError as e:\n    print('DataError', e)\n")
    proc = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, env=ENV,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.startswith("DataError") and "chunk table" in proc.stdout


def test_las_corrupt_vlr_count_does_not_hang(data_dir, tmp_path):
    """laspy looped over a corrupt number_of_vlrs (~4e9 records)."""
    from georef_fg.io.scans import describe_scan, read_scan

    raw = _autzen(data_dir)
    raw[103] ^= 0x40
    p = tmp_path / "vlrs.laz"
    p.write_bytes(bytes(raw))
    for fn in (read_scan, describe_scan):
        with hard_deadline(30.0), pytest.raises(DataError, match="VLR"):
            fn(p)


def test_las_header_checks_accept_the_real_file(data_dir):
    from georef_fg.io.scans import read_scan

    s = read_scan(data_dir / "pointcloud" / "autzen_trim.laz")
    assert len(s) == 110_000 and np.all(np.isfinite(s.points))


# ---------------------------------------------------------------------------------------------------------
# io/cityjson.py: fixed (were strict xfails until the reader validated types and coordinate ranges)
# ---------------------------------------------------------------------------------------------------------
def test_cityjson_far_vertex(data_dir, tmp_path):
    from georef_fg.io.cityjson import read_cityjson
    from georef_fg.io.model_stats import describe_building_model

    doc = json.loads((data_dir / "cityjson" / "denhaag_DH_01_subs.city.json").read_text())
    doc["vertices"][12][1] = 1e308
    p = tmp_path / "far.city.json"
    p.write_text(json.dumps(doc))
    try:
        model = read_cityjson(p, crs="EPSG:28992+5709")
    except GeorefError:
        return  # rejecting the file is a fix
    assert max(np.abs(f.polygon).max() for f in model.facades) < MAX_LOCAL_M  # or dropping the vertex's faces
    json.dumps(describe_building_model(p, crs="EPSG:28992+5709"), allow_nan=False)


def _denhaag(data_dir: Path) -> dict:
    return json.loads((data_dir / "cityjson" / "denhaag_DH_01_subs.city.json").read_text())


def _mutate_object_type(doc: dict) -> None:
    oid = next(k for k, o in doc["CityObjects"].items() if o["type"] == "Building")
    doc["CityObjects"][oid]["type"] = ["Building"]


def _mutate_parents(value):
    def f(doc: dict) -> None:
        oid = next(k for k, o in doc["CityObjects"].items() if o.get("parents"))
        doc["CityObjects"][oid]["parents"] = value
    return f


def _mutate_translate(doc: dict) -> None:
    doc["transform"]["translate"] = 1e308


@pytest.mark.parametrize("mutate", [_mutate_object_type, _mutate_parents(-1), _mutate_parents({"type": "Building"}),
                                    _mutate_translate],
                         ids=["type-list", "parents-int", "parents-object", "translate-1e308"])
def test_cityjson_malformed_values_raise_model_file_error(data_dir, tmp_path, mutate):
    from georef_fg.io.cityjson import read_cityjson

    doc = _denhaag(data_dir)
    mutate(doc)
    p = tmp_path / "bad.city.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(GeorefError):
        read_cityjson(p, crs="EPSG:28992+5709")
