"""The ``blend`` controller node: DCCC's prediction blended into SP where it helps (docs/beyond.md).

Per control tick and axis (the frame handling, the target-lost ramp and re-acquisition, the
reaction to a servo cut, the velocity clamp and the telemetry are the paper controller's,
:class:`rig.nodes.controller.Controller`)::

    r   = e_held + y_m(t - tau_m)
    c1  = W(cp (rhat - r)),  c2 = W(vhat)         rhat, vhat: the Kalman filter Q predicted to now
    u   = cp (r - y_m) + w1 c1 + w2 c2

and the three *virtual* models v0, v1, v2 (the Smith model's responses to cp r, c1 and c2; for
constant weights y_m = v0 + w1 v1 + w2 v2 exactly). At each frame the weights are refitted
(:class:`rig.control.blend.WeightFit`) to the frame average of the error each weighting would
have given: the target's average over the frame interval from the cubic through four r samples,
minus the virtual models' trapezoid averages over the same interval (their values at t - tau_m).

Delay identification (``controller.delay_id.source = "stamp"``): each frame's delay is measured
from its exposure stamp; the model delay follows the median of the last few at a bounded rate,
and the gains come from a schedule of gain sets each checked stable before first use
(:class:`rig.control.delay_id.GainSchedule`, :func:`rig.control.sampled.blend_check`).

Outputs besides the paper controller's: ``controller/adaptation`` blocks, one sample per frame
(weights, delay estimate, model delay, core gain). In telemetry, ``ff`` is the blended
correction w1 c1 + w2 c2 and ``rhat``/``vhat`` the Kalman prediction.
"""

from __future__ import annotations

import math
from collections import deque

from rig.control import blend as bl
from rig.control.blend import BlendDesign, WeightFit, complementary_lowpass
from rig.control.gains import Gains
from rig.control.delay_id import GainSchedule, StampDelayEstimator, follow
from rig.control.lti import FloatStepper
from rig.core import messages as m
from rig.core.config import BenchConfig, ControllerConfig, LogConfig, TrialConfig
from rig.core.node import Out
from rig.core.topics import ADAPTATION
from rig.nodes.controller import AXES, Controller

_BRANCHES = 3      # virtual models of the inputs cp r, c1, c2


class BlendController(Controller):
    """The ``blend`` kind (both axes). Inputs: boresight errors. Outputs: velocity commands."""

    # Its law keeps state of its own that Controller.span_state does not capture: in-process it
    # steps tick by tick, never ahead over a lifted span (rig.runners.scheduler).
    span_state = None

    def __init__(self, cfg: ControllerConfig, bench: BenchConfig, log: LogConfig, gains: Gains | None = None,
                 source: str = "controller", trial: TrialConfig | None = None) -> None:
        super().__init__(cfg, bench, log, gains, source)
        from rig.control import sampled

        # The analysis builds loops from a whole trial config; the node knows its own sections.
        self._trial = trial if trial is not None else TrialConfig(controller=cfg, bench=bench)
        self._sampled = sampled
        self.frame_T = 1.0 / bench.frame_rate_hz
        bc = cfg.blend
        self.adapt = bc.adapt

        # Delay identification and the schedule of gain sets it moves through.
        did = cfg.delay_id
        self.identify = did.source == "stamp"
        self.tau_m_s = cfg.tau_m_s
        self.tau_hat_s = cfg.tau_m_s
        lo, hi = did.range_s if did.range_s is not None else (cfg.tau_m_s * (1 - cfg.delay_uncertainty),
                                                               cfg.tau_m_s * (1 + cfg.delay_uncertainty))
        self.tau_lo, self.tau_hi = max(lo, self.dt), hi
        self.estimator = StampDelayEstimator(did.frames)
        self.schedule: GainSchedule | None = None
        self.cell: int | None = None
        self.design: BlendDesign = sampled.blend_design(self._trial)
        if self.identify:
            self.schedule = sampled.blend_schedule(self._trial, self.tau_lo, self.tau_hi)
            self.cell = self.schedule.index(self.tau_m_s)
            entry = self.schedule.entry(self.cell)
            if entry.gains is None:
                raise ValueError(f"blend: no stable gain set for the model delay {cfg.tau_m_s * 1e3:g} ms")
            self.design = entry.gains
        self.cp = self.design.cp
        self.wf = [[FloatStepper(complementary_lowpass(self.design.corner_hz, self.design.poles, self.dt))
                    for _ in range(2)] for _ in range(AXES)]
        lam = math.exp(-self.frame_T / bc.adapt_s)
        alpha = 1.0 - math.exp(-self.frame_T / bc.smooth_s)
        self.fit = [WeightFit(self.design, lam, bc.ridge, alpha) for _ in range(AXES)]
        self.w = [tuple(f.w) for f in self.fit] if bc.adapt else [tuple(bc.weights)] * AXES

        # Histories long enough for the longest model delay the node may use.
        longest = max(self.tau_hi, cfg.tau_m_s) if self.identify else cfg.tau_m_s
        depth = max(self.hist[0].maxlen, int(longest / self.dt) + 3)
        self.hist = [deque([0.0] * depth, maxlen=depth) for _ in range(AXES)]
        self.virt = [[0.0] * _BRANCHES for _ in range(AXES)]
        self.vhist = [[deque([0.0] * depth, maxlen=depth) for _ in range(_BRANCHES)] for _ in range(AXES)]
        self.acc = [[0.0] * _BRANCHES for _ in range(AXES)]       # sums of delayed virtual outputs this frame
        self.first = [[0.0] * _BRANCHES for _ in range(AXES)]     # ... and the first of them (trapezoid)
        self.acc_n = [0] * AXES
        self.r_frames = [deque(maxlen=4) for _ in range(AXES)]    # r at the last four frames
        self.seg = [deque(maxlen=2) for _ in range(AXES)]         # the virtual averages of the last two frames
        self.last_seq: int | None = None
        self.adaptation = m.BlockBuilder(m.AdaptationBlock, source, round(self.frame_T * 1e9),
                                         max(1, round(1.0 / self.frame_T)))

    # -- schedule -------------------------------------------------------------------------
    def _use(self, entry, outs: list[Out], t_ns: int) -> None:
        d = entry.gains
        self.design = d
        self.cp = d.cp
        for axis in self.wf:
            for st in axis:
                _retune(st, complementary_lowpass(d.corner_hz, d.poles, self.dt))
        for f in self.fit:
            f.set_box(d)
        if entry.backed_off:
            self.faults.report(outs, t_ns, "gains_backed_off", f"model delay {entry.tau_s * 1e3:.1f} ms: gains "
                               f"lowered {entry.backed_off}x to keep every weighting stable", m.Severity.INFO)

    def _identify(self, t_ns: int, msg, outs: list[Out]) -> None:
        """Update the delay estimate from this frame's stamp; move the model delay and gains."""
        est = self.estimator.add(t_ns - msg.header.stamp_ns) * 1e-9
        self.tau_hat_s = est
        target = min(max(est, self.tau_lo), self.tau_hi)
        if target != est:
            self.faults.report(outs, t_ns, "delay_outside_schedule", f"delay estimate {est * 1e3:.1f} ms outside "
                               f"{self.tau_lo * 1e3:.1f}..{self.tau_hi * 1e3:.1f} ms")
        sched = self.schedule
        want = sched.index(target)
        reach = sched.usable_range(self.cell, want)
        if reach != want:        # a cell on the way has no stable gain set: stop at the last good one
            lo_edge, hi_edge = sched.cell(reach)
            target = min(max(target, lo_edge), hi_edge)
            self.faults.report(outs, t_ns, "delay_schedule_unstable", f"no stable gain set for a model delay of "
                               f"{sched.centre(reach + (1 if want > reach else -1)) * 1e3:.1f} ms")
        tau_m = follow(self.tau_m_s, target, self.cfg.delay_id.max_rate * self.frame_T)
        i = sched.index(tau_m)
        if i != self.cell:
            self.cell = i
            self._use(sched.entry(i), outs, t_ns)
        self.tau_m_s = tau_m
        self.delay_ns = round(tau_m * 1e9)
        self.taps = self.taps.of_ns(self.delay_ns, self.period_ns)

    # -- frames ---------------------------------------------------------------------------
    def _accept(self, t_ns: int, msg, outs: list[Out]) -> None:
        before = (self.last_frame_ns, self.last_stamp_ns)
        super()._accept(t_ns, msg, outs)
        if (self.last_frame_ns, self.last_stamp_ns) == before:
            return                                   # rejected: nothing learnt from this frame
        contiguous = self.last_seq is not None and msg.frame_seq == self.last_seq + 1
        self.last_seq = msg.frame_seq
        for a in range(AXES):
            r = self.e_held[a] + self._delayed(a)
            now = [self._vdelayed(a, i) for i in range(_BRANCHES)]
            n = max(self.acc_n[a], 1)
            self.seg[a].appendleft([(s + 0.5 * (y1 - y0)) / n for s, y0, y1 in zip(self.acc[a], self.first[a], now)])
            self.acc[a] = [0.0] * _BRANCHES
            self.acc_n[a] = 0
            if not contiguous:
                self.r_frames[a].clear()
            self.r_frames[a].appendleft(r)
            if self.adapt and len(self.r_frames[a]) == 4 and len(self.seg[a]) == 2 and not self.saturated:
                rk = self.r_frames[a]                 # newest first: r_{k+1}, r_k, r_{k-1}, r_{k-2}
                target = bl.frame_average((rk[3], rk[2], rk[1], rk[0]))   # over [t_{k-1}, t_k]
                s0, s1, s2 = self.seg[a][1]           # the virtual averages over the same interval
                self.w[a] = self.fit[a].update(target - s0, s1, s2)
        if self.identify:
            self._identify(t_ns, msg, outs)
        block = self.adaptation.add(t_ns, self.w[0][0], self.w[1][0], self.w[0][1], self.w[1][1],
                                    self.tau_hat_s, self.tau_m_s, self.cp)
        if block is not None:
            outs.append(Out(ADAPTATION.name, block))

    def _reacquire(self) -> None:
        """Tracking again after a loss: besides the paper controller's fresh start, the virtual
        models restart from the model's (flattened) state and the weight fit starts over."""
        super()._reacquire()
        for a in range(AXES):
            self.virt[a] = [self.ym[a], 0.0, 0.0]
            self.vhist[a][0] = deque(self.hist[a], maxlen=self.hist[a].maxlen)
            for i in (1, 2):
                self.vhist[a][i] = deque([0.0] * self.hist[a].maxlen, maxlen=self.hist[a].maxlen)
            for st in self.wf[a]:
                st.reset()
            self.fit[a].reset()
            self.r_frames[a].clear()
            self.seg[a].clear()
            self.acc[a] = [0.0] * _BRANCHES
            self.acc_n[a] = 0
            if self.adapt:
                self.w[a] = tuple(self.fit[a].w)

    def _vdelayed(self, a: int, i: int) -> float:
        h, tp = self.vhist[a][i], self.taps
        return tp.w0 * h[tp.q] + (tp.w1 * h[tp.q + 1] if tp.w1 else 0.0)

    # -- control law ----------------------------------------------------------------------
    def _law(self, a: int, t_ns: int, e: float, r: float, ym: float) -> tuple[float, float, float, float]:
        # the virtual models' values at t - tau_m, averaged over the frame (as ymd for y_m)
        acc, first = self.acc[a], self.first[a]
        for i in range(_BRANCHES):
            y = self._vdelayed(a, i)
            if self.acc_n[a] == 0:
                first[i] = y
            acc[i] += y
        self.acc_n[a] += 1
        kf = self.kalman[a]
        if kf.initialised:
            rhat, vhat = kf.position_at(t_ns), kf.velocity_at(t_ns)
        else:
            rhat, vhat = r, 0.0
        cp = self.cp
        wf = self.wf[a]
        c1 = wf[0].step(cp * (rhat - r))
        c2 = wf[1].step(vhat)
        w1, w2 = self.w[a]
        corr = w1 * c1 + w2 * c2
        # The virtual models integrate exactly as the Smith model does (y_m += u dt).
        v, dt = self.virt[a], self.dt
        v[0] += dt * (cp * r - cp * v[0])
        v[1] += dt * (c1 - cp * v[1])
        v[2] += dt * (c2 - cp * v[2])
        vh = self.vhist[a]
        vh[0].appendleft(v[0])
        vh[1].appendleft(v[1])
        vh[2].appendleft(v[2])
        return cp * (r - ym) + corr, rhat, vhat, corr

    def finish(self, t_ns: int) -> list[Out]:
        outs = super().finish(t_ns)
        block = self.adaptation.flush()
        return ([Out(ADAPTATION.name, block)] if block is not None else []) + outs


def _retune(stepper: FloatStepper, ss) -> None:
    """New coefficients for a stepper, its state kept (W's states are filtered signals)."""
    fresh = FloatStepper(ss)
    stepper._adv, stepper._out = fresh._adv, fresh._out
