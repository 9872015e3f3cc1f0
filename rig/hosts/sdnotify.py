"""systemd service notification (``sd_notify``), without dependencies.

The protocol is one datagram of ``KEY=VALUE`` lines sent to the AF_UNIX socket named in
``NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace). The units in
``deploy/systemd`` are ``Type=notify`` with ``WatchdogSec=``, so a service must:

* call :meth:`Notifier.ready` once it is really serving (Zenoh session open, publishers and
  subscribers declared, hardware opened), not at process start;
* ping :meth:`Notifier.watchdog` from its **control tick**, not from a helper thread, at least
  every half :attr:`Notifier.watchdog_period_s`: a thread that pings on its own keeps a hung loop
  alive (the same blind spot as a Zenoh liveliness token), while a ping from the loop makes
  systemd kill and restart a stalled service. :meth:`Notifier.watchdog_due` rate-limits the pings
  so calling it every 1 ms tick costs one clock read;
* call :meth:`Notifier.stopping` when it starts shutting down (SIGTERM).

Outside systemd (``NOTIFY_SOCKET`` unset: tests, a shell) every call is a cheap no-op. A send
error never reaches the caller: a control loop must not die because systemd went away; the error
is counted in :attr:`Notifier.send_errors` and the last one kept in :attr:`Notifier.last_error`.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping

__all__ = ["Notifier"]


class Notifier:
    """Talks to systemd through ``NOTIFY_SOCKET``; a no-op when it is unset.

    ``environ`` defaults to :data:`os.environ` and is read once, here. With ``unset_environment``
    the notify and watchdog variables are removed from ``os.environ`` so that child processes
    (which systemd did not start) do not ping on this service's behalf.
    """

    def __init__(self, environ: Mapping[str, str] | None = None, *, unset_environment: bool = False,
                 clock=time.monotonic) -> None:
        env = os.environ if environ is None else environ
        self._clock = clock
        self.send_errors = 0
        self.last_error: OSError | None = None
        self._sock: socket.socket | None = None
        self._addr: str | bytes | None = _address(env.get("NOTIFY_SOCKET", ""))
        self._watchdog_s = _watchdog_period(env)
        self._next_ping = 0.0
        if self._addr is not None:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            except OSError as exc:  # e.g. AF_UNIX forbidden by a seccomp/RestrictAddressFamilies setup
                self._error(exc)
                self._addr = None
        if unset_environment and environ is None:
            for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(key, None)

    @property
    def enabled(self) -> bool:
        """True when there is a notify socket to talk to."""
        return self._sock is not None

    @property
    def watchdog_period_s(self) -> float | None:
        """systemd's watchdog timeout in seconds (``WatchdogSec=``), or None if there is none.

        None too when ``WATCHDOG_PID`` names another process: the watchdog is then not ours.
        """
        return self._watchdog_s

    # -- the protocol -------------------------------------------------------------------------

    def notify(self, *fields: str) -> bool:
        """Send ``fields`` (``"READY=1"``, ...) as one datagram. True if it was sent."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto("\n".join(fields).encode("utf-8", "replace"), self._addr)
            return True
        except OSError as exc:  # socket gone, queue full, EPERM: count it, never raise
            self._error(exc)
            return False

    def ready(self, status: str | None = None) -> bool:
        """The service is up. Carries the main PID so that a Python wrapper process is harmless."""
        fields = ["READY=1", f"MAINPID={os.getpid()}"]
        if status is not None:
            fields.append(_status(status))
        return self.notify(*fields)

    def reloading(self) -> bool:
        """Reloading configuration; call :meth:`ready` when done. systemd >= 253 wants a timestamp."""
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.notify("RELOADING=1", f"MONOTONIC_USEC={usec}")

    def stopping(self, status: str | None = None) -> bool:
        """Shutting down (after SIGTERM): systemd then waits up to ``TimeoutStopSec=``."""
        fields = ["STOPPING=1"]
        if status is not None:
            fields.append(_status(status))
        return self.notify(*fields)

    def status(self, text: str) -> bool:
        """One line shown by ``systemctl status`` (newlines are flattened)."""
        return self.notify(_status(text))

    def watchdog(self) -> bool:
        """Ping the watchdog now (``WATCHDOG=1``)."""
        if self._sock is None:
            return False
        self._next_ping = self._clock() + (self._watchdog_s or 0.0) / 2.0
        return self.notify("WATCHDOG=1")

    def watchdog_due(self) -> bool:
        """Ping if half a watchdog period has passed since the last ping; cheap to call every tick.

        Returns True when a ping was sent.
        """
        if self._sock is None or self._watchdog_s is None:
            return False
        if self._clock() < self._next_ping:
            return False
        return self.watchdog()

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _error(self, exc: OSError) -> None:
        self.send_errors += 1
        self.last_error = exc


def _address(value: str) -> str | bytes | None:
    """``/path`` -> the path; ``@name`` -> abstract address (leading NUL); anything else -> None."""
    if len(value) < 2:
        return None
    if value[0] == "@":
        return b"\0" + value[1:].encode()
    if value[0] == "/":
        return value
    return None  # systemd also accepts vsock:... (VMs); not used here


def _watchdog_period(env: Mapping[str, str]) -> float | None:
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    return usec / 1e6


def _status(text: str) -> str:
    return "STATUS=" + " ".join(str(text).split())
