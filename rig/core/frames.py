"""What every camera driver hands the camera node."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class RawFrame:
    stamp_ns: int        # mid-exposure (the driver's best estimate)
    seq: int
    exposure_ns: int
    image: np.ndarray    # (H, W) uint8
    available_ns: int = 0   # when the frame is available to the camera node (0: when it arrives)
