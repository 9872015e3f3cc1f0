"""Per-frame cost of the synthetic camera and the centroider.

Prints the median wall time per call of: full-frame render, 64x64 render_roi,
full-frame centroid, one RoiTracker step while locked and one full-frame search
step, on a spot moving along a slow Lissajous path.  Run with
``python bench/bench_camera.py [N]`` (N frames, default 500).
"""

from __future__ import annotations

import itertools
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

try:
    import rig  # noqa: F401  (installed editable)
except ImportError:  # plain checkout: make the repo root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from rig.vision.centroid import CentroidConfig, RoiTracker, centroid
from rig.vision.render import SyntheticCamera, SyntheticCameraConfig


def _path(i: int) -> tuple[float, float]:
    """Spot position of frame i: a Lissajous curve inside a 640x480 frame."""
    return 320.0 + 200.0 * math.sin(0.013 * i), 240.0 + 150.0 * math.sin(0.017 * i + 0.5)


def _median_us(fn: Callable[[int], object], n: int, warmup: int = 20) -> float:
    for i in range(warmup):
        fn(i)
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


def main(n: int = 500) -> None:
    cam_cfg = SyntheticCameraConfig()
    t0 = time.perf_counter()
    cam = SyntheticCamera(cam_cfg, np.random.default_rng(0))
    ctor_ms = (time.perf_counter() - t0) * 1e3
    cfg = CentroidConfig()

    # Pre-render the frames the centroid benchmarks consume, so they time centroiding only.
    frames = [cam.render(*_path(i)) for i in range(n + 21)]
    tracker = RoiTracker(cfg)
    tracker.update(frames[0])  # the initial full-frame search, not timed
    errors: list[float] = []
    step = itertools.count(1)  # frames in order across warm-up and timed calls

    def track_step(_: int) -> None:
        i = next(step)
        r = tracker.update(frames[i])
        if r.ok:
            cx, cy = _path(i)
            errors.append(math.hypot(r.cx - cx, r.cy - cy))

    def roi_step(i: int) -> None:
        cx, cy = _path(i)
        x0 = min(max(int(cx) - 32, 0), cam_cfg.width - 64)
        y0 = min(max(int(cy) - 32, 0), cam_cfg.height - 64)
        cam.render_roi(cx, cy, x0, y0, 64, 64)

    search_tracker = RoiTracker(cfg)

    def search_step(i: int) -> None:
        search_tracker.reset()
        search_tracker.update(frames[i])

    rows = [
        ("render full frame 640x480", _median_us(lambda i: cam.render(*_path(i)), n)),
        ("render_roi 64x64", _median_us(roi_step, n)),
        ("centroid full frame", _median_us(lambda i: centroid(frames[i], cfg), n)),
        ("RoiTracker step (locked)", _median_us(track_step, n)),
        ("RoiTracker search (unlocked)", _median_us(search_step, n)),
    ]
    print(f"SyntheticCamera construction (noise bank {cam_cfg.noise_bank_frames} frames): {ctor_ms:.1f} ms")
    for name, us in rows:
        print(f"{name:<30s} median {us:8.1f} us/frame  (n={n})")
    lost = tracker.searches - 1
    rms = math.sqrt(sum(e * e for e in errors) / len(errors)) if errors else float("nan")
    print(f"tracker: {len(errors)} OK steps, {lost} re-searches, radial RMS error {rms:.4f} px")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 500)
