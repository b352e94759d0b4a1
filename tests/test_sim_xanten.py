"""The real-street scenario: the NRW LoD-2 tile as the model (needs the real data: data_dir fixture)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from georef_fg.io.dataset import load_dataset
from georef_fg.sim.scenarios import simulate

SCEN = Path(__file__).resolve().parents[1] / "scenarios" / "xanten_street.toml"


@pytest.mark.data
def test_xanten_street_short(data_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("GEOREF_FG_DATA", str(data_dir))
    monkeypatch.setenv("PROJ_NETWORK", "OFF")
    d = simulate(SCEN, tmp_path / "xs", epochs=20, progress=False)
    ds = load_dataset(d)
    assert ds.n_epochs == 20
    assert len(ds.model.facades) > 100 and ds.model.n_buildings > 10
    # the DTM comes from the ground surfaces: at a footprint vertex it equals the ground surface height
    g = next(f for f in ds.model.facades if f.kind == "ground")
    v = g.polygon[0]
    assert ds.dtm.height(v[None, :2])[0] == pytest.approx(v[2], abs=0.3)
    # the car is on the terrain, ~1 m above the DTM
    h = ds.truth.t[:, 2] - ds.dtm.height(ds.truth.t[:, :2])
    np.testing.assert_allclose(h, 1.0, atol=0.1)
    assert sum(len(e.points_s) for e in ds.iter_epochs()) > 20 * 1000
