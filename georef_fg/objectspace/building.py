"""The building model: facades in the world frame (local ENU, metres), a triangle mesh and a closest-facade index.

Readers (`georef_fg.io.citygml`, `georef_fg.io.cityjson`) turn polygons into `Facade`s with
`facade_from_rings` and wrap them with `build_model`, which orients every normal outward (away from the
building). The closest-facade query uses open3d's `RaycastingScene` on the earcut mesh (float32, local frame)
and refines the closest point on the found triangle in float64.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from georef_fg.conventions import FloatArray, Plane
from georef_fg.objectspace.planes import SURFACE_KINDS, Facade

log = logging.getLogger(__name__)

__all__ = ["BuildingModel", "DegeneratePolygonError", "facade_from_rings", "build_model", "orient_outward",
           "triangulate_facade", "ring_area_vector"]


class DegeneratePolygonError(ValueError):
    """A ring with fewer than three distinct vertices or zero area (readers turn it into ModelFileError)."""


# --------------------------------------------------------------------------------------------------------------
# polygon geometry
# --------------------------------------------------------------------------------------------------------------
def clean_ring(ring: ArrayLike, tol: float = 1e-9) -> FloatArray:
    """(M,3) ring -> (K,3) without the closing vertex and without consecutive duplicates (|dp| <= tol m)."""
    P = np.asarray(ring, dtype=float).reshape(-1, 3)
    if len(P) == 0:
        return P
    keep = np.ones(len(P), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(P, axis=0), axis=1) > tol
    P = P[keep]
    while len(P) > 1 and np.linalg.norm(P[-1] - P[0]) <= tol:
        P = P[:-1]
    return P


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (3), broadcasting; much faster than np.cross for small arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def ring_area_vector(ring: ArrayLike) -> FloatArray:
    """Newell's vector of a ring (M,3): direction = normal by the right-hand rule, length = area (m^2)."""
    P = np.asarray(ring, dtype=float)
    P = P - P.mean(axis=0)  # centring keeps precision for coordinates far from the origin
    Q = np.concatenate([P[1:], P[:1]])
    return 0.5 * _cross(P, Q).sum(axis=0)


def _plane_basis(n: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two unit vectors u, v with (u, v, n) right-handed."""
    n0, n1, n2 = float(n[0]), float(n[1]), float(n[2])
    if abs(n0) < 0.9:   # u = e_x x n
        u = np.array([0.0, -n2, n1])
    else:               # u = e_y x n
        u = np.array([n2, 0.0, -n0])
    u /= np.sqrt(u @ u)
    v = np.array([n1 * u[2] - n2 * u[1], n2 * u[0] - n0 * u[2], n0 * u[1] - n1 * u[0]])
    return u, v


def facade_from_rings(id: str, kind: str, building_id: str, exterior: ArrayLike,
                      holes: Sequence[ArrayLike] = ()) -> Facade:
    """A Facade from an exterior ring and interior rings (world frame, closed or not).

    The least-squares plane is fitted to all vertices; its normal takes the sense of the exterior ring's
    Newell vector (right-hand rule) -- `orient_outward` later makes it point away from the building.
    Raises DegeneratePolygonError for < 3 distinct vertices or zero area, ValueError for non-finite coordinates.
    """
    if kind not in SURFACE_KINDS:
        raise ValueError(f"unknown surface kind {kind!r}")
    ext = clean_ring(exterior)
    if not np.all(np.isfinite(ext)):
        raise ValueError(f"polygon {id}: non-finite coordinates")
    if len(set(map(tuple, ext.round(9).tolist()))) < 3:
        raise DegeneratePolygonError(f"polygon {id} has fewer than three distinct vertices")
    hs = []
    for h in holes:
        hh = clean_ring(h)
        if not np.all(np.isfinite(hh)):
            raise ValueError(f"polygon {id}: non-finite coordinates in an interior ring")
        if len(set(map(tuple, hh.round(9).tolist()))) >= 3:
            hs.append(hh)
        else:
            log.debug("polygon %s: degenerate interior ring dropped", id)
    nv = ring_area_vector(ext)
    allp = np.vstack([ext, *hs]) if hs else ext
    plane, _ = Plane.fit(allp)
    n = plane.n
    if np.linalg.norm(nv) < 1e-12:
        raise DegeneratePolygonError(f"polygon {id} has zero area (collinear vertices)")
    if n @ nv < 0:
        plane = plane.flipped()
        n = plane.n
    area = abs(float(ring_area_vector(ext) @ n)) - sum(abs(float(ring_area_vector(h) @ n)) for h in hs)
    if area <= 1e-10:
        raise DegeneratePolygonError(f"polygon {id} has zero area (collinear vertices)")
    resid = float(np.max(np.abs(plane.signed_distance(allp))))
    return Facade(id=str(id), kind=kind, building_id=str(building_id), polygon=ext, plane=plane,
                  area_m2=float(area), planarity_residual_m=resid, holes=tuple(hs))


def triangulate_facade(f: Facade) -> tuple[FloatArray, np.ndarray]:
    """Earcut triangulation of a facade (with holes) in its plane: -> (V,3) vertices, (T,3) int triangles.

    Vertices are the polygon's own (exterior then holes), so the mesh lies on the model's vertices.
    """
    import mapbox_earcut

    rings = [np.asarray(f.polygon, dtype=float), *[np.asarray(h, dtype=float) for h in f.holes]]
    V = np.vstack(rings)
    u, v = _plane_basis(f.plane.n)
    c = V.mean(axis=0)
    uv = np.column_stack([(V - c) @ u, (V - c) @ v])
    ends = np.cumsum([len(r) for r in rings]).astype(np.uint32)
    tri = np.asarray(mapbox_earcut.triangulate_float64(uv, ends), dtype=np.int64).reshape(-1, 3)
    if len(tri) == 0 and len(rings[0]) >= 3:  # earcut gives up on self-intersecting rings: fan as fallback
        m = len(rings[0])
        tri = np.column_stack([np.zeros(m - 2, dtype=np.int64), np.arange(1, m - 1), np.arange(2, m)])
    return V, tri


# --------------------------------------------------------------------------------------------------------------
# outward orientation
# --------------------------------------------------------------------------------------------------------------
def _ray_triangle_hits(orig: FloatArray, dirs: FloatArray, A: FloatArray, B: FloatArray, C: FloatArray,
                       eps: float = 1e-9) -> np.ndarray:
    """Moller-Trumbore: rays (R,3)+(R,3) vs triangles (T,3)x3 -> (R,T) bool, hits with t > 1e-6 m."""
    e1 = B - A
    e2 = C - A
    p = _cross(dirs[:, None, :], e2[None, :, :])              # (R,T,3)
    det = np.einsum("rtk,tk->rt", p, e1)
    ok = np.abs(det) > eps
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = orig[:, None, :] - A[None, :, :]
    uu = np.einsum("rtk,rtk->rt", s, p) * inv
    q = _cross(s, e1[None, :, :])
    vv = np.einsum("rk,rtk->rt", dirs, q) * inv
    t = np.einsum("tk,rtk->rt", e2, q) * inv
    return ok & (uu >= 0) & (vv >= 0) & (uu + vv <= 1) & (t > 1e-6)


def _ray_hit_counts(orig: FloatArray, dirs: FloatArray, A: FloatArray, B: FloatArray, C: FloatArray,
                    ray_owner: np.ndarray | None = None, tri_owner: np.ndarray | None = None,
                    max_pairs: int = 1_000_000) -> np.ndarray:
    """(R,) number of triangles each ray crosses (excluding triangles of the ray's own facade), in chunks of
    at most `max_pairs` ray-triangle pairs so memory stays bounded for large buildings."""
    R, T = len(orig), len(A)
    out = np.zeros(R, dtype=np.int64)
    if R == 0 or T == 0:
        return out
    step_t = min(T, max_pairs)
    step_r = max(1, max_pairs // step_t)
    for r0 in range(0, R, step_r):
        r1 = min(R, r0 + step_r)
        for t0 in range(0, T, step_t):
            t1 = min(T, t0 + step_t)
            h = _ray_triangle_hits(orig[r0:r1], dirs[r0:r1], A[t0:t1], B[t0:t1], C[t0:t1])
            if ray_owner is not None and tri_owner is not None:
                h &= tri_owner[None, t0:t1] != ray_owner[r0:r1, None]
            out[r0:r1] += h.sum(axis=1)
    return out


#: Offset (m) of the probe points in front of / behind a facade for the inside test.
OFFSET_M = 0.05


def orient_outward(facades: list[Facade], meshes: list[tuple[FloatArray, np.ndarray]] | None = None
                   ) -> list[Facade]:
    """Flip facade planes so that every normal points away from its building (grouped by building_id).

    Each facade gets four votes on whether its plane (initially the file's ring orientation) must be flipped:
    (A) inside test: upward rays (parity, 3 directions) from probe points OFFSET_M in front of and behind an
    interior point of the facade -- the inside side is the back; robust for shells without ground surfaces;
    0 when undecided; (B) ray parity along +n (3 slightly tilted rays; odd crossings with the building's other
    triangles = +n points inward); (C) the ring orientation of the file (right-hand rule); (D) the kind's
    prior: roofs face up, grounds down (only for |n_z| > 0.1; 0 otherwise). The majority wins, ties go to A,
    then B. (A roof polygon that faces down in a closed shell -- an underside -- stays facing down.)
    """
    if meshes is None:
        meshes = [triangulate_facade(f) for f in facades]
    out = list(facades)
    groups: dict[str, list[int]] = {}
    for i, f in enumerate(facades):
        groups.setdefault(f.building_id, []).append(i)
    for idx in groups.values():
        tris_A, tris_B, tris_C, owner = [], [], [], []
        origins: dict[int, FloatArray] = {}
        for i in idx:
            V, T = meshes[i]
            if len(T) == 0:
                continue
            a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
            tris_A.append(a); tris_B.append(b); tris_C.append(c)
            owner.append(np.full(len(T), i))
            ar = np.linalg.norm(_cross(b - a, c - a), axis=1)
            k = int(np.argmax(ar))
            origins[i] = (a[k] + b[k] + c[k]) / 3.0
        if not owner:
            continue
        A, B, C = np.vstack(tris_A), np.vstack(tris_B), np.vstack(tris_C)
        own = np.concatenate(owner)
        todo = [i for i in idx if i in origins]
        if not todo:
            continue
        rays_o, rays_d, ray_f = [], [], []
        for i in todo:
            n = facades[i].plane.n
            u, v = _plane_basis(n)
            for tilt in (0.031 * u + 0.017 * v, -0.023 * u + 0.029 * v, -0.011 * u - 0.037 * v):
                d = n + tilt
                rays_o.append(origins[i]); rays_d.append(d / np.linalg.norm(d)); ray_f.append(i)
        O, D, RF = np.array(rays_o), np.array(rays_d), np.array(ray_f)
        odd = (_ray_hit_counts(O, D, A, B, C, RF, own) % 2 == 1).reshape(len(todo), 3)
        vote_b = np.where(odd.sum(axis=1) >= 2, -1, 1)
        # vote A: which side of the facade is inside the building (parity of upward rays from points 5 cm
        # in front of and behind it) -- robust for shells open at the bottom (no ground surfaces)
        ups = np.array([[0.0, 0.0, 1.0], [0.29, 0.17, 1.0], [-0.23, 0.31, 1.0]])
        ups /= np.linalg.norm(ups, axis=1, keepdims=True)
        pts = []
        for i in todo:
            n = facades[i].plane.n
            pts.extend([origins[i] + OFFSET_M * n, origins[i] - OFFSET_M * n])
        Pq = np.repeat(np.array(pts), 3, axis=0)
        Dq = np.tile(ups, (len(pts), 1))
        inside = (_ray_hit_counts(Pq, Dq, A, B, C) % 2 == 1).reshape(len(pts), 3).sum(axis=1) >= 2
        inside = inside.reshape(len(todo), 2)
        vote_a = np.where(inside[:, 0] & ~inside[:, 1], -1, np.where(~inside[:, 0] & inside[:, 1], 1, 0))
        for k, i in enumerate(todo):
            f = facades[i]
            nz = f.plane.n[2]
            # vote D: the kind's prior (roofs face up, grounds down) for clearly non-vertical roofs/grounds
            vote_d = 0
            if f.kind == "roof" and abs(nz) > 0.1:
                vote_d = 1 if nz > 0 else -1
            elif f.kind == "ground" and abs(nz) > 0.1:
                vote_d = 1 if nz < 0 else -1
            # vote C (the ring orientation) is +1; ties go to A, then B
            s = vote_a[k] + vote_b[k] + 1 + vote_d
            if s < 0 or (s == 0 and (vote_a[k] < 0 or (vote_a[k] == 0 and vote_b[k] < 0))):
                out[i] = _flip(f)
    return out


def _flip(f: Facade) -> Facade:
    return Facade(id=f.id, kind=f.kind, building_id=f.building_id, polygon=f.polygon, plane=f.plane.flipped(),
                  area_m2=f.area_m2, planarity_residual_m=f.planarity_residual_m, holes=f.holes)


# --------------------------------------------------------------------------------------------------------------
# closest point on triangles (float64 refinement)
# --------------------------------------------------------------------------------------------------------------
def closest_point_on_triangles(p: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    """Closest points (N,3) on triangles (a, b, c each (N,3)) to points p (N,3) -- Ericson, vectorised."""
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap); d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp); d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp); d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v_in = vb / denom
        w_in = vc / denom
        res = a + ab * v_in[:, None] + ac * w_in[:, None]
        # edge bc
        m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        res = np.where(m[:, None], b + (c - b) * w[:, None], res)
        # edge ac
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        w = d2 / (d2 - d6)
        res = np.where(m[:, None], a + ac * w[:, None], res)
        # vertex c
        m = (d6 >= 0) & (d5 <= d6)
        res = np.where(m[:, None], c, res)
        # edge ab
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        v = d1 / (d1 - d3)
        res = np.where(m[:, None], a + ab * v[:, None], res)
        # vertex b
        m = (d3 >= 0) & (d4 <= d3)
        res = np.where(m[:, None], b, res)
        # vertex a
        m = (d1 <= 0) & (d2 <= 0)
        res = np.where(m[:, None], a, res)
    bad = ~np.all(np.isfinite(res), axis=1)  # degenerate triangle: fall back to the nearest vertex
    if bad.any():
        cand = np.stack([a[bad], b[bad], c[bad]], axis=1)
        k = np.argmin(np.linalg.norm(cand - p[bad][:, None, :], axis=2), axis=1)
        res[bad] = cand[np.arange(len(k)), k]
    return res


# --------------------------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------------------------
@dataclass
class BuildingModel:
    """Facades of a building model in the world frame (local ENU at `frame.origin`, metres).

    facades: planar polygons with outward normals; frame: the LocalFrame (None for a purely local model);
    crs: the project CRS (frame.crs by default); source: the file read; n_buildings / n_building_parts:
    counts of top-level Buildings and of BuildingParts; surface_ids: per facade, the id of the semantic
    surface it belongs to (a surface may hold several polygons); meta: reader information (format, version,
    surface counts, skipped polygons).
    """

    facades: list[Facade]
    frame: Any = None
    crs: Any = None
    source: str = ""
    n_buildings: int = 0
    n_building_parts: int = 0
    surface_ids: list[str] | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.facades = list(self.facades)
        if self.crs is None and self.frame is not None:
            self.crs = getattr(self.frame, "crs", None)
        if self.surface_ids is None:
            self.surface_ids = [f.id for f in self.facades]
        if len(self.surface_ids) != len(self.facades):
            raise ValueError("surface_ids must have one entry per facade")
        self._index = {f.id: i for i, f in enumerate(self.facades)}
        if len(self._index) != len(self.facades):
            seen: set[str] = set()
            dup = next(f.id for f in self.facades if f.id in seen or seen.add(f.id))
            raise ValueError(f"duplicate facade id {dup!r}")
        self._mesh: tuple[FloatArray, np.ndarray, np.ndarray] | None = None
        self._scenes: dict[tuple[str, ...] | None, Any] = {}

    # pickling: open3d scenes are not picklable; the mesh is cheap to rebuild
    def __getstate__(self) -> dict:
        d = self.__dict__.copy()
        d["_scenes"] = {}
        d["_mesh"] = None
        return d

    def __setstate__(self, d: dict) -> None:
        self.__dict__.update(d)

    def __len__(self) -> int:
        return len(self.facades)

    def __iter__(self):
        return iter(self.facades)

    # ---- look-ups ------------------------------------------------------------------------------------------
    def facade_index(self, id: str) -> int:
        """Index of the facade with this id; KeyError if absent."""
        try:
            return self._index[str(id)]
        except KeyError:
            raise KeyError(f"no facade with id {id!r}") from None

    def facade(self, id: str | int) -> Facade:
        """The facade with this id (str), or by index (int)."""
        if isinstance(id, (int, np.integer)):
            return self.facades[int(id)]
        return self.facades[self.facade_index(id)]

    @property
    def kinds(self) -> np.ndarray:
        """(F,) array of the facade kinds."""
        return np.array([f.kind for f in self.facades], dtype=object)

    @property
    def building_ids(self) -> list[str]:
        """Distinct building (or building part) ids in facade order of first appearance."""
        return list(dict.fromkeys(f.building_id for f in self.facades))

    def planes(self) -> tuple[FloatArray, FloatArray]:
        """(F,3) outward normals and (F,) d of all facades (world frame)."""
        if not self.facades:
            return np.zeros((0, 3)), np.zeros(0)
        return (np.array([f.plane.n for f in self.facades]), np.array([f.plane.d for f in self.facades]))

    def select(self, kinds: Iterable[str] = ("wall",), building_ids: Iterable[str] | None = None
               ) -> "BuildingModel":
        """A new model with only the facades of these kinds (and buildings, if given)."""
        ks = set(kinds)
        unknown = ks - set(SURFACE_KINDS)
        if unknown:
            raise ValueError(f"unknown surface kinds {sorted(unknown)}")
        bs = None if building_ids is None else set(building_ids)
        keep = [i for i, f in enumerate(self.facades) if f.kind in ks and (bs is None or f.building_id in bs)]
        return BuildingModel([self.facades[i] for i in keep], frame=self.frame, crs=self.crs, source=self.source,
                             n_buildings=self.n_buildings, n_building_parts=self.n_building_parts,
                             surface_ids=[self.surface_ids[i] for i in keep], meta=dict(self.meta))

    def bounds(self) -> FloatArray:
        """(6,) [xmin, ymin, zmin, xmax, ymax, zmax] of all vertices, world frame (NaN if empty)."""
        if not self.facades:
            return np.full(6, np.nan)
        P = np.vstack([f.polygon for f in self.facades])
        return np.concatenate([P.min(axis=0), P.max(axis=0)])

    # ---- mesh and closest facade ----------------------------------------------------------------------------
    def mesh(self) -> tuple[FloatArray, np.ndarray, np.ndarray]:
        """Earcut triangle mesh: vertices (V,3) world, triangles (T,3) int64, triangle_facade (T,) int64."""
        if self._mesh is None:
            verts, tris, owner = [], [], []
            off = 0
            for i, f in enumerate(self.facades):
                V, T = triangulate_facade(f)
                verts.append(V); tris.append(T + off); owner.append(np.full(len(T), i, dtype=np.int64))
                off += len(V)
            if verts:
                self._mesh = (np.vstack(verts), np.vstack(tris).astype(np.int64), np.concatenate(owner))
            else:
                self._mesh = (np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros(0, dtype=np.int64))
        return self._mesh

    def _scene(self, kinds: tuple[str, ...] | None):
        key = None if kinds is None else tuple(sorted(set(kinds)))
        if key not in self._scenes:
            from georef_fg._o3d import o3d

            V, T, TF = self.mesh()
            if key is not None:
                sel = np.isin(np.array([f.kind for f in self.facades], dtype=object)[TF], list(key)) \
                    if len(TF) else np.zeros(0, dtype=bool)
                T, TF = T[sel], TF[sel]
            if len(T) == 0:
                self._scenes[key] = (None, T, TF, np.zeros(3))
            else:
                # float32 scene about the mesh centre: sub-mm resolution even for models far from the origin
                off = np.round(0.5 * (V.min(axis=0) + V.max(axis=0)))
                scene = o3d.t.geometry.RaycastingScene()
                scene.add_triangles(o3d.core.Tensor((V - off).astype(np.float32)),
                                    o3d.core.Tensor(T.astype(np.uint32)))
                self._scenes[key] = (scene, T, TF, off)
        return self._scenes[key]

    def prepare_closest(self, kinds: Iterable[str] | None = None) -> None:
        """Build (and cache) the closest-facade scene for these kinds now: imports open3d (seconds on the first
        call) and builds the BVH, so that a later timed `closest_facade` call does not pay for it."""
        self._scene(None if kinds is None else tuple(kinds))

    def first_hit(self, origin_w: ArrayLike, rays_w: ArrayLike) -> FloatArray:
        """Distance (m) along each ray to the first surface of the model (every kind), inf where it hits none.

        origin_w (3,) world m, one origin for all rays; rays_w (N,3) world directions (any length, not zero)."""
        D = np.asarray(rays_w, dtype=float).reshape(-1, 3)
        return self.first_hits(origin_w, D)[0] * np.sqrt(np.einsum("ij,ij->i", D, D))

    def first_hits(self, origin_w: ArrayLike, rays_w: ArrayLike) -> tuple[FloatArray, np.ndarray]:
        """The first surface of the model (every kind) along each ray: s (N,) with the hit at
        origin_w + s_i rays_w[i] (inf: no hit) and its facade index (N,) (-1: no hit). rays_w (N,3) world, m,
        finite and not zero. open3d `RaycastingScene.cast_rays` on the earcut mesh (float32 about the mesh
        centre: sub-mm)."""
        D = np.asarray(rays_w, dtype=float).reshape(-1, 3)
        scene, _, TF, off = self._scene(None)
        if scene is None or D.shape[0] == 0:
            return np.full(D.shape[0], np.inf), np.full(D.shape[0], -1, dtype=np.int64)
        from georef_fg._o3d import o3d

        rays = np.empty((D.shape[0], 6), dtype=np.float32)
        rays[:, :3] = np.asarray(origin_w, dtype=float) - off
        rays[:, 3:] = D
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        s = ans["t_hit"].numpy().astype(float)
        hit = np.isfinite(s)
        facade = np.full(D.shape[0], -1, dtype=np.int64)
        facade[hit] = TF[ans["primitive_ids"].numpy()[hit].astype(np.int64)]
        return s, facade

    def closest_facade(self, points_w: ArrayLike, kinds: Iterable[str] | None = None, refine: bool = True
                       ) -> tuple[np.ndarray, FloatArray, FloatArray]:
        """Closest facade of each point (world frame).

        points_w: (N,3) world points; kinds: restrict to these surface kinds (None = all).
        Returns facade_idx (N,) int64 indices into `self.facades` (-1 if no facade / non-finite point),
        closest (N,3) closest points on the facade polygons (float64, refined on the found triangle),
        dist (N,) Euclidean distances in metres (inf where facade_idx is -1).
        refine=False skips the float64 refinement: closest and dist are then open3d's float32 results
        (sub-mm about the mesh centre); facade_idx is the same either way.
        """
        P = np.asarray(points_w, dtype=float).reshape(-1, 3)
        n = len(P)
        idx = np.full(n, -1, dtype=np.int64)
        closest = np.full((n, 3), np.nan)
        dist = np.full(n, np.inf)
        scene, T, TF, off = self._scene(None if kinds is None else tuple(kinds))
        ok = np.all(np.isfinite(P), axis=1)
        if scene is None or n == 0 or not ok.any():
            return idx, closest, dist
        from georef_fg._o3d import o3d

        Q = P[ok]
        ans = scene.compute_closest_points(o3d.core.Tensor((Q - off).astype(np.float32)))
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        if not refine:
            cp = ans["points"].numpy().astype(float) + off
            idx[ok] = TF[prim]
            closest[ok] = cp
            dist[ok] = np.linalg.norm(Q - cp, axis=1)
            return idx, closest, dist
        V = self.mesh()[0]
        tri = T[prim]
        cp = closest_point_on_triangles(Q, V[tri[:, 0]], V[tri[:, 1]], V[tri[:, 2]])
        idx[ok] = TF[prim]
        closest[ok] = cp
        dist[ok] = np.linalg.norm(Q - cp, axis=1)
        return idx, closest, dist


def build_model(facades: list[Facade], frame: Any = None, crs: Any = None, source: str = "",
                n_buildings: int = 0, n_building_parts: int = 0, surface_ids: list[str] | None = None,
                meta: dict | None = None, orient: bool = True) -> BuildingModel:
    """Wrap facades into a BuildingModel, orienting their normals outward first (see `orient_outward`)."""
    meshes = [triangulate_facade(f) for f in facades]
    if orient:
        facades = orient_outward(facades, meshes)
    model = BuildingModel(facades, frame=frame, crs=crs, source=str(source), n_buildings=n_buildings,
                          n_building_parts=n_building_parts, surface_ids=surface_ids, meta=meta or {})
    # mesh cache from the triangulations we already have
    verts, tris, owner, off = [], [], [], 0
    for i, (V, T) in enumerate(meshes):
        verts.append(V); tris.append(T + off); owner.append(np.full(len(T), i, dtype=np.int64)); off += len(V)
    if verts:
        model._mesh = (np.vstack(verts), np.vstack(tris).astype(np.int64), np.concatenate(owner))
    return model
