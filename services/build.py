"""Building each service (node + drivers + host) from the rig's configuration."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import zenoh

from drivers.can.links import (
    CanInput,
    CanOutput,
    CanPort,
    LatestCanOutput,
    SetpointPlayer,
    TimedSetpoints,
)
from rig.core.config import ConfigError, TrialConfig
from rig.core.topics import (
    BORESIGHT,
    ESTOP,
    LINK_DRIVE,
    LINK_FRAME,
    LINK_GYRO,
    LINK_TARGET,
    RAW_FRAMES,
    VELOCITY_CMD,
)
from rig.hosts.clock import (
    AnswerGate,
    BenchClock,
    CommandBarrier,
    FrameBarrier,
    WallClock,
    follower_clock,
)
from rig.hosts.host import ServiceHost
from rig.hosts.session import SERVICES, make_config, open_session, service_config

log = logging.getLogger("rig.services")

CAN_PORT_OFFSET = 20   # the CAN-over-Zenoh bus of the default loopback rig: its own port plan
CAN_MEMBERS = ("bench", "servo", "target")


@dataclass
class ServiceContext:
    name: str
    cfg: TrialConfig
    rig_id: str
    session: zenoh.Session
    zenoh_config_path: str | None
    notifier: object | None
    out_dir: Path | None = None


def can_port(ctx: ServiceContext) -> CanPort:
    s = ctx.cfg.services
    kwargs: dict = {}
    if s.can_interface == "zenoh":
        if ctx.zenoh_config_path:
            kwargs["zenoh_config"] = make_config(ctx.zenoh_config_path)
        else:
            base = s.base_port + CAN_PORT_OFFSET
            kwargs["zenoh_config"] = service_config(ctx.name, None, base, CAN_MEMBERS)
    try:
        return CanPort(s.can_interface, s.can_channel, **kwargs)
    except (OSError, ValueError, can.CanError) as exc:
        raise ConfigError(f"{ctx.name}: cannot open CAN bus {s.can_interface}:{s.can_channel}: {exc}") from None


def build_host(ctx: ServiceContext) -> ServiceHost:
    builder = {"bench": _bench, "servo": _servo, "target": _target, "camera": _camera,
               "controller": _controller}.get(ctx.name)
    if builder is None:
        raise ConfigError(f"unknown service {ctx.name!r} (valid: {', '.join(SERVICES)})")
    return builder(ctx)


def _host(ctx: ServiceContext, node, links=None, tick_hz: float | None = None, **kw) -> ServiceHost:
    kw.setdefault("clock", follower_clock(ctx.cfg))
    return ServiceHost(ctx.name, node, ctx.rig_id, ctx.session, tick_hz or ctx.cfg.services.host_tick_hz,
                       links or {}, ctx.notifier, **kw)


def _bench(ctx: ServiceContext) -> ServiceHost:
    from drivers.camera.virtual import FramePublisher
    from rig.nodes.bench import Bench

    cfg = ctx.cfg
    if cfg.servo.rate_hz != cfg.services.host_tick_hz:
        raise ConfigError(f"bench: the virtual bench sends one gyro frame per wake-up (services.host_tick_hz = "
                          f"{cfg.services.host_tick_hz:g} Hz) but the servo's velocity loop is designed for "
                          f"servo.rate_hz = {cfg.servo.rate_hz:g} Hz: set them equal")
    node = Bench(cfg.bench, cfg.log, np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(2)[0]))
    port = can_port(ctx)
    max_gap_ns = 5_000_000
    lockstep = cfg.services.lockstep if cfg.services.clock == "bench" else "off"
    servo_gate = None
    if lockstep in ("servo", "loop"):
        # The plant takes no step while the last gyro sample is unanswered by a motor command (no
        # grace: one step per answer, also on wake-ups that come back to back after a late one):
        # in-process, the drive computed from gyro(t) acts over [t, t + T].
        servo_gate = AnswerGate("servo", grace_ns=0)
    gates = (servo_gate,) if servo_gate is not None else ()
    # In lockstep, one wake-up period of virtual time per wake-up (= the servo's period at the
    # distributed default servo.rate_hz = services.host_tick_hz = 1 kHz: one gyro sample each).
    step_ns = round(1e9 / cfg.services.host_tick_hz) if lockstep != "off" else None
    clock = (BenchClock(max_gap_ns=max_gap_ns, gates=gates, step_ns=step_ns) if cfg.services.clock == "bench"
             else WallClock())
    links = {
        LINK_DRIVE.name: CanInput(port, "MotorCommand", ("drive_x", "drive_y"),
                                  on_receive=servo_gate.answered if servo_gate else None),
        # Timed setpoints, interpolated to the physics rate: the in-process trial's sample-by-sample play.
        LINK_TARGET.name: TimedSetpoints(port, cfg.services.target_can_rate_hz, node.period_ns,
                                         horizon_ns=2 * round(1e9 / cfg.services.host_tick_hz),
                                         max_lead_ns=cfg.services.target_lead_ns),
        # The newest gyro sample once per bench wake-up (servo.rate_hz = services.host_tick_hz = 1 kHz).
        LINK_GYRO.name: LatestCanOutput(port, "GyroRate", ("rate_x", "rate_y"), limit=8.0, extra={"status": 0},
                                        on_sent=servo_gate.sent if servo_gate else None),
    }
    host = _host(ctx, node, links, max_catchup_s=max_gap_ns / 1e9, clock=clock,
                 extra_status=lambda: {"rejected": port.rejected, "can_sent": port.sent,
                                       "can_rejected": dict(port.codec.rejected), "lockstep": lockstep,
                                       "target_setpoints": links[LINK_TARGET.name].received,
                                       "target_setpoints_late": links[LINK_TARGET.name].late})
    host.links[LINK_FRAME.name] = FramePublisher(lambda data: host._bulk_publisher().put(RAW_FRAMES.name, data))
    if lockstep == "loop":
        # The controller's barrier waits for each frame it would have had in-process.
        host.announce = lambda: _next_frame(host)
    return host


def _next_frame(host: ServiceHost) -> tuple[int, int] | None:
    """(seq, delivery time) of the next frame the bench holds for delivery: the controller's
    barrier waits for it (rig.clock.FrameBarrier)."""
    best = None
    # None pending (a frame delivered in the wake-up that made it): the last one, which a
    # controller that has seen it ignores.
    last = host.node.last_frame
    for deliver_ns, _, out in host._pending:
        if out.topic == LINK_FRAME.name:
            seq = out.msg.seq
        elif out.topic == BORESIGHT.name:
            seq = out.msg.frame_seq
        else:
            continue
        if best is None or deliver_ns < best[1]:
            best = (seq, deliver_ns)
    return best or last


def _servo(ctx: ServiceContext) -> ServiceHost:
    from rig.nodes.servo import Servo

    cfg = ctx.cfg
    node = Servo(cfg.servo, cfg.bench.frame_rate_hz, cfg.log)
    port = can_port(ctx)
    lo, hi = port.codec.signal_range("MotorCommand", "drive_x")
    if cfg.servo.drive_limit > min(-lo, hi):
        port.close()
        raise ConfigError(f"servo.drive_limit {cfg.servo.drive_limit:g} exceeds the MotorCommand frame's range "
                          f"+-{min(-lo, hi):g} (drivers/can/pts.dbc)")
    # The servo runs on each gyro frame (like a sensor-triggered drive): C_v's sample period is the
    # gyro's, and no tick is spent waiting.
    gyro = CanInput(port, "GyroRate", ("rate_x", "rate_y"), wake=True)
    links = {LINK_GYRO.name: gyro, LINK_DRIVE.name: CanOutput(port, "MotorCommand", ("drive_x", "drive_y"),
                                                             limit=cfg.servo.drive_limit, extra={"enable": 1})}
    half_period_s = 0.5 / cfg.servo.rate_hz

    def answered_in_time() -> bool:
        # On time: this cycle's gyro frame was answered within half a period of being sent.
        return time.time() - gyro.last_sent_s < half_period_s

    last_frame = {"seq": None}

    def latency(topic, msg):
        # Frame-to-command: the frame reached the camera service -> the first command computed from
        # it reached the servo (later commands reuse the same frame and say nothing about latency).
        if topic == VELOCITY_CMD.name and msg.frame_available_ns and msg.frame_seq != last_frame["seq"]:
            last_frame["seq"] = msg.frame_seq
            return msg.frame_available_ns
        return None

    clock = follower_clock(cfg)
    # Lockstep "loop": a gyro sample waits for the velocity command of its instant.
    barrier = (CommandBarrier(clock, round(1e9 / cfg.controller.rate_hz))
               if clock.kind == "bench" and cfg.services.lockstep == "loop" else None)
    return _host(ctx, node, links, latency=latency, on_time=answered_in_time, trigger=LINK_GYRO.name,
                 clock=clock, barrier=barrier,
                 also_on=(ESTOP.name,), trigger_timeout_s=5.0 / cfg.servo.rate_hz,
                 extra_status=lambda: {"rejected": port.rejected + sum(node.faults.counts.values()),
                                       "faults": dict(node.faults.counts), "can_rejected": dict(port.codec.rejected),
                                       "timed_out": node.timed_out, "estopped": node.estopped})


def _target(ctx: ServiceContext) -> ServiceHost:
    from rig.nodes.target import Target
    from rig.signals.waveforms import WaveformError, make_waveform

    cfg = ctx.cfg
    try:
        wf = make_waveform(cfg.waveform.name, **dict(cfg.waveform.params))
    except WaveformError as exc:
        raise ConfigError(f"waveform: {exc}") from None
    lead = cfg.services.target_lead_ns
    node = Target(wf, cfg.bench.physics_rate_hz, cfg.log.block_s, wait_for_start=True, lead_ns=lead)
    port = can_port(ctx)
    player = SetpointPlayer(port, cfg.services.target_can_rate_hz, lead_ns=lead)
    # The target wakes as often as it sends setpoints, no more: CPU is shared with five other services.
    return _host(ctx, node, {LINK_TARGET.name: player}, tick_hz=cfg.services.target_can_rate_hz,
                 extra_status=lambda: {"armed": node.armed})


def _camera(ctx: ServiceContext) -> ServiceHost:
    from drivers.camera import open_camera
    from rig.nodes.camera import Camera

    cfg = ctx.cfg
    s = cfg.services
    if cfg.bench.camera.backend == "ideal":
        raise ConfigError("camera: bench.camera.backend is 'ideal' (the bench publishes the boresight error); "
                          "run the camera service with the synthetic camera or a real one")
    if s.camera_driver == "virtual":
        driver = open_camera("virtual", session=ctx.session, key=f"rig/{ctx.rig_id}/{RAW_FRAMES.name}")
    else:
        try:
            driver = open_camera("opencv", device=s.camera_device, fps=s.camera_fps, exposure=s.camera_exposure)
        except OSError as exc:
            raise ConfigError(f"camera: {exc}") from None
    node = Camera(cfg.bench.camera, cfg.log, period_ns=0)
    return _host(ctx, node, {LINK_FRAME.name: driver},
                 extra_status=lambda: {"rejected": getattr(driver, "rejected", 0),
                                       "faults": dict(node.faults.counts)})


def _controller(ctx: ServiceContext) -> ServiceHost:
    from rig.nodes.controllers import make_controller

    cfg = ctx.cfg
    node = make_controller(cfg)
    clock = follower_clock(cfg)
    # Lockstep "loop": no step past a frame's delivery before the frame's measurement is in.
    barrier = FrameBarrier(clock) if clock.kind == "bench" and cfg.services.lockstep == "loop" else None

    def latency(topic, msg):
        return msg.available_ns if topic == BORESIGHT.name and msg.available_ns else None

    return _host(ctx, node, latency=latency, clock=clock, barrier=barrier,
                 extra_status=lambda: {"rejected": sum(node.faults.counts.values()), "faults": dict(node.faults.counts),
                                       "cp": node.gains.cp})


def open_service_session(name: str, cfg: TrialConfig, zenoh_config_path: str | None) -> zenoh.Session:
    return open_session(service_config(name, zenoh_config_path, cfg.services.base_port))
