"""Table 5.1 (METHOD.md section 7): epochs exactly; duration, trajectory length and points per epoch
(captured / after 25 cm voxel subsampling) within +-20 %. Fast version: the trajectory in full, the scans at
40 evenly spaced epochs through the same code the simulator uses; the full dataset run is marked slow."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from georef_fg.crs import make_local_frame
from georef_fg.sim import scenarios as S
from georef_fg.sim.config import load_scenario
from georef_fg.sim.scanners import RayCaster, SimScanner, measure_epoch

SCEN = Path(__file__).resolve().parents[1] / "scenarios"
TABLE = {  # epochs, duration s, length m, captured, subsampled
    "inner_courtyard": (1902, 190.2, 288.3, 19000, 5000),
    "urban_canyon_riegl": (2482, 24.8, 44.1, 5000, 800),
    "urban_canyon_artificial": (2482, 24.8, 44.1, 5000, 800),
}


def _voxels(p, v=0.25):
    return len(np.unique(np.floor(p / v).astype(np.int64), axis=0))


@pytest.mark.parametrize("name", sorted(TABLE))
def test_table_5_1_sampled(name):
    path = SCEN / f"{name}.toml"
    cfg = load_scenario(path)
    frame = make_local_frame(cfg.simulation.frame.crs, cfg.simulation.frame.origin)
    w = S.build_world(cfg, cfg.seed, path, frame)
    tr = S.build_trajectory(cfg, cfg.seed, w, frame, path)
    K, dur, length, cap, sub = TABLE[name]
    assert len(tr.times_s) == K
    assert tr.times_s[-1] - tr.times_s[0] == pytest.approx(dur, rel=0.2)
    assert tr.length_m == pytest.approx(length, rel=0.2)
    caster = RayCaster(w.true_vertices, w.true_triangles)
    scanners = [SimScanner.from_config(i, s) for i, s in enumerate(cfg.simulation.scanners)]
    caps, subs = [], []
    for k in np.linspace(0, K - 1, 40).astype(int):
        res = measure_epoch(caster, scanners, tr.t[k], tr.theta[k], S.rng_for(cfg.seed, "scan", k))
        pb = np.concatenate([p @ sc.R_bs.T + sc.t_bs for sc, (p, _) in zip(scanners, res)])
        caps.append(len(pb))
        subs.append(_voxels(pb))
    assert np.median(caps) == pytest.approx(cap, rel=0.2)
    assert np.median(subs) == pytest.approx(sub, rel=0.2)


@pytest.mark.slow
def test_table_5_1_urban_canyon_full_dataset(tmp_path, monkeypatch):
    monkeypatch.setenv("PROJ_NETWORK", "OFF")
    from georef_fg.io.dataset import describe_dataset

    d = S.simulate(SCEN / "urban_canyon_artificial.toml", tmp_path / "uc", progress=False)
    info = describe_dataset(d)
    K, dur, length, cap, sub = TABLE["urban_canyon_artificial"]
    assert info["epochs"] == K
    assert info["duration_s"] == pytest.approx(dur, rel=0.2)
    assert info["trajectory_length_m"] == pytest.approx(length, rel=0.2)
    assert info["captured_points_median"] == pytest.approx(cap, rel=0.2)
    assert info["subsampled_points_median"] == pytest.approx(sub, rel=0.2)


def test_constraint_facade_seen_for_first_19_s():
    """The west facade UC_W00_wall0 (parallel to the street) is scanned from the start until ~19 s."""
    from georef_fg.conventions import euler_to_matrix
    from georef_fg.sim.world import polygon_normal

    path = SCEN / "urban_canyon_riegl.toml"
    cfg = load_scenario(path)
    frame = make_local_frame(cfg.simulation.frame.crs, cfg.simulation.frame.origin)
    w = S.build_world(cfg, cfg.seed, path, frame)
    tr = S.build_trajectory(cfg, cfg.seed, w, frame, path)
    f = next(s for s in w.surfaces if s.id == w.constraint_facades[0])
    n = polygon_normal(f.polygon)
    e = (f.polygon[1] - f.polygon[0]) / np.linalg.norm(f.polygon[1] - f.polygon[0])
    L = np.linalg.norm(f.polygon[1] - f.polygon[0])
    caster = RayCaster(w.true_vertices, w.true_triangles)
    scanners = [SimScanner.from_config(i, s) for i, s in enumerate(cfg.simulation.scanners)]

    def on_facade(t_s: float) -> int:
        k = int(round(t_s * cfg.simulation.platform.rate_hz))
        res = measure_epoch(caster, scanners, tr.t[k], tr.theta[k], S.rng_for(cfg.seed, "scan", k))
        pb = np.concatenate([p @ sc.R_bs.T + sc.t_bs for sc, (p, _) in zip(scanners, res)])
        pw = pb @ euler_to_matrix(tr.theta[k]).T + tr.t[k]
        u = (pw - f.polygon[0]) @ e
        return int(np.sum((np.abs((pw - f.polygon[0]) @ n) < 0.3) & (u > 0) & (u < L)))

    assert all(on_facade(t) > 300 for t in (0.5, 5.0, 10.0))
    assert on_facade(17.0) > 20
    assert on_facade(21.0) == 0 and on_facade(24.0) == 0
