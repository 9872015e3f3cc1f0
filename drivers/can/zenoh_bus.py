"""A CAN bus shared by processes over Zenoh, as a python-can interface (``interface="zenoh"``).

This machine's kernel has no SocketCAN/vcan, and python-can's ``virtual`` bus works inside one
process only, so the rig's services and the virtual bench share a CAN bus through Zenoh: every
:class:`ZenohCanBus` with the same ``channel`` puts each frame on the key of its CAN id,
``can/<channel>/<id>`` (three hex digits, or ``x`` and eight for an extended id), and receives the
ids its filters ask for (all of them without filters), like a controller's acceptance filters in
hardware: a node that reads two ids never even receives the other traffic. python-can finds the class through the ``can.interface`` entry point
declared in ``pyproject.toml``::

    bus = can.Bus(interface="zenoh", channel="rig", listen=["tcp/127.0.0.1:7447"])
    bus = can.Bus(interface="zenoh", channel="rig", connect=["tcp/127.0.0.1:7447"])

Semantics, and why:

* Lossless and ordered per sender and id: the publishers are ``RELIABLE`` with congestion control
  ``BLOCK`` (Zenoh's default ``DROP`` loses frames silently when a queue fills). Received frames
  wait in a bounded queue (filled on Zenoh's thread, a few us each); when a reader falls behind
  by ``rx_queue_size`` frames, back-pressure slows the senders down instead of dropping. So every
  bus must be read (or shut down): an unread bus eventually stalls the senders, as an
  unacknowledged frame would on a real bus. Every frame carries the sender's id and a sequence
  number per CAN id; gaps are counted in ``lost`` (0 unless Zenoh misbehaves).
* A bus never receives its own frames (``Locality.REMOTE`` on both ends), like SocketCAN
  without ``receive_own_messages``.
* ``Message.timestamp`` of a received frame is the sender's ``time.time()`` at ``send``: the
  moment the frame was "on the bus". ``time.time() - msg.timestamp`` is the transport latency.
* Frames sent before a peer's subscriber is known to Zenoh go nowhere (as on a bus with no other
  node); :meth:`ZenohCanBus.wait_for_peers` waits until ``count`` other buses are reachable.
* Topology: one bus listens on a known port (e.g. the bench, ``listen=["tcp/127.0.0.1:7447"]``),
  the others ``connect`` to it. Each bus also listens on an OS-chosen loopback port, so Zenoh's
  gossip (over the existing connections, not multicast) links every pair directly: Zenoh peers
  do not forward for each other, so without that, two connecting buses would not hear each
  other.
* Malformed payloads (not from a ZenohCanBus, wrong version, impossible id/dlc) are counted in
  ``rejected`` by reason and skipped; they never raise into the caller.
* Network: loopback/explicit endpoints only. Multicast scouting is always switched off (also in
  a config passed in), and a peer listens only where ``listen`` says, by default on a loopback
  port (Zenoh's default would be every interface). A config passed as ``zenoh_config`` keeps its
  own ``listen``: give it one explicitly.

Wire format (little-endian, 24-byte header + data)::

    u8 magic 0x5A | u8 version 1 | u8 flags | u8 dlc | u32 arbitration id | u32 sender id
    | u32 sequence | f64 timestamp (s, sender's time.time()) | data (0..8, FD 0..64 bytes)

flags: bit0 extended id, bit1 remote, bit2 error frame, bit3 FD, bit4 BRS, bit5 ESI.

Receiving: ``recv(timeout)`` reads the bus's queue (no thread of its own; an idle bus costs no
CPU). :meth:`ZenohCanBus.set_listener` (a sensor-triggered service) hands each frame to a
callback on Zenoh's own receive thread instead: no queue, and the caller's thread is woken by the
callback, one thread handoff sooner. :meth:`ZenohCanBus.fifo_wake` (a loop paced by one id: the
lockstep's gyro/drive round trip) hands that id's frames to the waiting thread itself, through a
Zenoh FIFO channel, without Python on Zenoh's thread at all (:class:`FifoWake`).
"""

from __future__ import annotations

import atexit
import collections
import json
import logging
import math
import os
import queue
import secrets
import struct
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import can
import zenoh
from can.bus import CanProtocol

__all__ = ["ZenohCanBus", "FifoWake", "default_zenoh_config", "encode_frame", "KEY_PREFIX"]

log = logging.getLogger(__name__)

KEY_PREFIX = "can"
MAGIC = 0x5A
VERSION = 1
_HEADER = struct.Struct("<BBBBIIId")
HEADER_SIZE = _HEADER.size  # 24

F_EXTENDED = 0x01
F_REMOTE = 0x02
F_ERROR = 0x04
F_FD = 0x08
F_BRS = 0x10
F_ESI = 0x20
_KNOWN_FLAGS = F_EXTENDED | F_REMOTE | F_ERROR | F_FD | F_BRS | F_ESI
_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))

# Generic python-can configuration keys (from can.Bus / config files) that mean nothing for a
# Zenoh bus; accepted and ignored so that shared configs work. Anything else is a typo.
_IGNORED_KWARGS = frozenset(
    {"bitrate", "data_bitrate", "timing", "state", "app_name", "serial", "receive_own_messages"}
)

# Buses not shut down by their owner are closed at interpreter exit, before Python tears down
# threads: a Zenoh callback into a finalizing interpreter would abort the process.
_OPEN_BUSES: weakref.WeakSet[ZenohCanBus] = weakref.WeakSet()


@atexit.register
def _close_open_buses() -> None:
    for bus in list(_OPEN_BUSES):
        bus.shutdown()


LOOPBACK_EPHEMERAL = "tcp/127.0.0.1:0"


def default_zenoh_config(
    connect: Iterable[str] = (), listen: Iterable[str] | None = None, mode: str = "peer"
) -> zenoh.Config:
    """A Zenoh config with multicast scouting off and explicit endpoints.

    ``connect``/``listen`` are endpoint strings such as ``"tcp/127.0.0.1:7447"``.
    ``listen=None`` (default) means a loopback port chosen by the OS in peer mode (none in
    client mode): peers that only connect cannot reach each other (Zenoh peers do not forward
    for one another), while peers that listen are found through gossip over the existing
    connections and form a full mesh, so three or more processes share one bus. ``listen=()``
    means listen nowhere. (Zenoh's own default would be every interface.)
    """
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be 'peer', 'client' or 'router', not {mode!r}")
    if listen is None:
        listen = () if mode == "client" else (LOOPBACK_EPHEMERAL,)
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    if mode == "peer":
        # open() would otherwise sometimes sit out the whole scouting delay (500 ms) although
        # connected; readiness is what wait_for_peers() checks.
        config.insert_json5("scouting/delay", "0")
        # Of two peers that learn of each other through gossip, only the one with the greater id
        # dials: one link a pair. With both dialing, a lease that expires on one side only can
        # leave the pair split for good (eclipse-zenoh/zenoh#2806; rig.hosts.session says more).
        config.insert_json5("scouting/gossip/autoconnect_strategy",
                            json.dumps({"peer": {"to_router": "always", "to_peer": "greater-zid"}}))
    _apply_endpoints(config, connect, listen)
    _disable_multicast(config)
    return config


def _apply_endpoints(config: zenoh.Config, connect: Iterable[str] | None, listen: Iterable[str] | None) -> None:
    for key, endpoints in (("connect/endpoints", connect), ("listen/endpoints", listen)):
        if endpoints is None:
            continue
        if isinstance(endpoints, str):
            endpoints = [endpoints]
        eps = [str(e) for e in endpoints]
        for e in eps:
            if "/" not in e:
                raise ValueError(f"zenoh endpoint {e!r} must look like 'tcp/127.0.0.1:7447'")
        config.insert_json5(key, json.dumps(eps))


def _disable_multicast(config: zenoh.Config) -> None:
    # Rig policy: no multicast discovery, ever; peers are found through explicit endpoints.
    config.insert_json5("scouting/multicast/enabled", "false")


def _load_config(zenoh_config: zenoh.Config | str | os.PathLike[str]) -> zenoh.Config:
    if isinstance(zenoh_config, zenoh.Config):
        return zenoh_config
    if isinstance(zenoh_config, os.PathLike):
        return zenoh.Config.from_file(os.fspath(zenoh_config))
    if isinstance(zenoh_config, str):
        text = zenoh_config.strip()
        if text.startswith("{"):
            return zenoh.Config.from_json5(text)
        if Path(text).is_file():
            return zenoh.Config.from_file(text)
        raise ValueError(f"zenoh_config {zenoh_config!r} is neither JSON5 text nor an existing file")
    raise TypeError(f"zenoh_config must be a zenoh.Config, JSON5 text or a path, not {type(zenoh_config).__name__}")


def _check_message(msg: can.Message, fd_bus: bool) -> None:
    """Refuse what a controller could not put on the wire (instead of sending garbage)."""
    arb = msg.arbitration_id
    if not 0 <= arb <= (0x1FFFFFFF if msg.is_extended_id else 0x7FF):
        raise ValueError(f"arbitration id 0x{arb:X} out of range for {'extended' if msg.is_extended_id else 'standard'} id")
    n = len(msg.data)
    if msg.is_fd:
        if not fd_bus:
            raise ValueError("CAN FD frame on a classic bus (open it with fd=True)")
        if msg.is_remote_frame:
            raise ValueError("CAN FD has no remote frames")
        if n not in _FD_LENGTHS or msg.dlc != n:
            raise ValueError(f"invalid CAN FD length: dlc={msg.dlc} len(data)={n}")
    elif msg.is_remote_frame:
        if n or not 0 <= msg.dlc <= 8:
            raise ValueError(f"remote frame must have no data and dlc 0..8 (dlc={msg.dlc}, len={n})")
    elif n > 8 or msg.dlc != n:
        raise ValueError(f"classic frame needs dlc == len(data) <= 8 (dlc={msg.dlc}, len={n})")


def encode_frame(msg: can.Message, sender: int, seq: int, timestamp: float) -> bytes:
    """The wire payload of ``msg`` (see the module docstring); no validation."""
    flags = (
        (F_EXTENDED if msg.is_extended_id else 0)
        | (F_REMOTE if msg.is_remote_frame else 0)
        | (F_ERROR if msg.is_error_frame else 0)
        | (F_FD if msg.is_fd else 0)
        | (F_BRS if msg.bitrate_switch else 0)
        | (F_ESI if msg.error_state_indicator else 0)
    )
    return _HEADER.pack(MAGIC, VERSION, flags, msg.dlc, msg.arbitration_id, sender, seq, timestamp) + bytes(msg.data)


def _sample_handler(bus_ref) -> Callable[[zenoh.Sample], None]:
    """A subscriber callback that holds only a weak reference to its bus (an abandoned bus can
    still be collected and shut down)."""

    def on_sample(sample: zenoh.Sample) -> None:
        bus = bus_ref()
        if bus is not None:
            bus._on_payload(sample.payload.to_bytes())
    return on_sample


def _token_tracker(keys: set[str], lock: threading.Lock, own: str) -> Callable[[zenoh.Sample], None]:
    """Liveliness callback keeping ``keys`` = the tokens of the other buses on a channel."""

    def on_token(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key == own:
            return
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                keys.add(key)
            else:
                keys.discard(key)

    return on_token


class ZenohCanBus(can.BusABC):
    """A python-can bus whose frames travel over Zenoh between processes.

    :param channel: bus name; frames use the key ``can/<channel>``.
    :param zenoh_config: a :class:`zenoh.Config`, JSON5 text or a path to a config file.
        Multicast scouting is switched off in it (a passed Config object is modified).
    :param connect: endpoints to connect to, e.g. ``["tcp/127.0.0.1:7447"]``.
    :param listen: endpoints to listen on. Without ``zenoh_config``, omitted means an OS-chosen
        loopback port (so that every bus of a channel reaches every other, see
        :func:`default_zenoh_config`); ``[]`` means none.
    :param mode: Zenoh mode, ``"peer"`` (default) or ``"client"`` (through a router).
    :param fd: accept CAN FD frames (the rig's DBC is classic; default False).
    :param rx_queue_size: capacity of the receive FIFO, in frames (the reader thread's queue,
        once started, holds as many again).
    :param can_filters: python-can filters, applied in software.
    """

    def __init__(
        self,
        channel: str = "rig",
        can_filters: can.typechecking.CanFilters | None = None,
        *,
        zenoh_config: zenoh.Config | str | os.PathLike[str] | None = None,
        connect: Sequence[str] | str | None = None,
        listen: Sequence[str] | str | None = None,
        mode: str | None = None,
        fd: bool = False,
        rx_queue_size: int = 16384,
        **kwargs: Any,
    ) -> None:
        unknown = set(kwargs) - _IGNORED_KWARGS
        if unknown:
            raise TypeError(f"ZenohCanBus got unexpected arguments: {', '.join(sorted(unknown))}")
        if kwargs.get("receive_own_messages"):
            raise ValueError("ZenohCanBus never receives its own frames (receive_own_messages=True unsupported)")
        channel = str(channel)
        if not channel or any(c in channel for c in "*$?#") or channel.startswith("/") or channel.endswith("/"):
            raise ValueError(f"invalid CAN channel name for a Zenoh key: {channel!r}")
        if rx_queue_size < 1:
            raise ValueError("rx_queue_size must be >= 1")

        if zenoh_config is None:
            config = default_zenoh_config(connect or (), listen, mode or "peer")
        else:
            config = _load_config(zenoh_config)
            _apply_endpoints(config, connect, listen)
            if mode is not None:
                config.insert_json5("mode", json.dumps(mode))
            _disable_multicast(config)

        self.channel = channel
        self.key = f"{KEY_PREFIX}/{channel}"
        self._nodes_key = f"{KEY_PREFIX}/{channel}/_bus"
        self.channel_info = f"zenoh CAN bus {self.key!r}"
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._fd = bool(fd)
        # Random sender id: lets receivers count per-sender sequence gaps.
        self.sender_id: int = secrets.randbits(32)
        self._seq: dict[tuple[int, bool], int] = {}         # per CAN id
        self._send_lock = threading.Lock()
        self._next_seq: dict[tuple[int, int, bool], int] = {}   # (sender, id, extended)
        self._peer_keys: set[str] = set()
        self._peer_lock = threading.Lock()

        #: Received payloads skipped, by reason (``short``, ``bad_magic``, ``bad_version``, ...).
        self.rejected: collections.Counter[str] = collections.Counter()
        #: Frames missing from some sender's sequence (should stay 0).
        self.lost = 0
        #: Frames delivered to the caller / put on the bus.
        self.received = 0
        self.sent = 0
        self._rxq: queue.Queue[bytes | None] = queue.Queue(maxsize=rx_queue_size)
        self._listener: Callable[[can.Message], None] | None = None
        self._subs: list[zenoh.Subscriber] = []
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._sub_lock = threading.Lock()
        self._closing = threading.Event()
        self._fifo_keys: set[str] = set()
        self._wakes: list[FifoWake] = []

        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as e:
            raise can.CanInitializationError(f"cannot open Zenoh session for {self.key!r}: {e}") from e
        try:
            # The subscriptions follow the filters (python-can calls _apply_filters from __init__).
            super().__init__(channel=channel, can_filters=can_filters)
            # Declared after the subscribers, so a peer that sees the token also knows them
            # (declarations travel in order): wait_for_peers counts these.
            own_token = f"{self._nodes_key}/{self.sender_id:08x}"
            self._token = self._session.liveliness().declare_token(own_token)
            # Tokens appear (PUT) and vanish (DELETE) as buses come and go; history=True also
            # reports those already there. A callback, not a FIFO: nobody may ever drain a FIFO
            # of these, and a full FifoChannel would block Zenoh's receive thread. The work is a
            # set update, so it runs right on Zenoh's thread (indirect=False): an indirect
            # callback gets a non-daemon Python thread that keeps the interpreter from exiting.
            # The closure holds no reference to the bus.
            self._nodes_sub = self._session.liveliness().declare_subscriber(
                f"{self._nodes_key}/*",
                zenoh.handlers.Callback(_token_tracker(self._peer_keys, self._peer_lock, own_token), indirect=False),
                history=True,
            )
        except zenoh.ZError as e:
            self._session.close()
            raise can.CanInitializationError(f"cannot declare Zenoh CAN bus {self.key!r}: {e}") from e
        except Exception:
            self._session.close()
            raise
        _OPEN_BUSES.add(self)

    def frame_key(self, arbitration_id: int, extended: bool = False) -> str:
        """The key frames of ``arbitration_id`` travel on."""
        return f"{self.key}/x{arbitration_id:08x}" if extended else f"{self.key}/{arbitration_id:03x}"

    def _apply_filters(self, filters) -> None:
        """The bus's subscriptions from python-can's filters: one key per exactly matched id (an
        acceptance filter in hardware), or every id of the channel when a filter is wider (the
        rest is filtered in software by python-can)."""
        exact = []
        for f in filters or ():
            ext = bool(f.get("extended", False))
            full = 0x1FFFFFFF if ext else 0x7FF
            if (f.get("can_mask", 0) & full) != full:
                exact = None
                break
            exact.append(self.frame_key(f["can_id"] & full, ext))
        self._exact_filters = bool(exact)
        keys = sorted(set(exact)) if exact else [f"{self.key}/*"]
        # An id a FifoWake receives is not subscribed twice (it would be delivered twice).
        keys = [k for k in keys if k not in self._fifo_keys]
        on_sample = _sample_handler(weakref.ref(self))
        with self._sub_lock:
            old = self._subs
            self._subs = [self._session.declare_subscriber(k, zenoh.handlers.Callback(on_sample, indirect=False),
                                                           allowed_origin=zenoh.Locality.REMOTE) for k in keys]
            for sub in old:
                sub.undeclare()

    # ---------------------------------------------------------------- send

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put ``msg`` on the bus. Blocks while Zenoh's queues are full (``timeout`` is not
        enforced: Zenoh's BLOCK put has none). Raises ValueError for a frame no controller
        could send, :class:`can.CanOperationError` once shut down."""
        if self._is_shutdown:
            raise can.CanOperationError(f"{self.channel_info} is shut down")
        _check_message(msg, self._fd)
        frame = (msg.arbitration_id, msg.is_extended_id)
        with self._send_lock:  # sequence numbers must follow put order
            seq = self._seq.get(frame, 0)
            self._seq[frame] = (seq + 1) & 0xFFFFFFFF
            payload = encode_frame(msg, self.sender_id, seq, time.time())
            try:
                self._publisher(*frame).put(payload)
            except zenoh.ZError as e:
                raise can.CanOperationError(f"send on {self.channel_info} failed: {e}") from e
            self.sent += 1

    def _publisher(self, arbitration_id: int, extended: bool) -> zenoh.Publisher:
        k = self.frame_key(arbitration_id, extended)
        pub = self._pubs.get(k)
        if pub is None:
            pub = self._pubs[k] = self._session.declare_publisher(
                k, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE,
                allowed_destination=zenoh.Locality.REMOTE)
        return pub

    def peers(self) -> int:
        """Number of other buses on this channel that this one currently reaches."""
        with self._peer_lock:
            return len(self._peer_keys)

    def wait_for_peers(self, timeout: float = 5.0, count: int = 1) -> bool:
        """Wait until ``count`` other buses on this channel are reachable; False on timeout.

        Frames sent before then reach only the buses already known (as on a real bus, frames
        are not stored for nodes that join later).
        """
        deadline = time.monotonic() + timeout
        while True:
            if self.peers() >= count:
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)

    # ---------------------------------------------------------------- receive

    def _parse(self, payload: bytes) -> can.Message | None:
        n = len(payload)
        if n < HEADER_SIZE:
            self.rejected["short"] += 1
            return None
        magic, version, flags, dlc, arb, sender, seq, ts = _HEADER.unpack_from(payload)
        if magic != MAGIC:
            self.rejected["bad_magic"] += 1
            return None
        if version != VERSION:
            self.rejected["bad_version"] += 1
            return None
        if flags & ~_KNOWN_FLAGS:
            self.rejected["bad_flags"] += 1
            return None
        extended = bool(flags & F_EXTENDED)
        if arb > (0x1FFFFFFF if extended else 0x7FF):
            self.rejected["bad_id"] += 1
            return None
        data = payload[HEADER_SIZE:]
        ndata = n - HEADER_SIZE
        is_fd = bool(flags & F_FD)
        remote = bool(flags & F_REMOTE)
        if is_fd:
            if not self._fd:
                self.rejected["fd_on_classic_bus"] += 1
                return None
            ok = not remote and ndata in _FD_LENGTHS and dlc == ndata
        elif remote:
            ok = ndata == 0 and dlc <= 8
        else:
            ok = ndata <= 8 and dlc == ndata
        if not ok:
            self.rejected["bad_dlc"] += 1
            return None
        if not math.isfinite(ts):
            self.rejected["bad_timestamp"] += 1
            return None
        stream = (sender, arb, extended)
        expected = self._next_seq.get(stream)
        if expected is not None and seq != expected:
            gap = (seq - expected) & 0xFFFFFFFF
            if gap < 0x80000000:  # forward jump: frames missing; otherwise a restarted sender
                self.lost += gap
        self._next_seq[stream] = (seq + 1) & 0xFFFFFFFF
        return can.Message(
            timestamp=ts,
            arbitration_id=arb,
            is_extended_id=extended,
            is_remote_frame=remote,
            is_error_frame=bool(flags & F_ERROR),
            dlc=dlc,
            data=data,
            is_fd=is_fd,
            bitrate_switch=bool(flags & F_BRS),
            error_state_indicator=bool(flags & F_ESI),
            channel=self.channel,
            is_rx=True,
        )

    def fifo_wake(self, arbitration_id: int, dispatch: Callable[[can.Message], None]) -> FifoWake | None:
        """Receive ``arbitration_id`` through a Zenoh FIFO channel that the caller's own thread
        waits on (:class:`FifoWake`), instead of a callback on Zenoh's receive thread; None when
        the bus's filters are not exact ids (the id would also arrive the other way).

        For the frame a service's loop waits for every cycle (the servo: the gyro sample; the
        bench: the motor command answering it): Zenoh's thread then hands the frame over
        without taking Python's GIL, and the waiting thread wakes once, not once for the
        callback's wake-up and again for the GIL. Measured with two processes ping-ponging a
        frame here: a round trip of ~180 us instead of ~300 us, and ~40 % less CPU each side."""
        if not self._exact_filters:
            return None
        key = self.frame_key(arbitration_id)
        with self._sub_lock:
            self._fifo_keys.add(key)
        self._apply_filters(self.filters)
        wake = FifoWake(self, key, dispatch)
        self._wakes.append(wake)
        return wake

    def _deliver(self, payload: bytes, dispatch: Callable[[can.Message], None]) -> None:
        """A frame to ``dispatch`` (the listener on Zenoh's thread, or a FifoWake's on the waiting
        thread), parsed, filtered and counted."""
        msg = self._parse(payload)
        if msg is not None and self._matches_filters(msg):
            self.received += 1
            dispatch(msg)

    def set_listener(self, callback: Callable[[can.Message], None]) -> None:
        """Deliver every frame received from now on to ``callback``, on Zenoh's receive thread,
        instead of to ``recv()``: for a sensor-triggered service, one thread handoff per frame
        less. The callback must be short (it holds Zenoh's thread for its duration) and its
        errors are logged, never raised. Frames already waiting for ``recv()`` are dropped: call
        it at start-up; afterwards ``recv()`` raises."""
        self._listener = callback
        while True:
            try:
                self._rxq.get_nowait()
            except queue.Empty:
                break

    def _on_payload(self, payload: bytes) -> None:
        """On Zenoh's thread: to the listener, or into the queue (blocking while it is full:
        back-pressure, nothing dropped)."""
        listener = self._listener
        if listener is None:
            while not self._closing.is_set():
                try:
                    self._rxq.put(payload, timeout=0.1)
                    return
                except queue.Full:
                    continue
            return
        try:
            self._deliver(payload, listener)
        except Exception:  # noqa: BLE001 - Zenoh's thread must never see an exception
            log.exception("listener of %s failed", self.channel_info)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._is_shutdown:
            raise can.CanOperationError(f"{self.channel_info} is shut down")
        if self._listener is not None:
            raise can.CanOperationError(f"{self.channel_info}: frames go to the listener (set_listener)")
        rxq = self._rxq
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._is_shutdown:
                raise can.CanOperationError(f"{self.channel_info} is shut down")
            try:
                if deadline is None:
                    payload = rxq.get()
                else:
                    left = deadline - time.monotonic()
                    payload = rxq.get(timeout=left) if left > 0 else rxq.get_nowait()
            except queue.Empty:
                return None, False
            if payload is None:  # shutdown() woke us: the check at the top raises
                continue
            msg = self._parse(payload)
            if msg is not None:
                self.received += 1
                return msg, False
            # Malformed (counted in _parse): keep waiting within the same deadline.

    # ---------------------------------------------------------------- shutdown

    def shutdown(self) -> None:
        """Close the Zenoh session (undeclares everything) and stop the reader. Idempotent."""
        if self._is_shutdown:
            return
        super().shutdown()
        _OPEN_BUSES.discard(self)
        for wake in getattr(self, "_wakes", ()):
            wake.close()
        closing = getattr(self, "_closing", None)
        if closing is not None:
            closing.set()
        session = getattr(self, "_session", None)
        if session is not None:
            try:
                session.close()
            except zenoh.ZError as e:  # already closed by Zenoh at exit: nothing left to do
                log.debug("closing %s: %s", self.channel_info, e)
        rxq = getattr(self, "_rxq", None)
        if rxq is not None:
            try:
                rxq.put_nowait(None)  # wake a recv() blocked in another thread
            except queue.Full:
                pass  # a waiter finds frames, then sees the shutdown

    @property
    def stats(self) -> dict[str, int]:
        """Counts for a service's status report."""
        out = {"sent": self.sent, "received": self.received, "lost": self.lost}
        out.update({f"rejected.{k}": v for k, v in self.rejected.items()})
        return out


ALARM_SLACK_S = 0.001      # FifoWake: how late a timeout may end a wait (the alarm is not told of less)


class FifoWake:
    """What a service loop waits on when one CAN id paces it (:meth:`ZenohCanBus.fifo_wake`):
    a ``threading.Event`` look-alike (``set``, ``is_set``, ``clear``, ``wait``) whose ``wait``
    blocks in the Zenoh FIFO channel of that id.

    * ``wait(timeout)`` returns once a frame of the id came (it is parsed, counted and handed to
      ``dispatch`` on the waiting thread, with any others already queued), ``set()`` was called,
      or the timeout passed; like ``Event.wait`` it returns at once while set.
    * ``set()`` (any thread: the host's other inputs, a lost peer, a signal) puts an empty
      payload on the id's key that never leaves this session (``Locality.SESSION_LOCAL``): it
      lands in the same channel and ends the wait. Only the first ``set()`` after a ``clear()``
      puts one, so the channel never fills with them.
    * Zenoh's channel has no receive with a timeout, so a timeout is kept by an alarm thread that
      sleeps until the deadline and then does what ``set()`` does. A wait tells it only a deadline
      earlier than the one it sleeps towards (by more than ``ALARM_SLACK_S``, so a timeout ends a
      wait up to 1 ms late): a loop whose waits share one deadline (the host's idle wake-ups, 50 ms
      apart in exact lockstep) wakes it about twice per deadline, where it used to look every
      5 ms and take the GIL from the loop to do so. An alarm that fires as a wait ends by itself
      ends the next wait at once: a spurious wake-up, which the host's loop takes (it looks at
      the clock after every wait).
    * A signal's Python handler runs once the wait ends (at the latest at its timeout).
    """

    def __init__(self, bus: ZenohCanBus, key: str, dispatch: Callable[[can.Message], None]) -> None:
        self._bus = bus
        self._dispatch = dispatch
        self._flag = False
        self._deadline: float | None = None     # of the wait in progress (monotonic s)
        self._alarm_at: float | None = None     # what the alarm thread sleeps towards (None: no deadline)
        self._alarm_cv = threading.Condition()
        self._closed = False
        # Frames wait here while the loop works; a full channel holds Zenoh's thread (back-pressure).
        self._sub = bus._session.declare_subscriber(key, zenoh.handlers.FifoChannel(1024),
                                                    allowed_origin=zenoh.Locality.ANY)
        self._poke = bus._session.declare_publisher(key, allowed_destination=zenoh.Locality.SESSION_LOCAL,
                                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                                    reliability=zenoh.Reliability.RELIABLE)
        self._alarm = threading.Thread(target=self._watch, name="can-fifo-alarm", daemon=True)
        self._alarm.start()

    def set(self) -> None:
        if not self._flag:
            self._flag = True
            self._wake()

    def is_set(self) -> bool:
        return self._flag

    def clear(self) -> None:
        self._flag = False

    def wait(self, timeout: float | None = None) -> bool:
        sub = self._sub
        if not self._flag and not self._closed:
            if timeout is None:
                self._deadline = None
            else:
                deadline = time.monotonic() + timeout
                with self._alarm_cv:               # (the alarm sleeps, or is about to, towards _alarm_at)
                    self._deadline = deadline
                    if self._alarm_at is None or deadline < self._alarm_at - ALARM_SLACK_S:
                        self._alarm_cv.notify()    # an earlier deadline: it sleeps towards this one
            try:
                self._take(sub.recv())
            except zenoh.ZError:
                pass                       # the session closed under us: the caller is stopping
            finally:
                self._deadline = None
        try:
            while (sample := sub.try_recv()) is not None:
                self._take(sample)
        except zenoh.ZError:
            pass
        return True

    def _take(self, sample) -> None:
        payload = sample.payload.to_bytes()
        if payload:                        # an empty one is a wake-up (set() or the alarm)
            self._bus._deliver(payload, self._dispatch)

    def _wake(self) -> None:
        try:
            self._poke.put(b"")
        except zenoh.ZError:
            pass                           # closing

    def _watch(self) -> None:
        with self._alarm_cv:
            while not self._closed:
                deadline = self._deadline
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    self._deadline = None
                    self._wake()
                    deadline = None
                self._alarm_at = deadline
                self._alarm_cv.wait(None if deadline is None else deadline - now)

    def close(self) -> None:
        with self._alarm_cv:
            self._closed = True
            self._alarm_cv.notify()
        self._wake()
