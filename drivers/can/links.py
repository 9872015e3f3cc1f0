"""Driver links of the services: CAN frames and camera streams in place of the in-process links.

In the in-process trial the bench and the servo/target exchange plain tuples on ``link/*``
topics. As services they exchange CAN frames (``drivers/can/pts.dbc``, encoded by cantools) on a
CAN bus chosen by name (``socketcan`` in the lab, ``zenoh`` across processes here, ``virtual`` in
one process), and camera frames come from a camera driver. A frame that does not decode (unknown
id, wrong length, out of range) is rejected and counted by the codec, never passed on.
"""

from __future__ import annotations

import bisect
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

import can
import numpy as np

from drivers.can.bus import open_bus
from drivers.can.codec import CanCodec, CanFrameError, RepeatedFrame
from rig.core.node import Link

log = logging.getLogger("rig.links")


class CanPort:
    """One CAN bus + codec shared by the links of a service; receives once, dispatches by message."""

    def __init__(self, interface: str, channel: str, **kwargs) -> None:
        self.bus = open_bus(interface, channel, **kwargs)
        self.codec = CanCodec()
        self.queues: dict[str, deque] = {}
        self.repeats: dict[str, deque] = {}     # message -> counters of its retransmitted frames
        self.sent = 0
        self.send_errors = 0
        self._closed = False
        self._reader: threading.Thread | None = None
        self._wake: threading.Event | None = None

    def want(self, name: str) -> deque:
        """The queue of message ``name``'s decoded frames; the bus then accepts that id (and only
        the ids wanted: acceptance filters, in hardware on SocketCAN and per key on the Zenoh bus)."""
        if name not in self.queues:
            self.queues[name] = deque(maxlen=10000)
            self.bus.set_filters([{"can_id": self.codec.frame_id(n), "can_mask": 0x7FF, "extended": False}
                                  for n in self.queues])
        return self.queues[name]

    def transmit_only(self) -> None:
        """This service reads nothing from the bus (the target): the acceptance filter passes only
        an id the rig's database does not use, so no frame of the rig reaches it (no Zenoh
        subscription carries them, no kernel filter lets them through), instead of every frame
        on the bus being received and dropped here. python-can has no "accept nothing" filter
        (an empty list means "accept everything")."""
        if self.queues:
            raise RuntimeError("transmit_only() on a port that reads messages")
        used = self.codec.standard_ids()
        unused = next(i for i in range(0x7FF, -1, -1) if i not in used)   # the highest free id
        self.bus.set_filters([{"can_id": unused, "can_mask": 0x7FF, "extended": False}])

    def accept_repeats(self, name: str) -> deque:
        """Take retransmissions of ``name`` (a frame repeating the previous counter): the queue
        of their counters, for the reader to answer again; they are not rejections."""
        self.codec.repeats_ok.add(name)
        return self.repeats.setdefault(name, deque(maxlen=256))

    def _dispatch(self, msg: can.Message) -> None:
        # A well-known frame nobody here reads (the target hears the gyro) costs no decode; unknown
        # ids still go through the codec, which rejects and counts them.
        name = self.codec.name_of(msg)
        if name is not None and name not in self.queues:
            return
        try:
            name, signals = self.codec.decode(msg)
        except RepeatedFrame as rep:
            self.repeats[rep.name].append(rep.counter)
            return
        except CanFrameError:
            return  # counted by the codec (codec.rejected)
        q = self.queues.get(name)
        if q is not None:
            q.append((signals, msg.timestamp))

    def pump(self) -> None:
        """Receive what is waiting (when no reader thread or listener does it)."""
        if self._wake is not None:
            return
        while True:
            msg = self.bus.recv(timeout=0)
            if msg is None:
                return
            self._dispatch(msg)

    def fifo_wake(self, name: str):
        """A wait for the host's loop that receives message ``name`` on the waiting thread
        itself (:meth:`drivers.can.zenoh_bus.ZenohCanBus.fifo_wake`), or None where the bus
        cannot: the loop then waits on its Event and the frames come through the reader."""
        make = getattr(self.bus, "fifo_wake", None)
        if make is None:
            return None
        self.want(name)
        return make(self.codec.frame_id(name), self._dispatch)

    def start_reader(self, wake: threading.Event) -> None:
        """Receive on a thread and wake the host at each frame (a sensor-triggered service).
        A bus that can hand frames over on its own receive thread (ZenohCanBus.set_listener)
        does so: decoding a frame is a few us, and the host wakes one thread handoff sooner."""
        if self._reader is not None or self._wake is not None:
            return
        self._wake = wake
        set_listener = getattr(self.bus, "set_listener", None)
        if set_listener is not None:
            def on_frame(msg: can.Message) -> None:
                self._dispatch(msg)
                wake.set()
            set_listener(on_frame)
            return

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


class Sample(tuple):
    """An (x, y) sample from a CAN frame, unpacking like a tuple, with the frame's rolling
    ``counter`` (in lockstep the sample's period on the bench's clock, mod 256)."""

    __slots__ = ()

    def __new__(cls, x: float, y: float, counter: int = 0) -> "Sample":
        return super().__new__(cls, (x, y, counter))

    def __iter__(self):
        return iter(tuple.__getitem__(self, slice(0, 2)))

    def __len__(self) -> int:
        return 2

    def __getitem__(self, i):
        return tuple.__getitem__(self, slice(0, 2))[i]

    def __eq__(self, other) -> bool:
        return tuple(self) == tuple(other)

    __hash__ = tuple.__hash__

    @property
    def counter(self) -> int:
        return tuple.__getitem__(self, 2)


class CanInput(Link):
    """A link topic fed by one CAN message: each frame becomes an (x, y) :class:`Sample`."""

    def __init__(self, port: CanPort, name: str, fields: tuple[str, str], wake: bool = False,
                 on_receive=None, accept=None, on_repeat=None, repeats: bool = False, paces: bool = False) -> None:
        self.port, self.name, self.fields = port, name, fields
        # paces: this frame is what the host's loop waits for each cycle (the lockstep's round
        # trip): the loop waits on the bus for it where the bus can (waker()).
        self.paces = paces
        # Retransmissions (repeats or on_repeat): a frame repeating the previous counter is the
        # sender asking again, not a new sample; on_repeat(counter) answers it again (the servo
        # re-sends the motor frame of a gyro sample it already answered). Counted in `repeated`.
        self.on_repeat = on_repeat
        self._repeats = port.accept_repeats(name) if (repeats or on_repeat is not None) else None
        self.repeated = 0
        # accept(counter) -> bool: a frame it refuses is counted in `refused` and dropped (the
        # bench in lockstep takes only the answer to the gyro sample it awaits).
        self.accept = accept
        self.refused = 0
        # called with the newest frame's counter when frames came (the bench's lockstep with the servo)
        self.on_receive = on_receive
        self.queue = port.want(name)
        self.received = 0
        self.last_sent_s = 0.0          # the newest frame's send time (the sender's clock)
        self.last_counter: int | None = None
        self.wake = wake
        self._latency_us: deque = deque(maxlen=5000)   # sender's send time (frame stamp) -> poll

    def wake_on(self, event: threading.Event) -> None:
        if self.wake:
            self.port.start_reader(event)

    def waker(self):
        return self.port.fifo_wake(self.name) if self.paces and self.wake else None

    def latencies(self):
        return self._latency_us

    def poll(self, now_ns: int) -> list[Any]:
        self.port.pump()
        while self._repeats:
            c = self._repeats.popleft()
            self.repeated += 1
            if self.on_repeat is not None:
                self.on_repeat(c)
        out = []
        now_s = time.time() if self.queue else 0.0
        while self.queue:
            sig, ts = self.queue.popleft()
            if ts:
                self._latency_us.append((now_s - ts) * 1e6)
            c = int(sig.get("counter", 0))
            if self.accept is not None and not self.accept(c):
                self.refused += 1
                continue
            out.append(Sample(float(sig[self.fields[0]]), float(sig[self.fields[1]]), c))
            self.last_sent_s = ts
            self.last_counter = c
        self.received += len(out)
        if out and self.on_receive is not None:
            self.on_receive(self.last_counter)
        return out

    def close(self) -> None:
        self.port.close()


class CanOutput(Link):
    """A link topic sent as one CAN message; ``every`` decimates (e.g. a 5 kHz gyro to a 1 kHz bus)."""

    def __init__(self, port: CanPort, name: str, fields: tuple[str, str], every: int = 1, limit: float = math.inf,
                 extra: dict | None = None, counter=None):
        self.port, self.name, self.fields, self.every = port, name, fields, max(1, every)
        self.limit = limit
        self.extra = extra or {}   # the message's other signals (e.g. enable, status), fixed
        # () -> the counter to send (an answer carries the counter of the sample it answers);
        # None: the codec's rolling counter.
        self.counter = counter
        self._n = 0
        self._last: tuple[Any, int | None] | None = None     # the newest frame sent (msg, counter)
        self.resent = 0

    def send(self, now_ns: int, msg: Any) -> None:
        self._n += 1
        if (self._n - 1) % self.every:
            return
        self._put(msg, self.counter() if self.counter is not None else None)

    def resend(self, counter: int | None = None) -> bool:
        """Send the newest frame again (a retransmission: same values, same counter), if there is
        one and, given ``counter``, it carries that counter."""
        if self._last is None or (counter is not None and self._last[1] != counter & 0xFF):
            return False
        self.resent += 1
        self._put(*self._last)
        return True

    def _put(self, msg: Any, counter: int | None) -> None:
        self._last = (msg, None if counter is None else counter & 0xFF)
        a, b = msg
        lim = self.limit
        extra = self.extra if counter is None else {**self.extra, "counter": counter & 0xFF}
        self.port.send(self.name, **extra,
                       **{self.fields[0]: min(max(a, -lim), lim), self.fields[1]: min(max(b, -lim), lim)})

    def close(self) -> None:
        self.port.close()


class LatestCanOutput(CanOutput):
    """Sends only the newest value of each wake-up, after the node's steps: a 5 kHz physics node
    stepped in batches hands the servo its freshest gyro sample, not the oldest of the batch."""

    def __init__(self, *args, on_sent=None, period_ns: int | None = None, resend_due=None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._latest = None
        # resend_due(wall_ns) -> bool: the newest frame is unanswered for long enough to send it
        # again (the bench's lockstep: a frame lost on its way, e.g. sent before the servo's
        # subscription reached the bench, must not hold the world forever).
        self.resend_due = resend_due
        self.on_sent = on_sent   # called with the wall time and the counter of each frame sent
        # With a period (lockstep), the counter is the sample's period on the rig's clock mod 256:
        # the receiver knows the instant it stands for.
        self.period_ns = period_ns

    def send(self, now_ns: int, msg: Any) -> None:
        self._latest = msg

    def poll(self, now_ns: int) -> list[Any]:
        if self.resend_due is not None and self._last is not None and self.resend_due(time.time_ns()):
            self.resend()
        return []

    def after_steps(self, now_ns: int) -> None:
        if self._latest is not None:
            msg, self._latest = self._latest, None
            counter = (now_ns // self.period_ns) & 0xFF if self.period_ns else None
            self._put(msg, counter)
            if self.on_sent is not None:
                self.on_sent(time.time_ns(), counter)


class SetpointPlayer(Link):
    """Target service: streams a TargetSetpointBlock to the target-mirror driver as CAN frames,
    one per ``1/rate_hz`` slot of the rig's clock, each ``lead_ns`` before its slot's time (the
    host polls it every tick). The frame's rolling counter is the slot number mod 256, so it
    still steps by one per frame and a driver that buffers can tell each setpoint's time
    (:class:`TimedSetpoints`); one that plays on arrival sees an ordinary setpoint stream.

    In exact lockstep the bench waits until the setpoints cover the period it steps over, so a
    frame lost on the way (sent before the bench's subscription was known to this sender, a
    dropped link) would hold the world for good. ``wanted()`` gives what the bench says it
    holds: (the newest setpoint instant, or -1, and the wall time that word came). If it still
    lacks setpoints already sent ``resend_ns`` after they went, they are sent again, the same
    values with the same counters, as a sender retransmits unacknowledged frames; the bench takes
    a repeated slot's newest word, so a retransmission costs time, never exactness."""

    def __init__(self, port: CanPort, rate_hz: float, lead_ns: int = 0, catch_up: bool = False,
                 wanted: Callable[[], tuple[int, int] | None] | None = None, resend_ns: int = 50_000_000,
                 epoch: Callable[[], int] | None = None) -> None:
        self.port = port
        self.period_ns = round(1e9 / rate_hz)
        self.lead_ns = lead_ns
        # catch_up (lockstep): every setpoint is sent, also after a stall of this process (the
        # bench waits for them); otherwise (real time) only the newest of those already due.
        self.catch_up = catch_up
        self.queue: deque[tuple[int, float, float]] = deque()
        self._last_sent: int | None = None   # the newest slot sent (None: none yet)
        self.wanted = wanted
        self.resend_ns = resend_ns
        # the setpoints sent last (slot, x, y): fewer than a counter's 256 slots, so a retransmitted
        # frame's counter names its slot
        self._sent: deque[tuple[int, float, float]] = deque(maxlen=128)
        self._sent_wall = 0                  # when a frame last went (wall clock)
        self.resent = 0                      # frames sent again
        # epoch() changes when the rig's time base does (a restarted bench starts again at 0): the
        # stream then starts afresh, not after the slots of the old time base.
        self.epoch = epoch
        self._epoch = epoch() if epoch is not None else None

    def _new_time_base(self) -> None:
        if self.epoch is None or self.epoch() == self._epoch:
            return
        self._epoch = self.epoch()
        self.queue.clear()
        self._sent.clear()
        self._last_sent = None

    def send(self, now_ns: int, block: Any) -> None:
        self._new_time_base()
        if isinstance(block, tuple):       # a single setpoint (e.g. back to zero at the end): next
            self.queue.clear()
            t = now_ns // self.period_ns * self.period_ns + self.lead_ns
            if self._last_sent is not None:
                t = max(t, self._last_sent + self.period_ns)
            self.queue.append((t, *block))
            return
        t = block.t0_ns + np.arange(len(block.x), dtype=np.int64) * block.dt_ns
        p = self.period_ns
        after = self.queue[-1][0] if self.queue else self._last_sent
        first = -(-int(t[0]) // p) * p                      # the first slot the block covers
        if after is not None:
            first = max(first, after + p)
        slots = np.arange(first, int(t[-1]) + 1, p, dtype=np.int64)   # the slots the block covers
        if len(slots):
            xs, ys = np.interp(slots, t, block.x), np.interp(slots, t, block.y)
            self.queue.extend(zip(slots.tolist(), xs.tolist(), ys.tolist()))

    def poll(self, now_ns: int) -> list[Any]:
        # Drain the bus even though the target reads nothing from it: frames left unread fill the
        # receive FIFO, and with reliable BLOCK publishers that stalls every sender on the bus
        # (a port made transmit_only receives none of the rig's frames: this costs nothing then).
        self.port.pump()
        self._new_time_base()
        self._resend_lacking()
        due = []
        while self.queue and self.queue[0][0] - self.lead_ns <= now_ns:
            due.append(self.queue.popleft())
        # After a stall, setpoints already past are not worth a frame in real time: the newest is.
        fresh = due if self.catch_up else [d for d in due if d[0] >= now_ns - self.period_ns] or due[-1:]
        for ti, x, y in fresh:
            counter = (ti // self.period_ns) & 0xFF
            if self._last_sent is not None and counter == (self._last_sent // self.period_ns) & 0xFF:
                continue   # a pause of exactly k x 256 slots: the receiver would refuse a repeated counter
            self._send(ti, x, y)
        return []

    def _send(self, ti: int, x: float, y: float, again: bool = False) -> None:
        self.port.send("TargetSetpoint", x=x, y=y, counter=(ti // self.period_ns) & 0xFF)
        self._sent_wall = time.time_ns()
        if not again:
            self._last_sent = ti
            self._sent.append((ti, x, y))

    def _resend_lacking(self) -> None:
        """Send again what the bench still lacks ``resend_ns`` after it went (see the class)."""
        said = self.wanted() if self.wanted is not None else None
        if said is None or self._last_sent is None:
            return
        until, heard_ns = said
        if until >= self._last_sent or heard_ns - self._sent_wall < self.resend_ns:
            return
        lacking = [s for s in self._sent if s[0] > until]
        for ti, x, y in lacking:
            self._send(ti, x, y, again=True)
        self.resent += len(lacking)
        if lacking:
            log.info("target setpoints after t = %.3f s not at the bench: %d sent again", until * 1e-9, len(lacking))

    def close(self) -> None:
        self.port.close()


def interp_at(t: int, tk, xk, yk) -> tuple[float, float]:
    """Both axes of the setpoints ``(tk, xk, yk)`` (instants ascending) at instant ``t``, bit for
    bit what ``np.interp(t, tk, xk)`` and ``np.interp(t, tk, yk)`` give: the same double
    operations in the same order as numpy's ``arr_interp`` (held before the first and after the
    last instant; the value itself on an instant; else slope * (t - t_j) + v_j, with numpy's
    fallbacks for a non-finite result). One call costs a bisection, where np.interp on a short
    window costs its array conversions."""
    if t <= tk[0]:
        return xk[0], yk[0]
    if t >= tk[-1]:
        return xk[-1], yk[-1]
    j = bisect.bisect_right(tk, t) - 1
    if tk[j] == t:
        return xk[j], yk[j]
    x = float(t)
    x0, x1 = float(tk[j]), float(tk[j + 1])
    return _lerp(x, x0, x1, xk[j], xk[j + 1]), _lerp(x, x0, x1, yk[j], yk[j + 1])


def _lerp(x: float, x0: float, x1: float, f0: float, f1: float) -> float:
    slope = (f1 - f0) / (x1 - x0)
    r = slope * (x - x0) + f0
    if r != r:                                 # numpy: on NaN try from the other end
        r = slope * (x - x1) + f1
        if r != r and f0 == f1:
            r = f0
    return r


@dataclass
class SetpointSamples:
    """Setpoints at the bench's physics rate, played sample by sample (TargetSetpointBlock's shape)."""

    t0_ns: int
    dt_ns: int
    x: list[float]
    y: list[float]


class TimedSetpoints(Link):
    """Bench side of the target mirror's CAN link, like a drive in CANopen's interpolated position
    mode: it buffers the setpoints (each one's time from its slot counter, see
    :class:`SetpointPlayer`) and hands the bench node, at every poll, the setpoints of the coming
    wake-up interpolated linearly to the physics rate. A setpoint that arrives late still
    counts from its time; past the newest one the mirror holds it."""

    def __init__(self, port: CanPort, rate_hz: float, physics_dt_ns: int, horizon_ns: int,
                 max_lead_ns: int = 0) -> None:
        self.port = port
        self.period_ns = round(1e9 / rate_hz)
        # A counter maps to the latest slot at most this far ahead: setpoints come at most the
        # sender's lead early, and up to (256 slots - that) late.
        self.ahead_slots = max_lead_ns // self.period_ns + 4
        self.dt_ns = physics_dt_ns
        self.horizon_ns = horizon_ns
        self.queue = port.want("TargetSetpoint")
        self.t: deque[int] = deque()
        self.x: deque[float] = deque()
        self.y: deque[float] = deque()
        self.received = 0
        self.late = 0
        self._played: deque[tuple[float, float]] = deque()   # see _samples
        self._played_t0 = 0

    def covered_until(self) -> int | None:
        """The newest setpoint's instant (the bench's lockstep waits until it covers a period)."""
        return self.t[-1] if self.t else None

    def _slot_time(self, counter: int, now_ns: int) -> int:
        top = now_ns // self.period_ns + self.ahead_slots
        return (top - ((top - int(counter)) & 0xFF)) * self.period_ns

    def poll(self, now_ns: int) -> list[Any]:
        self.port.pump()
        while self.queue:
            sig, _ = self.queue.popleft()
            t = self._slot_time(sig["counter"], now_ns)
            self.received += 1
            if t <= now_ns - self.horizon_ns:
                self.late += 1
            while self.t and self.t[-1] >= t:      # a restarted stream: the newest word counts
                self.t.pop(), self.x.pop(), self.y.pop()
                self._played.clear()
            if self.t and t - self.t[-1] > 2 * self.period_ns:
                # After a pause in the stream the mirror holds until the new one begins (it does
                # not creep towards it over the pause).
                self.t.append(t - self.period_ns), self.x.append(self.x[-1]), self.y.append(self.y[-1])
            self.t.append(t), self.x.append(float(sig["x"])), self.y.append(float(sig["y"]))
        if not self.t:
            return []
        # Keep one setpoint before the interval for the interpolation, drop older ones.
        start = now_ns - self.horizon_ns
        while len(self.t) > 1 and self.t[1] <= start:
            self.t.popleft(), self.x.popleft(), self.y.popleft()
        t0 = start // self.dt_ns * self.dt_ns
        n = 2 * self.horizon_ns // self.dt_ns + 1
        xs, ys = self._samples(t0, n)
        return [SetpointSamples(int(t0), self.dt_ns, xs, ys)]

    def _samples(self, t0: int, n: int) -> tuple[list[float], list[float]]:
        """The setpoints at ``t0 + k dt`` (k < n), linearly interpolated between the buffered
        ones and held beyond them, exactly as ``np.interp`` gives them (:func:`interp_at`).

        Consecutive polls share most of their instants, and an instant no later than the newest
        setpoint keeps its value while setpoints only come after it: those values are kept
        (``_played``, instants from ``_played_t0`` on) and only the new instants computed, so a
        poll costs a few interpolations, not ``n``. A restarted stream (setpoints replaced)
        forgets them."""
        dt, played = self.dt_ns, self._played
        if not played or self._played_t0 > t0 or self._played_t0 + len(played) * dt < t0:
            played.clear()
            self._played_t0 = t0
        while self._played_t0 < t0:
            played.popleft()
            self._played_t0 += dt
        tk, xk, yk = self.t, self.x, self.y
        newest = tk[-1]
        ts = self._played_t0 + len(played) * dt
        end = t0 + n * dt
        while ts < end and ts <= newest:
            played.append(interp_at(ts, tk, xk, yk))
            ts += dt
        xs = [p[0] for p in played]
        ys = [p[1] for p in played]
        if len(xs) < n:                       # beyond the newest setpoint: held (not kept)
            xs += [xk[-1]] * (n - len(xs))
            ys += [yk[-1]] * (n - len(ys))
        return xs, ys

    def close(self) -> None:
        self.port.close()
