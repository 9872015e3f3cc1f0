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
