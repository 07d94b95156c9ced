"""Import Open3D on machines without the system libusb-1.0.

Open3D's Linux wheel links `libusb-1.0.so.0` (for its RealSense support) and fails to
import where the system library is absent (`ImportError: libusb-1.0.so.0`). The
`libusb-package` wheel ships a copy; loading it with RTLD_GLOBAL first satisfies the
dependency without root. Always import Open3D through `import_open3d()`.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.lru_cache(maxsize=1)
def import_open3d():
    """Return the `open3d` module, preloading libusb from `libusb-package` if needed."""
    if ctypes.util.find_library("usb-1.0") is None:
        try:
            import libusb_package

            path = libusb_package.get_library_path()
            if path is not None:
                ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
        except ImportError:  # pragma: no cover - libusb-package is a dependency
            pass
    import open3d

    return open3d
