"""The Zenoh host: runs one node as a service process, a thin shell around :class:`HostCore`.

Like ros2_control's loop, the host does read -> update -> write around a pure node:

* read: decode what arrived on the node's subscriptions (a queue per topic, filled on the
  transport's receive thread, decoded here; a payload that does not decode is counted and logged
  with its key, never fatal) and poll its driver links (CAN, camera);
* update: :meth:`HostCore.update` decides which steps are due (periodic on the node's own grid,
  on input, or on a trigger topic such as the servo's gyro frames; lockstep barriers) and steps
  the node. Input wakes the loop at once (callbacks set an event), so reacting costs no tick of
  waiting;
* write: schema messages go out on the rig's keys with the node's exact bytes (held until
  ``deliver_ns`` when the node asks), link outputs go to their driver.

Time comes from the rig's clock (:mod:`rig.hosts.clock`, a :class:`Timebase`): the wall clock on
real hardware, or the virtual bench's clock, which the bench's host makes and every other host
follows. Tick lateness, latency and on-time figures are measured on the wall clock either way.

It keeps a liveliness token, measures its own tick lateness (jitter) and input latency,
publishes a ServiceStatus heartbeat each second, sends ``READY=1`` and watchdog pings to systemd
from the tick (when ``NOTIFY_SOCKET`` is set), and on SIGTERM/SIGINT stops cleanly: the node's
final outputs (motors commanded safe, blocks flushed) are sent, the service's stop hook runs
(files finished), the links are closed.

The transport (:class:`ZenohTransport`, or a fake in tests) and the wall clock are injected, so
the whole loop runs in a unit test without Zenoh (``tests/test_host_shell.py``).
"""

from __future__ import annotations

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

from rig.core import messages as m
from rig.core.faults import FaultCounter
from rig.core.node import Link, Out
from rig.core.topics import (
    BULK,
    CLOCK,
    FAULTS,
    REALTIME,
    STATUS,
    WIRE,
    key,
    liveliness_key,
    service_of_token,
)
from rig.hosts.affinity import current_cpus
from rig.hosts.core import Every, HostCore, WakeGrid

log = logging.getLogger("rig.host")


class Transport(Protocol):
    """What a host needs of its middleware (Zenoh here; a fake in tests)."""

    def put(self, topic: str, data: bytes) -> None: ...
    def subscribe(self, topic: str, on_payload: Callable[[str, bytes], None]) -> Any: ...
    def token(self, service: str) -> Any: ...
    def watch(self, on_change: Callable[[str, bool], None]) -> Any:
        """``on_change(service, alive)`` for every service's liveliness token of the rig (those
        alive now included)."""
        ...
    def queries(self, name: str) -> Callable[[], list[tuple[dict, Callable[[dict], None]]]]:
        """A queryable ``rig/<id>/<name>``: returns a poll giving (JSON request, reply(JSON)) pairs."""
        ...
    def close(self) -> None: ...


class Timebase(Protocol):
    """The rig's clock as a host sees it (:mod:`rig.hosts.clock`)."""

    def attach(self, transport: Transport, wake: threading.Event | None, on_bad: Callable[[str, Exception], None]) -> None:
        """Subscribe to whatever the clock follows (the bench's ticks), on ``transport``."""
        ...

    def wake_time(self, wall_ns: int, read: Callable[[int], None]) -> int | None:
        """The node's time at this wake-up (None: not known yet). Calls ``read(t)`` (take the
        inputs; ``t`` the rig's time to measure their latency at) before deciding it (the master:
        its lockstep gates decide on what has arrived by now) or after (a follower)."""
        ...

    def after_wake(self, now_ns: int, wall_ns: int, stepped: bool, early: bool) -> m.BenchClock | None:
        """A tick to publish after this wake-up (the clock's master only)."""
        ...

    def now(self) -> int | None: ...

    def present(self) -> int | None:
        """The bench's own time when ``now`` looks ahead of it (a follower in lockstep), else None."""
        ...

    def to_wall(self, t_ns: int) -> int: ...
    def status(self) -> dict: ...


class ZenohTransport:
    """A host's Zenoh wiring: one declared publisher per topic on the rig's key scheme.

    Commands and recorded data must never be dropped silently: congestion control BLOCK instead
    of DROP; the control path goes first in Zenoh's queues, bulk data (frames) last. A clock tick
    is the exception: the next one replaces it, and it must never back-pressure the bench.
    """

    def __init__(self, session, rig_id: str, droppable: frozenset[str] = frozenset({CLOCK.name}),
                 sender: str | None = None) -> None:
        import zenoh

        self._z = zenoh
        self.session = session
        self.rig_id = rig_id
        self.sender = sender            # the service whose shared topics (status, faults) these are
        self.droppable = droppable      # in lockstep nothing is: every tick announces what comes
        self.hops: dict[str, deque] = {}   # topic -> latencies (us) from publication to receipt
        self._pubs: dict[str, Any] = {}
        self._decl: list[Any] = []

    def _publisher(self, topic: str):
        pub = self._pubs.get(topic)
        if pub is None:
            z = self._z
            cc = z.CongestionControl.DROP if topic in self.droppable else z.CongestionControl.BLOCK
            prio = (z.Priority.REAL_TIME if topic in REALTIME else z.Priority.DATA_LOW if topic in BULK
                    else z.Priority.DATA)
            pub = self.session.declare_publisher(key(self.rig_id, topic, self.sender), congestion_control=cc,
                                                 reliability=z.Reliability.RELIABLE, priority=prio)
            self._pubs[topic] = pub
        return pub

    def put(self, topic: str, data: bytes) -> None:
        self._publisher(topic).put(data)

    def subscribe(self, topic: str, on_payload: Callable[[str, bytes], None]):
        hops = self.hops.setdefault(topic, deque(maxlen=5000))

        def on_sample(sample) -> None:
            ts = sample.timestamp
            if ts is not None:       # the publication time (HLC, the sender's wall clock here)
                hops.append((time.time_ns() - ts.get_time_as_ntp64().as_nanos()) / 1e3)
            on_payload(str(sample.key_expr), sample.payload.to_bytes())
        sub = self.session.declare_subscriber(key(self.rig_id, topic), on_sample)
        self._decl.append(sub)
        return sub

    def token(self, service: str):
        tok = self.session.liveliness().declare_token(liveliness_key(self.rig_id, service))
        self._decl.append(tok)
        return tok

    def watch(self, on_change: Callable[[str, bool], None]):
        put = self._z.SampleKind.PUT

        def on_sample(sample) -> None:
            on_change(service_of_token(str(sample.key_expr)), sample.kind == put)
        sub = self.session.liveliness().declare_subscriber(liveliness_key(self.rig_id), on_sample, history=True)
        self._decl.append(sub)
        return sub

    def queries(self, name: str):
        import json as _json

        k = key(self.rig_id, name)
        q = self.session.declare_queryable(k, self._z.handlers.FifoChannel(16))
        self._decl.append(q)

        def poll() -> list:
            out = []
            while (query := q.try_recv()) is not None:
                try:
                    req = _json.loads(query.payload.to_bytes() or b"{}") if query.payload is not None else {}
                except ValueError:
                    req = None

                def reply(answer: dict, query=query) -> None:
                    query.reply(k, _json.dumps(answer, default=str))
                    query.drop()
                if not isinstance(req, dict):
                    reply({"ok": False, "error": "the request is not a JSON object"})
                    continue
                out.append((req, reply))
            return out
        return poll

    def close(self) -> None:
        for d in self._decl:
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closing already
                pass
        self._decl.clear()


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

    @staticmethod
    def p50_p99(q: deque) -> tuple[float, float]:
        """The median and 99th percentile of ``q`` (0, 0 when empty), from one copy of it: a status
        reads a dozen 5000-sample windows, and each copy costs the loop's thread time."""
        if not q:
            return 0.0, 0.0
        p50, p99 = np.percentile(np.fromiter(q, float, len(q)), (50, 99))
        return float(p50), float(p99)


@dataclass
class Probes:
    """What a service tells its host about itself (all optional).

    ``latency(topic, msg)``: the rig-clock stamp at which an input originated (the host measures
    its latency on both clocks); ``on_time()``: was this cycle on time by the service's own
    measure (the servo: its gyro frame answered within half a period); ``status()``: extra fields
    of the status JSON; ``on_stop()``: runs at shutdown after the last outputs (files finished)."""

    latency: Callable[[str, Any], int | None] | None = None
    on_time: Callable[[], bool] | None = None
    status: Callable[[], dict] | None = None
    on_stop: Callable[[], None] | None = None
    # True when the service's state changed in a way operators wait for (the servo's e-stop
    # latched or released): the status goes out at once, not at the next second.
    changed: Callable[[], bool] | None = None


class ServiceHost:
    """Runs ``core`` (a node and its step plan) for ``service``, waking ``tick_hz`` times a second."""

    def __init__(self, service: str, core: HostCore, clock: Timebase, transport: Transport, tick_hz: float,
                 links: dict[str, Link] | None = None, notifier=None, probes: Probes | None = None,
                 wall: Callable[[], int] = time.time_ns, peers=None) -> None:
        self.service = service
        self.core = core
        self.node = core.node
        self.clock = clock
        self.transport = transport
        self.tick_ns = round(1e9 / tick_hz)
        self.links = links or {}
        self.notifier = notifier
        self.probes = probes or Probes()
        self.wall = wall
        self.stats = HostStats()
        self.stop_event = threading.Event()
        self.wake = threading.Event()      # set by input callbacks: the loop reacts at once
        self._queues: dict[str, deque] = {}
        self._status_seq = 0
        self._bulk: BackgroundPublisher | None = None
        self.started_ns = 0
        self._node_now = 0
        self.grid: WakeGrid | None = None
        core.on_step_error = self._step_failed
        # A trial attached to a standing rig sets what it may of this service's config
        # (configure(request) -> answer, on the loop's thread): `rig/<id>/<service>/config`.
        self.configure: Callable[[dict], dict] | None = None
        self._config_queries = None
        # The rig's other services by their liveliness (rig.hosts.clock.Peers): who this one waits
        # for; a lost one is reported as a Fault of this service.
        self.peers = peers
        self.faults = FaultCounter(service)
        self._lost: deque[str] = deque()
        if peers is not None:
            peers.on_lost = self._peer_lost

    # -- wiring -----------------------------------------------------------------------
    def _declare(self) -> None:
        # A link whose input paces the loop may give it something better to wait on than the
        # Event (the round trip's CAN frame, received on this thread): before anything holds the Event.
        for link in self.links.values():
            w = link.waker()
            if w is not None:
                self.wake = w
                break
        for topic in self.node.subscriptions:
            if topic in self.links:
                continue
            if topic not in WIRE:
                raise ValueError(f"{self.service}: no driver link and no wire topic for {topic!r}")
            q = self._queues.setdefault(topic, deque())
            self.transport.subscribe(topic, self._enqueue(q))
        # Ticks wake the loop: a follower steps as soon as the bench's time has moved.
        self.clock.attach(self.transport, self.wake, self._undecodable)
        for link in self.links.values():
            link.wake_on(self.wake)
        if self.peers is not None:
            self.transport.watch(self.peers.on_change)
        if self.configure is not None:
            self._config_queries = self.transport.queries(f"{self.service}/config")
        self.transport.token(self.service)

    def _peer_lost(self, service: str) -> None:
        """On the transport's thread: noted, reported from the loop."""
        self._lost.append(service)
        self.wake.set()

    def _report_lost(self, now: int) -> None:
        while self._lost:
            service = self._lost.popleft()
            if self.stop_event.is_set() or not self.peers.loss_matters(now):
                # The rig is being stopped (the trial's end, or this service's own stop): its
                # peers going is the stop itself, not a fault.
                log.info("%s: %s stopped (the rig is stopping)", self.service, service)
                continue
            log.error("%s: lost %s (its liveliness token is gone)", self.service, service)
            out = self.faults.record(now, f"peer_lost:{service}", f"{service} lost (liveliness token gone)",
                                     m.Severity.ERROR)
            if out is not None:
                self.transport.put(FAULTS.name, out.msg.SerializeToString())

    def _enqueue(self, q: deque):
        """A callback on the transport's thread: copy the payload into the topic's queue and wake
        the loop. Decoding and all other work happen on the loop's thread."""
        wake = self.wake

        def on_payload(k: str, payload: bytes) -> None:
            q.append((k, payload))
            wake.set()
        return on_payload

    def bulk(self, topic: str, data: bytes | Callable[[], bytes]) -> None:
        """Publish bulk data (frames) from a background thread (never stalls the tick); ``data``
        may be a function that makes the payload there (a frame rendered and encoded off the loop)."""
        if self._bulk is None:
            self._bulk = BackgroundPublisher(self.transport.put)
        self._bulk.put(topic, data)

    # -- read / write -----------------------------------------------------------------
    def _read(self, now: int, wall: int) -> None:
        probe = self.probes.latency
        for topic, q in self._queues.items():
            cls = WIRE[topic].cls
            msgs = []
            while q:
                k, payload = q.popleft()
                try:
                    msg = m.decode(cls, payload)
                except m.DecodeError as exc:
                    self._undecodable(k, exc)
                    continue
                self.stats.received += 1
                if probe is not None:
                    origin = probe(topic, msg)
                    if origin is not None:
                        self.stats.clock_latency_us.append((now - origin) / 1e3)
                        self.stats.latency_us.append((wall - self.clock.to_wall(origin)) / 1e3)
                msgs.append(msg)
            self.core.offer(topic, msgs)
        for topic, link in self.links.items():
            got = link.poll(now)   # output links are polled too: they pace what they send
            if topic in self.core.inbox:
                self.core.offer(topic, got)
        if self._config_queries is not None:
            for req, reply in self._config_queries():
                try:
                    reply(self.configure(req))
                except Exception as exc:  # noqa: BLE001 - a bad request is answered, never fatal
                    log.exception("%s: configure failed", self.service)
                    reply({"ok": False, "error": f"{type(exc).__name__}: {exc}"})

    def _undecodable(self, k: str, exc: Exception) -> None:
        self.stats.undecodable[k] += 1
        n = self.stats.undecodable[k]
        if n == 1 or n % 1000 == 0:
            log.warning("%s: undecodable payload on %s (%d so far): %s", self.service, k, n, exc)

    def _step_failed(self, n: int) -> None:
        if n == 1 or n % 1000 == 0:
            log.exception("%s: node step failed (%d so far)", self.service, n)

    def write(self, now: int, outs: list[Out]) -> None:
        for out in outs:
            link = self.links.get(out.topic)
            if link is not None:
                link.send(now, out.msg)
            elif out.topic in WIRE:
                data = out.msg.SerializeToString()
                if out.topic in BULK:
                    self.bulk(out.topic, data)
                else:
                    self.transport.put(out.topic, data)
                self.stats.sent += 1

    # -- status -----------------------------------------------------------------------
    def status_message(self, wall: int, state: str = "running") -> m.ServiceStatus:
        """``wall``: the wall clock now (uptime); the header carries the rig's clock."""
        st = self.stats
        up = (wall - self.started_ns) * 1e-9 if self.started_ns else 0.0
        extra = self.probes.status() if self.probes.status else {}
        extra.update(self.clock.status())
        if self.core.barrier is not None:
            extra.update(self.core.barrier.status())
        if self.peers is not None:
            extra.update(self.peers.status())
        if self.core.too_early:
            extra["inputs_too_early"] = self.core.too_early
        if st.clock_latency_us:   # on the rig's clock (the same as the wall's on real hardware)
            extra["latency_clock_p50_us"], extra["latency_clock_p99_us"] = st.p50_p99(st.clock_latency_us)
        hops = dict(getattr(self.transport, "hops", {}))
        for topic, link in self.links.items():
            lat = link.latencies()
            if lat:
                hops[topic] = lat
        extra["hops_us"] = {t: list(st.p50_p99(q)) for t, q in hops.items() if q}
        extra["cpu_s"] = time.process_time()
        extra["cpus"] = current_cpus()
        extra["undecodable_by_key"] = dict(st.undecodable)
        extra["overruns"] = (self.grid.overruns if self.grid else 0) + getattr(self.core.plan, "overruns", 0)
        extra["time_rebased"] = getattr(self.core.plan, "rebased", 0)   # a new time base (restarted bench)
        extra["step_errors"] = self.core.step_errors
        if self._bulk is not None:
            extra["bulk_dropped"] = self._bulk.dropped
        jitter, latency = st.p50_p99(st.lateness_us), st.p50_p99(st.latency_us)
        msg = m.ServiceStatus(
            header=m.header(self._node_now or wall, self._status_seq, self.service), service=self.service,
            rate_hz=st.ticks / up if up > 0 else 0.0,
            jitter_p50_us=jitter[0], jitter_p99_us=jitter[1], latency_p50_us=latency[0], latency_p99_us=latency[1],
            on_time=st.on_time / st.ticks if st.ticks else 0.0, received=st.received, sent=st.sent,
            undecodable=sum(st.undecodable.values()), rejected=int(extra.get("rejected", 0)), uptime_s=up,
            state=state, json=json.dumps(extra, sort_keys=True, default=str))
        self._status_seq += 1
        return msg

    def _publish_status(self, wall: int, state: str = "running") -> None:
        self.transport.put(STATUS.name, self.status_message(wall, state).SerializeToString())

    # -- loop -------------------------------------------------------------------------
    def install_signal_handlers(self) -> None:
        def stop(signum, frame):  # noqa: ARG001
            self.stop_event.set()
            self.wake.set()
        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)

    def run(self, duration_s: float | None = None) -> None:
        self._declare()
        start = self.wall()
        self.started_ns = start
        self.grid = grid = WakeGrid(self.tick_ns, start)
        status = Every(1_000_000_000, start + 1_000_000_000)
        wd = self.notifier.watchdog_period_s if self.notifier is not None else None
        watchdog = Every(int(wd * 1e9 / 2), start) if wd else None
        end = start + int(duration_s * 1e9) if duration_s else None
        waiting = Every(30_000_000_000, start + 5_000_000_000)
        if self.notifier is not None:
            self.notifier.ready()
            self.notifier.status(f"{self.service} running")
        try:
            while not self.stop_event.is_set():
                timeout = grid.timeout_ns(self.wall())
                if timeout > 0:
                    self.wake.wait(timeout / 1e9)
                self.wake.clear()
                wall = self.wall()
                early = grid.early(wall)
                if not early:
                    self.stats.lateness_us.append(grid.lateness_ns(wall) / 1e3)
                now = self.clock.wake_time(wall, lambda t: self._read(self._node_now if t is None else t, wall))
                stepped = False
                if now is None:   # following the bench's clock, and no tick yet: nothing may step
                    if waiting.due(wall):
                        log.warning("%s: waiting for the bench clock on %s (services.clock = 'bench'; on real "
                                    "hardware set services.clock = 'wall')", self.service,
                                    key(getattr(self.transport, "rig_id", "?"), CLOCK.name))
                else:
                    self._node_now = now
                    if self._lost:
                        self._report_lost(now)
                    res = self.core.update(now, wall, self.clock.present())
                    self.write(now, res.outs)
                    stepped = res.stepped
                if stepped:
                    # The links' sends first (the bench's gyro frame: the round trip every servo
                    # period waits for), the clock tick after them: a sample never needs this
                    # wake-up's tick (its CAN counter gives its instant, from a recent one).
                    for link in self.links.values():
                        link.after_steps(now)
                tick = self.clock.after_wake(self._node_now, wall, stepped, early)
                if tick is not None:
                    self.transport.put(CLOCK.name, tick.SerializeToString())
                if stepped:
                    self.stats.ticks += 1
                    if (self.probes.on_time is None or self.probes.on_time()) and \
                            grid.lateness_ns(wall) < self.tick_ns // 2:
                        self.stats.on_time += 1
                if watchdog is not None and watchdog.due(wall):
                    self.notifier.watchdog()
                if status.due(wall) or (self.probes.changed is not None and self.probes.changed()):
                    self._publish_status(wall)
                if early:
                    continue
                grid.advance(wall)
                if end is not None and wall >= end:
                    break
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        wall = self.wall()
        now = self.clock.now() or self._node_now or wall
        if self.notifier is not None:
            self.notifier.stopping()
        try:
            self._read(now, wall)
            self.write(now, self.core.finish(now))
            self._publish_status(wall, "stopped")
        except Exception:  # noqa: BLE001 - shutdown must go on (files, motors) whatever failed here
            log.exception("%s: error while stopping", self.service)
        finally:
            if self._bulk is not None:
                self._bulk.close()
            if self.probes.on_stop is not None:
                self.probes.on_stop()
            for link in self.links.values():
                link.close()
            self.transport.close()


class BackgroundPublisher:
    """Puts bulk payloads (frames) from its own thread, so that a slow subscriber (the recorder
    compressing frames) back-pressures this thread and never the control tick; a payload given as
    a function is made on that thread too. The queue is bounded: under sustained overload the
    oldest frame is dropped and counted (the recorder sees the gap in the sequence numbers)."""

    def __init__(self, put: Callable[[str, bytes], None], size: int = 128) -> None:
        # 128 frames = 2.5 s at 50 Hz (~40 MB of 640x480): rides out the recorder's stalls on a busy VM.
        self._put = put
        self._q: queue.Queue = queue.Queue(maxsize=size)
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="bulk-publisher", daemon=True)
        self._thread.start()

    def put(self, topic: str, data: bytes | Callable[[], bytes]) -> None:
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
                self._put(topic, data() if callable(data) else data)
            except Exception as exc:  # noqa: BLE001 - a failed put is logged, the thread carries on
                log.warning("bulk put on %s failed: %s", topic, exc)

    def close(self, timeout: float = 5.0) -> None:
        """Publish what is queued (bounded wait), then stop; never blocks shutdown for long."""
        try:
            self._q.put(None, timeout=timeout)
        except queue.Full:
            return  # the worker is stuck in a blocked put: give up on the rest, shutdown goes on
        self._thread.join(timeout)
