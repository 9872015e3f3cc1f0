"""Real camera driver through OpenCV: ``cv2.VideoCapture`` on a V4L2 device or a video file.

Frames are grabbed on a thread (a capture read blocks for a frame period) into a small queue and
converted to mono8. Exposure and frame rate are set where the device has them (V4L2 controls;
a file ignores them). The stamp is the grab time minus half the exposure, the best a UVC camera
offers without hardware timestamps.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

import cv2
import numpy as np

from rig.core.frames import RawFrame
from rig.core.node import Link

log = logging.getLogger("rig.camera.opencv")


class OpenCvCamera(Link):
    rejected = 0   # OpenCV hands over decoded images: nothing to refuse

    def __init__(self, device: str = "0", fps: float | None = None, exposure: float | None = None,
                 loop: bool = False) -> None:
        src = int(device) if str(device).isdigit() else str(device)
        self.cap = cv2.VideoCapture(src, cv2.CAP_V4L2) if isinstance(src, int) else cv2.VideoCapture(src)
        if not self.cap.isOpened():
            raise OSError(f"cannot open camera {device!r} (no such device or file, or no permission)")
        self.exposure_s = 0.0
        if fps:
            self.cap.set(cv2.CAP_PROP_FPS, float(fps))
        if exposure:
            self.cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1)  # V4L2 manual mode
            if self.cap.set(cv2.CAP_PROP_EXPOSURE, float(exposure)):
                self.exposure_s = float(exposure)
        self.loop = loop
        # A file is played at its frame rate, like the camera it stands in for (not as fast as it decodes).
        self.file_period_s = None
        if not isinstance(src, int):
            file_fps = fps or self.cap.get(cv2.CAP_PROP_FPS) or 50.0
            self.file_period_s = 1.0 / file_fps
        self.frames: queue.Queue[RawFrame] = queue.Queue(maxsize=8)
        self.dropped = 0
        self.seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._grab, name="opencv-grab", daemon=True)
        self._thread.start()

    def _grab(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            if self.file_period_s is not None:
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                next_t += self.file_period_s
            ok, img = self.cap.read()
            t = time.time_ns()
            if not ok:
                if self.loop and self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0):
                    continue
                time.sleep(0.01)
                continue
            if img.ndim == 3:
                img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            if img.dtype != np.uint8:
                img = cv2.convertScaleAbs(img, alpha=255.0 / max(1, int(img.max())))
            exp_ns = int(self.exposure_s * 1e9)
            frame = RawFrame(t - exp_ns // 2, self.seq, exp_ns, np.ascontiguousarray(img))
            self.seq += 1
            try:
                self.frames.put_nowait(frame)
            except queue.Full:
                self.dropped += 1  # the camera node is behind: newest frames win
                try:
                    self.frames.get_nowait()
                except queue.Empty:
                    pass
                self.frames.put_nowait(frame)

    def poll(self, now_ns: int) -> list[RawFrame]:
        out = []
        while True:
            try:
                out.append(self.frames.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.cap.release()
