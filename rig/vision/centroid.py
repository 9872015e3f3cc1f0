"""Laser-spot centroiding on CCD frames with OpenCV.

Pure functions and a small stateful tracker: no I/O, no clocks, no globals.

Estimator (``centroid``):

1. Background and noise are estimated from a 2-pixel ring along the border of
   the measurement window (the spot is normally well inside it): median and
   IQR / 1.349, both interpolated over the integer histogram so that 8-bit
   quantisation does not make the noise estimate jump between 1.48 and 2.97 DN
   as a plain MAD does at sigma 2.
2. Threshold ``thr = background + threshold_sigma * noise`` (or a fixed,
   absolute ``threshold_dn``); the binary mask ``I > thr`` is split into
   8-connected blobs with ``cv2.connectedComponentsWithStats``.
3. The centroid is the first moment of the threshold-SUBTRACTED intensity
   ``max(I - thr, 0)`` over the main blob only (``cv2.moments`` on float32).
   Subtracting the threshold makes the weights go to zero continuously at the
   blob edge, so a symmetric spot is cut symmetrically and the estimate is
   unbiased; a plain ``THRESH_TOZERO`` keeps a step of height ``thr`` at the
   edge whose pixelation wobbles the centroid.

The function never returns a wrong number: every condition that would bias or
corrupt the estimate (no spot, saturation, a second comparable blob, a spot cut
by the frame border, an unusable frame) is reported as a status with NaN
coordinates.  When the blob is cut by a window border that is *not* the frame
border, the window is moved onto the blob and the measurement repeated
(iterative windowing), so a caller's approximate ROI is enough.

Coordinates: pixel centres at integers, x = column, y = row, always reported in
full-frame pixels; a cropped frame is described by its ``origin`` (x0, y0) in
the full frame, and ROIs are given as full-frame (x0, y0, w, h).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from rig.core import messages as m

# The windows centroided here are small: OpenCV's thread pool gains nothing on them, and its
# workers spin on the other core, which the log writer (in-process) or the rig's other services
# need (bench/bench_trial.py: 0.4-0.6 s of CPU per 10 s trial). One thread; results unchanged.
cv2.setNumThreads(1)

__all__ = ["SpotStatus", "CentroidConfig", "CentroidResult", "centroid", "RoiTracker"]

Roi = tuple[int, int, int, int]

# IQR of a unit Gaussian: sigma = IQR / 1.349.
_IQR_TO_SIGMA = 1.0 / 1.3489795
# Floor of the noise estimate (DN): below it the threshold would sit on the
# background's quantisation steps (noise-free synthetic frames, dark frames).
_MIN_NOISE_DN = 0.5
_NAN = float("nan")

# The one status enum of the schema: BoresightError.status carries it as is.
SpotStatus = m.SpotStatus


@dataclass(frozen=True)
class CentroidConfig:
    """Thresholds and limits of :func:`centroid` and :class:`RoiTracker` (DN, pixels)."""

    threshold_sigma: float = 5.0  # threshold = background + this * robust noise
    threshold_dn: float | None = None  # fixed absolute threshold (DN), overrides the above
    min_peak_dn: float = 20.0  # peak above background needed to call it a spot
    saturation: int = 255
    max_saturated_pixels: int = 3  # more pixels >= saturation -> SATURATED
    roi_size: int = 64  # tracking window (square)
    min_blob_area: int = 3  # smaller connected components are noise
    second_blob_ratio: float = 0.3  # other blob peak > ratio * main peak -> MULTIPLE_BLOBS
    border_width: int = 2  # ring used for the background / noise estimate
    max_recentre: int = 2  # window moves allowed when the blob is cut by the window
    search_downsample: int = 4  # block-average factor (power of 2) of the coarse search

    def __post_init__(self) -> None:
        def check_int(name: str, low: int) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}")

        for name, low in (
            ("saturation", 1),
            ("max_saturated_pixels", 0),
            ("roi_size", 8),
            ("min_blob_area", 1),
            ("border_width", 1),
            ("max_recentre", 0),
            ("search_downsample", 1),
        ):
            check_int(name, low)
        if self.search_downsample & (self.search_downsample - 1):
            raise ValueError(f"search_downsample must be a power of 2, got {self.search_downsample}")
        if not (math.isfinite(self.threshold_sigma) and self.threshold_sigma > 0):
            raise ValueError(f"threshold_sigma must be finite and > 0, got {self.threshold_sigma}")
        if self.threshold_dn is not None and not math.isfinite(self.threshold_dn):
            raise ValueError(f"threshold_dn must be finite or None, got {self.threshold_dn}")
        if not (math.isfinite(self.min_peak_dn) and self.min_peak_dn > 0):
            raise ValueError(f"min_peak_dn must be finite and > 0, got {self.min_peak_dn}")
        if not (math.isfinite(self.second_blob_ratio) and 0 < self.second_blob_ratio <= 1):
            raise ValueError(f"second_blob_ratio must be in (0, 1], got {self.second_blob_ratio}")


@dataclass(frozen=True)
class CentroidResult:
    """Outcome of one measurement.  cx, cy are NaN unless status is OK."""

    status: SpotStatus
    cx: float  # full-frame pixels
    cy: float
    peak_dn: float  # spot peak above background if OK, else brightest window pixel (NaN: not measured)
    n_pixels: int  # pixels of the main blob
    n_blobs: int  # blobs of at least min_blob_area pixels in the window
    roi: Roi  # window actually measured, full-frame (x0, y0, w, h)
    background_dn: float = _NAN
    threshold_dn: float = _NAN

    @property
    def ok(self) -> bool:
        return self.status == SpotStatus.OK


# ---------------------------------------------------------------- helpers


def _as_int(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an int, got {value!r}")
    return int(value)


def _parse_origin(origin: tuple[int, int]) -> tuple[int, int]:
    try:
        ox, oy = origin
    except (TypeError, ValueError):
        raise ValueError(f"origin must be (x0, y0), got {origin!r}") from None
    return _as_int(ox, "origin x0"), _as_int(oy, "origin y0")


def _frame_ok(frame: object) -> bool:
    return (
        isinstance(frame, np.ndarray)
        and frame.ndim == 2
        and frame.size > 0
        and frame.dtype in (np.uint8, np.uint16)
    )


def _failed(status: SpotStatus, roi: Roi, peak: float = _NAN, n_blobs: int = 0,
            bg: float = _NAN, thr: float = _NAN) -> CentroidResult:
    return CentroidResult(status, _NAN, _NAN, peak, 0, n_blobs, roi, bg, thr)


def _grouped_quantiles(hist: np.ndarray, qs: np.ndarray) -> list[float]:
    """Quantiles of integer data, interpolated within each integer's [k-0.5, k+0.5) bin."""
    cum = hist.cumsum()
    target = qs * float(cum[-1])
    ks = cum.searchsorted(target, side="left")
    # Scalar arithmetic on the three picks: cheaper than fancy indexing for n=3.
    out = []
    for k, t in zip(ks.tolist(), target.tolist()):
        n_k = int(hist[k])
        out.append(k - 0.5 + (t - (int(cum[k]) - n_k)) / n_k)
    return out


_QS = np.array([0.25, 0.5, 0.75])


def _background_noise(win: np.ndarray, b: int) -> tuple[float, float]:
    """Robust (background, noise sigma) of the window's border ring of width b."""
    h, w = win.shape
    if h <= 2 * b or w <= 2 * b:
        ring = win.ravel()
    else:
        ring = np.concatenate(
            (win[:b].ravel(), win[-b:].ravel(), win[b:-b, :b].ravel(), win[b:-b, -b:].ravel())
        )
    # Histogram from the ring minimum keeps it short for uint16 data too.
    lo = int(ring.min())
    q25, q50, q75 = _grouped_quantiles(np.bincount(ring - ring.dtype.type(lo)), _QS)
    return q50 + lo, max((q75 - q25) * _IQR_TO_SIGMA, _MIN_NOISE_DN)


def _clamp_window(cx: float, cy: float, w: int, h: int, fw: int, fh: int) -> tuple[int, int]:
    """Top-left (local) of a w x h window centred on (cx, cy), kept inside the frame."""
    x0 = int(round(cx - (w - 1) / 2.0))
    y0 = int(round(cy - (h - 1) / 2.0))
    return min(max(x0, 0), fw - w), min(max(y0, 0), fh - h)


def _measure(frame: np.ndarray, cfg: CentroidConfig, x0: int, y0: int, ww: int, wh: int,
             ox: int, oy: int) -> CentroidResult:
    """Centroid in the local window (x0, y0, ww, wh) of a validated frame."""
    fh, fw = frame.shape
    for attempt in range(cfg.max_recentre + 1):
        roi = (x0 + ox, y0 + oy, ww, wh)
        win = frame[y0 : y0 + wh, x0 : x0 + ww]
        bg, noise = _background_noise(win, cfg.border_width)
        thr = cfg.threshold_dn if cfg.threshold_dn is not None else bg + cfg.threshold_sigma * noise
        _, maxval, _, maxloc = cv2.minMaxLoc(win)
        peak = maxval - bg
        if peak < cfg.min_peak_dn or maxval <= thr:
            return _failed(SpotStatus.NO_SPOT, roi, peak, 0, bg, thr)

        # Integer pixels: I > thr  <=>  I > floor(thr); comparing with an int avoids
        # numpy casting the whole window to float (10x slower on a full frame).
        level = math.floor(thr)
        if level < 0:
            mask = np.ones(win.shape, np.uint8)
        else:
            mask = (win > level).view(np.uint8)
        # Label only the bounding box of the above-threshold pixels: the stats pass of
        # connectedComponentsWithStats costs ~0.7 ms on a full 640x480 mask.
        cx0, cy0, cw, ch = cv2.boundingRect(mask)
        if cw == 0:
            return _failed(SpotStatus.NO_SPOT, roi, peak, 0, bg, thr)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(
            mask[cy0 : cy0 + ch, cx0 : cx0 + cw], connectivity=8, ltype=cv2.CV_32S
        )
        stats[:, cv2.CC_STAT_LEFT] += cx0  # stats in window coordinates from here on
        stats[:, cv2.CC_STAT_TOP] += cy0
        areas = stats[:, cv2.CC_STAT_AREA]
        big = [lab for lab in range(1, n) if areas[lab] >= cfg.min_blob_area]
        n_blobs = len(big)
        if n_blobs == 0:
            return _failed(SpotStatus.NO_SPOT, roi, peak, 0, bg, thr)

        # Saturation is checked after the blob count only so that n_blobs is reported.
        if maxval >= cfg.saturation:
            n_sat = int(np.count_nonzero(win >= cfg.saturation))
            if n_sat > cfg.max_saturated_pixels:
                return _failed(SpotStatus.SATURATED, roi, peak, n_blobs, bg, thr)

        # Peak of every significant blob; the brightest is the spot.
        my, mx = maxloc[1] - cy0, maxloc[0] - cx0
        label_at_max = int(labels[my, mx]) if 0 <= my < ch and 0 <= mx < cw else 0
        peaks: dict[int, float] = {}
        for lab in big:
            if lab == label_at_max:
                peaks[lab] = maxval
            else:
                bx, by, bw, bh = stats[lab, :4]
                lab_box = labels[by - cy0 : by - cy0 + bh, bx - cx0 : bx - cx0 + bw]
                peaks[lab] = float(win[by : by + bh, bx : bx + bw][lab_box == lab].max())
        main = max(peaks, key=peaks.__getitem__)
        main_peak = peaks[main] - bg
        if main_peak < cfg.min_peak_dn:  # the window maximum was an isolated hot pixel
            return _failed(SpotStatus.NO_SPOT, roi, peak, n_blobs, bg, thr)
        limit = bg + cfg.second_blob_ratio * main_peak
        if any(p > limit for lab, p in peaks.items() if lab != main):
            return _failed(SpotStatus.MULTIPLE_BLOBS, roi, peak, n_blobs, bg, thr)

        bx, by, bw, bh = (int(v) for v in stats[main, :4])
        n_pix = int(areas[main])
        # Which window sides does the blob touch, and is that side the frame border?
        cut_frame = (
            (bx == 0 and x0 == 0)
            or (by == 0 and y0 == 0)
            or (bx + bw == ww and x0 + ww == fw)
            or (by + bh == wh and y0 + wh == fh)
        )
        cut_window = bx == 0 or by == 0 or bx + bw == ww or by + bh == wh
        if cut_frame:
            return _failed(SpotStatus.EDGE, roi, peak, n_blobs, bg, thr)
        if cut_window:
            # Move the window onto the blob and measure again.
            nx0, ny0 = _clamp_window(x0 + bx + (bw - 1) / 2.0, y0 + by + (bh - 1) / 2.0, ww, wh, fw, fh)
            if attempt == cfg.max_recentre or bw >= ww or bh >= wh or (nx0, ny0) == (x0, y0):
                return _failed(SpotStatus.EDGE, roi, peak, n_blobs, bg, thr)
            x0, y0 = nx0, ny0
            continue

        # Threshold-subtracted weights over the main blob's bounding box only.
        lab_box = labels[by - cy0 : by - cy0 + bh, bx - cx0 : bx - cx0 + bw]
        weights = (win[by : by + bh, bx : bx + bw].astype(np.float32) - np.float32(thr)) * (lab_box == main)
        m = cv2.moments(weights)
        if not m["m00"] > 0:  # cannot happen for pixels > thr, but never divide by 0
            return _failed(SpotStatus.NO_SPOT, roi, peak, n_blobs, bg, thr)
        cx = m["m10"] / m["m00"] + bx + x0 + ox
        cy = m["m01"] / m["m00"] + by + y0 + oy
        return CentroidResult(SpotStatus.OK, cx, cy, main_peak, n_pix, n_blobs, roi, bg, thr)
    raise AssertionError("unreachable")  # the loop always returns


# -------------------------------------------------------------------- API


def centroid(
    frame: np.ndarray,
    config: CentroidConfig,
    roi: Roi | None = None,
    origin: tuple[int, int] = (0, 0),
) -> CentroidResult:
    """Sub-pixel spot centroid of ``frame`` (2-D uint8/uint16), restricted to ``roi``.

    ``origin`` is the full-frame position of ``frame[0, 0]`` (cropped streams);
    ``roi`` is a full-frame (x0, y0, w, h) window, clipped to the frame.  A ROI
    that does not overlap the frame gives BAD_FRAME.  Malformed arguments
    (non-int origin/ROI, non-positive ROI size) raise ValueError.
    """
    ox, oy = _parse_origin(origin)
    if roi is not None:
        try:
            rx, ry, rw, rh = (_as_int(v, "roi element") for v in roi)
        except TypeError:
            raise ValueError(f"roi must be (x0, y0, w, h), got {roi!r}") from None
        if rw <= 0 or rh <= 0:
            raise ValueError(f"roi size must be positive, got {rw}x{rh}")
    if not _frame_ok(frame):
        return _failed(SpotStatus.BAD_FRAME, (rx, ry, rw, rh) if roi is not None else (ox, oy, 0, 0))
    fh, fw = frame.shape
    if roi is None:
        return _measure(frame, config, 0, 0, fw, fh, ox, oy)
    lx0, ly0 = max(rx - ox, 0), max(ry - oy, 0)
    lx1, ly1 = min(rx - ox + rw, fw), min(ry - oy + rh, fh)
    if lx0 >= lx1 or ly0 >= ly1:
        return _failed(SpotStatus.BAD_FRAME, (rx, ry, rw, rh))
    return _measure(frame, config, lx0, ly0, lx1 - lx0, ly1 - ly0, ox, oy)


class RoiTracker:
    """Tracks one spot with a roi_size window; full-frame search when not locked.

    * Not locked (first frame, after reset(), after any non-OK result): coarse
      search -- block-average the frame by ``search_downsample`` (cv2.resize
      INTER_AREA, which also averages the noise down, so a single hot pixel or
      noise spike does not win over a real spot), take cv2.minMaxLoc, then
      centroid in a window around the maximum.
    * Locked: centroid in a window centred on the constant-velocity prediction
      from the last two positions, clamped to the frame.  If the spot is not in
      the window (NO_SPOT) the same frame is searched in full, so a jump is
      recovered without losing a frame.
    Any result other than OK drops the lock (the next frame searches).  Note the
    MULTIPLE_BLOBS check only sees the measurement window.
    """

    def __init__(self, config: CentroidConfig) -> None:
        self.config = config
        self.searches = 0  # full-frame searches done, for diagnostics
        self._pos: tuple[float, float] | None = None
        self._vel: tuple[float, float] = (0.0, 0.0)

    @property
    def position(self) -> tuple[float, float] | None:
        """Last OK full-frame position, or None when not locked."""
        return self._pos

    @property
    def locked(self) -> bool:
        return self._pos is not None

    def reset(self) -> None:
        """Forget the track; the next update searches the full frame."""
        self._pos = None
        self._vel = (0.0, 0.0)

    def update(self, frame: np.ndarray, origin: tuple[int, int] = (0, 0)) -> CentroidResult:
        ox, oy = _parse_origin(origin)
        if not _frame_ok(frame):
            self.reset()
            return _failed(SpotStatus.BAD_FRAME, (ox, oy, 0, 0))
        if self._pos is not None:
            px = self._pos[0] + self._vel[0] - ox
            py = self._pos[1] + self._vel[1] - oy
            result = self._window_centroid(frame, px, py, ox, oy)
            if result.status == SpotStatus.NO_SPOT:
                result = self._search(frame, ox, oy)
        else:
            result = self._search(frame, ox, oy)

        if result.status == SpotStatus.OK:
            if self._pos is not None:
                self._vel = (result.cx - self._pos[0], result.cy - self._pos[1])
            self._pos = (result.cx, result.cy)
        else:
            self.reset()
        return result

    def _window_centroid(self, frame: np.ndarray, px: float, py: float, ox: int, oy: int) -> CentroidResult:
        """Centroid in a roi_size window centred on local (px, py)."""
        fh, fw = frame.shape
        w, h = min(self.config.roi_size, fw), min(self.config.roi_size, fh)
        if not (math.isfinite(px) and math.isfinite(py)):
            px, py = fw / 2.0, fh / 2.0
        x0, y0 = _clamp_window(px, py, w, h, fw, fh)
        return _measure(frame, self.config, x0, y0, w, h, ox, oy)

    def _search(self, frame: np.ndarray, ox: int, oy: int) -> CentroidResult:
        self.searches += 1
        cfg = self.config
        fh, fw = frame.shape
        if fw <= cfg.roi_size and fh <= cfg.roi_size:
            return _measure(frame, cfg, 0, 0, fw, fh, ox, oy)
        f = cfg.search_downsample
        if f > 1 and fw >= 2 * f and fh >= 2 * f:
            # Block-average by halving steps: cv2's INTER_AREA has a fast path for
            # exactly 2x (~13 us on 640x480) but is ~8x slower for 4x in one go.
            small = frame
            for _ in range(f.bit_length() - 1):
                sh, sw = small.shape[0] // 2, small.shape[1] // 2
                small = cv2.resize(small[: 2 * sh, : 2 * sw], (sw, sh), interpolation=cv2.INTER_AREA)
            _, _, _, (mx, my) = cv2.minMaxLoc(small)
            px, py = mx * f + (f - 1) / 2.0, my * f + (f - 1) / 2.0
        else:
            _, _, _, (px, py) = cv2.minMaxLoc(frame)
        return self._window_centroid(frame, float(px), float(py), ox, oy)
