"""The controller service: the DCCC family at its configured rate, on the rig's clock.

In exact lockstep it runs ahead of the bench as far as it knows its inputs (every frame available
by then is in, and no other can come before the bench's horizon): its commands reach the servo
before the servo needs them, and the boresight errors, which travel ahead of their time, are
released to the node at the instant each frame becomes available."""

from __future__ import annotations

from rig.core.topics import BORESIGHT
from rig.hosts.clock import FrameBarrier, follower_clock
from rig.hosts.host import Probes, ServiceHost
from rig.nodes.graph import service_node
from services.common import ServiceContext, attachable, core, host, trial_world
from services.common import peers as service_peers


def build(ctx: ServiceContext) -> ServiceHost:
    cfg = ctx.cfg
    node = service_node(ctx.design, "controller")
    clock = follower_clock(cfg, "controller")
    peers = service_peers(ctx)
    if cfg.services.exact:
        # The boresight errors come from the camera service, or from the bench with the ideal camera.
        source = "camera" if cfg.bench.camera.backend == "synthetic" else "bench"
        c = core(node, FrameBarrier(clock, peers, source), release={BORESIGHT.name: lambda msg: msg.available_ns},
                 from_zero=trial_world(ctx))
    else:
        c = core(node)

    def latency(topic, msg):
        return msg.available_ns if topic == BORESIGHT.name and msg.available_ns else None

    def status() -> dict:
        n = c.node        # a trial attached to a standing rig may bring its own controller
        return {"rejected": sum(n.faults.counts.values()), "faults": dict(n.faults.counts), "cp": n.gains.cp,
                "kind": n.kind}

    return attachable(ctx, host(ctx, c, clock=clock, probes=Probes(latency=latency, status=status), peers=peers))
