"""The servo node: velocity loop C_v on the gyro rate, with the safety rules of the servo service.

Per tick: take the newest velocity command (rejecting NaN/inf with a counted fault), ramp it to
zero if it is older than ``cmd_timeout_frames`` frames, compute the drive C_v(v_cmd - rate) and
clamp it to ``drive_limit``. The drive is applied by the motor driver until the next tick.
The gyro and drive streams are published as blocks for the log.
"""

from __future__ import annotations

from rig.control.lti import FloatStepper
from rig.control.models import VelocityLoopDesign, design_velocity_loop
from rig.core import messages as m
from rig.core.config import LogConfig, ServoConfig
from rig.core.faults import FaultCounter
from rig.core.node import Out
from rig.core.topics import ESTOP, GYRO, LINK_DRIVE, LINK_GYRO, MOTOR, VELOCITY_CMD

_GYRO, _VCMD, _DRIVE, _ESTOP = LINK_GYRO.name, VELOCITY_CMD.name, LINK_DRIVE.name, ESTOP.name


class Servo:
    name = "servo"
    subscriptions = (LINK_GYRO.name, VELOCITY_CMD.name, ESTOP.name)

    def __init__(self, cfg: ServoConfig, frame_rate_hz: float, log: LogConfig, design: VelocityLoopDesign | None = None,
                 source: str = "servo") -> None:
        """``design``: C_v of the rig's design (rig.nodes.design); designed from ``cfg`` when not given."""
        self.cfg = cfg
        self.design: VelocityLoopDesign = design or design_velocity_loop(cfg.rate_hz, cfg.crossover_hz)
        self.cv = [FloatStepper(self.design.controller) for _ in range(2)]
        self.period_ns = round(1e9 / cfg.rate_hz)
        self.timeout_ns = round(cfg.cmd_timeout_frames / frame_rate_hz * 1e9)
        self.ramp_per_tick = self.period_ns * 1e-9 / cfg.ramp_s
        self.source = source
        self.vcmd = [0.0, 0.0]
        self.cmd_ns: int | None = None
        self.ramp = 1.0                  # scale on the command: 1 live, ramps to 0 on timeout
        self.rate = (0.0, 0.0)
        self.faults = FaultCounter(source)
        self.timed_out = False
        self.clamped = False
        self.estopped = False
        # The mirror angle as the servo knows it: the gyro rate integrated (a soft limit; the gyro's
        # bias makes it drift slowly, which errs on the safe side of a limit that only blocks).
        self.angle = [0.0, 0.0]
        self.limited = False
        self.last_gyro_ns: int | None = None
        self.last_cycle_ns: int | None = None
        self.gyro_lost = False
        # Short gyro gaps (a busy bus, a stalled process) hold the drive; only a real loss of the sensor
        # (50 ms: many cycles) drops it to zero, the motor's safe state.
        self.gyro_timeout_ns = 50_000_000
        block = max(1, round(log.block_s * cfg.rate_hz))
        self.gyro_block = m.BlockBuilder(m.GyroRateBlock, source, self.period_ns, block)
        self.motor_block = m.BlockBuilder(m.MotorCommandBlock, source, self.period_ns, block)

    def _take_command(self, t_ns: int, msgs: list, outs: list[Out]) -> None:
        for msg in msgs:
            if not m.all_finite(msg.vx, msg.vy):
                self.faults.report(outs, t_ns, "velocity_cmd_not_finite", f"rejected vx={msg.vx} vy={msg.vy}",
                                       m.Severity.ERROR)
                continue
            self.vcmd = [msg.vx, msg.vy]
            self.cmd_ns = t_ns
            if self.timed_out:
                self.timed_out = False
            self.ramp = 1.0

    def step(self, t_ns: int, inbox: dict[str, list]) -> list[Out]:
        outs: list[Out] = []
        for ev in inbox.get(_ESTOP, ()):
            if ev.text == "stop" and not self.estopped:
                self.estopped = True
                self.faults.report(outs, t_ns, "estop", f"e-stop from {ev.header.source}: latched", m.Severity.FATAL)
            elif ev.text == "reset" and self.estopped:
                self.estopped = False
                self.cmd_ns = None          # a command is needed again before anything moves
                self.vcmd = [0.0, 0.0]
                for cv in self.cv:
                    cv.reset()
        cmds = inbox[_VCMD]
        if cmds and not self.estopped:
            self._take_command(t_ns, cmds, outs)
        if self.estopped:
            self.vcmd = [0.0, 0.0]
        gyro = inbox[_GYRO]
        if gyro:
            self.last_gyro_ns = t_ns
        elif self.last_gyro_ns is not None and t_ns - self.last_gyro_ns > self.gyro_timeout_ns:
            # No rate measurement: the loop is open. Drive zero rather than the last value.
            if not self.gyro_lost:
                self.gyro_lost = True
                self.faults.report(outs, t_ns, "gyro_timeout", "no gyro frame: drive set to zero", m.Severity.ERROR)
            outs.append(Out(_DRIVE, (0.0, 0.0)))
            return outs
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
        return outs

    def _cycle(self, t_ns: int, outs: list[Out]) -> None:
        if self.cmd_ns is not None and t_ns - self.cmd_ns > self.timeout_ns:
            if not self.timed_out:
                self.timed_out = True
                self.faults.report(outs, t_ns, "velocity_cmd_timeout", "no fresh velocity command: ramping to zero")
            self.ramp = max(0.0, self.ramp - self.ramp_per_tick)
        cfg = self.cfg
        lim = cfg.drive_limit
        ramp = self.ramp
        rx, ry = self.rate
        dt = self.period_ns * 1e-9
        self.angle[0] += rx * dt
        self.angle[1] += ry * dt
        vx = self.vcmd[0] * ramp
        vy = self.vcmd[1] * ramp
        vx, vy, limited = self._limit(vx, vy)
        if limited and not self.limited:
            self.faults.report(outs, t_ns, "motion_limited", f"velocity command limited (rate {cfg.rate_limit:g} rad/s, "
                                   f"angle {cfg.angle_limit:g} rad; angle now {self.angle[0]:.4f}, {self.angle[1]:.4f})")
        self.limited = limited
        cvx, cvy = self.cv
        if self.estopped:    # latched: no drive at all, the loop state is frozen until reset
            dx = dy = 0.0
        else:
            dx = cvx.step(vx - rx)
            dy = cvy.step(vy - ry)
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
        outs.append(Out(_DRIVE, (dx, dy)))
        g = self.gyro_block.add(t_ns, rx, ry)
        if g is not None:
            outs.append(Out(GYRO.name, g))
        mo = self.motor_block.add(t_ns, dx, dy, vx, vy)
        if mo is not None:
            outs.append(Out(MOTOR.name, mo))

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
