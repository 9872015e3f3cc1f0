"""Zenoh sessions of a rig: one function builds every Config (file + overrides), scouting off.

The shipped default (``rig/zenoh/default.json5``) is peer mode with multicast scouting disabled.
On one machine each service listens on its own loopback port of a fixed plan
(``base_port + index``) and dials the ports of the services before it in the list
(:func:`dials`), so the services form a full mesh of direct peer links with explicit endpoints
(no router hop, no scouting, no gossip), one link a pair. A lab deployment passes its own file
(``--zenoh-config``, e.g. ``deploy/zenoh/host-a.json5``).

Why one side of each pair dials: when both do, a pair's transport carries two links, and a peer
stopped past the lease (SIGSTOP, a VM paused) can leave it split for good: one side's lease
expires, the other's link it dialed is still inside its lease, the reconnect is merged into the
stale transport and its declarations are never sent again (eclipse-zenoh/zenoh#2806; seen here as
the target's CAN link to the bench that never came back). With one link a pair, a lost link
closes the whole transport on both sides, and the dialer's reconnect opens a new one.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Iterable

import zenoh

from rig.core.config import DEFAULT_BASE_PORT as BASE_PORT
from rig.core.config import ConfigError
from rig.nodes.graph import CAN_MEMBERS
from rig.nodes.graph import NAMES as SERVICES

CAN_PORT_OFFSET = 20   # the CAN-over-Zenoh bus of the default loopback rig: its own port plan


def port_plan(base_port: int) -> list[int]:
    """Every port the default loopback rig on ``base_port`` listens on: one per service, and the
    CAN-over-Zenoh bus's one per CAN member at ``base_port + 20``."""
    return ([base_port + i for i in range(len(SERVICES))]
            + [base_port + CAN_PORT_OFFSET + SERVICES.index(s) for s in CAN_MEMBERS])


def plan_is_free(base_port: int) -> bool:
    """Whether every port of the plan can be bound on loopback now."""
    import socket

    for port in port_plan(base_port):
        with socket.socket() as sock:
            # As a listener binds (Zenoh sets SO_REUSEADDR): the last trial's connections in
            # TIME_WAIT do not hold a port, a service still listening on it does.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


def _lowest_ephemeral_port() -> int:
    """The bottom of the range the kernel picks outgoing connections' local ports from (Linux's
    default if it cannot be read)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_port_plan(tries: int = 200) -> int:
    """A base port whose whole plan is free now (an ad-hoc rig's own ports, beside any other).

    Drawn below the kernel's ephemeral range: a plan inside it can be free when checked and taken
    a moment later by the source port of some outgoing connection (every Zenoh session makes
    several), and a service then fails to listen ("Address already in use")."""
    import random

    low = _lowest_ephemeral_port()
    top = low - 40                      # the plan lies in base .. base + PORT_PLAN_SPAN - 1 (rig.core.config)
    bottom = 10000 if top > 10000 + 1000 else 1024
    for _ in range(tries):
        base = random.randrange(bottom, top)
        if plan_is_free(base):
            return base
    raise ConfigError(f"no free loopback port plan for an ad-hoc rig below port {low} (tried {tries})")


def default_config_text() -> str:
    return resources.files("rig").joinpath("zenoh/default.json5").read_text()


def endpoint(service_or_index: str | int, base_port: int = BASE_PORT, host: str = "127.0.0.1") -> str:
    i = SERVICES.index(service_or_index) if isinstance(service_or_index, str) else service_or_index
    return f"tcp/{host}:{base_port + i}"


def make_config(path: str | Path | None = None, *, mode: str | None = None, listen: Iterable[str] | None = None,
                connect: Iterable[str] | None = None, overrides: Iterable[str] = ()) -> zenoh.Config:
    """A zenoh.Config from a JSON5 file (default: the shipped one) plus explicit overrides.

    ``overrides`` are ``KEY:VALUE`` strings (JSON5 values) like zenoh's own ``--cfg``. Multicast
    scouting is forced off unless the file itself turns it on (a lab's deliberate choice).
    """
    try:
        text = Path(path).read_text() if path is not None else default_config_text()
    except OSError as exc:
        raise ConfigError(f"zenoh config {path}: {exc.strerror}") from None
    try:
        conf = zenoh.Config.from_json5(text)
    except Exception as exc:  # zenoh raises its own error type for bad keys/values
        raise ConfigError(f"zenoh config {path or 'default'}: {exc}") from None
    try:
        if "multicast" not in text:
            conf.insert_json5("scouting/multicast/enabled", "false")
        if mode is not None:
            conf.insert_json5("mode", json.dumps(mode))
        if listen is not None:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect is not None:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        for item in overrides:
            key, _, value = item.partition(":")
            conf.insert_json5(key, value)
    except Exception as exc:
        raise ConfigError(f"zenoh config override: {exc}") from None
    return conf


def default_setting(key: str):
    """One setting of the shipped default config (e.g. ``connect/retry``), for configs the rig
    writes itself (rig.hosts.netns), so that they say what the default says."""
    return json.loads(make_config(None).get_json(key))


OPERATOR = "operator"   # the user of the tools' sessions (rig status, estop, trial) in a deployment


def config_path(path: str | Path | None, user: str) -> Path | None:
    """The Zenoh config file of ``user`` (a service, or :data:`OPERATOR` for the tools):
    ``path`` itself if it is a file (every process shares it), or ``path/<user>.json5`` if it is
    a folder of per-user configs (as ``deploy/zenoh/make-service-configs.sh`` writes them, each
    with its own credentials for the router's access control)."""
    if path is None:
        return None
    p = Path(path)
    if p.is_dir():
        p = p / f"{user}.json5"
        if not p.is_file():
            raise ConfigError(f"zenoh config folder {path}: no {user}.json5 (deploy/zenoh/make-service-configs.sh "
                              f"writes one per user)")
    return p


def dials(service: str, peers: Iterable[str]) -> list[str]:
    """The members of a mesh ``service`` connects to: those before it in ``peers`` (the others
    connect to it). One rule for every mesh the rig builds (the loopback meshes here, the
    two-host configs of rig.hosts.netns), so that each pair has one link (see the module's note)."""
    peers = list(peers)
    return peers[:peers.index(service)] if service in peers else peers


def service_config(service: str, path: str | Path | None = None, base_port: int = BASE_PORT,
                   peers: Iterable[str] = SERVICES, overrides: Iterable[str] = ()) -> zenoh.Config:
    """The config of one service: the file (or the service's file in a folder) if given, else
    the default mesh on loopback."""
    if path is not None:
        return make_config(config_path(path, service), overrides=overrides)
    others = [endpoint(s, base_port) for s in dials(service, peers)]
    listen = [endpoint(service, base_port)] if service in SERVICES else []
    return make_config(None, listen=listen, connect=others, overrides=overrides)


# Zenoh's low-latency transport (the frame written on the caller's thread, no batching), which
# requires QoS off: for the CAN bus sessions only (see can_bus_config).
CAN_LOW_LATENCY = ("transport/unicast/lowlatency:true", "transport/unicast/qos/enabled:false")


def can_bus_config(service: str, base_port: int = BASE_PORT) -> zenoh.Config:
    """The default loopback CAN-over-Zenoh bus of a service: its own mesh of the CAN members on
    ``base_port + 20 + index`` (the CAN traffic stays off the rig's data sessions), on Zenoh's
    low-latency transport.

    Why low latency: the gyro -> drive exchange is the one round trip of every servo period, and
    with the default transport each frame's put wakes Zenoh's transmit thread, which on two busy
    cores takes the sender's CPU before the frame leaves. The low-latency transport writes the
    frame to the socket on the sender's own thread. Measured with ``bench/bench_distributed.py``
    (10 s, two pairs interleaved): 0.90x and 0.87x real time against 0.77x and 0.75x, hops p50
    0.22-0.25 ms against 0.25-0.29 ms. What it gives up, Zenoh's priorities (it needs QoS off),
    means nothing here: every frame on this bus is control traffic, in its sender's order. Every
    member of the bus uses this config, so both ends of each link agree on the transport."""
    return service_config(service, None, base_port + CAN_PORT_OFFSET, CAN_MEMBERS, overrides=CAN_LOW_LATENCY)


def client_config(path: str | Path | None = None, base_port: int = BASE_PORT,
                  overrides: Iterable[str] = ()) -> zenoh.Config:
    """A tool's session (rig status, rig trial --distributed, tests): connects to every service
    (with a config folder: the operator's file)."""
    if path is not None:
        return make_config(config_path(path, OPERATOR), overrides=overrides)
    return make_config(None, listen=[], connect=[endpoint(s, base_port) for s in SERVICES], overrides=overrides)


def access_of(conf: zenoh.Config) -> str:
    """How a session built from ``conf`` meets the rig, in words for ``rig status``: as an
    authenticated user (a deployment: a router's access control decides what it may do) or
    unauthenticated (the loopback default: every local process may command the rig)."""
    def get(k: str):
        try:
            return json.loads(conf.get_json(k))
        except Exception:  # noqa: BLE001 - a key the config does not have
            return None
    user = get("transport/auth/usrpwd/user")
    protocols = get("transport/link/protocols") or []
    if user:
        return f"authenticated as {user}" + (" over TLS" if protocols == ["tls"] else " (links not TLS-only)")
    return "no authentication: every process that reaches these endpoints may command this rig (loopback default)"


def open_session(conf: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise ConfigError(_session_error(str(exc))) from None


def _session_error(text: str) -> str:
    """Zenoh's reason in one line (its messages quote the Rust sources they came from)."""
    import re

    busy = re.search(r"listener bound to (\S+?):? \[.*Address already in use", text)
    if busy:
        return (f"cannot listen on {busy.group(1)}: address already in use (another rig, or another program, "
                "holds it: `rig status` lists a rig's services)")
    text = re.sub(r" at /\S+\.rs:\d+\.?", "", text)
    return f"cannot open a Zenoh session: {text} (set RUST_LOG=warn for Zenoh's own log)"
