"""The velocity loop over a span of physics ticks in one matrix product (the in-process fast path).

Between two instants where anything but the velocity loop can happen (a frame reaching the
camera, a target-mirror block, the motor driver's status frame, the end of a judge's slice), the
bench's physics and the servo's velocity loop are, tick after tick, one linear time-invariant
system per axis: the tracking mirror (ZOH), the target mirror, C_v, the servo's rate observer and
its low-passed innovation, driven by the servo's velocity command and the target-mirror setpoints.
Over n ticks its state, and every sample the log records of it, are one matrix product with the
state at the span's start and the span's inputs: the lifted map, computed once per span length
(:meth:`LoopSpan._lifted`). The in-process scheduler (rig.runners.scheduler) runs a span so, with
the controller's commands of the span stepped first (the controller hears nothing of the loop
between frames).

It stands in for the nodes' own ticks only where they would take their usual path: the samples
it computes are checked against every limit the nodes apply (the servo's drive clamp, rate and
angle limits and rate residual, the motor driver's drive limit, the limit switch, the mechanical
stops); where one would act, the span is not taken and the nodes step it one tick at a time. The
same holds for a gyro with noise, bias or quantisation (random draws a tick, a rounding), which
this map does not model: such a bench always steps tick by tick.

The arithmetic is not the nodes' own (a matrix product sums in another order), so the samples
agree with the tick-by-tick ones to the last few bits, not bit for bit: tests/test_loop_span.py
holds them to 1e-9 of the signals' range and the ETF to 0.001 dB.
"""

from __future__ import annotations

import functools
from collections import deque
from dataclasses import dataclass
from math import isfinite

import numpy as np

from rig.core import messages as m
from rig.core.config import MIRROR_STOP_RAD
from rig.core.node import Out
from rig.core.topics import GYRO, MOTOR, TELEMETRY, TRUTH, VELOCITY_CMD
from rig.nodes.controller import Controller
from rig.nodes.motor import MotorState

# The samples of each tick the map yields (one row each, per axis), in this order.
OUTPUTS = ("target", "mirror", "rate", "drive", "residual", "observed_angle", "mirror_state_angle")   # (logged first)
_TGT, _ANG, _RATE, _DRIVE, _RES, _OBS, _STOP = range(len(OUTPUTS))
_LOST = int(m.CommandState.LOST)
MIN_TICKS = 10         # a shorter span is stepped tick by tick: its products would not pay (4 ticks: 13 % slower)
CHUNK = 25             # a span is computed in chunks of at most this many ticks: the products grow
                       # with the chunk, not with the span, and there are at most CHUNK maps to keep


def unsupported(bench, servo) -> str | None:
    """Why the bench and the servo cannot run as lifted spans, or None."""
    if bench._noisy_gyro:
        return "the gyro has noise, bias or quantisation"
    if servo.observer is None:
        return "the servo has no rate observer"
    if servo.period_ns != bench.period_ns:
        return "the servo does not run at the physics rate"
    return None


def lifted(bench, servo) -> "LoopSpan | None":
    """The lifted spans of ``bench`` and ``servo``, or None where they cannot have them."""
    return None if unsupported(bench, servo) else LoopSpan(bench, servo)


@dataclass
class Span:
    """A computed span, not yet committed: ``t_ns`` its first tick, ``n`` ticks, ``y`` each axis'
    samples (len(OUTPUTS), n), ``final`` each axis' state after it, ``v`` each axis' velocity
    command at every tick, ``command`` the last one the servo took in the span as (tick index, vx,
    vy), or None, ``setpoint`` the bench's last."""

    t_ns: int
    n: int
    y: tuple[np.ndarray, np.ndarray]
    final: tuple[list[float], list[float]]
    v: tuple[list[float], list[float]]
    command: tuple[int, float, float] | None
    setpoint: tuple[float, float]


class LoopSpan:
    """The bench and the servo of one in-process trial as a lifted linear map (see the module).

    The scheduler's side of it: :meth:`bound` (how far a span may go), :meth:`command` (a message
    the controller sent the servo, as the servo takes it), :meth:`advance` (the span computed, or
    None) and :meth:`commit` (the nodes' state and outputs)."""

    command_topic = VELOCITY_CMD.name

    def __init__(self, bench, servo) -> None:
        why = unsupported(bench, servo)
        if why:
            raise ValueError(why)
        self.bench, self.servo = bench, servo
        self.base_ns = bench.period_ns
        rows = bench.output_rows
        plant_A, plant_B = bench.plant[0].coefficients
        target_A, target_B = bench.target[0].coefficients
        cv_A, cv_B = servo.cv[0].coefficients
        cv = servo.design.controller
        obs = servo.observer
        self._sizes = (len(plant_A), len(target_A), len(cv_A))
        self._one = _one_tick(plant_A, plant_B, rows["angle"], rows["rate"], target_A, target_B, rows["target"],
                              cv_A, cv_B, tuple(float(v) for v in cv.C[0]) if cv.n else (), float(cv.D[0, 0]),
                              obs.A, obs.B, obs.C, obs.L, servo.residual_alpha)
        self.S = self._one[0].shape[0]
        self._lifted = functools.lru_cache(maxsize=CHUNK)(self._lift)    # (every length up to a chunk)
        self.drive_limit = min(servo.cfg.drive_limit, bench.motor.limit)
        self._ahead: ControllerAhead | None = None

    # -- the map ------------------------------------------------------------------------
    def _lift(self, n: int) -> np.ndarray:
        """The lifted map of n ticks: rows (OUTPUTS x n, output-major, then the final state) over
        the columns [state at the start, the n ticks' velocity commands, their setpoints]."""
        F, Gv, Gs, H, Jv, Js = self._one
        S, r = self.S, len(OUTPUTS)
        Z = np.zeros((S, S + 2 * n))
        Z[:, :S] = np.eye(S)
        M = np.empty((r, n, S + 2 * n))
        for k in range(n):
            Y = H @ Z
            Y[:, S + k] += Jv
            Y[:, S + n + k] += Js
            M[:, k] = Y
            Z = F @ Z
            Z[:, S + k] += Gv
            Z[:, S + n + k] += Gs
        return np.vstack([M.reshape(r * n, -1), Z])

    def _state(self, axis: int) -> list[float]:
        b, s = self.bench, self.servo
        return (b.plant[axis].x + b.target[axis].x + s.cv[axis].x + s.obs_x[axis]
                + [s.residual[axis], s.last_drive[axis], b.target_cmd[axis]])

    # -- what the scheduler asks ---------------------------------------------------------
    def bound(self, t_ns: int, n: int, drive) -> int:
        """How many ticks from ``t_ns`` (at most ``n``) may run as one span, given the drive frame
        in the bench's inbox: 0 when the nodes are not on their usual path at ``t_ns``. The span
        ends before the motor driver's next status frame, the end of the target-mirror buffer and a
        frame whose delivery would fall inside it (rig.nodes.bench.delivery_of)."""
        b, s, base = self.bench, self.servo, self.base_ns
        if drive != s.last_drive or not (b.quiet(t_ns, drive) and s.quiet(t_ns)):
            return 0
        motor = b.motor
        if motor.state is not MotorState.FOLLOWING:
            return 0
        n = min(n, -(-(motor.status_due_ns() - t_ns) // base))
        sp = b._setpoints
        if sp is not None:
            t0, dts, xs, _ = sp
            n = min(n, -(-(t0 + len(xs) * dts - t_ns) // base))
        end = t_ns + n * base
        frame = -(-t_ns // b.frame_ns) * b.frame_ns          # the first frame instant in the span
        while frame < end:
            if b.jitter_ns or b.delivery_of(frame) < end:
                n = (frame - t_ns) // base
                break
            frame += b.frame_ns
        return n if n >= MIN_TICKS else 0

    def ahead(self, node, times: list[int]) -> list[list[Out]] | None:
        """The outputs of ``node``'s steps at ``times`` (with nothing in its inbox), computed at once
        where the node has a lifted form (the controller between frames: :class:`ControllerAhead`),
        its state left as the steps would leave it; None where it has none (the scheduler steps it)."""
        if type(node) is not Controller:
            return None
        if self._ahead is None or self._ahead.ctrl is not node:
            self._ahead = ControllerAhead(node)
        return self._ahead.ahead(times)

    def command(self, msg) -> tuple[float, float] | None:
        """``msg`` (a VelocityCommand for the servo) as the servo's usual path takes it: its
        velocities, or None where the servo would do more (reject it, or hold for a lost target)."""
        vx, vy = msg.vx, msg.vy
        if msg.state == _LOST or msg.header.stamp_ns < self.servo.first_ns or not (isfinite(vx) and isfinite(vy)):
            return None
        return vx, vy

    def advance(self, t_ns: int, n: int, commands: list[tuple[int, float, float]]) -> Span | None:
        """The span of ``n`` ticks from ``t_ns`` (:meth:`bound` allowed it), the servo taking the
        velocity command ``(vx, vy)`` at tick index k for each ``(k, vx, vy)`` of ``commands``;
        None where the nodes would leave their usual path in it. Changes no node's state."""
        b, s, base = self.bench, self.servo, self.base_ns
        cfg = s.cfg
        rl = cfg.rate_limit
        held = (0, *s.vcmd)
        segments = commands if commands and commands[0][0] == 0 else [held] + commands
        cmd_ns = s.cmd_ns           # (None: no command yet, no timeout)
        vx, vy = [], []             # each tick's command
        last = len(segments) - 1
        for i, seg in enumerate(segments):
            k, cx, cy = seg
            if seg is not held:
                cmd_ns = t_ns + k * base
            # The command held until the next: within the rate limit, and not timed out at its last tick.
            until = segments[i + 1][0] if i < last else n
            if not (-rl <= cx <= rl and -rl <= cy <= rl) or (
                    cmd_ns is not None and t_ns + (until - 1) * base - cmd_ns > s.timeout_ns):
                return None                  # (False for NaN too)
            vx += [cx] * (until - k)
            vy += [cy] * (until - k)
        # Each tick's setpoint.
        sp = b._setpoints
        if sp is None:
            sx, sy = [b.target_cmd[0]] * n, [b.target_cmd[1]] * n
        else:
            t0, dts, xs, ys = sp
            if dts == base:
                i = (t_ns - t0) // dts
                sx, sy = xs[i:i + n], ys[i:i + n]
            else:
                idx = [(t_ns + k * base - t0) // dts for k in range(n)]
                sx, sy = [xs[i] for i in idx], [ys[i] for i in idx]
        setpoint = (float(sx[-1]), float(sy[-1]))
        S, r = self.S, len(OUTPUTS)
        yx, yy = np.empty((r, n)), np.empty((r, n))
        zx, zy = self._state(0), self._state(1)
        ux, uy = np.array(vx + sx), np.array(vy + sy)     # (commands, then setpoints)
        for k0 in range(0, n, CHUNK):
            c = min(CHUNK, n - k0)
            M = self._lifted(c)
            # (one vector product per axis: faster here than one product of two columns)
            ox = M @ np.concatenate((zx, ux[k0:k0 + c], ux[n + k0:n + k0 + c]))
            oy = M @ np.concatenate((zy, uy[k0:k0 + c], uy[n + k0:n + k0 + c]))
            yx[:, k0:k0 + c] = ox[:r * c].reshape(r, c)
            yy[:, k0:k0 + c] = oy[:r * c].reshape(r, c)
            zx, zy = ox[r * c:], oy[r * c:]
        peak = np.maximum(np.abs(yx).max(axis=1), np.abs(yy).max(axis=1)).tolist()
        # Every limit the nodes apply, on the span's samples (each comparison False for NaN):
        if not (peak[_DRIVE] <= self.drive_limit                        # the servo's clamp, the motor's limit
                and peak[_RES] <= s.residual_limit                       # the gyro agrees with the drive
                and peak[_OBS] < cfg.angle_limit                         # the servo's soft angle limit
                and peak[_STOP] <= MIRROR_STOP_RAD                       # the mechanical stops
                and peak[_ANG] < b.motor.safe_angle):                    # the limit switch
            return None
        return Span(t_ns, n, (yx, yy), (zx.tolist(), zy.tolist()), (vx, vy),
                    commands[-1] if commands else None, setpoint)

    def commit(self, span: Span) -> tuple[list[tuple[int, list[Out], list[Out]]], tuple[float, float]]:
        """Make ``span`` the nodes' state, as their ticks would have left it. Returns what each
        node publishes in it, by tick: ``(tick index, the bench's outputs, the servo's outputs)``
        for the ticks where either publishes (a block completed, a frame exposed), in tick order;
        and the drive frame the servo sent at the last tick (for the bench's next tick)."""
        b, s, base = self.bench, self.servo, self.base_ns
        t, n = span.t_ns, span.n
        (tx, mx, wx, dx, *_), (ty, my, wy, dy, *_) = (y[:_RES].tolist() for y in span.y)
        d0x, d0y = s.last_drive
        ax, ay = [d0x] + dx[:-1], [d0y] + dy[:-1]          # the drive applied over each tick
        vx, vy = span.v
        outs: dict[int, tuple[list[Out], list[Out]]] = {}

        def at(k: int) -> tuple[list[Out], list[Out]]:
            return outs.setdefault(k, ([], []))

        # The logged samples, as the nodes' blocks hold them (rig.core.messages.BlockBuilder).
        for k, block in b.truth.extend(t, list(zip(tx, ty, mx, my, ax, ay))):
            at(k)[0].append(Out(TRUTH.name, block))
        # The exposure's ticks: each frame instant, and the ticks before it that an exposure averages.
        for tk in b.exposure_ticks_in(t, t + n * base):
            k = (tk - t) // base
            b._expose(tk, tx[k] - mx[k], ty[k] - my[k], at(k)[0])
        for k, block in s.gyro_block.extend(t, list(zip(wx, wy))):
            at(k)[1].append(Out(GYRO.name, block))
        for k, block in s.motor_block.extend(t, list(zip(dx, dy, vx, vy))):
            at(k)[1].append(Out(MOTOR.name, block))
        # The state after the last tick.
        p, nt, nc = self._sizes
        for axis, z in enumerate(span.final):
            b.plant[axis].x = z[:p]
            b.target[axis].x = z[p:p + nt]
            s.cv[axis].x = z[p + nt:p + nt + nc]
            o = z[p + nt + nc:p + nt + nc + 3]
            s.obs_x[axis] = o
            s.angle[axis] = o[1]
            s.residual[axis] = z[p + nt + nc + 3]
        t_last = t + (n - 1) * base
        b.drive = b.motor.command = (ax[-1], ay[-1])
        b.target_cmd = span.setpoint
        b.motor.last_valid_ns = t_last
        b.motor.limited = False
        s.last_drive = (dx[-1], dy[-1])
        s.rate = (wx[-1], wy[-1])
        s.last_gyro_ns = s.last_cycle_ns = t_last
        s.limited = s.clamped = False
        if span.command is not None:
            k, cx, cy = span.command
            s.vcmd = [cx, cy]
            s.cmd_ns = t + k * base
            s.timed_out = False
            s.ramp = 1.0
        return sorted((k, a, c) for k, (a, c) in outs.items()), s.last_drive


# The controller's signals of a tick, in the order of its telemetry (rig.nodes.controller.step).
_SIGNALS = ("u", "ym", "ymd", "e", "r", "rhat", "vhat", "ff")


class ControllerAhead:
    """The controller's ticks between two frames, as one lifted linear map.

    With nothing in its inbox and the target tracked, a tick of the controller is linear in its
    state (the Smith predictor's model and its history, the feedforward filter) and in what stays
    fixed until the next frame: the held error and the Kalman filter's estimate, whose prediction
    to a tick is a polynomial in the time since the span began. n ticks are then one matrix
    product (cached by n and the delay taps) instead of n steps. Where a tick would leave that
    path (the target lost in the span, the command clamped, the filter not started yet) it gives
    None and the controller steps one tick at a time."""

    def __init__(self, ctrl: Controller) -> None:
        self.ctrl = ctrl
        self.depth = ctrl.hist[0].maxlen
        self._ff = None
        if ctrl.ff is not None:
            A, B = ctrl.ff[0].coefficients
            C, D = ctrl.ff[0].output_coefficients
            self._ff = (A, B, C, D)
        self._kalman = ctrl.kind != "dual" and (ctrl.cfg.uses_prediction or ctrl.ff is not None)
        self._maps: dict[tuple, np.ndarray] = {}     # (ticks, delay taps) -> the lifted map
        self._seen: set[tuple] = set()               # keys met once, not lifted yet

    def _lift(self, n: int, q: int, w0: float, w1: float) -> np.ndarray:
        """Rows: each of :data:`_SIGNALS` at the n ticks (signal-major), then the state after them;
        columns: the state (the model's history, newest first, then the feedforward filter's), the
        held error e, and the prediction's P0, V0, A (at the span's first tick; rig.nodes.controller
        ._law). Each line is one of the controller's step and _law."""
        c, ff = self.ctrl, self._ff
        kind, D = c.kind, self.depth
        nf = len(ff[0]) if ff else 0
        S = D + nf
        unit = np.eye(S + 4)
        zero = np.zeros(S + 4)
        hist, x = list(unit[:D]), list(unit[D:S])
        e, P0, V0, A = unit[S:S + 4]
        cp, dt, period_s = c.gains.cp, c.dt, c.period_ns * 1e-9
        predicts = kind in ("sp_tp", "dccc")
        rows: list[list[np.ndarray]] = [[] for _ in _SIGNALS]
        for k in range(n):
            tau = k * period_s if c.every_tick else 0.0        # time since the prediction's reference
            ym = hist[0]
            ymd = w0 * hist[q] + (w1 * hist[q + 1] if w1 else zero)
            r = e + ymd
            rhat, vhat, f = r, zero, zero
            if kind == "dual":
                u = cp * e
            else:
                if predicts:
                    rhat = P0 + tau * V0 + (0.5 * tau * tau) * A
                u = cp * (rhat - ym)
                if ff is not None:
                    Af, Bf, Cf, Df = ff
                    vhat = V0 + tau * A if kind == "dccc" else V0
                    f = sum((Cf[j] * x[j] for j in range(nf)), zero) + Df * vhat
                    x = [sum((Af[i][j] * x[j] for j in range(nf)), zero) + Bf[i] * vhat for i in range(nf)]
                    u = u + f
            hist = [ym + dt * u] + hist[:-1]
            for row, v in zip(rows, (u, ym, ymd, e, r, rhat, vhat, f)):
                row.append(v)
        return np.vstack([v for row in rows for v in row] + hist + x)

    def ahead(self, times: list[int]) -> list[list[Out]] | None:
        """The controller's outputs at each of ``times`` (consecutive ticks, nothing in its inbox),
        its state left as its steps would leave it; None where a tick would leave the usual path."""
        c = self.ctrl
        n = len(times)
        if (not n or c.stale or c.servo_cut or not c.have_frame or times[-1] - c.last_frame_ns > c.stale_ns
                or (self._kalman and not all(kf.initialised for kf in c.kalman))):
            return None
        t0 = times[0]
        D, S = self.depth, self.depth + (len(self._ff[0]) if self._ff else 0)
        w = np.empty((S + 4, 2))
        for a, kf in enumerate(c.kalman):
            w[:D, a] = c.hist[a]
            if self._ff is not None:
                w[D:S, a] = c.ff[a].x
            if self._kalman:
                t_ref = t0 if c.every_tick else kf.t_meas_ns + c.delay_ns
                v = kf.velocity_at(t_ref) if c.kind in ("sp_tp", "dccc") else kf.velocity
                w[S:, a] = (c.e_held[a], kf.position_at(t_ref), v, kf.acceleration)
            else:
                w[S:, a] = (c.e_held[a], 0.0, 0.0, 0.0)
        tp = c.taps
        key = (n, tp.q, tp.w0, tp.w1)
        M = self._maps.get(key)
        if M is None:
            # A map is made the second time its key comes: delay taps measured from jittered
            # stamps differ at every frame, and lifting costs more than the steps it saves.
            if key not in self._seen:
                if len(self._seen) > 1024:
                    self._seen.clear()
                self._seen.add(key)
                return None
            if len(self._maps) >= 16:
                del self._maps[next(iter(self._maps))]
            M = self._maps[key] = self._lift(*key)
        out = M @ w
        sig = out[:len(_SIGNALS) * n]
        u = sig[:n]
        if not np.abs(u).max() <= c.cfg.velocity_limit:      # (False for NaN): the clamp would act
            return None
        # Telemetry rows as the step interleaves them: x0, y0, x1, y1, ... (rig.nodes.controller._interleave).
        rows = sig.reshape(len(_SIGNALS), n, 2).transpose(1, 0, 2).reshape(n, 2 * len(_SIGNALS)).tolist()
        ux, uy = u[:, 0].tolist(), u[:, 1].tolist()
        outs: list[list[Out]] = []
        seq, source, frame_seq, available = c.seq, c.source, c.frame_seq, c.frame_available_ns
        for k, t_ns in enumerate(times):
            cmd = m.VelocityCommand(vx=ux[k], vy=uy[k], frame_seq=frame_seq, frame_available_ns=available)
            h = cmd.header
            h.stamp_ns, h.seq, h.source = t_ns, seq + k, source
            outs.append([Out(VELOCITY_CMD.name, cmd)])
        for k, block in c.telemetry.extend(t0, rows):
            outs[k].append(Out(TELEMETRY.name, block))
        final = out[len(_SIGNALS) * n:]
        for a in range(2):
            c.hist[a] = deque(final[:D, a].tolist(), maxlen=D)
            c.ym[a] = c.hist[a][0]
            if self._ff is not None:
                c.ff[a].x = final[D:S, a].tolist()
        c.u_last[0], c.u_last[1] = ux[-1], uy[-1]
        c.seq = seq + n
        c.saturated = False
        return outs


def _one_tick(plant_A, plant_B, angle_c, rate_c, target_A, target_B, target_c, cv_A, cv_B, cv_C, cv_D,
              obs_A, obs_B, obs_C, obs_L, alpha) -> tuple[np.ndarray, ...]:
    """One tick of one axis (the bench's physics tick, then the servo's cycle) as matrices over
    the state z = [plant, target mirror, C_v, observer, residual, drive, setpoint] and the tick's
    inputs v (velocity command) and s (setpoint): z' = F z + Gv v + Gs s, y = H z + Jv v + Js s
    with y the samples of :data:`OUTPUTS`. Each line below is one line of the nodes' tick
    (rig.nodes.bench._advance and quiet_step, rig.nodes.servo._control)."""
    p, nt, nc = len(plant_A), len(target_A), len(cv_A)
    S = p + nt + nc + 3 + 3
    width = S + 2
    unit = np.eye(width)
    z = list(unit[:S])
    v, s = unit[S], unit[S + 1]
    plant, target, cv = z[:p], z[p:p + nt], z[p + nt:p + nt + nc]
    observer = z[p + nt + nc:p + nt + nc + 3]
    residual, drive, setpoint = z[S - 3], z[S - 2], z[S - 1]

    def lin(coef, xs):
        return sum((c * x for c, x in zip(coef, xs)), np.zeros(width))

    # The bench: the mirror and the target mirror over the tick, the drive and setpoint held.
    plant_new = [lin(plant_A[i], plant) + plant_B[i] * drive for i in range(p)]
    target_new = [lin(target_A[i], target) + target_B[i] * setpoint for i in range(nt)]
    tgt, ang, rate = lin(target_c, target_new), lin(angle_c, plant_new), lin(rate_c, plant_new)
    # The servo: the observer on the drive it sent and the gyro rate, then C_v on the rate error.
    pred = [lin(obs_A[i], observer) + obs_B[i] * drive for i in range(3)]
    innov = rate - lin(obs_C, pred)
    observer_new = [pred[i] + obs_L[i] * innov for i in range(3)]
    residual_new = residual + alpha * (innov - residual)
    err = v - rate
    drive_new = lin(cv_C, cv) + cv_D * err
    cv_new = [lin(cv_A[i], cv) + cv_B[i] * err for i in range(nc)]
    nxt = np.vstack(plant_new + target_new + cv_new + observer_new + [residual_new, drive_new, s])
    out = np.vstack([tgt, ang, rate, drive_new, residual_new, observer_new[1], plant_new[1]])
    return nxt[:, :S], nxt[:, S], nxt[:, S + 1], out[:, :S], out[:, S], out[:, S + 1]
