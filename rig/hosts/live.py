"""``rig live``: a running distributed rig, watched in Foxglove.

A Zenoh client session (:func:`rig.hosts.session.client_config`: explicit endpoints, no
scouting) subscribes to the rig's recorded keys (``rig/<rig-id>/<topic>`` for the topics of
:data:`rig.core.topics.ALL`, the raw frame stream of the virtual camera excepted) and forwards
each sample, its bytes unchanged, to a :class:`rig.logs.live.LiveView`, with the per-sample plot
channels derived from the blocks as the recorder derives them. Log times are the messages' header
stamps, i.e. the rig's clock: in lockstep, the virtual bench's (simulated) time.

Samples are queued by Zenoh's receive thread (a bounded FIFO per key: a slow viewer costs the
viewer samples, never the rig) and forwarded on the calling thread.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import zenoh

from rig.core import messages as m
from rig.core.topics import ALL, PLOT, Topic, key
from rig.logs.live import LiveView
from rig.logs.plot import PlotDeriver


@dataclass
class ForwardStats:
    received: int = 0
    forwarded: int = 0
    undecodable: int = 0


def forward(session: zenoh.Session, rig_id: str, live: LiveView, stop: threading.Event,
            plot_rate_hz: float = 500.0, topics: tuple[Topic, ...] = ALL,
            max_s: float | None = None) -> ForwardStats:
    """Forward the rig's samples to ``live`` until ``stop`` is set (or ``max_s`` seconds pass)."""
    live.declare(topics + PLOT)
    plots = PlotDeriver(plot_rate_hz)
    subs = [(t, session.declare_subscriber(key(rig_id, t), zenoh.handlers.FifoChannel(4096))) for t in topics]
    stats = ForwardStats()
    deadline = None if max_s is None else time.monotonic() + max_s
    try:
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            idle = True
            for topic, sub in subs:
                while True:
                    sample = sub.try_recv()
                    if sample is None:
                        break
                    idle = False
                    stats.received += 1
                    data = sample.payload.to_bytes()
                    try:
                        msg = m.decode(topic.cls, data)
                    except m.DecodeError:
                        stats.undecodable += 1
                        continue
                    stamp = msg.header.stamp_ns
                    live.put(topic.name, msg, stamp, data)
                    for plot_topic, t_ns, plot_data in plots.derive(topic.name, msg):
                        live.put_bytes(plot_topic, m.PlotSample, plot_data, t_ns)
                    live.broadcast_time(stamp)
                    stats.forwarded += 1
            if idle:
                stop.wait(0.005)   # nothing queued: a short nap, not a spin
    finally:
        for _, sub in subs:
            sub.undeclare()
    return stats
