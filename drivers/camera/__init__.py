"""Camera drivers, chosen by name (``services.camera_driver``): ``virtual`` (frames streamed by the
virtual bench over Zenoh) and ``opencv`` (``cv2.VideoCapture`` on a V4L2 device or a video file).

A driver is polled by the camera service's host every tick and returns the frames that arrived
as :class:`drivers.camera.base.RawFrame`.
"""

from __future__ import annotations

from typing import Any

DRIVERS = ("virtual", "opencv")


def open_camera(name: str, **kwargs: Any):
    if name == "virtual":
        from drivers.camera.virtual import VirtualCamera

        return VirtualCamera(**kwargs)
    if name == "opencv":
        from drivers.camera.opencv import OpenCvCamera

        return OpenCvCamera(**kwargs)
    raise ValueError(f"unknown camera driver {name!r} (valid: {', '.join(DRIVERS)})")
