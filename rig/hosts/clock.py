"""Clocks of a distributed rig: the wall clock, or the virtual bench's clock (``services.clock``).

Nodes never read a clock; their host passes them the time. Which time is the rig's choice:

* ``wall`` (real hardware in the lab): CLOCK_REALTIME, the same across processes (NTP/PTP
  across hosts). The plant runs whatever the software does.
* ``bench`` (virtual hardware): the virtual bench's time, like ROS's ``/clock`` with
  ``use_sim_time`` or PX4's lockstep SITL. The bench host makes it (:class:`BenchClock`) and
  publishes it on ``bench/clock``; every other service follows it (:class:`FollowedClock`). The
  bench *pauses* whenever its own process was descheduled for longer than a few ms: a virtual
  plant that ran on alone through a VM hiccup would open the loop in a way no lab bench does.

``services.lockstep`` says what else the bench's time waits for:

* ``loop`` (the default): exact lockstep, a conservative parallel discrete-event simulation.
  Every input a step uses is waited for by its simulated instant, never by a wall-clock timeout:
  the bench advances one servo period only once the servo has answered the last gyro sample
  (:class:`AnswerGate`) and the target's setpoints cover the period (:class:`CoverageGate`); the
  controller steps at ``t`` only once every frame delivered by ``t`` is in
  (:class:`FrameBarrier`, fed by the frames the bench announces in its ticks and the horizon
  before which no other frame can come); the servo closes C_v on a gyro sample (whose instant its
  CAN counter gives) only with the velocity command of that instant (:class:`CommandBarrier`).
  Inputs travel ahead of their time (frames at exposure, commands as soon as computed) and are
  released to a node at their instant (:class:`rig.hosts.core.HostCore`), so the only round trip
  each servo period is gyro -> drive. The virtual world then has the same timing whatever the
  machine does; the figures are byte-identical from run to run.
* ``servo``: only the servo's answer; the clock steps whole servo periods.
* ``off``: nothing but the bench's own stalls.

A peer that is alive but slow is waited for; a peer whose liveliness token is gone is lost
(:class:`Peers`): what waited for it stops waiting (the nodes' own rules make the rig safe) and
the trial runner ends the trial. Latency, jitter and on-time figures are always measured on the
wall clock (what the machine did); :meth:`to_wall` turns a bench-clock stamp back into wall
time through the pause history.
"""

from __future__ import annotations

import bisect
import threading
import time
from array import array
from collections import Counter
from typing import Callable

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

    def present(self) -> int | None:
        return None

    def to_wall(self, t_ns: int) -> int:
        return t_ns

    def status(self) -> dict:
        return {"clock": "wall"}


class Peers:
    """Which services of the rig are alive, from their liveliness tokens (the transport calls
    :meth:`on_change` on its thread). A service is lost when its token goes: counted and reported
    to ``on_lost`` (the host turns it into a Fault).

    :meth:`awaited` says whether to wait for a service's input: yes while it is alive; no once it
    is lost; and for one not seen yet, yes if it is ``expected`` (services started together for a
    trial: one that has not announced itself yet is still coming) and no otherwise (a standing rig
    runs without a service it does not have)."""

    def __init__(self, on_lost: Callable[[str], None] | None = None, expected: tuple[str, ...] = (),
                 trial_end_ns: int | None = None) -> None:
        self._alive: set[str] = set()
        self.seen: set[str] = set()
        self.expected = frozenset(expected)
        self.trial_end_ns = trial_end_ns      # services started for one trial: when it ends
        self.lost: Counter[str] = Counter()
        self.on_lost = on_lost
        self._lock = threading.Lock()

    def awaited(self, service: str) -> bool:
        if service in self._alive:
            return True
        return service not in self.seen and service in self.expected

    def on_change(self, service: str, alive: bool) -> None:
        with self._lock:
            was = service in self._alive
            if alive:
                self._alive.add(service)
                self.seen.add(service)
            else:
                self._alive.discard(service)
        if was and not alive:
            self.lost[service] += 1
            if self.on_lost is not None:
                self.on_lost(service)

    def alive(self, service: str) -> bool:
        return service in self._alive

    def loss_matters(self, now_ns: int) -> bool:
        """Whether a peer lost at ``now_ns`` (the rig's time) is a fault: not once the trial its
        services were started for has reached its end (they are stopped together then, and the
        order in which they go is not the trial's doing)."""
        return self.trial_end_ns is None or now_ns < self.trial_end_ns

    def status(self) -> dict:
        return {"peers_alive": sorted(self._alive), "peers_lost": dict(self.lost)}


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


# ----------------------------------------------------------------------------- the bench's gates

class _Gate:
    """A condition the bench's time waits on before it advances to ``t_next`` (``gate(t_next,
    wall)``: True = may advance). It counts the wake-ups it held and for how long."""

    name = "gate"

    def __init__(self) -> None:
        self.holds = 0
        self.hold_ns = 0

    def status(self) -> dict:
        return {f"{self.name}_holds": self.holds, f"{self.name}_hold_ms": self.hold_ns / 1e6}


class AnswerGate(_Gate):
    """The bench's lockstep with the servo, like PX4's lockstep SITL waiting for the actuator
    outputs of each sensor sample: closed (the plant holds) once a gyro sample has gone unanswered
    for more than ``grace_ns`` (0 in lockstep: one sample outstanding at a time). While the servo
    is alive it is waited for, however long; once its token is gone (``peers``) the plant runs on
    without it (the bench's motor watchdog cuts the drive), counted in ``ran_without``. The CAN
    links call :meth:`sent` and :meth:`answered` (with the sample's counter: a stale answer from
    before a restart does not count).

    Nothing on the way may hold the world for good: a sample unanswered for ``resend_ns`` of
    wall time is sent again (:meth:`resend_due`), and again every ``resend_ns``, as a sender
    retransmits an unacknowledged frame. The servo steps once per sample and answers a repeat
    of a sample it already answered with the same motor frame, so a frame lost either way (a
    subscription not yet known to the sender, a dropped link) costs time, never exactness."""

    def __init__(self, name: str = "servo", grace_ns: int = 0, peers: Peers | None = None,
                 resend_ns: int = 50_000_000) -> None:
        super().__init__()
        self.name = name
        self.grace_ns = grace_ns
        self.peers = peers
        self.resend_ns = resend_ns
        self._waiting_since: int | None = None
        self._last_try: int | None = None
        self._counter: int | None = None
        self._answered: int | None = None
        self.ran_without = 0
        self.resends = 0
        self.duplicates = 0

    def sent(self, wall_ns: int, counter: int | None = None) -> None:
        """A gyro sample went out: the newest one is the one awaited (older ones, sent while the
        servo was not there, are not answered)."""
        if self._waiting_since is None:
            self._waiting_since = wall_ns
        self._last_try = wall_ns
        self._counter = counter

    def answered(self, counter: int | None = None) -> None:
        if counter is None or self._counter is None or counter == self._counter:
            self._waiting_since = None
            self._answered = counter

    def expects(self, counter: int) -> bool:
        """Whether a frame with ``counter`` answers the sample awaited (one answer per sample; a
        second answer to the sample answered last, to a retransmission, is a duplicate)."""
        if self._waiting_since is not None and (self._counter is None or counter == self._counter):
            return True
        if counter == self._answered:
            self.duplicates += 1
        return False

    def resend_due(self, wall_ns: int) -> bool:
        """Whether the awaited sample has gone unanswered for ``resend_ns`` since it was last sent
        (the caller sends it again now)."""
        if self._waiting_since is None or self._last_try is None or wall_ns - self._last_try < self.resend_ns:
            return False
        self._last_try = wall_ns
        self.resends += 1
        return True

    def __call__(self, t_next: int, wall_ns: int) -> bool:
        since = self._waiting_since
        if since is None or wall_ns - since <= self.grace_ns:
            return True
        if self.peers is not None and not self.peers.awaited(self.name):
            self.ran_without += 1
            return True
        return False

    def status(self) -> dict:
        return {**super().status(), f"{self.name}_ran_without": self.ran_without,
                f"{self.name}_resends": self.resends, f"{self.name}_duplicate_answers": self.duplicates}


class CoverageGate(_Gate):
    """The bench waits until a stream covers the time it advances to: ``covered()`` is the newest
    instant the stream holds (the target's setpoints, sent ahead of their time). Not while its
    sender is lost (``peers``): the mirror then holds the last setpoint."""

    def __init__(self, name: str, covered: Callable[[], int | None], peers: Peers | None = None) -> None:
        super().__init__()
        self.name = name
        self.covered = covered
        self.peers = peers

    def __call__(self, t_next: int, wall_ns: int) -> bool:
        c = self.covered()
        if c is not None and c >= t_next:
            return True
        return self.peers is not None and not self.peers.awaited(self.name)

    # As the bench node's barrier too: its very first step (t = 0) also waits for the stream.
    def may_step(self, t_ns: int, wall_ns: int) -> bool:
        return self(t_ns, wall_ns)

    def on_input(self, topic: str, msg) -> None:
        """The stream is read by its link, not as inputs."""

    def stepped(self, t_ns: int) -> None:
        """Nothing to note."""


class RunGate(_Gate):
    """A trial's window of virtual time: closed until the trial starts (``start()``, on
    TRIAL_START), and at ``end_ns`` (the trial's duration): the world holds at t = 0 until every
    service is up and the recorder listens, and stops where the in-process trial stops."""

    name = "run"

    def __init__(self, end_ns: int | None = None) -> None:
        super().__init__()
        self.end_ns = end_ns
        self.started = threading.Event()

    def start(self) -> None:
        self.started.set()

    def __call__(self, t_next: int, wall_ns: int) -> bool:
        return self.started.is_set() and (self.end_ns is None or t_next <= self.end_ns)


# A wake-up this late is counted as a stall of the process (the host was descheduled, stopped).
STALL_NS = 100_000_000


class BenchClock:
    """The virtual bench's clock: wall time minus every pause.

    The bench host calls :meth:`advance` once per wake-up. The elapsed wall time counts as
    virtual time unless the process was away for more than ``max_gap_ns`` (it was descheduled:
    the plant pauses with it) or one of ``gates`` is closed (the plant waits for it, the hold
    counted against that gate).

    With ``step_ns`` (lockstep), a wake-up that advances advances by exactly one step, whatever
    the wall clock did, from t = 0: the gyro is sampled and the drive held on the servo's period
    as in-process, never on the jitter of a VM's wake-ups. The virtual world then runs at most as
    fast as the wall clock (slower on late wake-ups: ``behind_ms``).

    Ticks (:meth:`after_wake`): every ``tick_every_ns`` of virtual time and whenever a frame was
    exposed (``announce()``: its seq and the instant it becomes available; ``horizon()``: before
    when no frame not yet announced can become available), and every ``idle_tick_ns`` of wall time
    while holding. Without ``tick_every_ns``: every wake-up (followers extrapolate between ticks).
    ``covered()``: the newest target setpoint instant held (or None), carried by every tick, so
    that a target whose setpoints were lost on the way sends them again.
    """

    def __init__(self, max_gap_ns: int | None = 5_000_000, gates=(), step_ns: int | None = None, announce=None,
                 horizon=None, tick_every_ns: int | None = None, idle_tick_ns: int = 50_000_000,
                 source: str = "bench", wall=time.time_ns, epoch: int | None = None, start=None,
                 covered=None) -> None:
        self.max_gap_ns = max_gap_ns
        self.covered = covered
        # start() -> bool: the bench's time begins (at 0) only once it is true (a trial's world
        # begins at TRIAL_START: nothing, not even the first frame, happens before)
        self.start = start
        self.gates = tuple(gates)
        self.step_ns = step_ns
        self.announce = announce
        self.horizon = horizon
        self.tick_every_ns = tick_every_ns
        self.idle_tick_ns = idle_tick_ns
        self.source = source
        self.wall = wall
        self.epoch = epoch if epoch is not None else wall()   # a restarted bench is a new time base
        self.paused_ns = 0
        self.stalls = 0            # pauses because this process was away
        self.stall_ns = 0
        self.behind_ns = 0         # lockstep: wall time beyond one step on wake-ups that advanced
        self._t: int | None = None
        self._last_wall: int | None = None
        self._history = _PauseHistory()
        self._seq = 0
        self._last_tick_t: int | None = None
        self._last_tick_wall = 0
        self._announced: int | None = None
        self._waiting_at_zero = False
        # Since when (wall) the rig's time has not moved, and the gate that held it last: what
        # `rig status` shows of a rig whose time stands still while every service is alive.
        self._moved_wall: int | None = None
        self._moved_t: int | None = None
        self._seen_wall: int | None = None
        self._held_by: str | None = None

    def advance(self, wall_ns: int) -> int | None:
        t = self._advance(wall_ns)
        if self._moved_wall is None or t != self._moved_t:
            self._moved_wall, self._moved_t = wall_ns, t
            if t is not None:
                self._held_by = None
        self._seen_wall = wall_ns
        return t

    def held_ns(self) -> int:
        """Wall time, as of the last wake-up, since the rig's time last moved (or was first seen)."""
        return 0 if self._moved_wall is None else max(0, self._seen_wall - self._moved_wall)

    def _advance(self, wall_ns: int) -> int | None:
        if self._t is None:
            if self.start is not None:
                # The world begins at 0 once the trial has started and the gates hold for t = 0
                # (the target's first setpoints are in): its first step has what it needs. Until
                # then the followers are told t = 0 (the target computes its setpoints from it).
                if not self.start():
                    self._held_by = "run"      # (the trial has not started: no hold of its gates)
                    return None
                if self._held_by == "run":     # the world opens now: a hold is counted from here
                    self._held_by, self._moved_wall = None, wall_ns
                if self._holding(0, wall_ns, 0):
                    self._waiting_at_zero = True
                    return None
            self._t = 0 if self.step_ns is not None else wall_ns
        else:
            dt = wall_ns - self._last_wall
            nxt = self._t + (self.step_ns if self.step_ns is not None else dt)
            if self.max_gap_ns is None and dt > STALL_NS:
                self.stalls += 1      # exact lockstep: a stall moves no time; counted for the record
                self.stall_ns += dt
            if self.max_gap_ns is not None and dt > self.max_gap_ns:
                self.stalls += 1
                self.stall_ns += dt
            elif self._holding(nxt, wall_ns, dt):
                pass
            else:
                if self.step_ns is not None:
                    self.behind_ns += max(dt - self.step_ns, 0)
                self._t = nxt
        self._last_wall = wall_ns
        self.paused_ns = wall_ns - self._t
        self._history.add(self._t, self.paused_ns)
        return self._t

    def _holding(self, t_next: int, wall_ns: int, dt: int) -> bool:
        for gate in self.gates:
            if not gate(t_next, wall_ns):
                gate.holds += 1
                gate.hold_ns += dt
                self._held_by = getattr(gate, "name", None)
                return True
        return False

    def now(self) -> int | None:
        if self._t is None:
            return None
        return self._t if self.step_ns is not None else self.wall() - self.paused_ns

    def present(self) -> int | None:
        return None

    def to_wall(self, t_ns: int) -> int:
        return self._history.to_wall(t_ns)

    def status(self) -> dict:
        out = {"clock": "bench (master)", "stalls": self.stalls, "stall_ms": self.stall_ns / 1e6,
               "time_held_s": self.held_ns() / 1e9, "held_by": self._held_by}
        if self.step_ns is None:        # (stepped, time starts at 0: wall - t is no pause)
            out["paused_ms"] = self.paused_ns / 1e6
        else:
            out["step_us"] = self.step_ns / 1e3
            out["behind_ms"] = self.behind_ns / 1e6
        for gate in self.gates:
            out.update(gate.status())
        return out

    # -- as the bench host's Timebase: it makes the rig's time and publishes it --------------
    def attach(self, transport, wake, on_bad) -> None:
        """The master follows nobody."""

    def wake_time(self, wall_ns: int, read) -> int | None:
        # Inputs first: the gates decide on what has arrived by now (the servo's answer to the
        # last gyro sample), not on what came a wake-up ago.
        read(self._t)
        return self.advance(wall_ns)

    def after_wake(self, now_ns: int, wall_ns: int, stepped: bool, early: bool):
        """The tick of this wake-up, if one is due: after the steps (a sample sent after it
        finds its instant known)."""
        if self._t is None:
            # The bench's time has not begun; once the trial started, followers learn it is 0.
            if self._waiting_at_zero and wall_ns - self._last_tick_wall >= self.idle_tick_ns:
                from rig.core import messages as m

                self._last_tick_wall = wall_ns
                self._seq += 1
                return self._with_coverage(
                    m.BenchClock(header=m.header(0, self._seq - 1, self.source), wall_ns=wall_ns, epoch=self.epoch))
            return None
        frame = self.announce() if self.announce is not None else None
        new_frame = frame is not None and frame[0] != self._announced
        if self.tick_every_ns is None:
            due = stepped or not early     # every wake-up; also while holding (followers learn it lives)
        elif stepped:
            due = (new_frame or self._last_tick_t is None or now_ns - self._last_tick_t >= self.tick_every_ns)
        else:
            due = wall_ns - self._last_tick_wall >= self.idle_tick_ns
        if not due:
            return None
        from rig.core import messages as m

        tick = m.BenchClock(header=m.header(now_ns, self._seq, self.source), wall_ns=wall_ns,
                            paused_ns=self.paused_ns, epoch=self.epoch)
        if frame is not None:
            tick.next_frame_seq, tick.next_frame_ns = frame
            self._announced = frame[0]
        if self.horizon is not None:
            tick.horizon_ns = self.horizon(now_ns)
        self._seq += 1
        self._last_tick_t, self._last_tick_wall = now_ns, wall_ns
        return self._with_coverage(tick)

    def _with_coverage(self, tick):
        if self.covered is not None:
            c = self.covered()
            tick.setpoints_known, tick.setpoints_until_ns = True, -1 if c is None else c
        return tick


# ----------------------------------------------------------------------------- following it

class FollowedClock:
    """Follows the bench's clock ticks.

    ``now()`` is the newest tick's time plus ``lookahead_ns`` (lockstep: how far this service may
    run ahead of the bench; what it may actually do there its barrier decides), or, without a
    lookahead, plus the wall time since the tick came, at most ``max_ahead_ns`` (so a stalled
    bench stops everybody's time a few ms later). It never goes backwards; None until the first
    tick. A tick that jumps (backwards, or more than ``max_jump_ns`` ahead, within one bench
    epoch) is rejected and counted; a new epoch (a restarted bench) is a new time base.

    A jump ahead that the ticks' own sequence numbers explain is no jump: this follower missed
    the ticks in between (its process was stopped past Zenoh's lease, its links closed and came
    back, while the rest of the rig ran on without it), and it takes the bench's time up again
    (counted in ``resyncs``). Rejecting it would reject every later tick as well (each is as far
    from the last one accepted), and the follower would never step again while its peers, seeing
    it alive, wait for it: a rig wedged for good. Explained means at most ``max_jump_ns`` per
    tick sent since the last one accepted (a tick the bench sent moves its time by far less); the
    frames announced before the gap are forgotten (what was on its way then went with the links)."""

    def __init__(self, max_ahead_ns: int = 2_500_000, lookahead_ns: int | None = None, wall=time.time_ns,
                 max_jump_ns: int = 1_000_000_000) -> None:
        self.max_ahead_ns = max_ahead_ns
        self.lookahead_ns = lookahead_ns
        self.max_jump_ns = max_jump_ns
        self.wall = wall
        self._tick: tuple[int, int] | None = None   # (bench time, local wall time at arrival)
        self._last = 0
        self._epoch: int | None = None
        self.ticks = 0
        self.rejected = 0
        self.restarts = 0
        self.resyncs = 0
        self._seq: int | None = None                # the sequence number of the tick last accepted
        self.paused_ns = 0
        self.horizon_ns: int | None = None
        self._history = _PauseHistory()
        self._lock = threading.Lock()
        self.frames_due: dict[int, int] = {}     # frame seq -> the instant it becomes available (announced)
        # (newest setpoint instant the bench holds or -1, local wall time the tick came), when told
        self.setpoints: tuple[int, int] | None = None

    def on_tick(self, bench_ns: int, paused_ns: int, next_frame: tuple[int, int] | None = None,
                epoch: int = 0, horizon_ns: int = 0, setpoints_until: int | None = None,
                seq: int | None = None) -> bool:
        """From the clock subscription (the transport's thread); False: a jump, rejected.
        ``setpoints_until``: the newest target setpoint instant the bench holds (-1: none), if the
        tick says; ``seq``: the tick's sequence number (the bench counts every tick it sends)."""
        with self._lock:
            if self._epoch is not None and epoch != self._epoch:
                self.restarts += 1             # a new bench: its own time base
                self._tick, self._last, self.frames_due = None, 0, {}
                self._history = _PauseHistory()
            elif self._tick is not None and not (0 <= bench_ns - self._tick[0] <= self.max_jump_ns):
                if not self._missed_ticks_explain(bench_ns, seq):
                    self.rejected += 1
                    return False
                self.resyncs += 1              # ticks missed (cut off): the bench's time taken up again
                self.frames_due = {}
            self._epoch = epoch
            if seq is not None:
                self._seq = seq
            self._tick = (bench_ns, self.wall())
            if setpoints_until is not None:
                self.setpoints = (setpoints_until, self._tick[1])
            self.ticks += 1
            self.paused_ns = paused_ns
            if horizon_ns:
                self.horizon_ns = horizon_ns
            self._history.add(bench_ns, paused_ns)
            if next_frame is not None and next_frame[0] not in self.frames_due:
                self.frames_due[next_frame[0]] = next_frame[1]
                if len(self.frames_due) > 64:     # nobody consumes them (no barrier): stay bounded
                    del self.frames_due[min(self.frames_due)]
            return True

    def _missed_ticks_explain(self, bench_ns: int, seq: int | None) -> bool:
        """Whether a tick more than ``max_jump_ns`` ahead of the last one accepted comes after
        ticks this follower missed, enough of them to carry the bench's time that far."""
        if seq is None or self._seq is None or bench_ns < self._tick[0]:
            return False
        gap = seq - self._seq
        return gap > 1 and bench_ns - self._tick[0] <= gap * self.max_jump_ns

    def tick_time(self) -> int | None:
        """The newest bench time known (no lookahead, no extrapolation)."""
        tick = self._tick
        return None if tick is None else tick[0]

    def present(self) -> int | None:
        return self.tick_time() if self.lookahead_ns else None

    def first_frame_due(self, t_ns: int, seen: int) -> int | None:
        """The oldest announced frame newer than ``seen`` available at or before ``t_ns`` (those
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
        if self.lookahead_ns is not None:
            t = tick[0] + self.lookahead_ns
        else:
            t = tick[0] + min(max(self.wall() - tick[1], 0), self.max_ahead_ns)
        if t < self._last:
            return self._last
        self._last = t
        return t

    def to_wall(self, t_ns: int) -> int:
        with self._lock:
            return self._history.to_wall(t_ns)

    def status(self) -> dict:
        return {"clock": "bench", "clock_ticks": self.ticks,
                "clock_ticks_rejected": self.rejected, "clock_restarts": self.restarts,
                "clock_resyncs": self.resyncs}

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
                      (tick.next_frame_seq, tick.next_frame_ns) if tick.next_frame_ns else None,
                      tick.epoch, tick.horizon_ns, tick.setpoints_until_ns if tick.setpoints_known else None,
                      tick.header.seq)
        if wake is not None:
            wake.set()
    return on_tick


# ----------------------------------------------------------------------------- followers' barriers

class _Barrier:
    """A conservative barrier as in parallel discrete-event simulation: a node may not step at
    ``t`` while an input it would have had at ``t`` in the in-process trial is still on its way.
    It waits as long as the sender is alive; once the sender's liveliness token is gone
    (``peers``, ``peer``) it lets the node step without it (counted in ``ran_without``): the
    node's own rules then make it safe. Subclasses say what is awaited (:meth:`_awaited`) and
    note what came (:meth:`on_input`, every input the host decoded, calling :meth:`_flowing` for
    the awaited stream's messages).

    A rejoin: the sender was lost and is back, or this service's own clock took the bench's time
    up again after missing ticks (``resync_with``: it was stopped past Zenoh's lease and its links
    closed). What was on its way over a link that closed is gone for good, and a live sender is
    never asked for it again: waiting for it would wedge the rig for good (the sender alive, so
    never given up on). So after a rejoin nothing is waited for until the awaited stream flows
    again (its first message since: it came over the link as it is now, and what follows it
    comes the same way, reliably and in order), counted in ``rejoins`` / ``rejoin_steps``.
    No wall-clock timeout is involved: the rejoin is a fact (a loss, missed ticks), and the wait
    resumes on the stream's own next message."""

    name = "input"

    def __init__(self, peers: Peers | None = None, peer: str | None = None) -> None:
        self.peers = peers
        self.peer = peer
        self._waiting_since: int | None = None    # wall time the node last could not step
        self.waits = 0
        self.wait_ns = 0
        self.ran_without = 0
        self._resyncs_of = None                   # this service's own clock (its resyncs)
        self._marks = self._rejoin_marks()
        self._rejoining = False
        self.rejoins = 0
        self.rejoin_steps = 0

    def resync_with(self, clock) -> None:
        """Also a rejoin when ``clock`` (a :class:`FollowedClock`) resynchronises after missed ticks."""
        self._resyncs_of = clock
        self._marks = self._rejoin_marks()

    def _rejoin_marks(self) -> tuple[int, int]:
        losses = self.peers.lost[self.peer] if self.peers is not None and self.peer is not None else 0
        return losses, getattr(self._resyncs_of, "resyncs", 0)

    def _check_rejoin(self) -> None:
        marks = self._rejoin_marks()
        if marks != self._marks and (self.peers is None or self.peer is None or self.peers.alive(self.peer)):
            self._marks = marks
            self._rejoining = True
            self.rejoins += 1

    def _flowing(self) -> None:
        """A message of the awaited stream came: after a rejoin, waiting resumes."""
        self._rejoining = False

    def _awaited(self, t_ns: int):
        raise NotImplementedError

    def on_input(self, topic: str, msg) -> None:
        raise NotImplementedError

    def stepped(self, t_ns: int) -> None:
        """The host stepped the node at ``t_ns`` (whether or not this barrier was asked)."""

    def _lost(self) -> bool:
        return self.peers is not None and self.peer is not None and not self.peers.awaited(self.peer)

    def may_step(self, t_ns: int, wall_ns: int) -> bool:
        self._check_rejoin()
        if self._rejoining:
            self.rejoin_steps += 1
            self._end_wait(wall_ns)
            return True
        if self._awaited(t_ns) is None:
            self._end_wait(wall_ns)
            return True
        if self._lost():
            self.ran_without += 1
            self._end_wait(wall_ns)
            return True
        if self._waiting_since is None:           # a wait begins (it lasts until the node steps)
            self._waiting_since = wall_ns
            self.waits += 1
        return False

    def _end_wait(self, wall_ns: int) -> None:
        if self._waiting_since is not None:
            self.wait_ns += wall_ns - self._waiting_since
            self._waiting_since = None

    def status(self) -> dict:
        n = self.name
        return {f"{n}_waits": self.waits, f"{n}_wait_ms": self.wait_ns / 1e6, f"{n}_ran_without": self.ran_without,
                f"{n}_rejoins": self.rejoins, f"{n}_rejoin_steps": self.rejoin_steps}


class FrameBarrier(_Barrier):
    """The controller's side of the ``loop`` lockstep: no step at ``t`` while a frame that the
    bench announced as available at or before ``t`` has not reached it as a boresight measurement
    (accepted or not: the node then steps with what the in-process trial gives it), nor at or past
    the bench's horizon (before it, no frame not yet announced can become available)."""

    name = "frame"

    def __init__(self, clock: FollowedClock, peers: Peers | None = None, peer: str | None = "camera") -> None:
        super().__init__(peers, peer)
        self.clock = clock
        self._seen = -1
        self.resync_with(clock)

    def on_input(self, topic: str, msg) -> None:
        if topic == "camera/boresight":
            self._flowing()
            if msg.frame_seq > self._seen:
                self._seen = msg.frame_seq

    def _awaited(self, t_ns: int):
        horizon = self.clock.horizon_ns
        if horizon is None or t_ns >= horizon:
            if self.peers is not None and not self.peers.awaited("bench"):
                return None                       # no bench: no more frames will come
            return ("horizon", horizon)
        return self.clock.first_frame_due(t_ns, self._seen)


class CommandBarrier(_Barrier):
    """The servo's side of the ``loop`` lockstep. In-process, at each tick the controller steps
    before the servo, and the servo closes C_v on that tick's gyro sample with that tick's
    velocity command. So a gyro sample of instant ``t`` waits for the velocity command of the
    controller's tick at or before ``t``. A servo that joined a running rig (its first sample is
    not the trial's first instant) does not wait for commands older than the first one it
    receives: they were sent before it listened (and it must not act on them)."""

    name = "command"

    def __init__(self, period_ns: int, peers: Peers | None = None, peer: str | None = "controller") -> None:
        super().__init__(peers, peer)
        self.period_ns = period_ns
        self._newest = -1
        self._first: int | None = None
        self._joined_at: int | None = None

    def on_input(self, topic: str, msg) -> None:
        if topic == "controller/velocity_cmd":
            self._flowing()
            stamp = msg.header.stamp_ns
            if self._first is None:
                self._first = stamp
            if stamp > self._newest:
                self._newest = stamp

    def _awaited(self, t_ns: int):
        if self._joined_at is None:
            self._joined_at = t_ns
        tick = t_ns // self.period_ns * self.period_ns
        if self._joined_at > 0 and (self._first is None or tick < self._first):
            return None      # joined a running rig: nothing older than the first command is coming
        return ("command", tick) if self._newest < tick else None


def follower_clock(cfg, service: str = "") -> WallClock | FollowedClock:
    """The clock of ``service`` (any but the bench; "" for a tool such as the trial runner), from
    ``cfg.services``. In the ``loop`` lockstep each follower looks ahead of the newest tick by
    what it may compute before the bench gets there: the controller up to two frames (its
    barrier stops it at the first frame it lacks), the target its setpoint lead; the others not
    at all (no follower runs ahead of what it waits for: no deadlock)."""
    s = cfg.services
    if s.clock == "wall":
        return WallClock()
    if s.lockstep == "loop":
        lookahead = {"controller": round(2e9 / cfg.bench.frame_rate_hz), "target": s.target_lead_ns}.get(service, 0)
        return FollowedClock(max_ahead_ns=0, lookahead_ns=lookahead)
    # Ahead of the newest tick by at most one bench wake-up: a stalled bench stops time at once.
    return FollowedClock(max_ahead_ns=round(1e9 / s.host_tick_hz))
