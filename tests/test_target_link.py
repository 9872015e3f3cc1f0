"""The target mirror's CAN link: timed setpoints sent ahead, buffered and interpolated by the
virtual target-mirror driver (services/links.py), over python-can's in-process virtual bus."""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import pytest

from drivers.can.links import CanPort, SetpointPlayer, TimedSetpoints
from rig.core import messages as m

MS = 1_000_000


@contextmanager
def ports(name: str):
    """The target's and the bench's ends of one in-process virtual CAN bus."""
    target, bench = CanPort("virtual", f"target-link-{name}"), CanPort("virtual", f"target-link-{name}")
    try:
        yield target, bench
    finally:
        target.close(), bench.close()


@pytest.fixture
def link(request):
    with ports(request.node.name) as (target, bench):
        yield (SetpointPlayer(target, rate_hz=500, lead_ns=10 * MS),
               TimedSetpoints(bench, rate_hz=500, physics_dt_ns=200_000, horizon_ns=2 * MS, max_lead_ns=10 * MS))


def block(t0_ns, n=100, dt_ns=200_000, slope=1e-3):
    t = t0_ns + np.arange(n) * dt_ns
    return m.TargetSetpointBlock(t0_ns=t0_ns, dt_ns=dt_ns, x=(slope * t * 1e-9).tolist(), y=[0.0] * n)


def play(player, start_ms, end_ms, driver=None):
    for now in range(start_ms, end_ms + 1):
        player.poll(now * MS)
        if driver is not None:
            driver.poll(now * MS)


def test_setpoints_go_out_ahead_and_play_at_their_own_time_interpolated_to_the_physics_rate(link):
    player, driver = link
    player.send(1000 * MS, block(1010 * MS))     # the target node's block, 10 ms ahead
    play(player, 1000, 1011, driver)              # each slot goes out 10 ms before its time
    samples = driver.poll(1012 * MS)[0]
    t = samples.t0_ns + np.arange(len(samples.x)) * samples.dt_ns
    inside = (t >= 1010 * MS) & (t <= 1014 * MS)
    # A ramp sampled at 500 Hz and interpolated back at 5 kHz is the ramp itself.
    assert np.allclose(np.array(samples.x)[inside], 1e-3 * t[inside] * 1e-9, atol=1e-9)
    assert samples.dt_ns == 200_000 and driver.late == 0


def test_a_setpoint_is_placed_by_its_slot_counter_even_when_it_arrives_late(link):
    player, driver = link
    player.send(1000 * MS, block(1010 * MS))
    play(player, 1000, 1018)                  # slots up to 1028 ms sent
    samples = driver.poll(1030 * MS)[0]       # the bench reads them late
    t = samples.t0_ns + np.arange(len(samples.x)) * samples.dt_ns
    # Past the newest setpoint (1028 ms) the mirror holds it; nothing is played at a wrong time.
    assert np.allclose(samples.x, 1e-3 * 1028e-3, atol=1e-9) and t[0] <= 1028 * MS
    assert driver.late > 0


def test_the_stop_setpoint_follows_the_stream_without_a_repeated_counter(link):
    player, driver = link
    player.send(1000 * MS, block(1010 * MS, n=10))
    play(player, 1000, 1001)
    player.send(1001 * MS, (0.0, 0.0))            # TRIAL_STOP: back to zero
    play(player, 1002, 1010)
    driver.poll(1013 * MS)
    assert sum(driver.port.codec.rejected.values()) == 0
    assert driver.poll(1020 * MS)[0].x[-1] == 0.0


def test_any_setpoint_rate_gets_every_slot_of_a_block_interpolated(request):
    with ports(request.node.name) as (target, _):
        player = SetpointPlayer(target, rate_hz=400, lead_ns=10_100_000)   # 2.5 ms slots, lead off the grid
        player.send(1000 * MS, block(1010 * MS))                          # 20 ms of 0.2 ms samples
        assert [round(t / 1e6, 1) for t, _, _ in player.queue] == [1010.0, 1012.5, 1015.0, 1017.5,
                                                                   1020.0, 1022.5, 1025.0, 1027.5]
        assert np.allclose([x for _, x, _ in player.queue], [1e-3 * t * 1e-9 for t, _, _ in player.queue])


def test_a_setpoint_far_behind_is_late_and_never_mistaken_for_one_ahead(link):
    player, driver = link
    player.send(1000 * MS, block(1010 * MS, n=20))
    play(player, 1000, 1002)                  # slots 1010 and 1012 ms sent
    samples = driver.poll(1312 * MS)[0]       # read 300 ms later (a stalled bench side)
    assert driver.late == 2 and samples.t0_ns > 1300 * MS
    assert np.allclose(samples.x, 1e-3 * 1012e-3)  # held: not played as if it were 212 ms ahead


def test_after_a_pause_in_the_stream_the_mirror_holds_until_the_new_setpoints_begin(link):
    player, driver = link
    player.send(1000 * MS, block(1010 * MS, n=20))
    play(player, 1000, 1012, driver)          # slots 1010 and 1012 ms, then the stream pauses
    player.send(1100 * MS, block(1200 * MS, n=10, slope=2e-3))
    play(player, 1185, 1195, driver)          # the next stream's slots from 1200 ms
    samples = driver.poll(1196 * MS)[0]
    assert np.allclose(samples.x, 1e-3 * 1012e-3)   # 1194..1198 ms: still the old setpoint


def test_a_transmit_only_port_receives_none_of_the_rigs_frames_and_still_sends():
    import can

    with ports("tx-only") as (target, bench):
        target.transmit_only()
        ids = sorted(target.codec.standard_ids())
        assert len(ids) == 10
        for fid in ids:                                        # a frame of every id the rig uses
            bench.bus.send(can.Message(arbitration_id=fid, is_extended_id=False, data=bytes(8)))
        assert target.bus.recv(timeout=0.05) is None           # none gets through its filter
        setpoints = bench.want("TargetSetpoint")
        target.send("TargetSetpoint", x=0.002, y=0.0, counter=1)
        bench.pump()
        assert [round(s["x"], 6) for s, _ in setpoints] == [0.002]   # and it still sends
        with pytest.raises(RuntimeError):
            bench.transmit_only()                              # a port that reads cannot be made deaf


def test_setpoints_sent_before_the_bench_listened_go_again_once_its_ticks_say_it_still_lacks_them(request):
    """Exact lockstep: the bench waits until the setpoints cover its next period. A burst sent
    before the bench's end of the bus existed (its subscription not yet known to the sender) is
    lost; the bench's ticks say what it holds, and the target sends the rest again, the same
    values on the same slots, so the world goes on exactly as if nothing was lost."""
    import time

    channel = f"target-link-{request.node.name}"
    said = {"word": None}
    target = CanPort("virtual", channel)
    player = SetpointPlayer(target, rate_hz=500, catch_up=True, wanted=lambda: said["word"])
    player.send(0, block(0, n=100))                        # 20 ms of setpoints
    play(player, 0, 10)                                    # slots 0..10 ms go out: nobody listens
    bench = CanPort("virtual", channel)
    driver = TimedSetpoints(bench, rate_hz=500, physics_dt_ns=200_000, horizon_ns=2 * MS, max_lead_ns=10 * MS)
    try:
        driver.poll(0)
        assert driver.covered_until() is None
        said["word"] = (-1, time.time_ns())                # a word that may have crossed the frames
        player.poll(10 * MS)
        assert player.resent == 0
        said["word"] = (-1, time.time_ns() + 60 * MS)      # still none, well after they went
        player.poll(10 * MS)
        driver.poll(0)
        assert player.resent == 6 and driver.covered_until() == 10 * MS and driver.received == 6
        samples = driver.poll(2 * MS)[0]
        t = samples.t0_ns + np.arange(len(samples.x)) * samples.dt_ns
        assert np.allclose(samples.x, 1e-3 * t * 1e-9, atol=1e-12)   # the ramp, as sent
        said["word"] = (10 * MS, time.time_ns() + 120 * MS)   # it has them all now: nothing more
        player.poll(10 * MS)
        assert player.resent == 6 and bench.codec.lost_frames("TargetSetpoint") == 0
        said["word"] = (10 * MS, time.time_ns())           # (heard before the next frames go)
        play(player, 11, 14, driver)                       # the stream goes on from there
        assert driver.covered_until() == 14 * MS and player.resent == 6
    finally:
        target.close(), bench.close()


def test_a_new_time_base_starts_the_setpoint_stream_afresh(link):
    """A restarted bench starts its time again at 0: the target's stream starts again from the
    new time, not after the slots of the old one (which the bench would not reach for as long)."""
    player, driver = link
    epoch = {"n": 0}
    player.epoch, player._epoch = (lambda: epoch["n"]), 0
    player.send(1000 * MS, block(1010 * MS))
    play(player, 1000, 1018)                    # slots up to 1028 ms sent
    epoch["n"] = 1                               # the bench restarted: time begins again at 0
    player.send(0, block(10 * MS))
    play(player, 0, 4)
    assert player._last_sent == 14 * MS           # the new stream, from its first slot


def _reference_samples(driver: TimedSetpoints, now_ns: int):
    """What the driver handed out before it kept its played values: np.interp over the window."""
    start = now_ns - driver.horizon_ns
    t0 = start // driver.dt_ns * driver.dt_ns
    ts = t0 + np.arange(2 * driver.horizon_ns // driver.dt_ns + 1, dtype=np.int64) * driver.dt_ns
    tk = np.fromiter(driver.t, np.int64, len(driver.t))
    return (t0, np.interp(ts, tk, np.fromiter(driver.x, float)).tolist(),
            np.interp(ts, tk, np.fromiter(driver.y, float)).tolist())


def test_the_interpolated_setpoints_are_bit_for_bit_np_interp_through_pauses_late_frames_and_restarts(request):
    """The driver keeps the values it already played (an instant no later than the newest
    setpoint keeps its value) and interpolates only new instants: every poll still hands the
    bench exactly what np.interp over the whole window gives, whatever the stream does."""
    from drivers.can.links import interp_at

    rng = np.random.default_rng(7)
    with ports(request.node.name) as (target, bench):
        driver = TimedSetpoints(bench, rate_hz=500, physics_dt_ns=200_000, horizon_ns=2 * MS, max_lead_ns=10 * MS)
        now, slot, polls = 0, 0, 0
        for step in range(1500):
            event = rng.random()
            if event < 0.02:
                slot += int(rng.integers(3, 12))          # a pause in the stream
            elif event < 0.03:
                slot = max(0, slot - int(rng.integers(1, 5)))   # a restarted stream re-sends slots
            for _ in range(int(rng.integers(0, 3))):       # 0-2 frames per ms, ~ the 500 Hz stream
                x, y = rng.normal(0.0, 1e-3, 2)
                target.send("TargetSetpoint", x=float(x), y=float(y), counter=slot & 0xFF)
                slot += 1
            now += MS if rng.random() < 0.9 else int(rng.integers(2, 5)) * MS   # late wake-ups too
            now = max(now, (slot - 20) * 2 * MS)           # frames at most 40 ms ahead of the bench
            got = driver.poll(now)
            if not got:
                continue
            t0, xs, ys = _reference_samples(driver, now)
            assert (got[0].t0_ns, got[0].x, got[0].y) == (t0, xs, ys), f"poll at {now} ns differs"
            polls += 1
        assert polls > 1000 and driver.late > 0
        # On its own, on knots that are not evenly spaced, and exactly on a knot.
        tk, xk, yk = [0, 3, 10, 11], [0.1, -0.2, 0.7, 1e-300], [1.0, 1.0, 1.0, 2.0]
        for t in range(-2, 14):
            assert interp_at(t, tk, xk, yk) == (np.interp(t, tk, xk), np.interp(t, tk, yk))
