"""Issue 8 item 2: a 5 s stretch without any facade (an "open square": only ground points) is survived.

The urban canyon (artificial pose) with every non-ground point removed for 5 s (1.5-6.5 s): a point is kept in
the stretch when its position at the TRUE pose is within 0.3 m of the DTM (ground only; facades, cars, posts
gone). The filters must predict through it (finite states, no error), their horizontal sigma must grow (only the
ground and the pose information remain: north and yaw are unconstrained by the ground, east nearly), the
`degenerate_axes` column must name them there, and after the facades return they must recover:
sigma back to the clean run's level and the position back onto the clean run's solution."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from georef_fg import pipeline
from georef_fg.conventions import euler_to_matrix
from georef_fg.io import results as rio
from georef_fg.io.dataset import load_dataset
from georef_fg.sim.scenarios import simulate

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "urban_canyon_artificial.toml"
EPOCHS = 950                      # 9.5 s at 100 Hz
GAP = (1.5, 6.5)                  # s: the open square
ESTIMATORS = ["iekf", "isam2"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("open_square")
    ds_dir = Path(simulate(SCENARIO, tmp / "ds", epochs=EPOCHS, progress=False))
    ds = load_dataset(ds_dir)
    cfg = pipeline.load_run_config(ds, SCENARIO, None)
    epochs, pre = pipeline.prepare_epochs_with_stats(ds, cfg)
    truth = ds.truth
    gap_epochs = []
    for k, e in enumerate(epochs):
        if GAP[0] <= e.time_s < GAP[1] and e.points_b.shape[0]:
            j = int(np.argmin(np.abs(truth.times_s - e.time_s)))
            pw = e.points_b @ euler_to_matrix(truth.theta[j]).T + truth.t[j]
            ground = np.abs(pw[:, 2] - ds.dtm.height(pw[:, :2])) < 0.3
            epochs[k] = dataclasses.replace(e, points_b=e.points_b[ground], scanner_id=e.scanner_id[ground])
            gap_epochs.append(k)
    out = {}
    for name, prep in (("clean", pipeline.prepare_epochs_with_stats(ds, cfg)), ("square", (epochs, pre))):
        res = pipeline.run(ds, cfg, ESTIMATORS, tmp / name, dataset_path=ds_dir, prepared=prep)
        out[name] = (res, tmp / name)
    times = np.array([e.time_s for e in epochs])
    return out, times, np.array(gap_epochs)


def _sig_h(t) -> np.ndarray:
    return np.hypot(t.sigmas[:, 0], t.sigmas[:, 1])


@pytest.mark.parametrize("name", ESTIMATORS)
def test_open_square_is_survived(runs, name):
    out, times, gap = runs
    assert gap.size == 500
    res_c, dir_c = out["clean"]
    res_s, dir_s = out["square"]
    assert res_s.summary["estimators"][name].get("error") is None
    tc = rio.read_trajectory_csv(dir_c / f"trajectory_{name}.csv")
    ts = rio.read_trajectory_csv(dir_s / f"trajectory_{name}.csv")
    assert np.all(np.isfinite(ts.xyz)) and np.all(np.isfinite(ts.sigmas))
    sc, ss = _sig_h(tc), _sig_h(ts)
    k0, k1 = int(gap[0]), int(gap[-1])
    # in the square: only ground planes are assigned, the horizontal sigma grows over the 5 s ...
    assert ts.n_planes is not None and np.all(ts.n_planes[gap] > 0)
    assert np.all(ss[gap] >= ss[k0 - 1])
    assert ss[gap].max() > 3.0 * ss[k0 - 1] and ss[gap].max() > 3.0 * sc[gap].max()
    q = k0 + np.array([0, 50, 100, 150, 200])                # it grows over the first 2 s (then the pose
    assert np.all(np.diff(ss[q]) > 0), ss[q]                 # information bounds it)
    # ... and the weak axes are reported there: north (along the street) always; east as soon as the cambered
    # road is out of view (the road's cross slope constrains east weakly)
    labels = [set(ts.degenerate_axes[k].split(";")) for k in gap]
    assert all("north" in lab for lab in labels)
    assert np.mean([{"east", "north"} <= lab for lab in labels]) > 0.5
    # after the facades return (2 s later, the last second): sigma at the clean level, position on the
    # clean solution within the clean run's own RMSE against the truth
    after = times >= GAP[1] + 2.0
    assert after.sum() >= 90
    assert np.all(ss[after] < 1.5 * sc[after])
    rmse_clean = res_c.summary["estimators"][name]["rmse_m"]["3d"]
    dev = np.linalg.norm(ts.xyz[after] - tc.xyz[after], axis=1)
    assert dev.max() < rmse_clean, (dev.max(), rmse_clean)
