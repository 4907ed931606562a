"""Import Open3D with its one native dependency satisfied.

Open3D's pybind module links ``libusb-1.0.so.0``. Where the system lacks it (no Debian ``libusb-1.0-0``),
the copy shipped by the ``libusb-package`` wheel is loaded first, so a plain ``pip install`` suffices.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from types import ModuleType


def _ensure_libusb() -> None:
    if ctypes.util.find_library("usb-1.0"):
        return
    import libusb_package

    path = libusb_package.get_library_path()
    if path is None:
        raise ImportError("open3d needs libusb-1.0: install the Debian package libusb-1.0-0 or libusb-package")
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)


def open3d() -> ModuleType:
    """Return the ``open3d`` module."""
    _ensure_libusb()
    import open3d as o3d

    return o3d
