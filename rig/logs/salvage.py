"""What an MCAP file still holds when it is damaged, and what the damage cost.

Every record is parsed by the ``mcap`` library (``mcap.records``, chunks by
``mcap.stream_reader.breakup_chunk`` with their CRC checked); only the framing is walked here, so
that one bad record does not end the reading. A record that fails (a chunk whose CRC or
decompression fails, a length past the end of the file, an unknown opcode) is skipped: the walk
resynchronises at the next record that validates (a chunk whose CRC matches, a message index, a
metadata record, the data end) and the stretch in between becomes a :class:`Loss`, with the
number of messages and the log-time span it held taken from whatever survived: the message
index records the writer puts after every chunk, the chunk's own header, the neighbouring chunks.

Nothing here raises on bad data: :func:`scan` yields what it can and reports the rest in its
:class:`ScanReport`.
"""

from __future__ import annotations

import mmap
import struct
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Iterator

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Message, MessageIndex, Metadata, Schema, Statistics
from mcap.stream_reader import breakup_chunk

MAGIC = b"\x89MCAP0\r\n"
_U64 = struct.Struct("<Q")
_KNOWN = frozenset(int(op) for op in Opcode)
# A record larger than this is taken for damage (the rig's chunks are ~1 MB, frames 300 KB).
MAX_RECORD = 1 << 30
# Records that can restart the walk after damage, checked strictly (a chunk only with its CRC).
_RESYNC = (Opcode.CHUNK, Opcode.MESSAGE_INDEX, Opcode.METADATA, Opcode.DATA_END, Opcode.FOOTER)
# Records that hold no messages: one of them damaged in itself costs none (a lost schema or
# channel costs its messages, which are counted where they are read: orphans in log_records).
_NO_MESSAGES = frozenset(int(op) for op in Opcode if op not in (Opcode.CHUNK, Opcode.MESSAGE))


@dataclass
class Loss:
    """One stretch of a log that could not be read."""

    what: str                       # what was wrong, and where (byte offsets)
    messages: int | None = None     # how many messages it held (None: nothing in the file says)
    start_ns: int | None = None     # the log-time span they covered, where known
    end_ns: int | None = None
    indexed: bool = False           # count and span from the lost chunk's own message indexes
    from_header: bool = False       # the span is the lost chunk's header's (replaced by its indexes)
    index_damaged: bool = False     # one of those indexes was itself unreadable: the count is short


@dataclass
class ScanReport:
    """What :func:`scan` found besides the records it yielded."""

    size: int = 0
    not_mcap: str | None = None     # why the file is not an MCAP at all
    losses: list[Loss] = field(default_factory=list)
    finished: bool = False          # the data section ended properly (DataEnd, footer)
    sealed: dict[str, str] | None = None   # a writer's note that it stopped early (``log_end`` metadata)
    statistics: Statistics | None = None   # from an intact summary
    summary_records: list = field(default_factory=list)   # its schemas and channels (for damaged chunks)
    read_messages: int = 0
    last_ns: int | None = None      # the newest log time read

    @property
    def damaged(self) -> bool:
        return bool(self.not_mcap or self.losses)


class _Bytes:
    """The file's bytes, memory-mapped (a frame log can be hundreds of MB)."""

    def __init__(self, path: Path) -> None:
        self._fh = open(path, "rb")
        try:
            self.size = self._fh.seek(0, 2)
            self._map = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ) if self.size else b""
        except Exception:
            self._fh.close()
            raise

    def __getitem__(self, s: slice) -> bytes:
        return self._map[s]

    def find(self, sub: bytes, start: int) -> int:
        return self._map.find(sub, start)

    def close(self) -> None:
        if isinstance(self._map, mmap.mmap):
            self._map.close()
        self._fh.close()


def _stream(data: bytes) -> ReadDataStream:
    return ReadDataStream(BytesIO(data))


def _frame(buf: _Bytes, pos: int) -> tuple[int, int] | None:
    """(opcode, end offset) of a plausible record at ``pos``, else None."""
    if pos + 9 > buf.size:
        return None
    head = buf[pos:pos + 9]
    op, length = head[0], _U64.unpack_from(head, 1)[0]
    if op not in _KNOWN or length > MAX_RECORD or pos + 9 + length > buf.size:
        return None
    return op, pos + 9 + length


def _chunk(body: bytes) -> tuple[Chunk, list | None, str | None]:
    """The chunk record, its inner records (None if they are lost) and why they are."""
    chunk = Chunk.read(_stream(body))
    if chunk.compression not in ("", "lz4", "zstd"):
        raise ValueError(f"unknown compression {chunk.compression[:20]!r}")
    if chunk.uncompressed_size > MAX_RECORD:
        return chunk, None, "impossible uncompressed size"
    try:
        return chunk, breakup_chunk(chunk, validate_crc=True), None
    except Exception as exc:  # noqa: BLE001 - LZ4F errors, CRC mismatch, torn inner records
        return chunk, None, f"{type(exc).__name__}: {str(exc)[:80]}"


def _message_index(body: bytes) -> MessageIndex:
    idx = MessageIndex.read(_stream(body))
    if 6 + 16 * len(idx.records) != len(body):
        raise ValueError("message index length mismatch")
    return idx


def _valid_at(buf: _Bytes, pos: int) -> bool:
    """Whether a record that may restart the walk starts at ``pos`` (strict: false starts in
    compressed bytes or zeroed ranges must not pass)."""
    fr = _frame(buf, pos)
    if fr is None or fr[0] not in _RESYNC:
        return False
    op, end = fr
    body = buf[pos + 9:end]
    try:
        if op == Opcode.CHUNK:
            chunk, records, _ = _chunk(body)
            return records is not None and chunk.uncompressed_crc != 0
        if op == Opcode.MESSAGE_INDEX:
            return bool(_message_index(body).records)
        if op == Opcode.METADATA:
            Metadata.read(_stream(body))
            return len(body) > 8
        if op == Opcode.DATA_END:
            return len(body) == 4
        return op == Opcode.FOOTER and end == buf.size - len(MAGIC)
    except Exception:  # noqa: BLE001
        return False


def _resync(buf: _Bytes, start: int) -> int:
    """The offset of the next record at or after ``start`` that validates (the file size if none)."""
    best = buf.size
    for op in _RESYNC:
        pos = start
        needle = bytes([op])
        while pos < best:
            pos = buf.find(needle, pos)
            if pos < 0 or pos >= best:
                break
            if _valid_at(buf, pos):
                best = pos
                break
            pos += 1
    return best


def _read_summary(buf: _Bytes, report: ScanReport) -> None:
    """The Statistics, Schema and Channel records of an intact summary (footer at the end, the
    summary's CRC right): the channels of chunks that are lost, the count of what they held."""
    import zlib

    end = buf.size - len(MAGIC)
    if end - 29 < 8 or buf[end:buf.size] != MAGIC or buf[end - 29] != Opcode.FOOTER:
        return
    try:
        footer = Footer.read(_stream(buf[end - 20:end]))
        start = footer.summary_start
        if not 8 <= start < end - 29:
            return
        if footer.summary_crc and zlib.crc32(buf[start:end - 4]) != footer.summary_crc:
            return
        pos, found = start, []
        while pos < end - 29:
            fr = _frame(buf, pos)
            if fr is None:
                return
            body = buf[pos + 9:fr[1]]
            if fr[0] == Opcode.STATISTICS:
                report.statistics = Statistics.read(_stream(body))
            elif fr[0] == Opcode.SCHEMA:
                found.append(Schema.read(_stream(body)))
            elif fr[0] == Opcode.CHANNEL:
                found.append(Channel.read(_stream(body)))
            pos = fr[1]
        report.summary_records = found
    except Exception:  # noqa: BLE001 - a damaged summary is no summary
        return


def scan(path: str | Path, report: ScanReport) -> Iterator[tuple[str, object]]:
    """Every readable record of the data section, in file order, as (kind, record) with kind
    ``schema``, ``channel``, ``metadata`` or ``messages`` (the list of one chunk's messages, in
    log-time order); what could not be read goes into ``report``."""
    try:
        buf = _Bytes(Path(path))
    except OSError as exc:
        report.not_mcap = exc.strerror or str(exc)
        return
    try:
        yield from _walk(buf, report)
    finally:
        buf.close()


def log_records(path: str | Path, report: ScanReport) -> Iterator[tuple[str, object]]:
    """The log's metadata and messages, resolved to their channels: ``("metadata", Metadata)``
    and ``("message", (topic, schema name, Message))`` (topic without its leading slash), one
    chunk's messages after the other in log-time order. A message whose channel definition is
    lost is counted as a :class:`Loss`."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    orphans: list[int] = []
    for kind, rec in scan(path, report):
        if kind == "schema":
            schemas[rec.id] = rec
        elif kind == "channel":
            channels[rec.id] = rec
        elif kind == "metadata":
            yield kind, rec
        else:
            for message in rec:
                channel = channels.get(message.channel_id)
                if channel is None:
                    orphans.append(message.log_time)
                    continue
                schema = schemas.get(channel.schema_id)
                yield "message", (channel.topic.lstrip("/"), schema.name if schema is not None else "", message)
    if orphans:
        report.read_messages -= len(orphans)
        report.losses.append(Loss("messages of channels whose definition was in a damaged chunk", len(orphans),
                                  min(orphans), max(orphans)))


def _walk(buf: _Bytes, report: ScanReport) -> Iterator[tuple[str, object]]:
    report.size = n = buf.size
    if n < len(MAGIC) or buf[0:len(MAGIC)] != MAGIC:
        report.not_mcap = "not an MCAP file (no MCAP magic at its start)"
        return
    _read_summary(buf, report)
    for rec in report.summary_records:   # first: a chunk holding a channel's definition may be lost
        yield ("schema" if isinstance(rec, Schema) else "channel"), rec
    pos = len(MAGIC)
    lost: Loss | None = None        # the damage being accounted for (message indexes may follow it)
    after_lost = False
    while pos < n:
        fr = _frame(buf, pos)
        record_ok = False
        if fr is not None:
            op, end = fr
            body = buf[pos + 9:end]
            try:
                if op == Opcode.CHUNK:
                    chunk, records, why = _chunk(body)
                    if records is None:
                        lost = _lose(report, f"unreadable chunk at byte {pos} ({why})", chunk, report.last_ns)
                        after_lost = True
                    else:
                        first = _first_time(records)
                        if first is not None:
                            _end_open_losses(report, first)
                        yield from _chunk_records(records, report)
                        after_lost = False
                elif op == Opcode.MESSAGE_INDEX:
                    idx = _message_index(body)
                    if after_lost and lost is not None:
                        _count(report, lost, idx)
                elif op == Opcode.METADATA:
                    md = Metadata.read(_stream(body))
                    if md.name == "log_end":
                        report.sealed = dict(md.metadata)
                    yield "metadata", md
                elif op == Opcode.SCHEMA:
                    yield "schema", Schema.read(_stream(body))
                elif op == Opcode.CHANNEL:
                    yield "channel", Channel.read(_stream(body))
                elif op == Opcode.MESSAGE:
                    msg = Message.read(_stream(body), len(body))
                    report.read_messages += 1
                    report.last_ns = max(report.last_ns or 0, msg.log_time)
                    yield "messages", [msg]
                elif op in (Opcode.DATA_END, Opcode.FOOTER):
                    report.finished = True
                    if op == Opcode.DATA_END:
                        _check_data_crc(buf, pos, body, report)
                    return
                record_ok = True
            except Exception:  # noqa: BLE001 - a record that does not parse is damage like any other
                record_ok = False
        if record_ok:
            pos = end
            continue
        nxt = _resync(buf, pos + 1)
        if fr is not None and nxt == fr[1] and fr[0] in _NO_MESSAGES:
            # The damage is confined to one record that holds no messages: name it, lose nothing.
            report.losses.append(_damaged_record(fr[0], pos, nxt))
            if fr[0] == Opcode.MESSAGE_INDEX and after_lost and lost is not None:
                lost.index_damaged = True
            pos = nxt
            continue
        what = (f"file ends inside a record at byte {pos} of {n} (truncated, or its writer stopped)"
                if nxt >= n else f"bytes {pos}-{nxt} unreadable")
        before = [x for x in (report.last_ns, report.losses[-1].end_ns if report.losses else None) if x is not None]
        lost = Loss(what, start_ns=max(before) if before else None)
        report.losses.append(lost)
        if nxt >= n:
            _torn_chunk_start(buf, pos, lost)
        after_lost = True
        pos = nxt
    if not report.finished and not (report.losses and report.losses[-1].what.startswith("file ends")):
        report.losses.append(Loss(f"file ends at byte {n} without its data end (truncated, or its writer "
                                  "stopped)", start_ns=report.last_ns))


def _torn_chunk_start(buf: _Bytes, pos: int, loss: Loss) -> None:
    """Where a chunk cut off by the end of the file began, from its header if that survived
    (everything from there on is lost)."""
    if pos + 9 + 16 <= buf.size and buf[pos:pos + 1] == bytes([Opcode.CHUNK]):
        start, end = struct.unpack_from("<QQ", buf[pos + 9:pos + 25])
        if start <= end and (loss.start_ns is None or 0 <= start - loss.start_ns < 60_000_000_000):
            loss.start_ns = start


def _chunk_records(records: list, report: ScanReport) -> Iterator[tuple[str, object]]:
    messages = []
    for rec in records:
        if isinstance(rec, Message):
            messages.append(rec)
        elif isinstance(rec, Schema):
            yield "schema", rec
        elif isinstance(rec, Channel):
            yield "channel", rec
    if messages:
        messages.sort(key=lambda r: r.log_time)
        report.read_messages += len(messages)
        report.last_ns = max(report.last_ns or 0, messages[-1].log_time)
        yield "messages", messages


def _check_data_crc(buf: _Bytes, pos: int, body: bytes, report: ScanReport) -> None:
    """The data section's CRC (the writer's ``enable_data_crcs``): with every chunk intact, a
    mismatch means a record outside the chunks (metadata, a channel, an index) is damaged."""
    import zlib

    expected = struct.unpack_from("<I", body)[0]
    if expected == 0 or report.losses:
        return
    crc = 0
    for start in range(0, pos, 1 << 24):
        crc = zlib.crc32(buf[start:min(pos, start + (1 << 24))], crc)
    if crc != expected:
        report.losses.append(Loss("the data section's CRC does not match: a record outside the chunks (metadata, "
                                  "a channel or an index) is damaged, the trial's metadata may be wrong", 0))


def _first_time(records: list) -> int | None:
    times = [r.log_time for r in records if isinstance(r, Message)]
    return min(times) if times else None


def _lose(report: ScanReport, what: str, chunk: Chunk, previous_ns: int | None) -> Loss:
    # The header's times are trusted only when they make sense beside what was read before.
    span_ok = chunk.message_start_time <= chunk.message_end_time and (
        previous_ns is None or chunk.message_start_time >= previous_ns - 60_000_000_000)
    if span_ok:
        _end_open_losses(report, chunk.message_start_time)
    loss = Loss(what, start_ns=chunk.message_start_time if span_ok else previous_ns,
                end_ns=chunk.message_end_time if span_ok else None, from_header=span_ok)
    report.losses.append(loss)
    return loss


def _end_open_losses(report: ScanReport, t_ns: int) -> None:
    """A later chunk's messages begin at ``t_ns`` (read, or from its own header or index): the
    earlier losses whose end nothing of their own gave ended there (the writer puts chunks in
    log-time order, so their messages came before)."""
    for loss in report.losses:
        if loss.end_ns is None and loss.messages != 0 and (loss.start_ns is None or loss.start_ns <= t_ns):
            loss.end_ns = t_ns


def _damaged_record(op: int, pos: int, end: int) -> Loss:
    name = Opcode(op).name.lower().replace("_", " ")
    what = f"a damaged {name} record at bytes {pos}-{end}"
    if op == Opcode.METADATA:
        what += " (the trial's metadata may be incomplete)"
    elif op == Opcode.MESSAGE_INDEX:
        what += " (an index only)"
    return Loss(what, 0)


def _count(report: ScanReport, loss: Loss, idx: MessageIndex) -> None:
    """A message index of a lost chunk: how many messages it held, and when (better than the
    chunk header's guess, which it replaces)."""
    times = [t for t, _ in idx.records]
    if not loss.indexed:
        if not loss.from_header:      # the first date this stretch gives of its own
            _end_open_losses(report, min(times))
        loss.indexed, loss.messages = True, 0
        if loss.from_header or loss.start_ns is None:
            loss.start_ns, loss.end_ns = min(times), max(times)
    loss.messages += len(times)
    loss.start_ns = min(loss.start_ns, min(times))
    loss.end_ns = max(loss.end_ns or 0, max(times))
