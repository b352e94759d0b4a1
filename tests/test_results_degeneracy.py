"""The degenerate_axes column of trajectory_<name>.csv: round trip, readers, and counts equal to the labels."""
from __future__ import annotations

import numpy as np
import pytest

from georef_fg.conventions import POSE_PARAMETER_NAMES
from georef_fg.errors import DataError
from georef_fg.evaluation.degeneracy import analyse_run
from georef_fg.io import results as rio
from georef_fg.report.data import read_trajectory


def _table(labels, K=None):
    K = len(labels) if labels is not None else K
    rng = np.random.default_rng(11)
    cov = np.tile(np.diag([1e-4] * 3 + [1e-6] * 3), (K, 1, 1))
    xyz = np.column_stack([rng.uniform(4e5, 5e5, K), rng.uniform(5.7e6, 5.8e6, K), rng.uniform(50, 60, K)])
    return rio.trajectory_table(np.arange(K) * 0.01, xyz, rng.uniform(-0.2, 0.2, (K, 3)), cov,
                                rng.integers(0, 900, K), rng.integers(0, 40, K), labels)


def test_degenerate_axes_round_trip_both_readers(tmp_path):
    labels = ["", "north", "north;kappa", "", "east;north;up;omega;phi;kappa", "up"]
    p = rio.write_trajectory_csv(tmp_path / "trajectory_iekf.csv", _table(labels))
    header = p.read_text().splitlines()[0].split(",")
    assert tuple(header[:15]) == rio.TRAJECTORY_COLUMNS and header[15] == "degenerate_axes"
    assert rio.read_trajectory_csv(p).degenerate_axes == tuple(labels)
    tr = read_trajectory(p)                       # the report's reader
    assert tr.degenerate_axes == tuple(labels) and "degenerate_axes" not in tr.extra
    assert tr.n_planes.dtype.kind == "i" and tr.epochs == len(labels)


def test_not_analysed_is_empty_and_old_files_still_read(tmp_path):
    p = rio.write_trajectory_csv(tmp_path / "trajectory_lkf.csv", _table(None, K=4))
    assert all(ln.endswith(",") for ln in p.read_text().splitlines()[1:])
    assert rio.read_trajectory_csv(p).degenerate_axes == ("",) * 4
    # a file of the 15 ARCHITECTURE columns only (written before the column existed)
    old = tmp_path / "trajectory_old.csv"
    old.write_text("\n".join(",".join(ln.split(",")[:15]) for ln in p.read_text().splitlines()) + "\n")
    assert rio.read_trajectory_csv(old).degenerate_axes is None
    assert read_trajectory(old).degenerate_axes is None


def test_bad_labels_refused(tmp_path):
    with pytest.raises(DataError, match="labels"):
        rio.write_trajectory_csv(tmp_path / "a.csv", rio.TrajectoryTable(**{**_table(["", "up"]).__dict__,
                                                                           "degenerate_axes": ("up",)}))
    with pytest.raises(DataError, match="separator"):
        rio.write_trajectory_csv(tmp_path / "b.csv", _table(["north,up", ""]))


def test_summary_counts_match_the_labels(tmp_path):
    """analyse_run on planes with known geometry: two parallel walls (normal east) and the ground leave north
    and kappa-free directions; the counts per axis equal the number of labels naming the axis."""
    rng = np.random.default_rng(5)
    walls = np.column_stack([np.where(rng.random(200) < 0.5, -8.0, 8.0), rng.uniform(-20, 20, 200),
                             rng.uniform(0, 10, 200)])
    n_wall = np.tile([1.0, 0.0, 0.0], (200, 1))
    ground = np.column_stack([rng.uniform(-6, 6, 100), rng.uniform(-20, 20, 100), np.zeros(100)])
    n_ground = np.tile([0.0, 0.0, 1.0], (100, 1))
    cross = np.column_stack([rng.uniform(-6, 6, 100), np.full(100, 15.0), rng.uniform(0, 8, 100)])
    n_cross = np.tile([0.0, 1.0, 0.0], (100, 1))
    canyon = (np.vstack([walls, ground]), np.vstack([n_wall, n_ground]), np.full(300, 0.02))
    closed = (np.vstack([walls, ground, cross]), np.vstack([n_wall, n_ground, n_cross]), np.full(400, 0.02))
    asg = [canyon, closed, None, canyon, closed]
    poses = [(np.zeros(3), np.zeros(3))] * len(asg)
    deg = analyse_run(asg, poses)
    assert "north" in deg.labels[0] and deg.labels[1] == "" and deg.labels[2] == ";".join(POSE_PARAMETER_NAMES)
    p = rio.write_trajectory_csv(tmp_path / "trajectory_x.csv", _table(deg.labels))
    back = rio.read_trajectory_csv(p).degenerate_axes
    for ax in POSE_PARAMETER_NAMES:
        assert deg.epochs_per_axis[ax] == sum(ax in lab.split(";") for lab in back)
    assert deg.n_degenerate == sum(bool(lab) for lab in back) == 3
