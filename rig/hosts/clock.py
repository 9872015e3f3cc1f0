"""Clocks of a distributed rig: the wall clock, or the virtual bench's clock (``services.clock``).

Nodes never read a clock; their host passes them the time. Which time, is the rig's choice:

* ``wall`` (real hardware in the lab): CLOCK_REALTIME, the same across processes (NTP/PTP
  across hosts). The plant runs whatever the software does.
* ``bench`` (virtual hardware): the virtual bench's time, like ROS's ``/clock`` with
  ``use_sim_time`` or PX4's lockstep SITL. The bench runs its physics on the wall clock but
  *pauses* it (:class:`BenchClock`) whenever its own process was descheduled for longer than a
  few ms: a virtual plant that ran on alone through a VM hiccup would open the loop in a way no
  lab bench ever does. It publishes its time on ``bench/clock`` at every wake-up, with the next
  camera frame it will deliver; every other service and the trial runner follow it
  (:class:`FollowedClock`), so that a held bench freezes the whole virtual world, target
  waveform and command timeouts included.

``services.lockstep`` says what else the bench's time waits for:

* ``servo``: the servo's answer to each gyro sample (:class:`AnswerGate`), and the clock
  advances in whole servo periods (the gyro is sampled, the drive held, on the servo's grid).
* ``loop`` (the default): that, and a conservative barrier at each node that closes the outer
  loop, as in parallel discrete-event simulation: the controller does not step past a frame's
  delivery before the frame's measurement is in (:class:`FrameBarrier`), the servo does not
  close C_v on a gyro sample before that instant's velocity command is in
  (:class:`CommandBarrier`), and no follower runs ahead of the bench (what a node waits for has
  then always been sent: no deadlock). The virtual world then sees exactly the in-process
  trial's timing, however slow or stalling the machine; it runs slower than real time instead.
* ``off``: nothing; the clock follows the wall between the bench's own stalls.

Latency, jitter and on-time figures are always measured on the wall clock (what the machine
did); :meth:`to_wall` turns a bench-clock stamp back into wall time through the pause history.
"""

from __future__ import annotations

import bisect
import threading
import time
from array import array

CLOCKS = ("wall", "bench")


class WallClock:
    """Real hardware: the node's time is the wall clock (CLOCK_REALTIME, NTP/PTP across hosts)."""

    def __init__(self, wall=time.time_ns) -> None:
        self.wall = wall

    def attach(self, transport, wake, on_bad) -> None:
        """Nothing to follow."""

    def wake_time(self, wall_ns: int, read) -> int:
        read(wall_ns)
        return wall_ns

    def after_wake(self, now_ns: int, wall_ns: int, stepped: bool, early: bool):
        return None

    def now(self) -> int | None:
        return self.wall()

    def to_wall(self, t_ns: int) -> int:
        return t_ns

    def status(self) -> dict:
        return {"clock": "wall"}


class _PauseHistory:
    """(virtual time, cumulative pause) at each new virtual time (each bench wake-up that
    advanced): wall = virtual + the pause then. A virtual instant the bench held at maps to when it
    was first reached (a stamp taken during a hold is not known to be later); a stamp older than
    the history to the oldest pause known. The last ~65 s at 1 kHz, in compact arrays."""

    def __init__(self, size: int = 65536) -> None:
        self.at = array("q")
        self.paused = array("q")
        self.size = size

    def add(self, virtual_ns: int, paused_ns: int) -> None:
        if self.at and virtual_ns <= self.at[-1]:
            return
        self.at.append(virtual_ns)
        self.paused.append(paused_ns)
        if len(self.at) > self.size:
            del self.at[: self.size // 2], self.paused[: self.size // 2]

    def to_wall(self, t_ns: int) -> int:
        if not self.at:
            return t_ns
        i = bisect.bisect_right(self.at, t_ns) - 1
        return t_ns + self.paused[max(i, 0)]


class BenchClock:
    """The virtual bench's clock: wall time minus every pause.

    The bench host calls :meth:`advance` once per wake-up. The elapsed wall time counts as
    virtual time unless the process was away for more than ``max_gap_ns`` (it was descheduled:
    the plant pauses with it) or one of ``gates`` is closed (the loop has not answered a sample:
    the plant waits for it, the hold counted against that gate).

    With ``step_ns`` (lockstep), a wake-up that advances advances by exactly one step, whatever
    the wall clock did, from a time on the step's grid: the gyro is sampled and the drive held on
    the servo's period as in-process, never on the jitter of a VM's wake-ups. The virtual world
    then runs at most as fast as the wall clock (slower on late wake-ups: ``behind_ms``).
    """

    def __init__(self, max_gap_ns: int = 5_000_000, gates=(), step_ns: int | None = None, announce=None,
                 source: str = "bench", wall=time.time_ns) -> None:
        self.max_gap_ns = max_gap_ns
        self.announce = announce    # () -> (seq, delivery time) of the next frame, for the ticks (lockstep "loop")
        self.source = source
        self.wall = wall
        self._seq = 0
        self.gates = tuple(gates)
        self.step_ns = step_ns
        self.paused_ns = 0
        self.stalls = 0            # pauses because this process was away
        self.stall_ns = 0
        self.behind_ns = 0         # lockstep: wall time beyond one step on wake-ups that advanced
        self._t: int | None = None
        self._last_wall: int | None = None
        self._history = _PauseHistory()

    def advance(self, wall_ns: int) -> int:
        if self._t is None:
            self._t = wall_ns if self.step_ns is None else wall_ns // self.step_ns * self.step_ns
        else:
            dt = wall_ns - self._last_wall
            if dt > self.max_gap_ns:
                self.stalls += 1
                self.stall_ns += dt
            elif self._holding(wall_ns, dt):
                pass
            elif self.step_ns is None:
                self._t += dt
            else:
                self._t += self.step_ns
                self.behind_ns += max(dt - self.step_ns, 0)
        self._last_wall = wall_ns
        self.paused_ns = wall_ns - self._t
        self._history.add(self._t, self.paused_ns)
        return self._t

    # -- as the bench host's Timebase: it makes the rig's time and publishes it --------------
    def attach(self, transport, wake, on_bad) -> None:
        """The master follows nobody."""

    def wake_time(self, wall_ns: int, read) -> int:
        # Inputs first: the lockstep gates decide on what has arrived by now (the servo's answer
        # to the last gyro sample), not on what came a wake-up ago.
        read(self._t)
        return self.advance(wall_ns)

    def after_wake(self, now_ns: int, wall_ns: int, stepped: bool, early: bool):
        """The tick of this wake-up: after the steps (a sample sent after it finds its instant
        known), and also while holding (followers still learn the bench is alive)."""
        if not stepped and early:
            return None
        from rig.core import messages as m

        tick = m.BenchClock(header=m.header(now_ns, self._seq, self.source), wall_ns=wall_ns,
                            paused_ns=self.paused_ns)
        nxt = self.announce() if self.announce is not None else None
        if nxt is not None:
            tick.next_frame_seq, tick.next_frame_ns = nxt
        self._seq += 1
        return tick

    def _holding(self, wall_ns: int, dt: int) -> bool:
        for gate in self.gates:
            if not gate(wall_ns):
                gate.holds += 1
                gate.hold_ns += dt
                return True
        return False

    def now(self) -> int | None:
        if self._t is None:
            return None
        return self._t if self.step_ns is not None else self.wall() - self.paused_ns

    def to_wall(self, t_ns: int) -> int:
        return self._history.to_wall(t_ns)

    def status(self) -> dict:
        out = {"clock": "bench (master)", "paused_ms": self.paused_ns / 1e6, "stalls": self.stalls,
               "stall_ms": self.stall_ns / 1e6}
        if self.step_ns is not None:
            out["step_us"] = self.step_ns / 1e3
            out["behind_ms"] = self.behind_ns / 1e6
        for gate in self.gates:
            out.update(gate.status())
        return out


class FollowedClock:
    """Follows the bench's clock ticks: the newest tick, plus the wall time since it arrived, at
    most ``max_ahead_ns`` (so a stalled bench stops everybody's time a few ms later), never
    going backwards. ``now()`` is None until the first tick."""

    def __init__(self, max_ahead_ns: int = 2_500_000, wall=time.time_ns) -> None:
        self.max_ahead_ns = max_ahead_ns
        self.wall = wall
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
            self._tick = (bench_ns, self.wall())
            self.ticks += 1
            self.paused_ns = paused_ns
            self._history.add(bench_ns, paused_ns)
            if next_frame is not None and next_frame[0] not in self.frames_due:
                self.frames_due[next_frame[0]] = next_frame[1]
                if len(self.frames_due) > 64:     # nobody consumes them (no barrier): stay bounded
                    del self.frames_due[min(self.frames_due)]

    def first_frame_due(self, t_ns: int, seen: int) -> int | None:
        """The oldest announced frame newer than ``seen`` delivered at or before ``t_ns`` (those
        up to ``seen`` are forgotten)."""
        with self._lock:
            due = self.frames_due
            for seq in [s for s in due if s <= seen]:
                del due[seq]
            pending = [s for s, at in due.items() if at <= t_ns]
        return min(pending) if pending else None

    def now(self) -> int | None:
        tick = self._tick
        if tick is None:
            return None
        t = tick[0] + min(max(self.wall() - tick[1], 0), self.max_ahead_ns)
        if t < self._last:
            return self._last
        self._last = t
        return t

    def to_wall(self, t_ns: int) -> int:
        with self._lock:
            return self._history.to_wall(t_ns)

    def status(self) -> dict:
        return {"clock": "bench", "clock_ticks": self.ticks, "paused_ms": self.paused_ns / 1e6}

    # -- as a follower host's Timebase -------------------------------------------------------
    def attach(self, transport, wake, on_bad) -> None:
        """Ticks update this clock on the transport's thread (a few us); they wake only a node in
        lockstep (``wake``: a barrier), which may step as soon as the bench's time has moved."""
        from rig.core.topics import CLOCK

        transport.subscribe(CLOCK.name, tick_handler(self, on_bad, wake))

    def wake_time(self, wall_ns: int, read) -> int | None:
        # What arrives between node steps waits in the inbox for the next step: nothing is lost.
        now = self.now()
        read(now)
        return now

    def after_wake(self, now_ns: int, wall_ns: int, stepped: bool, early: bool):
        return None


class AnswerGate:
    """The bench's lockstep with the servo, like PX4's lockstep SITL waiting for the actuator
    outputs of each sensor sample: the gate is closed (the plant holds) once a gyro sample has
    gone unanswered for more than ``grace_ns`` (0 in lockstep: the plant never steps past an
    unanswered sample, so one is outstanding at a time and any answer is its answer); it gives
    up after ``give_up_ns`` (nobody on the other end: run free until an answer comes, counted).
    The CAN links call :meth:`sent` and :meth:`answered`; the bench clock calls the gate once per
    wake-up."""

    def __init__(self, name: str, grace_ns: int = 1_500_000, give_up_ns: int = 1_000_000_000) -> None:
        self.name = name
        self.grace_ns = grace_ns
        self.give_up_ns = give_up_ns
        self._waiting_since: int | None = None
        self._given_up_on: int | None = None
        self.gave_up = 0
        self.holds = 0             # wake-ups the plant held on this gate
        self.hold_ns = 0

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

    def status(self) -> dict:
        return {f"{self.name}_holds": self.holds, f"{self.name}_hold_ms": self.hold_ns / 1e6,
                f"{self.name}_gave_up": self.gave_up}


class _Barrier:
    """A conservative barrier as in parallel discrete-event simulation: a node may not step at
    ``t`` while an input it would have had at ``t`` in the in-process trial is still on its way.
    It waits at most ``timeout_ns`` of wall time without a step (the sender is gone or stopped):
    then it runs free, counted, until that input flows again. Subclasses say what is awaited
    (:meth:`_awaited`) and note what came (:meth:`on_input`, every input the host decoded)."""

    name = "input"

    def __init__(self, timeout_ns: int = 1_000_000_000) -> None:
        self.timeout_ns = timeout_ns
        self._waiting_since: int | None = None    # wall time the node last could not step
        self._free = False
        self.waits = 0
        self.wait_ns = 0
        self.timed_out = 0

    def _awaited(self, t_ns: int):
        raise NotImplementedError

    def on_input(self, topic: str, msg) -> None:
        raise NotImplementedError

    def _came(self) -> None:
        self._free = False

    def stepped(self, t_ns: int) -> None:
        """The host stepped the node at ``t_ns`` (whether or not this barrier was asked)."""

    def may_step(self, t_ns: int, wall_ns: int) -> bool:
        awaited = None if self._free else self._awaited(t_ns)
        if awaited is None:
            self._end_wait(wall_ns)
            return True
        if self._waiting_since is None:           # a wait begins (it lasts until the node steps)
            self._waiting_since = wall_ns
            self.waits += 1
        if wall_ns - self._waiting_since > self.timeout_ns:
            self.timed_out += 1
            self._end_wait(wall_ns)
            self._free = True
            return True
        return False

    def _end_wait(self, wall_ns: int) -> None:
        if self._waiting_since is not None:
            self.wait_ns += wall_ns - self._waiting_since
            self._waiting_since = None

    def status(self) -> dict:
        n = self.name
        return {f"{n}_waits": self.waits, f"{n}_wait_ms": self.wait_ns / 1e6, f"{n}_wait_timed_out": self.timed_out}


class FrameBarrier(_Barrier):
    """The controller's side of the ``loop`` lockstep: no step at ``t`` while a frame that the
    bench announced for delivery at or before ``t`` has not reached it as a boresight
    measurement (accepted or not: the node then steps with what the in-process trial gives it)."""

    name = "frame"

    def __init__(self, clock: FollowedClock, timeout_ns: int = 1_000_000_000) -> None:
        super().__init__(timeout_ns)
        self.clock = clock
        self._seen = -1

    def seen(self, frame_seq: int) -> None:
        self._came()
        if frame_seq > self._seen:
            self._seen = frame_seq

    def on_input(self, topic: str, msg) -> None:
        if topic == "camera/boresight":
            self.seen(msg.frame_seq)

    def _awaited(self, t_ns: int):
        return self.clock.first_frame_due(t_ns, self._seen)


class CommandBarrier(_Barrier):
    """The servo's side of the ``loop`` lockstep. In-process, at each tick the controller steps
    before the servo, and the servo closes C_v on that tick's gyro sample with that tick's
    velocity command. So a gyro sample waits (1) for the bench's clock tick of the wake-up that
    sent it (the sample's instant: the tick and the frame travel on different sessions) and
    (2) for the velocity command of the controller's tick at or before that instant."""

    name = "command"

    def __init__(self, clock: FollowedClock, period_ns: int, timeout_ns: int = 1_000_000_000) -> None:
        super().__init__(timeout_ns)
        self.clock = clock
        self.period_ns = period_ns
        self._newest = -1
        self._last_step: int | None = None

    def on_input(self, topic: str, msg) -> None:
        if topic == "controller/velocity_cmd":
            self._came()
            if msg.header.stamp_ns > self._newest:
                self._newest = msg.header.stamp_ns

    def _awaited(self, t_ns: int):
        if self._last_step is not None and t_ns <= self._last_step:
            return ("tick", self._last_step)
        tick = t_ns // self.period_ns * self.period_ns
        return ("command", tick) if self._newest < tick else None

    def stepped(self, t_ns: int) -> None:
        self._last_step = t_ns


def follower_clock(cfg) -> WallClock | FollowedClock:
    """The clock of every service but the bench (and of the trial runner), from ``cfg.services``."""
    if cfg.services.clock == "wall":
        return WallClock()
    if cfg.services.lockstep == "loop":
        # Never ahead of the bench: what a node awaits at t has then been sent (no deadlock).
        return FollowedClock(max_ahead_ns=0)
    # Ahead of the newest tick by at most one bench wake-up: a stalled bench stops time at once.
    return FollowedClock(max_ahead_ns=round(1e9 / cfg.services.host_tick_hz))


def tick_handler(clock: FollowedClock, on_bad=None, wake: threading.Event | None = None):
    """A transport callback ``(key, payload)`` feeding ``bench/clock`` ticks to ``clock``;
    ``on_bad(key, exc)`` for a payload that does not decode (counted by the caller, never raised on
    the receive thread); ``wake`` is set at each tick (a node in lockstep steps as soon as the
    bench's time has passed its instant)."""
    from rig.core import messages as m

    def on_tick(key: str, payload: bytes) -> None:
        try:
            tick = m.decode(m.BenchClock, payload)
        except m.DecodeError as exc:
            if on_bad is not None:
                on_bad(key, exc)
            return
        clock.on_tick(tick.header.stamp_ns, tick.paused_ns,
                      (tick.next_frame_seq, tick.next_frame_ns) if tick.next_frame_ns else None)
        if wake is not None:
            wake.set()
    return on_tick
