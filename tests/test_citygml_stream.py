"""The synthetic-file generator of tools/bench_citygml_stream.py: copies read with unique ids, counts add up."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from georef_fg.io.citygml import read_citygml

pytestmark = pytest.mark.data
TOOL = Path(__file__).resolve().parents[1] / "tools" / "bench_citygml_stream.py"


def _tool():
    spec = importlib.util.spec_from_file_location("bench_citygml_stream", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_replicated_tile_reads_with_unique_ids(tmp_path, data_dir):
    src = data_dir / "citygml" / "LoD2_32_327_5727_1_NW.gml"
    out = tmp_path / "synth.gml"
    copies = _tool().make_synthetic(src, out, size_mb=4.0)
    assert copies == 2
    m = read_citygml(out)
    assert m.n_buildings == 2 * 156 and m.n_building_parts == 2 * 24
    assert len(m.facades) == 2 * 1486
    assert m.meta["surfaces"] == {"wall": 2 * 1014, "roof": 2 * 261, "ground": 2 * 169, "closure": 2 * 36,
                                  "other": 0}
    b = np.asarray(m.meta["project_bounds"])
    assert b[3] - b[0] == pytest.approx(327952.518 + 1000.0 - 326999.466, abs=1e-3)
