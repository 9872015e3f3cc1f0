"""The virtual bench: the paper's plant and delays as one node, a full peer of the real bench.

Two axes, each: tracking mirror G_v of eq. (26) (ZOH-exact at the physics rate, driven by the
held drive), a gyro on its rate (noise, bias, quantisation), a target mirror with its own
dynamics, and optics that map the line-of-sight error (target - mirror, rad) to pixels.

The CCD: a frame is exposed every 1/frame_rate (snapshot or averaged over ``exposure_s``),
stamped at mid-exposure and delivered ``frame_delay_s`` (+ optional Gaussian jitter) later
(``frame_delay_steps`` changes that delay at given simulated times, for a step mid-trial),
either as a rendered 640x480 mono8 image (``camera.backend = "synthetic"``, for the camera
node's centroiding) or as the exact boresight error (``"ideal"``, no pixels and no noise:
what the ETF checks use so that they see the loop and not the sensor).

The drive reaches the mirror through the motor driver (:mod:`rig.nodes.motor`: command watchdog,
drive limit, limit switch), and the mirror cannot pass its mechanical stops (+-MIRROR_STOP_RAD:
an inelastic stop, the angle held and the rate outwards zeroed). ``occluded`` blocks the spot
(frames of background only: spot-loss faults, rig.nodes.inject). The truth channel records the
drive the motor applied, so a log alone shows what the motor did.
"""

from __future__ import annotations

import math

import numpy as np

from rig.control.lti import DiscreteSS, FloatStepper, _compile_output, compile_tick
from rig.control.models import discretize_plant, target_mirror_ss
from rig.core import messages as m
from rig.core.config import MIRROR_STOP_RAD, BenchConfig, LogConfig
from rig.core.faults import FaultCounter
from rig.core.frames import RawFrame
from rig.core.node import Out
from rig.core.topics import (
    BORESIGHT,
    LINK_DRIVE,
    LINK_FRAME,
    LINK_GYRO,
    LINK_TARGET,
    TRUTH,
)
from rig.nodes.motor import MotorDriver
from rig.vision.optics import Optics
from rig.vision.render import SyntheticCamera, SyntheticCameraConfig

_DRIVE, _TARGET, _GYRO = LINK_DRIVE.name, LINK_TARGET.name, LINK_GYRO.name


class Bench:
    name = "bench"
    subscriptions = (LINK_DRIVE.name, LINK_TARGET.name)

    def __init__(self, cfg: BenchConfig, log: LogConfig, rng: np.random.Generator, source: str = "bench") -> None:
        self.cfg = cfg
        self.source = source
        self.period_ns = round(1e9 / cfg.physics_rate_hz)
        dt = self.period_ns * 1e-9
        plant, c_rate = discretize_plant(dt)
        self.plant = [FloatStepper(plant) for _ in range(2)]
        angle_c, rate_c = (tuple(float(v) for v in c) for c in (plant.C[0], c_rate[0]))
        self._angle = _compile_output(angle_c, 0.0)
        self._rate = _compile_output(rate_c, 0.0)
        A, B, C = target_mirror_ss(cfg.target_bandwidth_hz)
        tm = DiscreteSS.from_continuous_ss(A, B, C, np.zeros((1, 1)), dt, "zoh")
        self.target = [FloatStepper(tm) for _ in range(2)]
        # Every tick steps four systems and reads six outputs: one generated function does it all
        # (the same arithmetic as the systems' own functions, without the calls between them).
        target_c = tuple(float(v) for v in tm.C[0])
        self.output_rows = {"angle": angle_c, "rate": rate_c, "target": target_c}   # (rig.nodes.loop_span)
        assert not tm.D.any() and not plant.D.any()     # (the outputs have no feedthrough)
        self._tick = compile_tick(self.plant + self.target, [(2, target_c), (3, target_c), (0, angle_c), (1, angle_c),
                                                             (0, rate_c), (1, rate_c)])
        self._target_out = self.target[0].compiled[1]
        self.frame_ns = round(1e9 / cfg.frame_rate_hz)
        self.delay_ns = round(cfg.frame_delay_s * 1e9)
        # bench.frame_delay_steps: (exposure time from which it applies, delay), both ns
        self.delay_steps = [(round(t * 1e9), round(d * 1e9)) for t, d in cfg.frame_delay_steps]
        self.jitter_ns = cfg.frame_jitter_s * 1e9
        self.exposure_ns = round(cfg.exposure_s * 1e9)
        self.exposure_ticks = max(1, round(self.exposure_ns / self.period_ns)) if self.exposure_ns else 1
        self._window_ns = self.frame_ns - self.exposure_ticks * self.period_ns   # phases past it expose
        self._stamp_offset_ns = ((self.exposure_ticks - 1) * self.period_ns) // 2  # frame instant - stamp
        self.rng = rng
        cam = cfg.camera
        self.optics = Optics(cam.width, cam.height, cam.urad_per_px)
        self.camera = None
        if cam.backend == "synthetic":
            self.camera = SyntheticCamera(SyntheticCameraConfig(
                width=cam.width, height=cam.height, spot_sigma_px=cam.spot_sigma_px, spot_peak=cam.spot_peak,
                background=cam.background, read_noise_sigma=cam.read_noise_sigma, shot_noise=cam.shot_noise),
                rng)
        self.faults = FaultCounter(source)
        self.motor = MotorDriver(cfg, self.faults)
        self.drive = (0.0, 0.0)           # applied by the motor driver over the last tick
        self.occluded = False             # the spot is blocked (frames show no spot)
        self._at_stop = False
        self._setpoints_stale = False
        self.target_cmd = (0.0, 0.0)
        self._setpoints = None            # the target-mirror driver's sample buffer (last block)
        self._noisy_gyro = bool(cfg.gyro_noise or cfg.gyro_bias or cfg.gyro_lsb)
        self.frame_seq = 0
        self.last_frame: tuple[int, int] | None = None    # (seq, delivery time) of the newest frame
        self._acc = [0.0, 0.0]
        self._acc_n = 0
        self._started = False
        block = max(1, round(log.block_s * cfg.physics_rate_hz))
        self.truth = m.BlockBuilder(m.BenchTruthBlock, source, self.period_ns, block)

    # -- physics ------------------------------------------------------------------------
    def _advance(self, t_ns: int, outs: list[Out]) -> tuple[float, float, float, float, float, float]:
        """One physics tick (the drive and the target setpoint held over it), then the mechanical
        stops: the angles after it, as :meth:`_angles`."""
        px, py = self.plant
        tx, ty = self.target
        cx, cy = self.target_cmd
        dx, dy = self.drive
        px.x, py.x, tx.x, ty.x, target_x, target_y, yx, yy, wx, wy = self._tick(px.x, py.x, tx.x, ty.x, dx, dy, cx, cy)
        stop = MIRROR_STOP_RAD
        if self._at_stop or not (-stop <= px.x[1] <= stop and -stop <= py.x[1] <= stop):
            self._stops(t_ns, outs)
            return self._angles()
        return target_x, target_y, yx, yy, wx, wy

    def _stops(self, t_ns: int, outs: list[Out]) -> None:
        """The mechanical stops: the mirror's angle (state 1 of eq. 26's [lag, angle, rate]) goes no
        further; its rate outwards is lost in the stop (inelastic)."""
        px, py = self.plant
        stop = MIRROR_STOP_RAD
        hit = False
        for plant in (px, py):
            x = plant.x
            if x[1] > stop or x[1] < -stop:
                side = stop if x[1] > 0 else -stop
                plant.x = [x[0], side, 0.0 if x[2] * side > 0 else x[2]]
                hit = True
        if hit and not self._at_stop:
            self.faults.report(outs, t_ns, "mechanical_stop", f"mirror at its mechanical stop "
                               f"(+-{MIRROR_STOP_RAD * 1e3:g} mrad)", m.Severity.ERROR)
        self._at_stop = hit

    def _angles(self) -> tuple[float, float, float, float, float, float]:
        """(target_x, target_y, mirror_x, mirror_y, rate_x, rate_y) now."""
        px, py = self.plant[0].x, self.plant[1].x
        out, angle, rate = self._target_out, self._angle, self._rate
        return (out(self.target[0].x, 0.0), out(self.target[1].x, 0.0), angle(px, 0.0), angle(py, 0.0),
                rate(px, 0.0), rate(py, 0.0))

    def _gyro(self, rate: float) -> float:
        cfg = self.cfg
        g = rate + cfg.gyro_bias
        if cfg.gyro_noise:
            g += cfg.gyro_noise * float(self.rng.standard_normal())
        if cfg.gyro_lsb:
            g = round(g / cfg.gyro_lsb) * cfg.gyro_lsb
        return g

    # -- node ---------------------------------------------------------------------------
    def step(self, t_ns: int, inbox: dict[str, list]) -> list[Out]:
        # The drive the servo computed at t - dt acts over [t - dt, t] (ZOH, no extra delay); the
        # target setpoint of t - dt is held over the same tick, and the new one read afterwards.
        outs: list[Out] = []
        self.drive = self.motor.applied(t_ns, inbox[_DRIVE], outs)
        angles = self._advance(t_ns, outs) if self._started else self._angles()
        self._started = True
        for sp in inbox[_TARGET]:
            if isinstance(sp, tuple):      # a single setpoint (a CAN frame): held until the next one
                self._setpoints = None
                self.target_cmd = sp
            else:                          # a block: played sample by sample
                self._setpoints = (sp.t0_ns, sp.dt_ns, sp.x, sp.y)
        if self._setpoints is not None:
            t0, dts, xs, ys = self._setpoints
            i = (t_ns - t0) // dts
            if 0 <= i < len(xs):           # past the end of the buffer: hold the last setpoint
                self.target_cmd = (xs[i], ys[i])
                if self._setpoints_stale:
                    self._setpoints_stale = False
                    self.faults.report(outs, t_ns, "target_setpoints_resumed", "target setpoints again",
                                       m.Severity.INFO)
            elif i >= len(xs) and not self._setpoints_stale:
                self._setpoints_stale = True
                self.faults.report(outs, t_ns, "target_setpoints_stale", "target-mirror buffer ran dry: "
                                   "holding the last setpoint")
        tx, ty, yx, yy, wx, wy = angles
        self.motor.check_angle(t_ns, yx, yy, outs)
        if self._noisy_gyro:
            outs.append(Out(_GYRO, (self._gyro(wx), self._gyro(wy))))
        else:
            outs.append(Out(_GYRO, (wx, wy)))
        # Recorded with the angles it produced: the drive applied over the tick that ends now.
        dx, dy = self.drive
        block = self.truth.add(t_ns, tx, ty, yx, yy, dx, dy)
        if block is not None:
            outs.append(Out(TRUTH.name, block))
        self._expose(t_ns, tx - yx, ty - yy, outs)
        return outs

    def quiet(self, t_ns: int, drive) -> bool:
        """Is the tick at ``t_ns`` the usual one, given this one drive frame and no target-mirror
        input: the motor driver follows it within its limit and has no state to send, the mirror is
        off its stops and the setpoint buffer holds this tick's sample. :meth:`quiet_step` may then
        stand in for :meth:`step`."""
        if not self._started or self._at_stop or self._setpoints_stale or not self.motor.usual(t_ns, drive):
            return False
        sp = self._setpoints
        return sp is None or 0 <= (t_ns - sp[0]) // sp[1] < len(sp[2])

    def quiet_step(self, t_ns: int, drive: tuple[float, float], outs: list[Out]) -> tuple[float, float]:
        """The usual tick (:meth:`quiet` said so): what :meth:`step` does with the inbox
        ``{link/drive: [drive], link/target: []}``, the gyro sample returned instead of published
        (the in-process scheduler's fused span, rig.runners.scheduler). Anything else it publishes
        (a block, a frame, a fault) goes to ``outs``, in step's order."""
        motor = self.motor
        self.drive = motor.follow(t_ns, drive)
        target_x, target_y, yx, yy, wx, wy = self._advance(t_ns, outs)
        sp = self._setpoints
        if sp is not None:
            t0, dts, xs, ys = sp
            i = (t_ns - t0) // dts
            self.target_cmd = (xs[i], ys[i])
        s = motor.safe_angle
        if yx >= s or yx <= -s or yy >= s or yy <= -s:
            motor.check_angle(t_ns, yx, yy, outs)
        gyro = (self._gyro(wx), self._gyro(wy)) if self._noisy_gyro else (wx, wy)
        block = self.truth.add(t_ns, target_x, target_y, yx, yy, *drive)
        if block is not None:
            outs.append(Out(TRUTH.name, block))
        if self.exposes(t_ns):
            self._expose(t_ns, target_x - yx, target_y - yy, outs)
        return gyro

    def exposes(self, t_ns: int) -> bool:
        """Is the tick at ``t_ns`` one of an exposure's: a frame instant, or one of the
        ``exposure_ticks`` physics ticks that end at it."""
        phase = t_ns % self.frame_ns
        return phase == 0 or phase > self._window_ns

    def exposure_ticks_in(self, t_ns: int, end_ns: int) -> list[int]:
        """The ticks in [t_ns, end_ns) that :meth:`exposes` says are an exposure's, in order."""
        ticks, before = [], (self.exposure_ticks - 1) * self.period_ns
        frame = -(-t_ns // self.frame_ns) * self.frame_ns
        while frame - before < end_ns:
            ticks += range(max(t_ns, frame - before), min(frame, end_ns - self.period_ns) + 1, self.period_ns)
            frame += self.frame_ns
        return ticks

    def _expose(self, t_ns: int, ex: float, ey: float, outs: list[Out]) -> None:
        phase = t_ns % self.frame_ns
        # The exposure is the `exposure_ticks` physics ticks that end at the frame instant.
        if phase == 0 or phase > self._window_ns:
            self._acc[0] += ex
            self._acc[1] += ey
            self._acc_n += 1
        if phase != 0 or self._acc_n == 0:
            return
        ex, ey = self._acc[0] / self._acc_n, self._acc[1] / self._acc_n
        stamp = t_ns - ((self._acc_n - 1) * self.period_ns) // 2     # mid-exposure
        self._acc = [0.0, 0.0]
        self._acc_n = 0
        delay = self._delay_at(stamp)
        if self.jitter_ns:
            delay += round(self.jitter_ns * float(self.rng.standard_normal()))
        deliver = max(t_ns, stamp + delay)
        seq = self.frame_seq
        self.frame_seq += 1
        # The physics tick it is delivered at (in-process, the scheduler's first tick >= deliver).
        available = -(-deliver // self.period_ns) * self.period_ns
        self.last_frame = (seq, available)
        if self.camera is None:
            if self.occluded:
                msg = m.BoresightError(header=m.header(stamp, seq, self.source + ".ideal_camera"), ex=math.nan,
                                       ey=math.nan, cx=math.nan, cy=math.nan, status=int(m.SpotStatus.NO_SPOT),
                                       frame_seq=seq, available_ns=deliver)
            else:
                cx, cy = self.optics.to_px(ex, ey)
                msg = m.BoresightError(header=m.header(stamp, seq, self.source + ".ideal_camera"), ex=ex, ey=ey,
                                       cx=cx, cy=cy, status=int(m.SpotStatus.OK), frame_seq=seq, available_ns=deliver)
            outs.append(Out(BORESIGHT.name, msg, deliver))
        else:
            # The frame's random draws now, its pixels when first read (the camera node in-process,
            # the frame publisher's thread in the bench service: off the gyro/drive round trip).
            if self.occluded:
                render = self.camera.plan_blank()
            else:
                cx, cy = self.optics.to_px(ex, ey)
                render = self.camera.plan(cx, cy)
            outs.append(Out(LINK_FRAME.name, RawFrame(stamp, seq, self.exposure_ns, available_ns=available,
                                                      render=render), deliver))

    def _delay_at(self, stamp_ns: int) -> int:
        """The frame delay for a frame stamped ``stamp_ns`` (``frame_delay_steps`` included), ns."""
        delay = self.delay_ns
        for t_step, d in self.delay_steps:
            if stamp_ns < t_step:
                break
            delay = d
        return delay

    def delivery_of(self, frame_ns: int) -> int:
        """The physics tick at which the frame exposed at the frame instant ``frame_ns`` becomes
        available, as :meth:`_expose` will make it (with no jitter: that is drawn at the exposure)."""
        stamp = frame_ns - self._stamp_offset_ns
        deliver = max(frame_ns, stamp + self._delay_at(stamp))
        return -(-deliver // self.period_ns) * self.period_ns

    def delivery_horizon(self, t_ns: int) -> int:
        """No frame not yet exposed at ``t_ns`` becomes available before this instant: with a fixed
        delay the next frame instant's delivery, or a later frame's where a ``frame_delay_steps``
        step shortens the delay; the instant itself with jitter (a delivery is never before the
        exposure ends)."""
        nxt = (t_ns // self.frame_ns + 1) * self.frame_ns
        if self.jitter_ns:
            return nxt
        horizon = self.delivery_of(nxt)
        for t_step, _ in self.delay_steps:
            # The first frame stamped at or after the step: the earliest delivery of its delay.
            first = -(-(t_step + self._stamp_offset_ns) // self.frame_ns) * self.frame_ns
            if first > nxt:
                horizon = min(horizon, self.delivery_of(first))
        return horizon

    def finish(self, t_ns: int) -> list[Out]:
        block = self.truth.flush()
        return ([Out(TRUTH.name, block)] if block is not None else []) + self.faults.summary(t_ns)
