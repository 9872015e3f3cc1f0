"""Open the rig's CAN bus by backend name, like python-can's ``interface=``.

==============  ==================================================================================
interface       use
==============  ==================================================================================
``socketcan``   real (``can0``) or virtual (``vcan0``) Linux SocketCAN devices on lab machines
``virtual``     python-can's in-process bus: nodes in one process only (unit tests)
``zenoh``       :class:`drivers.can.zenoh_bus.ZenohCanBus`, a bus shared by processes on machines
                without vcan; opened through ``can.Bus(interface="zenoh")`` so the installed
                ``can.interface`` entry point is what runs
==============  ==================================================================================

python-can's configuration files and ``CAN_*`` environment variables are ignored by default
(``ignore_config=True``) so that a rig run does not pick up a stray ``~/.canrc``; pass
``ignore_config=False`` to honour them.

Failures are explicit: an unknown interface raises ValueError listing the valid ones; a SocketCAN
device that cannot be opened raises :class:`CanBusUnavailableError` saying whether the kernel
lacks CAN support or the device is missing, and how to create a vcan device.
"""

from __future__ import annotations

import errno
import os
import socket
from typing import Any

import can

__all__ = ["INTERFACES", "CanBusUnavailableError", "open_bus", "socketcan_available"]

INTERFACES: tuple[str, ...] = ("socketcan", "virtual", "zenoh")

_VCAN_HINT = (
    "on a lab machine: sudo modprobe vcan && sudo ip link add dev {ch} type vcan && sudo ip link set up {ch}; "
    "without kernel CAN support use interface='zenoh'"
)


class CanBusUnavailableError(can.CanInitializationError):
    """The requested CAN backend or device does not exist on this machine."""


def _kernel_has_can() -> bool:
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (AttributeError, OSError):
        return False
    s.close()
    return True


def socketcan_available(channel: str) -> tuple[bool, str]:
    """``(True, "")`` if SocketCAN device ``channel`` exists, else ``(False, why not)``."""
    if not _kernel_has_can():
        return False, "this kernel has no SocketCAN support (AF_CAN sockets unavailable: can/can_raw modules missing)"
    if not os.path.exists(f"/sys/class/net/{channel}"):
        return False, f"network device {channel!r} does not exist"
    return True, ""


def _open_socketcan(channel: str, kwargs: dict[str, Any]) -> can.BusABC:
    ok, why = socketcan_available(channel)
    if not ok:
        raise CanBusUnavailableError(f"cannot open socketcan {channel!r}: {why}; " + _VCAN_HINT.format(ch=channel))
    try:
        return can.Bus(interface="socketcan", channel=channel, **kwargs)
    except OSError as e:
        if e.errno == errno.EAFNOSUPPORT:
            why = "this kernel has no SocketCAN support"
        elif e.errno in (errno.ENODEV, errno.ENXIO):
            why = f"network device {channel!r} does not exist"
        elif e.errno == errno.ENETDOWN:
            why = f"device {channel!r} is down (sudo ip link set up {channel})"
        else:
            why = f"{os.strerror(e.errno) if e.errno else e}"
        raise CanBusUnavailableError(f"cannot open socketcan {channel!r}: {why}; " + _VCAN_HINT.format(ch=channel)) from e


def open_bus(interface: str, channel: str, **kwargs: Any) -> can.BusABC:
    """A python-can bus of backend ``interface`` on ``channel``; ``kwargs`` go to the backend.

    For ``zenoh``: ``connect=[...]``, ``listen=[...]``, ``zenoh_config=...``, ``mode=...``
    (see :class:`drivers.can.zenoh_bus.ZenohCanBus`).
    """
    if interface not in INTERFACES:
        raise ValueError(f"unknown CAN interface {interface!r}; valid: {', '.join(INTERFACES)}")
    kwargs.setdefault("ignore_config", True)
    if interface == "socketcan":
        return _open_socketcan(channel, kwargs)
    if interface == "virtual":
        return can.Bus(interface="virtual", channel=channel, **kwargs)
    try:
        return can.Bus(interface="zenoh", channel=channel, **kwargs)
    except can.CanInterfaceNotImplementedError as e:
        raise CanBusUnavailableError(
            "python-can has no 'zenoh' interface: the pts-rig package (its can.interface entry point) "
            "is not installed in this environment; run `pip install -e .`"
        ) from e
