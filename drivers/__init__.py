"""Hardware-facing backends, chosen by name from one registry each: ``drivers.can`` (the rig's CAN
bus: socketcan, zenoh, virtual) and ``drivers.camera`` (virtual, opencv). Virtual backends are
full peers of the real ones."""

from __future__ import annotations

from rig.core.config import ConfigError


def check_names(services) -> None:
    """One-line ConfigError if ``services.can_interface`` or ``services.camera_driver`` (a
    ServicesConfig) names no registered backend: said before any service starts."""
    from drivers.camera import DRIVERS
    from drivers.can.bus import INTERFACES

    if services.can_interface not in INTERFACES:
        raise ConfigError(f"unknown CAN interface {services.can_interface!r} (valid: {', '.join(INTERFACES)})")
    if services.camera_driver not in DRIVERS:
        raise ConfigError(f"unknown camera driver {services.camera_driver!r} (valid: {', '.join(DRIVERS)})")
