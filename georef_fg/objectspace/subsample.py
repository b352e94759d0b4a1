"""Voxel-grid subsampling of one epoch's points (thesis Table 5.1: a 25 cm grid).

One point is kept per occupied voxel: the point nearest the centroid of the voxel's points (ties -> the
lowest index), so the result is deterministic and every kept point is a real measurement (no averaging,
which would blur edges and mix the scanners' noise). Pure numpy: integer voxel keys, one sort, no loop
over points.

Voxels are cells [i*v, (i+1)*v) of a grid anchored at `origin` (default: the frame's origin), in whatever
frame the points are given (the pipeline subsamples body-frame points per epoch).
"""
from __future__ import annotations

import numpy as np

from georef_fg.conventions import FloatArray

__all__ = ["voxel_keys", "voxel_subsample", "voxel_subsample_points"]

# Below this many voxels per axis the three integer keys are packed into one int64 (fast 1-D sort).
_PACK_LIMIT = 1 << 20


def voxel_keys(points: FloatArray, voxel_m: float, origin: FloatArray | None = None) -> np.ndarray:
    """(N,3) metres -> (N,3) int64 voxel indices floor((p - origin) / voxel_m)."""
    p = np.asarray(points, dtype=float)
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=float).reshape(3)
    return np.floor((p - o) / float(voxel_m)).astype(np.int64)


def _sorted_groups(cols: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Three (N,) int64 voxel-key columns -> (order (N,), starts (G,)): a stable sort by voxel, group starts.

    Column-wise on purpose: numpy reductions along axis 0 of an (N,3) array are ~10x slower."""
    k = [c - c.min() for c in cols]
    span = [int(c.max()) + 1 for c in k]
    if max(span) < _PACK_LIMIT:
        packed = (k[0] * span[1] + k[1]) * span[2] + k[2]
        order = np.argsort(packed, kind="stable")
        sk = packed[order]
        new = np.empty(sk.size, dtype=bool)
        new[0] = True
        np.not_equal(sk[1:], sk[:-1], out=new[1:])
    else:  # absurdly spread points: lexsort on the three keys, still exact
        order = np.lexsort((k[2], k[1], k[0]))
        new = np.zeros(order.size, dtype=bool)
        new[0] = True
        for c in k:
            sc = c[order]
            new[1:] |= sc[1:] != sc[:-1]
    return order, np.flatnonzero(new)


def voxel_subsample(points: FloatArray, voxel_m: float, *extra_arrays: np.ndarray,
                    origin: FloatArray | None = None) -> np.ndarray:
    """Indices of one point per occupied voxel.

    points: (N, 3) float, metres, any frame; voxel_m: edge length (m, > 0); extra_arrays: per-point arrays
    (e.g. scanner_id, gps_time) that will be indexed with the result: only their length is checked.
    origin: (3,) grid anchor (default 0). Non-finite points are never selected.
    Returns (M,) int64 indices into points, ascending (original order kept), M = number of occupied voxels;
    the kept point of a voxel is the one nearest the centroid of the voxel's points (ties: lowest index).
    """
    if not voxel_m > 0:
        raise ValueError(f"voxel_m must be > 0, got {voxel_m}")
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {p.shape}")
    for a in extra_arrays:
        if len(a) != p.shape[0]:
            raise ValueError(f"extra array of length {len(a)} for {p.shape[0]} points")
    if p.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=float).reshape(3)
    cols = [np.ascontiguousarray(p[:, j]) for j in range(3)]
    finite = None
    if not np.isfinite(cols[0] + cols[1] + cols[2]).all():
        finite = np.flatnonzero(np.isfinite(p).all(axis=1))
        if finite.size == 0:
            return np.zeros(0, dtype=np.int64)
        cols = [c[finite] for c in cols]
    inv_v = 1.0 / float(voxel_m)
    keys = [np.floor((c - o[j]) * inv_v).astype(np.int64) for j, c in enumerate(cols)]
    order, starts = _sorted_groups(keys)
    counts = np.diff(np.append(starts, order.size))
    group = np.repeat(np.arange(starts.size), counts)
    d2 = np.zeros(order.size)
    for c in cols:
        cs = c[order]
        cen = np.add.reduceat(cs, starts) / counts
        d2 += (cs - cen[group]) ** 2
    dmin = np.minimum.reduceat(d2, starts)
    # first point (in the stable order: lowest index) of each voxel reaching the voxel's minimum distance
    hit = np.flatnonzero(d2 <= dmin[group])
    gh = group[hit]  # non-decreasing
    first = np.empty(gh.size, dtype=bool)
    first[0] = True
    np.not_equal(gh[1:], gh[:-1], out=first[1:])
    keep = hit[first]
    chosen = np.sort(order[keep])
    return (chosen if finite is None else finite[chosen]).astype(np.int64)


def voxel_subsample_points(points: FloatArray, voxel_m: float, *extra_arrays: np.ndarray,
                           origin: FloatArray | None = None) -> tuple[np.ndarray, ...]:
    """Convenience: (points[idx], *[a[idx] for a in extra_arrays]) with idx = voxel_subsample(...)."""
    idx = voxel_subsample(points, voxel_m, *extra_arrays, origin=origin)
    p = np.asarray(points)
    return (p[idx],) + tuple(np.asarray(a)[idx] for a in extra_arrays)
