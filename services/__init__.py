"""The services of a rig, one module each: the node the rig graph (:mod:`rig.nodes.graph`) gives
the service, its drivers, and how its host schedules it.

    bench       the virtual hardware: bench physics behind CAN, synthetic camera stream
    servo       gyro and motor drivers over CAN, velocity loop C_v, safety (timeout ramp, limits, e-stop)
    target      waveform generation -> target mirror over CAN, commanded trajectory
    camera      camera driver + centroiding -> boresight error, frames
    controller  the DCCC family at its configured rate
    recorder    every message of the rig -> one MCAP per trial

``build_host(ctx)`` builds the named service's :class:`rig.hosts.host.ServiceHost` from the rig's
config; ``rig serve NAME`` runs it until SIGTERM/SIGINT.
"""

from __future__ import annotations

import importlib

from rig.core.config import ConfigError
from rig.nodes.graph import NAMES
from services.common import ServiceContext

__all__ = ["ServiceContext", "build_host"]


def build_host(ctx: ServiceContext):
    """The host of service ``ctx.name``: ``services/<name>.py``'s ``build(ctx)``."""
    if ctx.name not in NAMES:
        raise ConfigError(f"unknown service {ctx.name!r} (valid: {', '.join(NAMES)})")
    return importlib.import_module(f"services.{ctx.name}").build(ctx)
