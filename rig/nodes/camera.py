"""The camera node: centroids each frame from a camera driver and publishes the boresight error.

Input: :class:`drivers.camera.base.RawFrame` from any camera driver. Output per frame: one
BoresightError (stamped at mid-exposure; ``status`` says when no usable spot was found, with
NaN angles, never a wrong number) and, decimated (``log.frame_decimation``), the frame itself as a
``foxglove.RawImage`` for the recorder and viewers: by default a crop around the spot
(``log.frame_crop``) and a whole frame every ``log.full_frame_s``; every frame whole with
``frame_crop = 0``.
"""

from __future__ import annotations

import math

from rig.core import messages as m
from rig.core.config import CameraConfig, LogConfig
from rig.core.faults import FaultCounter
from rig.core.frames import crop_origin
from rig.core.node import Out
from rig.core.topics import BORESIGHT, CAMERA_FRAME, LINK_FRAME
from rig.vision.centroid import CentroidConfig, RoiTracker
from rig.vision.optics import Optics


class Camera:
    name = "camera"
    subscriptions = (LINK_FRAME.name,)

    def __init__(self, cam: CameraConfig, log: LogConfig, period_ns: int, source: str = "camera",
                 centroid: CentroidConfig | None = None) -> None:
        self.period_ns = period_ns
        self.optics = Optics(cam.width, cam.height, cam.urad_per_px)
        self.tracker = RoiTracker(centroid or CentroidConfig())
        self.log = log
        self.source = source
        self.faults = FaultCounter(source)
        self.seq = 0
        self.frame_pub_seq = 0
        self.frames_seen = 0
        self.full_slot: int | None = None      # the full_frame_s slot of the last whole frame logged

    def step(self, t_ns: int, inbox: dict[str, list]) -> list[Out]:
        outs: list[Out] = []
        for raw in inbox[LINK_FRAME.name]:
            outs.extend(self._frame(t_ns, raw))
        return outs

    def _frame(self, t_ns: int, raw) -> list[Out]:
        outs: list[Out] = []
        res = self.tracker.update(raw.image)
        if res.ok:
            ex, ey = self.optics.to_rad(res.cx, res.cy)
        else:
            ex = ey = math.nan
            self.faults.report(outs, t_ns, f"spot_{res.status.name.lower()}", f"frame {raw.seq}: {res.status.name}")
        msg = m.BoresightError(header=m.header(raw.stamp_ns, self.seq, self.source), ex=ex, ey=ey,
                               cx=res.cx, cy=res.cy, status=int(res.status),
                               peak_dn=0.0 if math.isnan(res.peak_dn) else res.peak_dn,
                               frame_seq=raw.seq, available_ns=t_ns)
        self.seq += 1
        outs.append(Out(BORESIGHT.name, msg))
        if self.log.frames == "all" and self.frames_seen % self.log.frame_decimation == 0:
            outs.append(Out(CAMERA_FRAME.name, self._frame_msg(raw, res, self._whole(raw.stamp_ns))))
        self.frames_seen += 1
        return outs

    def _whole(self, stamp_ns: int) -> bool:
        """Is this logged frame a whole one? Every frame without crops; with crops, the first frame
        exposed in each ``log.full_frame_s`` of the camera's clock (by stamp, so every host and
        every frame rate picks the same frames)."""
        if not self.log.frame_crop:
            return True
        if not self.log.full_frame_s:
            return False
        slot = stamp_ns // round(self.log.full_frame_s * 1e9)
        if slot == self.full_slot:
            return False
        self.full_slot = slot
        return True

    def _frame_msg(self, raw, res, whole: bool):
        img = raw.image
        h, w = img.shape
        x0 = y0 = 0
        crop = self.log.frame_crop
        if crop and crop < min(w, h) and not whole:
            x0, y0 = crop_origin(w, h, res.cx, res.cy, crop) if res.ok else crop_origin(w, h, math.nan, math.nan, crop)
            img = img[y0:y0 + crop, x0:x0 + crop]
        hh, ww = img.shape
        msg = m.CameraFrame(frame_id="ccd", width=ww, height=hh, encoding="mono8", step=ww,
                            data=img.tobytes(), roi_x=x0, roi_y=y0, sensor_width=w, sensor_height=h,
                            exposure_ns=raw.exposure_ns)
        msg.timestamp.FromNanoseconds(raw.stamp_ns)
        msg.header.stamp_ns = raw.stamp_ns
        msg.header.seq = self.frame_pub_seq
        msg.header.source = self.source
        self.frame_pub_seq += 1
        return msg

    def finish(self, t_ns: int) -> list[Out]:
        return self.faults.summary(t_ns)
