"""The target node: drives the target mirror along a waveform (a pure function of time).

Samples are computed a block at a time with numpy (the waveform is vectorised) and handed to
the target-mirror driver one per tick; each block is also published as the commanded
trajectory, the ground truth of what the target was asked to do.
"""

from __future__ import annotations

import numpy as np

from rig import messages as m
from rig.node import Out
from rig.topics import LINK_TARGET, TARGET


class Target:
    name = "target"
    subscriptions: tuple[str, ...] = ()

    def __init__(self, waveform, rate_hz: float, block_s: float, source: str = "target") -> None:
        self.waveform = waveform
        self.period_ns = round(1e9 / rate_hz)
        self.block = max(1, round(block_s * rate_hz))
        self.source = source
        self.seq = 0
        self._i = self.block
        self._x = self._y = np.zeros(0)
        self._t0 = 0

    def _next_block(self, t_ns: int) -> Out:
        t = (t_ns + np.arange(self.block, dtype=np.int64) * self.period_ns) * 1e-9
        x, y = self.waveform.value(t)
        self._x = np.broadcast_to(np.asarray(x, float), t.shape).tolist()
        self._y = np.broadcast_to(np.asarray(y, float), t.shape).tolist()
        self._t0 = t_ns
        self._i = 0
        msg = m.TargetSetpointBlock(header=m.header(t_ns, self.seq, self.source), t0_ns=t_ns,
                                    dt_ns=self.period_ns, x=self._x, y=self._y)
        self.seq += 1
        return Out(TARGET.name, msg)

    def step(self, t_ns: int, inbox: dict[str, list]) -> list[Out]:
        outs: list[Out] = []
        if self._i >= self.block:
            outs.append(self._next_block(t_ns))
        i = self._i
        outs.append(Out(LINK_TARGET.name, (self._x[i], self._y[i])))
        self._i = i + 1
        return outs

    def finish(self, t_ns: int) -> list[Out]:
        return []
