"""Clocks of a distributed rig: the wall clock, or the virtual bench's clock (``services.clock``).

Nodes never read a clock; their host passes them the time. Which time, is the rig's choice:

* ``wall`` (real hardware in the lab): CLOCK_REALTIME, the same across processes (NTP/PTP
  across hosts). The plant runs whatever the software does.
* ``bench`` (virtual hardware): the virtual bench's time, like ROS's ``/clock`` with
  ``use_sim_time`` or PX4's lockstep SITL. The bench runs its physics on the wall clock but
  *pauses* it (:class:`BenchClock`) whenever its own process was descheduled for longer than a
  few ms, or the servo has not answered the last gyro sample (the loop it closes is stalled):
  a virtual plant that ran on alone through a VM hiccup would open the loop in a way no lab
  bench ever does. It publishes its time on ``bench/clock`` at every wake-up; every other
  service and the trial runner follow it (:class:`FollowedClock`), extrapolating from the last
  tick by at most a few ms, so that a stalled bench freezes the whole virtual world, target
  waveform and command timeouts included.

Latency, jitter and on-time figures are always measured on the wall clock (what the machine
did); :meth:`to_wall` turns a bench-clock stamp back into wall time through the pause history.
"""

from __future__ import annotations

import bisect
import threading
import time

CLOCKS = ("wall", "bench")


class WallClock:
    kind = "wall"
    master = False

    def now(self) -> int | None:
        return time.time_ns()

    def to_wall(self, t_ns: int) -> int:
        return t_ns

    def status(self) -> dict:
        return {"clock": "wall"}


class _PauseHistory:
    """(virtual time, cumulative pause) at each pause: wall = virtual + pause in force then."""

    def __init__(self, size: int = 4096) -> None:
        self.at: list[int] = []
        self.paused: list[int] = []
        self.size = size

    def add(self, virtual_ns: int, paused_ns: int) -> None:
        if self.paused and self.paused[-1] == paused_ns:
            return
        self.at.append(virtual_ns)
        self.paused.append(paused_ns)
        if len(self.at) > self.size:
            del self.at[: self.size // 2], self.paused[: self.size // 2]

    def to_wall(self, t_ns: int) -> int:
        i = bisect.bisect_right(self.at, t_ns) - 1
        return t_ns + (self.paused[i] if i >= 0 else 0)


class BenchClock:
    """The virtual bench's clock: wall time minus every pause.

    The bench host calls :meth:`advance` once per wake-up. The elapsed wall time counts as
    virtual time unless the process was away for more than ``max_gap_ns`` (it was descheduled:
    the plant pauses with it) or ``gate()`` says the loop must wait (the servo has not answered).
    """

    kind = "bench"
    master = True

    def __init__(self, max_gap_ns: int = 5_000_000, gate=None) -> None:
        self.max_gap_ns = max_gap_ns
        self.gate = gate
        self.paused_ns = 0
        self.stalls = 0            # pauses because this process was away
        self.stall_ns = 0
        self.holds = 0             # wake-ups spent waiting for the servo
        self.hold_ns = 0
        self._last_wall: int | None = None
        self._history = _PauseHistory()

    def advance(self, wall_ns: int) -> int:
        if self._last_wall is not None:
            dt = wall_ns - self._last_wall
            if dt > self.max_gap_ns:
                self.stalls += 1
                self.stall_ns += dt
                self.paused_ns += dt
            elif self.gate is not None and not self.gate(wall_ns):
                self.holds += 1
                self.hold_ns += dt
                self.paused_ns += dt
        self._last_wall = wall_ns
        t = wall_ns - self.paused_ns
        self._history.add(t, self.paused_ns)
        return t

    def now(self) -> int | None:
        return time.time_ns() - self.paused_ns if self._last_wall is not None else None

    def to_wall(self, t_ns: int) -> int:
        return self._history.to_wall(t_ns)

    def status(self) -> dict:
        return {"clock": "bench (master)", "paused_ms": self.paused_ns / 1e6, "stalls": self.stalls,
                "stall_ms": self.stall_ns / 1e6, "servo_holds": self.holds, "servo_hold_ms": self.hold_ns / 1e6}


class FollowedClock:
    """Follows the bench's clock ticks: the newest tick, plus the wall time since it arrived, at
    most ``max_ahead_ns`` (so a stalled bench stops everybody's time a few ms later), never
    going backwards. ``now()`` is None until the first tick."""

    kind = "bench"
    master = False

    def __init__(self, max_ahead_ns: int = 2_500_000) -> None:
        self.max_ahead_ns = max_ahead_ns
        self._tick: tuple[int, int] | None = None   # (bench time, local wall time at arrival)
        self._last = 0
        self.ticks = 0
        self.paused_ns = 0
        self._history = _PauseHistory()
        self._lock = threading.Lock()

    def on_tick(self, bench_ns: int, paused_ns: int) -> None:
        """From the clock subscription (Zenoh's thread)."""
        with self._lock:
            self._tick = (bench_ns, time.time_ns())
            self.ticks += 1
            self.paused_ns = paused_ns
            self._history.add(bench_ns, paused_ns)

    def now(self) -> int | None:
        tick = self._tick
        if tick is None:
            return None
        t = tick[0] + min(max(time.time_ns() - tick[1], 0), self.max_ahead_ns)
        if t < self._last:
            return self._last
        self._last = t
        return t

    def to_wall(self, t_ns: int) -> int:
        with self._lock:
            return self._history.to_wall(t_ns)

    def status(self) -> dict:
        return {"clock": "bench", "clock_ticks": self.ticks, "paused_ms": self.paused_ns / 1e6}


class ServoGate:
    """The bench's lockstep with the servo: hold the plant while the newest gyro sample has gone
    unanswered for more than ``grace_ns``; give up after ``give_up_ns`` (no servo on the bus: run
    free until it answers). ``sent()`` and ``answered()`` are called by the CAN links."""

    def __init__(self, grace_ns: int = 1_500_000, give_up_ns: int = 1_000_000_000) -> None:
        self.grace_ns = grace_ns
        self.give_up_ns = give_up_ns
        self._waiting_since: int | None = None
        self._given_up_on: int | None = None
        self.gave_up = 0

    def sent(self, wall_ns: int) -> None:
        if self._waiting_since is None:
            self._waiting_since = wall_ns

    def answered(self) -> None:
        self._waiting_since = None

    def __call__(self, wall_ns: int) -> bool:
        since = self._waiting_since
        if since is None:
            return True
        waited = wall_ns - since
        if waited <= self.grace_ns:
            return True
        if waited > self.give_up_ns:
            if self._given_up_on != since:
                self._given_up_on = since
                self.gave_up += 1
            return True
        return False


def follower_clock(cfg) -> WallClock | FollowedClock:
    """The clock of every service but the bench (and of the trial runner), from ``cfg.services``."""
    if cfg.services.clock == "wall":
        return WallClock()
    # Ahead of the newest tick by at most one bench wake-up: a stalled bench stops time at once.
    return FollowedClock(max_ahead_ns=round(1e9 / cfg.services.host_tick_hz))


def tick_handler(clock: FollowedClock, on_bad=None):
    """A Zenoh callback feeding ``bench/clock`` ticks to ``clock``; ``on_bad(exc)`` for a payload
    that does not decode (counted by the caller, never raised on Zenoh's thread)."""
    from rig import messages as m

    def on_tick(sample) -> None:
        try:
            tick = m.decode(m.BenchClock, sample.payload.to_bytes())
        except m.DecodeError as exc:
            if on_bad is not None:
                on_bad(exc)
            return
        clock.on_tick(tick.header.stamp_ns, tick.paused_ns)
    return on_tick
