"""Digital terrain model: a regular grid of node heights in the world frame (local ENU, metres).

Grid layout: node (r, c) is at x = x0 + c * res, y = y0 + r * res (rows increase northwards, columns
eastwards) with height heights[r, c] (NaN = nodata). Cell (r, c) is the quadrilateral between nodes (r, c)
and (r + 1, c + 1); its id is r * (nx - 1) + c. Heights between nodes are bilinear. A cell's plane is the
least-squares (orthogonal) plane through its 4 nodes, normal pointing up (n_z > 0): this is the plane that
ground points falling into the cell are assigned to.

Two kinds of grids:
- regular in the world frame (`nodes` None; synthetic DTMs, LOCAL frames): x0, y0, resolution_m are world
  coordinates and the nodes are exactly (x0 + c res, y0 + r res, heights[r, c]).
- regular in the project CRS (`nodes` given; every DTM read from a projected CRS): the file grid is rotated
  against the world frame by the meridian convergence and scaled by the projection's scale factor, so its
  nodes are not a regular world grid. `nodes` (ny, nx, 3) holds the exact world coordinates of every file
  node (converted with the LocalFrame, nothing resampled); x0, y0, resolution_m then describe the grid in
  the project CRS, heights = nodes[..., 2]. The surface is the bilinear patch through the 4 world nodes of
  each cell; a world xy query is located by an affine guess and Newton iterations on the patch.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike

from georef_fg.conventions import FloatArray

log = logging.getLogger(__name__)


def _smallest_eigenvector(C: FloatArray) -> FloatArray:
    """(M,3,3) symmetric PSD -> (M,3) unit eigenvectors of the smallest eigenvalue (closed form: Smith's
    trigonometric eigenvalues, the vector as the largest cross product of two rows of C - lambda I; falls back
    to numpy.linalg.eigh where that is ill-conditioned). ~10x faster than a batched eigh."""
    m = np.trace(C, axis1=1, axis2=2) / 3.0
    K = C - m[:, None, None] * np.eye(3)
    q = np.linalg.det(K) / 2.0
    p = np.einsum("mij,mij->m", K, K) / 6.0
    sp = np.sqrt(np.maximum(p, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(p > 0, q / np.maximum(sp, 1e-300) ** 3, 0.0)
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    lam = m + 2.0 * sp * np.cos(phi + 2.0 * np.pi / 3.0)
    B = C - lam[:, None, None] * np.eye(3)
    cands = np.stack([np.cross(B[:, 0], B[:, 1]), np.cross(B[:, 0], B[:, 2]), np.cross(B[:, 1], B[:, 2])], axis=1)
    norms = np.linalg.norm(cands, axis=2)
    k = np.argmax(norms, axis=1)
    idx = np.arange(len(C))
    n = cands[idx, k]
    best = norms[idx, k]
    scale = np.einsum("mij,mij->m", C, C)  # |C|_F^2: cross products of rows scale with it
    weak = ~(best > 1e-10 * np.maximum(scale, 1e-300))
    n = n / np.where(best > 0, best, 1.0)[:, None]
    if weak.any():
        _, vecs = np.linalg.eigh(C[weak])
        n[weak] = vecs[:, :, 0]
    return n


@dataclass(frozen=True, eq=False)
class DTM:
    """Regular grid of NODE heights in the world frame.

    x0, y0: world coordinates (m) of node [0, 0]; resolution_m: node spacing (m);
    heights: (ny, nx) world up-coordinates of the nodes (m), NaN = nodata;
    frame: the LocalFrame that relates the world frame to the project CRS (None: world = file coordinates);
    source: file it was read from (for messages).
    """

    x0: float
    y0: float
    resolution_m: float
    heights: FloatArray
    frame: object | None = None
    source: str = ""
    nodes: FloatArray | None = None
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        h = np.array(self.heights, dtype=float)
        if h.ndim != 2 or h.shape[0] < 2 or h.shape[1] < 2:
            raise ValueError(f"DTM heights must be (ny>=2, nx>=2), got shape {h.shape}")
        if not (np.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise ValueError(f"DTM resolution must be positive, got {self.resolution_m}")
        h[~np.isfinite(h)] = np.nan
        if self.nodes is not None:
            nodes = np.array(self.nodes, dtype=float)
            if nodes.shape != h.shape + (3,):
                raise ValueError(f"DTM nodes must be {h.shape + (3,)}, got {nodes.shape}")
            if not np.all(np.isfinite(nodes[..., :2])):
                raise ValueError("DTM nodes need finite world x, y (also at nodata nodes)")
            nodes[..., 2] = h
            nodes.setflags(write=False)
            object.__setattr__(self, "nodes", nodes)
        h.setflags(write=False)
        object.__setattr__(self, "heights", h)
        object.__setattr__(self, "x0", float(self.x0))
        object.__setattr__(self, "y0", float(self.y0))
        object.__setattr__(self, "resolution_m", float(self.resolution_m))

    def __getstate__(self) -> dict:
        return {"x0": self.x0, "y0": self.y0, "resolution_m": self.resolution_m, "heights": self.heights,
                "frame": self.frame, "source": self.source, "nodes": self.nodes}

    def __setstate__(self, state: dict) -> None:
        for k, v in state.items():
            object.__setattr__(self, k, v)
        object.__setattr__(self, "_cache", {})

    # -- construction -----------------------------------------------------------------------------------
    @staticmethod
    def from_function(func: Callable[[FloatArray, FloatArray], FloatArray], x_range: tuple[float, float],
                      y_range: tuple[float, float], resolution_m: float, frame: object | None = None,
                      source: str = "synthetic") -> "DTM":
        """Sample z = func(x, y) (vectorised, world frame) at nodes x_min, x_min + res, ... <= x_max."""
        nx = int(np.floor((x_range[1] - x_range[0]) / resolution_m + 1e-9)) + 1
        ny = int(np.floor((y_range[1] - y_range[0]) / resolution_m + 1e-9)) + 1
        xs = x_range[0] + resolution_m * np.arange(nx)
        ys = y_range[0] + resolution_m * np.arange(ny)
        X, Y = np.meshgrid(xs, ys)
        return DTM(x_range[0], y_range[0], resolution_m, np.asarray(func(X, Y), dtype=float), frame, source)

    # -- geometry ---------------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx) nodes."""
        return self.heights.shape  # type: ignore[return-value]

    @property
    def n_cells(self) -> int:
        ny, nx = self.shape
        return (ny - 1) * (nx - 1)

    @property
    def is_regular_world_grid(self) -> bool:
        """True when the nodes are the regular world grid (x0 + c res, y0 + r res); False for project grids."""
        return self.nodes is None

    @property
    def xs(self) -> FloatArray:
        """Node x coordinates of the grid (world for a regular world grid, project CRS otherwise)."""
        return self.x0 + self.resolution_m * np.arange(self.shape[1])

    @property
    def ys(self) -> FloatArray:
        return self.y0 + self.resolution_m * np.arange(self.shape[0])

    def bounds(self) -> FloatArray:
        """(6,) [x_min, y_min, z_min, x_max, y_max, z_max] of the nodes, world frame."""
        if self.nodes is not None:
            N = self.nodes
            return np.array([N[..., 0].min(), N[..., 1].min(), np.nanmin(self.heights), N[..., 0].max(),
                             N[..., 1].max(), np.nanmax(self.heights)])
        ny, nx = self.shape
        return np.array([self.x0, self.y0, np.nanmin(self.heights), self.x0 + (nx - 1) * self.resolution_m,
                         self.y0 + (ny - 1) * self.resolution_m, np.nanmax(self.heights)])

    def _locate(self, xy: ArrayLike) -> tuple[FloatArray, FloatArray, np.ndarray, np.ndarray, np.ndarray]:
        """Fractional offsets (u, v) in [0, 1], cell row/col, inside mask for (N,2) points."""
        P = np.asarray(xy, dtype=float).reshape(-1, 2) if np.ndim(xy) == 1 else np.asarray(xy, dtype=float)
        P = P[:, :2]
        if self.nodes is not None:
            return self._locate_warped(P)
        ny, nx = self.shape
        fx = (P[:, 0] - self.x0) / self.resolution_m
        fy = (P[:, 1] - self.y0) / self.resolution_m
        inside = (fx >= 0) & (fx <= nx - 1) & (fy >= 0) & (fy <= ny - 1)  # NaN -> False
        c = np.clip(np.floor(np.where(inside, fx, 0.0)).astype(np.int64), 0, nx - 2)
        r = np.clip(np.floor(np.where(inside, fy, 0.0)).astype(np.int64), 0, ny - 2)
        return fx - c, fy - r, r, c, inside

    def _affine_index(self) -> FloatArray:
        """(3,2) M with [fx, fy] ~= [x, y, 1] @ M: world xy -> fractional (col, row), least squares."""
        if "affine" not in self._cache:
            ny, nx = self.shape
            step_r, step_c = max(1, ny // 50), max(1, nx // 50)
            rr, cc = np.mgrid[0:ny:step_r, 0:nx:step_c]
            rr, cc = rr.ravel(), cc.ravel()
            XY = self.nodes[rr, cc, :2]
            ctr = XY.mean(axis=0)
            A = np.column_stack([XY - ctr, np.ones(len(XY))])
            M, *_ = np.linalg.lstsq(A, np.column_stack([cc, rr]).astype(float), rcond=None)
            self._cache["affine"] = (ctr, M)
        return self._cache["affine"]

    def _corners_xy(self, r: np.ndarray, c: np.ndarray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        if "nodes_xy" not in self._cache:
            self._cache["nodes_xy"] = np.ascontiguousarray(self.nodes[..., :2].reshape(-1, 2))
        XY = self._cache["nodes_xy"]
        nx = self.shape[1]
        k = r * nx + c
        return XY.take(k, axis=0), XY.take(k + 1, axis=0), XY.take(k + nx, axis=0), XY.take(k + nx + 1, axis=0)

    @staticmethod
    def _patch(corners: tuple[FloatArray, ...], u: FloatArray, v: FloatArray
               ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """World xy (N,2) of the bilinear patch at (u, v) and its derivatives d/du, d/dv."""
        p00, p10, p01, p11 = corners
        uu, vv = u[:, None], v[:, None]
        xy = (1 - uu) * (1 - vv) * p00 + uu * (1 - vv) * p10 + (1 - uu) * vv * p01 + uu * vv * p11
        du = (1 - vv) * (p10 - p00) + vv * (p11 - p01)
        dv = (1 - uu) * (p01 - p00) + uu * (p11 - p10)
        return xy, du, dv

    @classmethod
    def _newton(cls, corners: tuple[FloatArray, ...], Q: FloatArray, u: FloatArray, v: FloatArray,
                iterations: int = 2) -> tuple[FloatArray, FloatArray]:
        for _ in range(iterations):
            xy, du, dv = cls._patch(corners, u, v)
            res = Q - xy
            det = du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0]
            u = u + (res[:, 0] * dv[:, 1] - res[:, 1] * dv[:, 0]) / det
            v = v + (du[:, 0] * res[:, 1] - du[:, 1] * res[:, 0]) / det
        return u, v

    def _locate_warped(self, P: FloatArray) -> tuple[FloatArray, FloatArray, np.ndarray, np.ndarray, np.ndarray]:
        """Cell and patch parameters (u, v) of world points on a project grid (affine guess + Newton; the
        patches are near-parallelograms, so 2 steps reach machine precision; points whose guess was in a
        neighbouring cell are moved and solved again)."""
        ny, nx = self.shape
        ctr, M = self._affine_index()
        finite = np.all(np.isfinite(P), axis=1)
        Q = np.where(finite[:, None], P, ctr)
        f = np.column_stack([Q - ctr, np.ones(len(Q))]) @ M
        c = np.clip(np.floor(f[:, 0]).astype(np.int64), 0, nx - 2)
        r = np.clip(np.floor(f[:, 1]).astype(np.int64), 0, ny - 2)
        u, v = self._newton(self._corners_xy(r, c), Q, f[:, 0] - c, f[:, 1] - r)
        todo = np.arange(len(Q))
        for _ in range(3):
            cn = np.clip(c[todo] + np.floor(u[todo]).astype(np.int64), 0, nx - 2)
            rn = np.clip(r[todo] + np.floor(v[todo]).astype(np.int64), 0, ny - 2)
            moved = (cn != c[todo]) | (rn != r[todo])
            if not moved.any():
                break
            todo = todo[moved]
            c[todo], r[todo] = cn[moved], rn[moved]
            uu, vv = self._newton(self._corners_xy(r[todo], c[todo]), Q[todo], np.full(len(todo), 0.5),
                                  np.full(len(todo), 0.5), iterations=3)
            u[todo], v[todo] = uu, vv
        eps = 1e-9
        inside = finite & (u >= -eps) & (u <= 1 + eps) & (v >= -eps) & (v <= 1 + eps)
        return np.clip(u, 0.0, 1.0), np.clip(v, 0.0, 1.0), r, c, inside

    def height(self, xy: ArrayLike) -> FloatArray:
        """(N,2) world xy -> (N,) bilinear height (m); NaN outside the grid or next to a nodata node."""
        u, v, r, c, inside = self._locate(xy)
        H = self.heights
        z = ((1 - u) * (1 - v) * H[r, c] + u * (1 - v) * H[r, c + 1]
             + (1 - u) * v * H[r + 1, c] + u * v * H[r + 1, c + 1])
        return np.where(inside, z, np.nan)

    def height_gradient(self, xy: ArrayLike) -> FloatArray:
        """(N,2) world xy -> (N,2) (dz/dx, dz/dy) of the bilinear surface; NaN outside/nodata."""
        u, v, r, c, inside = self._locate(xy)
        H = self.heights
        dzdu = (1 - v) * (H[r, c + 1] - H[r, c]) + v * (H[r + 1, c + 1] - H[r + 1, c])
        dzdv = (1 - u) * (H[r + 1, c] - H[r, c]) + u * (H[r + 1, c + 1] - H[r, c + 1])
        if self.nodes is None:
            g = np.column_stack([dzdu, dzdv]) / self.resolution_m
        else:  # chain rule through the patch: dz/dxy = [dz/du dz/dv] J^-1, J = [dxy/du dxy/dv]
            _, du, dv = self._patch(self._corners_xy(r, c), u, v)
            det = du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0]
            g = np.column_stack([(dzdu * dv[:, 1] - dzdv * du[:, 1]) / det,
                                 (dzdv * du[:, 0] - dzdu * dv[:, 0]) / det])
        g[~inside] = np.nan
        return g

    def _valid_cells(self) -> np.ndarray:
        """(ny-1, nx-1) bool: all 4 nodes of the cell have a height."""
        if "valid" not in self._cache:
            ok = np.isfinite(self.heights)
            self._cache["valid"] = ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:]
        return self._cache["valid"]

    def cell_id(self, xy: ArrayLike) -> np.ndarray:
        """(N,2) world xy -> (N,) int64 cell id r * (nx - 1) + c; -1 outside or for a cell with nodata."""
        _, _, r, c, inside = self._locate(xy)
        ok = inside & self._valid_cells()[r, c]
        return np.where(ok, r * (self.shape[1] - 1) + c, -1).astype(np.int64)

    def cell_corners(self, cell_ids: ArrayLike) -> FloatArray:
        """(M,) cell ids -> (M,4,3) world nodes (r,c), (r,c+1), (r+1,c+1), (r+1,c) (counter-clockwise)."""
        ids = np.asarray(cell_ids, dtype=np.int64).reshape(-1)
        ny, nx = self.shape
        if np.any((ids < 0) | (ids >= self.n_cells)):
            raise ValueError("cell id out of range (-1 means 'no cell': filter those out first)")
        r, c = np.divmod(ids, nx - 1)
        rr = np.stack([r, r, r + 1, r + 1], axis=1)
        cc = np.stack([c, c + 1, c + 1, c], axis=1)
        if self.nodes is not None:
            return self.nodes[rr, cc]
        return np.stack([self.x0 + cc * self.resolution_m, self.y0 + rr * self.resolution_m,
                         self.heights[rr, cc]], axis=2)

    def cell_planes(self, cell_ids: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(M,) cell ids -> (normals (M,3) unit with n_z > 0, d (M,)): least-squares plane n.p - d = 0 of the
        cell's 4 nodes (orthogonal fit, world frame). Cells with nodata give NaN."""
        P = self.cell_corners(cell_ids)
        centroid = P.mean(axis=1)
        Q = P - centroid[:, None, :]
        C = np.einsum("mki,mkj->mij", Q, Q)
        bad = ~np.all(np.isfinite(C.reshape(len(C), -1)), axis=1)
        C[bad] = np.diag([2.0, 1.0, 0.0])
        n = _smallest_eigenvector(C)
        n = n * np.where(n[:, 2] < 0, -1.0, 1.0)[:, None]
        d = np.einsum("mi,mi->m", n, centroid)
        n[bad] = np.nan
        d[bad] = np.nan
        return n, d

    def mesh_with_cells(self) -> tuple[FloatArray, np.ndarray, np.ndarray]:
        """(vertices (V,3) world, triangles (T,3) int, triangle_cell (T,) cell id); two counter-clockwise
        (upward-facing) triangles per valid cell; nodata nodes are left out. Cached."""
        if "mesh" not in self._cache:
            ny, nx = self.shape
            ok = np.isfinite(self.heights)
            index = np.full((ny, nx), -1, dtype=np.int64)
            index[ok] = np.arange(int(ok.sum()))
            verts = self.nodes_world().reshape(ny, nx, 3)[ok]
            r, c = np.nonzero(self._valid_cells())
            a, b = index[r, c], index[r, c + 1]
            e, f = index[r + 1, c + 1], index[r + 1, c]
            tris = np.concatenate([np.stack([a, b, e], axis=1), np.stack([a, e, f], axis=1)])
            cid = r * (nx - 1) + c
            tri_cell = np.concatenate([cid, cid])
            order = np.argsort(tri_cell, kind="stable")
            self._cache["mesh"] = (verts, tris[order], tri_cell[order])
        return self._cache["mesh"]

    def mesh(self) -> tuple[FloatArray, np.ndarray]:
        """(vertices (V,3) world, triangles (T,3) int): two upward-facing triangles per valid cell."""
        v, t, _ = self.mesh_with_cells()
        return v, t

    def nodes_world(self) -> FloatArray:
        """(ny*nx, 3) all node coordinates (world), row-major; NaN heights kept."""
        if self.nodes is not None:
            return self.nodes.reshape(-1, 3).copy()
        X, Y = np.meshgrid(self.xs, self.ys)
        return np.column_stack([X.ravel(), Y.ravel(), self.heights.ravel()])

    def __repr__(self) -> str:
        ny, nx = self.shape
        kind = "world grid" if self.nodes is None else "project grid"
        return (f"DTM({ny}x{nx} nodes, {self.resolution_m:g} m {kind}, x0={self.x0:.3f}, y0={self.y0:.3f}, "
                f"source={self.source!r})")


__all__ = ["DTM"]
