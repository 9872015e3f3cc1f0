"""The service host's scheduling as a pure core (rig/hosts/core.py), and the shell around it driven
by a fake wall clock and a fake transport: every branch that used to need real processes."""

from __future__ import annotations

import itertools

import pytest

from rig.core import messages as m
from rig.core.node import Link, Out
from rig.core.topics import BORESIGHT, CLOCK, STATUS, VELOCITY_CMD, key
from rig.hosts.clock import BenchClock, FollowedClock, WallClock
from rig.hosts.core import (
    Every,
    HostCore,
    OnEach,
    OnInput,
    OnTrigger,
    Periodic,
    WakeGrid,
    plan_for,
)
from rig.hosts.host import Probes, ServiceHost

MS = 1_000_000
US = 1_000


class Recording:
    """A node that records each step (time and inbox) and answers with what it is told to."""

    def __init__(self, name="n", period_ns=0, subscriptions=("in",), answer=None, fail_at=(), finish_topic="out"):
        self.name, self.period_ns, self.subscriptions = name, period_ns, tuple(subscriptions)
        self.finish_topic = finish_topic
        self.steps: list[tuple[int, dict]] = []
        self.answer = answer or (lambda t, inbox: [])
        self.fail_at = set(fail_at)
        self.finished_at = None

    def step(self, t, inbox):
        if t in self.fail_at:
            raise RuntimeError("boom")
        self.steps.append((t, {k: list(v) for k, v in inbox.items()}))
        return self.answer(t, inbox)

    def finish(self, t):
        self.finished_at = t
        return [Out(self.finish_topic, ("finished", t))]


class Gate:
    """A barrier that refuses instants at or after ``block_from`` and records what it saw."""

    def __init__(self, block_from=None):
        self.block_from = block_from
        self.inputs: list = []
        self.stepped_at: list[int] = []

    def on_input(self, topic, msg):
        self.inputs.append((topic, msg))

    def may_step(self, t, wall):
        return self.block_from is None or t < self.block_from

    def stepped(self, t):
        self.stepped_at.append(t)

    def status(self):
        return {"gate": True}


# ----------------------------------------------------------------------------- step plans

def test_a_periodic_node_first_steps_at_the_grid_instant_after_the_first_time_it_sees():
    p = Periodic(period_ns=1 * MS)
    assert p.due(5_300_000, 0, {}, None) == []
    assert p.due(5_999_999, 0, {}, None) == []
    assert p.due(6 * MS, 0, {}, None) == [6 * MS]


def test_a_periodic_node_steps_every_grid_instant_up_to_now_each_at_its_own_time():
    p = Periodic(period_ns=200 * US)   # 5 kHz physics on a 1 kHz wake-up
    p.due(0, 0, {}, None)
    assert p.due(1 * MS, 0, {}, None) == [200 * US, 400 * US, 600 * US, 800 * US, 1 * MS]


def test_a_periodic_node_skips_ahead_after_a_stall_longer_than_its_catch_up_and_counts_it():
    p = Periodic(period_ns=1 * MS, max_catchup_ns=5 * MS)
    p.due(0, 0, {}, None)
    assert p.due(1 * MS, 0, {}, None) == [1 * MS]
    assert p.due(100 * MS, 0, {}, None) == [100 * MS]      # not 99 steps at once
    assert p.overruns == 1


def test_a_periodic_node_follows_a_new_time_base_at_once_instead_of_waiting_for_the_old_time():
    """A restarted bench starts its time again at 0: its followers step on the new grid from
    there, not from where the old one was (hours ahead, in a standing rig)."""
    p = Periodic(period_ns=1 * MS)
    p.due(0, 0, {}, None)
    assert p.due(3_600_000 * MS, 0, {}, None)[-1] == 3_600_000 * MS   # (an hour of steps, skipped ahead)
    assert p.due(2 * MS, 0, {}, None) == [] and p.rebased == 1      # the new time base: a grid from there
    assert p.due(4 * MS, 0, {}, None) == [3 * MS, 4 * MS]
    assert p.due(4 * MS, 0, {}, None) == [] and p.rebased == 1      # the same time again is no new base


def test_a_periodic_node_more_than_its_burst_behind_resynchronises_and_counts_it():
    p = Periodic(period_ns=1 * MS, max_catchup_ns=10**12, max_burst=10)
    p.due(0, 0, {}, None)
    steps = p.due(50 * MS, 0, {}, None)
    assert len(steps) == 11 and p.overruns == 1 and p.next_ns == 51 * MS


def test_a_barrier_stops_periodic_steps_at_the_first_instant_it_refuses_and_they_come_later():
    p, gate = Periodic(period_ns=1 * MS), Gate(block_from=3 * MS)
    p.due(0, 0, {}, gate)
    assert p.due(5 * MS, 0, {}, gate) == [1 * MS, 2 * MS]
    gate.block_from = None
    assert p.due(5 * MS, 0, {}, gate) == [3 * MS, 4 * MS, 5 * MS]


def test_an_event_driven_node_steps_only_when_input_came():
    p = OnInput()
    assert p.due(7, 0, {"in": []}, None) == []
    assert p.due(7, 0, {"in": [1]}, None) == [7]


def test_a_triggered_node_steps_on_its_trigger_and_not_on_other_input():
    p = OnTrigger("gyro", timeout_ns=10 * MS)
    assert p.due(1 * MS, 0, {"gyro": [], "cmd": [1]}, None) == []
    assert p.due(2 * MS, 0, {"gyro": [(0.0, 0.0)], "cmd": []}, None) == [2 * MS]


def test_a_barrier_holds_a_triggered_step_but_never_an_urgent_one():
    gate = Gate(block_from=0)
    p = OnTrigger("gyro", urgent=("estop",), timeout_ns=10 * MS)
    assert p.due(1 * MS, 0, {"gyro": [1], "estop": []}, gate) == []
    assert p.due(1 * MS, 0, {"gyro": [1], "estop": ["stop"]}, gate) == [1 * MS]


def test_a_triggered_node_steps_when_its_trigger_has_been_silent_too_long():
    p = OnTrigger("gyro", timeout_ns=5 * MS)
    assert p.due(4 * MS, 0, {"gyro": []}, None) == []
    assert p.due(6 * MS, 0, {"gyro": []}, None) == [6 * MS]      # the node sees no sample and goes safe
    assert p.due(7 * MS, 0, {"gyro": []}, None) == []


def test_the_plan_follows_the_node_trigger_first_then_period_then_input():
    assert isinstance(plan_for(Recording(period_ns=0), trigger="in"), OnTrigger)
    assert isinstance(plan_for(Recording(period_ns=MS)), Periodic)
    assert isinstance(plan_for(Recording(period_ns=0)), OnInput)


# ----------------------------------------------------------------------------- the core

def test_inputs_that_arrive_between_steps_wait_in_the_inbox_and_none_is_lost():
    node = Recording(period_ns=1 * MS)
    core = HostCore(node, Periodic(1 * MS))
    core.update(0, 0)
    core.offer("in", [1])
    core.offer("in", [2, 3])
    core.update(500 * US, 0)                    # no step due yet
    core.update(1 * MS, 0)
    core.offer("in", [4])
    core.update(2 * MS, 0)
    assert [(t, box["in"]) for t, box in node.steps] == [(1 * MS, [1, 2, 3]), (2 * MS, [4])]


def test_an_input_for_a_topic_the_node_does_not_take_is_ignored():
    core = HostCore(Recording(), OnInput())
    core.offer("other", [1])
    assert core.update(0, 0).steps == []


def test_an_output_with_a_delivery_time_is_held_until_then_in_delivery_order():
    answer = lambda t, inbox: [Out("late", "b", deliver_ns=t + 3 * MS), Out("late", "a", deliver_ns=t + 2 * MS),
                               Out("now", "c")]
    core = HostCore(Recording(period_ns=MS, answer=answer), Periodic(MS))
    core.update(0, 0)
    assert [o.msg for o in core.update(1 * MS, 0).outs] == ["c"]
    assert core.update(2 * MS, 0).outs[0].msg == "c"             # the next step's; nothing is due yet
    assert [o.msg for o in core.update(3 * MS, 0).outs] == ["a", "c"]   # held ones first, then the step's
    assert sorted(at for at, _ in core.pending()) == [4 * MS, 4 * MS, 5 * MS, 5 * MS, 6 * MS]
    assert [o.msg for o in core.update(4 * MS, 0).outs] == ["b", "a", "c"]   # ties in publish order


def test_a_step_that_raises_is_counted_and_reported_and_the_host_goes_on():
    reported = []
    node = Recording(period_ns=MS, fail_at={2 * MS})
    core = HostCore(node, Periodic(MS), on_step_error=reported.append)
    for t in range(0, 4 * MS, MS):
        core.update(t, 0)
    assert [t for t, _ in node.steps] == [1 * MS, 3 * MS]
    assert core.step_errors == 1 and reported == [1]


def test_the_barrier_sees_every_offered_input_and_every_step():
    gate = Gate()
    core = HostCore(Recording(), OnInput(), gate)
    core.offer("in", ["x", "y"])
    core.update(5, 0)
    assert gate.inputs == [("in", "x"), ("in", "y")] and gate.stepped_at == [5]


def test_finish_steps_what_came_then_flushes_the_node_and_everything_held():
    answer = lambda t, inbox: [Out("late", "held", deliver_ns=t + 10 * MS)]
    node = Recording(answer=answer)
    core = HostCore(node, OnInput())
    core.offer("in", [1])
    outs = core.finish(7 * MS)
    assert [o.msg for o in outs] == [("finished", 7 * MS), "held"]
    assert node.steps[0][0] == 7 * MS and node.finished_at == 7 * MS and core.pending() == []


# ----------------------------------------------------------------------------- wall-clock timers

def test_an_early_wake_up_does_not_move_the_wake_grid():
    g = WakeGrid(tick_ns=MS, next_ns=10 * MS)
    assert g.early(9 * MS) and g.timeout_ns(9 * MS) == MS and g.lateness_ns(9 * MS) == 0
    assert not g.early(10_200_000) and g.lateness_ns(10_200_000) == 200 * US
    g.advance(10_200_000)
    assert g.next_ns == 11 * MS


def test_a_stalled_host_restarts_its_wake_grid_instead_of_bursting_and_counts_it():
    g = WakeGrid(tick_ns=MS, next_ns=0, max_behind=100)
    g.advance(500 * MS)
    assert g.next_ns == 501 * MS and g.overruns == 1


def test_a_timer_fires_once_per_period_and_once_only_after_falling_behind():
    t = Every(period_ns=1000, next_ns=1000)
    assert [t.due(w) for w in (999, 1000, 1500, 2000)] == [False, True, False, True]
    assert t.due(10_000) and not t.due(10_500) and t.due(11_000)


# ----------------------------------------------------------------------------- timebases

def test_the_bench_clock_reads_its_inputs_before_it_advances_and_ticks_while_holding():
    order = []
    held = {"open": True}

    class G:
        holds = hold_ns = 0

        def __call__(self, t_next, wall):
            return held["open"]

        def status(self):
            return {}

    c = BenchClock(gates=(G(),), step_ns=MS, announce=lambda: (4, 40 * MS))
    assert c.wake_time(0, lambda t: order.append(("read", t))) == 0 and order == [("read", None)]
    assert c.wake_time(MS, lambda t: order.append(("read", t))) == MS and order[-1] == ("read", 0)
    held["open"] = False
    assert c.wake_time(2 * MS, lambda t: None) == MS                 # holding for the gate
    tick = c.after_wake(MS, 2 * MS, stepped=False, early=False)
    assert tick.header.stamp_ns == MS and (tick.next_frame_seq, tick.next_frame_ns) == (4, 40 * MS)
    assert c.after_wake(MS, 2 * MS, stepped=False, early=True) is None


def test_timed_inputs_are_released_at_their_instant_and_a_far_future_one_is_refused():
    node = Recording(period_ns=MS, subscriptions=("cmd",))
    core = HostCore(node, Periodic(MS, next_ns=0), release={"cmd": lambda msg: msg}, max_hold_ns=100 * MS)
    core.update(0, 0)
    core.offer("cmd", [3 * MS, 1 * MS, 10**12])          # ahead of time, out of order, one forged
    core.update(5 * MS, 0)
    assert [(t, box["cmd"]) for t, box in node.steps] == [(0, []), (MS, [MS]), (2 * MS, []), (3 * MS, [3 * MS]),
                                                          (4 * MS, []), (5 * MS, [])]
    assert core.too_early == 1


def test_an_each_input_plan_steps_once_per_input_at_the_instant_it_stands_for():
    node = Recording(subscriptions=("frame", "other"))
    core = HostCore(node, OnEach("frame", time_of=lambda f: f[1]))
    core.offer("frame", [("a", 20 * MS), ("b", 40 * MS), ("c", None)])
    core.offer("other", ["x"])
    core.update(0, 0)
    assert [(t, box) for t, box in node.steps] == [(20 * MS, {"frame": [("a", 20 * MS)], "other": ["x"]}),
                                                   (40 * MS, {"frame": [("b", 40 * MS)], "other": []})]
    assert core.inbox["frame"] == [("c", None)]          # its instant is not known yet: it waits


def test_a_follower_has_no_time_before_the_first_tick_but_still_reads_its_inputs():
    wall = itertools.count(0, MS)
    c = FollowedClock(max_ahead_ns=0, wall=lambda: next(wall))
    reads = []
    assert c.wake_time(0, reads.append) is None and reads == [None]
    c.on_tick(7 * MS, 0)
    assert c.wake_time(0, reads.append) == 7 * MS and reads[-1] == 7 * MS
    assert c.after_wake(7 * MS, 0, True, False) is None


# ----------------------------------------------------------------------------- the shell, on fakes

class FakeTransport:
    rig_id = "fake"

    def __init__(self):
        self.puts: list[tuple[str, bytes]] = []
        self.subs: dict[str, list] = {}
        self.tokens: list[str] = []
        self.closed = False

    def put(self, topic, data):
        self.puts.append((topic, data))

    def subscribe(self, topic, on_payload):
        self.subs.setdefault(topic, []).append(on_payload)

    def token(self, service):
        self.tokens.append(service)

    def close(self):
        self.closed = True

    def deliver(self, topic, data):
        for cb in self.subs.get(topic, ()):
            cb(key(self.rig_id, topic), data)


class FakeWall:
    """Advances by ``step`` each time it is read: the loop runs without real waiting."""

    def __init__(self, step=250 * US):
        self.t, self.step = 1_000 * MS, step

    def __call__(self):
        self.t += self.step
        return self.t


class CountingLink(Link):
    def __init__(self):
        self.sent, self.after, self.closed = [], 0, False

    def send(self, now_ns, msg):
        self.sent.append(msg)

    def after_steps(self, now_ns):
        self.after += 1

    def close(self):
        self.closed = True


def _command(t):
    return m.VelocityCommand(header=m.header(t, 0, "controller"), vx=1.0, vy=2.0)


def test_the_shell_runs_a_periodic_node_publishes_its_bytes_and_status_and_stops_cleanly():
    answer = lambda t, inbox: [Out(VELOCITY_CMD.name, _command(t)), Out("link/out", t)]
    node = Recording(period_ns=MS, subscriptions=(), answer=answer, finish_topic="link/out")
    link, tr = CountingLink(), FakeTransport()
    host = ServiceHost("controller", HostCore(node, Periodic(MS)), WallClock(), tr, 1000.0,
                       {"link/out": link}, wall=FakeWall())
    host.run(duration_s=1.5)
    cmds = [d for t, d in tr.puts if t == VELOCITY_CMD.name]
    assert len(cmds) > 100 and m.decode(m.VelocityCommand, cmds[0]).vx == 1.0
    assert len(link.sent) == len(cmds) + 1 and link.after == host.stats.ticks > 0
    statuses = [m.decode(m.ServiceStatus, d) for t, d in tr.puts if t == STATUS.name]
    assert statuses[-1].state == "stopped" and any(s.state == "running" for s in statuses)
    assert tr.tokens == ["controller"] and tr.closed and link.closed and node.finished_at is not None
    assert link.sent[-1] == ("finished", node.finished_at)       # the node's final outputs went out last


def test_an_undecodable_payload_is_counted_per_key_and_never_stops_the_host():
    node = Recording(subscriptions=(VELOCITY_CMD.name,))
    tr = FakeTransport()
    host = ServiceHost("servo", HostCore(node, OnInput()), WallClock(), tr, 1000.0, wall=FakeWall())
    host._declare()
    tr.deliver(VELOCITY_CMD.name, b"\xff\xfe not protobuf")
    tr.deliver(VELOCITY_CMD.name, _command(5).SerializeToString())
    host._read(0, 0)
    assert host.stats.undecodable[key("fake", VELOCITY_CMD)] == 1 and host.stats.received == 1
    assert len(host.core.inbox[VELOCITY_CMD.name]) == 1


def test_a_follower_host_steps_nothing_before_the_bench_clock_ticks_then_follows_it():
    node = Recording(period_ns=MS, subscriptions=())
    tr, wall = FakeTransport(), FakeWall()
    clock = FollowedClock(max_ahead_ns=0, wall=wall)
    host = ServiceHost("controller", HostCore(node, Periodic(MS)), clock, tr, 1000.0, wall=wall)
    host._declare()
    assert CLOCK.name in tr.subs
    for _ in range(5):
        now = clock.wake_time(wall(), lambda t: None)
        assert now is None
    for i in range(1, 6):
        tr.deliver(CLOCK.name, m.BenchClock(header=m.header(i * MS, i, "bench")).SerializeToString())
        host.core.update(clock.wake_time(wall(), lambda t: None), wall())
    assert [t for t, _ in node.steps] == [2 * MS, 3 * MS, 4 * MS, 5 * MS]


def test_the_host_measures_input_latency_on_the_rigs_clock_from_the_services_probe():
    node = Recording(subscriptions=(BORESIGHT.name,))
    tr = FakeTransport()
    host = ServiceHost("controller", HostCore(node, OnInput()), WallClock(), tr, 1000.0,
                       probes=Probes(latency=lambda topic, msg: msg.available_ns), wall=FakeWall())
    host._declare()
    b = m.BoresightError(header=m.header(1 * MS, 0, "camera"), available_ns=3 * MS)
    tr.deliver(BORESIGHT.name, b.SerializeToString())
    host._read(5 * MS, 5 * MS)
    assert list(host.stats.clock_latency_us) == [pytest.approx(2000.0)]


def test_a_port_plan_is_busy_while_a_service_listens_and_free_again_when_only_time_wait_is_left():
    import socket

    from rig.hosts.session import plan_is_free

    with socket.socket() as listener:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        port = listener.getsockname()[1]
        assert not plan_is_free(port)
        # a connection closed by the listener's side leaves that side in TIME_WAIT
        client = socket.create_connection(("127.0.0.1", port))
        conn, _ = listener.accept()
        conn.close()
        client.close()
    assert plan_is_free(port) or not all(plan_is_free(port + i) for i in range(1, 6))   # (unless another took it)
