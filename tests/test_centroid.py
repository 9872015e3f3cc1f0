"""Behaviour of the spot centroider and ROI tracker (rig.centroid) on synthetic frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rig.vision.centroid import (
    CentroidConfig,
    CentroidResult,
    RoiTracker,
    SpotStatus,
    centroid,
)
from rig.vision.render import SyntheticCamera, SyntheticCameraConfig

CFG = CentroidConfig()


@pytest.fixture(scope="module")
def camera() -> SyntheticCamera:
    """The acceptance-criterion camera: noise sigma 2 DN, spot sigma 3 px, peak 200 DN."""
    return SyntheticCamera(
        SyntheticCameraConfig(read_noise_sigma=2.0, spot_sigma_px=3.0, spot_peak=200.0),
        np.random.default_rng(1234),
    )


@pytest.fixture(scope="module")
def spot_only() -> SyntheticCamera:
    """Noise-free, zero-background camera used to add extra spots onto frames."""
    return SyntheticCamera(SyntheticCameraConfig(background=0.0, read_noise_sigma=0.0), np.random.default_rng(0))


def add_spot(frame: np.ndarray, spot_only: SyntheticCamera, cx: float, cy: float, peak: float) -> np.ndarray:
    return np.clip(frame.astype(np.int32) + spot_only.render(cx, cy, peak=peak), 0, 255).astype(np.uint8)


def assert_failed(result: CentroidResult, status: SpotStatus) -> None:
    assert result.status == status
    assert not result.ok
    assert math.isnan(result.cx) and math.isnan(result.cy)


def rms_errors(results: list[CentroidResult], truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    assert all(r.ok for r in results), [r.status for r in results if not r.ok]
    err = np.array([(r.cx, r.cy) for r in results]) - truth
    return np.sqrt((err**2).mean(axis=0)), err.mean(axis=0)


# --------------------------------------------------------------- accuracy


def test_full_frame_centroid_rms_error_below_0p02_px_per_axis(camera):
    rng = np.random.default_rng(7)
    truth = np.column_stack((rng.uniform(20, 620, 200), rng.uniform(20, 460, 200)))
    results = [centroid(camera.render(cx, cy), CFG) for cx, cy in truth]
    rms, bias = rms_errors(results, truth)
    assert np.all(rms < 0.02), rms
    assert np.all(np.abs(bias) < 0.005), bias


def test_roi_centroid_rms_error_below_0p02_px_with_an_off_centre_window(camera):
    rng = np.random.default_rng(8)
    truth = np.column_stack((rng.uniform(60, 580, 200), rng.uniform(60, 420, 200)))
    offsets = rng.integers(-12, 13, size=(200, 2))
    results = [
        centroid(camera.render(cx, cy), CFG, roi=(int(cx) - 32 + int(dx), int(cy) - 32 + int(dy), 64, 64))
        for (cx, cy), (dx, dy) in zip(truth, offsets)
    ]
    rms, _ = rms_errors(results, truth)
    assert np.all(rms < 0.02), rms


def test_cropped_stream_centroid_is_reported_in_full_frame_pixels(camera):
    rng = np.random.default_rng(9)
    truth = np.column_stack((rng.uniform(100, 540, 100), rng.uniform(100, 380, 100)))
    results = []
    for cx, cy in truth:
        x0, y0 = int(cx) - 31, int(cy) - 33
        crop = camera.render_roi(cx, cy, x0, y0, 64, 64)
        results.append(centroid(crop, CFG, origin=(x0, y0)))
    rms, _ = rms_errors(results, truth)
    assert np.all(rms < 0.02), rms
    assert results[0].roi == (int(truth[0, 0]) - 31, int(truth[0, 1]) - 33, 64, 64)


def test_fixed_threshold_also_gives_accurate_centroid(camera):
    cfg = CentroidConfig(threshold_dn=30.0)  # absolute DN: background 10 + 10 sigma
    truth = np.array([(100.3 + 3.1 * i, 200.7 - 1.3 * i) for i in range(50)])
    results = [centroid(camera.render(cx, cy), cfg) for cx, cy in truth]
    rms, _ = rms_errors(results, truth)
    assert np.all(rms < 0.03), rms
    assert results[0].threshold_dn == 30.0


def test_result_reports_background_peak_blob_and_window(camera):
    r = centroid(camera.render(300.4, 200.6), CFG, roi=(270, 170, 64, 64))
    assert r.ok
    assert r.roi == (270, 170, 64, 64)
    assert r.background_dn == pytest.approx(10.0, abs=0.5)
    assert r.peak_dn == pytest.approx(200.0, abs=12.0)
    assert r.n_blobs == 1
    # Threshold at ~5 sigma = 10 DN above background: radius sqrt(18 ln 20) ~ 7.3 px.
    assert 120 < r.n_pixels < 210
    assert r.threshold_dn == pytest.approx(r.background_dn + 10.0, abs=2.0)


def test_window_cutting_the_spot_is_moved_onto_it(camera):
    # The ROI only covers the right half of the spot; iterative windowing must fix it.
    r = centroid(camera.render(300.3, 200.2), CFG, roi=(300, 170, 64, 64))
    assert r.ok
    assert r.cx == pytest.approx(300.3, abs=0.06)
    assert r.cy == pytest.approx(200.2, abs=0.06)
    assert r.roi[0] < 300 - 8


# ------------------------------------------------------------ bad spots


def test_blank_frame_is_no_spot(camera):
    r = centroid(camera.render_blank(), CFG)
    assert_failed(r, SpotStatus.NO_SPOT)
    assert r.n_pixels == 0


def test_spot_fainter_than_min_peak_is_no_spot(camera):
    assert_failed(centroid(camera.render(320.0, 240.0, peak=12.0), CFG), SpotStatus.NO_SPOT)


def test_spot_outside_the_roi_is_no_spot(camera):
    assert_failed(centroid(camera.render(500.0, 400.0), CFG, roi=(50, 50, 64, 64)), SpotStatus.NO_SPOT)


def test_bright_spot_with_many_saturated_pixels_is_saturated(camera):
    r = centroid(camera.render(320.4, 240.4, peak=1000.0), CFG)
    assert_failed(r, SpotStatus.SATURATED)
    assert r.peak_dn > 200


def test_a_few_saturated_pixels_are_tolerated():
    cam = SyntheticCamera(SyntheticCameraConfig(read_noise_sigma=0.0), np.random.default_rng(0))
    frame = cam.render(200.0, 150.0, peak=245.0)  # only the centre pixel reaches 255
    assert np.count_nonzero(frame == 255) == 1
    r = centroid(frame, CFG)
    assert r.ok
    assert r.cx == pytest.approx(200.0, abs=0.01)
    assert_failed(centroid(frame, CentroidConfig(max_saturated_pixels=0)), SpotStatus.SATURATED)


def test_two_comparable_spots_are_multiple_blobs(camera, spot_only):
    frame = add_spot(camera.render(200.0, 200.0), spot_only, 260.0, 210.0, 150.0)
    r = centroid(frame, CFG)
    assert_failed(r, SpotStatus.MULTIPLE_BLOBS)
    assert r.n_blobs == 2


def test_faint_second_spot_is_ignored_and_main_spot_measured(camera, spot_only):
    # Second spot peak 40 DN < 0.3 * 200 DN: not a competitor, and excluded from the moments.
    frame = add_spot(camera.render(200.3, 200.6), spot_only, 240.0, 200.0, 40.0)
    r = centroid(frame, CFG)
    assert r.ok
    assert r.n_blobs == 2
    assert r.cx == pytest.approx(200.3, abs=0.06)
    assert r.cy == pytest.approx(200.6, abs=0.06)


@pytest.mark.parametrize("cx, cy", [(2.0, 240.0), (320.0, 1.5), (637.5, 240.0), (320.0, 478.0), (-1.0, -1.0)])
def test_spot_touching_the_frame_border_is_edge(camera, cx, cy):
    assert_failed(centroid(camera.render(cx, cy), CFG), SpotStatus.EDGE)


def test_spot_clear_of_the_border_is_measured_without_bias(camera):
    # Threshold radius ~7.3 px: at 11 px from the border the cut is still symmetric.
    results = [centroid(camera.render(11.0 + 0.1 * i, 100.0 + i), CFG) for i in range(40)]
    truth = np.array([(11.0 + 0.1 * i, 100.0 + i) for i in range(40)])
    rms, _ = rms_errors(results, truth)
    assert np.all(rms < 0.03), rms


def test_spot_at_crop_border_is_edge(camera):
    crop = camera.render_roi(101.0, 130.0, 100, 100, 64, 64)
    assert_failed(centroid(crop, CFG, origin=(100, 100)), SpotStatus.EDGE)


# ------------------------------------------------------------ bad frames


@pytest.mark.parametrize(
    "frame",
    [
        np.zeros((480, 640), dtype=np.float64),
        np.zeros((480, 640, 3), dtype=np.uint8),
        np.zeros((640,), dtype=np.uint8),
        np.zeros((0, 0), dtype=np.uint8),
        np.zeros((0, 640), dtype=np.uint8),
        np.zeros((48, 64), dtype=np.int8),
        [[0, 1], [2, 3]],
        None,
    ],
    ids=["float64", "3d", "1d", "empty", "zero-rows", "int8", "list", "none"],
)
def test_unusable_frame_is_bad_frame(frame):
    assert_failed(centroid(frame, CFG), SpotStatus.BAD_FRAME)


def test_roi_off_the_frame_is_bad_frame(camera):
    assert_failed(centroid(camera.render(100.0, 100.0), CFG, roi=(700, 0, 64, 64)), SpotStatus.BAD_FRAME)


def test_uint16_frames_are_accepted(camera):
    frame = camera.render(123.4, 321.1).astype(np.uint16)
    r = centroid(frame, CFG)
    assert r.ok
    assert r.cx == pytest.approx(123.4, abs=0.06)


def test_malformed_roi_or_origin_raises():
    frame = np.zeros((64, 64), np.uint8)
    with pytest.raises(ValueError):
        centroid(frame, CFG, roi=(0, 0, 0, 64))
    with pytest.raises(ValueError):
        centroid(frame, CFG, roi=(0, 0, 64))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        centroid(frame, CFG, origin=(1.5, 0))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "overrides",
    [
        {"threshold_sigma": 0.0},
        {"threshold_dn": float("nan")},
        {"min_peak_dn": 0.0},
        {"saturation": 0},
        {"max_saturated_pixels": -1},
        {"roi_size": 4},
        {"min_blob_area": 0},
        {"second_blob_ratio": 0.0},
        {"second_blob_ratio": 1.5},
        {"search_downsample": 3},
        {"roi_size": 64.0},
    ],
)
def test_config_rejects_invalid_values(overrides):
    with pytest.raises(ValueError):
        CentroidConfig(**overrides)


# --------------------------------------------------------------- tracker


def lissajous(i: int) -> tuple[float, float]:
    return 320.0 + 250.0 * math.sin(0.05 * i), 240.0 + 180.0 * math.sin(0.07 * i + 0.3)


def test_tracker_follows_a_moving_spot_with_roi_windows(camera):
    tracker = RoiTracker(CFG)
    errors = []
    for i in range(150):  # up to ~13 px/frame
        cx, cy = lissajous(i)
        r = tracker.update(camera.render(cx, cy))
        assert r.ok, (i, r.status)
        assert r.roi[2:] == (64, 64)
        errors.append((r.cx - cx, r.cy - cy))
    rms = np.sqrt((np.array(errors) ** 2).mean(axis=0))
    assert np.all(rms < 0.02), rms
    assert tracker.searches == 1  # only the initial acquisition
    assert tracker.position == pytest.approx((r.cx, r.cy))


def test_tracker_recovers_after_a_lost_frame(camera):
    tracker = RoiTracker(CFG)
    assert tracker.update(camera.render(100.0, 100.0)).ok
    assert tracker.update(camera.render(102.0, 101.0)).ok
    assert tracker.update(camera.render_blank()).status == SpotStatus.NO_SPOT
    assert not tracker.locked
    searches = tracker.searches
    r = tracker.update(camera.render(400.2, 300.7))  # reappears elsewhere
    assert r.ok
    assert r.cx == pytest.approx(400.2, abs=0.06)
    assert r.cy == pytest.approx(300.7, abs=0.06)
    assert tracker.searches > searches


def test_tracker_reacquires_a_jump_in_the_same_frame(camera):
    tracker = RoiTracker(CFG)
    assert tracker.update(camera.render(100.0, 100.0)).ok
    r = tracker.update(camera.render(500.5, 400.5))
    assert r.ok
    assert r.cx == pytest.approx(500.5, abs=0.06)


def test_tracker_drops_lock_on_bad_frame_and_reset(camera):
    tracker = RoiTracker(CFG)
    assert tracker.update(camera.render(200.0, 200.0)).ok
    assert tracker.update(np.zeros((480, 640), np.float64)).status == SpotStatus.BAD_FRAME
    assert not tracker.locked
    assert tracker.update(camera.render(200.0, 200.0)).ok
    tracker.reset()
    assert tracker.position is None
    searches = tracker.searches
    assert tracker.update(camera.render(201.0, 200.0)).ok
    assert tracker.searches == searches + 1


def test_tracker_window_is_clamped_inside_the_frame(camera):
    tracker = RoiTracker(CFG)
    r = tracker.update(camera.render(15.0, 14.0))
    assert r.ok
    x0, y0, w, h = r.roi
    assert x0 >= 0 and y0 >= 0 and x0 + w <= 640 and y0 + h <= 480
    assert r.cx == pytest.approx(15.0, abs=0.06)


def test_tracker_on_cropped_stream_reports_full_frame_pixels(camera):
    tracker = RoiTracker(CFG)
    for i in range(30):
        cx, cy = 300.0 + 0.8 * i, 200.0 - 0.5 * i
        x0, y0 = 250 + i // 2, 150  # the crop itself drifts, like a steered ROI readout
        r = tracker.update(camera.render_roi(cx, cy, x0, y0, 128, 128), origin=(x0, y0))
        assert r.ok, (i, r.status)
        assert r.cx == pytest.approx(cx, abs=0.06)
        assert r.cy == pytest.approx(cy, abs=0.06)


def test_tracker_search_ignores_a_hot_pixel(camera):
    frame = camera.render(400.0, 300.0, peak=60.0)
    frame[50, 50] = 255  # single hot pixel brighter than the spot
    r = RoiTracker(CFG).update(frame)
    assert r.ok
    assert r.cx == pytest.approx(400.0, abs=0.1)


def test_hot_pixel_does_not_make_a_faint_spot_count(camera):
    # Spot 14 DN: above the ~10 DN threshold (a blob) but below min_peak_dn = 20.
    frame = camera.render(200.0, 200.0, peak=14.0)
    assert_failed(centroid(frame, CFG), SpotStatus.NO_SPOT)
    frame[300, 300] = 255  # isolated hot pixel: window maximum, but a 1-pixel blob
    assert_failed(centroid(frame, CFG), SpotStatus.NO_SPOT)
