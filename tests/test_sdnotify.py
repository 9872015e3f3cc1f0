"""rig.sdnotify against a real AF_UNIX datagram socket standing in for systemd's NOTIFY_SOCKET."""

from __future__ import annotations

import os
import socket
import tempfile
import uuid
from pathlib import Path

import pytest

from rig.hosts.sdnotify import Notifier


def _recv_all(sock: socket.socket) -> list[bytes]:
    out = []
    sock.settimeout(0.5)  # datagrams on a local socket are there at once; this only bounds a failure
    try:
        while True:
            out.append(sock.recv(4096))
            sock.settimeout(0.05)
    except (TimeoutError, socket.timeout):
        return out


@pytest.fixture
def fs_socket():
    # A short directory: AF_UNIX paths are limited to 108 bytes, pytest's tmp_path can be longer.
    with tempfile.TemporaryDirectory(prefix="sdn") as d:
        path = str(Path(d) / "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        try:
            yield path, sock
        finally:
            sock.close()


@pytest.fixture
def abstract_socket():
    name = f"pts-rig-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)  # the abstract namespace: no file, gone with the socket
    try:
        yield "@" + name, sock
    finally:
        sock.close()


def test_protocol_messages_on_a_filesystem_socket(fs_socket, monkeypatch):
    path, sock = fs_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    n = Notifier()  # reads os.environ, as a service started by systemd does
    assert n.enabled
    assert n.watchdog_period_s == pytest.approx(2.0)
    assert n.ready()
    assert n.watchdog()
    assert n.status("tracking\nlocked")
    assert n.reloading()
    assert n.stopping()
    got = _recv_all(sock)
    assert got[0] == f"READY=1\nMAINPID={os.getpid()}".encode()
    assert got[1] == b"WATCHDOG=1"
    assert got[2] == b"STATUS=tracking locked"  # one line: a newline would start a new field
    assert got[3].startswith(b"RELOADING=1\nMONOTONIC_USEC=")
    assert got[4] == b"STOPPING=1"
    assert len(got) == 5 and n.send_errors == 0


def test_abstract_socket(abstract_socket):
    addr, sock = abstract_socket
    n = Notifier({"NOTIFY_SOCKET": addr})
    assert n.enabled and n.watchdog_period_s is None
    assert n.ready(status="up") and n.watchdog()
    assert _recv_all(sock) == [f"READY=1\nMAINPID={os.getpid()}\nSTATUS=up".encode(), b"WATCHDOG=1"]


def test_watchdog_pid_decides_whose_watchdog_it_is():
    sock = "/run/nonexistent/notify"
    assert Notifier({"NOTIFY_SOCKET": sock, "WATCHDOG_USEC": "500000",
                     "WATCHDOG_PID": str(os.getpid())}).watchdog_period_s == pytest.approx(0.5)
    # a watchdog meant for another process (e.g. inherited from a parent) is not ours to ping
    assert Notifier({"NOTIFY_SOCKET": sock, "WATCHDOG_USEC": "500000",
                     "WATCHDOG_PID": str(os.getpid() + 1)}).watchdog_period_s is None
    assert Notifier({"NOTIFY_SOCKET": sock, "WATCHDOG_USEC": "junk"}).watchdog_period_s is None
    assert Notifier({"NOTIFY_SOCKET": sock, "WATCHDOG_USEC": "0"}).watchdog_period_s is None


def test_watchdog_due_pings_at_half_the_period(fs_socket):
    path, sock = fs_socket
    now = [100.0]
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"}, clock=lambda: now[0])
    sent = 0
    for _ in range(3001):  # 3 s of a 1 kHz control tick
        sent += n.watchdog_due()
        now[0] += 0.001
    assert sent == 4  # t = 0, 1, 2, 3 s: every half period, never more often
    assert len(_recv_all(sock)) == 4


def test_noop_without_notify_socket(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    n = Notifier()
    assert not n.enabled
    assert not any((n.ready(), n.watchdog(), n.watchdog_due(), n.status("x"), n.reloading(), n.stopping()))
    assert n.send_errors == 0
    for bad in ("", "@", "relative/path", "vsock:2:1234"):
        assert not Notifier({"NOTIFY_SOCKET": bad}).enabled


def test_send_error_is_counted_not_raised():
    with tempfile.TemporaryDirectory(prefix="sdn") as d:
        n = Notifier({"NOTIFY_SOCKET": str(Path(d) / "nobody-listens")})
        assert n.enabled
        assert n.ready() is False and n.watchdog() is False
        assert n.send_errors == 2 and isinstance(n.last_error, OSError)


def test_unset_environment_keeps_children_from_pinging(fs_socket, monkeypatch):
    path, _ = fs_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    n = Notifier(unset_environment=True)
    assert n.enabled and n.watchdog_period_s == pytest.approx(1.0)
    assert "NOTIFY_SOCKET" not in os.environ and "WATCHDOG_USEC" not in os.environ
