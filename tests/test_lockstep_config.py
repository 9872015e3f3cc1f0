"""``services.lockstep`` picks what the virtual bench's clock waits for, through the same service
builders ``rig serve`` uses (a lone loopback Zenoh peer, python-can's in-process virtual bus)."""

from __future__ import annotations

from contextlib import contextmanager

import pytest
import zenoh

from rig.hosts.clock import CommandBarrier, FrameBarrier, WallClock
from rig.hosts.distributed import distributed_defaults
from rig.hosts.session import make_config
from services import ServiceContext, build_host
from tests.conftest import trial_cfg
from tests.test_can_zenoh_bus import free_port


@pytest.fixture(scope="module")
def session():
    with zenoh.open(make_config(None, listen=[], connect=[])) as s:
        yield s


@contextmanager
def hosts(session, **services):
    # As `rig serve` resolves it: the distributed defaults (a 1 kHz servo) over the in-process ones.
    cfg = distributed_defaults(trial_cfg(services={"can_interface": "virtual", "can_channel": "lockstep", **services}),
                               quiet=True)
    built = {name: build_host(ServiceContext(name, cfg, "lockstep", session, None, None))
             for name in ("bench", "controller", "servo", "target")}
    try:
        yield built
    finally:
        for host in built.values():
            for link in host.links.values():
                link.close()


@pytest.mark.parametrize("lockstep, gates, barriers", [("loop", ["servo", "target"], True),
                                                       ("servo", ["servo"], False), ("off", [], False)])
def test_lockstep_setting_selects_the_bench_gates_and_the_barriers_of_controller_and_servo(session, lockstep, gates,
                                                                                          barriers):
    with hosts(session, lockstep=lockstep) as h:
        clock = h["bench"].clock
        assert [g.name for g in clock.gates] == gates
        assert clock.step_ns == (None if lockstep == "off" else 1_000_000)   # whole servo periods
        assert isinstance(h["controller"].core.barrier, FrameBarrier) == barriers
        assert isinstance(h["servo"].core.barrier, CommandBarrier) == barriers
        assert (clock.announce is not None) == barriers
        assert h["controller"].clock.max_ahead_ns == (0 if barriers else 1_000_000)
        # Exact lockstep: the controller looks two frames ahead of the bench; nothing else does.
        assert h["controller"].clock.lookahead_ns == (40_000_000 if barriers else None)


def test_the_wall_clock_has_no_lockstep_and_sends_target_setpoints_on_time(session):
    with hosts(session, clock="wall") as h:
        assert isinstance(h["bench"].clock, WallClock) and h["controller"].core.barrier is None
        assert h["servo"].core.barrier is None
        assert h["target"].links["link/target"].lead_ns == 0 and h["target"].node.lead_ns == 0
    with hosts(session, lockstep="servo") as h:
        assert h["target"].links["link/target"].lead_ns == 50_000_000 == h["target"].node.lead_ns
    with hosts(session) as h:
        # Exact lockstep: the target's clock runs the lead ahead; each setpoint goes when its slot comes.
        assert h["target"].links["link/target"].lead_ns == 0 == h["target"].node.lead_ns
        assert h["target"].clock.lookahead_ns == 50_000_000 and h["target"].links["link/target"].catch_up


def test_a_virtual_bench_refuses_a_servo_rate_other_than_its_gyro_rate(capsys):
    """One gyro frame per bench wake-up: a velocity loop designed for another rate would be wrong."""
    from rig.cli.main import main

    rc = main(["serve", "bench", "--set", "servo.rate_hz=500", "--set", "services.can_interface=virtual",
               "--set", f"services.base_port={free_port()}", "--duration", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "servo.rate_hz = 500" in err and "Traceback" not in err
