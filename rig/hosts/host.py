"""The Zenoh host: runs one node as a service process on the wall clock.

Like ros2_control's loop, the host does read -> update -> write around a pure node:

* read: decode what arrived on the node's Zenoh subscriptions (a bounded FIFO per key, never
  work on Zenoh's receive thread) and poll its driver links (CAN, camera); a payload that does
  not decode is counted and logged with its key, never fatal;
* update: ``node.step(t_ns, inbox)`` at every scheduled time that is due (a 5 kHz physics node
  on a 1 kHz host wake-up steps five times: its simulated time stays on its own grid), or, for
  an event-driven node (period 0), whenever input arrived, or, with ``trigger``, whenever input
  arrived on that topic (the servo runs on each gyro frame, like a sensor-triggered drive).
  Input wakes the loop at once (callbacks set an event), so reacting costs no tick of waiting;
* write: schema messages go out on ``rig/<rig-id>/<topic>`` with the node's exact bytes (held
  until ``deliver_ns`` when the node asks), link outputs go to their driver.

Time: the node's time comes from the rig's clock (``rig/clock.py``): the wall clock on real
hardware, the virtual bench's clock on virtual hardware (the bench host is its master and
publishes ``bench/clock``; every other host follows it). Tick lateness, latency and on-time
figures are measured on the wall clock either way.

It keeps a liveliness token ``rig/<rig-id>/<service>``, measures its own tick lateness (jitter)
and input latency, publishes a ServiceStatus heartbeat each second, sends ``READY=1`` and
watchdog pings to systemd from the tick (when ``NOTIFY_SOCKET`` is set), and on SIGTERM/SIGINT
stops cleanly: the node's ``finish`` outputs (motors commanded safe, blocks flushed) are sent,
service shutdown hooks run (files finished), the session is closed.
"""

from __future__ import annotations

import heapq
import json
import logging
import queue
import signal
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np
import zenoh

from rig.core import messages as m
from rig.core.node import Node, Out
from rig.core.topics import CLOCK, STATUS, WIRE
from rig.hosts.clock import WallClock, tick_handler

log = logging.getLogger("rig.host")


class Link(Protocol):
    """A driver-side connection for one link topic (CAN bus, camera, ...)."""

    def poll(self, now_ns: int) -> list[Any]: ...
    def send(self, now_ns: int, msg: Any) -> None: ...
    def close(self) -> None: ...


@dataclass
class HostStats:
    lateness_us: deque = field(default_factory=lambda: deque(maxlen=5000))
    latency_us: deque = field(default_factory=lambda: deque(maxlen=5000))        # wall clock
    clock_latency_us: deque = field(default_factory=lambda: deque(maxlen=5000))  # the rig's clock
    ticks: int = 0
    on_time: int = 0
    received: int = 0
    sent: int = 0
    undecodable: Counter = field(default_factory=Counter)
    overruns: int = 0

    def percentile(self, q: deque, p: float) -> float:
        return float(np.percentile(np.fromiter(q, float), p)) if q else 0.0


class ServiceHost:
    """Runs ``node`` for ``service`` of rig ``rig_id`` on ``session``, waking ``tick_hz`` times a second.

    ``latency(topic, msg)`` returns the rig-clock stamp at which an input originated (or None):
    the host measures its latency on both clocks."""

    def __init__(self, service: str, node: Node, rig_id: str, session: zenoh.Session, tick_hz: float,
                 links: dict[str, Link] | None = None, notifier=None,
                 latency: Callable[[str, Any], int | None] | None = None,
                 on_time: Callable[[], bool] | None = None, extra_status: Callable[[], dict] | None = None,
                 on_stop: Callable[[], None] | None = None, trigger: str | None = None,
                 max_catchup_s: float = 1.0, also_on: tuple[str, ...] = (),
                 trigger_timeout_s: float = 0.01, clock=None,
                 barrier=None) -> None:
        self.service = service
        self.node = node
        self.rig_id = rig_id
        self.session = session
        self.tick_ns = round(1e9 / tick_hz)
        self.links = links or {}
        self.notifier = notifier
        self.latency = latency
        self.on_time_fn = on_time
        self.extra_status = extra_status
        self.on_stop = on_stop
        self.barrier = barrier         # may the node step at t? (rig.clock's lockstep barriers)
        self.announce: Callable[[], tuple[int, int] | None] | None = None   # the bench's next frame, for its ticks
        self.stats = HostStats()
        self.stop_event = threading.Event()
        self._pending: list[tuple[int, int, Out]] = []
        self._order = 0
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._subs: dict[str, Any] = {}
        self._queues: dict[str, deque] = {}
        self.wake = threading.Event()      # set by input callbacks: the loop reacts at once
        self.trigger = trigger
        self.also_on = tuple(also_on)
        self.trigger_timeout_ns = int(trigger_timeout_s * 1e9)
        self._last_trigger_ns = 0
        self.step_errors = 0
        self.max_catchup_ns = int(max_catchup_s * 1e9)
        self._status_seq = 0
        self._fault_seq = 0
        self._bulk: BackgroundPublisher | None = None
        self.started_ns = 0
        self.clock = clock if clock is not None else WallClock()
        self._clock_seq = 0
        self._node_now = 0

    # -- wiring -----------------------------------------------------------------------
    def key(self, topic: str) -> str:
        return f"rig/{self.rig_id}/{topic}"

    def _publisher(self, topic: str) -> zenoh.Publisher:
        pub = self._pubs.get(topic)
        if pub is None:
            # Commands and recorded data must never be dropped silently: BLOCK instead of DROP; the
            # control path goes first in Zenoh's queues, bulk data last.
            # A clock tick is the exception: the next one replaces it, and it must never back-pressure the bench.
            cc = zenoh.CongestionControl.DROP if topic == CLOCK.name else zenoh.CongestionControl.BLOCK
            pub = self.session.declare_publisher(self.key(topic), congestion_control=cc,
                                                 reliability=zenoh.Reliability.RELIABLE,
                                                 priority=priority_of(topic))
            self._pubs[topic] = pub
        return pub

    def _declare(self) -> None:
        for topic in self.node.subscriptions:
            if topic in self.links:
                continue
            if topic not in WIRE:
                raise ValueError(f"{self.service}: no driver link and no wire topic for {topic!r}")
            self._subs[topic] = self.session.declare_subscriber(self.key(topic), self._on_sample(topic))
        if self.clock.kind == "bench" and not self.clock.master:
            # Ticks update the followed clock on Zenoh's thread (a few us); they wake only a node
            # in lockstep (a barrier), which may step as soon as the bench's time has moved.
            key = self.key(CLOCK.name)
            self._subs[CLOCK.name] = self.session.declare_subscriber(
                key, tick_handler(self.clock, lambda exc: self._undecodable(key, exc),
                                  self.wake if self.barrier is not None else None))
        for link in self.links.values():
            wake_on = getattr(link, "wake_on", None)
            if wake_on is not None:
                wake_on(self.wake)
        # Links that send once per wake-up, after the node's steps (the newest sample only).
        self._after_steps = [link for link in self.links.values() if hasattr(link, "after_steps")]
        self._token = self.session.liveliness().declare_token(f"rig/{self.rig_id}/{self.service}")

    def _on_sample(self, topic: str):
        """A callback on Zenoh's thread: copy the payload into the topic's queue and wake the loop.
        Decoding and all other work happen on the loop's thread."""
        q = self._queues.setdefault(topic, deque())
        wake = self.wake

        def on_sample(sample) -> None:
            q.append((str(sample.key_expr), sample.payload.to_bytes()))
            wake.set()
        return on_sample

    def _publish_clock(self, now: int, wall: int) -> None:
        tick = m.BenchClock(header=m.header(now, self._clock_seq, self.service), wall_ns=wall,
                            paused_ns=self.clock.paused_ns)
        nxt = self.announce() if self.announce is not None else None
        if nxt is not None:
            tick.next_frame_seq, tick.next_frame_ns = nxt
        self._clock_seq += 1
        self._publisher(CLOCK.name).put(tick.SerializeToString())

    # -- read / write -----------------------------------------------------------------
    def _read(self, now: int, wall: int | None = None) -> dict[str, list]:
        inbox: dict[str, list] = {t: [] for t in self.node.subscriptions}
        for topic, q in self._queues.items():
            cls = WIRE[topic].cls
            while q:
                key, payload = q.popleft()
                try:
                    msg = m.decode(cls, payload)
                except m.DecodeError as exc:
                    self._undecodable(key, exc)
                    continue
                self.stats.received += 1
                if self.barrier is not None:
                    self.barrier.on_input(topic, msg)
                if self.latency is not None:
                    origin = self.latency(topic, msg)
                    if origin is not None:
                        self.stats.clock_latency_us.append((now - origin) / 1e3)
                        self.stats.latency_us.append(((wall or now) - self.clock.to_wall(origin)) / 1e3)
                inbox[topic].append(msg)
        for topic, link in self.links.items():
            got = link.poll(now)   # output links are polled too: they pace what they send
            if topic in inbox:
                inbox[topic].extend(got)
        return inbox

    def _undecodable(self, key: str, exc: Exception) -> None:
        self.stats.undecodable[key] += 1
        n = self.stats.undecodable[key]
        if n == 1 or n % 1000 == 0:
            log.warning("%s: undecodable payload on %s (%d so far): %s", self.service, key, n, exc)

    def publish(self, now: int, outs: list[Out] | None) -> None:
        for out in outs or ():
            if out.deliver_ns is not None and out.deliver_ns > now:
                self._order += 1
                heapq.heappush(self._pending, (out.deliver_ns, self._order, out))
                continue
            self._write(now, out)

    def _write(self, now: int, out: Out) -> None:
        link = self.links.get(out.topic)
        if link is not None:
            link.send(now, out.msg)
            return
        if out.topic in WIRE:
            data = out.msg.SerializeToString()
            if out.topic in BULK:
                self._bulk_publisher().put(out.topic, data)
            else:
                self._publisher(out.topic).put(data)
            self.stats.sent += 1

    def _bulk_publisher(self) -> "BackgroundPublisher":
        if self._bulk is None:
            self._bulk = BackgroundPublisher(self._publisher)
        return self._bulk

    def _flush_pending(self, now: int) -> None:
        while self._pending and self._pending[0][0] <= now:
            _, _, out = heapq.heappop(self._pending)
            self._write(now, out)

    def _step(self, t_ns: int, inbox: dict[str, list]) -> list[Out]:
        """One node step; an exception is logged and counted, and the service goes on."""
        try:
            return self.node.step(t_ns, inbox)
        except Exception:  # noqa: BLE001 - a service must outlive one bad step (counted, logged)
            self.step_errors += 1
            if self.step_errors == 1 or self.step_errors % 1000 == 0:
                log.exception("%s: node step failed (%d so far)", self.service, self.step_errors)
            return []

    # -- status -----------------------------------------------------------------------
    def status_message(self, wall: int, state: str = "running") -> m.ServiceStatus:
        """``wall``: the wall clock now (uptime); the header carries the rig's clock."""
        st = self.stats
        up = (wall - self.started_ns) * 1e-9 if self.started_ns else 0.0
        extra = self.extra_status() if self.extra_status else {}
        extra.update(self.clock.status())
        if self.barrier is not None:
            extra.update(self.barrier.status())
        if self.clock.kind != "wall" and st.clock_latency_us:
            extra["latency_clock_p50_us"] = st.percentile(st.clock_latency_us, 50)
            extra["latency_clock_p99_us"] = st.percentile(st.clock_latency_us, 99)
        extra["undecodable_by_key"] = dict(st.undecodable)
        extra["overruns"] = st.overruns
        extra["step_errors"] = self.step_errors
        if self._bulk is not None:
            extra["bulk_dropped"] = self._bulk.dropped
        msg = m.ServiceStatus(
            header=m.header(self._node_now or wall, self._status_seq, self.service), service=self.service,
            rate_hz=st.ticks / up if up > 0 else 0.0,
            jitter_p50_us=st.percentile(st.lateness_us, 50), jitter_p99_us=st.percentile(st.lateness_us, 99),
            latency_p50_us=st.percentile(st.latency_us, 50), latency_p99_us=st.percentile(st.latency_us, 99),
            on_time=st.on_time / st.ticks if st.ticks else 0.0, received=st.received, sent=st.sent,
            undecodable=sum(st.undecodable.values()), rejected=int(extra.get("rejected", 0)), uptime_s=up,
            state=state, json=json.dumps(extra, sort_keys=True, default=str))
        self._status_seq += 1
        return msg

    def _publish_status(self, wall: int, state: str = "running") -> None:
        self._publisher(STATUS.name).put(self.status_message(wall, state).SerializeToString())

    def _clock_now(self, wall: int) -> int | None:
        """The node's time: the master clock advances here (once per wake-up), a followed one
        reports the bench's time (None before its first tick), the wall clock is ``wall``."""
        if self.clock.master:
            return self.clock.advance(wall)
        if self.clock.kind == "wall":
            return wall
        return self.clock.now()

    # -- loop -------------------------------------------------------------------------
    def install_signal_handlers(self) -> None:
        def stop(signum, frame):  # noqa: ARG001
            self.stop_event.set()
        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)

    def run(self, duration_s: float | None = None) -> None:
        self._declare()
        period = self.node.period_ns
        start = time.time_ns()
        self.started_ns = start
        next_node: int | None = None     # scheduled node times, on the node's own grid (rig clock)
        next_wake = start                # wake-ups, on the wall clock
        next_status = start + 1_000_000_000
        wd = self.notifier.watchdog_period_s if self.notifier is not None else None
        wd_ns = int(wd * 1e9 / 2) if wd else None
        next_wd = start
        end = start + int(duration_s * 1e9) if duration_s else None
        waiting_logged = start + 5_000_000_000
        if self.notifier is not None:
            self.notifier.ready()
            self.notifier.status(f"{self.service} running")
        inbox: dict[str, list] = {t: [] for t in self.node.subscriptions}
        try:
            while not self.stop_event.is_set():
                timeout = (next_wake - time.time_ns()) / 1e9
                if timeout > 0:
                    self.wake.wait(timeout)
                self.wake.clear()
                wall = time.time_ns()
                woke_early = wall < next_wake
                if not woke_early:
                    self.stats.lateness_us.append((wall - next_wake) / 1e3)
                if self.clock.master:
                    # Inputs first: the lockstep gates decide on what has arrived by now (the
                    # servo's answer to the last gyro sample), not on what came a wake-up ago.
                    for topic, msgs in self._read(self._node_now or wall, wall).items():
                        inbox[topic].extend(msgs)
                now = self._clock_now(wall)
                if now is None:   # following the bench's clock, and no tick yet: nothing may step
                    if wall >= waiting_logged:
                        log.warning("%s: waiting for the bench clock on %s (services.clock = 'bench'; on real "
                                    "hardware set services.clock = 'wall')", self.service, self.key(CLOCK.name))
                        waiting_logged = wall + 30_000_000_000
                    now = self._node_now
                    ready = False
                else:
                    self._node_now = now
                    ready = True
                    if next_node is None and period:
                        next_node = (now // period + 1) * period
                # What arrives between node steps waits in the inbox for the next step: nothing is lost.
                if not self.clock.master:
                    for topic, msgs in self._read(now, wall).items():
                        inbox[topic].extend(msgs)
                ran = False
                if ready:
                    self._flush_pending(now)
                    ran, inbox, next_node = self._update(now, inbox, period, next_node, wall)
                if ran:
                    if self.clock.master:
                        # The tick first: a sample sent after it finds its instant known.
                        self._publish_clock(now, wall)
                    for link in self._after_steps:
                        link.after_steps(now)
                    self.stats.ticks += 1
                    late = (wall - next_wake) if not woke_early else 0
                    if (self.on_time_fn is None or self.on_time_fn()) and late < self.tick_ns // 2:
                        self.stats.on_time += 1
                elif self.clock.master and not woke_early:
                    self._publish_clock(now, wall)   # holding: followers still learn the bench is alive
                if wd_ns and wall >= next_wd:
                    self.notifier.watchdog()
                    next_wd = wall + wd_ns
                if wall >= next_status:
                    self._publish_status(wall)
                    next_status += 1_000_000_000
                if woke_early:
                    continue
                next_wake += self.tick_ns
                if wall - next_wake > 100 * self.tick_ns:  # stalled (VM hiccup): do not burst to catch up
                    self.stats.overruns += 1
                    next_wake = wall + self.tick_ns
                if end is not None and wall >= end:
                    break
        finally:
            self.shutdown()

    def _update(self, now: int, inbox: dict[str, list], period: int, next_node: int | None, wall: int = 0):
        """The node steps due at ``now``; returns (stepped?, the emptied or kept inbox, next node time)."""
        ran = False
        if self.trigger is not None:
            # On the trigger (a gyro frame), and also on anything urgent (an e-stop) or when
            # the trigger has been silent for too long (the node then sees no new sample).
            urgent = any(inbox[t] for t in self.also_on if t in inbox)
            if (not urgent and self.barrier is not None and inbox[self.trigger]
                    and not self.barrier.may_step(now, wall)):
                return False, inbox, next_node   # lockstep: the input of this instant is on its way
            if inbox[self.trigger] or urgent or now - self._last_trigger_ns > self.trigger_timeout_ns:
                self._last_trigger_ns = now
                self.publish(now, self._step(now, inbox))
                if self.barrier is not None:
                    self.barrier.stepped(now)
                return True, {t: [] for t in inbox}, next_node
            return False, inbox, next_node
        if period:
            steps = 0
            if now - next_node > self.max_catchup_ns:
                # Stalled for longer than the node may catch up on (a wall-clock bench: its plant
                # pauses with the process instead of running open-loop through the stall in one
                # burst). Skip ahead and count it.
                self.stats.overruns += 1
                next_node = (now // period) * period
            while next_node <= now:
                if self.barrier is not None and not self.barrier.may_step(next_node, wall):
                    break          # an input due by then is still on its way (lockstep): wait for it
                self.publish(now, self._step(next_node, inbox))
                inbox = {t: [] for t in inbox}
                next_node += period
                steps += 1
                ran = True
                if steps > 1000:  # more than 1000 periods behind: resynchronise, count it
                    self.stats.overruns += 1
                    next_node = (now // period + 1) * period
                    break
            return ran, inbox, next_node
        if any(inbox.values()):
            self.publish(now, self._step(now, inbox))
            return True, {t: [] for t in inbox}, next_node
        return False, inbox, next_node

    def shutdown(self) -> None:
        wall = time.time_ns()
        now = wall if self.clock.kind == "wall" else (self.clock.now() or self._node_now or wall)
        if self.notifier is not None:
            self.notifier.stopping()
        try:
            # What arrived since the last step is still handled (the recorder writes it).
            last = self._read(now)
            if any(last.values()):
                self.publish(now, self._step(now, last))
            self.publish(now, self.node.finish(now))
            while self._pending:
                _, _, out = heapq.heappop(self._pending)
                self._write(now, out)
            self._publish_status(wall, "stopped")
        except Exception:  # noqa: BLE001 - shutdown must go on (files, motors) whatever failed here
            log.exception("%s: error while stopping", self.service)
        finally:
            if self._bulk is not None:
                self._bulk.close()
            if self.on_stop is not None:
                self.on_stop()
            for link in self.links.values():
                link.close()
            try:
                self._token.undeclare()
            except Exception:  # noqa: BLE001
                pass


# Control-path topics first in Zenoh's queues; camera frames (300 KB each) last.
_REALTIME = {"camera/boresight", "controller/velocity_cmd", "servo/estop", "trial/events"}
BULK = {"camera/frame", "bench/frames"}


def priority_of(topic: str) -> zenoh.Priority:
    if topic in _REALTIME:
        return zenoh.Priority.REAL_TIME
    if topic in BULK:
        return zenoh.Priority.DATA_LOW
    return zenoh.Priority.DATA


class BackgroundPublisher:
    """Puts bulk payloads (frames) from its own thread, so that a slow subscriber (the recorder
    compressing frames) back-pressures this thread and never the control tick. The queue is
    bounded: under sustained overload the oldest frame is dropped and counted (the recorder
    sees the gap in the sequence numbers)."""

    def __init__(self, publisher_for: Callable[[str], zenoh.Publisher], size: int = 128) -> None:
        # 128 frames = 2.5 s at 50 Hz (~40 MB of 640x480): rides out the recorder's stalls on a busy VM.
        self._publisher_for = publisher_for
        self._q: queue.Queue = queue.Queue(maxsize=size)
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="bulk-publisher", daemon=True)
        self._thread.start()

    def put(self, topic: str, data: bytes) -> None:
        while True:
            try:
                self._q.put_nowait((topic, data))
                return
            except queue.Full:
                try:
                    self._q.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            topic, data = item
            try:
                self._publisher_for(topic).put(data)
            except Exception as exc:  # noqa: BLE001 - a failed put is logged, the thread carries on
                log.warning("bulk put on %s failed: %s", topic, exc)

    def close(self, timeout: float = 5.0) -> None:
        """Publish what is queued (bounded wait), then stop; never blocks shutdown for long."""
        try:
            self._q.put(None, timeout=timeout)
        except queue.Full:
            return  # the worker is stuck in a blocked put: give up on the rest, shutdown goes on
        self._thread.join(timeout)
