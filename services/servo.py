"""The servo service: gyro and motor drivers over CAN around the velocity loop C_v and its safety
rules (command timeout ramp, limits, latched e-stop). It runs on each gyro frame, like a
sensor-triggered drive: C_v's sample period is the gyro's, and no tick is spent waiting.

In exact lockstep a gyro frame's CAN counter names its period on the bench's clock, the step is at
that instant, the velocity commands (sent ahead by the controller) are released at their stamps,
and the motor frame answers with the gyro frame's counter."""

from __future__ import annotations

import time

from drivers.can.links import CanInput, CanOutput
from rig.core.config import ConfigError
from rig.core.topics import ESTOP, LINK_DRIVE, LINK_GYRO, VELOCITY_CMD
from rig.hosts.clock import CommandBarrier, FollowedClock, follower_clock
from rig.hosts.host import Probes, ServiceHost
from rig.nodes.graph import service_node
from services.common import ServiceContext, attachable, can_port, core, host
from services.common import peers as service_peers


def counter_instant(clock: FollowedClock, period_ns: int):
    """The instant of a sample whose 8-bit counter is its period mod 256, from the newest bench
    tick known (at most 255 periods behind it; None before the first tick)."""
    def instant(sample) -> int | None:
        t = clock.tick_time()
        if t is None:
            return None
        k = t // period_ns
        return (k + ((sample.counter - k) & 0xFF)) * period_ns
    return instant


def build(ctx: ServiceContext) -> ServiceHost:
    cfg = ctx.cfg
    node = service_node(ctx.design, "servo")
    port = can_port(ctx)
    lo, hi = port.codec.signal_range("MotorCommand", "drive_x")
    if cfg.servo.drive_limit > min(-lo, hi):
        port.close()
        raise ConfigError(f"servo.drive_limit {cfg.servo.drive_limit:g} exceeds the MotorCommand frame's range "
                          f"+-{min(-lo, hi):g} (drivers/can/pts.dbc)")
    exact = cfg.services.exact
    drive = CanOutput(port, "MotorCommand", ("drive_x", "drive_y"), limit=cfg.servo.drive_limit, extra={"enable": 1},
                      counter=(lambda: gyro.last_counter or 0) if exact else None)
    # Exact lockstep: the bench sends a gyro frame again while it waits for its answer; a repeat
    # of the sample answered last gets that same motor frame again (no second step), a repeat of
    # one not answered yet (held for its command) nothing: its answer comes when it steps.
    # In exact lockstep the loop waits on the bus for the gyro frame (received on its own thread);
    # on the wall clock it keeps its timed wake-ups (the command timeout counts in periods).
    gyro = CanInput(port, "GyroRate", ("rate_x", "rate_y"), wake=True,
                    on_repeat=(lambda c: drive.resend(c)) if exact else None, paces=exact)
    links = {LINK_GYRO.name: gyro, LINK_DRIVE.name: drive}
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

    clock = follower_clock(cfg, "servo")
    peers = service_peers(ctx)
    if exact:
        barrier = CommandBarrier(round(1e9 / cfg.controller.rate_hz), peers)
        barrier.resync_with(clock)      # stopped past the lease: commands in flight then are gone
        c = core(node, barrier, trigger=LINK_GYRO.name, urgent=(ESTOP.name,),
                 time_of=counter_instant(clock, round(1e9 / cfg.servo.rate_hz)),
                 release={VELOCITY_CMD.name: lambda msg: msg.header.stamp_ns})
    else:
        c = core(node, trigger=LINK_GYRO.name, urgent=(ESTOP.name,), trigger_timeout_s=5.0 / cfg.servo.rate_hz)
    latched = {"estop": node.estopped}

    def estop_changed() -> bool:
        if node.estopped == latched["estop"]:
            return False
        latched["estop"] = node.estopped
        return True

    probes = Probes(latency=latency, on_time=answered_in_time, changed=estop_changed,
                    status=lambda: {"rejected": port.rejected + sum(node.faults.counts.values()),
                                    "faults": dict(node.faults.counts), "can_rejected": dict(port.codec.rejected),
                                    "timed_out": node.timed_out, "estopped": node.estopped,
                                    "gyro_repeats": gyro.repeated, "motor_resent": drive.resent})
    return attachable(ctx, host(ctx, c, links, clock=clock, probes=probes, peers=peers), rebuild=False,
                      unready=lambda: ("its e-stop is latched (release it deliberately: rig estop --reset)"
                                       if node.estopped else None))
