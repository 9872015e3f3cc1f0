"""Camera drivers, chosen by name (``services.camera_driver``), like python-can's ``interface=``:

==========  ===================================================================================
``virtual``  frames streamed by the virtual bench over Zenoh (:mod:`drivers.camera.virtual`)
``opencv``   ``cv2.VideoCapture`` on a V4L2 device or a video file (:mod:`drivers.camera.opencv`)
==========  ===================================================================================

A driver is a :class:`rig.core.node.Link`: the camera service's host polls it every wake-up and
it returns the frames that arrived as :class:`rig.core.frames.RawFrame`; ``rejected`` counts what
it refused, ``dropped`` what it could not keep. A new backend is one module and one line here.
"""

from __future__ import annotations

import importlib
from typing import Any

# name -> "module:Class", imported only when opened (OpenCV is not loaded by a virtual rig).
BACKENDS: dict[str, str] = {
    "virtual": "drivers.camera.virtual:VirtualCamera",
    "opencv": "drivers.camera.opencv:OpenCvCamera",
}
DRIVERS = tuple(BACKENDS)


def open_camera(name: str, **kwargs: Any):
    """Open camera backend ``name``; ValueError for an unknown name, OSError if the device fails."""
    if name not in BACKENDS:
        raise ValueError(f"unknown camera driver {name!r} (valid: {', '.join(DRIVERS)})")
    module, cls = BACKENDS[name].split(":")
    return getattr(importlib.import_module(module), cls)(**kwargs)
