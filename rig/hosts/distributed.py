"""A trial across the live services: ``rig trial --distributed``.

The same trial as the in-process one, but every node runs in its own service process and talks
over Zenoh and the (virtual) CAN bus. Steps: start the rig's services (or attach to running
ones), wait for their liveliness tokens, ask the recorder to open the trial's MCAP (with the
same metadata as the in-process trial), publish TRIAL_START (the target's t = 0), wait the
trial's duration, publish TRIAL_STOP, let in-flight data land, ask the recorder to finish, stop
the services. The analysis reads the recorder's MCAP, from the TRIAL_START stamp.

Its times are the rig's clock (rig/clock.py): the wall clock on real hardware, in real time;
on virtual hardware the virtual bench's clock, in lockstep with the loop by default
(``services.lockstep``), which runs slower than real time on a busy machine.
"""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import zenoh

from drivers import check_names
from rig.core import messages as m
from rig.core.config import ConfigError, to_toml
from rig.core.faultplan import event_json
from rig.core.faults import LISTED_IN_VERDICT, is_summary
from rig.core.topics import (
    CLOCK,
    EVENTS,
    FAULTS,
    RECORDER_CONTROL,
    STATUS,
    key,
    liveliness_key,
    service_of_token,
)
from rig.hosts.clock import follower_clock
from rig.hosts.host import ZenohTransport
from rig.hosts.service_faults import Action, ServiceFaultPlan
from rig.hosts.session import client_config, open_session
from rig.logs.mcap import read_messages
from rig.nodes.graph import services_for
from rig.runners.trial import PreparedTrial, trial_metadata
from rig.signals.metrics import Signals, TrialMetrics, concat_blocks, trial_metrics


@dataclass
class DistributedResult:
    metrics: TrialMetrics | None
    out: Path
    recorder: dict
    wall_s: float
    truth: Signals | None
    origin_ns: int
    verdict: str = "completed"          # completed | aborted
    reason: str = ""                    # why it was aborted (which service, what, when)
    rig_id: str = ""
    sim_s: float = 0.0                  # virtual time the trial ran
    run_wall_s: float = 0.0             # wall time from TRIAL_START to its end (start-up and stop not counted)
    rode_through: list[str] = dataclasses.field(default_factory=list)   # faults the trial ran on through
    injected: list[str] = dataclasses.field(default_factory=list)       # --fault: what was done, when
    log_warning: str | None = None      # what the log lacks (a gap between segments, a sealed file)
    on_disk: int = 0                    # messages the log's files hold (what the recorder really wrote)
    deviations: list[str] = dataclasses.field(default_factory=list)     # where it did not run as asked

    @property
    def realtime_factor(self) -> float:
        """Virtual seconds per wall second while the trial ran (>= 1: faster than real time)."""
        return self.sim_s / self.run_wall_s if self.run_wall_s > 0 else 0.0

    @property
    def completed(self) -> bool:
        return self.verdict == "completed"


class TrialWatch:
    """The trial runner's decisions, pure: given what it saw (the rig's time, services that lost
    their liveliness token or whose process gave up), is the trial running, done, or aborted, and
    why. After a loss the rig runs on for ``grace_ns`` of its time, so that the log shows how it
    went safe (the drive cut, the command ramped down), unless the bench itself is gone (then its
    time is gone too). The reason names the service and the trial time.

    A service in ``restartable`` (the recorder, when its process is supervised) is not needed to
    keep the loop safe: its loss is ridden through (listed in ``rode``) while its process is
    restarted, and ends the trial only if it gives up. A fatal fault of any service (a recording
    that cannot be written, the bench's limit switch, an e-stop) ends the trial at once.

    A rig whose time stands still for ``hold_limit_ns`` of wall time (:meth:`held`: every
    service alive, yet something the bench waits for never comes) ends the trial too, rather than
    hanging the runner with no verdict: a bound for a rig that is stuck, far beyond any pause a
    busy machine makes (the world waits for a slow peer, not for a dead end)."""

    def __init__(self, services: list[str], origin_ns: int, duration_ns: int, grace_ns: int = 500_000_000,
                 restartable: frozenset[str] = frozenset(), hold_limit_ns: int = 120_000_000_000) -> None:
        self.services = set(services)
        self.origin_ns = origin_ns
        self.end_ns = origin_ns + duration_ns
        self.grace_ns = grace_ns
        self.restartable = restartable
        self.reason: str | None = None
        self.rode: list[str] = []
        self.during: tuple[str, ...] = ()       # the injected faults in effect now (labels)
        self._stop_at: int | None = None
        self._now = False
        self.hold_limit_ns = hold_limit_ns
        self._hold: tuple[int | None, int] | None = None    # (the rig's time, wall time it was first seen)

    def _at(self, t_ns: int | None) -> str:
        return "" if t_ns is None else f" at t = {(t_ns - self.origin_ns) * 1e-9:.3f} s"

    def _fault(self, what: str, t_ns: int | None, immediately: bool) -> None:
        if self.reason is not None:
            return
        during = f" during {', '.join(self.during)}" if self.during else ""
        self.reason = f"{what}{self._at(t_ns)}{during}"
        if immediately or t_ns is None:
            self._now = True
        else:
            self._stop_at = min(t_ns + self.grace_ns, self.end_ns)

    def lost(self, service: str, t_ns: int | None) -> None:
        if service in self.restartable:
            self.rode.append(f"{service} lost{self._at(t_ns)} and restarted (what it missed is not in the log)")
        elif service in self.services:
            self._fault(f"{service} lost (its liveliness token went)", t_ns, immediately=service == "bench")

    def fatal(self, source: str, code: str, text: str, t_ns: int | None) -> None:
        """A service reported a fatal fault: the trial ends now."""
        self._fault(f"{source}.{code}: {text}", t_ns, immediately=True)

    def failed(self, services: list[str], t_ns: int | None) -> None:
        if services:
            # The same words as a lost token (whichever the runner sees first): the service is lost.
            self._fault(f"{', '.join(services)} lost (its process exited and was not restarted)", t_ns,
                        immediately="bench" in services)

    def held(self, t_ns: int | None, wall_ns: int, why: Callable[[], str] = lambda: "") -> None:
        """The rig's time ``t_ns`` (None: not begun) seen at ``wall_ns``: once it has stood still
        for ``hold_limit_ns`` the trial ends, the reason saying where it stood and ``why()``."""
        if self._hold is None or self._hold[0] != t_ns:
            self._hold = (t_ns, wall_ns)
            return
        still = wall_ns - self._hold[1]
        if still >= self.hold_limit_ns:
            where = "never began" if t_ns is None else f"held{self._at(t_ns)}"
            detail = why()
            self._fault(f"the rig's time {where} for {still * 1e-9:.0f} s with every service alive"
                        + (f" ({detail})" if detail else ""), None, immediately=True)

    def state(self, t_ns: int | None) -> str:
        if self.reason is not None:
            if self._now or (t_ns is not None and t_ns >= self._stop_at):
                return "aborted"
            return "running"
        if t_ns is not None and t_ns >= self.end_ns:
            return "done"
        return "running"

    @property
    def stop_ns(self) -> int:
        """Where the trial stopped (its end, or the grace after a fault)."""
        return self._stop_at if self._stop_at is not None else self.end_ns


# A trial attached to a standing rig in exact lockstep starts this far (rig time) after it is
# announced, plus the target's lead (see run_distributed).
ATTACHED_START_AHEAD_NS = 1_000_000_000

# What each of the bench's gates waits for (rig.hosts.clock), in an operator's words.
GATE_WORDS = {"run": "TRIAL_START", "servo": "the servo's answer to a gyro sample",
              "target": "the target's setpoints"}


def bench_waits_for(reports: list[dict]) -> str:
    """What the bench held on between its last two status reports (their gates' hold counts)."""
    if not reports:
        return "no status report from the bench"
    before, now = (reports[-2] if len(reports) > 1 else {}), reports[-1]
    grew = [words for gate, words in GATE_WORDS.items() if now.get(f"{gate}_holds", 0) > before.get(f"{gate}_holds", 0)]
    return f"the bench waits for {' and '.join(grew)}" if grew else "the bench holds on no gate of its own"


def _on_status(data: bytes, reports: dict[str, list[dict]]) -> None:
    """On Zenoh's thread: a service's status report, the last two kept per service."""
    try:
        st = m.decode(m.ServiceStatus, data)
        extra = json.loads(st.json) if st.json else {}
    except (m.DecodeError, ValueError):
        return
    kept = reports.setdefault(st.service, [])
    kept.append(extra)
    del kept[:-2]


def _reach_recorder(session: zenoh.Session, rig_id: str, sup, bound_s: float = 600.0) -> bool:
    """Until the (restarted) recorder answers this session, as long as its process runs (``sup``;
    None: a standing rig's, restarted by `rig up`'s own supervisor); the bound only keeps a hung or
    unsupervised one from hanging the runner. False: it is gone."""
    deadline = time.monotonic() + bound_s
    while time.monotonic() < deadline:
        try:
            wait_live(session, rig_id, ["recorder"], timeout=max(1.0, deadline - time.monotonic()), sup=sup)
            recorder_call(session, rig_id, "info", timeout=2.0)
            return True
        except ConfigError:
            if sup is not None and not sup.running("recorder"):
                return False
            time.sleep(0.2)
    return False


def _on_fault(data: bytes, fatal: list, listed: list) -> None:
    """On Zenoh's thread: a service's fault; the fatal ones end the trial, those of
    :data:`LISTED_IN_VERDICT` go into ``listed`` (the verdict names them)."""
    try:
        f = m.decode(m.Fault, data)
    except m.DecodeError:
        return
    if f.severity == m.Severity.FATAL:
        fatal.append((f.header.source, f.code, f.text))   # when: the rig's time it is seen (stamps differ per service)
    elif f.code in LISTED_IN_VERDICT and not is_summary(f):
        listed.append(f"{f.header.source}.{f.code}: {f.text}")


_SIGNALS = {"kill": signal.SIGKILL, "restart": signal.SIGKILL, "stop": signal.SIGSTOP, "cont": signal.SIGCONT}


def _do_fault(action: Action, sup, hosts, pub, seq: int, t_ns: int, origin: int, injected: list[str]) -> int:
    """Do one service fault with the supervisor (or cut / mend the link between the ``hosts``) and
    announce it (FAULT_START / FAULT_END in the log); returns the next event sequence number."""
    if action.what == "cut":
        hosts.cut()
    elif action.what == "mend":
        hosts.mend()
    elif action.what in _SIGNALS:
        sup.kill(action.service, _SIGNALS[action.what], restart=action.what in ("restart", "stop", "cont"))
    if action.start:
        injected.append(f"{action.fault.label} at t = {(t_ns - origin) * 1e-9:.3f} s")
    kind = m.EventKind.FAULT_START if action.start else m.EventKind.FAULT_END
    pub.put(_event(kind, seq, f"fault {action.fault.label} {'starts' if action.start else 'ends'}",
                   event_json(action.index, action.fault), t_ns)[1])
    return seq + 1


ATTACH_WAIT_S = 30.0    # a running rig's services answer within seconds: this long is a rig that is not up


def wait_live(session: zenoh.Session, rig_id: str, names: list[str], timeout: float, sup=None,
              hint: str = "") -> None:
    """Until every one of ``names`` has its liveliness token; a service whose process gave up
    (``sup``) or the timeout (a bound for a machine that cannot start them at all) is an error
    (``hint``: what to check, added to it)."""
    deadline = time.monotonic() + timeout
    missing = set(names)
    while time.monotonic() < deadline:
        if sup is not None:
            failed = [n for n in sup.poll() if n in names]
            if failed:
                raise ConfigError(f"service(s) exited while starting: {', '.join(failed)} (see their logs; "
                                  "--log-dir DIR keeps them)")
        live = {service_of_token(str(r.ok.key_expr)) for r in
                session.liveliness().get(liveliness_key(rig_id), timeout=1.0) if r.ok}
        missing = set(names) - live
        if not missing:
            return
        time.sleep(0.2)
    raise ConfigError(f"services not live after {timeout:g} s: {', '.join(sorted(missing))}{hint}")


def wait_clock(clock, rig_id: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while clock.now() is None:
        if time.monotonic() > deadline:
            raise ConfigError(f"no bench clock on {key(rig_id, CLOCK)} after {timeout:g} s (services.clock = "
                              "'bench' needs the bench service; on real hardware set services.clock = 'wall')")
        time.sleep(0.05)


HEARD_WITHIN_S = 3.0    # a service heard by the recorder: a status of it within this long (one a second)


def wait_heard(session: zenoh.Session, rig_id: str, names: list[str], timeout: float) -> None:
    """Until the recorder hears each of ``names`` (a status from it within ``HEARD_WITHIN_S``). A
    token this session sees says nothing of the recorder's own links: after a service was stopped
    past Zenoh's lease, its link to the recorder may come back later than its link to here, and a
    trial started then would record nothing of it. One line naming those it does not hear."""
    deadline = time.monotonic() + timeout
    while True:
        heard = recorder_call(session, rig_id, "info", timeout=2.0).get("heard_s") or {}
        deaf = [n for n in names if n != "recorder" and heard.get(n, math.inf) > HEARD_WITHIN_S]
        if not deaf:
            return
        if time.monotonic() >= deadline:
            raise ConfigError(f"the recorder of rig '{rig_id}' does not hear {', '.join(deaf)} (no status of it "
                              f"in the last {HEARD_WITHIN_S:g} s): a trial would record nothing of it; "
                              f"`rig status --rig {rig_id}` lists what is live")
        time.sleep(0.25)


def recorder_call(session: zenoh.Session, rig_id: str, cmd: str, payload: dict | None = None,
                  timeout: float = 10.0) -> dict:
    replies = session.get(f"{key(rig_id, RECORDER_CONTROL)}?cmd={cmd}",
                          payload=json.dumps(payload or {}).encode(), timeout=timeout)
    for r in replies:
        if r.ok is not None:
            return json.loads(r.ok.payload.to_bytes())
    raise ConfigError(f"the recorder of rig {rig_id!r} did not answer {cmd!r}")


def _event(kind: m.EventKind, seq: int, text: str, extra: dict | str, t: int) -> tuple[int, bytes]:
    """A trial event of the runner's; ``extra``: its JSON (a dict, or text already encoded)."""
    msg = m.TrialEvent(header=m.header(t, seq, "trial"), kind=int(kind), text=text,
                       json=extra if isinstance(extra, str) else json.dumps(extra))
    return t, msg.SerializeToString()


def configure_attached(session: zenoh.Session, rig_id: str, names: list[str], cfg) -> None:
    """Set the running services' configs from the trial's (the target's waveform, the controller,
    the recorder's compression): first asked of every service (nothing changes if any refuses),
    then applied. A difference a service cannot take (the bench's plant, the servo's loop) is a
    ConfigError naming it: the log's metadata is then always what ran."""
    from rig.core.config import as_dict

    wanted = as_dict(cfg)
    for apply in (False, True):
        refused, unready = [], []
        for name in names:
            answer = service_call(session, rig_id, f"{name}/config", {"config": wanted, "apply": apply})
            if not answer.get("ok"):
                (unready if answer.get("unready") else refused).append(answer.get("error", f"{name}: no answer"))
        if unready:
            raise ConfigError(f"rig '{rig_id}' cannot run a trial now: " + "; ".join(unready))
        if refused:
            raise ConfigError("the running rig cannot run this trial: " + "; ".join(refused)
                              + " (run it ad hoc, without --attach, or restart the rig with that config)")


def service_call(session: zenoh.Session, rig_id: str, name: str, payload: dict, timeout: float = 10.0) -> dict:
    """Ask queryable ``rig/<id>/<name>``; its JSON answer, or {"ok": False, ...} when none comes."""
    replies = session.get(key(rig_id, name), payload=json.dumps(payload, default=str).encode(), timeout=timeout)
    for r in replies:
        if r.ok is not None:
            try:
                return json.loads(r.ok.payload.to_bytes())
            except ValueError:
                return {"ok": False, "error": f"{name}: an answer that is not JSON"}
    return {"ok": False, "error": f"{name}: no answer within {timeout:g} s"}


def ad_hoc_rig(cfg, own_ports: bool = True):
    """The config of an ad-hoc trial's own rig: its own rig id, free loopback ports (unless its
    Zenoh config is a file's: ``own_ports`` False) and CAN bus (two trials, or a trial and
    `rig up`, side by side on one machine never meet), and the trial mode (on the bench's clock:
    the world holds at t = 0 until TRIAL_START, stops at the end)."""
    import os
    import secrets

    from rig.hosts.session import BASE_PORT, free_port_plan, plan_is_free

    s = cfg.services
    base = s.base_port
    if own_ports and base == BASE_PORT:
        base = free_port_plan()
    elif own_ports and not plan_is_free(base):
        raise ConfigError(f"services.base_port = {base}: the ports of that plan are in use (another rig on this "
                          f"machine; `rig status --set services.base_port={base}` shows it); leave base_port unset "
                          "for free ports")
    rig_id = cfg.rig_id if cfg.rig_id != "sim" else f"trial-{os.getpid()}-{secrets.token_hex(2)}"
    return dataclasses.replace(cfg, rig_id=rig_id, services=dataclasses.replace(
        s, base_port=base, can_channel=f"{s.can_channel}-{rig_id}", mode="trial"))


def run_distributed(prep: PreparedTrial, out: Path, attach: bool = False, zenoh_config: str | None = None,
                    log_dir: Path | None = None, progress: Callable[[float, float], None] | None = None,
                    during: Callable[[float, object], None] | None = None,
                    on_rig: Callable[[str, int], None] | None = None) -> DistributedResult:
    """Run ``prep`` across the services: start them (their own rig, unless ``attach``) or use
    running ones, record, run the trial's duration on the rig's clock, and say how it ended.

    A service that loses its liveliness token or gives up ends the trial: the rig goes safe on its
    own rules, the log gets a TRIAL_STOP with the verdict ``aborted`` and the reason, and the
    result says so (``rig trial`` exits 3). ``during(t, supervisor)`` is called every 0.1 s (tests
    use it to inject service faults). ``on_rig(rig_id, base_port)`` is called once the services of
    a trial's own loopback rig are live (what an operator needs to reach it: ``rig estop``)."""
    from rig.hosts.supervisor import Supervisor

    cfg = prep.cfg
    check_names(cfg.services)
    # Its own services (not attached): its own rig, on the loopback default or through the
    # deployment's Zenoh config (a router: the ports are the config's).
    run_cfg = cfg if attach else ad_hoc_rig(cfg, own_ports=zenoh_config is None)
    rig_id = run_cfg.rig_id
    exact = run_cfg.services.exact and run_cfg.services.mode == "trial"
    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    names = services_for(run_cfg)
    plan = ServiceFaultPlan(cfg.faults, names)
    if plan and attach:
        raise ConfigError("--fault kill/restart/stop/partition act on the processes this trial starts: drop --attach")
    hosts = None
    if plan.partitions:
        from rig.hosts.netns import TwoHosts, why_not

        if zenoh_config is not None:
            raise ConfigError("--fault partition makes the two hosts' Zenoh configs itself: drop --zenoh-config")
        cannot = why_not()
        if cannot:
            raise ConfigError(f"--fault partition: {cannot}")
        # the CAN bus stays on host A's loopback (all its members are there)
        run_cfg = dataclasses.replace(run_cfg, services=dataclasses.replace(run_cfg.services, can_zenoh="loopback"))
        hosts = TwoHosts(names, run_cfg.services.base_port)
    injected: list[str] = []
    sup = None
    recording = False
    tmp = tempfile.TemporaryDirectory(prefix="rig-trial-")
    t_wall = time.perf_counter()
    session = None
    clock = None
    pub = None
    watch: TrialWatch | None = None
    deviations: list[str] = []      # the services' faults of LISTED_IN_VERDICT (a late start), from Zenoh's thread
    summary: dict = {}
    origin = 0
    run_wall = 0.0
    try:
        if hosts is not None:
            hosts.up()
            zenoh_config = str(hosts.configs(Path(tmp.name) / "zenoh"))
        if not attach:
            config = Path(tmp.name) / "rig.toml"
            config.write_text(to_toml(run_cfg))
            sup = Supervisor(names, config, rig_id, zenoh_config, out.parent, log_dir, echo=False,
                             prefix=hosts.prefix if hosts is not None else None)
            sup.start()
        session = open_session(client_config(zenoh_config, run_cfg.services.base_port))
        clock = follower_clock(run_cfg)
        # The trial's times are the rig's clock (the virtual bench's follows its ticks).
        transport = ZenohTransport(session, rig_id)
        clock.attach(transport, None, None)
        # Services started here are waited for as long as their processes run (a loaded machine
        # starts six interpreters slowly); running ones we attach to answer within seconds.
        wait_live(session, rig_id, names, timeout=600.0 if sup is not None else ATTACH_WAIT_S, sup=sup,
                  hint="" if sup is not None else f" (attaching to rig '{rig_id}': is it up? `rig up` starts it, "
                                                  f"`rig status --rig {rig_id}` lists what is live)")
        if on_rig is not None and not attach and zenoh_config is None:
            on_rig(rig_id, run_cfg.services.base_port)
        lost: list[str] = []
        transport.watch(lambda service, alive: None if alive else lost.append(service))
        fatal: list = []
        transport.subscribe(FAULTS.name, lambda _k, data: _on_fault(data, fatal, deviations))
        reports: dict[str, list[dict]] = {}
        transport.subscribe(STATUS.name, lambda _k, data: _on_status(data, reports))
        if not exact:       # in exact lockstep the bench's time begins at TRIAL_START
            wait_clock(clock, rig_id, timeout=120.0)
        if attach:
            wait_heard(session, rig_id, names, ATTACH_WAIT_S)
            configure_attached(session, rig_id, names, cfg)
        meta = trial_metadata(prep)
        meta["trial"]["mode"] = "distributed"
        meta["distributed"] = {"rig_id": rig_id, "base_port": str(run_cfg.services.base_port),
                               "lockstep": run_cfg.services.lockstep if run_cfg.services.clock == "bench" else "off",
                               "clock": run_cfg.services.clock, "services": json.dumps(names)}
        started = recorder_call(session, rig_id, "start", {"file": out.name, "metadata": meta})
        if not started.get("ok"):
            raise ConfigError(f"recorder refused to start: {started}")
        recording = True
        if attach:   # the recorder writes into its own folder; read it from there (same machine or share)
            out = Path(started["file"])
        pub = session.declare_publisher(key(rig_id, EVENTS), congestion_control=zenoh.CongestionControl.BLOCK)
        if not exact:
            time.sleep(0.5)   # let every loop run before the target moves
        # In exact lockstep the world waits at t = 0 for this event (the bench's run gate). A
        # standing rig in exact lockstep does not wait: its target computes each setpoint its lead
        # ahead of the bench, so the start is stamped that far ahead and a second more, for the
        # event to reach it first (the waveform then starts exactly at the stamp, as ad hoc).
        if exact:
            origin = 0
        elif run_cfg.services.exact:
            origin = clock.now() + ATTACHED_START_AHEAD_NS + run_cfg.services.target_lead_ns
        else:
            origin = clock.now()
        _, data = _event(m.EventKind.TRIAL_START, 0, "trial start", {"controller": cfg.controller.kind,
                                                                    "seed": cfg.seed}, origin)
        pub.put(data)
        seq = 1
        t_run = time.perf_counter()
        # The recorder is restarted by its supervisor (this trial's, or a standing rig's `rig up`):
        # its loss is ridden through, the trial's log then in segments (exit 4).
        watch = TrialWatch(names, origin, int(cfg.duration_s * 1e9), restartable=frozenset({"recorder"}),
                           hold_limit_ns=round(run_cfg.services.hold_limit_s * 1e9))
        next_report = time.monotonic()
        while True:
            t_now = clock.now()
            for service in lost:
                watch.lost(service, t_now)
            lost.clear()
            while fatal:
                watch.fatal(*fatal.pop(0), t_now)
            for action in plan.due(((t_now or origin) - origin) * 1e-9, time.monotonic()):
                seq = _do_fault(action, sup, hosts, pub, seq, t_now or origin, origin, injected)
            watch.during = tuple(plan.active.values())
            if sup is not None:
                watch.failed(sup.poll(), t_now)
            watch.held(t_now, time.monotonic_ns(), lambda: bench_waits_for(reports.get("bench", [])))
            state = watch.state(t_now)
            if state != "running":
                break
            time.sleep(0.05)
            elapsed = ((clock.now() or origin) - origin) * 1e-9
            if during is not None:
                during(elapsed, sup)
            if progress is not None and time.monotonic() >= next_report:
                progress(min(max(elapsed, 0.0), cfg.duration_s), cfg.duration_s)
                next_report += 1.0
        run_wall = time.perf_counter() - t_run
        verdict = "completed" if watch.reason is None else "aborted"
        t_stop = min(clock.now() or watch.stop_ns, watch.stop_ns)
        recorder_gone = sup is not None and not sup.running("recorder")
        if watch.rode and not recorder_gone:
            # A restarted recorder still starting, or not yet reached again by this session (a peer
            # that went away is reconnected to after a while): it must hear the stop event and
            # finish the trial's last segment. A query answered proves the link.
            recorder_gone = not _reach_recorder(session, rig_id, sup, 600.0 if sup is not None else ATTACH_WAIT_S)
            if recorder_gone and sup is None:
                watch.rode.append(f"the recorder of rig '{rig_id}' did not come back within {ATTACH_WAIT_S:g} s: "
                                  "its file stays as it left it")
        for action in plan.finish():
            seq = _do_fault(action, sup, hosts, pub, seq, t_stop, origin, injected)
        _, data = _event(m.EventKind.TRIAL_STOP, seq, "trial stop" if verdict == "completed" else "trial aborted",
                         {"verdict": verdict, "reason": watch.reason or "",
                          # again here: a FAULT_START sent to a recorder that was then killed is lost
                          "injected": list(injected), "rode_through": list(watch.rode),
                          "deviations": list(deviations)}, t_stop)
        pub.put(data)
        if sup is not None:
            # Producers first: on SIGTERM they flush their partial blocks, which the recorder still
            # records; then the file is finished.
            sup.stop(only=[n for n in names if n != "recorder"])
        else:
            time.sleep(0.3)   # in-flight frames (one frame delay) and blocks land before the file closes
        summary = {}        # killed for good: its file stays as it left it (the tools salvage it)
        if not recorder_gone:
            try:
                summary = recorder_call(session, rig_id, "stop")
            except ConfigError as exc:      # (gone since): the trial's verdict stands, its log is not whole
                watch.rode.append(f"{exc}: its file stays as it left it")
        recording = False
    finally:
        if hosts is not None:
            hosts.mend()                       # never leave the hosts apart
        if sup is not None:
            for action in plan.finish():       # never leave a process stopped
                if action.what == "cont":
                    sup.kill(action.service, signal.SIGCONT, restart=True)
        if session is not None:
            if recording:  # interrupted: stop the target and finish the file anyway, best effort
                try:
                    session.put(key(rig_id, EVENTS), _event(
                        m.EventKind.TRIAL_STOP, 1, "trial aborted", {"verdict": "aborted", "reason": "interrupted"},
                        (clock and clock.now()) or 0)[1])
                    recorder_call(session, rig_id, "stop", timeout=3.0)
                except Exception:  # noqa: BLE001 - already failing; the original error is what counts
                    pass
            session.close()
        if sup is not None:
            sup.stop()
        if hosts is not None:
            hosts.down()
        tmp.cleanup()
    wall = time.perf_counter() - t_wall
    reason = watch.reason if watch is not None else "interrupted"
    verdict = "completed" if reason is None else "aborted"
    log = read_messages(out, {"bench/truth"})
    if not log.messages.get("bench/truth"):
        if verdict == "aborted":
            return DistributedResult(None, out, summary, wall, None, origin, verdict, reason or "", rig_id,
                                     injected=injected, log_warning=log.warning, on_disk=log.on_disk)
        raise ConfigError(f"{out}: the recorder's log has no bench/truth (is the bench service running, and "
                          f"is this the recorder's file?)")
    truth = concat_blocks(log.messages["bench/truth"])
    # Times from the target's t = 0, as in the in-process trial.
    shifted = Signals(truth.t - origin * 1e-9, truth.values)
    keep = (shifted.t >= 0) & (shifted.t < cfg.duration_s)   # not the return to zero after TRIAL_STOP
    shifted = Signals(shifted.t[keep], {k: v[keep] for k, v in shifted.values.items()})
    freqs = prep.waveform.frequencies()
    metrics = trial_metrics(shifted, freqs[0] if len(freqs) == 1 else None, cfg.settle_s) if len(shifted.t) else None
    sim_s = float(shifted.t[-1]) if len(shifted.t) else 0.0
    return DistributedResult(metrics, out, summary, wall, shifted, origin, verdict, reason or "", rig_id, sim_s,
                             run_wall, list(watch.rode) if watch is not None else [], injected, log.warning,
                             log.on_disk, list(deviations))


def distributed_defaults(cfg, quiet: bool = False):
    """Defaults for a rig across processes, where the in-process defaults were left unchanged:
    the velocity loop closes at 1 kHz (across processes, over CAN), and the controller takes the
    frame delay from the frames' exposure stamps (delivery across processes jitters)."""
    notes = []
    if cfg.servo.rate_hz == 5000.0:
        cfg = dataclasses.replace(cfg, servo=dataclasses.replace(cfg.servo, rate_hz=1000.0))
        notes.append("servo.rate_hz = 1000")
    if cfg.controller.delay_source == "model":
        cfg = dataclasses.replace(cfg, controller=dataclasses.replace(cfg.controller, delay_source="stamp"))
        notes.append("controller.delay_source = stamp")
    if notes and not quiet:
        print(f"rig: note: distributed run: {', '.join(notes)} (set them to override)", file=sys.stderr)
    return cfg
