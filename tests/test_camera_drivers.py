"""Camera drivers chosen by name: the OpenCV backend on a video file (a V4L2 device in the lab)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from drivers.camera import open_camera
from rig.vision.centroid import CentroidConfig, RoiTracker
from rig.vision.render import SyntheticCamera, SyntheticCameraConfig


def test_opencv_driver_reads_a_video_file_and_the_spot_is_found(tmp_path):
    path = tmp_path / "spot.avi"
    cam = SyntheticCamera(SyntheticCameraConfig(read_noise_sigma=1.0), np.random.default_rng(1))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 50.0, (640, 480), isColor=False)
    assert writer.isOpened()
    for k in range(20):
        writer.write(cam.render(300.0 + k, 200.0))
    writer.release()
    driver = open_camera("opencv", device=str(path))
    try:
        frames, deadline = [], time.monotonic() + 10
        while len(frames) < 20 and time.monotonic() < deadline:
            frames += driver.poll(time.time_ns())
            time.sleep(0.01)
    finally:
        driver.close()
    assert len(frames) == 20 and [f.seq for f in frames] == list(range(20))
    assert frames[0].image.shape == (480, 640) and frames[0].image.dtype == np.uint8
    tracker = RoiTracker(CentroidConfig())
    res = [tracker.update(f.image) for f in frames]
    assert all(r.ok for r in res)
    assert res[5].cx == pytest.approx(305.0, abs=0.5) and res[5].cy == pytest.approx(200.0, abs=0.5)


def test_a_missing_device_is_a_clear_error():
    with pytest.raises(OSError, match="cannot open camera"):
        open_camera("opencv", device="/nonexistent/video.avi")


def test_unknown_camera_driver_names_the_valid_ones():
    with pytest.raises(ValueError, match="virtual, opencv"):
        open_camera("firewire")
