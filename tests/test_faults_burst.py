"""Issue 8 must-show 2 as a test: a 100 m pose-information outlier burst of 1 s does not move the robust
estimators by more than 5 cm (position, every epoch, during and after the burst), while the same estimators
without the robust settings move at least 5 times as much (the burst matters; measured ~4-6 cm on this short
run, 20-60 cm on the full canyon, tools/bench_robustness.py). Urban canyon with artificial pose information, 300 epochs,
burst +100 m east from 1.0 to 2.0 s (scenarios/faults/urban_canyon_artificial_pose_burst.toml with the burst
moved into the short run); clean = the same scenario without the burst (same seed: identical scans and pose
information outside the burst). Robust settings as tools/bench_robustness.py "robust": Huber kernels on the
point factors, robust pose prior, IEKF innovation gate k = 3, occluder test and facade consensus."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from georef_fg import pipeline
from georef_fg.io.dataset import load_dataset
from georef_fg.sim.scenarios import simulate

REPO = Path(__file__).resolve().parents[1]
BURST = REPO / "scenarios" / "faults" / "urban_canyon_artificial_pose_burst.toml"
EPOCHS = 300
START_S, DURATION_S = 1.0, 1.0
ESTIMATORS = ["iekf", "isam2", "smoother"]


def robust(cfg):
    return cfg.model_copy(update={
        "graph": cfg.graph.model_copy(update={"robust_kernel": "huber", "robust_pose_prior": True}),
        "iekf": cfg.iekf.model_copy(update={"innovation_gate_k": 3.0}),
        "assignment": cfg.assignment.model_copy(update={"occluder_test": True, "facade_consensus": True})})


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("burst")
    text = BURST.read_text()
    text = re.sub(r"^pose_outlier_start_s = .*$", f"pose_outlier_start_s = {START_S}", text, flags=re.M)
    text = re.sub(r"^pose_outlier_duration_s = .*$", f"pose_outlier_duration_s = {DURATION_S}", text, flags=re.M)
    assert "pose_outlier_m = [100.0, 0.0, 0.0]" in text
    clean = re.sub(r"\[simulation\.faults\]\n(?:[a-z_]+ = [^\n]*\n)+", "", text)
    assert "pose_outlier" not in clean
    out = {}
    for name, body in (("clean", clean), ("burst", text)):
        scen = tmp / f"{name}.toml"
        scen.write_text(body)
        ds_dir = Path(simulate(scen, tmp / f"ds_{name}", epochs=EPOCHS, progress=False))
        ds = load_dataset(ds_dir)
        base = pipeline.load_run_config(ds, scen, None)
        for setting, cfg in (("non-robust", base), ("robust", robust(base))):
            res = pipeline.run(ds, cfg, ESTIMATORS, tmp / f"{name}-{setting}", dataset_path=ds_dir,
                               degeneracy=False)
            out[name, setting] = res
    times = np.asarray(out["clean", "robust"].results["iekf"].times_s)
    return out, times


@pytest.mark.parametrize("name", ESTIMATORS)
def test_burst_moves_robust_estimators_less_than_5_cm(runs, name):
    out, times = runs
    burst = (times >= START_S - 1e-9) & (times < START_S + DURATION_S - 1e-9)
    assert burst.sum() == 100
    dev = {}
    for setting in ("non-robust", "robust"):
        pc = out["clean", setting].results[name].positions
        pb = out["burst", setting].results[name].positions
        assert pc.shape == pb.shape == (EPOCHS, 3)
        dev[setting] = np.linalg.norm(pb - pc, axis=1)
    assert dev["robust"].max() < 0.05, (name, dev["robust"].max())
    assert dev["non-robust"].max() > 5 * dev["robust"].max(), dev   # the robust settings are what holds it
