"""The controller service: the DCCC family at its configured rate, on the rig's clock."""

from __future__ import annotations

from rig.core.topics import BORESIGHT
from rig.hosts.clock import FrameBarrier, follower_clock
from rig.hosts.host import Probes, ServiceHost
from rig.nodes.graph import service_node
from services.common import ServiceContext, core, host


def build(ctx: ServiceContext) -> ServiceHost:
    cfg = ctx.cfg
    node = service_node(ctx.design, "controller")
    clock = follower_clock(cfg)
    # Lockstep "loop": no step past a frame's delivery before the frame's measurement is in.
    barrier = FrameBarrier(clock) if cfg.services.clock == "bench" and cfg.services.lockstep == "loop" else None

    def latency(topic, msg):
        return msg.available_ns if topic == BORESIGHT.name and msg.available_ns else None

    probes = Probes(latency=latency, status=lambda: {"rejected": sum(node.faults.counts.values()),
                                                     "faults": dict(node.faults.counts), "cp": node.gains.cp})
    return host(ctx, core(node, barrier), clock=clock, probes=probes)
