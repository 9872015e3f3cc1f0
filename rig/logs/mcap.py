"""MCAP logging of a trial: the bytes on the wire, their protobuf schemas, and the trial metadata.

:class:`McapRecorder` writes on its own thread behind a bounded queue, so chunk compression
stays off the control loop; ``put`` blocks when the queue is full rather than drop anything.
``close`` always finishes the file (summary and index), also after an error.
:func:`read_messages` reads a log back through the ``mcap`` library only; a truncated file
yields every complete chunk and reports what was lost instead of raising.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from rig.core import messages as m

log = logging.getLogger("rig.mcap")

PROFILE = "pts-rig"
# Metadata record of a log whose log and publish times were shifted: ``offset_ns`` was added to
# the time of every message (an in-process trial anchors its simulated t = 0 at its real start
# time, so viewers show when it ran); header stamps keep the simulated time.
TIME_METADATA = "log_time"
_STOP = object()


class McapRecorder:
    """Thread-backed MCAP writer: one channel per topic, one protobuf schema per message type."""

    def __init__(self, path: str | Path, compression: str = "lz4", queue_size: int = 256,
                 time_offset_ns: int = 0) -> None:
        """``time_offset_ns`` is added to every log and publish time (and recorded as metadata)."""
        self.path = Path(path)
        self.time_offset_ns = time_offset_ns
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        comp = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[compression]
        self._writer = Writer(self._fh, compression=comp, chunk_size=1024 * 1024)
        self._writer.start(profile=PROFILE, library="pts-rig")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._batch: list[tuple] = []
        self.busy_s = 0.0          # time the writer thread spent writing (compression included)
        self._error: BaseException | None = None
        self.count = 0
        self.rejected: Counter[str] = Counter()   # messages that cannot be logged, by topic
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        self._closed = False
        if time_offset_ns:
            self.metadata(TIME_METADATA, {"offset_ns": str(time_offset_ns),
                                          "meaning": "log time = header stamp (simulated) + offset_ns"})

    def channel_for(self, topic: str, cls: type) -> int:
        """Register (once) the schema of ``cls`` and a channel for ``topic``; call from the writer thread."""
        ch = self._channels.get(topic)
        if ch is None:
            name = m.schema_name(cls)
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._writer.register_schema(name, SchemaEncoding.Protobuf, m.file_descriptor_set(cls))
                self._schemas[name] = sid
            ch = self._writer.register_channel("/" + topic, MessageEncoding.Protobuf, sid)
            self._channels[topic] = ch
            self._seq[topic] = 0
        return ch

    def _run(self) -> None:
        try:
            while True:
                item = self._queue.get()
                if item is _STOP:
                    return
                kind = item[0]
                if kind == "batch":
                    t0 = time.perf_counter()
                    off = self.time_offset_ns
                    for topic, cls, log_ns, pub_ns, data in item[1]:
                        ch = self.channel_for(topic, cls)
                        if log_ns < 0 or pub_ns < 0:
                            # MCAP times are unsigned, and a negative stamp is malformed
                            # (messages.decode): counted and logged, the file and the rest go on.
                            self._reject(topic, f"time before the epoch (log {log_ns} ns, stamp {pub_ns} ns)")
                            continue
                        self._writer.add_message(ch, log_time=log_ns + off, data=data, publish_time=pub_ns + off,
                                                 sequence=self._seq[topic])
                        self._seq[topic] += 1
                        self.count += 1
                    self.busy_s += time.perf_counter() - t0
                elif kind == "channel":
                    self.channel_for(item[1], item[2])
                elif kind == "meta":
                    self._writer.add_metadata(item[1], item[2])
                elif kind == "attach":
                    _, name, log_ns, media, data = item
                    self._writer.add_attachment(log_ns, log_ns, name, media, data)
        except BaseException as exc:  # keep the error for close(); keep draining so put() never deadlocks
            self._error = exc
            while self._queue.get() is not _STOP:
                pass

    def _reject(self, topic: str, why: str) -> None:
        self.rejected[topic] += 1
        n = sum(self.rejected.values())
        if n == 1 or n % 1000 == 0:
            log.warning("%s: not logged on %s (%d so far): %s", self.path.name, topic, n, why)

    def put(self, topic: str, msg: Any, log_ns: int, data: bytes | None = None) -> None:
        """Log ``msg`` (encoded once here unless its wire bytes ``data`` are given)."""
        if data is None:
            data = msg.SerializeToString()
        self.put_bytes(topic, type(msg), data, log_ns, msg.header.stamp_ns)

    def put_bytes(self, topic: str, cls: type, data: bytes, log_ns: int, pub_ns: int) -> None:
        # Messages travel to the writer thread in batches: one queue hand-off per 64 messages.
        self._batch.append((topic, cls, log_ns, pub_ns, data))
        if len(self._batch) >= 64:
            self._flush_batch()

    def _flush_batch(self) -> None:
        if self._batch:
            self._queue.put(("batch", self._batch))
            self._batch = []

    def _put(self, item: tuple) -> None:
        self._flush_batch()  # keep the order of messages, channels and metadata
        self._queue.put(item)

    def declare(self, topic: str, cls: type) -> None:
        """Register a channel and its schema up front, so that a topic with no messages is still described."""
        self._put(("channel", topic, cls))

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._put(("meta", name, {k: str(v) for k, v in data.items()}))

    def attachment(self, name: str, data: bytes, log_ns: int = 0, media_type: str = "application/octet-stream") -> None:
        self._put(("attach", name, log_ns, media_type, data))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._flush_batch()
        self._queue.put(_STOP)
        self._thread.join()
        try:
            self._writer.finish()
        finally:
            self._fh.close()
        if self._error is not None:
            raise RuntimeError(f"MCAP writer failed: {self._error}") from self._error

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------- reading

@dataclass
class LogContents:
    """Decoded messages of one log, by topic (no leading slash), in log-time order.

    ``log_times`` are on the trial's own clock: the offset of a log with anchored log times
    (:data:`TIME_METADATA`) is taken off, so old and new logs read alike."""

    path: Path
    messages: dict[str, list[Any]] = field(default_factory=dict)
    log_times: dict[str, list[int]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)       # topic -> schema name
    undecodable: int = 0
    truncated: bool = False
    warning: str | None = None
    log_time_offset_ns: int = 0      # subtracted from log_times already (TIME_METADATA)

    def count(self, topic: str) -> int:
        return len(self.messages.get(topic, ()))


DERIVED_PREFIX = "plot/"   # per-sample copies of the blocks (rig.logs.plot): for viewers, not for analysis


def read_messages(path: str | Path, topics: set[str] | None = None, derived: bool = False) -> LogContents:
    """Read a log through the ``mcap`` library; tolerate truncation (warn, keep complete chunks).

    The per-sample plot channels (``plot/*``) are passed over unless ``derived`` (or named in
    ``topics``): they repeat what the blocks hold, and decoding them would double the reading time."""
    if topics is None and not derived:
        topics = _NotDerived()
    return _unshift(_read_messages(Path(path), topics))


class _NotDerived:
    """Every topic but the derived ones (a set-like filter for :func:`_collect`)."""

    def __contains__(self, topic: str) -> bool:
        return not topic.startswith(DERIVED_PREFIX)


def _unshift(out: LogContents) -> LogContents:
    try:
        off = int(out.metadata.get(TIME_METADATA, {}).get("offset_ns", 0))
    except ValueError:
        off = 0
    if off:
        out.log_time_offset_ns = off
        out.log_times = {k: [t - off for t in v] for k, v in out.log_times.items()}
    return out


def _read_messages(path: Path, topics) -> LogContents:
    out = LogContents(path)
    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            if summary is None:
                raise McapError("no summary")
            for md in reader.iter_metadata():
                out.metadata[md.name] = dict(md.metadata)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                _collect(out, schema, channel, message, topics)
        return out
    except (McapError, EOFError, ValueError, OSError, AssertionError, KeyError) as exc:
        first_error = exc
    # Seeking failed (no summary / truncated / corrupt): stream whatever complete records there are.
    out = LogContents(path, truncated=True)
    try:
        with open(path, "rb") as fh:
            # Records one by one: metadata sits at the start of the file and survives truncation.
            for schema, channel, message in _stream(StreamReader(fh, validate_crcs=True), out):
                _collect(out, schema, channel, message, topics)
    except Exception as exc:  # noqa: BLE001 - any damage ends the stream; report it, keep what was read
        out.warning = (f"{path}: damaged log ({type(first_error).__name__}: {first_error}); "
                       f"read {sum(map(len, out.messages.values()))} messages before {type(exc).__name__}: {exc}")
    else:
        out.warning = f"{path}: log has no index ({first_error}); read sequentially"
    return out


def _stream(reader: StreamReader, out: LogContents):
    """Every complete record in file order: messages (with their schema and channel), and the
    Metadata records the message iterators skip."""
    from mcap.records import Channel, Message, Metadata, Schema

    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for record in reader.records:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Metadata):
            out.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Message):
            ch = channels.get(record.channel_id)
            if ch is not None:
                yield schemas.get(ch.schema_id), ch, record


def _collect(out: LogContents, schema, channel, message, topics) -> None:
    topic = channel.topic.lstrip("/")
    if topics is not None and topic not in topics:
        return
    name = schema.name if schema is not None else ""
    out.schemas[topic] = name
    try:
        msg = m.decode(name, message.data)
    except m.DecodeError:
        out.undecodable += 1
        return
    out.messages.setdefault(topic, []).append(msg)
    out.log_times.setdefault(topic, []).append(message.log_time)

