"""What makes a log survive its writer: the file under the MCAP writer, its errors and its seal.

* :class:`DurableFile` is the stream the ``mcap`` writer writes into: every record group goes to
  the kernel at once (no Python buffer that a crash, or a failed flush, would lose or tear), and
  the offset after the last complete write is known: what is safe in the file.
* :class:`RecordingError` is a write that failed (disk full, read-only file system, file size
  limit, I/O error): which file, why, and how much of the log is safe in it.
* :func:`seal` ends a log that its writer could not finish: the file is cut back to its last
  complete record and given a ``log_end`` metadata record (why it ends there), the data end and
  a footer, so that it is a valid MCAP again (without a summary: readers read it through).
"""

from __future__ import annotations

import os
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import DataEnd, Footer, Header, Metadata

from rig.logs.salvage import MAGIC


class DurableFile:
    """A write-only file for the ``mcap`` writer: ``write`` hands every byte to the kernel before
    it returns (so a killed process loses nothing it wrote), ``safe_bytes`` is where the last
    complete write ended."""

    def __init__(self, path: Path, on_chunk=None, fd: int | None = None) -> None:
        """``fd``: ``path`` opened already (:func:`create`), e.g. by the process that started this one."""
        self.path = Path(path)
        self.fd = create(self.path) if fd is None else fd
        self.safe_bytes = 0
        self.on_chunk = on_chunk     # called once a chunk record is wholly in the file

    def write(self, data) -> int:
        view = memoryview(data)
        done = 0
        while done < len(view):
            done += os.write(self.fd, view[done:])
        self.safe_bytes += done
        # The mcap writer hands a chunk over alone, as one record: its messages are now safe.
        if done and view[0] == Opcode.CHUNK and self.on_chunk is not None:
            self.on_chunk()
        return done

    def tell(self) -> int:
        return self.safe_bytes

    def flush(self) -> None:
        """Nothing is buffered here (durability against power loss would be ``os.fsync``)."""

    def close(self) -> None:
        if self.fd >= 0:
            fd, self.fd = self.fd, -1
            os.close(fd)


def create(path: Path) -> int:
    """A new, empty log file (an existing one is truncated), open for writing."""
    return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)


class RecordingError(OSError):
    """Writing a log failed. The message says which file, why, and what is safe in it."""

    def __init__(self, path: Path, cause: OSError, safe_bytes: int, safe_messages: int,
                 safe_until_ns: int | None, lost_messages: int) -> None:
        super().__init__(cause.errno, cause.strerror or str(cause), str(path))
        self.path = Path(path)
        self.cause = cause
        self.safe_bytes = safe_bytes
        self.safe_messages = safe_messages
        self.safe_until_ns = safe_until_ns
        self.lost_messages = lost_messages
        self.removed = False         # the file held nothing recorded and was removed (discard_unrecorded)

    @property
    def unrecorded(self) -> bool:
        """The file holds nothing recorded: not even a complete header, or no message because the
        file system refused the log from its start (a full disk, a size limit). A log whose writer
        died before its first chunk keeps its file (its note names the loss)."""
        return self.safe_bytes == 0 or (self.safe_messages == 0 and bool(self.errno))

    @property
    def why(self) -> str:
        return self.strerror or str(self.cause)

    def safe(self) -> str:
        """What the file still holds, in words."""
        until = "" if self.safe_until_ns is None else f" up to log time {self.safe_until_ns * 1e-9:.3f} s"
        return f"{self.safe_messages} messages{until} ({self.safe_bytes / 1e6:.2f} MB) are safe in it"

    def __str__(self) -> str:
        if self.removed:
            return f"writing {self.path} failed: {self.why}; nothing was recorded (the file is removed)"
        return f"writing {self.path} failed: {self.why}; {self.safe()}"

    def note(self) -> dict[str, str]:
        """The ``log_end`` metadata of the sealed file."""
        until = "" if self.safe_until_ns is None else f" after log time {self.safe_until_ns * 1e-9:.3f} s"
        return {"reason": f"writing stopped: {self.why}; at least {self.lost_messages} messages{until} were "
                          "not written",
                "error": self.why, "safe_messages": str(self.safe_messages),
                "safe_until_ns": str(self.safe_until_ns if self.safe_until_ns is not None else ""),
                "lost_messages": str(self.lost_messages)}


def discard_unrecorded(err: RecordingError) -> bool:
    """Remove the file of ``err`` if it holds nothing recorded (:attr:`RecordingError.unrecorded`),
    so that it does not block a retry; True if it was removed (the error then says so)."""
    if err.removed:
        return True
    if not err.unrecorded:
        return False
    try:
        err.path.unlink()
    except FileNotFoundError:
        pass
    except OSError:
        return False
    err.removed = True
    return True


def start_records(profile: str) -> bytes:
    """The magic and the header of an MCAP file (for a log whose writer died before writing them)."""
    rb = RecordBuilder()
    Header(profile=profile, library="pts-rig").write(rb)
    return MAGIC + rb.end()


def end_records(note: dict[str, str] | None) -> bytes:
    """A ``log_end`` metadata record (if ``note``), the data end, an empty footer and the magic."""
    rb = RecordBuilder()
    if note is not None:
        Metadata(name="log_end", metadata=note).write(rb)
    DataEnd(data_section_crc=0).write(rb)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(rb)
    return rb.end() + MAGIC


def seal(path: Path, safe_bytes: int, note: dict[str, str] | None, fd: int | None = None,
         bare: bool = True) -> bool:
    """Cut ``path`` back to ``safe_bytes`` and end it properly; False if even that could not be
    written (the file then ends at its last complete record, which readers still read). With
    ``bare``, an end without the note is tried when the note does not fit."""
    own = fd is None
    try:
        if own:
            fd = os.open(path, os.O_WRONLY | os.O_CLOEXEC)
        os.ftruncate(fd, safe_bytes)
        # The note, then without it if that does not fit (a size limit, a full disk: the room is
        # what the failed chunk had taken): a valid MCAP end matters more than the words.
        tails = [end_records(note)] + ([end_records(None)] if note is not None and bare else [])
        for tail in tails:
            try:
                written = 0
                while written < len(tail):
                    written += os.pwrite(fd, tail[written:], safe_bytes + written)
                return True
            except OSError:
                os.ftruncate(fd, safe_bytes)
        return False
    except OSError:
        try:
            os.ftruncate(fd, safe_bytes)   # a torn tail is worse than none
        except OSError:
            pass
        return False
    finally:
        if own and fd is not None:
            os.close(fd)
