"""The one place that imports open3d.

Every open3d 0.20 wheel needs libusb-1.0.so.0 at import time; the pip package `libusb-package` ships it.
We preload it with RTLD_GLOBAL so that no system package is needed. Import open3d as
`from georef_fg._o3d import o3d` everywhere else.
"""
from __future__ import annotations

import ctypes

try:
    import libusb_package

    _path = libusb_package.get_library_path()
    if _path is not None:
        ctypes.CDLL(str(_path), mode=ctypes.RTLD_GLOBAL)
except (ImportError, OSError):  # pragma: no cover - system libusb may still be present
    pass

import open3d as o3d  # noqa: E402

__all__ = ["o3d"]
