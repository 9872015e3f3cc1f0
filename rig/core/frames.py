"""What every camera driver hands the camera node."""

from __future__ import annotations

import math
from typing import Callable

import numpy as np


class RawFrame:
    """One camera frame as a driver hands it to the camera node.

    ``image`` is the (H, W) uint8 pixels; a frame may instead be given ``render``, a function that
    makes them, called once when ``image`` is first read (the virtual bench's frames: the random
    draws are made at exposure, the pixel copying left to whoever needs the pixels, e.g. the
    bench service's frame publisher thread, off the control loop)."""

    __slots__ = ("stamp_ns", "seq", "exposure_ns", "available_ns", "_image", "_render")

    def __init__(self, stamp_ns: int, seq: int, exposure_ns: int, image: np.ndarray | None = None,
                 available_ns: int = 0, *, render: Callable[[], np.ndarray] | None = None) -> None:
        if (image is None) == (render is None):
            raise ValueError("a RawFrame needs its image or a function that renders it (one of them)")
        self.stamp_ns = stamp_ns          # mid-exposure (the driver's best estimate)
        self.seq = seq
        self.exposure_ns = exposure_ns
        self.available_ns = available_ns  # when the frame is available to the camera node (0: when it arrives)
        self._image = image
        self._render = render

    @property
    def image(self) -> np.ndarray:
        if self._image is None:
            self._image, self._render = self._render(), None
        return self._image


def crop_origin(width: int, height: int, cx: float, cy: float, size: int) -> tuple[int, int]:
    """Top-left corner of a ``size`` x ``size`` crop centred on (cx, cy), kept inside the image
    (the centre when (cx, cy) is not finite, e.g. no spot)."""
    if not (math.isfinite(cx) and math.isfinite(cy)):
        cx, cy = (width - 1) / 2, (height - 1) / 2
    x0 = int(min(max(round(cx) - size // 2, 0), width - size))
    y0 = int(min(max(round(cy) - size // 2, 0), height - size))
    return x0, y0
