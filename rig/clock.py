"""Clocks of a distributed rig: the wall clock, or the virtual bench's clock (``services.clock``).

Nodes never read a clock; their host passes them the time. Which time, is the rig's choice:

* ``wall`` (real hardware in the lab): CLOCK_REALTIME, the same across processes (NTP/PTP
  across hosts). The plant runs whatever the software does.
* ``bench`` (virtual hardware): the virtual bench's time, like ROS's ``/clock`` with
  ``use_sim_time`` or PX4's lockstep SITL. The bench runs its physics on the wall clock but
  *pauses* it (:class:`BenchClock`) whenever its own process was descheduled for longer than a
  few ms: a virtual plant that ran on alone through a VM hiccup would open the loop in a way no
  lab bench ever does. With ``services.lockstep`` it also holds while the loop has not answered
  (:class:`AnswerGate`): ``servo``, the newest gyro sample not yet answered by a motor command;
  ``loop`` (the default), that and the newest camera frame not yet answered by a velocity
  command computed from it, so that the virtual world sees the frame-to-command latency of the
  in-process trial however slow the machine is. It publishes its time on ``bench/clock`` at
  every wake-up; every other service and the trial runner follow it (:class:`FollowedClock`),
  extrapolating from the last tick by at most one wake-up, so that a held bench freezes the
  whole virtual world, target waveform and command timeouts included.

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
    the plant pauses with it) or one of ``gates`` is closed (the loop has not answered a sample:
    the plant waits for it, the hold counted against that gate).
    """

    kind = "bench"
    master = True

    def __init__(self, max_gap_ns: int = 5_000_000, gates=()) -> None:
        self.max_gap_ns = max_gap_ns
        self.gates = tuple(gates)
        self.paused_ns = 0
        self.stalls = 0            # pauses because this process was away
        self.stall_ns = 0
        self._last_wall: int | None = None
        self._history = _PauseHistory()

    def advance(self, wall_ns: int) -> int:
        if self._last_wall is not None:
            dt = wall_ns - self._last_wall
            if dt > self.max_gap_ns:
                self.stalls += 1
                self.stall_ns += dt
                self.paused_ns += dt
            else:
                for gate in self.gates:
                    if not gate(wall_ns):
                        gate.holds += 1
                        gate.hold_ns += dt
                        self.paused_ns += dt
                        break
        self._last_wall = wall_ns
        t = wall_ns - self.paused_ns
        self._history.add(t, self.paused_ns)
        return t

    def now(self) -> int | None:
        return time.time_ns() - self.paused_ns if self._last_wall is not None else None

    def to_wall(self, t_ns: int) -> int:
        return self._history.to_wall(t_ns)

    def status(self) -> dict:
        out = {"clock": "bench (master)", "paused_ms": self.paused_ns / 1e6, "stalls": self.stalls,
               "stall_ms": self.stall_ns / 1e6}
        for gate in self.gates:
            out.update(gate.status())
        return out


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
        self.frames_due: dict[int, int] = {}     # frame seq -> bench time of its delivery (announced)

    def on_tick(self, bench_ns: int, paused_ns: int, next_frame: tuple[int, int] | None = None) -> None:
        """From the clock subscription (Zenoh's thread). ``next_frame``: (seq, delivery time) of
        the next frame the bench will deliver."""
        with self._lock:
            self._tick = (bench_ns, time.time_ns())
            self.ticks += 1
            self.paused_ns = paused_ns
            self._history.add(bench_ns, paused_ns)
            if next_frame is not None and next_frame[0] not in self.frames_due:
                self.frames_due[next_frame[0]] = next_frame[1]
                if len(self.frames_due) > 64:     # nobody consumes them (no barrier): stay bounded
                    del self.frames_due[min(self.frames_due)]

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


class AnswerGate:
    """One lockstep of the bench with the software that closes a loop, like PX4's lockstep SITL
    waiting for the actuator outputs of each sensor sample: the gate is closed (the plant
    holds) while the oldest sample sent has gone unanswered for more than ``grace_ns``; it gives
    up after ``give_up_ns`` (nobody on the other end: run free until an answer comes, counted).

    Samples may carry a sequence number: an answer for sample ``seq`` answers it and every
    older one (a controller that skipped a frame answers the next). The links call
    :meth:`sent` and :meth:`answered` (possibly from Zenoh's thread); the bench clock calls the
    gate once per wake-up."""

    def __init__(self, name: str, grace_ns: int = 1_500_000, give_up_ns: int = 1_000_000_000) -> None:
        self.name = name
        self.grace_ns = grace_ns
        self.give_up_ns = give_up_ns
        self._waiting: tuple[int, int] | None = None    # (wall time sent, seq) of the oldest unanswered
        self._given_up_on: int | None = None
        self._lock = threading.Lock()
        self.gave_up = 0
        self.holds = 0             # wake-ups the plant held on this gate
        self.hold_ns = 0

    def sent(self, wall_ns: int, seq: int = 0) -> None:
        with self._lock:
            if self._waiting is None:
                self._waiting = (wall_ns, seq)

    def answered(self, seq: int | None = None) -> None:
        """An answer to sample ``seq`` (None: to whatever was sent)."""
        with self._lock:
            if self._waiting is not None and (seq is None or seq >= self._waiting[1]):
                self._waiting = None

    def __call__(self, wall_ns: int) -> bool:
        waiting = self._waiting
        if waiting is None:
            return True
        since = waiting[0]
        waited = wall_ns - since
        if waited <= self.grace_ns:
            return True
        if waited > self.give_up_ns:
            if self._given_up_on != since:
                self._given_up_on = since
                self.gave_up += 1
            return True
        return False

    def status(self) -> dict:
        return {f"{self.name}_holds": self.holds, f"{self.name}_hold_ms": self.hold_ns / 1e6,
                f"{self.name}_gave_up": self.gave_up}


class FrameBarrier:
    """The controller's side of the ``loop`` lockstep, a conservative barrier as in parallel
    discrete-event simulation: a periodic node may not step at ``t`` while a frame that the bench
    announced for delivery at or before ``t`` has not reached it (as a boresight measurement:
    accepted or not, the node then steps with what the in-process trial would give it). It waits
    at most ``timeout_ns`` of wall time (no camera in the rig, or it is stopped): then it runs
    free, counted, until a measurement comes again."""

    def __init__(self, clock: FollowedClock, timeout_ns: int = 1_000_000_000) -> None:
        self.clock = clock
        self.timeout_ns = timeout_ns
        self._seen = -1
        self._blocked: tuple[int, int] | None = None    # (frame seq, wall time the wait began)
        self._free = False
        self.waits = 0
        self.wait_ns = 0
        self.timed_out = 0

    def seen(self, frame_seq: int) -> None:
        self._free = False
        if frame_seq > self._seen:
            self._seen = frame_seq

    def on_input(self, topic: str, msg) -> None:
        """Every input the host decoded: the boresight measurements count."""
        if topic == "camera/boresight":
            self.seen(msg.frame_seq)

    def may_step(self, t_ns: int, wall_ns: int) -> bool:
        due = self.clock.frames_due
        with self.clock._lock:
            for seq in [s for s in due if s <= self._seen]:
                del due[seq]
            pending = [s for s, at in due.items() if at <= t_ns]
        if not pending or self._free:
            self._end_wait(wall_ns)
            return True
        seq = min(pending)
        if self._blocked is None or self._blocked[0] != seq:
            self._end_wait(wall_ns)
            self._blocked = (seq, wall_ns)
            self.waits += 1
        if wall_ns - self._blocked[1] > self.timeout_ns:
            self.timed_out += 1
            self._end_wait(wall_ns)
            self._free = True
            return True
        return False

    def _end_wait(self, wall_ns: int) -> None:
        if self._blocked is not None:
            self.wait_ns += wall_ns - self._blocked[1]
            self._blocked = None

    def status(self) -> dict:
        return {"frame_waits": self.waits, "frame_wait_ms": self.wait_ns / 1e6, "frame_wait_timed_out": self.timed_out}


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
        clock.on_tick(tick.header.stamp_ns, tick.paused_ns,
                      (tick.next_frame_seq, tick.next_frame_ns) if tick.next_frame_ns else None)
    return on_tick
