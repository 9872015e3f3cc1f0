"""Synthetic CCD camera for the virtual bench.

Renders 8-bit frames of a single Gaussian laser spot on a flat background with
Gaussian read noise (and optional Poisson shot noise on the spot signal),
clipped to the sensor's saturation level.

Speed is the main design constraint: the simulation renders ~50 frames per
simulated second and runs faster than real time, and generating a full frame
of Gaussian noise costs milliseconds.  So the noise is generated once, at
construction, into a small bank of noisy background frames (slightly larger
than the sensor); each rendered frame is a randomly offset crop of one bank
frame, and the spot is added only inside a patch of about +-5 sigma around its
centre.  All randomness comes from the ``numpy.random.Generator`` passed in,
so the same seed gives byte-identical frame sequences.

Conventions: pixel centres are at integer coordinates, x is the column index,
y the row index.  The spot is point-sampled at pixel centres
(``peak * exp(-r^2 / (2 sigma^2))``), so its intensity centroid is exactly
(cx, cy) -- the reference the centroid accuracy tests rely on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["SyntheticCameraConfig", "SyntheticCamera"]

# Extra rows/columns of every bank frame: each render picks a random offset in
# [0, _BANK_PAD) per axis, which multiplies the number of distinct noise fields
# by _BANK_PAD**2 for a few percent more memory.
_BANK_PAD = 16
# The spot patch extends this many sigmas from the centre; beyond it the spot is
# < 4e-6 of its peak, far below one DN for any 8-bit peak.
_PATCH_SIGMAS = 5.0


@dataclass(frozen=True)
class SyntheticCameraConfig:
    """Sensor and spot model of :class:`SyntheticCamera` (intensities in DN)."""

    width: int = 640
    height: int = 480
    spot_sigma_px: float = 3.0
    spot_peak: float = 200.0  # DN above background at the spot centre
    background: float = 10.0
    read_noise_sigma: float = 2.0  # Gaussian, DN
    shot_noise: bool = False  # Poisson noise on the spot signal
    gain_e_per_dn: float = 1.0  # electrons per DN, used by the shot noise
    saturation: int = 255
    noise_bank_frames: int = 8

    def __post_init__(self) -> None:
        for name in ("width", "height", "saturation", "noise_bank_frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name} must be an int, got {value!r}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"frame size must be positive, got {self.width}x{self.height}")
        if not 1 <= self.saturation <= 255:
            raise ValueError(f"saturation must be in [1, 255] for 8-bit frames, got {self.saturation}")
        if self.noise_bank_frames < 1:
            raise ValueError(f"noise_bank_frames must be >= 1, got {self.noise_bank_frames}")
        if not (math.isfinite(self.spot_sigma_px) and self.spot_sigma_px > 0):
            raise ValueError(f"spot_sigma_px must be finite and > 0, got {self.spot_sigma_px}")
        if not (math.isfinite(self.gain_e_per_dn) and self.gain_e_per_dn > 0):
            raise ValueError(f"gain_e_per_dn must be finite and > 0, got {self.gain_e_per_dn}")
        for name in ("spot_peak", "background", "read_noise_sigma"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")


class SyntheticCamera:
    """Renders synthetic uint8 CCD frames from a pre-generated noise bank.

    Memory: the bank holds ``noise_bank_frames`` float32 and uint8 copies of a
    (height+16) x (width+16) frame, ~13 MB for the default 640x480 x 8.
    """

    def __init__(self, config: SyntheticCameraConfig, rng: np.random.Generator) -> None:
        if not isinstance(rng, np.random.Generator):
            raise TypeError("rng must be a numpy.random.Generator")
        self.config = config
        self._rng = rng
        cfg = config
        shape = (cfg.noise_bank_frames, cfg.height + _BANK_PAD, cfg.width + _BANK_PAD)
        # float32 bank: the unquantised background + read noise, needed so that the
        # spot patch is added before rounding/clipping (same statistics inside and
        # outside the patch).  uint8 bank: the same, quantised, copied as is
        # outside the patch.
        noise = rng.standard_normal(shape, dtype=np.float32)
        noise *= np.float32(cfg.read_noise_sigma)
        noise += np.float32(cfg.background)
        self._bank_f = noise
        self._bank_u8 = self._quantise(noise)
        self._half = int(math.ceil(_PATCH_SIGMAS * cfg.spot_sigma_px))
        self._inv_two_var = 1.0 / (2.0 * cfg.spot_sigma_px**2)
        self.frames_rendered = 0

    # ------------------------------------------------------------------ API

    def render(self, cx: float, cy: float, peak: float | None = None) -> np.ndarray:
        """Full frame, shape (height, width), uint8, with the spot at (cx, cy)."""
        return self.plan(cx, cy, peak)()

    def plan(self, cx: float, cy: float, peak: float | None = None) -> Callable[[], np.ndarray]:
        """:meth:`render`, with the pixels left for later: every random draw of the frame (the
        noise-bank pick, the shot noise) and the spot patch are made now, so the random stream
        is consumed exactly as by :meth:`render`; the returned function copies the background
        and pastes the patch (the bulk of the work, ~0.5 ms for 640x480) whenever it is called,
        giving the same frame. The virtual bench renders a frame off its control loop this way."""
        cfg = self.config
        return self._plan_window(cx, cy, 0, 0, cfg.width, cfg.height, self._peak(peak))

    def render_roi(
        self, cx: float, cy: float, x0: int, y0: int, w: int, h: int, peak: float | None = None
    ) -> np.ndarray:
        """Only the window [x0, x0+w) x [y0, y0+h) of the frame, shape (h, w), uint8.

        (cx, cy) are full-frame coordinates; the window must lie on the sensor.
        Statistics are identical to the same window of :meth:`render`.
        """
        cfg = self.config
        for name, value in (("x0", x0), ("y0", y0), ("w", w), ("h", h)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name} must be an int, got {value!r}")
        if w <= 0 or h <= 0 or x0 < 0 or y0 < 0 or x0 + w > cfg.width or y0 + h > cfg.height:
            raise ValueError(
                f"ROI (x0={x0}, y0={y0}, w={w}, h={h}) is empty or off the {cfg.width}x{cfg.height} sensor"
            )
        return self._plan_window(cx, cy, int(x0), int(y0), int(w), int(h), self._peak(peak))()

    def render_blank(self) -> np.ndarray:
        """Full frame of background and noise only."""
        return self.plan_blank()()

    def plan_blank(self) -> Callable[[], np.ndarray]:
        """:meth:`render_blank` with the pixels left for later (see :meth:`plan`)."""
        cfg = self.config
        k, oy, ox = self._pick()
        return lambda: self._copy_background(k, oy, ox, 0, 0, cfg.width, cfg.height)

    # ------------------------------------------------------------ internals

    def _peak(self, peak: float | None) -> float:
        if peak is None:
            return self.config.spot_peak
        peak = float(peak)
        if not (math.isfinite(peak) and peak >= 0):
            raise ValueError(f"peak must be finite and >= 0, got {peak}")
        return peak

    def _quantise(self, values: np.ndarray) -> np.ndarray:
        out = np.rint(values)
        np.clip(out, 0, self.config.saturation, out=out)
        return out.astype(np.uint8)

    def _pick(self) -> tuple[int, int, int]:
        """The bank frame and offset of the next frame: (bank index, row offset, column offset)."""
        # One draw per frame keeps the rng consumption (hence determinism) simple.
        pick = int(self._rng.integers(0, self.config.noise_bank_frames * _BANK_PAD * _BANK_PAD))
        k, rest = divmod(pick, _BANK_PAD * _BANK_PAD)
        oy, ox = divmod(rest, _BANK_PAD)
        self.frames_rendered += 1
        return k, oy, ox

    def _copy_background(self, k: int, oy: int, ox: int, x0: int, y0: int, w: int, h: int) -> np.ndarray:
        """Copy of a window of bank frame ``k`` at offset (oy, ox)."""
        return self._bank_u8[k, oy + y0 : oy + y0 + h, ox + x0 : ox + x0 + w].copy()  # C-contiguous

    def _plan_window(self, cx: float, cy: float, x0: int, y0: int, w: int, h: int,
                     peak: float) -> Callable[[], np.ndarray]:
        cx = float(cx)
        cy = float(cy)
        if not (math.isfinite(cx) and math.isfinite(cy)):
            raise ValueError(f"spot position must be finite, got ({cx}, {cy})")
        k, oy, ox = self._pick()

        def background() -> np.ndarray:
            return self._copy_background(k, oy, ox, x0, y0, w, h)
        if peak <= 0:
            return background
        # Patch in full-frame pixel indices, intersected with the window; a spot
        # partly or fully off the window just gets clipped or skipped.
        half = self._half
        px0 = max(int(math.floor(cx)) - half, x0)
        px1 = min(int(math.floor(cx)) + half + 2, x0 + w)
        py0 = max(int(math.floor(cy)) - half, y0)
        py1 = min(int(math.floor(cy)) + half + 2, y0 + h)
        if px0 >= px1 or py0 >= py1:
            return background
        # Separable Gaussian: two 1-D exponentials and an outer product.
        gx = np.exp(-((np.arange(px0, px1, dtype=np.float64) - cx) ** 2) * self._inv_two_var)
        gy = np.exp(-((np.arange(py0, py1, dtype=np.float64) - cy) ** 2) * self._inv_two_var)
        spot = np.outer(gy * peak, gx)
        if self.config.shot_noise:
            gain = self.config.gain_e_per_dn
            spot = self._rng.poisson(spot * gain) / gain
        patch = self._quantise(self._bank_f[k, oy + py0 : oy + py1, ox + px0 : ox + px1] + spot)

        def frame() -> np.ndarray:
            out = background()
            out[py0 - y0 : py1 - y0, px0 - x0 : px1 - x0] = patch
            return out
        return frame
