"""``services.lockstep`` picks what the virtual bench's clock waits for, through the same service
builders ``rig serve`` uses (a lone loopback Zenoh peer, python-can's in-process virtual bus)."""

from __future__ import annotations

from contextlib import contextmanager

import pytest
import zenoh

from rig.clock import FrameBarrier
from rig.zenoh_session import make_config
from services.build import ServiceContext, build_host
from tests.conftest import trial_cfg


@pytest.fixture(scope="module")
def session():
    with zenoh.open(make_config(None, listen=[], connect=[])) as s:
        yield s


@contextmanager
def hosts(session, **services):
    cfg = trial_cfg(services={"can_interface": "virtual", "can_channel": "lockstep", **services})
    built = {name: build_host(ServiceContext(name, cfg, "lockstep", session, None, None))
             for name in ("bench", "controller")}
    try:
        yield built
    finally:
        for host in built.values():
            for link in host.links.values():
                link.close()


@pytest.mark.parametrize("lockstep, gates, barrier", [("loop", ["servo", "frame"], True),
                                                      ("servo", ["servo"], False), ("off", [], False)])
def test_lockstep_setting_selects_the_bench_gates_and_the_controller_barrier(session, lockstep, gates, barrier):
    with hosts(session, lockstep=lockstep) as h:
        assert [g.name for g in h["bench"].clock.gates] == gates
        assert isinstance(h["controller"].barrier, FrameBarrier) == barrier
        assert (h["bench"].announce is not None) == barrier


def test_the_wall_clock_has_no_lockstep(session):
    with hosts(session, clock="wall") as h:
        assert not hasattr(h["bench"].clock, "gates") and h["controller"].barrier is None
