"""tools/bench_fixed_lag_long.py: its streamed epochs are the pipeline's epochs (same points, same pose
information), produced one at a time."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from georef_fg.config import EstimationConfig
from georef_fg.pipeline import prepare_epochs

sys.path.insert(0, str(Path(__file__).parent))
from test_pipeline_run import make_dataset  # noqa: E402

TOOL = Path(__file__).resolve().parents[1] / "tools" / "bench_fixed_lag_long.py"
_spec = importlib.util.spec_from_file_location("bench_fixed_lag_long", TOOL)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def test_streamed_epochs_equal_the_pipeline_epochs(tmp_path):
    ds = make_dataset(tmp_path)                         # 60 epochs, two scanners, NaN / inf points in two epochs
    cfg = EstimationConfig()
    ref = prepare_epochs(ds, cfg, 40)
    stream = bench.StreamedEpochs(ds, cfg, 40)
    assert len(stream) == 40
    got = list(stream)
    assert len(got) == 40
    for a, b in zip(ref, got):
        assert (a.index, a.time_s) == (b.index, b.time_s)
        np.testing.assert_array_equal(a.points_b, b.points_b)
        np.testing.assert_array_equal(a.scanner_id, b.scanner_id)
        np.testing.assert_array_equal(a.pose_obs.t, b.pose_obs.t)
        np.testing.assert_array_equal(a.pose_obs.theta, b.pose_obs.theta)
        assert (a.pose_obs.sigma_position_m, a.pose_obs.sigma_orientation_rad) == (
            b.pose_obs.sigma_position_m, b.pose_obs.sigma_orientation_rad)
    assert np.all(stream.produce_s > 0)


def test_streamed_epochs_are_produced_lazily(tmp_path):
    """Nothing is read before iteration, and one epoch per step (the stream holds no list of epochs)."""
    ds = make_dataset(tmp_path)
    read = []
    orig = ds.iter_epochs

    def counting(epochs=None):
        for r in orig(epochs):
            read.append(r.index)
            yield r

    ds.iter_epochs = counting
    stream = bench.StreamedEpochs(ds, EstimationConfig(), None)
    assert len(stream) == 60 and read == []
    it = iter(stream)
    first = next(it)
    assert first.index == 0 and read == [0]
    next(it)
    assert read == [0, 1]


def test_deep_size_counts_shared_objects_once():
    a = np.zeros(1000)                                   # 8000 bytes of data
    one = bench.deep_size([a])
    assert one >= a.nbytes
    assert bench.deep_size([a, a, (a,)]) - one < 200     # the same array again: only the containers' slots
    assert bench.deep_size([a, np.zeros(1000)]) - one >= a.nbytes


def test_memory_helpers():
    k = np.arange(0, 5000, 500, dtype=float)
    assert abs(bench.slope_per_1000(k, 400.0 + 0.0025 * k) - 2.5) < 1e-9      # 2.5 MB per 1000 epochs
    assert bench.slope_per_1000(k[:2], k[:2]) is None
    y = 400.0 + 0.001 * k
    y[3] = np.nan                                                              # a missing reading is skipped
    assert abs(bench.slope_per_1000(k, y) - 1.0) < 1e-9
    if bench.heap_in_use_mb() is not None:                                     # glibc
        assert bench.heap_in_use_mb() > 0 and bench.rss_trimmed_mb() > 0
