"""Replay a trial's log over Zenoh: ``rig replay FILE.mcap``.

Every message of the log is put, with its original bytes, on its original key
``rig/<rig-id>/<topic>`` in log-time order, at 1x, Nx or as fast as possible, for viewers and
for testing services against recorded data. Publishers are reliable with congestion control
BLOCK, so a slow subscriber slows the replay down rather than losing messages. A damaged log
is replayed as far as it reads, and the loss is named.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import zenoh

from rig.core.config import ConfigError
from rig.core.topics import WIRE, key
from rig.logs.mcap import DERIVED_PREFIX, read_messages
from rig.logs.salvage import MAGIC, ScanReport, log_records


@dataclass
class ReplayResult:
    messages: int
    skipped: int
    wall_s: float
    log_span_s: float
    warning: str | None = None      # what of a damaged log could not be replayed


def check_log(path: str | Path) -> None:
    """A one-line error before anything is published if ``path`` is no MCAP log at all."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(MAGIC))
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror}") from None
    if head != MAGIC:
        raise ConfigError(f"{path}: not an MCAP file")


def replay(path: str | Path, session: zenoh.Session, rig_id: str, speed: float | None = 1.0,
           topics: set[str] | None = None, progress: Callable[[int, int], None] | None = None) -> ReplayResult:
    """Publish the log's messages; ``speed`` None = as fast as possible. A damaged log is
    replayed as far as it is readable (:mod:`rig.logs.salvage`); ``warning`` names what was not."""
    path = Path(path)
    check_log(path)
    pubs: dict[str, zenoh.Publisher] = {}
    sent = skipped = 0
    t_wall0 = time.perf_counter()
    first_log = last_log = None
    report = ScanReport()
    wall_start = time.monotonic()
    for kind, rec in log_records(path, report):
        if kind != "message":
            continue
        topic, _schema, message = rec
        if topic.startswith(DERIVED_PREFIX):
            continue   # plot channels are derived from the blocks, never on the wire (rig.logs.plot)
        if topic not in WIRE or (topics is not None and topic not in topics):
            skipped += 1
            continue
        if first_log is None:
            first_log = message.log_time
        last_log = message.log_time
        if speed:
            due = wall_start + (message.log_time - first_log) / 1e9 / speed
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        pub = pubs.get(topic)
        if pub is None:
            pub = session.declare_publisher(key(rig_id, topic, "replay"), congestion_control=zenoh.CongestionControl.BLOCK,
                                            reliability=zenoh.Reliability.RELIABLE)
            pubs[topic] = pub
        pub.put(message.data)
        sent += 1
        if progress is not None and sent % 1000 == 0:
            progress(sent, report.statistics.message_count if report.statistics else 0)
    for pub in pubs.values():
        pub.undeclare()
    span = (last_log - first_log) / 1e9 if first_log is not None else 0.0
    warning = None
    if report.not_mcap or report.losses:
        log = read_messages(path, topics=set())    # the loss in words, as every reading tool names it
        warning = log.warning
    return ReplayResult(sent, skipped, time.perf_counter() - t_wall0, span, warning)
