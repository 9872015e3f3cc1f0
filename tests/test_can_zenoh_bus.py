"""ZenohCanBus: a CAN bus shared over Zenoh on loopback, opened through python-can's entry point.

Every session here has multicast scouting off and explicit tcp/127.0.0.1 endpoints on a port
picked free by the OS. Every wait is bounded.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from importlib.metadata import entry_points

import can
import pytest
import zenoh

from drivers.can.bus import open_bus
from drivers.can.codec import CanCodec
from drivers.can.zenoh_bus import (
    HEADER_SIZE,
    ZenohCanBus,
    default_zenoh_config,
    encode_frame,
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def recv_n(bus: can.BusABC, n: int, timeout: float) -> list[can.Message]:
    """Up to ``n`` frames, stopping at ``timeout`` seconds in total."""
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while len(out) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        msg = bus.recv(left)
        if msg is not None:
            out.append(msg)
    return out


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def pair(endpoint: str) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """Two buses on one channel, opened the way a service would: can.Bus(interface="zenoh")."""
    channel = f"test{free_port()}"
    a = can.Bus(interface="zenoh", channel=channel, listen=[endpoint], ignore_config=True)
    b = can.Bus(interface="zenoh", channel=channel, connect=[endpoint], ignore_config=True)
    try:
        assert a.wait_for_peers(5.0) and b.wait_for_peers(5.0), "peers did not discover each other"
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


def test_the_zenoh_interface_is_the_installed_entry_point(pair) -> None:
    (ep,) = [e for e in entry_points(group="can.interface") if e.name == "zenoh"]
    assert ep.value == "drivers.can.zenoh_bus:ZenohCanBus"
    a, b = pair
    assert type(a) is ZenohCanBus and type(b) is ZenohCanBus
    assert a.channel_info.startswith("zenoh CAN bus")


def test_frames_cross_both_ways_with_every_field_intact(pair) -> None:
    a, b = pair
    frames = [
        can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False),
        can.Message(arbitration_id=0x7FF, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDEF0, data=b"", is_extended_id=True),
        can.Message(arbitration_id=0x42, is_extended_id=False, is_remote_frame=True, dlc=6),
        can.Message(arbitration_id=0x0, is_extended_id=False, is_error_frame=True, data=bytes(8)),
    ]
    for src, dst in ((a, b), (b, a)):
        t0 = time.time()
        for f in frames:
            src.send(f)
        got = recv_n(dst, len(frames), 3.0)
        assert len(got) == len(frames)
        for sent, rx in zip(frames, got):
            assert sent.equals(rx, timestamp_delta=None, check_channel=False, check_direction=False)
            assert t0 <= rx.timestamp <= time.time()  # the sender's send time
            assert rx.is_rx and rx.channel == src.channel


def test_own_frames_are_not_echoed_back(pair) -> None:
    a, b = pair
    a.send(can.Message(arbitration_id=0x10, data=b"\xaa", is_extended_id=False))
    assert b.recv(2.0) is not None
    assert a.recv(0.1) is None


def test_a_bus_with_exact_filters_subscribes_to_those_ids_only(pair, endpoint: str) -> None:
    """Like a controller's acceptance filters: a bus that reads two ids never receives the rest
    (the rest is not even delivered to its process), and the senders' per-id sequence numbers
    show no loss."""
    a, b = pair
    b.set_filters([{"can_id": 0x10, "can_mask": 0x7FF}, {"can_id": 0x20, "can_mask": 0x7FF}])
    time.sleep(0.3)   # the new subscriptions reach the sender
    for i in range(300):
        a.send(can.Message(arbitration_id=(0x10, 0x20, 0x30)[i % 3], data=bytes([i % 256]), is_extended_id=False))
    got = recv_n(b, 200, 5.0)
    assert sorted({m.arbitration_id for m in got}) == [0x10, 0x20] and len(got) == 200
    assert b.recv(0.2) is None and b.received == 200 and b.lost == 0


def test_python_can_filters_apply(pair) -> None:
    a, b = pair
    b.set_filters([{"can_id": 0x110, "can_mask": 0x7F0, "extended": False}])
    for arb in (0x100, 0x110, 0x11F, 0x120, 0x115):
        a.send(can.Message(arbitration_id=arb, data=b"", is_extended_id=False))
    assert [m.arbitration_id for m in recv_n(b, 3, 3.0)] == [0x110, 0x11F, 0x115]
    assert b.recv(0.05) is None


def test_a_burst_of_5000_frames_arrives_complete_and_in_order(pair) -> None:
    a, b = pair
    n = 5000
    t0 = time.perf_counter()
    for i in range(n):
        a.send(can.Message(arbitration_id=0x100 + (i % 7), data=i.to_bytes(4, "little") + bytes(4), is_extended_id=False))
    got = recv_n(b, n, 5.0)
    elapsed = time.perf_counter() - t0
    assert [int.from_bytes(m.data[:4], "little") for m in got] == list(range(n))
    assert [m.arbitration_id for m in got[:8]] == [0x100, 0x101, 0x102, 0x103, 0x104, 0x105, 0x106, 0x100]
    assert b.lost == 0 and not b.rejected
    assert elapsed < 5.0, f"5000 frames took {elapsed:.2f} s"


def test_polling_with_timeout_zero_gets_every_frame_in_order_without_a_thread_of_its_own(pair) -> None:
    a, b = pair
    n = 2000
    for i in range(n):
        a.send(can.Message(arbitration_id=0x300, data=i.to_bytes(2, "little"), is_extended_id=False))
    got: list[int] = []
    deadline = time.monotonic() + 5.0
    while len(got) < n and time.monotonic() < deadline:  # a service's tick loop
        while (msg := b.recv(timeout=0)) is not None:
            got.append(int.from_bytes(msg.data, "little"))
        time.sleep(0.001)
    assert got == list(range(n))
    threads = threading.active_count()
    # A blocking recv afterwards: order and content carry on, and no thread is started for it.
    a.send(can.Message(arbitration_id=0x300, data=n.to_bytes(2, "little"), is_extended_id=False))
    msg = b.recv(2.0)
    assert msg is not None and int.from_bytes(msg.data, "little") == n
    assert threading.active_count() == threads


def test_a_slow_reader_with_a_tiny_queue_loses_nothing(endpoint: str) -> None:
    channel, n = f"slow{free_port()}", 20000
    fast = can.Bus(interface="zenoh", channel=channel, listen=[endpoint], ignore_config=True)
    slow = can.Bus(interface="zenoh", channel=channel, connect=[endpoint], rx_queue_size=64, ignore_config=True)
    try:
        assert fast.wait_for_peers(5.0) and slow.wait_for_peers(5.0)

        def blast() -> None:
            for i in range(n):
                fast.send(can.Message(arbitration_id=0x200, data=i.to_bytes(4, "little"), is_extended_id=False))

        sender = threading.Thread(target=blast, daemon=True)
        sender.start()
        time.sleep(0.3)  # the reader sleeps while 300x its 64-frame queue is sent
        got = recv_n(slow, n, 10.0)
        sender.join(5.0)
        assert not sender.is_alive()
    finally:
        fast.shutdown()
        slow.shutdown()
    assert [int.from_bytes(m.data, "little") for m in got] == list(range(n))
    assert slow.lost == 0


def test_shutdown_from_another_thread_ends_a_blocking_recv(endpoint: str) -> None:
    bus = can.Bus(interface="zenoh", channel="blocking", listen=[endpoint], ignore_config=True)
    outcome: list[BaseException | None] = []

    def wait_forever() -> None:
        try:
            bus.recv()
            outcome.append(None)
        except can.CanOperationError as e:
            outcome.append(e)

    waiter = threading.Thread(target=wait_forever, daemon=True)
    waiter.start()
    time.sleep(0.05)
    bus.shutdown()
    waiter.join(2.0)
    assert not waiter.is_alive()
    assert outcome and isinstance(outcome[0], can.CanOperationError)


def test_garbage_on_the_bus_key_is_counted_and_skipped_not_raised(pair, endpoint: str) -> None:
    b, _ = pair  # b is the bus listening on `endpoint`; the injector talks to it alone
    good = can.Message(arbitration_id=0x321, data=b"\x05", is_extended_id=False)
    valid = encode_frame(good, sender=1, seq=0, timestamp=time.time())
    garbage = {
        "short": [b"", b"\x00", valid[: HEADER_SIZE - 1]],
        "bad_magic": [b"\x00" + valid[1:]],
        "bad_version": [valid[:1] + b"\x09" + valid[2:]],
        "bad_flags": [valid[:2] + b"\x80" + valid[3:]],
        "bad_id": [encode_frame(can.Message(arbitration_id=0x800, data=b"", is_extended_id=False), 1, 0, 0.0)],
        "bad_dlc": [valid + b"\x00", valid[:3] + b"\x09" + valid[4:]],
        "fd_on_classic_bus": [encode_frame(can.Message(arbitration_id=1, data=bytes(12), is_fd=True, is_extended_id=False), 1, 0, 0.0)],
        "bad_timestamp": [encode_frame(good, 1, 0, float("nan"))],
    }
    cfg = default_zenoh_config(connect=[endpoint], listen=())
    with zenoh.open(cfg) as raw:
        pub = raw.declare_publisher(b.frame_key(0x321), congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 5.0
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.002)
        for payloads in garbage.values():
            for p in payloads:
                pub.put(p)
        pub.put(encode_frame(good, sender=2, seq=0, timestamp=time.time()))
        msg = b.recv(3.0)
    assert msg is not None and msg.arbitration_id == 0x321 and bytes(msg.data) == b"\x05"
    assert dict(b.rejected) == {reason: len(p) for reason, p in garbage.items()}
    assert b.recv(0.05) is None


def test_a_sequence_gap_from_a_sender_is_counted_as_lost(pair, endpoint: str) -> None:
    b, _ = pair
    frame = can.Message(arbitration_id=0x55, data=b"", is_extended_id=False)
    with zenoh.open(default_zenoh_config(connect=[endpoint], listen=())) as raw:
        pub = raw.declare_publisher(b.frame_key(0x55), congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 5.0
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.002)
        for seq in (10, 11, 14, 15):  # 12 and 13 never sent
            pub.put(encode_frame(frame, sender=77, seq=seq, timestamp=time.time()))
        assert len(recv_n(b, 4, 3.0)) == 4
    assert b.lost == 2


def test_three_buses_that_connect_to_one_listener_all_hear_each_other(pair, endpoint: str) -> None:
    a, b = pair
    c = can.Bus(interface="zenoh", channel=a.channel, connect=[endpoint], ignore_config=True)
    try:
        assert all(bus.wait_for_peers(5.0, count=2) for bus in (a, b, c)), "mesh did not form"
        for i, bus in enumerate((a, b, c)):
            bus.send(can.Message(arbitration_id=0x10 + i, data=b"", is_extended_id=False))
        heard = {name: sorted(m.arbitration_id for m in recv_n(bus, 2, 3.0)) for name, bus in zip("abc", (a, b, c))}
    finally:
        c.shutdown()
    assert heard == {"a": [0x11, 0x12], "b": [0x10, 0x12], "c": [0x10, 0x11]}


def test_recv_times_out_with_none_within_bounds(pair) -> None:
    a, _ = pair
    t0 = time.perf_counter()
    assert a.recv(0.05) is None
    assert 0.045 <= time.perf_counter() - t0 < 0.5
    t0 = time.perf_counter()
    assert a.recv(0) is None
    assert time.perf_counter() - t0 < 0.05


@pytest.mark.parametrize(
    "msg",
    [
        can.Message(arbitration_id=0x800, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x20000000, data=b"", is_extended_id=True),
        can.Message(arbitration_id=0x1, data=bytes(8), dlc=4, is_extended_id=False),
        can.Message(arbitration_id=0x1, data=bytes(12), is_fd=True, is_extended_id=False),
    ],
    ids=["std_id_too_big", "ext_id_too_big", "dlc_mismatch", "fd_on_classic"],
)
def test_send_refuses_frames_no_controller_could_send(pair, msg: can.Message) -> None:
    a, _ = pair
    with pytest.raises(ValueError):
        a.send(msg)
    assert a.sent == 0


def test_codec_frames_travel_over_the_bus(pair) -> None:
    a, b = pair
    tx, rx = CanCodec(), CanCodec()
    for i in range(50):
        a.send(tx.encode("GyroRate", rate_x=i * 1e-3, rate_y=-i * 1e-3, status=0))
    got = [rx.decode(m) for m in recv_n(b, 50, 3.0)]
    assert [name for name, _ in got] == ["GyroRate"] * 50
    assert got[-1][1]["rate_x"] == pytest.approx(0.049, abs=1e-6)
    assert rx.lost_frames("GyroRate") == 0


def test_shutdown_is_idempotent_and_the_bus_refuses_use_afterwards(endpoint: str) -> None:
    bus = can.Bus(interface="zenoh", channel="solo", listen=[endpoint], ignore_config=True)
    bus.shutdown()
    bus.shutdown()
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False))
    with pytest.raises(can.CanOperationError):
        bus.recv(0)


def test_unknown_arguments_are_refused_but_generic_python_can_ones_ignored(endpoint: str) -> None:
    with pytest.raises(TypeError, match="conect"):
        can.Bus(interface="zenoh", channel="x", conect=[endpoint], ignore_config=True)
    bus = can.Bus(interface="zenoh", channel="x", listen=[endpoint], bitrate=1_000_000, ignore_config=True)
    bus.shutdown()


def test_default_config_disables_multicast_and_listens_on_loopback_only() -> None:
    cfg = default_zenoh_config(connect=["tcp/127.0.0.1:7447"])
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(default_zenoh_config(listen=()).get_json("listen/endpoints")) == []
    assert json.loads(default_zenoh_config(mode="client").get_json("listen/endpoints")) == []
    with pytest.raises(ValueError):
        default_zenoh_config(connect=["127.0.0.1:7447"])


def test_of_two_peers_that_gossip_finds_only_one_dials_the_other() -> None:
    """One link a pair (two, one dialed from each end, can stay split after a one-sided lease
    expiry: eclipse-zenoh/zenoh#2806)."""
    strategy = json.loads(default_zenoh_config().get_json("scouting/gossip/autoconnect_strategy"))
    assert strategy["peer"]["to_peer"] == "greater-zid"


def test_a_passed_config_has_multicast_scouting_forced_off(tmp_path) -> None:
    # Checked on the config transform only: no session is ever opened with multicast switched on.
    from drivers.can.zenoh_bus import _disable_multicast, _load_config

    on = "true"
    text = '{mode: "peer", scouting: {multicast: {enabled: %s}}}' % on
    path = tmp_path / "z.json5"
    path.write_text(text)
    for given in (zenoh.Config.from_json5(text), text, str(path), path):
        cfg = _load_config(given)
        _disable_multicast(cfg)
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    with pytest.raises(ValueError):
        _load_config(str(tmp_path / "missing.json5"))


def test_open_bus_zenoh_goes_through_python_can(endpoint: str) -> None:
    bus = open_bus("zenoh", "viaopen", listen=[endpoint])
    try:
        assert isinstance(bus, ZenohCanBus) and bus.key == "can/viaopen"
    finally:
        bus.shutdown()


def test_peers_counts_buses_joining_and_leaving(pair, endpoint: str) -> None:
    a, b = pair
    assert a.peers() == 1
    c = can.Bus(interface="zenoh", channel=a.channel, connect=[endpoint], ignore_config=True)
    try:
        assert a.wait_for_peers(5.0, count=2)
    finally:
        c.shutdown()
    deadline = time.monotonic() + 5.0
    while a.peers() != 1 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert a.peers() == 1


FORGETFUL = textwrap.dedent(
    """
    import sys, can
    bus = can.Bus(interface="zenoh", channel="forgot", listen=[sys.argv[1]], ignore_config=True)
    if sys.argv[2] == "blocking":
        bus.recv(0.01)  # starts the reader thread
    print("bye")  # no shutdown: the atexit hook must close the bus, and the process must end
    """
)


@pytest.mark.parametrize("mode", ["polling", "blocking"])
def test_a_process_that_never_shuts_its_bus_down_still_exits(endpoint: str, mode: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", FORGETFUL, endpoint, mode], capture_output=True, text=True, timeout=20
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "bye"


CHILD = textwrap.dedent(
    """
    import sys, time, can
    from drivers.can.codec import CanCodec
    endpoint, channel, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    bus = can.Bus(interface="zenoh", channel=channel, connect=[endpoint], ignore_config=True)
    rx, tx = CanCodec(), CanCodec()
    try:
        if not bus.wait_for_peers(10.0):
            sys.exit("no peer")
        bus.send(tx.encode("Status_MotorDriver", code=0, count=0, severity=0))  # ready
        deadline = time.monotonic() + 15.0
        done = 0
        while done < n and time.monotonic() < deadline:
            msg = bus.recv(0.5)
            if msg is None:
                continue
            name, v = rx.decode(msg)
            if name == "MotorCommand":
                # Play a motor driver that reports back what it was told, as a mirror angle.
                bus.send(tx.encode("MirrorAngle", angle_x=v["drive_x"] / 100, angle_y=v["drive_y"] / 100))
                done += 1
        print(done, rx.lost_frames("MotorCommand"), bus.lost, sum(bus.rejected.values()))
    finally:
        bus.shutdown()
    """
)


def test_two_processes_share_the_bus(endpoint: str) -> None:
    channel, n = f"xproc{free_port()}", 500
    bus = can.Bus(interface="zenoh", channel=channel, listen=[endpoint], ignore_config=True)
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, endpoint, channel, str(n)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    tx, rx = CanCodec(), CanCodec()
    try:
        ready = bus.recv(15.0)
        assert ready is not None, "child never came up"
        assert rx.decode(ready)[0] == "Status_MotorDriver"
        replies: list[dict] = []
        for i in range(n):
            bus.send(tx.encode("MotorCommand", drive_x=(i % 200) * 0.05, drive_y=-(i % 100) * 0.1, enable=1))
            if i % 50 == 49:  # keep a bounded window in flight
                replies += [rx.decode(m)[1] for m in recv_n(bus, i + 1 - len(replies), 5.0)]
        replies += [rx.decode(m)[1] for m in recv_n(bus, n - len(replies), 5.0)]
        out, err = child.communicate(timeout=15.0)
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate(timeout=5.0)
        bus.shutdown()
    assert child.returncode == 0, err
    assert out.split() == [str(n), "0", "0", "0"]
    assert len(replies) == n
    for i, r in enumerate(replies):
        assert r["angle_x"] == pytest.approx((i % 200) * 0.05 / 100, abs=1e-7)
        assert r["angle_y"] == pytest.approx(-(i % 100) * 0.1 / 100, abs=1e-7)
    assert rx.lost_frames("MirrorAngle") == 0


def test_a_listener_gets_every_frame_in_order_on_zenohs_thread_and_recv_then_refuses(pair) -> None:
    """A sensor-triggered service (the servo) takes frames on Zenoh's receive thread: two thread
    handoffs fewer per frame."""
    a, b = pair
    got: list[can.Message] = []
    done = threading.Event()

    def on_frame(msg: can.Message) -> None:
        got.append(msg)
        if len(got) == 1000:
            done.set()

    b.set_listener(on_frame)
    time.sleep(0.2)   # the new subscriber reaches the peer
    for i in range(1000):
        a.send(can.Message(arbitration_id=0x110, data=i.to_bytes(2, "little"), is_extended_id=False))
    assert done.wait(5.0), f"{len(got)} of 1000 frames"
    assert [int.from_bytes(m.data, "little") for m in got] == list(range(1000)) and b.lost == 0
    with pytest.raises(can.CanOperationError, match="listener"):
        b.recv(timeout=0)


def _frame(arb: int, i: int = 0) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=False, data=bytes([i & 0xFF, 1, 2]))


def _wait_for(wake, got: list, n: int, bound_s: float = 20.0) -> None:
    deadline = time.monotonic() + bound_s
    while len(got) < n and time.monotonic() < deadline:
        wake.wait(0.5)
        wake.clear()


def test_a_fifo_wake_hands_its_frames_to_the_waiting_thread_once_each_in_order(pair) -> None:
    """The frame a loop waits for comes through the FIFO to the thread that waits (no callback on
    Zenoh's thread): each one exactly once, in order, counted like any other; other ids stay with
    the listener."""
    a, b = pair
    a.set_filters([{"can_id": 0x123, "can_mask": 0x7FF}, {"can_id": 0x124, "can_mask": 0x7FF}])
    got, threads, heard = [], set(), []
    wake = a.fifo_wake(0x123, lambda msg: (got.append(msg.data[0]), threads.add(threading.get_ident())))
    a.set_listener(lambda msg: (heard.append(msg.arbitration_id), wake.set()))
    assert wake is not None
    time.sleep(0.3)                                      # the new subscription reaches b
    for i in range(100):
        b.send(_frame(0x123, i))
    b.send(_frame(0x124))
    _wait_for(wake, got, 100)
    deadline = time.monotonic() + 10
    while not heard and time.monotonic() < deadline:
        time.sleep(0.01)
    wake.wait(0.05)                                      # nothing more comes: no frame twice
    assert got == list(range(100)) and threads == {threading.get_ident()}
    assert heard == [0x124] and a.received == 101 and a.lost == 0


def test_a_fifo_wake_waits_like_an_event_set_ends_it_and_a_timeout_ends_it_no_sooner(pair) -> None:
    a, _ = pair
    a.set_filters([{"can_id": 0x123, "can_mask": 0x7FF}])
    wake = a.fifo_wake(0x123, lambda msg: None)
    assert not wake.is_set()
    t0 = time.monotonic()
    assert wake.wait(0.05) is True                       # a timeout: not before it is due
    assert time.monotonic() - t0 >= 0.05
    threading.Timer(0.1, wake.set).start()               # set() from another thread ends a wait
    t0 = time.monotonic()
    wake.wait(30.0)
    assert wake.is_set() and time.monotonic() - t0 < 30.0
    t0 = time.monotonic()
    wake.wait(30.0)                                      # while set: at once
    assert time.monotonic() - t0 < 5.0
    wake.clear()
    assert not wake.is_set()
    # The alarm sleeps towards the 30 s deadline of the wait set() ended: a shorter timeout now is
    # kept all the same (the alarm is told of the earlier deadline), and not before it is due.
    t0 = time.monotonic()
    wake.wait(0.2)
    assert 0.2 <= time.monotonic() - t0 < 20.0


def test_no_fifo_wake_where_the_frames_would_also_come_the_other_way(pair) -> None:
    """Filters wider than exact ids subscribe to the whole channel: a FIFO for one id would get
    its frames twice, so there is none (the loop keeps its Event); nor on a bus without FIFOs."""
    from drivers.can.links import CanInput, CanPort

    a, _ = pair
    a.set_filters([{"can_id": 0x100, "can_mask": 0x700}])
    assert a.fifo_wake(0x123, lambda msg: None) is None
    port = CanPort("virtual", f"nofifo{free_port()}")
    try:
        assert CanInput(port, "GyroRate", ("rate_x", "rate_y"), wake=True, paces=True).waker() is None
    finally:
        port.close()
