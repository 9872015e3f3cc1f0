"""The recorder's decisions as a pure node: which trial file is open, what each sample is, what
the file's summary says. Its outputs are file actions (``link/mcap``) and replies to control
queries (``link/control``); the recorder service (``services/recorder.py``) performs them.

A trial starts and stops by a query on ``recorder/control`` (``cmd=start`` with the trial's
metadata as JSON payload, ``cmd=stop``, ``cmd=info``) or by TRIAL_START / TRIAL_STOP events on
``trial/events``. Each payload is checked against its topic's schema (garbage is counted, never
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
from rig.core.node import Out
from rig.core.topics import ALL, ESTOP, EVENTS, RECORDER_CONTROL, STATUS, topic_of_key
from rig.logs.plot import PlotDeriver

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
    subscriptions = (RAW, CONTROL)

    def __init__(self, rig_id: str, out_dir: Path, period_ns: int = 1_000_000, compression: str = "lz4",
                 plot_rate_hz: float = 500.0) -> None:
        self.plot_rate_hz = plot_rate_hz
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
        self.plots = PlotDeriver(self.plot_rate_hz)   # plot/* channels, as the in-process trial logs them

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


def json_object(text) -> dict | None:
    """``text`` parsed as a JSON object, {} for nothing, None for anything else."""
    if not text:
        return {}
    try:
        value = json.loads(text)
    except ValueError:
        return None
    return value if isinstance(value, dict) else None
