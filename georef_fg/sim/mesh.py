"""Triangle-mesh building blocks of the true world: triangle labels, the MeshBuilder, small solids.

World frame (local ENU, metres); labels are per triangle (plots, diagnostics: which object a point hit).
"""
from __future__ import annotations

import math

import numpy as np

from georef_fg.conventions import FloatArray

# labels of true-mesh triangles (for plots and diagnostics)
(LABEL_TERRAIN, LABEL_WALL, LABEL_ROOF, LABEL_DETAIL, LABEL_CLUTTER, LABEL_VEGETATION, LABEL_INTERIOR,
 LABEL_UNMODELLED) = range(8)
LABEL_NAMES = ("terrain", "wall", "roof", "detail", "clutter", "vegetation", "interior", "unmodelled")
_Z = np.array([0.0, 0.0, 1.0])



class MeshBuilder:
    """Accumulates triangles with labels."""

    def __init__(self) -> None:
        self._v: list[FloatArray] = []
        self._t: list[np.ndarray] = []
        self._l: list[np.ndarray] = []
        self._n = 0

    def add(self, vertices: FloatArray, triangles: np.ndarray, label: int) -> None:
        v = np.asarray(vertices, dtype=float).reshape(-1, 3)
        t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        if len(t) == 0:
            return
        self._v.append(v)
        self._t.append(t + self._n)
        self._l.append(np.full(len(t), label, dtype=np.uint8))
        self._n += len(v)

    def quad(self, p0, p1, p2, p3, label: int) -> None:
        self.add(np.array([p0, p1, p2, p3]), np.array([[0, 1, 2], [0, 2, 3]]), label)

    def box(self, center, axes: FloatArray, half: FloatArray, label: int) -> None:
        """Oriented box: axes (3,3) rows = unit axes, half (3,) half sizes."""
        c = np.asarray(center, float)
        A = np.asarray(axes, float) * np.asarray(half, float)[:, None]
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        v = c + signs @ A
        t = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
        self.add(v, t, label)

    def build(self) -> tuple[FloatArray, np.ndarray, np.ndarray]:
        if not self._v:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.uint8)
        return (np.concatenate(self._v), np.concatenate(self._t).astype(np.int32), np.concatenate(self._l))


def _lift(xy: FloatArray, z: float) -> FloatArray:
    return np.array([xy[0], xy[1], z], dtype=float)



def _rotation_about(axis: FloatArray, angle: float) -> FloatArray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)



def prism(mb: MeshBuilder, base: FloatArray, height: float, radius: float, label: int, sides: int = 6) -> None:
    """A vertical prism (trunk, post) with its base centre at `base` (closed top)."""
    a = 2 * math.pi * np.arange(sides) / sides
    ring = np.column_stack([radius * np.cos(a), radius * np.sin(a), np.zeros(sides)])
    v = np.concatenate([base + ring, base + ring + _Z * height, [np.asarray(base, float) + _Z * height]])
    i = np.arange(sides)
    j = (i + 1) % sides
    t = np.concatenate([np.column_stack([i, j, j + sides]), np.column_stack([i, j + sides, i + sides]),
                        np.column_stack([i + sides, j + sides, np.full(sides, 2 * sides)])])
    mb.add(v, t, label)
