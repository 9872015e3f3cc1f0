"""The deterministic multi-rate scheduler."""

from __future__ import annotations

import pytest

from rig.core.node import Out
from rig.runners.scheduler import Scheduler


class Recorder:
    def __init__(self, name, period_ns, subs=(), publish=None):
        self.name, self.period_ns, self.subscriptions = name, period_ns, tuple(subs)
        self.calls, self.seen, self.publish = [], [], publish

    def step(self, t, inbox):
        self.calls.append(t)
        for topic in self.subscriptions:
            self.seen += [(t, topic, msg) for msg in inbox[topic]]
        return self.publish(t) if self.publish else []

    def finish(self, t):
        return []


def test_nodes_run_at_their_own_rates_on_the_simulated_clock():
    s = Scheduler(100)
    fast, slow = Recorder("fast", 100), Recorder("slow", 500)
    s.add(fast)
    s.add(slow)
    s.run_until(1000)
    assert fast.calls == list(range(0, 1000, 100)) and slow.calls == [0, 500]


def test_messages_reach_later_nodes_at_the_same_instant_and_earlier_ones_next_tick():
    s = Scheduler(10)
    late = Recorder("late", 10, ["a"])
    s.add(Recorder("pub", 10, publish=lambda t: [Out("a", t)]))
    s.add(late)
    early = Recorder("early", 10, ["a"])
    s2 = Scheduler(10)
    s2.add(early)
    s2.add(Recorder("pub", 10, publish=lambda t: [Out("a", t)]))
    s.run_until(30)
    s2.run_until(30)
    assert [(t, msg) for t, _, msg in late.seen] == [(0, 0), (10, 10), (20, 20)]
    assert [(t, msg) for t, _, msg in early.seen] == [(10, 0), (20, 10)]


def test_delayed_delivery_is_held_until_its_time():
    s = Scheduler(10)
    s.add(Recorder("cam", 100, publish=lambda t: [Out("frame", t, deliver_ns=t + 35)]))
    sub = Recorder("sub", 10, ["frame"])
    s.add(sub)
    s.run_until(300)
    assert [(t, msg) for t, _, msg in sub.seen] == [(40, 0), (140, 100), (240, 200)]


def test_event_driven_node_runs_only_when_it_has_input():
    s = Scheduler(10)
    s.add(Recorder("pub", 50, publish=lambda t: [Out("x", t)]))
    ev = Recorder("ev", 0, ["x"])
    s.add(ev)
    s.run_until(200)
    assert ev.calls == [0, 50, 100, 150]


def test_tap_sees_every_delivered_message_and_finish_delivers_in_flight_ones():
    s = Scheduler(10)
    s.add(Recorder("pub", 10, publish=lambda t: [Out("x", t, deliver_ns=t + 25)]))
    seen = []
    s.tap(lambda t, topic, msg: seen.append(msg))
    s.run_until(50)
    s.finish()
    assert seen == [0, 10, 20, 30, 40]


def test_a_period_that_is_not_a_multiple_of_the_base_is_refused():
    with pytest.raises(ValueError):
        Scheduler(100).add(Recorder("odd", 150))


def _odd_rates_run():
    s = Scheduler(10)
    nodes = [Recorder("a", 70, publish=lambda t: [Out("x", ("a", t))]),
             Recorder("ev", 0, ["x", "y"], publish=lambda t: [Out("z", ("ev", t))]),
             Recorder("b", 110, ["z"], publish=lambda t: [Out("y", ("b", t), deliver_ns=t + 35)]),
             Recorder("c", 10, ["x", "y", "z"])]
    for n in nodes:
        s.add(n)
    s.run_until(3000)
    return [(n.calls, n.seen) for n in nodes]


def test_the_precomputed_cycle_of_rates_runs_exactly_what_tick_by_tick_runs(monkeypatch):
    import rig.runners.scheduler as sched

    table = _odd_rates_run()                      # cycle of 7 x 11 ticks, computed once
    monkeypatch.setattr(sched, "MAX_CYCLE", 10)   # too long a cycle: due nodes found tick by tick
    assert _odd_rates_run() == table
    calls = dict(zip("a ev b c".split(), (c for c, _ in table)))
    assert calls["a"] == list(range(0, 3000, 70)) and calls["b"] == list(range(0, 3000, 110))
    assert calls["ev"] == sorted(set(calls["a"]) | {t + 40 for t in calls["b"] if t + 40 < 3000})
