"""Bus backends by name: SocketCAN on vcan0 (lab machines only), virtual, and clear failures.

The vcan0 test needs a kernel with CAN support and the device set up::

    sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0

It is skipped, with the reason, where that is missing (as on the CI/dev VMs: no vcan module).
"""

from __future__ import annotations

import can
import pytest

from drivers.can.bus import (
    INTERFACES,
    CanBusUnavailableError,
    open_bus,
    socketcan_available,
)
from drivers.can.codec import CanCodec

VCAN = "vcan0"
_vcan_ok, _vcan_why = socketcan_available(VCAN)
needs_vcan = pytest.mark.skipif(not _vcan_ok, reason=f"no SocketCAN {VCAN}: {_vcan_why}")


@needs_vcan
def test_vcan0_carries_codec_frames_between_two_socketcan_buses() -> None:
    tx_bus = open_bus("socketcan", VCAN)
    rx_bus = open_bus("socketcan", VCAN)
    tx, rx = CanCodec(), CanCodec()
    try:
        for i in range(100):
            tx_bus.send(tx.encode("GyroRate", rate_x=i * 1e-4, rate_y=-i * 1e-4, status=0))
        got = []
        for _ in range(100):
            msg = rx_bus.recv(1.0)
            assert msg is not None, f"only {len(got)} of 100 frames arrived"
            got.append(rx.decode(msg))
    finally:
        tx_bus.shutdown()
        rx_bus.shutdown()
    assert got[-1][1]["rate_x"] == pytest.approx(99e-4, abs=1e-6)
    assert rx.lost_frames("GyroRate") == 0 and not rx.rejected


def test_opening_a_missing_socketcan_device_says_what_is_missing() -> None:
    with pytest.raises(CanBusUnavailableError) as exc:
        open_bus("socketcan", "vcannope9")
    text = str(exc.value)
    assert "vcannope9" in text
    assert ("does not exist" in text) or ("no SocketCAN support" in text)
    assert "ip link add" in text  # says how to fix it
    assert isinstance(exc.value, can.CanError)


def test_an_unknown_interface_is_refused_listing_the_valid_ones() -> None:
    with pytest.raises(ValueError) as exc:
        open_bus("udp_multicast", "rig")
    for name in INTERFACES:
        assert name in str(exc.value)


def test_the_virtual_backend_carries_codec_frames_within_a_process() -> None:
    channel = "pts-test-virtual"
    a, b = open_bus("virtual", channel), open_bus("virtual", channel)
    tx, rx = CanCodec(), CanCodec()
    try:
        a.send(tx.encode("TargetSetpoint", x=1e-3, y=-2e-3))
        msg = b.recv(1.0)
        assert msg is not None
        name, values = rx.decode(msg)
        assert a.recv(0) is None  # no echo of own frames
    finally:
        a.shutdown()
        b.shutdown()
    assert name == "TargetSetpoint"
    assert values["x"] == pytest.approx(1e-3, abs=1e-7) and values["y"] == pytest.approx(-2e-3, abs=1e-7)
