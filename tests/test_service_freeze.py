"""A service of a standing rig stopped (SIGSTOP) for longer than Zenoh's lease, then continued.

Its peers close their links to it and report it lost, it loses them all, the rest of the rig runs
on without it for a while, then the links come back. The rig must recover by itself: the
continued service takes the bench's time up again (it missed the ticks of the gap: they are no
jump), and what waits for a stream that went through a closed link stops waiting until the
stream flows again (a live sender is never asked again for what it sent then). Before this, the
continued service refused every later tick as a jump and never stepped again, its peers waited
for it for ever, and every attached trial ended at the hold limit (`rig status` all well).

The first tests are the pure rules (no Zenoh); the last runs the reviewer's case through the
real `rig up`: every service, loopback, free ports, multicast scouting off.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rig.core.topics import CLOCK
from rig.hosts import clock as rc
from rig.hosts.host import ZenohTransport

MS = 1_000_000
S = 1_000_000_000


# ----------------------------------------------------------------------------- the pure rules

def test_a_jump_the_missed_ticks_explain_is_taken_up_and_a_forged_one_is_still_refused():
    c = rc.FollowedClock(max_ahead_ns=0, lookahead_ns=0, max_jump_ns=1 * S)
    assert c.on_tick(100 * MS, 0, next_frame=(7, 120 * MS), epoch=1, seq=10)
    assert not c.on_tick(100 * MS + 3600 * S, 0, epoch=1, seq=11)    # an hour ahead in one tick: forged
    assert not c.on_tick(99 * MS, 0, epoch=1, seq=12)                 # backwards, whatever the gap
    assert c.rejected == 2 and c.now() == 100 * MS
    # 5 s later after 400 ticks this follower never saw (stopped past the lease): taken up
    assert c.on_tick(5100 * MS, 0, epoch=1, seq=410)
    assert c.now() == 5100 * MS and c.resyncs == 1 and c.frames_due == {}
    assert c.on_tick(5110 * MS, 0, epoch=1, seq=411) and c.rejected == 2
    # a tick without a sequence number keeps the strict rule
    assert not c.on_tick(9000 * MS, 0, epoch=1)


def test_in_every_mesh_the_rig_builds_one_side_of_each_pair_dials_and_nothing_gossips(tmp_path):
    """Two links a pair (both ends dialing, or gossip's autoconnect dialing back) let a lease that
    expires on one side only leave the pair split for good (eclipse-zenoh/zenoh#2806): the
    loopback meshes, the CAN bus's and the two-host configs of a partition each have one dialer a pair."""
    import json

    from rig.hosts.netns import TwoHosts
    from rig.hosts.session import can_bus_config, endpoint, service_config
    from rig.nodes.graph import CAN_MEMBERS, NAMES

    def pairs(connects: dict[str, list[str]], where: dict[str, str]) -> list[frozenset]:
        found = [frozenset((s, where[e])) for s, eps in connects.items() for e in eps]
        assert len(found) == len(set(found)), "a pair dialed from both ends"
        return found

    for members, conf, base in ((NAMES, service_config, 7447), (CAN_MEMBERS, can_bus_config, 7467)):
        where = {endpoint(s, base): s for s in members}
        connects = {s: json.loads(conf(s).get_json("connect/endpoints")) for s in members}
        assert len(pairs(connects, where)) == len(members) * (len(members) - 1) // 2    # every pair, once
        assert all(json.loads(conf(s).get_json("scouting/gossip/enabled")) is False for s in members)
    two = TwoHosts(NAMES, 7447)                 # its configs only: no namespace is made until up()
    folder = two.configs(tmp_path)
    files = {s: json.loads((folder / f"{s}.json5").read_text()) for s in NAMES}
    where = {two.endpoint(s): s for s in NAMES}
    assert len(pairs({s: f["connect"]["endpoints"] for s, f in files.items()}, where)) == 15
    assert all(f["scouting"]["gossip"]["enabled"] is False for f in files.values())


def test_after_a_rejoin_a_barrier_waits_again_only_once_its_stream_flows():
    """The servo's command barrier: the controller lost and back (or the servo's own clock
    resynchronised): the command sent into the closed link is not waited for; the first command
    since re-arms the barrier."""
    peers = rc.Peers()
    peers.on_change("controller", True)
    clock = rc.FollowedClock(max_ahead_ns=0, lookahead_ns=0)
    b = rc.CommandBarrier(20 * MS, peers)
    b.resync_with(clock)

    class Cmd:
        def __init__(self, stamp):
            self.header = type("H", (), {"stamp_ns": stamp})()

    b.on_input("controller/velocity_cmd", Cmd(0))
    assert b.may_step(0, 0) and not b.may_step(20 * MS, 0)          # waits for the command of 20 ms
    peers.on_change("controller", False)
    assert b.may_step(20 * MS, 0) and b.ran_without == 1             # lost: not waited for
    peers.on_change("controller", True)                              # back: its command of 20 ms went
    assert b.may_step(40 * MS, 0) and b.rejoins == 1 and b.rejoin_steps == 1
    b.on_input("controller/velocity_cmd", Cmd(60 * MS))              # flowing again
    assert b.may_step(60 * MS, 0) and not b.may_step(80 * MS, 0)     # ... and waited for again
    # this service's own clock taking the bench's time up again is a rejoin too
    clock.on_tick(0, 0, epoch=1, seq=0)
    clock.on_tick(5 * S, 0, epoch=1, seq=500)
    assert clock.resyncs == 1 and b.may_step(80 * MS, 0) and b.rejoins == 2


# ----------------------------------------------------------------------------- through rig up

ALL = ["recorder", "bench", "servo", "target", "camera", "controller"]
# The hold limit (the rig's and the trial's: an attached trial changes nothing else) shortened so
# that a wedged rig fails the test in a minute, not two: a bound, not what is under test.
HOLD = "services.hold_limit_s=60"


def rig_id(base: int) -> str:
    """The test's rig: an id of its own (its ports' base in it), so that the processes it stops
    are its own, not those of another test run on the same machine."""
    return f"frozen{base}"


def rig_up(tmp_path: Path, base: int):
    """`rig up` of the rig ``rig_id(base)`` with every service (the synthetic camera), all live
    before the body runs; taken down afterwards."""
    from tests.test_distributed import standing_rig

    return standing_rig(tmp_path, base, tmp_path / "rec", HOLD, rig=rig_id(base), services=ALL, camera=None)


def service_pid(name: str, rig: str) -> int:
    """The pid of ``rig serve NAME --rig RIG`` (a child of the test's `rig up`)."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"serve" in argv and name.encode() in argv and rig.encode() in argv and b"rig.cli" in argv:
            return int(d.name)
    raise AssertionError(f"no process of service {name}")


def wait_token(session, rig_id: str, service: str, alive: bool, bound_s: float) -> None:
    """Until ``service``'s liveliness token is (``alive``) or is not there, as this session sees it."""
    from rig.core.topics import liveliness_key, service_of_token

    deadline = time.monotonic() + bound_s
    while time.monotonic() < deadline:
        live = {service_of_token(str(r.ok.key_expr)) for r in
                session.liveliness().get(liveliness_key(rig_id), timeout=1.0) if r.ok}
        if (service in live) == alive:
            return
        time.sleep(0.2)
    raise AssertionError(f"{service} {'not back' if alive else 'never lost'} after {bound_s:g} s")


@pytest.mark.zenoh
# The target too: while both ends of each pair dialed, its CAN-over-Zenoh link to the bench did not
# come back in one of four runs on a loaded machine (the bench never had its setpoints again; the
# trial held until the hold limit): eclipse-zenoh/zenoh#2806, avoided by one link a pair
# (rig.hosts.session.dials).
@pytest.mark.parametrize("service", ["controller", "servo", "camera", "bench", "target"])
def test_a_service_stopped_past_the_lease_rejoins_and_an_attached_trial_then_completes(tmp_path, service):
    """The reviewer's case: SIGSTOP a service of `rig up` until its token is gone (Zenoh's lease
    expired: the peers closed their links), SIGCONT it, then an attached trial completes. The
    freeze lasts until the loss is seen, not for a guessed number of seconds."""
    from rig.hosts.session import client_config, free_port_plan, open_session

    base = free_port_plan()
    rig = rig_id(base)
    with rig_up(tmp_path, base):
        pid = service_pid(service, rig)
        session = open_session(client_config(None, base))
        try:
            ticks = rc.FollowedClock(max_ahead_ns=0, lookahead_ns=0)      # the rig's time, as a tool sees it
            ZenohTransport(session, rig).subscribe(CLOCK.name, rc.tick_handler(ticks))
            os.kill(pid, signal.SIGSTOP)
            try:
                wait_token(session, rig, service, alive=False, bound_s=120.0)
                # The rest of the rig runs on without it, for more of the rig's time than a tick may
                # jump (what the continued service then sees): the reviewer's 12 s stop did that.
                # (Without the bench the rig has no time: it stands still until the bench is back.)
                lost_at = ticks.tick_time()
                deadline = time.monotonic() + 120.0
                while service != "bench" and ticks.tick_time() - lost_at < 2 * S:
                    assert time.monotonic() < deadline, "the rig's time did not run on without " + service
                    time.sleep(0.1)
            finally:
                os.kill(pid, signal.SIGCONT)
            wait_token(session, rig, service, alive=True, bound_s=120.0)
        finally:
            session.close()
        run = subprocess.run([sys.executable, "-m", "rig.cli", "trial", "--distributed", "--attach", "--rig", rig,
                              "--set", f"services.base_port={base}", "--set", HOLD,
                              "--duration", "2", "--quiet", "--out", str(tmp_path / "after.mcap")],
                             capture_output=True, text=True, timeout=400)
        if run.returncode != 0:   # what the rig says of itself then: the evidence a rare failure needs
            status = subprocess.run([sys.executable, "-m", "rig.cli", "status", "--rig", rig, "--set",
                                     f"services.base_port={base}", "--json"], capture_output=True, text=True,
                                    timeout=120)
            raise AssertionError((run.stdout[-2000:], run.stderr[-2000:], status.stdout[-6000:]))
        assert "verdict: completed" in run.stdout
        assert service_pid(service, rig) == pid                # it recovered, it was not restarted
