"""Two hosts on one machine, for a network partition on purpose (``--fault partition@T:D``).

The lab splits a rig over two machines (``deploy/systemd/pts-rig-host-*.target``): the CAN
members (bench, servo, target) on host A, the rest on host B. :class:`TwoHosts` makes that on one
machine: host A is a network namespace of its own, joined to this one (host B, where the trial
runner, camera, controller and recorder stay) by a veth pair; every service gets a Zenoh config
with explicit endpoints on the pair's addresses (no multicast, peer mode, a full mesh dialed as on
loopback: one link a pair), and the CAN bus stays inside host A on its loopback. A partition takes
the link down and brings it back up. Needs root and iproute2 (``ip``); :func:`why_not` says why
not elsewhere.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Sequence

from rig.core.config import ConfigError
from rig.hosts.session import OPERATOR, default_setting, dials
from rig.nodes.graph import CAN_MEMBERS


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise ConfigError(f"ip {' '.join(args)}: {r.stderr.strip() or r.returncode}")
    return r


def why_not() -> str | None:
    """Why network namespaces cannot be made here (None: they can)."""
    if os.geteuid() != 0:
        return "needs root (it makes a network namespace)"
    if shutil.which("ip") is None:
        return "needs iproute2 (the ip command)"
    probe = f"rigp-probe-{os.getpid()}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"cannot make a network namespace here: {r.stderr.strip()}"
    _ip("netns", "delete", probe, check=False)
    return None


class TwoHosts:
    def __init__(self, services: Sequence[str], base_port: int, tag: int | None = None) -> None:
        tag = os.getpid() % 250 + 1 if tag is None else tag
        self.services = list(services)
        self.host_a = [s for s in self.services if s in CAN_MEMBERS]
        self.base_port = base_port
        self.ns = f"rigp-{os.getpid()}"
        self.dev_b, self.dev_a = f"rpb{os.getpid()}"[:15], f"rpa{os.getpid()}"[:15]
        self.addr = {"a": f"10.87.{tag}.1", "b": f"10.87.{tag}.2"}
        self._up = False
        self.cut_now = False

    def host_of(self, service: str) -> str:
        return "a" if service in self.host_a else "b"

    def endpoint(self, service: str) -> str:
        return f"tcp/{self.addr[self.host_of(service)]}:{self.base_port + self.services.index(service)}"

    def prefix(self, service: str) -> list[str]:
        """What a service's command line starts with: ``ip netns exec`` for host A."""
        return ["ip", "netns", "exec", self.ns] if self.host_of(service) == "a" else []

    def up(self) -> None:
        _ip("netns", "delete", self.ns, check=False)
        _ip("netns", "add", self.ns)
        self._up = True
        _ip("-n", self.ns, "link", "set", "lo", "up")
        _ip("link", "add", self.dev_b, "type", "veth", "peer", "name", self.dev_a, "netns", self.ns)
        _ip("addr", "add", f"{self.addr['b']}/24", "dev", self.dev_b)
        _ip("-n", self.ns, "addr", "add", f"{self.addr['a']}/24", "dev", self.dev_a)
        _ip("link", "set", self.dev_b, "up")
        _ip("-n", self.ns, "link", "set", self.dev_a, "up")

    def configs(self, folder: Path) -> Path:
        """``folder/<service>.json5`` for every service and ``operator.json5`` for the runner."""
        folder.mkdir(parents=True, exist_ok=True)
        for s in self.services:
            self._write(folder / f"{s}.json5", [self.endpoint(s)], [self.endpoint(o) for o in dials(s, self.services)])
        self._write(folder / f"{OPERATOR}.json5", [], [self.endpoint(s) for s in self.services])
        return folder

    @staticmethod
    def _write(path: Path, listen: list[str], connect: list[str]) -> None:
        # As the loopback default (rig/zenoh/default.json5): one link a pair, no gossip, a quick retry.
        path.write_text(json.dumps({"mode": "peer", "scouting": {"multicast": {"enabled": False},
                                                                 "gossip": {"enabled": False}},
                                    "listen": {"endpoints": listen},
                                    "connect": {"endpoints": connect, "retry": default_setting("connect/retry")},
                                    "timestamping": {"enabled": {"router": True, "peer": True, "client": True}}},
                                   indent=1))

    def cut(self) -> None:
        """The partition: the link between the hosts goes down."""
        _ip("link", "set", self.dev_b, "down")
        self.cut_now = True

    def mend(self) -> None:
        if self.cut_now:
            _ip("link", "set", self.dev_b, "up", check=False)
            self.cut_now = False

    def down(self) -> None:
        """Remove host A (its end of the link goes with it, and so does ours)."""
        if self._up:
            self.mend()
            _ip("netns", "delete", self.ns, check=False)
            _ip("link", "delete", self.dev_b, check=False)
            self._up = False
