"""The target service: the waveform -> the target mirror's setpoints over CAN, each sent ahead of
its time (``services.target_lead_s``), and the commanded trajectory for the log."""

from __future__ import annotations

from drivers.can.links import SetpointPlayer
from rig.core.topics import LINK_TARGET
from rig.hosts.clock import FollowedClock, follower_clock
from rig.hosts.host import Probes, ServiceHost
from rig.nodes.graph import service_node
from services.common import ServiceContext, attachable, can_port, host


def build(ctx: ServiceContext) -> ServiceHost:
    s = ctx.cfg.services
    node = service_node(ctx.design, "target")
    # In exact lockstep the target's clock runs the lead ahead of the bench's: each setpoint goes
    # out when its slot comes on that clock, every one of them (the bench waits for them).
    port = can_port(ctx)
    port.transmit_only()          # it reads nothing from the bus: not even received
    clock = follower_clock(ctx.cfg, ctx.name)
    # The bench's ticks say which setpoints it holds: what it still lacks a while after it went
    # is sent again (exact lockstep; the bench would wait for it for good).
    followed = isinstance(clock, FollowedClock)
    wanted = (lambda: clock.setpoints) if s.exact and followed else None
    player = SetpointPlayer(port, s.target_can_rate_hz, lead_ns=0 if s.exact else s.target_lead_ns,
                            catch_up=s.exact, wanted=wanted, epoch=(lambda: clock.restarts) if followed else None)
    # It wakes as often as it sends setpoints (on the wall clock), no more; in exact lockstep on the
    # bench's ticks.
    h = host(ctx, node, {LINK_TARGET.name: player}, clock=clock, tick_hz=None if s.exact else s.target_can_rate_hz,
             probes=Probes(status=lambda: {"armed": h.core.node.armed, "setpoints_resent": player.resent}))
    return attachable(ctx, h)     # a trial attached to a standing rig brings its waveform
