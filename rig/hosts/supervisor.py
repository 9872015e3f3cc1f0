"""Starts a rig's services as separate processes on this machine and keeps them running.

``rig up`` and ``rig trial --distributed`` use it: each service is ``python -m rig.cli serve
NAME ...`` in its own process (its own interpreter, GIL and Zenoh session), restarted with a
back-off if it dies (at most ``max_restarts`` times in a row: one that ran ``stable_s`` before it
died starts afresh), stopped with SIGTERM (SIGKILL after a timeout) on Ctrl-C or when the run ends.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Callable

from rig.nodes.graph import STOP_ORDER


def _die_with_parent() -> None:
    """In the child: get SIGTERM if the supervisor dies, so that no service is left orphaned."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    restarts: int = 0            # since it last ran for ``Supervisor.stable_s``
    started: float = 0.0
    log: IO | None = None
    retired: bool = False        # killed on purpose: not restarted


@dataclass
class Supervisor:
    services: list[str]
    config: Path
    rig_id: str
    zenoh_config: str | None = None
    out_dir: Path | None = None
    log_dir: Path | None = None
    max_restarts: int = 3
    # A service that ran this long before it died starts its restart budget afresh (a standing rig
    # up for days is not given up on for three crashes a day apart; one crashing at once is).
    stable_s: float = 60.0
    children: dict[str, Child] = field(default_factory=dict)
    echo: bool = True
    # what a service's command line starts with (``ip netns exec NS`` for a host of its own)
    prefix: Callable[[str], list[str]] | None = None

    def _argv(self, name: str) -> list[str]:
        argv = [sys.executable, "-m", "rig.cli", "serve", name, "--rig", self.rig_id, "--config", str(self.config)]
        if self.prefix is not None:
            argv = self.prefix(name) + argv
        if self.zenoh_config:
            argv += ["--zenoh-config", self.zenoh_config]
        if self.out_dir is not None and name == "recorder":
            argv += ["--out-dir", str(self.out_dir)]
        return argv

    def _spawn(self, child: Child) -> None:
        stdout = None
        if child.log is not None:
            child.log.close()
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            child.log = open(self.log_dir / f"{child.name}.log", "ab")
            stdout = child.log
        env = dict(os.environ)
        env.pop("NOTIFY_SOCKET", None)  # the children are not the unit's main process
        child.proc = subprocess.Popen(child.argv, stdout=stdout, stderr=subprocess.STDOUT if stdout else None,
                                      env=env, start_new_session=True, preexec_fn=_die_with_parent)
        child.started = time.monotonic()

    def start(self) -> None:
        for name in self.services:
            child = Child(name, self._argv(name))
            self.children[name] = child
            self._spawn(child)
            if self.echo:
                print(f"rig up: started {name} (pid {child.proc.pid})", file=sys.stderr)

    def poll(self) -> list[str]:
        """Restart children that died; return the names of those that gave up."""
        failed = []
        for child in self.children.values():
            rc = child.proc.poll() if child.proc else None
            if rc is None:
                continue
            if child.restarts and time.monotonic() - child.started >= self.stable_s:
                child.restarts = 0      # (it had run long: this is a new failure, not the same one)
            if self._gave_up(child, rc):
                failed.append(child.name)
                continue
            delay = min(5.0, 0.5 * 2 ** child.restarts)
            if time.monotonic() - child.started < delay:
                continue
            child.restarts += 1
            if self.echo:
                print(f"rig up: {child.name} exited with {rc}; restart {child.restarts}/{self.max_restarts}",
                      file=sys.stderr)
            self._spawn(child)
        return failed

    def stop(self, timeout: float = 10.0, only: list[str] | None = None) -> dict[str, int | None]:
        # Producers stop first (the servo then commands its motors safe), the recorder last so that
        # it records the final messages and finishes its file.
        names = sorted(only or list(self.children), key=lambda n: STOP_ORDER.index(n) if n in STOP_ORDER else 0)
        codes: dict[str, int | None] = {}
        # In two stages: every producer first, then (once they have sent their last messages) the recorder.
        stages = [[n for n in names if n != "recorder"], [n for n in names if n == "recorder"]]
        for stage in stages:
            codes.update(self._stop_stage(stage, timeout))
        return codes

    def _stop_stage(self, names: list[str], timeout: float) -> dict[str, int | None]:
        for name in names:
            p = self.children[name].proc
            if p and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        codes: dict[str, int | None] = {}
        for name in names:
            child = self.children[name]
            p = child.proc
            if p is None:
                continue
            try:
                codes[name] = p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait()
            if child.log:
                child.log.close()
        return codes

    def running(self, name: str) -> bool:
        """Whether service ``name``'s process runs, or will run again (it is being restarted)."""
        child = self.children.get(name)
        if child is None or child.proc is None:
            return False
        rc = child.proc.poll()
        return rc is None or not self._gave_up(child, rc)

    def _gave_up(self, child: Child, rc: int) -> bool:
        """A child that exited with ``rc`` is not restarted: 0, it stopped on purpose; 2, its
        configuration is wrong (restarting cannot help); or it has had its restarts."""
        return rc in (0, 2) or child.retired or child.restarts >= self.max_restarts

    def kill(self, name: str, sig: int = signal.SIGKILL, restart: bool = False) -> None:
        """Send ``sig`` to service ``name`` (fault injection: kill, stop/continue); a deliberately
        killed service is not restarted unless ``restart``."""
        p = self.children[name].proc
        if p and p.poll() is None:
            p.send_signal(sig)
        if not restart:
            self.children[name].retired = True
