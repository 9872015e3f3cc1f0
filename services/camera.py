"""The camera service: a camera driver chosen by name (``services.camera_driver``: the virtual
bench's frame stream, or OpenCV on a V4L2 device or video file) and the centroiding node."""

from __future__ import annotations

from drivers.camera import open_camera
from rig.core.config import ConfigError
from rig.core.topics import LINK_FRAME, RAW_FRAMES, key
from rig.hosts.host import Probes, ServiceHost
from rig.nodes.graph import service_node
from services.common import ServiceContext, attachable, core, host


def build(ctx: ServiceContext) -> ServiceHost:
    cfg = ctx.cfg
    s = cfg.services
    if cfg.bench.camera.backend == "ideal":
        raise ConfigError("camera: bench.camera.backend is 'ideal' (the bench publishes the boresight error); "
                          "run the camera service with the synthetic camera or a real one")
    try:
        if s.camera_driver == "virtual":
            driver = open_camera("virtual", session=ctx.session, key=key(ctx.rig_id, RAW_FRAMES))
        else:
            driver = open_camera(s.camera_driver, device=s.camera_device, fps=s.camera_fps, exposure=s.camera_exposure)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"camera: {exc}") from None
    node = service_node(ctx.design, "camera")
    # In exact lockstep the bench's frames come ahead of their time: each is centroided at the
    # instant it becomes available (its boresight error carries that instant), one step per frame.
    c = core(node, trigger=LINK_FRAME.name, time_of=lambda raw: raw.available_ns) if s.exact else core(node)
    return attachable(ctx, host(ctx, c, {LINK_FRAME.name: driver},
                probes=Probes(status=lambda: {"rejected": driver.rejected, "faults": dict(node.faults.counts)})),
                      rebuild=False)
