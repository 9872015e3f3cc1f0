"""MCAP logging of a trial: the bytes on the wire, their protobuf schemas, and the trial metadata.

:class:`LogFile` is one log being written (the file, the ``mcap`` writer, what is safe in it);
:func:`serve` is its writer's loop. :class:`McapRecorder` runs it on a thread behind a bounded
queue, so chunk compression stays off the control loop (:class:`rig.logs.writer.ProcessRecorder`
in a process of its own, off the caller's GIL too); ``put`` blocks when the queue is full rather
than drop anything. Chunks reach the file every 50 ms of log time, and a failed write stops the
recorder at once with the file sealed at its last complete chunk (:mod:`rig.logs.durable`).
``close`` finishes the file (summary and index), also after an error of the caller.
:func:`read_messages` reads a log back (records parsed by the ``mcap`` library): a damaged
file yields every intact chunk and names what was lost (:mod:`rig.logs.salvage`), a trial
recorded in segments reads as one (:mod:`rig.logs.segments`).
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from rig.core import messages as m
from rig.logs.durable import DurableFile, RecordingError, seal
from rig.logs.plot import DERIVED, PlotDeriver
from rig.logs.salvage import Loss, ScanReport, log_records
from rig.logs.segments import segments_of

log = logging.getLogger("rig.mcap")

PROFILE = "pts-rig"
# Metadata record of a log whose log and publish times were shifted: ``offset_ns`` was added to
# the time of every message (an in-process trial anchors its simulated t = 0 at its real start
# time, so viewers show when it ran); header stamps keep the simulated time.
TIME_METADATA = "log_time"
STOP = object()     # the end of a writer's items
# A crash loses at most this much of the log (with what was in flight): chunks go to the file at
# this span of log time (or after as much wall time without new messages).
FLUSH_NS = 50_000_000


# What a recorder's writer did (LogFile.counts): messages written, of them in complete chunks (and
# up to which log time, in how many bytes), lost after a write error, rejected by topic, seconds busy.
NO_COUNTS = {"count": 0, "safe_messages": 0, "safe_until_ns": None, "safe_bytes": 0, "lost": 0, "rejected": {},
             "busy_s": 0.0}


class LogFile:
    """One MCAP log being written: the file, the ``mcap`` writer, the channels and what is safe.

    Used from one thread only, the recorder's writer (a thread of the caller's process, or the
    writer process, :mod:`rig.logs.writer`); the fronts (:class:`McapRecorder`) hand it items.
    Durable like a flight recorder: a chunk goes to the file (the kernel) as soon as it spans
    ``flush_ns`` of log time (the loop, :func:`serve`, flushes after as much wall time without
    new messages), so a killed writer loses at most that much; a failed write (disk full,
    read-only, ``ulimit -f``) seals the file at its last complete chunk (:meth:`fail`)."""

    def __init__(self, path: str | Path, compression: str = "lz4", flush_ns: int = FLUSH_NS,
                 time_offset_ns: int = 0, fd: int | None = None, on_safe=None) -> None:
        """``fd``: the file, opened already (the writer process gets it from its caller);
        ``on_safe``: called after each chunk is wholly in the file."""
        self.path = Path(path)
        self.time_offset_ns = time_offset_ns
        self.flush_ns = flush_ns
        self.on_safe = on_safe
        self._safe_points: list[tuple[int, int, int | None]] = []    # (bytes, messages, newest) at chunk ends
        self._file = DurableFile(self.path, on_chunk=self._safe, fd=fd)
        comp = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[compression]
        self._writer = Writer(self._file, compression=comp, chunk_size=1024 * 1024, enable_data_crcs=True)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.busy_s = 0.0          # time spent writing (compression included)
        self.error: RecordingError | None = None
        self.count = 0             # messages handed to the MCAP writer
        self.safe_messages = 0     # of them, in complete chunks in the file
        self.safe_until_ns: int | None = None
        self.lost = 0              # accepted but never written (after a write error)
        self._chunk_t0: int | None = None
        self._newest_ns: int | None = None
        self.rejected: Counter[str] = Counter()   # messages that cannot be logged, by topic
        self.plots: PlotDeriver | None = None     # derives the plot channels of the blocks it writes
        try:
            self._writer.start(profile=PROFILE, library="pts-rig")
        except OSError as exc:     # (a full disk, a size limit): the header is not in the file
            try:
                os.ftruncate(self._file.fd, 0)      # no torn magic: nothing of the log is in it
            except OSError:
                pass
            self._file.close()
            raise RecordingError(self.path, exc, 0, 0, None, 0) from None

    @property
    def safe_bytes(self) -> int:
        return self._file.safe_bytes

    def counts(self) -> dict:
        """What the writer did (:data:`NO_COUNTS`' keys), as plain values."""
        return {"count": self.count, "safe_messages": self.safe_messages, "safe_until_ns": self.safe_until_ns,
                "safe_bytes": self.safe_bytes, "lost": self.lost, "rejected": dict(self.rejected),
                "busy_s": self.busy_s}

    def channel_for(self, topic: str, cls: type | str) -> int:
        """Register (once) the schema of ``cls`` (a message class or its schema name) and a channel
        for ``topic``."""
        ch = self._channels.get(topic)
        if ch is None:
            if isinstance(cls, str):
                cls = m.message_class(cls)
            name = m.schema_name(cls)
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._writer.register_schema(name, SchemaEncoding.Protobuf, m.file_descriptor_set(cls))
                self._schemas[name] = sid
            ch = self._writer.register_channel("/" + topic, MessageEncoding.Protobuf, sid)
            self._channels[topic] = ch
            self._seq[topic] = 0
        return ch

    def handle(self, item: tuple) -> None:
        """One item of a front: ("batch", [(topic, class or schema name, log_ns, pub_ns, data)]),
        ("channel", topic, cls), ("meta", name, dict), ("attach", name, log_ns, media, data) or
        ("plots", rate_hz): from now on, each block written is followed by its plot messages
        (rig.logs.plot), as a caller that derived them would have put them."""
        kind = item[0]
        if kind == "batch":
            t0 = time.perf_counter()
            plots = self.plots
            for topic, cls, log_ns, pub_ns, data in item[1]:
                self._add(topic, cls, log_ns, pub_ns, data)
                if plots is not None and topic in DERIVED:
                    try:
                        block = m.decode(cls, data)
                    except m.DecodeError:
                        continue           # (rejected where it is read; nothing to plot from it)
                    for plot_topic, plot_ns, plot_data in plots.derive(topic, block):
                        self._add(plot_topic, m.PlotSample, plot_ns, plot_ns, plot_data)
            self.busy_s += time.perf_counter() - t0
        elif kind == "plots":
            self.plots = PlotDeriver(item[1])
        elif kind == "channel":
            self.channel_for(item[1], item[2])
        elif kind == "meta":
            self._writer.add_metadata(item[1], item[2])
        elif kind == "attach":
            _, name, log_ns, media, data = item
            self._writer.add_attachment(log_ns, log_ns, name, media, data)

    def _add(self, topic: str, cls, log_ns: int, pub_ns: int, data: bytes) -> None:
        ch = self.channel_for(topic, cls)
        if log_ns < 0 or pub_ns < 0:
            # MCAP times are unsigned, and a negative stamp is malformed
            # (messages.decode): counted and logged, the file and the rest go on.
            self._reject(topic, f"time before the epoch (log {log_ns} ns, stamp {pub_ns} ns)")
            return
        if self._chunk_t0 is None:
            self._chunk_t0 = log_ns
        elif abs(log_ns - self._chunk_t0) >= self.flush_ns:   # (a time base that jumps back too)
            self.flush()
            self._chunk_t0 = log_ns
        # Counted first: a chunk the writer closes in add_message holds this message too.
        self.count += 1
        self._newest_ns = log_ns if self._newest_ns is None else max(self._newest_ns, log_ns)
        off = self.time_offset_ns
        self._writer.add_message(ch, log_time=log_ns + off, data=data, publish_time=pub_ns + off,
                                 sequence=self._seq[topic])
        self._seq[topic] += 1
        if self.safe_messages == self.count:    # it did (a full chunk): a new one begins
            self._chunk_t0 = None

    def flush(self) -> None:
        """The open chunk to the file (the mcap writer's own flush)."""
        if self.count != self.safe_messages:
            self._writer.flush()

    def never_written(self, item: tuple) -> None:
        """An item that came after a write error: its messages are lost."""
        if item[0] == "batch":
            self.lost += len(item[1])

    def _safe(self) -> None:
        """A chunk is wholly in the file: every message handed to the writer so far is in it."""
        self.safe_messages = self.count
        self.safe_until_ns = self._newest_ns
        self._safe_points = (self._safe_points + [(self._file.safe_bytes, self.count, self._newest_ns)])[-3:]
        if self.on_safe is not None:
            self.on_safe()

    def fail(self, exc: BaseException) -> None:
        """A write failed: seal the file and keep the error (:attr:`error`), which says what is safe."""
        cause = exc if isinstance(exc, OSError) else OSError(0, f"{type(exc).__name__}: {exc}")
        lost_before = self.lost
        # The seal, with its note, at the last complete chunk; if the note does not fit there (a
        # size limit or a full disk leaves only what the failed write had taken), a chunk earlier
        # (its messages counted as lost); failing that, a bare end at the last one.
        points = self._safe_points or [(self._file.safe_bytes, self.safe_messages, self.safe_until_ns)]
        err = None
        for safe_bytes, safe_messages, until in reversed(points):
            self.lost = lost_before + self.count - safe_messages
            err = RecordingError(self.path, cause, safe_bytes, safe_messages, until, self.lost)
            if seal(self.path, safe_bytes, err.note(), fd=self._file.fd, bare=False):
                break
        else:
            safe_bytes, safe_messages, until = points[-1]
            self.lost = lost_before + self.count - safe_messages
            err = RecordingError(self.path, cause, safe_bytes, safe_messages, until, self.lost)
            seal(self.path, safe_bytes, None, fd=self._file.fd)
        self.safe_messages, self.safe_until_ns = err.safe_messages, err.safe_until_ns
        self.error = err

    def finish(self) -> None:
        """The summary and the index (unless a write failed: the file is sealed already), then close."""
        if self.error is None:
            try:
                self._writer.finish()
            except BaseException as exc:  # noqa: BLE001 - the summary did not fit: seal what is there
                self.fail(exc)
        self._file.close()

    def _reject(self, topic: str, why: str) -> None:
        self.rejected[topic] += 1
        n = sum(self.rejected.values())
        if n == 1 or n % 1000 == 0:
            log.warning("%s: not logged on %s (%d so far): %s", self.path.name, topic, n, why)


def serve(log_file: LogFile, get: Callable[[float | None], Any], on_error: Callable[[], None] | None = None) -> None:
    """The writer's loop: the items ``get(timeout)`` returns into ``log_file`` until :data:`STOP`;
    ``get`` raises :class:`queue.Empty` when nothing came within ``timeout`` (what is there goes
    to the file then). After a failed write (``on_error`` is told) it drains to STOP, counting
    what is lost."""
    try:
        while True:
            try:
                item = get(log_file.flush_ns * 1e-9)
            except queue.Empty:     # nothing new for a while: what is there goes to the file
                log_file.flush()
                continue
            if item is STOP:
                return
            log_file.handle(item)
    except BaseException as exc:  # noqa: BLE001 - seal the file, keep the error, keep draining
        log_file.fail(exc)
        if on_error is not None:
            on_error()
        while (item := get(None)) is not STOP:
            log_file.never_written(item)


class Recorder:
    """What the caller of a recorder sees: messages batched (one hand-off per 64), the write
    error raised by the next call once one happened. A front hands items to its writer with
    ``_send`` and learns of errors in ``_check``."""

    path: Path
    time_offset_ns: int
    _error: RecordingError | None
    _reported: bool
    _closed: bool

    def _start(self, path: Path, time_offset_ns: int) -> None:
        self.path = Path(path)
        self.time_offset_ns = time_offset_ns
        self._batch: list[tuple] = []
        self._error = None
        self._reported = False
        self._closed = False
        if time_offset_ns:
            self.metadata(TIME_METADATA, {"offset_ns": str(time_offset_ns),
                                          "meaning": "log time = header stamp (simulated) + offset_ns"})

    @property
    def error(self) -> BaseException | None:
        """The write error that stopped this recorder, if any."""
        return self._error

    def _send(self, item: tuple) -> None:
        raise NotImplementedError

    def counts(self) -> dict:
        """What the writer did so far (final once closed): :data:`NO_COUNTS`' keys."""
        raise NotImplementedError

    safe_bytes = property(lambda self: self.counts()["safe_bytes"])
    count = property(lambda self: self.counts()["count"])
    safe_messages = property(lambda self: self.counts()["safe_messages"])
    safe_until_ns = property(lambda self: self.counts()["safe_until_ns"])
    lost = property(lambda self: self.counts()["lost"])
    rejected = property(lambda self: Counter(self.counts()["rejected"]))
    busy_s = property(lambda self: self.counts()["busy_s"])

    def _check(self) -> None:
        if self._error is not None:
            self._reported = True
            raise self._error

    def put(self, topic: str, msg: Any, log_ns: int, data: bytes | None = None) -> None:
        """Log ``msg`` (encoded once here unless its wire bytes ``data`` are given)."""
        if data is None:
            data = msg.SerializeToString()
        self.put_bytes(topic, type(msg), data, log_ns, msg.header.stamp_ns)

    def put_bytes(self, topic: str, cls: type, data: bytes, log_ns: int, pub_ns: int) -> None:
        """Raises :class:`RecordingError` once a write has failed."""
        if self._error is not None:
            self._check()
        # Messages travel to the writer in batches: one hand-off per 64 messages
        # (a service hands off each tick too: what is batched here dies with the process).
        self._batch.append((topic, cls, log_ns, pub_ns, data))
        if len(self._batch) >= 64:
            self._flush_batch()

    def handoff(self) -> None:
        """Hand what is batched to the writer now (a service calls it once per tick)."""
        self._check()
        self._flush_batch()

    def _flush_batch(self) -> None:
        if self._batch:
            self._send(("batch", self._batch))
            self._batch = []

    def _put(self, item: tuple) -> None:
        self._check()
        self._flush_batch()  # keep the order of messages, channels and metadata
        self._send(item)

    def derive_plots(self, rate_hz: float) -> None:
        """The writer derives the plot channels of every block it writes (rig.logs.plot), at
        ``rate_hz``: the same messages as a caller's PlotDeriver put after each block, made in the
        writer (the writer process: off the caller's GIL)."""
        self._put(("plots", rate_hz))

    def declare(self, topic: str, cls: type) -> None:
        """Register a channel and its schema up front, so that a topic with no messages is still described."""
        self._put(("channel", topic, cls))

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._put(("meta", name, {k: str(v) for k, v in data.items()}))

    def attachment(self, name: str, data: bytes, log_ns: int = 0, media_type: str = "application/octet-stream") -> None:
        self._put(("attach", name, log_ns, media_type, data))

    def _raise_unreported(self) -> None:
        if self._error is not None and not self._reported:
            self._reported = True
            raise self._error

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        raise NotImplementedError


class McapRecorder(Recorder):
    """Thread-backed MCAP writer: one channel per topic, one protobuf schema per message type
    (:class:`LogFile` on a thread of this process, behind a bounded queue).

    A failed write (disk full, read-only, ``ulimit -f``) is caught on the writer thread, the
    file is sealed at its last complete chunk (:func:`rig.logs.durable.seal`) and the next
    ``put`` raises :class:`RecordingError` (which file, why, what is safe in it): the caller
    stops at once instead of running on unrecorded. The writer process
    (:class:`rig.logs.writer.ProcessRecorder`) behaves the same, off this process's GIL."""

    def __init__(self, path: str | Path, compression: str = "lz4", queue_size: int = 256,
                 flush_ns: int = FLUSH_NS, time_offset_ns: int = 0) -> None:
        """``time_offset_ns`` is added to every log and publish time (and recorded as metadata)."""
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._log = LogFile(path, compression, flush_ns, time_offset_ns)
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._start(path, time_offset_ns)        # (before the thread: it may report an error)
        get = self._queue.get
        self._thread = threading.Thread(target=serve, name="mcap-writer", daemon=True,
                                        args=(self._log, lambda timeout: get(timeout=timeout), self._failed))
        self._thread.start()

    def _failed(self) -> None:       # (on the writer thread)
        self._error = self._log.error

    def _send(self, item: tuple) -> None:
        self._queue.put(item)

    def counts(self) -> dict:
        return self._log.counts()

    def close(self) -> None:
        """Finish the file (summary and index). After a write error the file is sealed already;
        the error is raised here unless a ``put`` raised it before."""
        if self._closed:
            return
        self._closed = True
        self._flush_batch()
        self._queue.put(STOP)
        self._thread.join()
        self._log.finish()
        self._error = self._log.error
        self._raise_unreported()


# ----------------------------------------------------------------------------- reading

@dataclass
class LogContents:
    """Decoded messages of one log (all its segments), by topic (no leading slash), in log-time order.

    ``log_times`` (and ``origin_ns``) are on the trial's own clock: the offset of a log with
    anchored log times (:data:`TIME_METADATA`) is taken off, so old and new logs read alike."""

    path: Path
    messages: dict[str, list[Any]] = field(default_factory=dict)
    log_times: dict[str, list[int]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)       # topic -> schema name
    undecodable: int = 0
    truncated: bool = False          # damaged: something of the log could not be read (see losses)
    warning: str | None = None       # one line naming every loss: how many messages, which time span
    losses: list[Loss] = field(default_factory=list)
    segments: list[Path] = field(default_factory=list)
    origin_ns: int | None = None     # log time of the trial's TRIAL_START, if it was read
    log_time_offset_ns: int = 0      # subtracted from log_times already (TIME_METADATA)
    on_disk: int = 0                 # messages readable in the files (every topic, decoded or not)

    def count(self, topic: str) -> int:
        return len(self.messages.get(topic, ()))


DERIVED_PREFIX = "plot/"   # per-sample copies of the blocks (rig.logs.plot): for viewers, not for analysis


def read_messages(path: str | Path, topics: set[str] | None = None, derived: bool = False) -> LogContents:
    """Read a trial's log (and its later segments, :mod:`rig.logs.segments`); never raises on a
    damaged or foreign file: every intact chunk is read and every loss is named in ``warning``
    (:mod:`rig.logs.salvage`).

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
        if out.origin_ns is not None:
            out.origin_ns -= off
    return out


def _read_messages(path: Path, topics) -> LogContents:
    out = LogContents(path, segments=segments_of(path))
    notes: list[str] = []
    previous: dict | None = None
    for i, seg in enumerate(out.segments):
        report = ScanReport()
        first_ns: int | None = None
        streams: dict[tuple[str, str], tuple[int, int]] = {}    # (topic, source) -> (first, last) seq
        for kind, rec in log_records(seg, report):
            if kind == "metadata":
                if i == 0 or rec.name not in out.metadata:
                    out.metadata[rec.name] = dict(rec.metadata)
                continue
            topic, schema, message = rec
            if first_ns is None:
                first_ns = message.log_time
            _collect(out, topic, schema, message, topics, streams)
        name = seg.name if len(out.segments) > 1 else str(seg)
        if report.not_mcap:
            notes.append(f"{name}: {report.not_mcap}; nothing read")
            out.losses.append(Loss(report.not_mcap))
            continue
        if previous is not None and first_ns is not None and previous["last_ns"] is not None:
            gap = Loss(f"not recorded between {out.segments[i - 1].name} and {seg.name} (the recorder restarted)",
                       _gap_messages(previous["streams"], streams), previous["last_ns"], first_ns)
            out.losses.append(gap)
            notes.append(_describe(gap, out))
        _account(report)
        out.on_disk += report.read_messages
        if report.sealed is not None:
            why = report.sealed.get("reason", "its writer stopped early")
            notes.append(f"{name}: {why}" if len(out.segments) > 1 else why)
        out.losses += report.losses
        notes += [f"{name}: {_describe(loss, out)}" if len(out.segments) > 1 else _describe(loss, out)
                  for loss in report.losses]
        previous = {"last_ns": report.last_ns, "streams": streams}
    out.truncated = bool(out.losses) or any(n for n in notes)
    if notes:
        # Every message readable in the files, whichever topics this reader decoded.
        out.warning = f"{path}: damaged log: " + "; ".join(notes) + f" ({out.on_disk} messages read)"
    return out


def _collect(out: LogContents, topic: str, name: str, message, topics,
             streams: dict[tuple[str, str], tuple[int, int]]) -> None:
    wanted = topics is None or topic in topics
    if not wanted and topic != "trial/events":
        return
    try:
        msg = m.decode(name, message.data)
    except m.DecodeError:
        if wanted:
            out.schemas[topic] = name
            out.undecodable += 1
        return
    header = getattr(msg, "header", None)
    if header is not None:
        key = (topic, header.source)
        first, _ = streams.get(key, (header.seq, header.seq))
        streams[key] = (first, header.seq)
    if topic == "trial/events" and out.origin_ns is None and msg.kind == m.EventKind.TRIAL_START:
        out.origin_ns = message.log_time
    if not wanted:
        return
    out.schemas[topic] = name
    out.messages.setdefault(topic, []).append(msg)
    out.log_times.setdefault(topic, []).append(message.log_time)


def _gap_messages(before: dict, after: dict) -> int | None:
    """Messages missing between two segments, from the publishers' sequence numbers."""
    missing = [after[k][0] - before[k][1] - 1 for k in before.keys() & after.keys()]
    return sum(x for x in missing if x > 0) if missing else None


def _account(report: ScanReport) -> None:
    """Counts the file's own statistics give: the messages of losses nothing else counted."""
    stats = report.statistics
    if stats is None:
        return
    unknown = [loss for loss in report.losses if loss.messages is None or loss.index_damaged]
    left = stats.message_count - report.read_messages - sum(loss.messages or 0 for loss in report.losses)
    if len(unknown) == 1 and left >= 0:
        unknown[0].messages = (unknown[0].messages or 0) + left
    elif unknown and left >= 0:
        unknown[-1].what += f" (together with the other unreadable bytes: {left} messages, per the file's statistics)"
    elif left > 0 and report.losses:
        # Every loss counted, yet the statistics count more: they were in the damaged stretches.
        starts = [loss.start_ns for loss in report.losses if loss.start_ns is not None]
        ends = [loss.end_ns for loss in report.losses if loss.end_ns is not None]
        report.losses.append(Loss("messages the file's statistics count beyond those read and those named lost",
                                  left, min(starts) if starts else None, max(ends) if ends else None))


def _describe(loss: Loss, out: LogContents) -> str:
    """One loss as the warning names it: what, how many messages, which time span."""
    if loss.messages == 0:
        return f"{loss.what} (no messages lost)"
    origin = out.origin_ns

    def t(ns: int) -> str:
        return f"{(ns - origin) * 1e-9:.3f}" if origin is not None else f"{ns * 1e-9:.3f}"

    base = "t = " if origin is not None else "log time "
    if loss.start_ns is not None and loss.end_ns is not None:
        span = f"{base}{t(loss.start_ns)}-{t(loss.end_ns)} s"
    elif loss.start_ns is not None:
        span = f"from {base}{t(loss.start_ns)} s on"
    elif loss.end_ns is not None:
        span = f"before {base}{t(loss.end_ns)} s"
    elif loss.messages is None:
        return f"{loss.what}: all of the log from there on is lost (nothing read tells how much)"
    else:
        span = "time unknown"
    count = ("an unknown number of messages" if loss.messages is None else
             f"{loss.messages} message{'s' if loss.messages != 1 else ''}")
    return f"{loss.what}: {count} lost, {span}"
