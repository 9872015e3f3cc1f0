"""The recorder service: every message of one rig -> one MCAP per trial.

A trial starts and stops by a Zenoh query on ``rig/<rig-id>/recorder/control`` (``cmd=start``
with the trial's metadata as JSON payload, ``cmd=stop``, ``cmd=info``) or by TRIAL_START /
TRIAL_STOP events on ``trial/events``. The recorder writes the bytes it received (the bytes that
were sent) with the same channels, schemas and metadata as the in-process trial; it checks each
payload against its topic's schema (garbage is counted, never written, never fatal), tracks
the publishers' sequence numbers per (topic, source), and records the gaps in the file's
``recorder`` metadata. SIGTERM finishes the open file.

:class:`RecorderNode` is the pure part (decisions as data); the links do the I/O.
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from rig.core import messages as m
from rig.core.node import Out
from rig.core.topics import ALL, ESTOP, EVENTS, RECORDER_CONTROL, STATUS, topic_of_key
from rig.hosts.clock import follower_clock
from rig.hosts.host import ServiceHost
from rig.logs.mcap import McapRecorder

RECORDED = ALL + (STATUS, ESTOP)

log = logging.getLogger("rig.recorder")

RAW, CONTROL, MCAP = "link/raw", "link/control", "link/mcap"


@dataclass
class StreamStats:
    received: int = 0
    last_seq: int | None = None
    gaps: list[tuple[int, int]] = field(default_factory=list)   # (first missing, last missing)

    def see(self, seq: int) -> None:
        self.received += 1
        if self.last_seq is not None and seq > self.last_seq + 1:
            self.gaps.append((self.last_seq + 1, seq - 1))
        if self.last_seq is None or seq > self.last_seq:
            self.last_seq = seq

    @property
    def missing(self) -> int:
        return sum(b - a + 1 for a, b in self.gaps)


class RecorderNode:
    name = "recorder"
    subscriptions = (RAW, CONTROL)

    def __init__(self, rig_id: str, out_dir: Path, period_ns: int = 1_000_000, compression: str = "lz4") -> None:
        self.rig_id = rig_id
        self.out_dir = Path(out_dir)
        self.period_ns = period_ns
        self.compression = compression
        self.path: Path | None = None
        self.trials = 0
        self._reset()

    def _reset(self) -> None:
        self.streams: dict[tuple[str, str], StreamStats] = {}
        self.undecodable: Counter[str] = Counter()
        self.unknown: Counter[str] = Counter()
        self.written = 0
        self.start_ns = 0

    # -- decisions --------------------------------------------------------------------
    def _start(self, t_ns: int, name: str | None, metadata: dict) -> list[Out]:
        outs = self._stop(t_ns) if self.path is not None else []
        self._reset()
        self.trials += 1
        stem = name or time.strftime("trial-%Y%m%d-%H%M%S", time.gmtime(t_ns / 1e9)) + f"-{self.trials}"
        if not stem.endswith(".mcap"):
            stem += ".mcap"
        self.path = self.out_dir / Path(stem).name   # a name, not a path: stays in the recorder's folder
        self.start_ns = t_ns
        outs.append(Out(MCAP, ("open", self.path, self.compression, metadata)))
        return outs

    def _stop(self, t_ns: int) -> list[Out]:
        if self.path is None:
            return []
        summary = self.summary()
        outs = [Out(MCAP, ("close", {"recorder": {k: json.dumps(v) for k, v in summary.items()}}))]
        log.info("recorder: finished %s (%d messages, %d missing)", self.path, self.written, summary["missing"])
        self.path = None
        return outs

    def summary(self) -> dict[str, Any]:
        return {
            "file": str(self.path) if self.path else None,
            "written": self.written,
            "missing": sum(s.missing for s in self.streams.values()),
            "undecodable": dict(self.undecodable),
            "unknown_keys": dict(self.unknown),
            "streams": {f"{t}|{src}": {"received": s.received, "missing": s.missing, "gaps": s.gaps[:100]}
                        for (t, src), s in sorted(self.streams.items())},
        }

    def _sample(self, key: str, data: bytes, t_ns: int) -> list[Out]:
        topic = topic_of_key(key, self.rig_id)
        if topic is None:
            if not key.endswith("/" + RECORDER_CONTROL):
                self.unknown[key] += 1
            return []
        try:
            msg = m.decode(topic.cls, data)
        except m.DecodeError:
            self.undecodable[key] += 1
            return []
        outs: list[Out] = []
        if topic is EVENTS:
            if msg.kind == m.EventKind.TRIAL_START and self.path is None:
                meta = _json_object(msg.json)
                if meta is None:
                    self.undecodable[key] += 1   # a start event whose JSON is not an object
                    return []
                name = meta.get("file")
                outs += self._start(t_ns, name if isinstance(name, str) else None,
                                    meta.get("metadata") if isinstance(meta.get("metadata"), dict) else {})
        if self.path is None:
            return outs
        self.streams.setdefault((topic.name, msg.header.source), StreamStats()).see(msg.header.seq)
        self.written += 1
        outs.append(Out(MCAP, ("write", topic.name, topic.cls, data, t_ns, msg.header.stamp_ns)))
        # A TRIAL_STOP event is recorded like any message: the file closes on the stop query, once the
        # data still in flight has landed.
        return outs

    def step(self, t_ns: int, inbox: dict[str, list]) -> list[Out]:
        outs: list[Out] = []
        # Samples first: a stop query must not cut off what arrived with it.
        for key, data, t_rx in inbox[RAW]:
            outs += self._sample(key, data, t_rx)
        for cmd, args, token in inbox[CONTROL]:
            if cmd == "start":
                name, meta = args.get("file"), args.get("metadata", {})
                if (name is not None and not isinstance(name, str)) or not isinstance(meta, dict):
                    outs.append(Out(CONTROL, (token, {"ok": False, "error": "file must be a string, metadata an object"})))
                    continue
                outs += self._start(t_ns, name, meta)
                outs.append(Out(CONTROL, (token, {"ok": True, "file": str(self.path)})))
            elif cmd == "stop":
                info = self.summary()
                outs += self._stop(t_ns)
                outs.append(Out(CONTROL, (token, {"ok": True, **info})))
            elif cmd == "info":
                outs.append(Out(CONTROL, (token, {"ok": True, "recording": self.path is not None, **self.summary()})))
            else:
                outs.append(Out(CONTROL, (token, {"ok": False, "error": f"unknown command {cmd!r}"})))
        return outs

    def finish(self, t_ns: int) -> list[Out]:
        return self._stop(t_ns)


# ----------------------------------------------------------------------------- links

class RawTap:
    """Every sample on the rig's recorded topics, as (key, bytes, receive time), off Zenoh's thread.

    One subscriber per topic key, not ``rig/<rig-id>/**``: the virtual camera's raw frame stream
    (``bench/frames``, a driver link) is not recorded, and its 15 MB/s never reach the recorder.
    """

    def __init__(self, session: zenoh.Session, rig_id: str, clock=None) -> None:
        self.now = clock.now if clock is not None else time.time_ns   # log time: the rig's clock
        self.subs = [session.declare_subscriber(f"rig/{rig_id}/{t.name}", zenoh.handlers.FifoChannel(1 << 14))
                     for t in RECORDED]

    def poll(self, now_ns: int) -> list:
        out = []
        for sub in self.subs:
            while True:
                s = sub.try_recv()
                if s is None:
                    break
                out.append((str(s.key_expr), s.payload.to_bytes(), self.now() or now_ns))
        return out

    def send(self, now_ns: int, msg) -> None:
        raise TypeError("input only")

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()


class ControlLink:
    """The recorder's queryable: commands in, JSON replies out."""

    def __init__(self, session: zenoh.Session, rig_id: str) -> None:
        self.q = session.declare_queryable(f"rig/{rig_id}/{RECORDER_CONTROL}", zenoh.handlers.FifoChannel(64))
        self.key = f"rig/{rig_id}/{RECORDER_CONTROL}"

    def poll(self, now_ns: int) -> list:
        out = []
        while True:
            query = self.q.try_recv()
            if query is None:
                return out
            params = dict(query.parameters) if query.parameters else {}
            args: dict = {}
            if query.payload is not None:
                parsed = _json_object(query.payload.to_bytes() or b"{}")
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


def _json_object(text) -> dict | None:
    """``text`` parsed as a JSON object, {} for nothing, None for anything else."""
    if not text:
        return {}
    try:
        value = json.loads(text)
    except ValueError:
        return None
    return value if isinstance(value, dict) else None


class McapLink:
    """Performs the recorder node's file actions with a threaded McapRecorder. A file error
    (permissions, full disk) is logged and counted; the service stays up."""

    def __init__(self) -> None:
        self.rec: McapRecorder | None = None
        self.errors = 0

    def poll(self, now_ns: int) -> list:
        return []

    def send(self, now_ns: int, action) -> None:
        try:
            self._act(action)
        except Exception as exc:  # noqa: BLE001 - keep recording what can be recorded
            self.errors += 1
            log.error("recorder: %s failed: %s", action[0], exc)
            if action[0] == "open":
                self.rec = None

    def _act(self, action) -> None:
        kind = action[0]
        if kind == "open":
            _, path, compression, metadata = action
            self.close()
            self.rec = McapRecorder(path, compression)
            for topic in ALL:  # every topic has its channel and schema, as in the in-process trial
                self.rec.declare(topic.name, topic.cls)
            for name, data in metadata.items():
                self.rec.metadata(name, {k: str(v) for k, v in data.items()})
        elif kind == "write" and self.rec is not None:
            _, topic, cls, data, log_ns, pub_ns = action
            self.rec.put_bytes(topic, cls, data, log_ns, pub_ns)
        elif kind == "close" and self.rec is not None:
            for name, data in action[1].items():
                self.rec.metadata(name, data)
            self.close()

    def close(self) -> None:
        if self.rec is not None:
            rec, self.rec = self.rec, None
            rec.close()


def build_recorder(ctx) -> ServiceHost:
    out_dir = Path(ctx.out_dir or ctx.cfg.services.recorder_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    tick_hz = 200.0  # samples wait in the FIFO between wake-ups: 5 ms batches cost nothing and save CPU
    node = RecorderNode(ctx.rig_id, out_dir, round(1e9 / tick_hz), ctx.cfg.log.compression)
    clock = follower_clock(ctx.cfg)
    links = {RAW: RawTap(ctx.session, ctx.rig_id, clock), CONTROL: ControlLink(ctx.session, ctx.rig_id), MCAP: McapLink()}
    return ServiceHost(ctx.name, node, ctx.rig_id, ctx.session, tick_hz, links, ctx.notifier, clock=clock,
                       extra_status=lambda: {"recording": str(node.path) if node.path else None,
                                             "written": node.written, "file_errors": links[MCAP].errors,
                                             "rejected": sum(node.undecodable.values())})

