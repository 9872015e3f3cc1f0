"""The service host's decisions as a pure core: what steps are due, what is held, when to wake.

The Zenoh host (:mod:`rig.hosts.host`) is a thin shell: it waits, reads its transport, asks the
rig's clock for the node's time, and hands both to :class:`HostCore`, which answers with what to
write. Nothing here reads a clock, sleeps or touches Zenoh, so every scheduling branch (periodic
steps on the node's own grid, catch-up after a late wake-up, input- and trigger-driven steps,
lockstep barriers, delayed delivery, the wake-up grid, timers) is unit-tested with plain numbers
(``tests/test_host_core.py``).

Time: ``now`` is the node's time (the rig's clock: wall, or the virtual bench's), ``wall`` the
wall clock of this process. Barriers decide on wall time how long an awaited input has been
missing; the steps themselves only ever see ``now``.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from rig.core.node import Node, Out


class Barrier(Protocol):
    """May the node step at ``t``? (a lockstep barrier: :mod:`rig.hosts.clock`)."""

    def on_input(self, topic: str, msg: Any) -> None: ...
    def may_step(self, t_ns: int, wall_ns: int) -> bool: ...
    def stepped(self, t_ns: int) -> None: ...
    def status(self) -> dict: ...


class StepPlan(Protocol):
    """When the node steps: :class:`Periodic`, :class:`OnInput` or :class:`OnTrigger`."""

    def due(self, now_ns: int, wall_ns: int, inbox: dict[str, list], barrier: Barrier | None) -> list[int]:
        """The instants to step at now (oldest first); the inbox goes to the first of them."""
        ...


@dataclass
class Periodic:
    """Steps on the node's own grid of ``period_ns``: every grid instant up to ``now``, each at its
    own time (a 5 kHz physics node on a 1 kHz wake-up steps five times). The first step is the
    first grid instant after the first time seen. A host that was away for longer than
    ``max_catchup_ns`` skips ahead instead of bursting through the gap (counted in
    ``overruns``); more than ``max_burst`` steps at once resynchronise the grid (counted). A time
    that goes back (the rig's clock never does, but a restarted bench is a new time base) starts
    the grid again from there (counted in ``rebased``) rather than waiting for the old time."""

    period_ns: int
    max_catchup_ns: int = 1_000_000_000
    max_burst: int = 1000
    next_ns: int | None = None      # set it (e.g. 0: a trial's world starts at t = 0) to fix the first step
    overruns: int = 0
    rebased: int = 0

    def due(self, now_ns: int, wall_ns: int, inbox: dict[str, list], barrier: Barrier | None) -> list[int]:
        p = self.period_ns
        if self.next_ns is None:
            self.next_ns = (now_ns // p + 1) * p
            return []
        if now_ns < self.next_ns - p:      # (after any call, next_ns - p <= the time then seen)
            self.rebased += 1
            self.next_ns = (now_ns // p + 1) * p
            return []
        if now_ns - self.next_ns > self.max_catchup_ns:
            # Stalled for longer than the node may catch up on (a wall-clock bench: its plant pauses
            # with the process instead of running open-loop through the stall in one burst).
            self.overruns += 1
            self.next_ns = (now_ns // p) * p
        steps: list[int] = []
        while self.next_ns <= now_ns:
            if barrier is not None and not barrier.may_step(self.next_ns, wall_ns):
                break      # an input due by then is still on its way (lockstep): wait for it
            steps.append(self.next_ns)
            self.next_ns += p
            if len(steps) > self.max_burst:
                self.overruns += 1
                self.next_ns = (now_ns // p + 1) * p
                break
        return steps


@dataclass
class OnInput:
    """Event-driven (period 0): one step at ``now`` whenever any input came."""

    def due(self, now_ns: int, wall_ns: int, inbox: dict[str, list], barrier: Barrier | None) -> list[int]:
        return [now_ns] if any(inbox.values()) else []


@dataclass
class OnTrigger:
    """Steps on each input on ``trigger`` (a sensor-triggered drive: the servo on each gyro frame),
    at once on anything ``urgent`` (an e-stop, never held by a barrier), and when the trigger has
    been silent for more than ``timeout_ns`` (the node then sees no new sample and can go safe)."""

    trigger: str
    urgent: tuple[str, ...] = ()
    timeout_ns: int = 10_000_000
    last_ns: int = 0

    def due(self, now_ns: int, wall_ns: int, inbox: dict[str, list], barrier: Barrier | None) -> list[int]:
        urgent = any(inbox.get(t) for t in self.urgent)
        triggered = bool(inbox.get(self.trigger))
        if not urgent and triggered and barrier is not None and not barrier.may_step(now_ns, wall_ns):
            return []      # lockstep: the input of this instant is on its way
        if triggered or urgent or now_ns - self.last_ns > self.timeout_ns:
            self.last_ns = now_ns
            return [now_ns]
        return []


@dataclass
class OnEach:
    """One step per input on ``trigger``, at the instant that input stands for (``time_of``: a
    gyro frame's period from its CAN counter, a camera frame's availability on the bench's clock;
    None: not known yet, wait), each step with that one input (:class:`HostCore` splits them):
    exact lockstep's form of a sensor-triggered node. Anything ``urgent`` steps at once at
    ``now`` (an e-stop, never held by a barrier)."""

    trigger: str
    time_of: Callable[[Any], int | None]
    urgent: tuple[str, ...] = ()

    def due(self, now_ns: int, wall_ns: int, inbox: dict[str, list], barrier: Barrier | None) -> list[int]:
        steps = []
        for sample in inbox.get(self.trigger, ()):
            t = self.time_of(sample)
            if t is None or (barrier is not None and not barrier.may_step(t, wall_ns)):
                break
            steps.append(t)
        if not steps and any(inbox.get(t) for t in self.urgent):
            return [now_ns]
        return steps


def plan_for(node: Node, trigger: str | None = None, urgent: tuple[str, ...] = (), trigger_timeout_ns: int = 10_000_000,
             max_catchup_ns: int = 1_000_000_000, time_of: Callable[[Any], int | None] | None = None,
             first_ns: int | None = None) -> StepPlan:
    """The step plan of ``node``: on each trigger input at its instant if ``time_of`` is given,
    on a trigger topic, else periodic, else on input."""
    if trigger is not None and time_of is not None:
        return OnEach(trigger, time_of, tuple(urgent))
    if trigger is not None:
        return OnTrigger(trigger, tuple(urgent), trigger_timeout_ns)
    if node.period_ns:
        return Periodic(node.period_ns, max_catchup_ns, next_ns=first_ns)
    return OnInput()


@dataclass
class Update:
    """What one wake-up decided: the outputs to write now (in order) and the steps taken."""

    outs: list[Out] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)

    @property
    def stepped(self) -> bool:
        return bool(self.steps)


class HostCore:
    """The node, its inbox, the outputs it holds for later delivery, and its step plan.

    ``offer`` takes decoded inputs (the barrier sees each), ``update(now, wall)`` runs the steps
    that are due and returns what to write. Inputs that arrive between steps wait in the inbox for
    the next step: nothing is lost. A step that raises is counted (``step_errors``) and reported
    through ``on_step_error``; the host goes on.

    Timed inputs (``release``: topic -> the instant a message becomes usable, e.g. a frame's
    availability, a command's stamp) travel ahead of their time and are held until a step at or
    after that instant, as the in-process scheduler would deliver them. Outputs on ``early``
    topics are written at once even when they name a later delivery (the receiver releases them
    by the time they carry); all others are held until ``deliver_ns``.
    """

    def __init__(self, node: Node, plan: StepPlan, barrier: Barrier | None = None,
                 on_step_error: Callable[[int], None] | None = None,
                 release: dict[str, Callable[[Any], int]] | None = None, early: frozenset[str] = frozenset(),
                 max_hold_ns: int = 500_000_000) -> None:
        self.node = node
        self.plan = plan
        self.barrier = barrier
        self.inbox: dict[str, list] = {t: [] for t in node.subscriptions}
        self._pending: list[tuple[int, int, Out]] = []
        self._order = 0
        self.step_errors = 0
        self.on_step_error = on_step_error
        self.release = release or {}
        self.early = early
        self._held: list[tuple[int, int, str, Any]] = []     # timed inputs not yet due
        # A timed input more than this ahead of the newest time known is refused (a forged or
        # broken stamp must not be acted on, late, seconds from now), counted in too_early.
        self.max_hold_ns = max_hold_ns
        self.too_early = 0
        self._now: int | None = None

    # -- inputs -----------------------------------------------------------------------
    def offer(self, topic: str, msgs: list) -> None:
        if not msgs:
            return
        if self.barrier is not None:
            for msg in msgs:
                self.barrier.on_input(topic, msg)
        box = self.inbox.get(topic)
        if box is None:
            return
        at = self.release.get(topic)
        if at is None:
            box.extend(msgs)
            return
        for msg in msgs:
            t = at(msg)
            if self._now is not None and t - self._now > self.max_hold_ns:
                self.too_early += 1
                continue
            self._order += 1
            heapq.heappush(self._held, (t, self._order, topic, msg))

    def _release(self, t_ns: int) -> None:
        held = self._held
        while held and held[0][0] <= t_ns:
            _, _, topic, msg = heapq.heappop(held)
            self.inbox[topic].append(msg)

    # -- steps ------------------------------------------------------------------------
    def update(self, now_ns: int, wall_ns: int, present_ns: int | None = None) -> Update:
        """The steps due at ``now_ns``. ``present_ns``: the bench's own time when this host's clock
        looks ahead of it (a periodic node that joins starts its grid there, not at the lookahead)."""
        self._now = now_ns
        plan = self.plan
        if present_ns is not None and isinstance(plan, Periodic) and plan.next_ns is None:
            plan.next_ns = -(-present_ns // plan.period_ns) * plan.period_ns
        res = Update(self.due_outputs(now_ns))
        split = self.plan.trigger if isinstance(self.plan, OnEach) else None
        for t in self.plan.due(now_ns, wall_ns, self.inbox, self.barrier):
            self._release(t)
            self._take(now_ns, self._step(t, split), res.outs)
            res.steps.append(t)
            if self.barrier is not None:
                self.barrier.stepped(t)
        return res

    def _step(self, t_ns: int, split: str | None = None) -> list[Out]:
        if split is not None and len(self.inbox[split]) > 1:
            # One trigger input per step (OnEach): this step takes the oldest, the rest wait.
            inbox = {t: ([] if t == split else v) for t, v in self.inbox.items()}
            inbox[split] = [self.inbox[split].pop(0)]
            self.inbox = {t: ([] if t != split else self.inbox[split]) for t in self.inbox}
        else:
            inbox, self.inbox = self.inbox, {t: [] for t in self.inbox}
        try:
            return self.node.step(t_ns, inbox) or []
        except Exception:  # noqa: BLE001 - a service must outlive one bad step (counted, reported)
            self.step_errors += 1
            if self.on_step_error is not None:
                self.on_step_error(self.step_errors)
            return []

    def _take(self, now_ns: int, outs: list[Out], into: list[Out]) -> None:
        for out in outs:
            if out.deliver_ns is not None and out.deliver_ns > now_ns and out.topic not in self.early:
                self._order += 1
                heapq.heappush(self._pending, (out.deliver_ns, self._order, out))
            else:
                into.append(out)

    def due_outputs(self, now_ns: int) -> list[Out]:
        """Held outputs whose delivery time has come."""
        out = []
        while self._pending and self._pending[0][0] <= now_ns:
            out.append(heapq.heappop(self._pending)[2])
        return out

    def pending(self) -> list[tuple[int, Out]]:
        """(delivery time, output) of everything held, in no particular order."""
        return [(at, out) for at, _, out in self._pending]

    def finish(self, now_ns: int) -> list[Out]:
        """End of the service: what came since the last step is still handled (the recorder writes
        it), the node's final outputs (motors safe, blocks flushed), and everything still held."""
        outs: list[Out] = []
        if any(self.inbox.values()):
            self._take(now_ns, self._step(now_ns), outs)
        self._take(now_ns, list(self.node.finish(now_ns) or []), outs)
        while self._pending:
            outs.append(heapq.heappop(self._pending)[2])
        return outs


@dataclass
class WakeGrid:
    """The host's wake-ups on the wall clock, every ``tick_ns`` from ``start``. Input may wake it
    early (that wake-up does not move the grid). After a stall of more than ``max_behind`` ticks
    the grid restarts from now instead of bursting to catch up (counted in ``overruns``)."""

    tick_ns: int
    next_ns: int
    max_behind: int = 100
    overruns: int = 0

    def timeout_ns(self, wall_ns: int) -> int:
        return self.next_ns - wall_ns

    def early(self, wall_ns: int) -> bool:
        return wall_ns < self.next_ns

    def lateness_ns(self, wall_ns: int) -> int:
        return max(wall_ns - self.next_ns, 0)

    def advance(self, wall_ns: int) -> None:
        self.next_ns += self.tick_ns
        if wall_ns - self.next_ns > self.max_behind * self.tick_ns:
            self.overruns += 1
            self.next_ns = wall_ns + self.tick_ns


@dataclass
class Every:
    """A periodic timer on the wall clock (status each second, watchdog pings): ``due(wall)`` is
    True once per period; a timer that fell behind fires once and keeps its phase."""

    period_ns: int
    next_ns: int

    def due(self, wall_ns: int) -> bool:
        if wall_ns < self.next_ns:
            return False
        self.next_ns += self.period_ns
        if self.next_ns <= wall_ns:
            self.next_ns = wall_ns + self.period_ns
        return True
