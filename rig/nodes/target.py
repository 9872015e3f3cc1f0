"""The target node: drives the target mirror along a waveform (a pure function of time).

The waveform is evaluated a block at a time (vectorised numpy) and the block is handed to the
target-mirror driver, which plays it sample by sample at its own rate, like an arbitrary-waveform
buffer; the same block message is published as the commanded trajectory, the ground truth of what
the target was asked to do.
"""

from __future__ import annotations

import numpy as np

from rig.core import messages as m
from rig.core.faults import TRIAL_START_LATE, FaultCounter
from rig.core.node import Out
from rig.core.topics import EVENTS, LINK_TARGET, TARGET


class Target:
    """``wait_for_start``: idle at zero until a TRIAL_START event, whose stamp is the waveform's
    t = 0, and back to zero at TRIAL_STOP (the service); otherwise t = 0 is the node's time 0.

    In exact lockstep (``idle_at_zero``) a start is stamped ahead of the target's time, so that the
    waveform begins exactly at its stamp; a start that arrives after its stamp (the runner's lead
    was not enough) begins the waveform that far into its course, and says so: a
    ``trial_start_late`` fault, which the trial's verdict lists."""

    name = "target"

    def __init__(self, waveform, sample_rate_hz: float, block_s: float, source: str = "target",
                 wait_for_start: bool = False, lead_ns: int = 0, idle_at_zero: bool = False) -> None:
        self.waveform = waveform
        self.sample_ns = round(1e9 / sample_rate_hz)
        self.block = max(1, round(block_s * sample_rate_hz))
        self.period_ns = self.block * self.sample_ns
        self.source = source
        self.seq = 0
        self.subscriptions: tuple[str, ...] = (EVENTS.name,) if wait_for_start else ()
        self.armed = not wait_for_start
        self.origin_ns = 0
        # The block of step t covers [t + lead, t + lead + block): a driver that buffers timed
        # setpoints (the virtual target mirror, like CANopen's interpolated position mode) gets
        # each one before its time, whatever the transport's jitter.
        self.lead_ns = lead_ns
        # idle_at_zero: while not armed it still streams its setpoints, at zero (a bench in exact
        # lockstep waits for every period's setpoints; the mirror holds still between trials).
        self.idle_at_zero = idle_at_zero
        self.faults = FaultCounter(source)
        self._started = False           # a TRIAL_START arrived since the last step

    def _events(self, inbox: dict[str, list]) -> list[Out]:
        outs: list[Out] = []
        for ev in inbox.get(EVENTS.name, ()):
            if ev.kind == m.EventKind.TRIAL_START:
                self.armed, self.origin_ns = True, ev.header.stamp_ns
                self._started = True
            elif ev.kind == m.EventKind.TRIAL_STOP and self.armed:
                self.armed = False
                if not self.idle_at_zero:        # (idle blocks at zero follow anyway)
                    outs.append(Out(LINK_TARGET.name, (0.0, 0.0)))
        return outs

    def step(self, t_ns: int, inbox: dict[str, list]) -> list[Out]:
        outs = self._events(inbox) if self.subscriptions else []
        if not self.armed and not self.idle_at_zero:
            return outs
        t0 = t_ns + self.lead_ns
        if self._started:
            self._started = False
            if self.idle_at_zero and t0 > self.origin_ns:
                self.faults.report(outs, t_ns, TRIAL_START_LATE, f"the trial's start (t = {self.origin_ns * 1e-9:.3f} s of "
                                   f"the rig) came at {t0 * 1e-9:.3f} s: the waveform began "
                                   f"{(t0 - self.origin_ns) / 1e6:.1f} ms into its course", m.Severity.WARNING)
        t = (t0 - self.origin_ns + np.arange(self.block, dtype=np.int64) * self.sample_ns) * 1e-9
        x, y = self.waveform.value(t) if self.armed else (0.0, 0.0)
        if self.armed and t[0] < 0:
            # A start stamped ahead (a trial attached to a standing rig): still at zero until then.
            x, y = np.where(t < 0, 0.0, x), np.where(t < 0, 0.0, y)
        msg = m.TargetSetpointBlock(header=m.header(t0, self.seq, self.source), t0_ns=t0, dt_ns=self.sample_ns,
                                    x=np.broadcast_to(np.asarray(x, float), t.shape).tolist(),
                                    y=np.broadcast_to(np.asarray(y, float), t.shape).tolist())
        self.seq += 1
        return outs + [Out(TARGET.name, msg), Out(LINK_TARGET.name, msg)]

    def finish(self, t_ns: int) -> list[Out]:
        return self.faults.summary(t_ns)
