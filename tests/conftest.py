"""Shared fixtures (small trial configs on the virtual bench) and the suite's hygiene rules.

Markers: ``zenoh`` marks the multi-process tests (they open Zenoh sessions or start service
processes); ``./scripts/test -m "not zenoh"`` runs every single-process test. A test module that
leaves a child process running or a Zenoh session open fails (checked when the module ends, so a
module-scoped fixture may share one session between its tests).
"""

from __future__ import annotations

import os
from multiprocessing import resource_tracker
from pathlib import Path

import pytest
import zenoh

from rig.core.config import load_config

ZENOH_FILES = {"test_can_zenoh_bus.py", "test_distributed.py", "test_live.py", "test_lockstep_config.py",
               "test_operator_cli.py", "test_service_freeze.py", "test_zenoh_acl.py"}

_sessions: list = []
_real_open = zenoh.open


def _tracked_open(*args, **kwargs):
    s = _real_open(*args, **kwargs)
    _sessions.append(s)
    return s


zenoh.open = _tracked_open   # every session the tests (or the code under test) open in this process

# Campaigns start Dask workers with multiprocessing's "spawn", which starts the resource tracker: one
# helper process that lives as long as this process does. Started here, it is no module's leftover.
resource_tracker.ensure_running()


def one_error_line(err: str) -> str:
    """The one line ``rig: error: ...`` a user mistake gives on stderr (no traceback): the line."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith("rig: error: "), err
    return lines[0]


def recorded_schedulers(monkeypatch) -> list:
    """The schedulers rig.runners.trial makes from now on (a test reads their counters)."""
    import rig.runners.trial as trial_mod
    from rig.runners.scheduler import Scheduler

    made: list = []

    class Recording(Scheduler):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            made.append(self)

    monkeypatch.setattr(trial_mod, "Scheduler", Recording)
    return made


def trial_cfg(**over):
    """A TrialConfig from nested overrides (``controller={"kind": "sp"}`` ...), env ignored."""
    return load_config(cli=over, environ={})


@pytest.fixture
def make_cfg():
    return trial_cfg


def pytest_addoption(parser):
    parser.addoption("--slow", action="store_true",
                     help="also run the tests marked slow (the blend controller's studies: minutes each)")


def pytest_configure(config):
    config.addinivalue_line("markers", "zenoh: opens Zenoh sessions or starts service processes (multi-process)")
    config.addinivalue_line("markers", "slow: a long study, skipped unless --slow (kept out of the CI budget)")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if Path(str(item.fspath)).name in ZENOH_FILES:
            item.add_marker(pytest.mark.zenoh)
        # With pytest-xdist (./scripts/test runs two workers, --dist loadgroup): the multi-process
        # tests run one after the other on one worker (no two rigs race for the same free ports),
        # and every other file's tests stay together (its module fixtures are made once).
        zenoh = item.get_closest_marker("zenoh") is not None
        item.add_marker(pytest.mark.xdist_group("zenoh" if zenoh else Path(str(item.fspath)).name))
        if item.get_closest_marker("slow") is not None and not config.getoption("--slow"):
            item.add_marker(pytest.mark.skip(reason="a long study (minutes): run with --slow"))


# multiprocessing's own servers: one per process, reused by every later campaign, gone with it
_SERVERS = (b"multiprocessing.forkserver", b"multiprocessing.resource_tracker")


def _children() -> set[int]:
    """Live (not zombie) processes whose parent is this test process (multiprocessing's
    fork server and resource tracker, which a local Dask cluster starts once, aside)."""
    me, out = os.getpid(), set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) != me or fields[0] == "Z":
                continue
            if any(s in (d / "cmdline").read_bytes() for s in _SERVERS):
                continue
        except OSError:
            continue
        out.add(int(d.name))
    return out


@pytest.fixture(autouse=True, scope="module")
def _leaves_nothing_behind(request):
    before = _children()
    n_sessions = len(_sessions)
    yield
    left = _children() - before
    open_sessions = [s for s in _sessions[n_sessions:] if not s.is_closed()]
    del _sessions[n_sessions:]
    problems = []
    if left:
        problems.append(f"child processes still running: {sorted(left)}")
    if open_sessions:
        problems.append(f"{len(open_sessions)} Zenoh session(s) left open")
        for s in open_sessions:
            s.close()
    if problems:
        pytest.fail(f"{request.module.__name__} left behind: " + "; ".join(problems), pytrace=False)
