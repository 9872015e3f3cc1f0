"""The camera's calibration: line-of-sight angle <-> pixel position of the spot (shared by the
virtual bench, which renders the spot, and the camera node, which measures it)."""

from __future__ import annotations


class Optics:
    """Line-of-sight angle <-> pixel position of the spot on the CCD."""

    def __init__(self, width: int, height: int, urad_per_px: float) -> None:
        self.cx0 = (width - 1) / 2.0
        self.cy0 = (height - 1) / 2.0
        self.rad_per_px = urad_per_px * 1e-6

    def to_px(self, ex: float, ey: float) -> tuple[float, float]:
        return self.cx0 + ex / self.rad_per_px, self.cy0 + ey / self.rad_per_px

    def to_rad(self, cx: float, cy: float) -> tuple[float, float]:
        return (cx - self.cx0) * self.rad_per_px, (cy - self.cy0) * self.rad_per_px
