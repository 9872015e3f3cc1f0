"""The recorder service: every message of one rig -> one MCAP per trial.

The decisions are :class:`rig.nodes.recorder.RecorderNode`'s; the links here do the I/O: the
samples of every recorded topic (:class:`RawTap`), the control queryable (:class:`ControlLink`)
and the threaded MCAP writer (:class:`McapLink`). The recorder writes the bytes it received (the
bytes that were sent) with the same channels, schemas and metadata as the in-process trial.
SIGTERM finishes the open file. A killed recorder (``kill -9``, a crash) leaves the trial's
journal (:func:`journal_path`) behind; restarted within :data:`RESUME_S`, it continues the trial
in the next segment.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

import zenoh

from rig.core.node import Link
from rig.core.topics import ALL, PLOT, RECORDER_CONTROL, key
from rig.hosts.clock import WallClock, follower_clock
from rig.hosts.host import Probes, ServiceHost, ZenohTransport
from rig.logs.mcap import McapRecorder
from rig.nodes.recorder import CONTROL, MCAP, RAW, RECORDED, RecorderNode, json_object
from services.common import ServiceContext, attachable, host

log = logging.getLogger("rig.recorder")
TICK_HZ = 200.0   # samples wait in the FIFO between wake-ups: 5 ms batches cost nothing and save CPU
EXACT_TICK_HZ = 50.0   # in exact lockstep the rig may run faster or slower than real time: 20 ms batches
RESUME_S = 30.0        # a journal touched this recently is a trial still running: continue it
TOUCH_S = 1.0          # how often a recording journal's time is renewed


def journal_path(out_dir: Path, rig_id: str) -> Path:
    """Where the recorder of rig ``rig_id`` keeps the journal of the trial it is recording."""
    return Path(out_dir) / f".recording-{rig_id}.json"


def read_journal(out_dir: Path, rig_id: str) -> dict | None:
    """The journal of a trial that a killed recorder was recording, if it is recent (a trial
    still running); a stale or unreadable one is removed and ignored."""
    path = journal_path(out_dir, rig_id)
    try:
        age = time.time() - path.stat().st_mtime
        journal = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        log.warning("recorder: ignoring the journal %s: %s", path, exc)
        return None
    if age > RESUME_S or not isinstance(journal, dict) or journal.get("rig_id") != rig_id:
        log.warning("recorder: ignoring the journal %s (%.0f s old)", path, age)
        try:
            path.unlink()
        except OSError:
            pass
        return None
    return journal


class RawTap(Link):
    """Every sample on the rig's recorded topics, as (key, bytes, receive time), off Zenoh's thread.

    One subscriber per topic key, not ``rig/<rig-id>/**``: the virtual camera's raw frame stream
    (``bench/frames``, a driver link) is not recorded, and its 15 MB/s never reach the recorder.
    """

    def __init__(self, session: zenoh.Session, rig_id: str, clock=None) -> None:
        self.now = clock.now if clock is not None else time.time_ns   # log time: the rig's clock
        self.subs = [session.declare_subscriber(key(rig_id, t), zenoh.handlers.FifoChannel(1 << 14))
                     for t in RECORDED]

    def _log_time(self) -> int:
        # The rig's time; before its first tick the world holds at t = 0 (not the wall clock: one
        # file must never mix the two time bases, and t = 0 is a time, not "unknown").
        t = self.now()
        return 0 if t is None else t

    def poll(self, now_ns: int) -> list:
        out = []
        for sub in self.subs:
            while True:
                s = sub.try_recv()
                if s is None:
                    break
                out.append((str(s.key_expr), s.payload.to_bytes(), self._log_time()))
        return out

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()


class ControlLink(Link):
    """The recorder's queryable: commands in, JSON replies out."""

    def __init__(self, session: zenoh.Session, rig_id: str) -> None:
        self.key = key(rig_id, RECORDER_CONTROL)
        self.q = session.declare_queryable(self.key, zenoh.handlers.FifoChannel(64))

    def poll(self, now_ns: int) -> list:
        out = []
        while True:
            query = self.q.try_recv()
            if query is None:
                return out
            params = dict(query.parameters) if query.parameters else {}
            args: dict = {}
            if query.payload is not None:
                parsed = json_object(query.payload.to_bytes() or b"{}")
                if parsed is None:
                    query.reply(self.key, json.dumps({"ok": False, "error": "payload is not a JSON object"}))
                    continue
                args = parsed
            args.update({k: v for k, v in params.items() if k != "cmd"})
            out.append((params.get("cmd", "info"), args, query))

    def send(self, now_ns: int, msg) -> None:
        query, reply = msg
        query.reply(self.key, json.dumps(reply, default=str))
        query.drop()

    def close(self) -> None:
        self.q.undeclare()


class McapLink(Link):
    """Performs the recorder node's file actions with a threaded McapRecorder. A file error
    (permissions, full disk) is logged and counted, and polled back to the node (which reports it
    as a fatal fault and stops writing the trial: what is on disk is sealed and safe); the
    service stays up."""

    def __init__(self, journal: Path | None = None) -> None:
        self.rec: McapRecorder | None = None
        self.errors = 0
        self.journal = journal
        self._touched = 0.0
        self._failures: list[str] = []

    def poll(self, now_ns: int) -> list[str]:
        out, self._failures = self._failures, []
        return out

    def send(self, now_ns: int, action) -> None:
        try:
            self._act(action)
        except Exception as exc:  # noqa: BLE001 - keep recording what can be recorded
            self.errors += 1
            log.error("recorder: %s failed: %s", action[0], exc)
            if self.errors == 1 or action[0] == "open":
                self._failures.append(f"{action[0]} failed: {exc}")
            if action[0] == "open":
                self.rec = None

    def _act(self, action) -> None:
        kind = action[0]
        if kind == "open":
            _, path, compression, metadata, journal = action
            self.close()
            self.rec = McapRecorder(path, compression)
            self._write_journal(journal)
            for topic in ALL + PLOT:  # every topic has its channel and schema, as in the in-process trial
                self.rec.declare(topic.name, topic.cls)
            for name, data in metadata.items():
                self.rec.metadata(name, {k: str(v) for k, v in data.items()})
        elif kind == "write" and self.rec is not None:
            _, topic, cls, data, log_ns, pub_ns = action
            self.rec.put_bytes(topic, cls, data, log_ns, pub_ns)
            self._touch()
        elif kind == "close" and self.rec is not None:
            for name, data in action[1].items():
                self.rec.metadata(name, data)
            self.close()

    def _write_journal(self, journal: dict) -> None:
        if self.journal is None:
            return
        tmp = self.journal.with_suffix(".tmp")
        tmp.write_text(json.dumps(journal, default=str))
        os.replace(tmp, self.journal)       # whole or not at all
        self._touched = time.monotonic()

    def _touch(self) -> None:
        if self.journal is None or time.monotonic() - self._touched < TOUCH_S:
            return
        self._touched = time.monotonic()
        try:
            os.utime(self.journal)
        except OSError:
            pass

    def close(self) -> None:
        if self.rec is not None:
            rec, self.rec = self.rec, None
            try:
                rec.close()
            finally:
                if self.journal is not None:      # the trial's file is finished: nothing to continue
                    try:
                        self.journal.unlink()
                    except OSError:
                        pass


def build(ctx: ServiceContext) -> ServiceHost:
    out_dir = Path(ctx.out_dir or ctx.cfg.services.recorder_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    node = RecorderNode(ctx.rig_id, out_dir, round(1e9 / TICK_HZ), ctx.cfg.log.compression, ctx.cfg.log.plot_rate_hz,
                        resume=read_journal(out_dir, ctx.rig_id))
    # Log times are the rig's clock; the recorder itself steps on the wall clock, so that it answers
    # its control queries whatever the rig's time does (a trial's world holds at t = 0 until the
    # recorder has opened the file).
    rig_time = follower_clock(ctx.cfg, "recorder")
    rig_time.attach(ZenohTransport(ctx.session, ctx.rig_id), None, None)
    mcap = McapLink(journal_path(out_dir, ctx.rig_id))
    links = {RAW: RawTap(ctx.session, ctx.rig_id, rig_time), CONTROL: ControlLink(ctx.session, ctx.rig_id),
             MCAP: mcap}
    probes = Probes(status=lambda: {"recording": str(node.path) if node.path else None, "written": node.written,
                                    "file_errors": mcap.errors, "rejected": sum(node.undecodable.values()),
                                    **rig_time.status()})
    h = attachable(ctx, host(ctx, node, links, clock=WallClock(), tick_hz=EXACT_TICK_HZ if ctx.cfg.services.exact
                             else TICK_HZ, probes=probes), rebuild=False)
    set_config = h.configure

    def configure(req: dict) -> dict:
        answer = set_config(req)
        if answer.get("ok") and req.get("apply", True):
            node.compression = ctx.cfg.log.compression    # the next file is written so
        return answer
    h.configure = configure
    return h
