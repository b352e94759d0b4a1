"""The one place that imports numba (optional dependency).

`NUMBA_AVAILABLE` tells whether numba is importable; `njit` is `numba.njit(cache=True)` (compiled machine code
cached in __pycache__) or, without numba, a decorator that returns the plain Python function, so kernel modules
import without numba (callers then use their numpy reference path, see `use_kernels`).
Environment variable GEOREF_FG_NO_NUMBA=1 disables the kernels (reference path everywhere).
"""
from __future__ import annotations

import os
from typing import Any, Callable

import numpy as np

try:  # pragma: no cover - depends on the environment
    if os.environ.get("GEOREF_FG_NO_NUMBA", "") not in ("", "0"):
        raise ImportError("disabled by GEOREF_FG_NO_NUMBA")
    import numba as _numba

    NUMBA_AVAILABLE = True
except ImportError:  # pragma: no cover
    _numba = None
    NUMBA_AVAILABLE = False

__all__ = ["NUMBA_AVAILABLE", "njit", "use_kernels", "kernel_array"]


def njit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """numba.njit(cache=True, nogil=True)(fn), or fn itself without numba."""
    if _numba is None:
        return fn
    return _numba.njit(cache=True, nogil=True)(fn)


def use_kernels(requested: bool | None) -> bool:
    """Whether to run the numba kernels: `requested` (None = default: yes if numba is available); asking for
    kernels without numba falls back to the reference path."""
    if requested is None:
        return NUMBA_AVAILABLE
    return bool(requested) and NUMBA_AVAILABLE


def kernel_array(a: Any, dtype: Any = np.float64) -> np.ndarray:
    """`a` as a C-contiguous, writable array of `dtype`, the argument type the kernels are compiled for in their
    warm-ups (a read-only or strided array would make numba compile another specialisation inside a timed
    call); no copy when `a` already is one."""
    out = np.ascontiguousarray(a, dtype=dtype)
    return out if out.flags.writeable else out.copy()
