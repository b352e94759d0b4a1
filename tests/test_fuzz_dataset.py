"""Fuzzing the dataset directory (issue 8 item 5): a simulated 3-epoch dataset whose `dataset.toml` and
trajectory CSVs (pose information, laser tracker reference, truth) are mutated; `load_dataset` + streaming
the epochs and `describe_dataset` must succeed or raise a GeorefError naming the file, nothing else.

The model, DTM and LAZ files of the dataset are fuzzed on their own in test_fuzz_readers.py.
"""
from __future__ import annotations

import copy
import json
import math
import os
import re
import shutil
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from test_fuzz_readers import (BAD_VALUES, Seed, _paths, _resolve, _write_stats,  # noqa: F401
                               fuzz_settings, mutate_bytes, read_or_reject)

SCEN = Path(__file__).resolve().parents[1] / "scenarios" / "urban_canyon_artificial.toml"
EPOCHS = 3


class _ShortPath(type(Path())):
    def __repr__(self) -> str:
        return "<fuzz dataset dir>"


@pytest.fixture(scope="module")
def dataset_seed(tmp_path_factory) -> Path:
    from georef_fg.sim.scenarios import simulate

    os.environ.setdefault("PROJ_NETWORK", "OFF")
    d = simulate(SCEN, tmp_path_factory.mktemp("fuzz_ds") / "seed", epochs=EPOCHS, progress=False)
    return _ShortPath(d)


@pytest.fixture(scope="module")
def work_dir(dataset_seed, tmp_path_factory) -> Path:
    w = tmp_path_factory.mktemp("fuzz_ds_work") / "ds"
    shutil.copytree(dataset_seed, w)
    return _ShortPath(w)


def _load_and_stream(path: Path) -> int:
    from georef_fg.io.dataset import load_dataset

    ds = load_dataset(path)
    n = 0
    for ep in ds.iter_epochs():
        assert ep.points_s.shape[1] == 3 and len(ep.scanner_id) == len(ep.points_s)
        n += 1
    assert n == len(ds.epoch_times_s)
    assert np.all(np.isfinite(ds.epoch_times_s)) and np.all(np.diff(ds.epoch_times_s) > 0)
    assert np.all(np.isfinite(ds.initial_pose.t)) and np.all(np.isfinite(ds.initial_pose.theta))
    for track in (ds.pose_info, ds.truth):
        if track is not None:
            assert np.all(np.isfinite(track.t)) and np.all(np.diff(track.times_s) > 0)
    return n


# ---------------------------------------------------------------------------------------------------------
# dataset.toml structural mutations: parse, change/delete values, write back as TOML
# ---------------------------------------------------------------------------------------------------------
def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
    if isinstance(v, (int, str)):
        return str(v) if isinstance(v, int) else json.dumps(v)
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


def toml_dumps(doc: dict, prefix: str = "") -> str:
    """A minimal TOML writer for the dataset.toml shapes (tables, arrays of tables, inline values)."""
    lines, tables = [], []
    for k, v in doc.items():
        if isinstance(v, dict):
            tables.append((k, v, False))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            tables.append((k, v, True))
        else:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    out = "\n".join(lines) + "\n"
    for k, v, is_array in tables:
        name = f"{prefix}{_toml_key(k)}"
        for t in (v if is_array else [v]):
            out += f"\n[[{name}]]\n" if is_array else f"\n[{name}]\n"
            out += toml_dumps(t, name + ".") if not is_array else "\n".join(
                f"{_toml_key(a)} = {_toml_value(b)}" for a, b in t.items()) + "\n"
    return out


BAD_TOML_VALUES = [v for v in BAD_VALUES if v is not None] + ["../outside.csv", "scans/missing.laz", "EPSG:4326"]


@st.composite
def mutate_toml(draw, seed_doc: dict) -> bytes:
    doc = copy.deepcopy(seed_doc)
    paths = _paths(seed_doc)
    for op in draw(st.lists(st.sampled_from(["delete", "replace", "replace"]), min_size=1, max_size=3)):
        hit = _resolve(doc, paths[draw(st.integers(0, len(paths) - 1))])
        if hit is None:
            continue
        node, key = hit
        if op == "delete":
            del node[key]
        else:
            node[key] = copy.deepcopy(draw(st.sampled_from(BAD_TOML_VALUES)))
    return toml_dumps(doc).encode()


def test_toml_writer_round_trip(dataset_seed):
    doc = tomllib.loads((dataset_seed / "dataset.toml").read_text())
    assert tomllib.loads(toml_dumps(doc)) == doc


FILES = ["dataset.toml", "dataset.toml", "dataset.toml", "pose_information.csv", "reference_laser_tracker.csv",
         "truth/trajectory.csv"]


@fuzz_settings(25)
@given(data=st.data())
def test_fuzz_dataset_files(dataset_seed, work_dir, data):
    from georef_fg.io.dataset import describe_dataset

    name = data.draw(st.sampled_from(FILES))
    seed = Seed((dataset_seed / name).read_bytes())
    target = work_dir / name
    try:
        if name == "dataset.toml" and data.draw(st.booleans()):
            mutated = data.draw(mutate_toml(tomllib.loads(seed.decode())))
        else:
            mutated = data.draw(mutate_bytes(seed, text=True))
        target.write_bytes(mutated)
        read_or_reject(_load_and_stream, work_dir)
        if data.draw(st.booleans()):
            read_or_reject(describe_dataset, work_dir)
    finally:
        target.write_bytes(seed)  # restore for the next example


def test_dataset_seed_reads(dataset_seed):
    """The unmutated seed reads (else the fuzz test above would only exercise error paths)."""
    assert _load_and_stream(dataset_seed) == EPOCHS
