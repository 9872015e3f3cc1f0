"""The supervisor's restart budget (rig up, rig trial --distributed): a service that keeps dying at
once is given up on after ``max_restarts``; one that had run for ``stable_s`` before it died starts
its budget afresh, so a standing rig is not given up on for crashes far apart. The children here
are tiny interpreters that exit with 1 (a crash), not services."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from rig.hosts.supervisor import Supervisor


class _Crashing(Supervisor):
    """Each "service" is an interpreter that sleeps ``lives_s`` and exits with 1."""

    lives_s = 0.0

    def _argv(self, name: str) -> list[str]:
        return [sys.executable, "-c", f"import sys, time; time.sleep({self.lives_s}); sys.exit(1)"]


def _deaths(sup: Supervisor, name: str, n: int, bound_s: float = 120.0) -> list[str]:
    """Poll until ``name`` has died ``n`` times more (or was given up on); what poll gave up on."""
    child = sup.children[name]
    seen, last, failed = 0, child.proc, []
    deadline = time.monotonic() + bound_s
    while seen < n and time.monotonic() < deadline:
        failed = sup.poll()
        if failed:
            break
        if child.proc is not last:          # restarted: the previous one died
            seen, last = seen + 1, child.proc
        time.sleep(0.02)
    return failed


def test_a_service_that_keeps_dying_at_once_is_given_up_on_after_its_restarts(tmp_path):
    sup = _Crashing(["servo"], Path("unused.toml"), "t", echo=False, stable_s=600.0)
    sup.start()
    try:
        assert _deaths(sup, "servo", 10) == ["servo"]
        assert sup.children["servo"].restarts == sup.max_restarts and not sup.running("servo")
    finally:
        sup.stop()


def test_a_service_that_had_run_long_before_it_died_starts_its_restarts_afresh(tmp_path):
    sup = _Crashing(["servo"], Path("unused.toml"), "t", echo=False, stable_s=0.2)
    sup.lives_s = 0.5          # each life longer than stable_s, whatever the machine's load
    sup.start()
    try:
        assert _deaths(sup, "servo", sup.max_restarts + 2) == []       # more deaths than the budget
        assert sup.running("servo") and sup.children["servo"].restarts <= 1
    finally:
        sup.stop()


def test_a_service_killed_on_purpose_is_not_restarted(tmp_path):
    sup = _Crashing(["servo"], Path("unused.toml"), "t", echo=False, stable_s=0.0)
    sup.lives_s = 30.0
    sup.start()
    try:
        sup.kill("servo")
        sup.children["servo"].proc.wait(30)
        assert sup.poll() == ["servo"] and not sup.running("servo")
    finally:
        sup.stop()
