"""The bench service: the virtual hardware (bench physics) behind the rig's CAN bus, and the
synthetic camera's frame stream; it makes the rig's clock (``services.clock = "bench"``)."""

from __future__ import annotations

from drivers.camera.virtual import FramePublisher
from drivers.can.links import CanInput, LatestCanOutput, TimedSetpoints
from rig.core.config import ConfigError
from rig.core.topics import (
    BORESIGHT,
    LINK_DRIVE,
    LINK_FRAME,
    LINK_GYRO,
    LINK_TARGET,
    RAW_FRAMES,
)
from rig.hosts.clock import AnswerGate, BenchClock, WallClock
from rig.hosts.core import HostCore
from rig.hosts.host import Probes, ServiceHost
from rig.nodes.graph import service_node
from services.common import ServiceContext, can_port, core, host

MAX_GAP_NS = 5_000_000     # away longer than this (descheduled): the plant pauses with the process


def build(ctx: ServiceContext) -> ServiceHost:
    cfg = ctx.cfg
    s = cfg.services
    if cfg.servo.rate_hz != s.host_tick_hz:
        raise ConfigError(f"bench: the virtual bench sends one gyro frame per wake-up (services.host_tick_hz = "
                          f"{s.host_tick_hz:g} Hz) but the servo's velocity loop is designed for "
                          f"servo.rate_hz = {cfg.servo.rate_hz:g} Hz: set them equal")
    node = service_node(ctx.design, "bench")
    port = can_port(ctx)
    lockstep = s.lockstep if s.clock == "bench" else "off"
    # The plant takes no step while the last gyro sample is unanswered by a motor command (no
    # grace: one step per answer, also on wake-ups that come back to back after a late one):
    # in-process, the drive computed from gyro(t) acts over [t, t + T].
    servo_gate = AnswerGate("servo", grace_ns=0) if lockstep in ("servo", "loop") else None
    c = core(node, max_catchup_s=MAX_GAP_NS / 1e9)
    if s.clock == "bench":
        # In lockstep, one wake-up period of virtual time per wake-up (= the servo's period: one
        # gyro sample each); with "loop", each tick announces the next frame (the controller's
        # barrier waits for it).
        clock = BenchClock(max_gap_ns=MAX_GAP_NS, gates=(servo_gate,) if servo_gate else (),
                           step_ns=round(1e9 / s.host_tick_hz) if lockstep != "off" else None,
                           announce=(lambda: next_frame(c)) if lockstep == "loop" else None)
    else:
        clock = WallClock()
    target = TimedSetpoints(port, s.target_can_rate_hz, node.period_ns, horizon_ns=2 * round(1e9 / s.host_tick_hz),
                            max_lead_ns=s.target_lead_ns)
    links = {
        LINK_DRIVE.name: CanInput(port, "MotorCommand", ("drive_x", "drive_y"),
                                  on_receive=servo_gate.answered if servo_gate else None),
        # Timed setpoints, interpolated to the physics rate: the in-process trial's sample-by-sample play.
        LINK_TARGET.name: target,
        # The newest gyro sample once per bench wake-up (servo.rate_hz = services.host_tick_hz = 1 kHz).
        LINK_GYRO.name: LatestCanOutput(port, "GyroRate", ("rate_x", "rate_y"), limit=8.0, extra={"status": 0},
                                        on_sent=servo_gate.sent if servo_gate else None),
        LINK_FRAME.name: FramePublisher(lambda data: h.bulk(RAW_FRAMES.name, data)),
    }
    probes = Probes(status=lambda: {"rejected": port.rejected, "can_sent": port.sent,
                                    "can_rejected": dict(port.codec.rejected), "lockstep": lockstep,
                                    "target_setpoints": target.received, "target_setpoints_late": target.late})
    h = host(ctx, c, links, clock=clock, probes=probes)
    return h


def next_frame(c: HostCore) -> tuple[int, int] | None:
    """(seq, delivery time) of the next frame the bench holds for delivery: the controller's
    barrier waits for it (rig.hosts.clock.FrameBarrier)."""
    best = None
    for deliver_ns, out in c.pending():
        if out.topic == LINK_FRAME.name:
            seq = out.msg.seq
        elif out.topic == BORESIGHT.name:
            seq = out.msg.frame_seq
        else:
            continue
        if best is None or deliver_ns < best[1]:
            best = (seq, deliver_ns)
    # None pending (a frame delivered in the wake-up that made it): the last one, which a
    # controller that has seen it ignores.
    return best or c.node.last_frame
