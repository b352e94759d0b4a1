"""Line-of-sight test of assigned points against the building model (`assignment.line_of_sight_test`).

A LoD-2 building is a closed solid without windows, doors or recesses. A laser return that lies *behind* a model
surface along its own ray -- a room seen through a window, the inside of a loggia or passage, the side wall of
a room 1.2 m from a party wall -- cannot be a return from the surface it was assigned to, whatever the pose:
the model says that surface is hidden there. Such points are planar, parallel to a model facade and
self-consistent (one room wall gives all of them the same offset), so the gate, MAD and surface tests of the
assignment keep them when the pose is uncertain, and on a transverse wall they lock the along-street position
a room depth off (issue 4, seeds 1 and 4 of the canyon; decision #27).

Test (world frame, local ENU, metres): the ray of point i runs from the scanner's position o = t + R o_b
(o_b: the mean lever arm of the dataset's scanners, body frame) to p_i = t + R p_b,i, range r_i = |p_i - o|.
open3d's `RaycastingScene.cast_rays` on the model's earcut mesh (every surface kind: walls, roofs, ground and
closure surfaces) returns the first surface hit at distance t_i. Point i is hidden if

    t_i < r_i - margin,   |n_i . x_i - d_i| > margin   and   x_i inside the hit surface's polygon eroded by
                                                            buffer,      x_i = o + t_i (p_i - o) / r_i,

i.e. the ray meets a model surface clearly before the point, well inside that surface, and that hit is not on
the point's own plane (n_i, d_i) -- its own facade, a coplanar neighbour or a party-wall twin are no occluders.
margin (`line_of_sight_margin_m`, 0.3 m) covers the generalisation of the model (15 cm), a point a reveal deep
behind its facade, and the predicted pose's error at the ray's end (the ray's direction depends on the attitude
only: 0.2 deg at 30 m is 10 cm). buffer (`line_of_sight_buffer_m`, 0.3 m) keeps the generalised edges of the
model out of the test: the ground at the foot of a wall seen steeply from above, a facade just around a corner
or past an oriel, eaves (the ray origin is also only the mean of the scanners' positions, up to 0.45 m off
on the canyon car). Both model and DTM points are tested (a floor seen through a shop window is not ground).
After the test the planes are checked against the minimum support again.

Cost: one `cast_rays` call per epoch (BVH in C++, ~35 us for the canyon's ~430 rays) plus a few vectorised numpy
lines; the rays are passed unnormalised (open3d's t_hit is then the parameter along p_i - o). With numba
(`kernels=True`) the rays are built in a kernel, cut margin short of their points and first tested with open3d's
cheaper `test_occlusions`; only the few occluded ones are cast for their first hit (the numpy code here is the
reference; tests/test_visibility.py checks both give the same).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from georef_fg._numba import kernel_array, njit, use_kernels
from georef_fg.objectspace.assignment_kernels import _inside_general
from georef_fg.conventions import FloatArray, Pose
from georef_fg.estimators.base import Assignment

__all__ = ["hidden_points", "drop_hidden_points", "LineOfSight", "warm_up"]


def hidden_points(points_w: FloatArray, origin_w: FloatArray, normals: FloatArray, offsets: FloatArray,
                  model: Any, margin_m: float, buffer_m: float = 0.0, poly: Any = None) -> np.ndarray:
    """(N,) bool: point i (world, m) is hidden from origin_w (3,) by a model surface that is not on its own
    plane (normals (N,3), offsets (N,)), by the rule of the module docstring (poly: the
    `assignment.PolygonIndex` of model.facades, built if None)."""
    P = np.asarray(points_w, dtype=float).reshape(-1, 3)
    o = np.asarray(origin_w, dtype=float).reshape(3)
    return _hidden(P - o, o, normals, offsets, model, margin_m, buffer_m, _poly_of(model, poly))


def _poly_of(model: Any, poly: Any) -> Any:
    if poly is None and model is not None:
        from georef_fg.objectspace.assignment import PolygonIndex

        poly = PolygonIndex(list(model.facades))
    return poly


def _hidden(ray_w: FloatArray, origin_w: FloatArray, normals: FloatArray, offsets: FloatArray, model: Any,
            margin_m: float, buffer_m: float, poly: Any) -> np.ndarray:
    """hidden_points with the rays p_i - o given (world, m): t_i = s_i r_i with s_i the first hit's parameter
    along ray i (s = 1 at the point). The numpy reference."""
    n = ray_w.shape[0]
    if n == 0 or model is None or len(model) == 0:
        return np.zeros(n, dtype=bool)
    s, f = model.first_hits(origin_w, ray_w)
    rng = np.sqrt(np.einsum("ij,ij->i", ray_w, ray_w))
    cand = np.flatnonzero(s * rng < rng - margin_m)
    out = np.zeros(n, dtype=bool)
    if cand.size == 0:
        return out
    x = origin_w + ray_w[cand] * s[cand, None]
    off_plane = np.abs(np.einsum("ij,ij->i", x, normals[cand]) - offsets[cand]) > margin_m
    cand, x = cand[off_plane], x[off_plane]
    if cand.size:
        out[cand[poly.inside(x, f[cand], buffer_m)]] = True
    return out


def _support(plane_index: np.ndarray, hidden: np.ndarray, min_points: np.ndarray) -> tuple[np.ndarray, int]:
    """keep (M,) bool: the visible points of the planes that keep >= min_points (n_planes,) of them, and the
    number of visible points of the others."""
    keep = ~hidden
    counts = np.bincount(plane_index[keep], minlength=min_points.size)
    small = keep & ~(counts >= min_points)[plane_index]
    return keep & ~small, int(np.count_nonzero(small))


# -- numba kernels (the same arithmetic, one pass each) -------------------------------------------------------

@njit
def _rays_kernel(points_b, origin_b, R, t, off, margin, rays32, ray, scale):   # pragma: no cover - compiled
    """ray = R (p_b - o_b) (world, m) into ray (M,3); the float32 open3d rays [o - off, scale ray] into rays32
    with scale = 1 - margin / |ray| (t = 1 at margin before the point; rays shorter than margin get a 1e-9 m
    direction: they cannot be hidden), scale into scale; returns the origin o = R o_b + t (3,)."""
    o = np.empty(3)
    for j in range(3):
        o[j] = R[j, 0] * origin_b[0] + R[j, 1] * origin_b[1] + R[j, 2] * origin_b[2] + t[j]
    for i in range(points_b.shape[0]):
        a0 = points_b[i, 0] - origin_b[0]
        a1 = points_b[i, 1] - origin_b[1]
        a2 = points_b[i, 2] - origin_b[2]
        rr = 0.0
        for j in range(3):
            v = R[j, 0] * a0 + R[j, 1] * a1 + R[j, 2] * a2
            ray[i, j] = v
            rays32[i, j] = o[j] - off[j]
            rr += v * v
        r = math.sqrt(rr)
        sc = 1.0 - margin / r if r > margin else 0.0
        scale[i] = sc
        for j in range(3):
            rays32[i, 3 + j] = ray[i, j] * sc if sc > 0.0 else (1e-9 if j == 2 else 0.0)
    return o


@njit
def _classify_kernel(cand, s32, prim, tri_facade, ray, scale, o, normals, offsets, margin, buffer, origin, u, v,
                     edge_start, ax, ay, bx, by, out):   # pragma: no cover - compiled
    """out[cand[k]] = the first hit of candidate k (parameter s32[k] along the cut ray, triangle prim[k]) is off
    the point's plane by > margin and inside the hit facade's polygon eroded by buffer."""
    for k in range(cand.shape[0]):
        sk = float(s32[k])
        if not math.isfinite(sk):
            continue
        i = cand[k]
        s = sk * scale[i]
        x0 = o[0] + s * ray[i, 0]
        x1 = o[1] + s * ray[i, 1]
        x2 = o[2] + s * ray[i, 2]
        d = x0 * normals[i, 0] + x1 * normals[i, 1] + x2 * normals[i, 2] - offsets[i]
        if abs(d) <= margin:
            continue
        f = tri_facade[np.int64(prim[k])]
        out[i] = _inside_general(x0, x1, x2, f, origin, u, v, edge_start, ax, ay, bx, by, buffer)


def warm_up() -> None:
    """Compile (or load from the cache) the kernels with the argument types drop_hidden_points passes."""
    P = np.zeros((1, 3))
    e = np.zeros(3)
    _rays_kernel(P, e, np.eye(3), e, e, 0.3, np.zeros((1, 6), dtype=np.float32), np.zeros((1, 3)), np.zeros(1))
    e2 = np.zeros((1, 2))
    _classify_kernel(np.zeros(1, dtype=np.int64), np.ones(1, dtype=np.float32), np.zeros(1, dtype=np.uint32),
                     np.zeros(1, dtype=np.int64), P, np.ones(1), e, P, np.zeros(1), 0.3, 0.3, P, P, P,
                     np.zeros(2, dtype=np.int64), e2[0], e2[0], e2[0], e2[0], np.zeros(1, dtype=np.bool_))


class LineOfSight:
    """The test bound to one model (open3d scene, triangle -> facade map, polygon index) and its settings, so
    that the per-epoch call does no look-ups (`PlaneAssigner` builds one). Picklable: the open3d scene is
    fetched from the model on first use (`BuildingModel` rebuilds it after unpickling)."""

    def __init__(self, model: Any, origin_b: FloatArray, margin_m: float, buffer_m: float, min_model_points: int,
                 min_dtm_points: int, kernels: bool | None = None, poly: Any = None) -> None:
        self.model = model
        self.origin_b = np.ascontiguousarray(origin_b, dtype=float).reshape(3)
        self.margin_m, self.buffer_m = float(margin_m), float(buffer_m)
        self.min_model_points, self.min_dtm_points = int(min_model_points), int(min_dtm_points)
        self.kernels = use_kernels(kernels)
        self.poly = _poly_of(model, poly)
        self._scene_parts: tuple | None = None

    def __getstate__(self) -> dict:
        d = dict(self.__dict__)
        d["_scene_parts"] = None
        return d

    def _parts(self) -> tuple | None:
        """(scene, TF, off, Tensor) or None when the model has no mesh."""
        if self._scene_parts is None:
            if self.model is None or len(self.model) == 0:
                return None
            scene, _, TF, off = self.model._scene(None)
            if scene is None:
                return None
            from georef_fg._o3d import o3d

            self._scene_parts = (scene, TF, np.asarray(off, dtype=float), o3d.core.Tensor)
        return self._scene_parts

    def drop(self, asg: Assignment, pose: Pose, R: FloatArray | None = None) -> tuple[Assignment, int, int]:
        """`drop_hidden_points` with these settings."""
        M = asg.points_b.shape[0]
        parts = self._parts() if M else None
        if parts is None:
            return asg, 0, 0
        R = pose.R if R is None else R
        if self.kernels:
            hidden = self._hidden_kernels(parts, kernel_array(asg.points_b), kernel_array(R),
                                          kernel_array(pose.t), kernel_array(asg.normals),
                                          kernel_array(asg.offsets))
        else:
            ob = self.origin_b
            hidden = _hidden((asg.points_b - ob) @ R.T, R @ ob + pose.t, asg.normals, asg.offsets, self.model,
                             self.margin_m, self.buffer_m, self.poly)
        n_hidden = int(np.count_nonzero(hidden))
        if n_hidden == 0:
            return asg, 0, 0
        min_points = np.array([self.min_dtm_points if k == "dtm" else self.min_model_points
                               for k in asg.plane_kind], dtype=np.int64)
        keep, n_small = _support(asg.plane_index, hidden, min_points)
        return asg.keep_points(keep), n_hidden, n_small      # the planes kept are those of >= their minimum

    def _hidden_kernels(self, parts: tuple, points_b: FloatArray, R: FloatArray, t: FloatArray,
                        normals: FloatArray, offsets: FloatArray) -> np.ndarray:
        """The hidden-point rule with the numba kernels, in two open3d calls: `test_occlusions` of every ray cut
        margin short of its point (any surface before r_i - margin?), then `cast_rays` for the few occluded
        rays only (the first hit; the same rule as the reference, whose first hit is the same surface)."""
        scene, TF, off, Tensor = parts
        M = points_b.shape[0]
        rays32 = np.empty((M, 6), dtype=np.float32)
        ray = np.empty((M, 3))
        scale = np.empty(M)
        o = _rays_kernel(points_b, self.origin_b, R, t, off, self.margin_m, rays32, ray, scale)
        cand = np.flatnonzero(scene.test_occlusions(Tensor(rays32), tnear=0.0, tfar=1.0).numpy())
        out = np.zeros(M, dtype=np.bool_)
        if cand.size == 0:
            return out
        ans = scene.cast_rays(Tensor(np.ascontiguousarray(rays32[cand])))
        pl = self.poly
        _classify_kernel(cand, ans["t_hit"].numpy(), ans["primitive_ids"].numpy(), TF, ray, scale, o, normals,
                         offsets, self.margin_m, self.buffer_m, pl.origin, pl.u, pl.v, pl.edge_start64, pl._ax,
                         pl._ay, pl._bx, pl._by, out)
        return out


def drop_hidden_points(asg: Assignment, pose: Pose, model: Any, origin_b: FloatArray, margin_m: float,
                       buffer_m: float, min_model_points: int, min_dtm_points: int, R: FloatArray | None = None,
                       kernels: bool | None = None, poly: Any = None) -> tuple[Assignment, int, int]:
    """The assignment without its hidden points (pose: the predicted body -> world pose, R its rotation matrix
    if already at hand; origin_b (3,) body frame m: the ray origin; poly: the `assignment.PolygonIndex` of
    model.facades, built if None), then without the planes left below their minimum support. Returns
    (assignment, number of hidden points, number of further points of planes that fell below the minimum);
    both count as rejected. kernels: the numba kernels (None: if numba is there). One-off form of
    `LineOfSight.drop`."""
    return LineOfSight(model, origin_b, margin_m, buffer_m, min_model_points, min_dtm_points, kernels,
                       poly).drop(asg, pose, R)
