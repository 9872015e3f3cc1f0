"""The live view: a trial's channels served to Foxglove over WebSocket while it runs.

:class:`LiveView` is a Foxglove WebSocket server (the ``foxglove-sdk`` package; its subprotocol
is ``foxglove.sdk.v1``) with one channel per topic, the same protobuf schemas and bytes as the
MCAP, so Foxglove shows the same panels live and afterwards (``deploy/foxglove/pts-rig.json``).
Camera frames are cropped around the spot (``frame_crop`` pixels, from the boresight error the
camera node publishes just before each frame), which keeps 50 full frames a second off the
socket; the per-sample plot channels come from :class:`rig.logs.plot.PlotDeriver` as in the log.

Times: a message's log time is its time on the trial's clock plus ``offset_ns``: the in-process
trial anchors simulated t = 0 at its real start time (as its MCAP does); a distributed rig's
stamps are already on its clock (the virtual bench's time in lockstep), offset 0. The server
advertises the time capability and broadcasts that time, so Foxglove's clock is the trial's.

Pacing: an in-process trial runs faster than real time; :meth:`pace` (called by the runner every
10 ms simulated) sleeps until the wall clock has caught up with ``speed`` times real time, so that
the view can be watched (``speed`` None: no pacing, as fast as it runs).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

from rig.core import messages as m
from rig.core.config import ConfigError
from rig.core.frames import crop_origin
from rig.core.topics import BORESIGHT, CAMERA_FRAME


class _Subscriptions:
    """Server listener: counts subscriptions, wakes :meth:`LiveView.wait_for_viewer`."""

    def __init__(self) -> None:
        self.active = 0
        self.event = threading.Event()

    def on_subscribe(self, client, channel) -> None:  # noqa: ARG002 - the SDK's listener protocol
        self.active += 1
        self.event.set()

    def on_unsubscribe(self, client, channel) -> None:  # noqa: ARG002
        self.active = max(0, self.active - 1)


class LiveView:
    def __init__(self, host: str = "127.0.0.1", port: int = 8765, speed: float | None = 1.0,
                 frame_crop: int = 128, name: str = "pts-rig") -> None:
        import foxglove

        self._fox = foxglove
        self._ctx = foxglove.Context()
        self._subs = _Subscriptions()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx,
                                                capabilities=[foxglove.Capability.Time],
                                                server_listener=self._subs)
        except Exception as exc:  # the SDK raises its own error type for a port in use / bad address
            raise ConfigError(f"live view: cannot serve on {host}:{port}: {exc}") from None
        self.host = host
        self.port = self.server.port
        self.speed = speed
        self.frame_crop = frame_crop
        self.offset_ns = 0
        self._channels: dict[str, Any] = {}
        self._wall0 = time.monotonic()
        self._spot = (math.nan, math.nan)
        self.sent = 0
        self._last_time_ns = -1

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def wait_for_viewer(self, timeout: float | None = None) -> bool:
        """Block until a viewer subscribes to a channel (True), or ``timeout`` seconds pass."""
        return self._subs.event.wait(timeout)

    def start(self, offset_ns: int) -> None:
        """The trial starts now; its t = 0 is ``offset_ns`` on the viewer's clock."""
        self.offset_ns = offset_ns
        self._wall0 = time.monotonic()

    def _channel(self, topic: str, cls: type):
        ch = self._channels.get(topic)
        if ch is None:
            fox = self._fox
            schema = fox.Schema(name=m.schema_name(cls), encoding="protobuf", data=m.file_descriptor_set(cls))
            ch = fox.Channel("/" + topic, schema=schema, message_encoding="protobuf", context=self._ctx)
            self._channels[topic] = ch
        return ch

    def declare(self, topics) -> None:
        """Advertise these topics now (a viewer sees every channel before its first message)."""
        for t in topics:
            self._channel(t.name, t.cls)

    def put(self, topic: str, msg: Any, t_ns: int, data: bytes | None = None) -> None:
        """Serve ``msg`` (its wire bytes ``data`` if given); frames are cropped around the spot."""
        if topic == BORESIGHT.name:
            self._spot = (msg.cx, msg.cy) if msg.status == m.SpotStatus.OK else (math.nan, math.nan)
        elif topic == CAMERA_FRAME.name and self.frame_crop and min(msg.width, msg.height) > self.frame_crop:
            data = self._crop(msg).SerializeToString()
        self.put_bytes(topic, type(msg), data if data is not None else msg.SerializeToString(), t_ns)

    def put_bytes(self, topic: str, cls: type, data: bytes, t_ns: int) -> None:
        self._channel(topic, cls).log(data, log_time=t_ns + self.offset_ns)
        self.sent += 1

    def _crop(self, msg):
        """The frame cropped to ``frame_crop`` around the last spot, in sensor coordinates."""
        import numpy as np

        n = self.frame_crop
        img = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)[:, :msg.width]
        # The spot is in sensor coordinates; this frame may already be a crop at (roi_x, roi_y).
        cx, cy = self._spot[0] - msg.roi_x, self._spot[1] - msg.roi_y
        x0, y0 = crop_origin(msg.width, msg.height, cx, cy, n)
        out = type(msg)()
        out.CopyFrom(msg)
        out.width = out.height = out.step = n
        out.data = np.ascontiguousarray(img[y0:y0 + n, x0:x0 + n]).tobytes()
        out.roi_x, out.roi_y = msg.roi_x + x0, msg.roi_y + y0
        return out

    def pace(self, t_ns: int) -> None:
        """Hold the run to ``speed`` x real time; tell viewers the trial's time."""
        if self.speed:
            delay = self._wall0 + t_ns * 1e-9 / self.speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        self.broadcast_time(t_ns)

    def broadcast_time(self, t_ns: int) -> None:
        now = t_ns + self.offset_ns
        if now > self._last_time_ns:
            self.server.broadcast_time(now)
            self._last_time_ns = now

    def finish(self, t_ns: int) -> None:
        self.broadcast_time(t_ns)

    def close(self) -> None:
        self.server.stop()

    def __enter__(self) -> "LiveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
