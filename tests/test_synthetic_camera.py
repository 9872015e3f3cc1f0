"""Behaviour of the synthetic CCD camera (drivers.virtual.camera)."""

from __future__ import annotations

import numpy as np
import pytest

from rig.vision.render import SyntheticCamera, SyntheticCameraConfig


def make_camera(seed: int = 0, **overrides: object) -> SyntheticCamera:
    return SyntheticCamera(SyntheticCameraConfig(**overrides), np.random.default_rng(seed))


def noise_free(**overrides: object) -> SyntheticCamera:
    return make_camera(0, read_noise_sigma=0.0, **overrides)


def intensity_centroid(frame: np.ndarray, background: float) -> tuple[float, float]:
    w = frame.astype(np.float64) - background
    ys, xs = np.indices(frame.shape)
    return float((w * xs).sum() / w.sum()), float((w * ys).sum() / w.sum())


# ------------------------------------------------------------------ frames


def test_render_returns_contiguous_uint8_frame_of_sensor_shape():
    cam = make_camera(width=320, height=200)
    for frame in (cam.render(100.2, 50.7), cam.render_blank()):
        assert frame.dtype == np.uint8
        assert frame.shape == (200, 320)
        assert frame.flags.c_contiguous


def test_render_returns_a_fresh_array_each_call():
    cam = noise_free()
    first = cam.render(100.0, 100.0)
    first[:] = 0
    assert cam.render(100.0, 100.0).max() == 210


def test_blank_frame_has_configured_background_and_read_noise():
    cam = make_camera(background=10.0, read_noise_sigma=2.0)
    frames = np.stack([cam.render_blank() for _ in range(4)]).astype(np.float64)
    assert frames.mean() == pytest.approx(10.0, abs=0.05)
    # Quantisation adds 1/12 DN^2 to the read-noise variance.
    assert frames.std() == pytest.approx(np.sqrt(4.0 + 1.0 / 12.0), rel=0.03)


def test_consecutive_frames_have_different_noise():
    cam = make_camera()
    assert not np.array_equal(cam.render_blank(), cam.render_blank())


def test_spot_peak_is_background_plus_spot_peak_at_integer_position():
    frame = noise_free(background=10.0, spot_peak=200.0).render(100.0, 60.0)
    assert frame[60, 100] == 210
    assert frame.max() == 210
    # Column = x, row = y.
    assert np.unravel_index(np.argmax(frame), frame.shape) == (60, 100)


def test_spot_has_the_configured_gaussian_width():
    frame = noise_free(background=0.0, spot_peak=200.0, spot_sigma_px=3.0).render(100.0, 60.0)
    # One sigma from the centre the spot is exp(-1/2) of its peak.
    assert frame[60, 103] == round(200.0 * np.exp(-0.5))
    assert frame[57, 100] == round(200.0 * np.exp(-0.5))


def test_spot_intensity_centroid_is_the_requested_subpixel_position():
    cam = noise_free(background=0.0, spot_peak=200.0)
    for cx, cy in ((100.25, 60.0), (100.5, 60.75), (321.37, 240.91)):
        mx, my = intensity_centroid(cam.render(cx, cy), 0.0)
        assert mx == pytest.approx(cx, abs=0.01)
        assert my == pytest.approx(cy, abs=0.01)


def test_spot_partly_outside_frame_is_clipped():
    cam = noise_free(background=10.0)
    frame = cam.render(-2.0, 100.0)
    assert frame[100, 0] == round(10.0 + 200.0 * np.exp(-4.0 / 18.0))
    assert frame[:, 20:].max() == 10


@pytest.mark.parametrize("cx, cy", [(-100.0, -100.0), (2000.0, 240.0), (320.0, 1e9)])
def test_spot_fully_outside_frame_leaves_only_background(cx, cy):
    frame = noise_free(background=10.0).render(cx, cy)
    assert frame.min() == frame.max() == 10


def test_peak_override_saturates_and_clips_at_saturation():
    cam = noise_free(saturation=200)
    frame = cam.render(100.0, 100.0, peak=1000.0)
    assert frame.max() == 200
    assert np.count_nonzero(frame == 200) > 20
    assert cam.render(100.0, 100.0, peak=0.0).max() == 10


def test_noise_is_clipped_at_zero_not_wrapped():
    frame = make_camera(background=0.0, read_noise_sigma=5.0).render_blank()
    # Negative noise clips to 0; wrapping would give values near 255.
    assert np.count_nonzero(frame == 0) > frame.size // 3
    assert frame.max() < 50


def test_shot_noise_adds_signal_variance_only_when_enabled():
    def centre_variance(shot: bool) -> float:
        cam = make_camera(3, shot_noise=shot, read_noise_sigma=2.0, gain_e_per_dn=1.0, width=64, height=64)
        values = np.array([cam.render(32.0, 32.0)[32, 32] for _ in range(400)], dtype=np.float64)
        return float(values.var())

    # Poisson with gain 1 e/DN: variance = read noise^2 + signal (200 DN).
    assert centre_variance(True) == pytest.approx(4.0 + 200.0, rel=0.25)
    assert centre_variance(False) == pytest.approx(4.0, rel=0.25)


# --------------------------------------------------------------------- ROI


def test_render_roi_has_window_shape_and_dtype():
    roi = make_camera().render_roi(100.0, 100.0, 70, 80, 64, 48)
    assert roi.shape == (48, 64)
    assert roi.dtype == np.uint8
    assert roi.flags.c_contiguous


def test_render_roi_is_byte_identical_to_the_window_of_a_full_frame():
    # Same seed -> same noise draw per frame, so the ROI must equal the crop exactly.
    full_cam, roi_cam = make_camera(11, shot_noise=False), make_camera(11, shot_noise=False)
    for cx, cy, x0, y0 in ((100.3, 90.8, 70, 60), (5.5, 3.2, 0, 0), (630.1, 470.9, 576, 416)):
        full = full_cam.render(cx, cy)
        roi = roi_cam.render_roi(cx, cy, x0, y0, 64, 64)
        np.testing.assert_array_equal(roi, full[y0 : y0 + 64, x0 : x0 + 64])


def test_render_roi_with_spot_outside_window_is_background_only():
    roi = noise_free().render_roi(300.0, 300.0, 0, 0, 64, 64)
    assert roi.min() == roi.max() == 10


@pytest.mark.parametrize("x0, y0, w, h", [(-1, 0, 64, 64), (600, 0, 64, 64), (0, 0, 0, 10), (0, 440, 64, 64)])
def test_render_roi_rejects_windows_off_the_sensor(x0, y0, w, h):
    with pytest.raises(ValueError):
        make_camera().render_roi(10.0, 10.0, x0, y0, w, h)


# ----------------------------------------------------------- determinism


def test_same_seed_gives_byte_identical_frame_sequences():
    def sequence(seed: int) -> list[bytes]:
        cam = make_camera(seed, shot_noise=True)
        out = [cam.render(100.0 + i * 0.37, 200.0 - i * 0.11).tobytes() for i in range(10)]
        out.append(cam.render_roi(50.0, 50.0, 20, 20, 64, 64).tobytes())
        out.append(cam.render_blank().tobytes())
        return out

    assert sequence(42) == sequence(42)
    assert sequence(42) != sequence(43)


# ------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "overrides",
    [
        {"width": 0},
        {"height": -5},
        {"width": 64.0},
        {"spot_sigma_px": 0.0},
        {"spot_sigma_px": float("nan")},
        {"spot_peak": -1.0},
        {"background": -1.0},
        {"read_noise_sigma": -0.1},
        {"gain_e_per_dn": 0.0},
        {"saturation": 256},
        {"saturation": 0},
        {"noise_bank_frames": 0},
    ],
)
def test_config_rejects_invalid_values(overrides):
    with pytest.raises(ValueError):
        SyntheticCameraConfig(**overrides)


def test_render_rejects_non_finite_position_and_negative_peak():
    cam = make_camera(width=64, height=64)
    with pytest.raises(ValueError):
        cam.render(float("nan"), 10.0)
    with pytest.raises(ValueError):
        cam.render(10.0, 10.0, peak=-5.0)


def test_camera_requires_a_numpy_generator():
    with pytest.raises(TypeError):
        SyntheticCamera(SyntheticCameraConfig(), 42)  # type: ignore[arg-type]


@pytest.mark.parametrize("shot_noise", [False, True])
def test_a_planned_frame_draws_at_once_and_renders_later_the_frame_render_gives(shot_noise):
    """plan() consumes the random stream as render() does, at the call; its pixels, made later
    (after other draws, as the bench's frame publisher does), are render()'s frame bit for bit."""
    now, later = make_camera(3, shot_noise=shot_noise), make_camera(3, shot_noise=shot_noise)
    expected = [now.render(101.3, 77.9), now.render_blank(), now.render(-40.0, 10.0)]
    after = now._rng.standard_normal(4)
    plans = [later.plan(101.3, 77.9), later.plan_blank(), later.plan(-40.0, 10.0)]
    assert np.array_equal(later._rng.standard_normal(4), after)    # the same draws, already made
    for plan, frame in zip(reversed(plans), reversed(expected)):   # rendered in another order, late
        assert np.array_equal(plan(), frame)
    assert later.frames_rendered == now.frames_rendered == 3


def test_a_raw_frame_renders_its_pixels_once_when_first_read():
    from rig.core.frames import RawFrame

    calls = []
    frame = RawFrame(5, 1, 100, render=lambda: calls.append(1) or np.zeros((2, 3), np.uint8), available_ns=9)
    assert calls == []
    assert frame.image.shape == (2, 3) and frame.image is frame.image and calls == [1]
    with pytest.raises(ValueError):
        RawFrame(5, 1, 100)
    with pytest.raises(ValueError):
        RawFrame(5, 1, 100, np.zeros((2, 3), np.uint8), render=lambda: None)
