"""Driver links of the services: CAN frames and camera streams in place of the in-process links.

In the in-process trial the bench and the servo/target exchange plain tuples on ``link/*``
topics. As services they exchange CAN frames (``drivers/can/pts.dbc``, encoded by cantools) on a
CAN bus chosen by name (``socketcan`` in the lab, ``zenoh`` across processes here, ``virtual`` in
one process), and camera frames come from a camera driver. A frame that does not decode (unknown
id, wrong length, out of range) is rejected and counted by the codec, never passed on.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from typing import Any

import can
import numpy as np

from drivers.can.bus import open_bus
from drivers.can.codec import CanCodec, CanFrameError

log = logging.getLogger("rig.links")


class CanPort:
    """One CAN bus + codec shared by the links of a service; receives once, dispatches by message."""

    def __init__(self, interface: str, channel: str, **kwargs) -> None:
        self.bus = open_bus(interface, channel, **kwargs)
        self.codec = CanCodec()
        self.queues: dict[str, deque] = {}
        self.sent = 0
        self.send_errors = 0
        self._closed = False
        self._reader: threading.Thread | None = None
        self._wake: threading.Event | None = None

    def want(self, name: str) -> deque:
        return self.queues.setdefault(name, deque(maxlen=10000))

    def _dispatch(self, msg: can.Message) -> None:
        # A well-known frame nobody here reads (the target hears the gyro) costs no decode; unknown
        # ids still go through the codec, which rejects and counts them.
        name = self.codec.name_of(msg)
        if name is not None and name not in self.queues:
            return
        try:
            name, signals = self.codec.decode(msg)
        except CanFrameError:
            return  # counted by the codec (codec.rejected)
        q = self.queues.get(name)
        if q is not None:
            q.append((signals, msg.timestamp))

    def pump(self) -> None:
        """Receive what is waiting (when no reader thread does it)."""
        if self._reader is not None:
            return
        while True:
            msg = self.bus.recv(timeout=0)
            if msg is None:
                return
            self._dispatch(msg)

    def start_reader(self, wake: threading.Event) -> None:
        """Receive on a thread and wake the host at each frame (a sensor-triggered service)."""
        if self._reader is not None:
            return
        self._wake = wake

        def run() -> None:
            while not self._closed:
                try:
                    msg = self.bus.recv(timeout=0.2)
                except can.CanError:
                    if self._closed:
                        return
                    continue
                if msg is not None:
                    self._dispatch(msg)
                    wake.set()

        self._reader = threading.Thread(target=run, name="can-reader", daemon=True)
        self._reader.start()

    def send(self, name: str, **signals) -> None:
        try:
            frame = self.codec.encode(name, **signals)
        except CanFrameError as exc:
            self.send_errors += 1
            if self.send_errors == 1 or self.send_errors % 1000 == 0:
                log.warning("not sent: %s (%d so far)", exc, self.send_errors)
            return
        try:
            self.bus.send(frame)
            self.sent += 1
        except can.CanError as exc:
            self.send_errors += 1
            log.warning("CAN send failed: %s", exc)

    @property
    def rejected(self) -> int:
        return sum(self.codec.rejected.values())

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self._reader is not None:
                self._reader.join(timeout=1.0)
            self.bus.shutdown()


class CanInput:
    """A link topic fed by one CAN message: each frame becomes an (x, y) tuple for the node."""

    def __init__(self, port: CanPort, name: str, fields: tuple[str, str], wake: bool = False,
                 on_receive=None) -> None:
        self.port, self.name, self.fields = port, name, fields
        self.on_receive = on_receive   # called when frames came (the bench's lockstep with the servo)
        self.queue = port.want(name)
        self.received = 0
        self.last_sent_s = 0.0          # the newest frame's send time (the sender's clock)
        self.wake = wake

    def wake_on(self, event: threading.Event) -> None:
        if self.wake:
            self.port.start_reader(event)

    def poll(self, now_ns: int) -> list[Any]:
        self.port.pump()
        out = []
        while self.queue:
            sig, ts = self.queue.popleft()
            out.append((float(sig[self.fields[0]]), float(sig[self.fields[1]])))
            self.last_sent_s = ts
        self.received += len(out)
        if out and self.on_receive is not None:
            self.on_receive()
        return out

    def send(self, now_ns: int, msg: Any) -> None:
        raise TypeError(f"{self.name} is an input link")

    def close(self) -> None:
        self.port.close()


class CanOutput:
    """A link topic sent as one CAN message; ``every`` decimates (e.g. a 5 kHz gyro to a 1 kHz bus)."""

    def __init__(self, port: CanPort, name: str, fields: tuple[str, str], every: int = 1, limit: float = math.inf,
                 extra: dict | None = None):
        self.port, self.name, self.fields, self.every = port, name, fields, max(1, every)
        self.limit = limit
        self.extra = extra or {}   # the message's other signals (e.g. enable, status), fixed
        self._n = 0

    def poll(self, now_ns: int) -> list[Any]:
        return []

    def send(self, now_ns: int, msg: Any) -> None:
        self._n += 1
        if (self._n - 1) % self.every:
            return
        a, b = msg
        lim = self.limit
        self.port.send(self.name, **self.extra,
                       **{self.fields[0]: min(max(a, -lim), lim), self.fields[1]: min(max(b, -lim), lim)})

    def close(self) -> None:
        self.port.close()


class LatestCanOutput(CanOutput):
    """Sends only the newest value of each wake-up, after the node's steps: a 5 kHz physics node
    stepped in batches hands the servo its freshest gyro sample, not the oldest of the batch."""

    def __init__(self, *args, on_sent=None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._latest = None
        self.on_sent = on_sent   # called with the wall time of each frame sent

    def send(self, now_ns: int, msg: Any) -> None:
        self._latest = msg

    def after_steps(self, now_ns: int) -> None:
        if self._latest is not None:
            msg, self._latest = self._latest, None
            CanOutput.send(self, now_ns, msg)
            if self.on_sent is not None:
                self.on_sent(time.time_ns())


class SetpointPlayer:
    """Target service: streams a TargetSetpointBlock to the target-mirror driver as CAN frames,
    one every ``1/rate_hz``, each when its time comes (the host polls it every tick)."""

    def __init__(self, port: CanPort, rate_hz: float) -> None:
        self.port = port
        self.period_ns = round(1e9 / rate_hz)
        self.queue: deque[tuple[int, float, float]] = deque()
        self._next_ns = 0

    def send(self, now_ns: int, block: Any) -> None:
        if isinstance(block, tuple):       # a single setpoint (e.g. back to zero at the end): now
            self.queue.clear()
            self.queue.append((now_ns, *block))
            return
        t = block.t0_ns + np.arange(len(block.x), dtype=np.int64) * block.dt_ns
        for ti, x, y in zip(t.tolist(), block.x, block.y):
            if ti >= self._next_ns:
                self.queue.append((ti, x, y))
                self._next_ns = ti + self.period_ns

    def poll(self, now_ns: int) -> list[Any]:
        # Drain the bus even though the target reads nothing from it: frames left unread fill the
        # receive FIFO, and with reliable BLOCK publishers that stalls every sender on the bus.
        self.port.pump()
        last = None
        while self.queue and self.queue[0][0] <= now_ns:
            last = self.queue.popleft()
        if last is not None:  # late samples are skipped: only the newest setpoint is worth sending
            self.port.send("TargetSetpoint", x=last[1], y=last[2])
        return []

    def close(self) -> None:
        self.port.close()
