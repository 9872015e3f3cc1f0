"""The servo node: velocity loop C_v on the gyro rate, with the safety rules of the servo service.

Per tick: take the newest velocity command (rejecting NaN/inf, and commands stamped before the
servo's first step: a (re)started servo never acts on a command issued before it joined), ramp it
to zero if it is older than ``cmd_timeout_frames`` frames, compute the drive C_v(v_cmd - rate) and
clamp it to ``drive_limit``. The drive is applied by the motor driver until the next tick. The gyro
and drive streams are published as blocks for the log.

The drive itself is cut (zero frames, C_v reset) when

* the commands stopped (timeout ramp done) or say the target is lost (CommandState.LOST), and the
  mirror has been held still for ``hold_s`` since: re-armed by a fresh tracking command;
* no gyro sample came for ``gyro_timeout_s`` (the loop is open): re-armed when the gyro returns;
* the gyro disagrees with the rate the servo's own drive should produce (a model observer,
  rig.control.models.RateObserver: a stuck or biased gyro, a drive that does not reach the
  coils) by more than ``rate_residual_limit``: re-armed once they agree again;
* the motor driver reports a trip (``link/motor_status``, in-process): re-armed when it follows again;
* the e-stop is latched.

The servo resets C_v before it drives again. During a cut it sends zero-drive frames, which re-arm a
motor driver that tripped its watchdog (rig.nodes.motor); after a gap in its own cycles (a frozen
process), and on its start when it cannot hear the motor driver's state (a service: it may be a
restart after the driver tripped), its first cycle sends only a zero-drive frame for the same
reason, and it drives from the next. It announces each change of its
drive on ``servo/state`` (none in a healthy loop): the controller treats a CUT as an open loop and
re-acquires once the servo drives again (rig.nodes.controller).
"""

from __future__ import annotations

from rig.control.lti import FloatStepper
from rig.control.models import RateObserver, VelocityLoopDesign, design_velocity_loop
from rig.core import messages as m
from rig.core.config import LogConfig, ServoConfig
from rig.core.faults import FaultCounter
from rig.core.node import Out
from rig.core.topics import ESTOP, GYRO, LINK_DRIVE, LINK_GYRO, LINK_MOTOR, MOTOR, SERVO_STATE, VELOCITY_CMD

_GYRO, _VCMD, _DRIVE, _ESTOP, _MOTOR = LINK_GYRO.name, VELOCITY_CMD.name, LINK_DRIVE.name, ESTOP.name, LINK_MOTOR.name
_LOST = int(m.CommandState.LOST)
_DRIVING = (int(m.DriveState.DRIVING), "")     # the drive state a healthy loop announced (once)
NO_COMMAND = "no tracking command"
RESIDUAL_TAU_S = 0.003       # low-pass on the observer's innovation (gyro noise is not a fault)
RESIDUAL_CLEAR_S = 0.02      # below half the limit this long: the gyro and the model agree again
RESYNC_S = 0.05              # after a gap in the servo's own cycles the observer re-converges this long


class Servo:
    name = "servo"

    def __init__(self, cfg: ServoConfig, frame_rate_hz: float, log: LogConfig, design: VelocityLoopDesign | None = None,
                 source: str = "servo", motor_status: bool = False) -> None:
        """``design``: C_v of the rig's design (rig.nodes.design); designed from ``cfg`` when not given.
        ``motor_status``: hear the motor driver's state (``link/motor_status``; the in-process link)."""
        self.cfg = cfg
        self.subscriptions: tuple[str, ...] = (LINK_GYRO.name, VELOCITY_CMD.name, ESTOP.name) + (
            (_MOTOR,) if motor_status else ())
        self.design: VelocityLoopDesign = design or design_velocity_loop(cfg.rate_hz, cfg.crossover_hz)
        self.cv = [FloatStepper(self.design.controller) for _ in range(2)]
        self._cv_compiled = self.cv[0].compiled      # C_v's step functions (FloatStepper.step, inlined)
        self.period_ns = round(1e9 / cfg.rate_hz)
        self.timeout_ns = round(cfg.cmd_timeout_frames / frame_rate_hz * 1e9)
        self.ramp_per_tick = self.period_ns * 1e-9 / cfg.ramp_s
        self.hold_ns = round(cfg.hold_s * 1e9)
        self.source = source
        self.vcmd = [0.0, 0.0]
        self.cmd_ns: int | None = None
        self.ramp = 1.0                  # scale on the command: 1 live, ramps to 0 on timeout
        self.ramp_ticks = 0              # cycles since the timeout began
        self.rate = (0.0, 0.0)
        self.faults = FaultCounter(source)
        self.timed_out = False
        self.clamped = False
        self.estopped = False
        # The mirror angle as the servo knows it, for a soft limit: the rate observer's estimate (the
        # gyro rate integrated when the observer is off; the gyro's bias makes that drift slowly).
        self.angle = [0.0, 0.0]
        self.limited = False
        self.first_ns: int | None = None         # the servo's first step: older commands are not its own
        self.last_gyro_ns: int | None = None
        self.last_cycle_ns: int | None = None
        self.gyro_lost = False
        # Short gyro gaps (a busy bus) hold the drive; a real loss of the sensor cuts it.
        self.gyro_timeout_ns = round(cfg.gyro_timeout_s * 1e9)
        self.hold_from_ns: int | None = None     # the mirror held still since (command stopped or target lost)
        self.command_cut = False                 # held for hold_s: cut until a fresh tracking command
        self.motor_state = 0                     # the motor driver's last reported state (0: following)
        self.cut: str | None = None              # why the drive is cut now, or None
        # The next cycle sends a zero-drive frame only (re-arms a tripped motor driver): on a start
        # that cannot hear the driver, and after a gap in the servo's own cycles.
        self.hears_motor = motor_status
        self.arm_pending = not motor_status
        dt = self.period_ns * 1e-9
        self.residual_limit = cfg.rate_residual_limit
        self.observer = RateObserver.design(dt) if self.residual_limit else None
        self.obs_x = [[0.0] * 3, [0.0] * 3]
        self.residual = [0.0, 0.0]
        self.residual_alpha = min(1.0, dt / RESIDUAL_TAU_S)
        self.implausible = False
        self.agree_since: int | None = None
        self.check_from_ns = 0                   # the residual is not judged before (re-convergence)
        self.last_drive = (0.0, 0.0)
        self._announced: tuple[int, str] = _DRIVING
        self._state_seq = 0
        block = max(1, round(log.block_s * cfg.rate_hz))
        self.gyro_block = m.BlockBuilder(m.GyroRateBlock, source, self.period_ns, block)
        self.motor_block = m.BlockBuilder(m.MotorCommandBlock, source, self.period_ns, block)

    def _take_command(self, t_ns: int, msgs: list, outs: list[Out]) -> None:
        for msg in msgs:
            if not m.all_finite(msg.vx, msg.vy):
                self.faults.report(outs, t_ns, "velocity_cmd_not_finite", f"rejected vx={msg.vx} vy={msg.vy}",
                                   m.Severity.ERROR)
                continue
            if msg.header.stamp_ns < self.first_ns:
                self.faults.report(outs, t_ns, "velocity_cmd_before_start", f"rejected a command stamped "
                                   f"{(self.first_ns - msg.header.stamp_ns) / 1e6:.1f} ms before the servo started")
                continue
            self.vcmd = [msg.vx, msg.vy]
            self.cmd_ns = t_ns
            if self.timed_out:
                self.timed_out = False
            self.ramp = 1.0
            if msg.state == _LOST:
                if self.hold_from_ns is None:
                    self.hold_from_ns = t_ns
            else:
                self.hold_from_ns = None
                self.command_cut = False

    def _cut_reason(self) -> str | None:
        if self.estopped:
            return "estop"
        if self.motor_state:
            return "motor driver tripped"
        if self.implausible:
            return "gyro disagrees with the drive"
        if self.command_cut:
            return NO_COMMAND
        return None

    def _update_cut(self, t_ns: int, outs: list[Out]) -> None:
        """Enter or leave the cut state; C_v restarts from rest either way."""
        reason = self._cut_reason()
        if reason == self.cut:
            return
        if reason is not None and self.cut is None and reason != "estop":
            self.faults.report(outs, t_ns, "drive_cut", f"drive cut ({reason}): C_v reset", m.Severity.WARNING)
        elif reason is None:   # (the zero frames of the cut re-armed a driver that had tripped)
            self.faults.report(outs, t_ns, "drive_resumed", f"driving again after a cut ({self.cut})", m.Severity.INFO)
        for cv in self.cv:
            cv.reset()
        self.cut = reason

    def step(self, t_ns: int, inbox: dict[str, list]) -> list[Out]:
        outs: list[Out] = []
        if self.first_ns is None:
            self.first_ns = t_ns
        for ev in inbox.get(_ESTOP, ()):
            if ev.text == "stop" and not self.estopped:
                self.estopped = True
                self.faults.report(outs, t_ns, "estop", f"e-stop from {ev.header.source}: latched", m.Severity.FATAL)
            elif ev.text == "reset" and self.estopped:
                self.estopped = False
                self.cmd_ns = None          # a command is needed again before anything moves
                self.vcmd = [0.0, 0.0]
        status = inbox.get(_MOTOR)
        if status:
            self.motor_state = status[-1]
        cmds = inbox[_VCMD]
        if cmds and not self.estopped:
            self._take_command(t_ns, cmds, outs)
        if self.estopped:
            self.vcmd = [0.0, 0.0]
        gyro = inbox[_GYRO]
        if gyro:
            self.last_gyro_ns = t_ns
        elif self.last_gyro_ns is not None and t_ns - self.last_gyro_ns > self.gyro_timeout_ns:
            # No rate measurement: the loop is open. Cut the drive rather than hold the last value.
            if not self.gyro_lost:
                self.gyro_lost = True
                self.faults.report(outs, t_ns, "gyro_timeout", "no gyro frame: drive cut, C_v reset",
                                   m.Severity.ERROR)
                for cv in self.cv:
                    cv.reset()
            outs.append(Out(_DRIVE, (0.0, 0.0)))
            self._announce(t_ns, outs)
            return outs
        if self.last_cycle_ns is not None and gyro and t_ns - self.last_cycle_ns > self.gyro_timeout_ns:
            # No cycle for longer than the gyro may be silent (the gyro was lost, or this servo was
            # frozen): the motor driver has cut the drive meanwhile. Start again from rest.
            gap_ms = (t_ns - self.last_cycle_ns) / 1e6
            self.faults.report(outs, t_ns, "servo_resumed", f"no cycle for {gap_ms:.1f} ms: "
                               "C_v reset, re-arming the motor driver", m.Severity.WARNING)
            self._announce(t_ns, outs, f"no cycle for {gap_ms:.1f} ms")   # the loop was open meanwhile
            for cv in self.cv:
                cv.reset()
            self.arm_pending = True
            self.last_cycle_ns = None
            self.check_from_ns = t_ns + round(RESYNC_S * 1e9)
            gyro = gyro[-1:]
        self.gyro_lost = False
        if len(gyro) > 1:
            # Several gyro samples at once. A gyro faster than this loop (5 kHz physics samples at
            # a 1 kHz servo, in-process) is sampled at the loop's rate: the newest only. A burst
            # after a stall (the bus delivered the samples of several missed periods) runs one C_v
            # step per missed period, in order, so C_v keeps the sample period it was designed for.
            missed = 1 if self.last_cycle_ns is None else round((t_ns - self.last_cycle_ns) / self.period_ns)
            gyro = gyro[-max(1, min(len(gyro), missed)):]
        n = len(gyro)
        if n <= 1:
            if gyro:
                self.rate = gyro[0]
            self._cycle(t_ns, outs)
        else:
            for i, rate in enumerate(gyro):
                self.rate = rate
                self._cycle(t_ns - (n - 1 - i) * self.period_ns, outs)
        self.last_cycle_ns = t_ns
        self._announce(t_ns, outs)
        return outs

    def quiet(self, t_ns: int) -> bool:
        """Is the cycle at ``t_ns`` the usual one, given one gyro sample and nothing else (no
        command, e-stop or driver state arrived): :meth:`quiet_step` may stand in for :meth:`step`."""
        return (self.cut is None and self.first_ns is not None and self.last_cycle_ns is not None
                and t_ns - self.last_cycle_ns <= self.gyro_timeout_ns and self._announced is _DRIVING
                and not (self.gyro_lost or self.estopped or self.arm_pending or self.command_cut or self.motor_state
                         or self.implausible) and self.hold_from_ns is None
                and (self.cmd_ns is None or t_ns - self.cmd_ns <= self.timeout_ns))

    def quiet_step(self, t_ns: int, rate: tuple[float, float], outs: list[Out]) -> tuple[float, float]:
        """The usual cycle (:meth:`quiet` said so): what :meth:`step` does with the inbox
        ``{link/gyro: [rate]}``, the drive returned instead of published (the in-process scheduler's
        fused span, rig.runners.scheduler). Anything else it publishes (a fault, a block) goes to
        ``outs``, in step's order."""
        self.last_gyro_ns = t_ns
        self.rate = rate
        self._record(t_ns, *self._control(t_ns, outs), outs)
        self.last_cycle_ns = t_ns
        if self.cut is not None:             # cut in this cycle (the gyro disagreed): say so
            self._announce(t_ns, outs)
        return self.last_drive

    def _announce(self, t_ns: int, outs: list[Out], gap: str | None = None) -> None:
        """Publish the drive's state when it changed (``gap``: it was cut, unseen, for this reason)."""
        reason = gap or ("gyro lost" if self.gyro_lost else self.cut) or ""
        if not reason and self._announced is _DRIVING:
            return                          # the usual case, every cycle: driving, and said so
        state = (m.DriveState.DRIVING if not reason else
                 m.DriveState.STANDBY if reason == NO_COMMAND else m.DriveState.CUT)
        if (int(state), reason) == self._announced:
            return
        self._announced = _DRIVING if not reason else (int(state), reason)
        outs.append(Out(SERVO_STATE.name, m.ServoState(header=m.header(t_ns, self._state_seq, self.source),
                                                       state=int(state), reason=reason)))
        self._state_seq += 1

    def _cycle(self, t_ns: int, outs: list[Out]) -> None:
        dx, dy, vx, vy = self._control(t_ns, outs)
        outs.append(Out(_DRIVE, self.last_drive))
        self._record(t_ns, dx, dy, vx, vy, outs)

    def _control(self, t_ns: int, outs: list[Out]) -> tuple[float, float, float, float]:
        """One cycle of the velocity loop on ``self.rate``: the drive and the velocity command it
        followed, as limited (the faults it raises to ``outs``; the drive also in ``last_drive``)."""
        if self.cmd_ns is not None and t_ns - self.cmd_ns > self.timeout_ns:
            if not self.timed_out:
                self.timed_out = True
                self.ramp_ticks = 0
                self.faults.report(outs, t_ns, "velocity_cmd_timeout", "no fresh velocity command: ramping to zero")
            # From the tick count, not by subtracting a step each tick: that leaves ~1e-16 of the
            # command after ramp_s (1 - 15 x 1/15 > 0) and the ramp ended a period late.
            self.ramp_ticks += 1
            self.ramp = max(0.0, 1.0 - self.ramp_ticks * self.ramp_per_tick)
            if self.ramp == 0.0 and self.hold_from_ns is None:
                self.hold_from_ns = t_ns
        if self.hold_from_ns is not None and not self.command_cut and t_ns - self.hold_from_ns >= self.hold_ns:
            self.command_cut = True
        rx, ry = self.rate
        observer = self.observer
        if observer is not None:
            # Does the gyro say what the drive sent should have done? (the observer's innovation,
            # low-passed: gyro noise is no fault)
            step, res, alpha = observer.step, self.residual, self.residual_alpha
            dx, dy = self.last_drive
            r0 = res[0] = res[0] + alpha * (step(self.obs_x[0], dx, rx) - res[0])
            r1 = res[1] = res[1] + alpha * (step(self.obs_x[1], dy, ry) - res[1])
            lim = self.residual_limit
            if self.implausible or not (-lim <= r0 <= lim and -lim <= r1 <= lim):
                self._judge_rate(t_ns, r0, r1, outs)
        if self.cut is not None or self.estopped or self.motor_state or self.command_cut or self.implausible:
            self._update_cut(t_ns, outs)
        cfg = self.cfg
        lim = cfg.drive_limit
        ramp = self.ramp
        if self.observer is not None:
            # The observer's angle: the drive's effect through the model, which a stuck or biased gyro
            # cannot drag along (the gyro rate integrated drifts with the gyro's faults).
            self.angle[0] = self.obs_x[0][1]
            self.angle[1] = self.obs_x[1][1]
        else:
            dt = self.period_ns * 1e-9
            self.angle[0] += rx * dt
            self.angle[1] += ry * dt
        vx = self.vcmd[0] * ramp
        vy = self.vcmd[1] * ramp
        rl, al = cfg.rate_limit, cfg.angle_limit
        a0, a1 = self.angle
        if -rl <= vx <= rl and -rl <= vy <= rl and -al < a0 < al and -al < a1 < al:
            limited = False                     # the usual case: nothing to limit (False for NaN)
        else:
            vx, vy, limited = self._limit(vx, vy)
        if limited and not self.limited:
            self.faults.report(outs, t_ns, "motion_limited", f"velocity command limited (rate {cfg.rate_limit:g} rad/s, "
                               f"angle {cfg.angle_limit:g} rad; angle now {self.angle[0]:.4f}, {self.angle[1]:.4f})")
        self.limited = limited
        cvx, cvy = self.cv
        if self.cut is not None or self.arm_pending:   # no drive; C_v rests (reset) until the cut ends
            dx = dy = vx = vy = 0.0
            if self.cut is None:
                self.arm_pending = False                # the fault reset went out: drive from the next cycle
        else:
            adv, out = self._cv_compiled
            ex, ey = vx - rx, vy - ry
            x = cvx.x
            dx = out(x, ex)
            cvx.x = adv(x, ex)
            x = cvy.x
            dy = out(x, ey)
            cvy.x = adv(x, ey)
        clamped = False
        if dx > lim or dx < -lim:
            dx = lim if dx > 0 else -lim
            clamped = True
        if dy > lim or dy < -lim:
            dy = lim if dy > 0 else -lim
            clamped = True
        if clamped and not self.clamped:
            self.faults.report(outs, t_ns, "drive_limited", f"drive clamped to +-{lim:g}")
        self.clamped = clamped
        self.last_drive = (dx, dy)
        return dx, dy, vx, vy

    def _record(self, t_ns: int, dx: float, dy: float, vx: float, vy: float, outs: list[Out]) -> None:
        """The cycle's gyro rate and motor command into their blocks (published when full)."""
        rx, ry = self.rate
        g = self.gyro_block.add(t_ns, rx, ry)
        if g is not None:
            outs.append(Out(GYRO.name, g))
        mo = self.motor_block.add(t_ns, dx, dy, vx, vy)
        if mo is not None:
            outs.append(Out(MOTOR.name, mo))

    def _judge_rate(self, t_ns: int, r0: float, r1: float, outs: list[Out]) -> None:
        """The residual left the band or the gyro is held implausible: raise or clear that."""
        lim = self.residual_limit
        worst = max(abs(r0), abs(r1))
        if t_ns < self.check_from_ns:
            return
        if not self.implausible:
            if worst > lim:
                self.implausible = True
                self.agree_since = None
                self.faults.report(outs, t_ns, "gyro_implausible", f"gyro and drive disagree by {worst:.3f} rad/s "
                                   f"(limit {lim:g}): a stuck or biased gyro, or a drive that does not reach the motor",
                                   m.Severity.ERROR)
        elif worst < lim / 2:
            if self.agree_since is None:
                self.agree_since = t_ns
            elif t_ns - self.agree_since >= RESIDUAL_CLEAR_S * 1e9:
                self.implausible = False
        else:
            self.agree_since = None

    def _limit(self, vx: float, vy: float) -> tuple[float, float, bool]:
        """Rate limit on the command; past the angle limit, no command further outwards."""
        rl, al = self.cfg.rate_limit, self.cfg.angle_limit
        out = []
        limited = False
        for v, ang in ((vx, self.angle[0]), (vy, self.angle[1])):
            if v > rl or v < -rl:
                v = rl if v > 0 else -rl
                limited = True
            if (ang >= al and v > 0) or (ang <= -al and v < 0):
                v = 0.0
                limited = True
            out.append(v)
        return out[0], out[1], limited

    def finish(self, t_ns: int) -> list[Out]:
        outs = [Out(LINK_DRIVE.name, (0.0, 0.0))]  # motors commanded safe
        for builder, topic in ((self.gyro_block, GYRO), (self.motor_block, MOTOR)):
            b = builder.flush()
            if b is not None:
                outs.append(Out(topic.name, b))
        return outs + self.faults.summary(t_ns)
