"""What every service builder shares: its context, the rig's CAN bus, and the host around a node."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import can

from drivers import check_names
from drivers.can.links import CanPort
from rig.core.config import ConfigError, TrialConfig
from rig.core.node import Link, Node
from rig.core.topics import CLOCK
from rig.hosts.clock import Peers, follower_clock
from rig.hosts.core import Barrier, HostCore, plan_for
from rig.hosts.host import Probes, ServiceHost, ZenohTransport
from rig.hosts.session import can_bus_config, service_config
from rig.nodes.design import RigDesign, design


@dataclass
class ServiceContext:
    name: str
    cfg: TrialConfig
    rig_id: str
    session: object                       # zenoh.Session
    zenoh_config_path: str | None
    notifier: object | None
    out_dir: Path | None = None
    _design: RigDesign | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        check_names(self.cfg.services)

    @property
    def design(self) -> RigDesign:
        """The rig's design (waveform, gains, C_v), computed once."""
        if self._design is None:
            self._design = design(self.cfg)
        return self._design


def can_port(ctx: ServiceContext) -> CanPort:
    """The service's end of the rig's CAN bus (``services.can_interface``)."""
    s = ctx.cfg.services
    kwargs: dict = {}
    if s.can_interface == "zenoh":
        kwargs["zenoh_config"] = (service_config(ctx.name, ctx.zenoh_config_path)
                                  if ctx.zenoh_config_path and s.can_zenoh == "auto"
                                  else can_bus_config(ctx.name, s.base_port))
    try:
        return CanPort(s.can_interface, s.can_channel, **kwargs)
    except (OSError, ValueError, can.CanError) as exc:
        raise ConfigError(f"{ctx.name}: cannot open CAN bus {s.can_interface}:{s.can_channel}: {exc}") from None


# In exact lockstep every service is driven by what it receives (inputs, clock ticks), never by a
# wall-clock grid: its loop also wakes this often for status, watchdog and idle ticks.
EXACT_IDLE_HZ = 20.0


def core(node: Node, barrier: Barrier | None = None, *, trigger: str | None = None, urgent: tuple[str, ...] = (),
         trigger_timeout_s: float = 0.01, max_catchup_s: float = 1.0, time_of=None, release=None,
         early: frozenset[str] = frozenset(), from_zero: bool = False) -> HostCore:
    """``node`` with its step plan (on ``trigger`` if given, else periodic, else on input), its
    timed inputs (``release``) and early outputs (see :class:`rig.hosts.core.HostCore`).
    ``from_zero``: a periodic node's first step is at t = 0 (a trial's world starts there)."""
    plan = plan_for(node, trigger, urgent, round(trigger_timeout_s * 1e9), round(max_catchup_s * 1e9), time_of,
                    0 if from_zero else None)
    return HostCore(node, plan, barrier, release=release, early=early)


def trial_world(ctx: ServiceContext) -> bool:
    """Services started for one trial in exact lockstep: every node starts at t = 0, as in-process."""
    s = ctx.cfg.services
    return s.exact and s.mode == "trial"


def peers(ctx: ServiceContext) -> Peers:
    """The rig's other services as this one sees them: in a trial's world every service of the
    trial is expected (waited for before it has announced itself), and one that goes once the
    trial has reached its end is no fault; a standing rig runs without what it does not have."""
    from rig.nodes.graph import services_for

    if trial_world(ctx):
        return Peers(expected=tuple(services_for(ctx.cfg)), trial_end_ns=round(ctx.cfg.duration_s * 1e9))
    return Peers()


def host(ctx: ServiceContext, node_or_core: Node | HostCore, links: dict[str, Link] | None = None, *, clock=None,
         tick_hz: float | None = None, probes: Probes | None = None, peers: Peers | None = None) -> ServiceHost:
    """The service's host: its node (or a prepared core), the rig's clock (a follower of the
    bench's unless given), the service's Zenoh transport (in exact lockstep nothing is dropped,
    not even a clock tick) and the peers it watches."""
    c = node_or_core if isinstance(node_or_core, HostCore) else core(node_or_core, from_zero=trial_world(ctx))
    if ctx.cfg.services.exact and tick_hz is None:
        tick_hz = EXACT_IDLE_HZ
    transport = ZenohTransport(ctx.session, ctx.rig_id, frozenset() if ctx.cfg.services.exact else frozenset({CLOCK.name}),
                               sender=ctx.name)
    return ServiceHost(ctx.name, c, clock if clock is not None else follower_clock(ctx.cfg, ctx.name),
                       transport, tick_hz or ctx.cfg.services.host_tick_hz, links or {}, ctx.notifier, probes,
                       peers=peers)


def attachable(ctx: ServiceContext, h: ServiceHost, rebuild: bool = True,
               unready: Callable[[], str | None] = lambda: None) -> ServiceHost:
    """Let a trial attached to this standing service set what the rig graph says it may
    (:func:`rig.nodes.graph.config_changes`): ``{"config": {...}, "apply": bool}`` -> ``{"ok": ...,
    "changes": [...]}`` or ``{"ok": False, "error": "..."}`` naming what it cannot change. With
    ``rebuild`` the service's node is rebuilt from the new config's design (its state starts
    afresh, as at a trial's start). ``unready()``: why the service cannot run a trial now (the
    servo's latched e-stop), or None; such an answer also says ``"unready": true``."""
    from rig.core.config import ConfigError as _CE
    from rig.core.config import TrialConfig, as_dict, build
    from rig.nodes.design import design
    from rig.nodes.graph import config_changes, service_node

    def configure(req: dict) -> dict:
        why = unready()
        if why:
            return {"ok": False, "unready": True, "error": f"{ctx.name}: {why}"}
        wanted = req.get("config")
        if not isinstance(wanted, dict):
            return {"ok": False, "error": "no config given"}
        ok, refused = config_changes(ctx.name, as_dict(ctx.cfg), wanted)
        if refused:
            return {"ok": False, "error": f"{ctx.name} cannot change " + "; ".join(refused)}
        if not ok or not req.get("apply", True):
            return {"ok": True, "changes": ok}
        try:
            cfg = build(TrialConfig, wanted, "")
            if rebuild:
                h.core.node = h.node = service_node(design(cfg), ctx.name)
        except _CE as exc:
            return {"ok": False, "error": str(exc)}
        ctx.cfg, ctx._design = cfg, None
        return {"ok": True, "changes": ok}
    h.configure = configure
    return h
