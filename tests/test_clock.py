"""The rig's clocks (rig/hosts/clock.py): the virtual bench's pausing clock and its ticks, its
followers, and the lockstep gates and barriers, all on plain numbers (no Zenoh, no real time)."""

from __future__ import annotations

import pytest

from rig.core import messages as m
from rig.core.config import ConfigError, load_config
from rig.hosts import clock as rc

MS = 1_000_000


def _cmd(stamp):
    return m.VelocityCommand(header=m.header(stamp, 0, "controller"))


def _bore(seq):
    return m.BoresightError(frame_seq=seq)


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
    peers = rc.Peers()
    peers.on_change("servo", True)
    servo, frame = rc.AnswerGate("servo", peers=peers), rc.AnswerGate("frame")
    c = rc.BenchClock(max_gap_ns=5 * MS, gates=(servo, frame))
    c.advance(0)
    c.advance(1 * MS)
    frame.sent(1 * MS)
    assert c.advance(2 * MS) == 1 * MS and c.advance(3 * MS) == 1 * MS
    frame.answered()
    assert c.advance(4 * MS) == 2 * MS
    assert (frame.holds, frame.hold_ns, servo.holds, c.paused_ns) == (2, 2 * MS, 0, 2 * MS)
    assert c.status()["frame_hold_ms"] == 2.0 and c.status()["servo_hold_ms"] == 0.0


def test_bench_clock_says_how_long_its_time_has_stood_still_and_which_gate_holds_it():
    frame = rc.AnswerGate("frame")
    c = rc.BenchClock(step_ns=1 * MS, gates=(frame,))
    c.advance(0)
    c.advance(1 * MS)
    assert (c.status()["time_held_s"], c.status()["held_by"]) == (0.0, None)
    frame.sent(1 * MS)
    for wall in (2, 500, 2500):
        assert c.advance(wall * MS) == 1 * MS
    assert (c.status()["time_held_s"], c.status()["held_by"]) == (2.499, "frame")
    frame.answered()
    assert c.advance(2501 * MS) == 2 * MS
    assert (c.status()["time_held_s"], c.status()["held_by"]) == (0.0, None)


def test_a_trials_wait_for_its_start_is_no_hold_and_a_hold_after_it_counts_from_the_start():
    run, frame = rc.RunGate(), rc.AnswerGate("frame")
    c = rc.BenchClock(gates=(run, frame), step_ns=1 * MS, start=run.started.is_set)
    assert c.advance(0) is None and c.advance(30_000 * MS) is None     # 30 s before TRIAL_START
    assert (c.status()["time_held_s"], c.status()["held_by"]) == (30.0, "run")
    run.start()
    frame.sent(0)                                                       # t = 0 waits for its answer
    assert c.advance(30_050 * MS) is None
    assert (c.status()["time_held_s"], c.status()["held_by"]) == (0.0, "frame")
    assert c.advance(32_050 * MS) is None
    assert (c.status()["time_held_s"], c.status()["held_by"]) == (2.0, "frame")


def test_an_alive_servo_is_waited_for_however_long_and_a_lost_one_not_at_all():
    peers = rc.Peers()
    peers.on_change("servo", True)
    g = rc.AnswerGate("servo", grace_ns=0, peers=peers)
    assert g(1 * MS, 0)
    g.sent(10 * MS, counter=7)
    assert not g(1 * MS, 11 * MS) and not g(1 * MS, 3_600_000 * MS)    # an hour: still waited for
    g.answered(counter=6)                                               # a stale answer does not count
    assert not g(1 * MS, 3_600_001 * MS)
    g.answered(counter=7)
    assert g(1 * MS, 3_600_002 * MS)
    g.sent(20 * MS, counter=8)
    peers.on_change("servo", False)                                    # its liveliness token went
    assert g(1 * MS, 21 * MS) and g.ran_without == 1 and peers.lost["servo"] == 1


def test_the_bench_waits_until_the_targets_setpoints_cover_the_period_unless_the_target_is_lost():
    peers = rc.Peers()
    peers.on_change("target", True)
    covered = {"t": None}
    g = rc.CoverageGate("target", lambda: covered["t"], peers)
    assert not g(0, 0) and not g.may_step(0, 0)
    covered["t"] = 4 * MS
    assert g(4 * MS, 0) and not g(5 * MS, 0)
    peers.on_change("target", False)
    assert g(5 * MS, 0)


def test_a_trials_world_begins_at_zero_on_start_and_stops_at_its_end():
    run = rc.RunGate(end_ns=3 * MS)
    c = rc.BenchClock(gates=(run,), step_ns=1 * MS, start=run.started.is_set)
    assert c.advance(1000 * MS) is None and c.now() is None
    assert c.after_wake(0, 1000 * MS, stepped=False, early=False) is None   # no tick before time begins
    run.start()
    assert [c.advance(w * MS) for w in range(1001, 1007)] == [0, 1 * MS, 2 * MS, 3 * MS, 3 * MS, 3 * MS]
    assert run.holds == 2


def test_the_bench_holding_at_zero_tells_its_followers_which_setpoints_it_holds():
    run = rc.RunGate(end_ns=3 * MS)
    covered = {"t": None}
    gate = rc.CoverageGate("target", lambda: covered["t"])
    c = rc.BenchClock(gates=(run, gate), step_ns=1 * MS, start=run.started.is_set, covered=lambda: covered["t"],
                      idle_tick_ns=50 * MS)
    run.start()
    assert c.advance(1000 * MS) is None                     # no setpoints yet: time has not begun
    tick = m.decode(m.BenchClock, c.after_wake(0, 1000 * MS, stepped=False, early=False).SerializeToString())
    assert tick.setpoints_known and tick.setpoints_until_ns == -1
    follower = rc.FollowedClock(max_ahead_ns=0, lookahead_ns=50 * MS, wall=lambda: 1234)
    rc.tick_handler(follower)("rig/x/bench/clock", tick.SerializeToString())
    assert follower.setpoints == (-1, 1234) and follower.now() == 50 * MS
    covered["t"] = 4 * MS
    assert c.advance(1001 * MS) == 0
    tick = c.after_wake(0, 1001 * MS, stepped=True, early=False)
    assert tick.setpoints_until_ns == 4 * MS
    plain = rc.BenchClock(step_ns=1 * MS)                   # a bench without a target gate says nothing
    plain.advance(0)
    assert not plain.after_wake(0, 0, stepped=True, early=False).setpoints_known


def test_stepped_bench_clock_advances_whole_periods_from_zero_whatever_the_wake_ups_did():
    c = rc.BenchClock(max_gap_ns=5 * MS, step_ns=1 * MS)
    assert c.advance(1000 * MS + 300_000) == 0                   # starts at 0
    assert c.advance(1001 * MS + 900_000) == 1 * MS              # a late wake-up: one period, no more
    assert c.advance(1002 * MS + 100_000) == 2 * MS              # an early one: one period too
    assert c.advance(1020 * MS) == 2 * MS and c.stalls == 1      # away 18 ms: paused
    assert c.behind_ns == 600_000


def test_the_bench_ticks_every_ten_ms_at_each_new_frame_and_now_and_then_while_holding():
    frame = {"f": (0, 20 * MS)}
    c = rc.BenchClock(step_ns=1 * MS, announce=lambda: frame["f"], horizon=lambda t: t + 40 * MS,
                      tick_every_ns=10 * MS, idle_tick_ns=50 * MS, epoch=99)
    ticks = []
    for i in range(30):
        t = c.advance(i * MS)
        if i == 21:
            frame["f"] = (1, 40 * MS)
        tick = c.after_wake(t, i * MS, stepped=True, early=False)
        if tick is not None:
            ticks.append(tick)
    assert [k.header.stamp_ns // MS for k in ticks] == [0, 10, 20, 21]   # 21: frame 1's announcement
    assert ticks[-1].next_frame_seq == 1 and ticks[-1].horizon_ns == 61 * MS and ticks[-1].epoch == 99
    assert c.after_wake(29 * MS, 40 * MS, stepped=False, early=False) is None       # holding: not yet
    assert c.after_wake(29 * MS, 80 * MS, stepped=False, early=False) is not None   # 50 ms of wall later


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


def test_a_follower_in_lockstep_looks_ahead_of_the_newest_tick_by_its_lookahead_only():
    c = rc.FollowedClock(max_ahead_ns=0, lookahead_ns=40 * MS, wall=lambda: 10**12)
    c.on_tick(100 * MS, 0)
    assert c.now() == 140 * MS and c.tick_time() == 100 * MS


def test_a_follower_rejects_a_tick_that_jumps_and_follows_a_restarted_bench():
    c = rc.FollowedClock(max_ahead_ns=0, lookahead_ns=0, max_jump_ns=1000 * MS)
    assert c.on_tick(100 * MS, 0, epoch=1)
    assert not c.on_tick(99 * MS, 0, epoch=1)                 # backwards
    assert not c.on_tick(100 * MS + 3_600_000 * MS, 0, epoch=1)   # a forged tick an hour ahead
    assert c.now() == 100 * MS and c.rejected == 2
    assert c.on_tick(200 * MS, 0, epoch=1) and c.now() == 200 * MS
    assert c.on_tick(5 * MS, 0, epoch=2)                      # a new bench: its own time base
    assert c.now() == 5 * MS and c.restarts == 1


def test_services_clock_is_validated_and_selects_the_followers_clock():
    cfg = load_config(environ={})
    assert isinstance(rc.follower_clock(cfg, "servo"), rc.FollowedClock)
    assert rc.follower_clock(cfg, "controller").lookahead_ns == 40 * MS      # two frames
    assert rc.follower_clock(cfg, "target").lookahead_ns == cfg.services.target_lead_ns
    assert isinstance(rc.follower_clock(load_config(cli={"services": {"clock": "wall"}}, environ={})), rc.WallClock)
    with pytest.raises(ConfigError, match="services.clock"):
        load_config(cli={"services": {"clock": "gps"}}, environ={})
    with pytest.raises(ConfigError, match="services.lockstep"):
        load_config(cli={"services": {"lockstep": "sometimes"}}, environ={})
    with pytest.raises(ConfigError, match="services.mode"):
        load_config(cli={"services": {"mode": "demo"}}, environ={})


def test_frame_barrier_holds_a_step_at_an_announced_frame_until_its_measurement_is_in():
    c = rc.FollowedClock(max_ahead_ns=0, lookahead_ns=40 * MS)
    b = rc.FrameBarrier(c)
    c.on_tick(10 * MS, 0, next_frame=(5, 20 * MS), horizon_ns=40 * MS)
    assert b.may_step(19 * MS, wall_ns=0)              # before the frame's availability: step
    assert not b.may_step(20 * MS, wall_ns=1 * MS)     # at it: the measurement is not in yet
    b.on_input("camera/boresight", _bore(5))
    assert b.may_step(20 * MS, wall_ns=3 * MS) and b.may_step(39 * MS, wall_ns=3 * MS)
    assert not b.may_step(40 * MS, wall_ns=4 * MS)     # the horizon: a frame not announced may come then
    assert (b.waits, b.wait_ns) == (2, 2 * MS)


def test_frame_barrier_stops_waiting_for_frames_once_the_camera_is_lost():
    peers = rc.Peers()
    peers.on_change("camera", True)
    c = rc.FollowedClock(max_ahead_ns=0, lookahead_ns=40 * MS)
    b = rc.FrameBarrier(c, peers, "camera")
    c.on_tick(30 * MS, 0, next_frame=(6, 40 * MS), horizon_ns=60 * MS)
    assert not b.may_step(40 * MS, wall_ns=0)
    assert not b.may_step(40 * MS, wall_ns=3_600_000 * MS)   # alive: waited for, however long
    peers.on_change("camera", False)
    assert b.may_step(40 * MS, wall_ns=3_600_001 * MS) and b.ran_without == 1


def test_command_barrier_waits_for_the_command_of_the_samples_instant():
    b = rc.CommandBarrier(period_ns=1 * MS)
    assert not b.may_step(0, wall_ns=0)                 # the trial's first instant: its command is awaited
    b.on_input("controller/velocity_cmd", _cmd(0))
    b.on_input("controller/velocity_cmd", _cmd(1 * MS))
    assert b.may_step(0, 1) and b.may_step(1 * MS, 2) and b.may_step(1_500_000, 3)
    assert not b.may_step(2 * MS, wall_ns=4)
    b.on_input("controller/velocity_cmd", _cmd(2 * MS))
    assert b.may_step(2 * MS, wall_ns=6) and (b.waits, b.wait_ns) == (2, 3)


def test_a_servo_that_joins_a_running_rig_does_not_wait_for_commands_sent_before_it_listened():
    b = rc.CommandBarrier(period_ns=1 * MS)
    assert b.may_step(5000 * MS, wall_ns=0)             # joined at 5 s: no command yet, none awaited
    b.on_input("controller/velocity_cmd", _cmd(5030 * MS))   # the controller runs 30 ms ahead
    assert b.may_step(5001 * MS, 1) and b.may_step(5029 * MS, 2)
    assert not b.may_step(5031 * MS, 3)                 # from its first command on, every one is awaited


def test_a_peer_lost_before_the_trial_ends_is_a_fault_and_one_lost_at_its_end_is_the_rig_stopping():
    trial = rc.Peers(expected=("servo",), trial_end_ns=5000 * MS)
    assert trial.loss_matters(4999 * MS) and not trial.loss_matters(5000 * MS)
    standing = rc.Peers()                       # a standing rig: no trial's end, every loss counts
    assert standing.loss_matters(10 ** 15)


@pytest.mark.parametrize(("held", "by", "note"), [
    (4.2, "servo", "bench: the rig's time has STOOD STILL for 4.2 s: it waits for the servo's answer to a gyro sample"),
    (4.2, "target", "bench: the rig's time has STOOD STILL for 4.2 s: it waits for the target's setpoints"),
    (4.2, None, "bench: the rig's time has STOOD STILL for 4.2 s"),
    (4.2, "run", None),        # a trial's world before TRIAL_START or after its end: no fault
    (1.0, "servo", None)])     # shorter than the note's bound (a busy machine's pause)
def test_rig_status_names_a_held_rig_time_and_its_gate_but_not_a_trial_waiting_to_start(held, by, note):
    import json

    from rig.cli.services import _status_notes

    st = m.ServiceStatus(service="bench", json=json.dumps({"time_held_s": held, "held_by": by}))
    held_notes = [n for n in _status_notes({"bench": st}) if "STOOD STILL" in n]
    assert held_notes == ([note] if note else [])
