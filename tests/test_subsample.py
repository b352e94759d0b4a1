"""Voxel subsampling: one point per occupied voxel, the one nearest the voxel's centroid, deterministic."""
from __future__ import annotations

import numpy as np
import pytest

from georef_fg.objectspace.subsample import voxel_subsample, voxel_subsample_points


def _reference(points: np.ndarray, voxel: float, origin=np.zeros(3)) -> np.ndarray:
    """Independent brute force: loop over voxels (dict of lists), nearest to the centroid, lowest index."""
    groups: dict[tuple, list[int]] = {}
    for i, p in enumerate(points):
        if np.all(np.isfinite(p)):
            groups.setdefault(tuple(int(v) for v in np.floor((p - origin) / voxel)), []).append(i)
    out = []
    for idx in groups.values():
        P = points[idx]
        d2 = ((P - P.mean(axis=0)) ** 2).sum(axis=1)
        out.append(idx[int(np.argmin(d2))])            # argmin: first of equal minima
    return np.sort(np.array(out, dtype=np.int64))


@pytest.mark.parametrize("voxel", [0.25, 0.1, 1.0])
def test_matches_brute_force(rng, voxel):
    P = rng.uniform(-3, 3, (3000, 3)) * np.array([1.0, 1.0, 0.3])
    np.testing.assert_array_equal(voxel_subsample(P, voxel), _reference(P, voxel))


def test_one_point_per_occupied_voxel(rng):
    P = rng.normal(0, 2.0, (20000, 3))
    idx = voxel_subsample(P, 0.25)
    keys = np.floor(P / 0.25).astype(np.int64)
    assert len(idx) == len(np.unique(keys, axis=0))
    assert len(np.unique(keys[idx], axis=0)) == len(idx)
    assert np.all(np.diff(idx) > 0)


def test_deterministic_and_permutation_invariant(rng):
    P = rng.uniform(0, 4, (5000, 3))
    a = voxel_subsample(P, 0.25)
    np.testing.assert_array_equal(a, voxel_subsample(P.copy(), 0.25))
    perm = rng.permutation(len(P))
    b = np.sort(perm[voxel_subsample(P[perm], 0.25)])
    # same voxels; same points except where two are equally near the centroid (a 2-point voxel always
    # ties: its centroid is the midpoint), then both are nearest
    keys = np.floor(P / 0.25).astype(np.int64)
    _, inv, cnt = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    a, b = a[np.argsort(inv[a])], b[np.argsort(inv[b])]
    np.testing.assert_array_equal(inv[a], inv[b])
    cen = np.column_stack([np.bincount(inv, P[:, j]) for j in range(3)]) / cnt[:, None]
    da = ((P[a] - cen[inv[a]]) ** 2).sum(1)
    db = ((P[b] - cen[inv[b]]) ** 2).sum(1)
    np.testing.assert_allclose(da, db, atol=1e-12)
    assert (a == b).mean() > 0.5


def test_ties_take_the_lowest_index():
    # four points symmetric about the centroid of voxel (0,0,0), one duplicate pair in voxel (1,0,0)
    P = np.array([[0.05, 0.1, 0.1], [0.15, 0.1, 0.1], [0.1, 0.05, 0.1], [0.1, 0.15, 0.1],
                  [0.3, 0.1, 0.1], [0.3, 0.1, 0.1]])
    np.testing.assert_array_equal(voxel_subsample(P, 0.25), [0, 4])


def test_centroid_nearest_point_is_kept():
    P = np.array([[0.01, 0.01, 0.01], [0.12, 0.12, 0.12], [0.24, 0.24, 0.24]])   # centroid 0.1233
    np.testing.assert_array_equal(voxel_subsample(P, 0.25), [1])


def test_nonfinite_points_are_never_selected(rng):
    P = rng.uniform(0, 2, (500, 3))
    P[[0, 10, 99], [0, 2, 1]] = [np.nan, np.inf, -np.inf]
    idx = voxel_subsample(P, 0.25)
    assert not np.isin([0, 10, 99], idx).any()
    np.testing.assert_array_equal(idx, _reference(P, 0.25))
    assert voxel_subsample(np.full((4, 3), np.nan), 0.25).size == 0


def test_origin_and_huge_extent(rng):
    P = rng.uniform(0, 3, (2000, 3))
    o = np.array([0.1, -0.05, 0.2])
    np.testing.assert_array_equal(voxel_subsample(P, 0.25, origin=o), _reference(P, 0.25, o))
    # > 2**20 voxels along an axis: the unpacked (lexsort) path, same answer
    Q = np.vstack([P, P[:50] + [4.0e5, 0.0, 0.0]])
    np.testing.assert_array_equal(voxel_subsample(Q, 0.25), _reference(Q, 0.25))


def test_empty_bad_input_and_convenience(rng):
    assert voxel_subsample(np.zeros((0, 3)), 0.25).shape == (0,)
    with pytest.raises(ValueError):
        voxel_subsample(np.zeros((5, 2)), 0.25)
    with pytest.raises(ValueError):
        voxel_subsample(np.zeros((5, 3)), 0.0)
    P = rng.uniform(0, 2, (400, 3))
    sid = np.arange(400) % 2
    with pytest.raises(ValueError):
        voxel_subsample(P, 0.25, sid[:10])
    idx = voxel_subsample(P, 0.25, sid)
    sub, sub_sid = voxel_subsample_points(P, 0.25, sid)
    np.testing.assert_array_equal(sub, P[idx])
    np.testing.assert_array_equal(sub_sid, sid[idx])
