"""The MCAP writer in a process of its own: the log's chunks built and compressed off the caller's GIL.

In-process, the trial's nodes and the log writer share one interpreter. On a writer thread the
``mcap`` library's Python (records, chunk building) holds the GIL for a third of a trial's time
with 64x64 crops, and as long as the trial itself with every frame whole (bench/bench_trial.py).
:class:`ProcessRecorder` is :class:`rig.logs.mcap.McapRecorder` with the :class:`LogFile` in a
child process (``python -m rig.logs.writer``), fed through a pipe:

* The caller opens the file, so a bad path fails at once in its own process, as with the thread;
  the child writes through that descriptor, and the caller keeps it to seal the file if the child
  dies.
* The pipe is the bounded queue: a put blocks while the child is behind, nothing is dropped.
* The child reports each complete chunk (what is safe), a failed write (the file already sealed
  by the child: the caller's next put raises the same :class:`RecordingError`) and, at the end,
  its counts. If the child dies, the caller seals the file at its last reported chunk and raises
  a RecordingError that says so.
* The child ignores SIGINT, SIGTERM and SIGHUP (a Ctrl-C or a ``kill`` of the terminal's process
  group reaches it too: the caller stops the trial and closes the log) and finishes the file when
  its input ends, also when the caller was killed: a killed trial leaves a complete log (summary
  and index) of what it had sent, where the writer thread would leave one to be read through.

Which writer a trial uses is the caller's choice (``run_trial(..., writer=)``): a lone trial
gains from the process; a campaign already has a trial on every core, and a short trial would
pay the child's start (about 0.2 s) for nothing.
"""

from __future__ import annotations

import os
import pickle
import queue
import signal
import subprocess
import sys
from multiprocessing.connection import Connection
from pathlib import Path

import rig
from rig.core.messages import schema_name
from rig.logs.durable import RecordingError, create, seal, start_records
from rig.logs.mcap import FLUSH_NS, NO_COUNTS, PROFILE, STOP, LogFile, McapRecorder, Recorder, serve

WRITERS = ("process", "thread")    # by name: open_recorder
PIPE_BYTES = 1 << 20        # the pipe's buffer: a few whole frames in flight before a put blocks


class ProcessRecorder(Recorder):
    """:class:`rig.logs.mcap.McapRecorder`'s interface, the file written by a child process."""

    def __init__(self, path: str | Path, compression: str = "lz4", flush_ns: int = FLUSH_NS,
                 time_offset_ns: int = 0) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = create(path)
        to_child, from_parent = os.pipe()[::-1]
        from_child, to_parent = os.pipe()
        try:
            import fcntl
            fcntl.fcntl(to_child, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        except (ImportError, AttributeError, OSError):
            pass                                  # the system's default buffer: slower, not wrong
        env = dict(os.environ)
        root = str(Path(rig.__file__).resolve().parents[1])     # this rig, however it was imported
        env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "rig.logs.writer", str(from_parent), str(to_parent), str(self._fd), str(path),
                 compression, str(flush_ns), str(time_offset_ns)],
                pass_fds=(from_parent, to_parent, self._fd), stdin=subprocess.DEVNULL, env=env)
        except BaseException:
            for fd in (to_child, from_parent, from_child, to_parent, self._fd):
                os.close(fd)
            raise
        os.close(from_parent)
        os.close(to_parent)
        self._out = Connection(to_child, readable=False)
        self._in = Connection(from_child, writable=False)
        self._counts = dict(NO_COUNTS)   # as the child last reported them (its last complete chunk)
        self._sent = 0                   # messages handed to the child
        self._done = False
        self._torn = False
        self._start(path, time_offset_ns)

    # -- what the child reports ------------------------------------------------------------
    def _poll(self, block: bool = False) -> None:
        """Take in the child's reports (``block``: until its last one, at the end)."""
        try:
            while not self._done and (block or self._in.poll()):
                self._take(*self._in.recv())
        except (EOFError, OSError):
            self._died()

    def _take(self, kind: str, body) -> None:
        # The first error stays the error: the caller may be raising it already (its put), and what
        # the trial does with it (a file that holds nothing is removed, and says so) is done to it.
        if kind == "safe":
            self._counts.update(body)
        elif kind == "error":
            self._error = self._error or _error_from(self.path, body)
        elif kind == "done":
            self._counts.update(body["counts"])
            if body["error"] is not None:
                self._error = self._error or _error_from(self.path, body["error"])
            self._done = True

    def _died(self) -> None:
        """The child ended without its last report: seal the file at its last complete chunk."""
        # What it reported before it ended comes first (a broken pipe on a put can overtake its
        # last report, e.g. the header that did not fit on a full disk).
        try:
            while not self._done and self._in.poll():
                self._take(*self._in.recv())
        except (EOFError, OSError):
            pass
        if self._done:
            return
        self._done = True
        code = self._proc.wait()
        why = f"signal {-code}" if code < 0 else f"exit code {code}"
        c = self._counts
        safe_bytes, safe_messages, until = c["safe_bytes"], c["safe_messages"], c["safe_until_ns"]
        if self._error is None:
            if safe_bytes == 0:             # (it died before its header): the file starts with one
                start = start_records(PROFILE)
                try:
                    os.pwrite(self._fd, start, 0)
                    safe_bytes = len(start)
                except OSError:             # (nor can this process write it: nothing is in the file)
                    try:
                        os.ftruncate(self._fd, 0)
                    except OSError:
                        pass
                    self._error = RecordingError(self.path, OSError(0, f"the log writer process ended ({why})"),
                                                 0, 0, None, self._sent)
                    return
            err = RecordingError(self.path, OSError(0, f"the log writer process ended ({why})"), safe_bytes,
                                 safe_messages, until, self._sent - safe_messages)
            seal(self.path, safe_bytes, err.note(), fd=self._fd)
            self._error = err

    def _check(self) -> None:
        self._poll()
        super()._check()

    def _send(self, item: tuple) -> None:
        if self._done or self._torn:
            return                            # the child is gone (the error says what was lost), or the
                                              # pipe ends in a torn item: the child stops there
        if item[0] == "batch":
            self._sent += len(item[1])
            item = ("batch", [(topic, schema_name(cls), log_ns, pub_ns, data)
                              for topic, cls, log_ns, pub_ns, data in item[1]])
            self._poll()
        elif item[0] == "channel":
            item = ("channel", item[1], schema_name(item[2]))
        data = pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self._out.send_bytes(data)
        except OSError:                       # (a broken pipe: the child died)
            self._died()
        except BaseException:                 # interrupted mid-item (Ctrl-C): nothing more can follow it
            self._torn = True
            raise

    def counts(self) -> dict:
        return dict(self._counts)

    def close(self) -> None:
        """Finish the file (the child writes the summary and index); raises the write error, if any,
        unless a put raised it before."""
        if self._closed:
            return
        self._closed = True
        try:
            self._flush_batch()
        finally:
            self._out.close()                 # the end of the child's input: it finishes the file
            self._poll(block=True)
            self._in.close()
            self._proc.wait()
            os.close(self._fd)
        self._raise_unreported()


def open_recorder(writer: str, path: str | Path, compression: str = "lz4", time_offset_ns: int = 0) -> Recorder:
    """A recorder for ``path`` with the writer named (:data:`WRITERS`)."""
    if writer == "process":
        return ProcessRecorder(path, compression, time_offset_ns=time_offset_ns)
    if writer == "thread":
        return McapRecorder(path, compression, time_offset_ns=time_offset_ns)
    raise ValueError(f"unknown log writer {writer!r} (one of {', '.join(WRITERS)})")


def _report_error(err: RecordingError) -> dict:
    return {"errno": err.errno, "why": err.why, "safe_bytes": err.safe_bytes, "safe_messages": err.safe_messages,
            "safe_until_ns": err.safe_until_ns, "lost": err.lost_messages}


def _error_from(path: Path, e: dict) -> RecordingError:
    return RecordingError(path, OSError(e["errno"], e["why"]), e["safe_bytes"], e["safe_messages"],
                          e["safe_until_ns"], e["lost"])


# ---------------------------------------------------------------------------- the child

def main(argv: list[str]) -> int:
    """``python -m rig.logs.writer IN_FD OUT_FD FILE_FD PATH COMPRESSION FLUSH_NS OFFSET_NS``: write
    the items read from IN_FD into the log open on FILE_FD; report on OUT_FD."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):   # the caller decides when the log ends
        signal.signal(sig, signal.SIG_IGN)
    in_fd, out_fd, file_fd = (int(a) for a in argv[:3])
    path, compression, flush_ns, offset_ns = argv[3], argv[4], int(argv[5]), int(argv[6])
    source = Connection(in_fd, writable=False)
    report = Connection(out_fd, readable=False)

    def tell(kind: str, body) -> None:
        try:
            report.send((kind, body))
        except OSError:
            pass           # the caller is gone: the log is still finished with what it sent

    def safe() -> None:
        tell("safe", {k: v for k, v in log_file.counts().items() if k.startswith("safe")})

    def get(timeout: float | None):
        if timeout is not None and not source.poll(timeout):
            raise queue.Empty
        try:
            return pickle.loads(source.recv_bytes())
        except (EOFError, OSError):   # the caller closed the pipe, or died (or was interrupted) mid-item
            return STOP

    try:
        log_file = LogFile(path, compression, flush_ns, offset_ns, fd=file_fd, on_safe=safe)
    except OSError as exc:     # the header could not be written: nothing is in the file
        err = exc if isinstance(exc, RecordingError) else RecordingError(Path(path), exc, 0, 0, None, 0)
        tell("done", {"counts": NO_COUNTS, "error": _report_error(err)})
        return 1
    safe()                 # the header: what the caller keeps if this process dies before a chunk
    serve(log_file, get, lambda: tell("error", _report_error(log_file.error)))
    log_file.finish()
    error = log_file.error
    tell("done", {"counts": log_file.counts(), "error": None if error is None else _report_error(error)})
    return 0 if error is None else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
