"""Per-sample scalar channels for plotting, derived from the sample blocks where they are logged.

Blocks (20 ms of kHz samples in packed arrays) are what the analysis wants and what the wire
carries, but Foxglove's Plot panel draws a field over time only when each sample is its own
message. :class:`PlotDeriver` turns the blocks of ``bench/truth``, ``controller/telemetry`` and
``servo/motor`` into ``plot/*`` messages (:data:`rig.core.topics.PLOT`), one :class:`PlotSample`
(x, y) per sample, decimated to ``rate_hz`` (``log.plot_rate_hz``, 500 Hz by default: ten samples a
camera frame; each message costs the MCAP writer ~10 us) on a fixed time grid (so the choice of samples does
not depend on where a block starts). The in-process trial, the recorder service and the live view
all call this one function; the blocks stay in the log for the analysis.

The plot messages carry the sample's time in their header, on the same clock as the block's, and
a sequence number of their own per topic (gaps are counted on the blocks they come from).
"""

from __future__ import annotations

from typing import Callable, Sequence

from rig.core import messages as m
from rig.core.topics import (
    MOTOR,
    PLOT_DRIVE,
    PLOT_ERROR,
    PLOT_MIRROR,
    PLOT_PREDICTION,
    PLOT_TARGET,
    TELEMETRY,
    TRUTH,
    Topic,
)

SOURCE = "plot"

Column = Callable[[object, slice], tuple[Sequence[float], Sequence[float]]]


def _pair(a: str, b: str) -> Column:
    return lambda msg, sl: (getattr(msg, a)[sl], getattr(msg, b)[sl])


def _error(msg, sl: slice):
    rx, ry, yx, yy = msg.target_x[sl], msg.target_y[sl], msg.mirror_x[sl], msg.mirror_y[sl]
    return [r - y for r, y in zip(rx, yx)], [r - y for r, y in zip(ry, yy)]


# Block topic -> the plot topics derived from it, with how to get (x values, y values).
DERIVED: dict[str, tuple[tuple[Topic, Column], ...]] = {
    TRUTH.name: ((PLOT_ERROR, _error), (PLOT_TARGET, _pair("target_x", "target_y")),
                 (PLOT_MIRROR, _pair("mirror_x", "mirror_y"))),
    TELEMETRY.name: ((PLOT_PREDICTION, _pair("rhat_x", "rhat_y")),),
    MOTOR.name: ((PLOT_DRIVE, _pair("drive_x", "drive_y")),),
}


class PlotDeriver:
    """Plot messages from block messages: ``derive(topic, msg)`` -> [(plot topic, t_ns, bytes)].

    ``rate_hz`` <= 0 derives nothing. A block sampled slower than ``rate_hz`` gives every sample.
    """

    def __init__(self, rate_hz: float = 500.0) -> None:
        self.period_ns = round(1e9 / rate_hz) if rate_hz > 0 else 0
        self.seq: dict[str, int] = {}
        self._msg = {topic.name: m.PlotSample(header=m.header(0, 0, SOURCE))
                     for specs in DERIVED.values() for topic, _ in specs}   # reused: encoding only

    def derive(self, topic: str, msg) -> list[tuple[str, int, bytes]]:
        specs = DERIVED.get(topic)
        if specs is None or not self.period_ns or msg.dt_ns <= 0:
            return []
        dt = msg.dt_ns
        step = max(1, round(self.period_ns / dt))
        # Samples whose index on the block's time grid is a multiple of the step.
        first = (-(msg.t0_ns // dt)) % step
        sl = slice(first, None, step)
        n = len(range(*sl.indices(len(getattr(msg, m.BLOCK_SIGNALS[m.schema_name(msg)][0])))))
        if n == 0:
            return []
        times = [msg.t0_ns + (first + k * step) * dt for k in range(n)]
        out: list[tuple[str, int, bytes]] = []
        for plot_topic, column in specs:
            name = plot_topic.name
            xs, ys = column(msg, sl)
            sample = self._msg[name]
            hdr = sample.header
            seq = self.seq.get(name, 0)
            for t, x, y in zip(times, xs, ys):
                hdr.stamp_ns = t
                hdr.seq = seq
                sample.x = x
                sample.y = y
                out.append((name, t, sample.SerializeToString()))
                seq += 1
            self.seq[name] = seq
        return out
