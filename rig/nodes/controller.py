"""The DCCC controller family as one pure node: dual loop (1), SP (2), SP+TP, SP+VFF, DCCC (4).

Per control tick (rate independent of the camera's; the CCD error is held between frames):

* y_m   = (1/s) u, the Smith-predictor model, integrated exactly for the held command;
* ymd   = y_m(t - tau_m), interpolated linearly in the tick history: y_m is piecewise linear
          for a held u, so a fractional delay is exact, not rounded to ticks;
* r     = e_held + ymd, the reconstructed past trajectory of eq. (3);
* Kalman Q (see :mod:`rig.kalman`) updated with r at each frame, at the estimated exposure time
  t_arrival - tau_m, and predicted to the present at every tick;
* u     = C_p (ref - y_m) + F(vel), where

  ========  ===============  ================================
  kind      ref              vel (fed forward through F)
  ========  ===============  ================================
  dual      (u = C_p e_held, no model)
  sp        r                -
  sp_tp     Q r (predicted)  -
  sp_vff    r                Kalman velocity at the frame time
  dccc      Q r (predicted)  Kalman velocity predicted to now
  ========  ===============  ================================

Safety: a frame older than ``max_frame_age_s`` (now - its exposure stamp) or stamped more than
``max_frame_lead_s`` ahead of now is rejected (counted), never acted on. With no usable frame for
``frame_timeout_frames`` frame periods the target is lost: the command ramps to zero over
``lost_ramp_s`` and is marked LOST (the servo holds the mirror, then cuts the drive); the next
usable frame re-acquires: the Kalman predictor, the feedforward filter and the Smith predictor's
model history start afresh from it, instead of adding model motion from before the loss.
When the servo announces its drive CUT (``servo/state``: the loop is open, the mirror does not
follow the model), the controller drops its state the same way, commands zero and ignores frames
until the servo drives again; then the next usable frame re-acquires. Without this, a controller
that kept integrating an open loop would hand the servo a wound-up command when it resumed.

This is the structure whose ETF is eq. (4) (with Q = 1 it reduces to SP, eq. 2), derived in the
README. Derivation note: (4) follows from u = (C_p + F s) Q r - C_p y_m; the "F s Q r" term is
the velocity of the predicted trajectory, which the filter supplies directly as its state.
"""

from __future__ import annotations

from collections import deque

from rig.control.blocks import DelayTaps, feedforward_filter
from rig.control.gains import Gains, gains_of
from rig.control.kalman import TrajectoryPredictor
from rig.control.lti import FloatStepper
from rig.core import messages as m
from rig.core.config import BenchConfig, ControllerConfig, LogConfig, frame_bounds
from rig.core.faults import FaultCounter
from rig.core.node import Out
from rig.core.topics import BORESIGHT, SERVO_STATE, TELEMETRY, VELOCITY_CMD

AXES = 2


class Controller:
    """The controller node (both axes). Inputs: boresight errors. Outputs: velocity commands."""

    name = "controller"
    subscriptions = (BORESIGHT.name, SERVO_STATE.name)

    def __init__(self, cfg: ControllerConfig, bench: BenchConfig, log: LogConfig, gains: Gains | None = None,
                 source: str = "controller") -> None:
        """``gains``: the rig's design (rig.nodes.design); resolved from ``cfg`` when not given."""
        self.cfg = cfg
        self.gains: Gains = gains if gains is not None else gains_of(cfg, bench.frame_rate_hz)
        self.source = source
        self.period_ns = round(1e9 / cfg.rate_hz)
        self.dt = self.period_ns * 1e-9
        self.tau_m_ns = round(cfg.tau_m_s * 1e9)
        self.taps = DelayTaps.of(cfg.tau_m_s, self.dt)
        self.kind = cfg.kind
        self.every_tick = cfg.kalman.propagate == "tick"
        frame_T = 1.0 / bench.frame_rate_hz
        self.kalman = [TrajectoryPredictor(cfg.kalman, frame_T) for _ in range(AXES)]
        self.ff = ([FloatStepper(feedforward_filter(self.gains.ff_T_s, self.dt)) for _ in range(AXES)]
                   if cfg.uses_feedforward else None)
        self.by_stamp = cfg.delay_source == "stamp"
        self.delay_ns = self.tau_m_ns          # the delay in use: tau_m, or the last frame's measured one
        self.max_delay_ns = round(cfg.max_delay_s * 1e9)
        depth = self.taps.q + 2
        if self.by_stamp:
            depth = max(depth, self.max_delay_ns // self.period_ns + 2)
        self.ym = [0.0] * AXES
        self.hist = [deque([0.0] * depth, maxlen=depth) for _ in range(AXES)]  # hist[0] = y_m now
        self.e_held = [0.0] * AXES
        self.frame_seq = 0
        self.frame_available_ns = 0
        self.have_frame = False
        self.last_frame_ns = 0
        self.last_stamp_ns = -1
        self.stale = False                     # the target is lost (no usable frame within the timeout)
        timeout_frames, max_age = frame_bounds(cfg, bench)
        self.stale_ns = round(timeout_frames / bench.frame_rate_hz * 1e9)
        self.max_age_ns = round(max_age * 1e9)
        self.max_lead_ns = round(cfg.max_frame_lead_s * 1e9)
        self.lost_ramp_ns = max(1, round(cfg.lost_ramp_s * 1e9))
        self.lost_ns = 0                       # when the target was lost
        self.u_at_loss = [0.0] * AXES          # the command then, ramped to zero from there
        self.u_last = [0.0] * AXES
        self.servo_cut = False                 # the servo announced its drive cut: the loop is open
        self.seq = 0
        self.faults = FaultCounter(source)
        self.saturated = False
        block = max(1, round(log.block_s * cfg.rate_hz))
        self.telemetry = m.BlockBuilder(m.ControllerTelemetryBlock, source, self.period_ns, block)

    def _delayed(self, axis: int) -> float:
        h, tp = self.hist[axis], self.taps
        return tp.w0 * h[tp.q] + (tp.w1 * h[tp.q + 1] if tp.w1 else 0.0)

    def _accept(self, t_ns: int, msg, outs: list[Out]) -> None:
        if self.servo_cut:
            return      # the loop is open: a frame says nothing about what the command did
        age = t_ns - msg.header.stamp_ns
        if age > self.max_age_ns:
            self.faults.report(outs, t_ns, "frame_too_old", f"frame {msg.frame_seq} is {age / 1e6:.1f} ms old "
                               f"(bound {self.max_age_ns / 1e6:g} ms): rejected")
            return
        if -age > self.max_lead_ns:
            self.faults.report(outs, t_ns, "frame_from_future", f"frame {msg.frame_seq} is stamped {-age / 1e6:.1f} ms "
                               "ahead of now: rejected", m.Severity.ERROR)
            return
        if self.have_frame and msg.header.stamp_ns <= self.last_stamp_ns:
            self.faults.report(outs, t_ns, "frame_out_of_order", f"frame {msg.frame_seq} is not newer than the last one")
            return
        if msg.status != m.SpotStatus.OK:
            try:
                what = m.SpotStatus(msg.status).name
            except ValueError:
                what = f"status {msg.status}"
            self.faults.report(outs, t_ns, "target_lost", f"frame {msg.frame_seq}: {what}")
            return
        if not m.all_finite(msg.ex, msg.ey):
            self.faults.report(outs, t_ns, "boresight_not_finite", f"frame {msg.frame_seq}: ex={msg.ex} ey={msg.ey}",
                                   m.Severity.ERROR)
            return
        if self.by_stamp:
            # The frame says when it was exposed: that is the measurement time, and the model output
            # to add is the one of that instant, however late the frame came.
            d = t_ns - msg.header.stamp_ns
            if d < 0 or d > self.max_delay_ns:
                self.faults.report(outs, t_ns, "frame_delay_out_of_range", f"frame {msg.frame_seq}: delay {d / 1e6:.1f} ms",
                                       m.Severity.WARNING)
                d = min(max(d, 0), self.max_delay_ns)
            self.delay_ns = d
            self.taps = DelayTaps.of_ns(d, self.period_ns)
        t_meas = t_ns - self.delay_ns
        if self.stale:
            self._reacquire()
        for a, e in enumerate((msg.ex, msg.ey)):
            self.e_held[a] = e
            if self.cfg.uses_prediction or self.cfg.uses_feedforward:
                self.kalman[a].update(e + self._delayed(a), t_meas)
        self.frame_seq = msg.frame_seq
        self.frame_available_ns = msg.available_ns
        self.have_frame = True
        self.last_frame_ns = t_ns
        self.last_stamp_ns = msg.header.stamp_ns
        if self.stale:
            self.stale = False
            self.faults.report(outs, t_ns, "frames_resumed", f"frame {msg.frame_seq}: tracking again", m.Severity.INFO)

    def _servo_state(self, t_ns: int, st, outs: list[Out]) -> None:
        if st.state == m.DriveState.CUT:
            if not self.servo_cut:
                self.faults.report(outs, t_ns, "servo_cut", f"the servo cut its drive ({st.reason}): command zero, "
                                   "re-acquiring once it drives again", m.Severity.WARNING)
            self.servo_cut = True
            if self.have_frame or self.stale:
                self.stale = True
                self.lost_ns = t_ns - self.lost_ramp_ns    # zero at once: the servo does not follow anyway
                self.e_held = [0.0] * AXES
        else:
            # Driving again, or on standby waiting for a tracking command (which only a re-acquired
            # controller sends): stale until the next usable frame, which re-acquires.
            self.servo_cut = False

    def _reacquire(self) -> None:
        """After a loss, the next frame starts everything afresh: the predictor, the feedforward
        and the model history (flat at the model's present value, so r = e + y_m adds no model
        motion from before the loss)."""
        for kf in self.kalman:
            kf.initialised = False
        if self.ff is not None:
            for st in self.ff:
                st.reset()
        for a in range(AXES):
            h = self.hist[a]
            self.hist[a] = deque([self.ym[a]] * h.maxlen, maxlen=h.maxlen)

    def _law(self, a: int, t_ns: int, e: float, r: float, ym: float) -> tuple[float, float, float, float]:
        """One axis' command for this tick while tracking: (u, rhat, vhat, ff) before the velocity
        clamp (a subclass, rig.nodes.blend, brings its own law; the target-lost ramp is the step's)."""
        kind = self.kind
        rhat = r
        vhat = ff = 0.0
        if kind == "dual":
            return self.gains.cp * e, rhat, vhat, ff
        kf = self.kalman[a]
        t_pred = t_ns if self.every_tick or not kf.initialised else kf.t_meas_ns + self.delay_ns
        if kind in ("sp_tp", "dccc") and kf.initialised:
            rhat = kf.position_at(t_pred)
        u = self.gains.cp * (rhat - ym)
        if self.ff is not None:
            if kf.initialised:
                vhat = kf.velocity_at(t_pred) if kind == "dccc" else kf.velocity
            ff = self.ff[a].step(vhat)
            u += ff
        return u, rhat, vhat, ff

    def step(self, t_ns: int, inbox: dict[str, list]) -> list[Out]:
        outs: list[Out] = []
        for st in inbox.get(SERVO_STATE.name, ()):
            self._servo_state(t_ns, st, outs)
        for msg in inbox[BORESIGHT.name]:
            self._accept(t_ns, msg, outs)
        if self.have_frame and not self.stale and t_ns - self.last_frame_ns > self.stale_ns:
            # Target lost (or the camera stopped): a held error would be integrated without end.
            # Stop correcting: e = 0, no prediction, no feedforward; the command ramps to zero.
            self.stale = True
            self.lost_ns = t_ns
            self.u_at_loss = list(self.u_last)
            self.e_held = [0.0] * AXES
            self.faults.report(outs, t_ns, "frames_stale", f"no usable frame for {self.stale_ns / 1e6:.0f} ms: "
                               f"target lost, command to zero in {self.lost_ramp_ns / 1e6:g} ms", m.Severity.ERROR)
        stale = self.stale
        lost_scale = max(0.0, 1.0 - (t_ns - self.lost_ns) / self.lost_ramp_ns) if stale else 0.0
        limit = self.cfg.velocity_limit
        law = self._law
        sample: list[tuple[float, ...]] = []
        u_out = [0.0] * AXES
        clipped = False
        for a in range(AXES):
            e = self.e_held[a]
            ymd = self._delayed(a)
            r = e + ymd
            ym = self.ym[a]
            if stale:
                # Target lost: ramp the last command to zero (the servo holds the mirror, then cuts).
                u, rhat, vhat, ff = self.u_at_loss[a] * lost_scale, r, 0.0, 0.0
            else:
                u, rhat, vhat, ff = law(a, t_ns, e, r, ym)
            if u > limit or u < -limit:
                u = limit if u > 0 else -limit
                clipped = True
            u_out[a] = u
            self.u_last[a] = u
            # Model 1/s with the held command: exact integration over the tick.
            self.ym[a] = ym + u * self.dt
            self.hist[a].appendleft(self.ym[a])
            sample.append((u, ym, ymd, e, r, rhat, vhat, ff))
        if clipped and not self.saturated:
            self.faults.report(outs, t_ns, "velocity_limited", f"velocity command clamped to +-{limit:g} rad/s")
        self.saturated = clipped
        cmd = m.VelocityCommand(vx=u_out[0], vy=u_out[1], frame_seq=self.frame_seq,
                                frame_available_ns=self.frame_available_ns)
        h = cmd.header            # (filled in place: half the cost of building a Header to copy in)
        h.stamp_ns, h.seq, h.source = t_ns, self.seq, self.source
        if stale:
            cmd.state = m.CommandState.LOST
        self.seq += 1
        outs.append(Out(VELOCITY_CMD.name, cmd))
        # Telemetry signals are interleaved per axis in TELEMETRY_SIGNALS order (x, y pairs).
        block = self.telemetry.add(t_ns, *_interleave(*sample))
        if block is not None:
            outs.append(Out(TELEMETRY.name, block))
        return outs

    def span_state(self) -> tuple:
        """What a step with an empty inbox changes, to put back with :meth:`restore_span_state`: the
        in-process scheduler steps the controller ahead over a span of the velocity loop, and
        undoes those steps when the span is not taken (rig.runners.scheduler). With no frame and no
        servo state, a step changes only these: the model, its history, the feedforward filter's
        state, the loss of the target (its ramp), the command's sequence, the telemetry block and
        the fault counts; the Kalman predictor is only read."""
        tel, faults = self.telemetry, self.faults
        return (self.stale, self.lost_ns, list(self.u_at_loss), list(self.e_held), list(self.u_last), list(self.ym),
                [deque(h, maxlen=h.maxlen) for h in self.hist],
                None if self.ff is None else [f.x for f in self.ff], self.saturated, self.seq,
                list(tel._rows), tel._t0, tel.seq, faults.counts.copy(), faults._seq)

    def restore_span_state(self, state: tuple) -> None:
        (self.stale, self.lost_ns, self.u_at_loss, self.e_held, self.u_last, self.ym, self.hist, ff, self.saturated,
         self.seq, rows, t0, tel_seq, counts, fault_seq) = state
        if ff is not None:
            for f, x in zip(self.ff, ff):
                f.x = x
        self.telemetry._rows, self.telemetry._t0, self.telemetry.seq = rows, t0, tel_seq
        self.faults.counts, self.faults._seq = counts, fault_seq

    def finish(self, t_ns: int) -> list[Out]:
        outs = []
        block = self.telemetry.flush()
        if block is not None:
            outs.append(Out(TELEMETRY.name, block))
        return outs + self.faults.summary(t_ns)


def _interleave(x: tuple[float, ...], y: tuple[float, ...]) -> tuple[float, ...]:
    """The two axes' eight signals (x0..x7, y0..y7) as TELEMETRY_SIGNALS orders them: x0, y0, x1, y1, ..."""
    return x[0], y[0], x[1], y[1], x[2], y[2], x[3], y[3], x[4], y[4], x[5], y[5], x[6], y[6], x[7], y[7]
