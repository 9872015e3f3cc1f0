"""What every camera driver hands the camera node."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class RawFrame:
    stamp_ns: int        # mid-exposure (the driver's best estimate)
    seq: int
    exposure_ns: int
    image: np.ndarray    # (H, W) uint8
    available_ns: int = 0   # when the frame is available to the camera node (0: when it arrives)


def crop_origin(width: int, height: int, cx: float, cy: float, size: int) -> tuple[int, int]:
    """Top-left corner of a ``size`` x ``size`` crop centred on (cx, cy), kept inside the image
    (the centre when (cx, cy) is not finite, e.g. no spot)."""
    if not (math.isfinite(cx) and math.isfinite(cy)):
        cx, cy = (width - 1) / 2, (height - 1) / 2
    x0 = int(min(max(round(cx) - size // 2, 0), width - size))
    y0 = int(min(max(round(cy) - size // 2, 0), height - size))
    return x0, y0
