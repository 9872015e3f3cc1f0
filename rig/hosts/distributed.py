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
from rig.core.topics import (
    CLOCK,
    EVENTS,
    RECORDER_CONTROL,
    key,
    liveliness_key,
    service_of_token,
)
from rig.hosts.clock import follower_clock
from rig.hosts.host import ZenohTransport
from rig.hosts.session import client_config, open_session
from rig.logs.mcap import read_messages
from rig.nodes.graph import services_for
from rig.runners.trial import PreparedTrial, trial_metadata
from rig.signals.metrics import Signals, TrialMetrics, concat_blocks, trial_metrics


@dataclass
class DistributedResult:
    metrics: TrialMetrics
    out: Path
    recorder: dict
    wall_s: float
    truth: Signals
    origin_ns: int


def wait_live(session: zenoh.Session, rig_id: str, names: list[str], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    missing = set(names)
    while time.monotonic() < deadline:
        live = {service_of_token(str(r.ok.key_expr)) for r in
                session.liveliness().get(liveliness_key(rig_id), timeout=1.0) if r.ok}
        missing = set(names) - live
        if not missing:
            return
        time.sleep(0.2)
    raise ConfigError(f"services not live after {timeout:g} s: {', '.join(sorted(missing))}")


def wait_clock(clock, rig_id: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while clock.now() is None:
        if time.monotonic() > deadline:
            raise ConfigError(f"no bench clock on {key(rig_id, CLOCK)} after {timeout:g} s (services.clock = "
                              "'bench' needs the bench service; on real hardware set services.clock = 'wall')")
        time.sleep(0.05)


def recorder_call(session: zenoh.Session, rig_id: str, cmd: str, payload: dict | None = None,
                  timeout: float = 10.0) -> dict:
    replies = session.get(f"{key(rig_id, RECORDER_CONTROL)}?cmd={cmd}",
                          payload=json.dumps(payload or {}).encode(), timeout=timeout)
    for r in replies:
        if r.ok is not None:
            return json.loads(r.ok.payload.to_bytes())
    raise ConfigError(f"the recorder of rig {rig_id!r} did not answer {cmd!r}")


def _event(kind: m.EventKind, seq: int, text: str, extra: dict, t: int) -> tuple[int, bytes]:
    msg = m.TrialEvent(header=m.header(t, seq, "trial"), kind=int(kind), text=text, json=json.dumps(extra))
    return t, msg.SerializeToString()


def run_distributed(prep: PreparedTrial, out: Path, attach: bool = False, zenoh_config: str | None = None,
                    log_dir: Path | None = None, progress: Callable[[float, float], None] | None = None,
                    during: Callable[[float, object], None] | None = None) -> DistributedResult:
    """Run ``prep`` across the services; ``during(t, supervisor)`` is called every 0.1 s (tests use it
    to kill a service mid-trial)."""
    from rig.hosts.supervisor import Supervisor

    cfg = prep.cfg
    check_names(cfg.services)
    rig_id = cfg.rig_id
    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    names = services_for(cfg)
    sup = None
    recording = False
    tmp = tempfile.TemporaryDirectory(prefix="rig-trial-")
    t_wall = time.perf_counter()
    session = None
    clock = None
    try:
        if not attach:
            config = Path(tmp.name) / "rig.toml"
            config.write_text(to_toml(cfg))
            sup = Supervisor(names, config, rig_id, zenoh_config, out.parent, log_dir, echo=False)
            sup.start()
        session = open_session(client_config(zenoh_config, cfg.services.base_port))
        clock = follower_clock(cfg)
        # The trial's times are the rig's clock (the virtual bench's follows its ticks).
        clock.attach(ZenohTransport(session, rig_id), None, None)
        wait_live(session, rig_id, names, timeout=30.0)
        wait_clock(clock, rig_id, timeout=10.0)
        meta = trial_metadata(prep)
        meta["trial"]["mode"] = "distributed"
        started = recorder_call(session, rig_id, "start", {"file": out.name, "metadata": meta})
        if not started.get("ok"):
            raise ConfigError(f"recorder refused to start: {started}")
        recording = True
        if attach:   # the recorder writes into its own folder; read it from there (same machine or share)
            out = Path(started["file"])
        time.sleep(0.5)   # let every loop run before the target moves
        pub = session.declare_publisher(key(rig_id, EVENTS), congestion_control=zenoh.CongestionControl.BLOCK)
        origin, data = _event(m.EventKind.TRIAL_START, 0, "trial start", {"controller": cfg.controller.kind,
                                                                         "seed": cfg.seed}, clock.now())
        pub.put(data)
        end = origin + int(cfg.duration_s * 1e9)
        next_report = time.monotonic()
        last_t, last_moved = origin, time.monotonic()
        while (t_now := clock.now()) < end:
            time.sleep(0.1)
            if t_now > last_t:
                last_t, last_moved = t_now, time.monotonic()
            elif time.monotonic() - last_moved > 10.0:
                raise ConfigError(f"the bench clock of rig {rig_id!r} stopped for 10 s (is the bench service up?)")
            elapsed = (clock.now() - origin) * 1e-9
            if during is not None:
                during(elapsed, sup)
            if progress is not None and time.monotonic() >= next_report:
                progress(min(elapsed, cfg.duration_s), cfg.duration_s)
                next_report += 1.0
            if sup is not None:
                failed = sup.poll()
                if failed and during is None:
                    raise ConfigError(f"service(s) failed during the trial: {', '.join(failed)}")
        _, data = _event(m.EventKind.TRIAL_STOP, 1, "trial stop", {}, clock.now())
        pub.put(data)
        time.sleep(0.3)   # in-flight frames (one frame delay) and blocks land before the file closes
        summary = recorder_call(session, rig_id, "stop")
        recording = False
    finally:
        if session is not None:
            if recording:  # interrupted: stop the target and finish the file anyway, best effort
                try:
                    session.put(key(rig_id, EVENTS),
                                _event(m.EventKind.TRIAL_STOP, 1, "trial aborted", {}, (clock and clock.now()) or time.time_ns())[1])
                    recorder_call(session, rig_id, "stop", timeout=3.0)
                except Exception:  # noqa: BLE001 - already failing; the original error is what counts
                    pass
            session.close()
        if sup is not None:
            sup.stop()
        tmp.cleanup()
    wall = time.perf_counter() - t_wall
    log = read_messages(out, {"bench/truth"})
    if not log.messages.get("bench/truth"):
        raise ConfigError(f"{out}: the recorder's log has no bench/truth (is the bench service running, and "
                          f"is this the recorder's file?)")
    truth = concat_blocks(log.messages["bench/truth"])
    # Times from the target's t = 0, as in the in-process trial.
    shifted = Signals(truth.t - origin * 1e-9, truth.values)
    keep = (shifted.t >= 0) & (shifted.t < cfg.duration_s)   # not the return to zero after TRIAL_STOP
    shifted = Signals(shifted.t[keep], {k: v[keep] for k, v in shifted.values.items()})
    freqs = prep.waveform.frequencies()
    metrics = trial_metrics(shifted, freqs[0] if len(freqs) == 1 else None, cfg.settle_s)
    return DistributedResult(metrics, out, summary, wall, shifted, origin)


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
