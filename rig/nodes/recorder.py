"""The recorder's decisions as a pure node: which trial file is open, what each sample is, what
the file's summary says. Its outputs are file actions (``link/mcap``) and replies to control
queries (``link/control``); the recorder service (``services/recorder.py``) performs them.

A trial starts and stops by a query on ``recorder/control`` (``cmd=start`` with the trial's
metadata as JSON payload, ``cmd=stop``, ``cmd=info``) or by TRIAL_START / TRIAL_STOP events on
``trial/events``. While a trial is recorded its *journal* (which file, which segment, the trial's
metadata) is kept beside the file; a recorder that was killed in the middle of a trial and is
restarted is given that journal (``resume``) and continues the trial in the next segment
(:mod:`rig.logs.segments`: the tools read the segments as one trial, the gap named). Each payload is checked against its topic's schema (garbage is counted, never
written, never fatal), the publishers' sequence numbers are tracked per (topic, source), and the
gaps go into the file's ``recorder`` metadata.
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rig.core import messages as m
from rig.core.faults import FaultCounter
from rig.core.node import Out
from rig.core.topics import ALL, ESTOP, EVENTS, RECORDER_CONTROL, STATUS, topic_of_key
from rig.logs.plot import PlotDeriver
from rig.logs.segments import segment_path

RECORDED = ALL + (STATUS, ESTOP)
RAW, CONTROL, MCAP = "link/raw", "link/control", "link/mcap"

log = logging.getLogger("rig.recorder")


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
    subscriptions = (RAW, CONTROL, MCAP)    # MCAP in: the writer's failures (disk full, ...)

    def __init__(self, rig_id: str, out_dir: Path, period_ns: int = 1_000_000, compression: str = "lz4",
                 plot_rate_hz: float = 500.0, resume: dict | None = None) -> None:
        self.plot_rate_hz = plot_rate_hz
        self.rig_id = rig_id
        self.out_dir = Path(out_dir)
        self.period_ns = period_ns
        self.compression = compression
        self.path: Path | None = None
        self.first: Path | None = None      # the trial's first segment (its name for every tool)
        self.segment = 1
        self.trials = 0
        self.faults = FaultCounter("recorder")
        # When (this node's time) a status of each service last arrived: whom the recorder hears,
        # asked by a trial before it starts on a standing rig (rig.hosts.distributed.wait_heard).
        self.heard: dict[str, int] = {}
        self._now = 0
        self._reset()
        self._pending = self._resume(resume) if resume else []

    def _journal(self, metadata: dict) -> dict:
        return {"rig_id": self.rig_id, "first": str(self.first), "segment": self.segment, "metadata": metadata}

    def _resume(self, journal: dict) -> list[Out]:
        """Continue the trial of ``journal`` in its next segment (the file being written when the
        last recorder died is left as it is: the tools salvage it)."""
        first, segment, metadata = journal.get("first"), journal.get("segment"), journal.get("metadata")
        if not (isinstance(first, str) and isinstance(segment, int) and isinstance(metadata, dict)):
            log.warning("recorder: ignoring a damaged journal: %r", journal)
            return []
        self.first, self.segment = Path(first), segment + 1
        self.path = segment_path(self.first, self.segment)
        metadata = {**metadata, "segment": {"index": str(self.segment), "first": self.first.name}}
        log.warning("recorder: continuing trial %s in segment %d (%s)", self.first.name, self.segment, self.path)
        return [Out(MCAP, ("open", self.path, self.compression, metadata, self._journal(metadata)))]

    def _reset(self) -> None:
        self.streams: dict[tuple[str, str], StreamStats] = {}
        self.undecodable: Counter[str] = Counter()
        self.unknown: Counter[str] = Counter()
        self.written = 0
        self.failure: str | None = None      # why this trial's file could not be written
        self.start_ns = 0
        self.plots = PlotDeriver(self.plot_rate_hz)   # plot/* channels, as the in-process trial logs them

    # -- decisions --------------------------------------------------------------------
    def _start(self, t_ns: int, name: str | None, metadata: dict) -> list[Out]:
        outs = self._stop(t_ns) if self.path is not None else []
        self._reset()
        self.trials += 1
        stem = name or time.strftime("trial-%Y%m%d-%H%M%S", time.gmtime(t_ns / 1e9)) + f"-{self.trials}"
        if not stem.endswith(".mcap"):
            stem += ".mcap"
        self.path = self.first = self.out_dir / Path(stem).name   # a name: stays in the recorder's folder
        self.segment = 1
        self.start_ns = t_ns
        outs.append(Out(MCAP, ("open", self.path, self.compression, metadata, self._journal(metadata))))
        return outs

    def _stop(self, t_ns: int) -> list[Out]:
        if self.path is None:
            return []
        summary = self.summary()
        outs = [Out(MCAP, ("close", {"recorder": {k: json.dumps(v) for k, v in summary.items()}}))]
        log.info("recorder: finished %s (%d messages, %d missing)", self.path, self.written, summary["missing"])
        self.path = self.first = None
        return outs

    def summary(self) -> dict[str, Any]:
        return {
            "file": str(self.first) if self.first else None,     # the trial's name (its first segment)
            "segment": self.segment,
            "written": self.written,
            "failure": self.failure,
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
        if topic is STATUS:
            self.heard[msg.service] = self._now
        if topic is EVENTS:
            if msg.kind == m.EventKind.TRIAL_START and self.path is None:
                meta = json_object(msg.json)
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
        for plot_topic, plot_ns, plot_data in self.plots.derive(topic.name, msg):
            outs.append(Out(MCAP, ("write", plot_topic, m.PlotSample, plot_data, plot_ns, plot_ns)))
        # A TRIAL_STOP event is recorded like any message: the file closes on the stop query, once the
        # data still in flight has landed.
        return outs

    def step(self, t_ns: int, inbox: dict[str, list]) -> list[Out]:
        outs, self._pending = self._pending, []
        self._now = t_ns
        for failure in inbox.get(MCAP, ()):
            outs += self._failed(t_ns, failure)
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
                outs.append(Out(CONTROL, (token, {"ok": True, "file": str(self.first)})))
            elif cmd == "stop":
                info = self.summary()
                outs += self._stop(t_ns)
                outs.append(Out(CONTROL, (token, {"ok": True, **info})))
            elif cmd == "info":
                heard = {svc: (t_ns - t) / 1e9 for svc, t in sorted(self.heard.items())}
                outs.append(Out(CONTROL, (token, {"ok": True, "recording": self.path is not None, "heard_s": heard,
                                                  **self.summary()})))
            else:
                outs.append(Out(CONTROL, (token, {"ok": False, "error": f"unknown command {cmd!r}"})))
        return outs

    def _failed(self, t_ns: int, failure: str) -> list[Out]:
        """The file cannot be written (disk full, read-only, a size limit): a fatal fault that ends
        the trial (the runner aborts on it), and no more writes; the writer sealed what it had."""
        if self.path is None:
            return []
        text = f"recording {self.path.name} failed: {failure}"
        log.error("recorder: %s", text)
        self.failure = text
        out = self.faults.record(t_ns, "recording_failed", text, m.Severity.FATAL)
        outs = self._stop(t_ns)
        return ([out] if out is not None else []) + outs

    def finish(self, t_ns: int) -> list[Out]:
        return self._stop(t_ns)


def json_object(text) -> dict | None:
    """``text`` parsed as a JSON object, {} for nothing, None for anything else."""
    if not text:
        return {}
    try:
        value = json.loads(text)
    except ValueError:
        return None
    return value if isinstance(value, dict) else None
