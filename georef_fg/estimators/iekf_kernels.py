"""numba kernels of the IEKF iteration (georef_fg.estimators.iekf; its numpy code is the reference, see
tests/test_iekf_kernels.py).

`fixed_normal_equations` accumulates, for the point rows on fixed (model / DTM) planes, the 7x7 matrix E^T E of
the whitened rows E_i = [A_pose,i | h_i] / sigma_i without forming E: A_pose,i = [n_i^T, n_i^T dR_j p_b,i]
(dimensionless for t, metres per radian for theta), h_i = n_i^T (t + R p_b,i) - d_i (m), world frame.
"""
from __future__ import annotations

import numpy as np

from georef_fg._numba import njit

__all__ = ["fixed_normal_equations", "warm_up"]


@njit
def fixed_normal_equations(np9w: np.ndarray, nw: np.ndarray, offw: np.ndarray, t: np.ndarray, M9: np.ndarray
                           ) -> np.ndarray:
    """JJ7 (7,7) = E^T E with E (N,7) = _FixedRows.whitened(t, M9): np9w (N,9) = whitened n (x) p_b rows,
    nw (N,>=3) whitened normals in its first three columns (the _FixedRows.E buffer), offw (N,) whitened offsets (m), t (3,) m, M9 (9,4) = iekf.rotation_jacobian9."""
    N = np9w.shape[0]
    JJ = np.zeros((7, 7))
    e = np.empty(7)
    for i in range(N):
        for k in range(4):
            acc = 0.0
            for a in range(9):
                acc += np9w[i, a] * M9[a, k]
            if k == 0:
                g0 = acc
            else:
                e[2 + k] = acc
        e[0], e[1], e[2] = nw[i, 0], nw[i, 1], nw[i, 2]
        e[6] = e[0] * t[0] + e[1] * t[1] + e[2] * t[2] + g0 - offw[i]
        for r in range(7):
            er = e[r]
            for c in range(r, 7):
                JJ[r, c] += er * e[c]
    for r in range(7):
        for c in range(r):
            JJ[r, c] = JJ[c, r]
    return JJ


def warm_up() -> None:
    """Compile (or load from the cache) the kernels with the argument types the IEKF uses."""
    fixed_normal_equations(np.zeros((2, 9)), np.zeros((2, 7)), np.zeros(2), np.zeros(3), np.zeros((9, 4)))
