"""The deterministic multi-rate scheduler: the in-process host of a graph of pure nodes.

The :class:`Scheduler` advances a simulated clock in integer nanoseconds at the base rate (the
fastest node's rate; every other rate divides it). At each instant the due nodes run in the
order they were added, and every message published is visible to the nodes that run after it,
at that instant or later. A node may publish with a later ``deliver_ns`` (a camera's readout
delay): the scheduler holds the message until then. Same nodes, same seeds -> same messages.

A pair of nodes that close a loop every base tick (the bench and the servo: gyro one way, drive
the other) may be fused (:meth:`Scheduler.fuse`): over the ticks where nothing else is due and
nothing is in flight, the scheduler calls their quiet steps back to back and hands the link values
over directly, instead of routing two messages a tick. Each node says when its tick is the usual
one (``quiet``) and its ``quiet_step`` does exactly what its ``step`` would, so the messages are
the same either way (tests/test_fused_loop.py compares them).

A fused pair may also run whole spans in one call (``fuse(..., span=...)``): a kernel that knows
both nodes computes every tick of a span at once (rig.nodes.loop_span: the velocity loop as a
lifted linear map). A span runs from a tick where both nodes are on their usual path to the next
instant anything else can happen (a delivery, another node due, the end of the run), and may
hold the ticks of *feeders*: nodes whose input nothing in the span can change (the controller,
between frames), which are stepped first, ahead of the span, their commands to the pair handed
to the kernel. The kernel checks that every tick of the span is a usual one; where it is not, the
feeders' steps are undone (``span_state`` / ``restore_span_state``) and the ticks are stepped as
above. The messages are those of the ticks stepped one by one, in the same order, with the
kernel's own arithmetic (tests/test_loop_span.py).
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

from rig.core.node import Node, Out

Tap = Callable[[int, str, Any], None]


class NodeError(RuntimeError):
    """A node's step raised: which node, when, and the exception (as ``__cause__``)."""

    def __init__(self, node: str, t_ns: int, exc: BaseException) -> None:
        super().__init__(f"{node} raised at {t_ns / 1e9:.6f} s: {type(exc).__name__}: {exc}")
        self.node, self.t_ns, self.exc = node, t_ns, exc


@dataclass(eq=False)          # (compared and hashed by identity: a slot is one node's place)
class _Slot:
    node: Node
    every: int
    inbox: dict[str, list[Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.lists = tuple(self.inbox.values())      # cleared after each step


MAX_CYCLE = 100_000      # a longer cycle of rates (odd periods) is computed tick by tick instead


@dataclass
class _Fused:
    """A fused pair: ``first`` publishes ``forward`` to ``second`` at each tick, ``second``
    publishes ``back`` to ``first`` for the next; ``runs[k]``: fusable ticks from cycle tick k on."""

    first: _Slot
    second: _Slot
    forward: str
    back: str
    runs: list[int]
    kernel: Any = None                  # the pair's span kernel, if it has one
    feeders: tuple[_Slot, ...] = ()     # nodes that may be stepped ahead of a span
    span_runs: list[int] = field(default_factory=list)   # ticks from cycle tick k that a span may hold
    retry_tick: int = 0                 # no span is tried before this tick (one was just refused)
    order: dict = field(default_factory=dict)    # slot -> its place in the step order (by identity)


def _runs(fusable: list[bool]) -> list[int]:
    """For each tick k of a cycle: how many ticks from k on are ``fusable`` (runs that wrap the
    cycle included; the whole cycle's length when every tick is)."""
    n = len(fusable)
    if all(fusable):
        return [n] * n
    runs = [0] * n
    for k in range(2 * n - 1, -1, -1):        # twice round: runs that wrap the cycle
        runs[k % n] = runs[(k + 1) % n] + 1 if fusable[k % n] else 0
    return runs


class Scheduler:
    """Deterministic in-process host for a graph of nodes on a simulated clock."""

    def __init__(self, base_period_ns: int) -> None:
        if base_period_ns <= 0:
            raise ValueError("base period must be > 0 ns")
        self.base_period_ns = base_period_ns
        self._slots: list[_Slot] = []
        self._subs: dict[str, list[_Slot]] = {}
        self._pending: list[tuple[int, int, str, Any]] = []
        self._order = 0
        self._taps: list[tuple[Tap, frozenset[str] | None]] = []
        self._routes: dict[str, tuple[tuple[Tap, ...], tuple[list[Any], ...]]] = {}
        self._cycle: list[tuple[_Slot, ...]] | None = None
        self._fuse: tuple[str, str, str, str] | None = None
        self._span: Callable[[Node, Node], Any] | None = None
        self._fused: _Fused | None = None
        self.fused_ticks = 0     # ticks run fused (for benchmarks and tests)
        self.span_ticks = 0      # of which in spans
        self.spans_refused = 0   # spans computed and not taken (a limit acted in them)
        self.t_ns = 0
        self.tick = 0
        self.step_seconds: dict[str, float] | None = None   # per-node CPU time, when profiling

    def profile(self) -> None:
        """Measure the time spent in each node's step (for benchmarks; costs ~0.2 us a step)."""
        self.step_seconds = {slot.node.name: 0.0 for slot in self._slots}

    def add(self, node: Node) -> None:
        # period 0: event-driven, the node runs at any instant where it has new input.
        every, rem = divmod(node.period_ns, self.base_period_ns)
        if rem or (every < 1 and node.period_ns != 0):
            raise ValueError(f"{node.name}: period {node.period_ns} ns is not a multiple of the base "
                             f"period {self.base_period_ns} ns")
        slot = _Slot(node, every, {t: [] for t in node.subscriptions})
        self._slots.append(slot)
        for topic in node.subscriptions:
            self._subs.setdefault(topic, []).append(slot)
        self._routes.clear()
        self._cycle = None

    def fuse(self, first: str, second: str, forward: str, back: str,
             span: Callable[[Node, Node], Any] | None = None) -> None:
        """Run the nodes ``first`` and ``second`` as one loop wherever they can be: see the module's
        docstring. It applies only where it cannot change a message: both step at every base tick
        and have quiet steps (a node wrapped by fault injection has none), ``forward`` is heard by
        ``second`` alone and ``back`` by ``first`` alone, and no tap observes either. ``span``:
        makes the pair's span kernel from the two nodes (None where they cannot have one)."""
        self._fuse = (first, second, forward, back)
        self._span = span
        self._cycle = None

    def _fusion(self, table: list[tuple[_Slot, ...]] | None) -> _Fused | None:
        if self._fuse is None or not table:
            return None
        first, second, forward, back = self._fuse
        by_name = {slot.node.name: slot for slot in self._slots}
        a, b = by_name.get(first), by_name.get(second)
        if (a is None or b is None or a.every != 1 or b.every != 1
                or self._slots.index(a) > self._slots.index(b)
                or not all(hasattr(type(s.node), f) for s in (a, b) for f in ("quiet", "quiet_step"))
                or self._subs.get(forward) != [b] or self._subs.get(back) != [a]
                or self._route(forward)[0] or self._route(back)[0]):
            return None
        fused = _Fused(a, b, forward, back, _runs([all(s in (a, b) or s.every == 0 for s in slots) for slots in table]))
        kernel = self._span(a.node, b.node) if self._span is not None else None
        if kernel is not None:
            feeders = tuple(s for s in self._slots if s.every and s not in (a, b)
                            and callable(getattr(type(s.node), "span_state", None)))
            fused.kernel, fused.feeders = kernel, feeders
            fused.order = {s: i for i, s in enumerate(self._slots)}
            fused.span_runs = _runs([all(s in (a, b) or s.every == 0 or s in feeders for s in slots) for slots in table])
        return fused

    def tap(self, fn: Tap, topics: Iterable[str] | None = None) -> None:
        """Observe every delivered message (the recorder): ``fn(t_ns, topic, msg)``, optionally
        only on ``topics``."""
        self._taps.append((fn, frozenset(topics) if topics is not None else None))
        self._routes.clear()
        self._cycle = None        # (and the fusion: a tap may observe a fused link)

    def _route(self, topic: str) -> tuple[tuple[Tap, ...], tuple[list[Any], ...]]:
        """Who gets a message on ``topic``: the taps that observe it, then the subscribers' inboxes."""
        route = self._routes.get(topic)
        if route is None:
            route = self._routes[topic] = (
                tuple(fn for fn, only in self._taps if only is None or topic in only),
                tuple(slot.inbox[topic] for slot in self._subs.get(topic, ())))
        return route

    def _deliver(self, t_ns: int, topic: str, msg: Any) -> bool:
        """To the taps and the subscribers' inboxes now; whether a node's inbox got it."""
        fns, inboxes = self._routes.get(topic) or self._route(topic)
        for fn in fns:
            fn(t_ns, topic, msg)
        for inbox in inboxes:
            inbox.append(msg)
        return bool(inboxes)

    def _publish(self, t_ns: int, outs: Iterable[Out]) -> bool:
        """Hold what names a later delivery, deliver the rest now (run_until's inner loop does the
        same inline, its hot path: a change here is a change there); whether a node heard any of
        it now (a fused span ends)."""
        reached = False
        for out in outs:
            if out.deliver_ns is not None and out.deliver_ns > t_ns:
                self._order += 1
                heapq.heappush(self._pending, (out.deliver_ns, self._order, out.topic, out.msg))
            elif self._deliver(t_ns, out.topic, out.msg):
                reached = True
        return reached

    def _candidates(self, tick: int) -> tuple[_Slot, ...]:
        """The slots that may run at ``tick``, in order: the periodic ones due, and every
        event-driven one (it runs if it has input)."""
        return tuple(s for s in self._slots if (s.every == 0 or tick % s.every == 0))

    def _due_cycle(self) -> list[tuple[_Slot, ...]] | None:
        """The candidates of every tick of one cycle of the rates (their least common multiple),
        computed once: which nodes are due is a pure function of ``tick % cycle``."""
        if self._cycle is None:
            cycle = math.lcm(*(s.every for s in self._slots if s.every)) if self._slots else 1
            self._cycle = [self._candidates(k) for k in range(cycle)] if cycle <= MAX_CYCLE else []
            self._fused = self._fusion(self._cycle)
        return self._cycle or None

    def _step_slot(self, slot: _Slot, t_ns: int) -> None:
        """One node's step at ``t_ns`` and its publication (run_until's inner loop inlines this)."""
        if not slot.every and not any(slot.lists):
            return
        timing = self.step_seconds
        try:
            t0 = time.perf_counter() if timing is not None else 0.0
            outs = slot.node.step(t_ns, slot.inbox)
            if timing is not None:
                timing[slot.node.name] += time.perf_counter() - t0
        except Exception as exc:
            raise NodeError(slot.node.name, t_ns, exc) from exc
        for lst in slot.lists:
            lst.clear()
        self._publish(t_ns, outs or ())

    def _run_fused(self, f: _Fused, t: int, n: int, slots: tuple[_Slot, ...]) -> int:
        """Up to ``n`` ticks from ``t`` fused (``slots``: the first one's candidates): the ticks done.
        It stops before a tick where a message is due or either node's tick is not the usual one,
        and after one whose outputs reached a node (the rest of that tick steps as usual)."""
        a, b = f.first.node, f.second.node
        drives = f.first.inbox[f.back]
        if (len(drives) != 1 or any(lst for lst in f.first.lists if lst is not drives) or any(f.second.lists)
                or any(s.lists and any(s.lists) for s in slots if not s.every)):
            return 0
        drive = drives[0]
        base, pending = self.base_period_ns, self._pending
        step_a, step_b = ((a.quiet_step, b.quiet_step) if self.step_seconds is None else
                          (self._timed(a.name, a.quiet_step), self._timed(b.name, b.quiet_step)))
        outs: list[Out] = []
        done = 0
        node = None                  # the node stepping now (a tap's own error is not a node's)
        try:
            while done < n:
                if (pending and pending[0][0] <= t) or not (a.quiet(t, drive) and b.quiet(t)):
                    break
                node = a
                gyro = step_a(t, drive, outs)
                node = None
                if outs:
                    reached = self._publish(t, outs)
                    outs = []
                    if reached:          # a node hears it at this instant: the tick's rest as usual
                        drives.clear()
                        f.second.inbox[f.forward].append(gyro)
                        for slot in slots[slots.index(f.first) + 1:]:
                            self._step_slot(slot, t)
                        return done + 1
                node = b
                drive = step_b(t, gyro, outs)
                node = None
                done += 1
                if outs:
                    reached = self._publish(t, outs)
                    outs = []
                    if reached:
                        break
                t += base
        except Exception as exc:
            if node is None:
                raise
            raise NodeError(node.name, t, exc) from exc
        drives[0] = drive            # (for the next tick, as the second one's step would have)
        return done

    def _run_span(self, f: _Fused, t: int, tick: int, n: int) -> int:
        """Up to ``n`` ticks from ``t`` (the scheduler's tick ``tick``) as one span of the fused
        pair's kernel, with its feeders stepped ahead (the module's docstring): the ticks done, 0
        where the span is not taken (nothing changed; the ticks are then stepped as usual)."""
        a, b, kernel = f.first, f.second, f.kernel
        drives = a.inbox[f.back]
        if len(drives) != 1 or any(lst for s in self._slots for lst in s.lists if lst is not drives):
            return 0
        n = kernel.bound(t, n, drives[0])
        if not n:
            return 0
        base, timing, order = self.base_period_ns, self.step_seconds, f.order
        saved = [(s, s.node.span_state()) for s in f.feeders]
        fed = self._feed(f, t, tick, n)
        t0 = time.perf_counter() if timing is not None else 0.0
        span = kernel.advance(t, n, fed[0]) if fed is not None else None
        if span is None:
            for slot, state in saved:
                slot.node.restore_span_state(state)
            f.retry_tick = tick + n
            self.spans_refused += 1
            return 0
        events, drive = kernel.commit(span)
        if timing is not None:
            timing["loop span"] = timing.get("loop span", 0.0) + time.perf_counter() - t0
        # What the span published, in the order its ticks would have: by tick, then by node.
        ia, ib = order[a], order[b]
        merged = sorted([(k, ia, outs) for k, outs, _ in events] + [(k, ib, outs) for k, _, outs in events] + fed[1],
                        key=lambda e: (e[0], e[1]))
        for k, _, outs in merged:
            if outs:
                self._publish(t + k * base, outs)
        commands = b.inbox.get(kernel.command_topic)
        if commands is not None:
            commands.clear()               # (the kernel took the commands the feeders sent it)
        drives[0] = drive
        return n

    def _feed(self, f: _Fused, t: int, tick: int, n: int) -> tuple[list, list] | None:
        """The feeders' steps over the span of ``n`` ticks from ``t``: ``(the commands to the
        pair's second node as its kernel takes them, (tick index, step rank, outputs) of every
        step)``; None where one of them would leave the span's premises (a command the kernel
        cannot take, an output another node would hear, a step that raises)."""
        kernel, base, timing = f.kernel, self.base_period_ns, self.step_seconds
        command_topic, command = kernel.command_topic, kernel.command
        command_inbox = f.second.inbox.get(command_topic)
        routes, route_of = self._routes, self._route
        commands: list[tuple[int, float, float]] = []
        fed: list[tuple[int, int, list[Out]]] = []
        for slot in f.feeders:
            ks = range(-tick % slot.every, n, slot.every)
            rank = f.order[slot]
            t0 = time.perf_counter() if timing is not None else 0.0
            try:
                # The feeder's steps, at once where the kernel can compute them, else one by one.
                steps = kernel.ahead(slot.node, [t + k * base for k in ks])
                if steps is None:
                    steps = [slot.node.step(t + k * base, slot.inbox) or [] for k in ks]
            except Exception:          # (stepped again as usual, it raises there, at its tick)
                return None
            if timing is not None:
                timing[slot.node.name] += time.perf_counter() - t0
            for k, outs in zip(ks, steps):
                for topic, msg, deliver_ns in outs:
                    inboxes = (routes.get(topic) or route_of(topic))[1]
                    if (topic == command_topic and deliver_ns is None and len(inboxes) == 1
                            and inboxes[0] is command_inbox):
                        cmd = command(msg)
                        if cmd is None:
                            return None
                        commands.append((k, *cmd))
                    elif inboxes:              # it would reach a node in the span: not a span
                        return None
                fed.append((k, rank, outs))
        if len(f.feeders) > 1:
            commands.sort(key=lambda c: c[0])
        return commands, fed

    def _timed(self, name: str, fn: Callable) -> Callable:
        """``fn`` with its time added to ``name``'s step time (profiling)."""
        timing = self.step_seconds

        def timed(*args):
            t0 = time.perf_counter()
            try:
                return fn(*args)
            finally:
                timing[name] += time.perf_counter() - t0
        return timed

    def run_until(self, end_ns: int, progress: Callable[[int], None] | None = None,
                  progress_every: int = 0) -> None:
        """Run every instant t with t < end_ns."""
        pending = self._pending
        table = self._due_cycle()
        cycle = len(table) if table else 0
        timing = self.step_seconds
        base = self.base_period_ns
        routes = self._routes
        route_of = self._route
        fused = self._fused
        while self.t_ns < end_ns:
            t = self.t_ns
            while pending and pending[0][0] <= t:
                _, _, topic, msg = heapq.heappop(pending)
                self._deliver(t, topic, msg)
            tick = self.tick
            if fused is not None:
                k = tick % cycle
                most = -(-(end_ns - t) // base)
                if progress is not None and progress_every:
                    most = min(most, progress_every - tick % progress_every)
                done = 0
                if fused.kernel is not None and fused.span_runs[k] and tick >= fused.retry_tick:
                    n = min(fused.span_runs[k], most)
                    if pending:
                        n = min(n, -(-(pending[0][0] - t) // base))
                    done = self._run_span(fused, t, tick, n)
                    self.span_ticks += done
                if not done and fused.runs[k]:
                    done = self._run_fused(fused, t, min(fused.runs[k], most), table[k])
                if done:
                    self.fused_ticks += done
                    self.tick = tick = tick + done
                    self.t_ns = tick * base
                    if progress is not None and progress_every and tick % progress_every == 0:
                        progress(self.t_ns)
                    continue
            for slot in (table[tick % cycle] if table else self._candidates(tick)):
                if not slot.every and not any(slot.lists):
                    continue
                try:
                    if timing is None:
                        outs = slot.node.step(t, slot.inbox)
                    else:
                        t0 = time.perf_counter()
                        outs = slot.node.step(t, slot.inbox)
                        timing[slot.node.name] += time.perf_counter() - t0
                except Exception as exc:
                    raise NodeError(slot.node.name, t, exc) from exc
                for lst in slot.lists:
                    lst.clear()
                # What it published (inline _publish, the hot path): held until its delivery
                # time, or to the taps and the subscribers' inboxes now.
                for topic, msg, deliver_ns in outs or ():
                    if deliver_ns is not None and deliver_ns > t:
                        self._order += 1
                        heapq.heappush(pending, (deliver_ns, self._order, topic, msg))
                        continue
                    fns, inboxes = routes.get(topic) or route_of(topic)
                    for fn in fns:
                        fn(t, topic, msg)
                    for inbox in inboxes:
                        inbox.append(msg)
            self.tick = tick + 1
            self.t_ns = self.tick * base
            if progress is not None and progress_every and self.tick % progress_every == 0:
                progress(self.t_ns)

    def finish(self) -> None:
        """End of run at the current time: deliver what is in flight, let event-driven nodes handle
        it (a frame read out at the last instant is still centroided), then let every node flush
        (partial blocks, safe commands). Nothing published is lost. A node that raises here (its
        step or its flush) does not keep the others from flushing (the servo still commands the
        motors safe): the first such failure is raised as :class:`NodeError` once all are done."""
        t = self.t_ns
        failures: list[NodeError] = []
        self._drain(t)
        for slot in self._slots:
            if slot.every == 0:
                try:
                    self._step_slot(slot, t)
                except NodeError as exc:
                    failures.append(exc)
        for slot in self._slots:
            try:
                outs = slot.node.finish(t)
            except Exception as exc:
                failures.append(NodeError(slot.node.name, t, exc))
                continue
            self._publish(t, outs or ())
        self._drain(t)
        if failures:
            raise failures[0] from failures[0].exc

    def _drain(self, t: int) -> None:
        """Deliver everything in flight now."""
        while self._pending:
            _, _, topic, msg = heapq.heappop(self._pending)
            self._deliver(t, topic, msg)
