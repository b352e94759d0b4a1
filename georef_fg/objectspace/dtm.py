"""Digital terrain model: a regular grid of node heights in the world frame (local ENU, metres).

Grid layout: node (r, c) is at x = x0 + c * res, y = y0 + r * res (rows increase northwards, columns
eastwards) with height heights[r, c] (NaN = nodata). Cell (r, c) is the square between nodes (r, c) and
(r + 1, c + 1); its id is r * (nx - 1) + c. Heights between nodes are bilinear. A cell's plane is the
least-squares (orthogonal) plane through its 4 nodes, normal pointing up (n_z > 0): this is the plane that
ground points falling into the cell are assigned to.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike

from georef_fg.conventions import FloatArray

log = logging.getLogger(__name__)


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
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        h = np.array(self.heights, dtype=float)
        if h.ndim != 2 or h.shape[0] < 2 or h.shape[1] < 2:
            raise ValueError(f"DTM heights must be (ny>=2, nx>=2), got shape {h.shape}")
        if not (np.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise ValueError(f"DTM resolution must be positive, got {self.resolution_m}")
        h[~np.isfinite(h)] = np.nan
        h.setflags(write=False)
        object.__setattr__(self, "heights", h)
        object.__setattr__(self, "x0", float(self.x0))
        object.__setattr__(self, "y0", float(self.y0))
        object.__setattr__(self, "resolution_m", float(self.resolution_m))

    def __getstate__(self) -> dict:
        return {"x0": self.x0, "y0": self.y0, "resolution_m": self.resolution_m, "heights": self.heights,
                "frame": self.frame, "source": self.source}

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
    def xs(self) -> FloatArray:
        return self.x0 + self.resolution_m * np.arange(self.shape[1])

    @property
    def ys(self) -> FloatArray:
        return self.y0 + self.resolution_m * np.arange(self.shape[0])

    def bounds(self) -> FloatArray:
        """(6,) [x_min, y_min, z_min, x_max, y_max, z_max] of the nodes, world frame."""
        ny, nx = self.shape
        return np.array([self.x0, self.y0, np.nanmin(self.heights), self.x0 + (nx - 1) * self.resolution_m,
                         self.y0 + (ny - 1) * self.resolution_m, np.nanmax(self.heights)])

    def _locate(self, xy: ArrayLike) -> tuple[FloatArray, FloatArray, np.ndarray, np.ndarray, np.ndarray]:
        """Fractional offsets (u, v) in [0, 1], cell row/col, inside mask for (N,2) points."""
        P = np.asarray(xy, dtype=float).reshape(-1, 2) if np.ndim(xy) == 1 else np.asarray(xy, dtype=float)
        ny, nx = self.shape
        fx = (P[:, 0] - self.x0) / self.resolution_m
        fy = (P[:, 1] - self.y0) / self.resolution_m
        inside = (fx >= 0) & (fx <= nx - 1) & (fy >= 0) & (fy <= ny - 1)  # NaN -> False
        c = np.clip(np.floor(np.where(inside, fx, 0.0)).astype(np.int64), 0, nx - 2)
        r = np.clip(np.floor(np.where(inside, fy, 0.0)).astype(np.int64), 0, ny - 2)
        return fx - c, fy - r, r, c, inside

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
        g = np.column_stack([dzdu, dzdv]) / self.resolution_m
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
        C[bad] = np.eye(3)
        _, vecs = np.linalg.eigh(C)
        n = vecs[:, :, 0]
        n = n * np.where(n[:, 2] < 0, -1.0, 1.0)[:, None]
        n /= np.linalg.norm(n, axis=1, keepdims=True)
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
            X, Y = np.meshgrid(self.xs, self.ys)
            verts = np.column_stack([X[ok], Y[ok], self.heights[ok]])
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
        X, Y = np.meshgrid(self.xs, self.ys)
        return np.column_stack([X.ravel(), Y.ravel(), self.heights.ravel()])

    def __repr__(self) -> str:
        ny, nx = self.shape
        return (f"DTM({ny}x{nx} nodes, {self.resolution_m:g} m, x0={self.x0:.3f}, y0={self.y0:.3f}, "
                f"source={self.source!r})")


__all__ = ["DTM"]
