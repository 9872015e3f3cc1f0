"""Virtual camera driver: receives the bench's synthetic frames over Zenoh (``bench/frames``).

The bench process renders and delays the frames (exposure, readout delay, jitter); this driver
only decodes them, so the camera service is the same process on the virtual and the real bench.
Payloads that do not decode are counted, never raised.
"""

from __future__ import annotations

import logging
import queue

import numpy as np
import zenoh

from rig.core import messages as m
from rig.core.frames import RawFrame
from rig.core.node import Link

log = logging.getLogger("rig.camera.virtual")


class VirtualCamera(Link):
    dropped = 0    # the bench publishes in the background; its own drops are counted there

    def __init__(self, session: zenoh.Session, key: str, depth: int = 64) -> None:
        # A bounded queue filled on Zenoh's thread: when it is full the put blocks, which back-
        # pressures the bench's frame publisher (a frame is never dropped here); each frame wakes
        # the camera's host at once.
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._wake = None
        self.key = key
        self.rejected = 0
        self.frames = 0
        self.sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        self._q.put(sample.payload.to_bytes())
        if self._wake is not None:
            self._wake.set()

    def wake_on(self, event) -> None:
        self._wake = event

    def poll(self, now_ns: int) -> list[RawFrame]:
        out = []
        while True:
            try:
                payload = self._q.get_nowait()
            except queue.Empty:
                return out
            try:
                msg = m.decode(m.CameraFrame, payload)
                if msg.encoding != "mono8" or len(msg.data) != msg.width * msg.height:
                    raise m.DecodeError(f"{msg.encoding} {msg.width}x{msg.height} with {len(msg.data)} bytes")
            except m.DecodeError as exc:
                self.rejected += 1
                if self.rejected == 1 or self.rejected % 100 == 0:
                    log.warning("rejected frame on %s (%d so far): %s", self.key, self.rejected, exc)
                continue
            img = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width)
            out.append(RawFrame(msg.header.stamp_ns, msg.header.seq, msg.exposure_ns, img, msg.available_ns))
            self.frames += 1

    def close(self) -> None:
        self.sub.undeclare()


class FramePublisher(Link):
    """Bench side of the virtual camera: publishes each RawFrame as a full CameraFrame, through
    ``put(make)`` (the host's background publisher, so a slow camera never stalls the physics):
    ``make()`` renders and encodes the frame on that publisher's thread."""

    def __init__(self, put, source: str = "bench.camera", timed: bool = False) -> None:
        self.put = put
        self.source = source
        # timed (exact lockstep): the frame goes out at exposure, carrying the instant it becomes
        # available on the bench's clock; otherwise it goes out at that instant and is available on arrival.
        self.timed = timed

    def send(self, now_ns: int, raw: RawFrame) -> None:
        # Rendered (if not yet) and encoded on the publisher's thread, not the bench's loop.
        self.put(lambda: self._encode(raw))

    def _encode(self, raw: RawFrame) -> bytes:
        h, w = raw.image.shape
        msg = m.CameraFrame(frame_id="ccd", width=w, height=h, encoding="mono8", step=w, data=raw.image.tobytes(),
                            sensor_width=w, sensor_height=h, exposure_ns=raw.exposure_ns,
                            available_ns=raw.available_ns if self.timed else 0)
        msg.timestamp.FromNanoseconds(raw.stamp_ns)
        msg.header.stamp_ns, msg.header.seq, msg.header.source = raw.stamp_ns, raw.seq, self.source
        return msg.SerializeToString()
