"""The rig's clocks (rig/clock.py): the virtual bench's pausing clock, its followers, the lockstep gates."""

from __future__ import annotations

import pytest

from rig.core.config import ConfigError, load_config
from rig.hosts import clock as rc

MS = 1_000_000


def test_bench_clock_runs_with_the_wall_and_pauses_through_a_stall():
    c = rc.BenchClock(max_gap_ns=5 * MS)
    assert c.advance(1000 * MS) == 1000 * MS
    assert c.advance(1001 * MS) == 1001 * MS
    # The process was away for 80 ms: the virtual world was away with it.
    assert c.advance(1081 * MS) == 1001 * MS
    assert c.advance(1082 * MS) == 1002 * MS
    assert (c.stalls, c.stall_ns) == (1, 80 * MS)
    assert c.to_wall(1000 * MS) == 1000 * MS and c.to_wall(1002 * MS) == 1082 * MS


def test_bench_clock_holds_while_a_gate_is_closed_and_counts_the_hold_against_it():
    servo, frame = rc.AnswerGate("servo", grace_ns=0), rc.AnswerGate("frame", grace_ns=0)
    c = rc.BenchClock(max_gap_ns=5 * MS, gates=(servo, frame))
    c.advance(0)
    c.advance(1 * MS)
    frame.sent(1 * MS)
    assert c.advance(2 * MS) == 1 * MS and c.advance(3 * MS) == 1 * MS
    frame.answered()
    assert c.advance(4 * MS) == 2 * MS
    assert (frame.holds, frame.hold_ns, servo.holds, c.paused_ns) == (2, 2 * MS, 0, 2 * MS)
    assert c.status()["frame_hold_ms"] == 2.0 and c.status()["servo_hold_ms"] == 0.0


def test_answer_gate_holds_an_unanswered_sample_after_the_grace_and_gives_up_on_a_silent_peer():
    g = rc.AnswerGate("servo", grace_ns=1_500_000, give_up_ns=250 * MS)
    assert g(0)
    g.sent(10 * MS)
    g.sent(11 * MS)               # the oldest unanswered sample counts
    assert g(11 * MS) and not g(12 * MS)
    g.answered()
    assert g(12 * MS)
    g.sent(20 * MS)
    assert not g(200 * MS)
    assert g(271 * MS) and g(300 * MS)    # no servo on the bus: run free, counted once
    assert g.gave_up == 1


def test_followed_clock_extrapolates_at_most_max_ahead_and_never_goes_back():
    wall = {"t": 0}
    c = rc.FollowedClock(max_ahead_ns=1 * MS, wall=lambda: wall["t"])
    assert c.now() is None
    c.on_tick(500 * MS, paused_ns=7 * MS)
    wall["t"] = 400_000
    assert c.now() == 500 * MS + 400_000
    wall["t"] = 50 * MS             # the bench stopped ticking: time stops one tick later
    assert c.now() == 501 * MS
    c.on_tick(500 * MS + 200_000, paused_ns=9 * MS)   # a tick behind what was already reported
    assert c.now() == 501 * MS
    assert c.to_wall(500 * MS + 300_000) == 500 * MS + 300_000 + 9 * MS
    assert c.to_wall(499 * MS) == 499 * MS + 7 * MS   # older than the history: the oldest pause known


def test_services_clock_is_validated_and_selects_the_followers_clock():
    assert isinstance(rc.follower_clock(load_config(environ={})), rc.FollowedClock)
    assert isinstance(rc.follower_clock(load_config(cli={"services": {"clock": "wall"}}, environ={})), rc.WallClock)
    with pytest.raises(ConfigError, match="services.clock"):
        load_config(cli={"services": {"clock": "gps"}}, environ={})
    with pytest.raises(ConfigError, match="services.lockstep"):
        load_config(cli={"services": {"lockstep": "sometimes"}}, environ={})


def test_frame_barrier_holds_a_step_past_an_announced_frame_until_its_measurement_is_in():
    c = rc.FollowedClock()
    b = rc.FrameBarrier(c, timeout_ns=1000 * MS)
    c.on_tick(10 * MS, 0, next_frame=(5, 20 * MS))
    assert b.may_step(19 * MS, wall_ns=0)              # before the frame's delivery: step
    assert not b.may_step(20 * MS, wall_ns=1 * MS)     # at it: the measurement is not in yet
    b.on_input("camera/boresight", type("B", (), {"frame_seq": 5})())
    assert b.may_step(20 * MS, wall_ns=3 * MS)
    assert (b.waits, b.wait_ns, b.timed_out) == (1, 2 * MS, 0)


def test_frame_barrier_gives_up_on_a_lost_frame_and_runs_free_until_a_measurement_comes():
    c = rc.FollowedClock()
    b = rc.FrameBarrier(c, timeout_ns=1000 * MS)
    c.on_tick(30 * MS, 0, next_frame=(6, 40 * MS))
    assert not b.may_step(40 * MS, wall_ns=0)
    assert b.may_step(40 * MS, wall_ns=1001 * MS) and b.timed_out == 1
    c.on_tick(50 * MS, 0, next_frame=(7, 60 * MS))
    assert b.may_step(61 * MS, wall_ns=1002 * MS)      # no camera: no wait per frame
    b.seen(7)
    c.on_tick(70 * MS, 0, next_frame=(8, 80 * MS))
    assert not b.may_step(80 * MS, wall_ns=1100 * MS)  # measurements again: lockstep again


def test_stepped_bench_clock_advances_whole_periods_on_its_grid_whatever_the_wake_ups_did():
    c = rc.BenchClock(max_gap_ns=5 * MS, step_ns=1 * MS)
    assert c.advance(1000 * MS + 300_000) == 1000 * MS          # starts on the grid
    assert c.advance(1001 * MS + 900_000) == 1001 * MS          # a late wake-up: one period, no more
    assert c.advance(1002 * MS + 100_000) == 1002 * MS          # an early one: one period too
    assert c.advance(1020 * MS) == 1002 * MS and c.stalls == 1   # away 18 ms: paused
    assert c.behind_ns == 600_000 and c.paused_ns == 18 * MS
    assert c.to_wall(1002 * MS) == 1002 * MS + 100_000   # a held instant: when it was first reached


def test_command_barrier_waits_for_the_tick_of_the_sample_then_for_that_instants_command():
    c = rc.FollowedClock(max_ahead_ns=0)
    b = rc.CommandBarrier(c, period_ns=1 * MS)
    cmd = type("C", (), {})
    cmd.header = type("H", (), {"stamp_ns": 5 * MS})()
    b.on_input("controller/velocity_cmd", cmd)
    assert b.may_step(5 * MS, wall_ns=0)                 # the command of 5 ms is in
    b.stepped(5 * MS)
    assert not b.may_step(5 * MS, wall_ns=1)             # a new sample, but no new tick yet
    assert not b.may_step(6 * MS, wall_ns=2)             # tick 6 ms: its command is not in
    cmd.header = type("H", (), {"stamp_ns": 6 * MS})()
    b.on_input("controller/velocity_cmd", cmd)
    assert b.may_step(6 * MS, wall_ns=3) and (b.waits, b.wait_ns) == (1, 2)
