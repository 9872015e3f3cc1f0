"""Replay a trial's log over Zenoh: ``rig replay FILE.mcap``.

Every message of the log is put, with its original bytes, on its original key
``rig/<rig-id>/<topic>`` in log-time order, at 1x, Nx or as fast as possible, for viewers and
for testing services against recorded data. Publishers are reliable with congestion control
BLOCK, so a slow subscriber slows the replay down rather than losing messages.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import zenoh
from mcap.reader import make_reader

from rig.core.config import ConfigError
from rig.core.topics import WIRE, key
from rig.logs.mcap import DERIVED_PREFIX


@dataclass
class ReplayResult:
    messages: int
    skipped: int
    wall_s: float
    log_span_s: float


def replay(path: str | Path, session: zenoh.Session, rig_id: str, speed: float | None = 1.0,
           topics: set[str] | None = None, progress: Callable[[int, int], None] | None = None) -> ReplayResult:
    """Publish the log's messages; ``speed`` None = as fast as possible."""
    path = Path(path)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror}") from None
    pubs: dict[str, zenoh.Publisher] = {}
    sent = skipped = 0
    t_wall0 = time.perf_counter()
    first_log = last_log = None
    with fh:
        try:
            reader = make_reader(fh)
            summary = reader.get_summary()
            total = sum(n for cid, n in summary.statistics.channel_message_counts.items()
                        if not summary.channels[cid].topic.lstrip("/").startswith(DERIVED_PREFIX)
                        ) if summary and summary.statistics else 0
            messages = reader.iter_messages(log_time_order=True)
        except Exception as exc:  # noqa: BLE001 - any mcap error is a bad file for the user
            raise ConfigError(f"{path}: not a readable MCAP ({exc}); `rig analyze` reads damaged logs") from None
        wall_start = time.monotonic()
        for _schema, channel, message in messages:
            topic = channel.topic.lstrip("/")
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
                pub = session.declare_publisher(key(rig_id, topic), congestion_control=zenoh.CongestionControl.BLOCK,
                                                reliability=zenoh.Reliability.RELIABLE)
                pubs[topic] = pub
            pub.put(message.data)
            sent += 1
            if progress is not None and sent % 1000 == 0:
                progress(sent, total)
    for pub in pubs.values():
        pub.undeclare()
    span = (last_log - first_log) / 1e9 if first_log is not None else 0.0
    return ReplayResult(sent, skipped, time.perf_counter() - t_wall0, span)
