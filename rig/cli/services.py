"""CLI commands for the distributed rig.

    rig serve NAME    run one service (what a systemd unit starts)
    rig up            start every service of a rig locally, supervised; Ctrl-C stops them all
    rig status        list the live services of a rig with rate, jitter and latency
    rig estop         latch (or --reset) the servo's emergency stop
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from rig.cli.common import Bar, check_live_options, check_rig_id, check_timeout, parse_speed
from rig.core.config import ConfigError, load_config, parse_set
from rig.nodes.graph import NAMES as SERVICE_NAMES


def _cfg(args):
    """The config of a command on a rig, its --rig (every such command has one) checked first, in
    one line: a wildcard or a path would reach other rigs' keys (their servo, its e-stop)."""
    if getattr(args, "rig", None) is not None:
        check_rig_id(args.rig)
    return load_config(args.config, parse_set(args.set or []))


def _rig_cfg(args, quiet: bool):
    """The config of a rig's services: the distributed defaults (a 1 kHz velocity loop closed
    over CAN, frame delay from the exposure stamps) where the in-process ones were left; the
    driver names checked against the registries."""
    from drivers import check_names
    from rig.hosts.distributed import distributed_defaults

    cfg = distributed_defaults(_cfg(args), quiet=quiet)
    check_names(cfg.services)
    return cfg


def cmd_serve(args: argparse.Namespace) -> int:
    from rig.hosts.affinity import format_cpus, pin
    from rig.hosts.sdnotify import Notifier
    from rig.hosts.session import open_session, service_config
    from services import ServiceContext, build_host

    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format=f"%(asctime)s {args.name} %(levelname)s %(message)s")
    cfg = _rig_cfg(args, quiet=True)
    rig_id = args.rig or cfg.rig_id
    # Before the session opens: its threads inherit the CPUs (the lockstep's pair on one CPU).
    cpus = pin(cfg.services, args.name)
    if cpus is not None:
        logging.getLogger("rig").info("%s on CPU %s (services.loop_cpus = %s)", args.name, format_cpus(cpus),
                                      cfg.services.loop_cpus)
    session = open_session(service_config(args.name, args.zenoh_config, cfg.services.base_port))
    try:
        ctx = ServiceContext(args.name, cfg, rig_id, session, args.zenoh_config, Notifier(),
                             Path(args.out_dir) if args.out_dir else None)
        host = build_host(ctx)
        host.install_signal_handlers()
        logging.getLogger("rig").info("%s of rig %s running", args.name, rig_id)
        host.run(args.duration)
    finally:
        try:
            session.close()
        except Exception as exc:  # noqa: BLE001 - a slow peer must not turn a clean stop into a failure
            logging.getLogger("rig").warning("%s: Zenoh session close: %s", args.name, exc)
    return 0


def cmd_up(args: argparse.Namespace) -> int:
    import os

    from rig.hosts.supervisor import Supervisor

    cfg = _rig_cfg(args, quiet=False)
    rig_id = args.rig or cfg.rig_id
    pidfile = _pidfile(args, rig_id)
    _refuse_a_second_rig(pidfile, rig_id, cfg.services.base_port, args.zenoh_config)
    config = _materialise(cfg, args)
    names = _services_for(cfg, args.services)
    sup = Supervisor(names, config, rig_id, args.zenoh_config, Path(args.out_dir) if args.out_dir else None,
                     Path(args.log_dir) if args.log_dir else None)
    import signal

    def terminate(signum, frame):  # noqa: ARG001 - SIGTERM stops the rig like Ctrl-C
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, terminate)
    if args.live:
        check_live_options(args)
    try:
        pidfile.parent.mkdir(parents=True, exist_ok=True)
        pidfile.write_text(f"{os.getpid()}\n")
    except OSError as exc:
        raise ConfigError(f"cannot write {pidfile}: {exc.strerror}") from None
    sup.start()
    viewer = _start_live(args, config, rig_id) if args.live else None
    print(f"rig up: rig {rig_id!r} with {', '.join(names)}" + (" and the live view" if viewer else "")
          + f"; Ctrl-C (or `rig down --rig {rig_id}`) stops all", file=sys.stderr)
    try:
        while True:
            failed = sup.poll()
            if failed:
                print(f"rig up: {', '.join(failed)} keep failing; stopping the rig", file=sys.stderr)
                return 1
            time.sleep(0.2)
    except KeyboardInterrupt:
        print("rig up: stopping", file=sys.stderr)
        return 0
    finally:
        if viewer is not None:
            _stop_live(viewer)
        codes = sup.stop()
        if _pid_in(pidfile) == os.getpid():      # (never another rig's)
            pidfile.unlink(missing_ok=True)
        bad = {k: v for k, v in codes.items() if v not in (0, -15)}
        if bad:
            print(f"rig up: exit codes {bad}", file=sys.stderr)


def _start_live(args, config: Path, rig_id: str):
    """`rig live` beside the services (its own process: a Zenoh client like any tool)."""
    import subprocess

    cmd = [sys.executable, "-m", "rig.cli", "live", "--config", str(config), "--rig", rig_id,
           "--live-host", args.live_host, "--live-port", str(args.live_port), "--live-crop", str(args.live_crop)]
    if args.zenoh_config:
        cmd += ["--zenoh-config", args.zenoh_config]
    return subprocess.Popen(cmd)


def _stop_live(proc) -> None:
    import subprocess

    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _services_for(cfg, only: str | None) -> list[str]:
    from rig.nodes.graph import services_for

    wanted = None
    if only:
        wanted = [s.strip() for s in only.split(",") if s.strip()]
        bad = [s for s in wanted if s not in SERVICE_NAMES]
        if bad:
            raise ConfigError(f"unknown service {bad[0]!r} (valid: {', '.join(SERVICE_NAMES)})")
    return services_for(cfg, wanted)


def _materialise(cfg, args) -> Path:
    """The services read one TOML file: write the resolved config where they can read it."""
    from rig.core.config import to_toml

    d = Path(args.log_dir or ".rig")
    d.mkdir(parents=True, exist_ok=True)
    path = (d / f"{args.rig or cfg.rig_id}.toml").resolve()
    path.write_text(to_toml(cfg))
    return path


def cmd_status(args: argparse.Namespace) -> int:
    import zenoh

    from rig.core import messages as m
    from rig.core.topics import STATUS, key, liveliness_key, service_of_token
    from rig.hosts.session import access_of, client_config, open_session

    check_timeout(args.timeout)
    cfg = _cfg(args)
    rig_id = args.rig or cfg.rig_id
    conf = client_config(args.zenoh_config, cfg.services.base_port)
    if not args.json:
        print(f"access: {access_of(conf)}")
    session = open_session(conf)
    try:
        sub = session.declare_subscriber(key(rig_id, STATUS), zenoh.handlers.FifoChannel(256))
        live = sorted(service_of_token(str(r.ok.key_expr)) for r in
                      session.liveliness().get(liveliness_key(rig_id), timeout=args.timeout) if r.ok)
        latest: dict[str, m.ServiceStatus] = {}
        deadline = time.monotonic() + args.timeout
        while time.monotonic() < deadline and len(latest) < len(live):
            s = sub.try_recv()
            if s is None:
                time.sleep(0.02)
                continue
            try:
                st = m.decode(m.ServiceStatus, s.payload.to_bytes())
            except m.DecodeError:
                continue
            latest[st.service] = st
    finally:
        session.close()
    if args.json:
        print(json.dumps({name: {"live": True, **({k: getattr(latest[name], k) for k in
                          ("rate_hz", "jitter_p50_us", "jitter_p99_us", "latency_p50_us", "latency_p99_us",
                           "on_time", "received", "sent", "undecodable", "rejected", "uptime_s", "state")}
                          if name in latest else {}),
                          **({"details": json.loads(latest[name].json or "{}")} if name in latest else {})}
                          for name in live}, indent=2))
        return 0 if live else 1
    if not live:
        print(f"rig {rig_id!r}: no live services")
        return 1
    print(f"rig {rig_id!r}: {len(live)} live service(s)")
    print(f"  {'service':10} {'rate Hz':>8} {'jitter p50/p99 us':>18} {'latency p50/p99 us':>19} {'on-time':>8} "
          f"{'rx':>8} {'tx':>8} {'bad':>5} {'up s':>7}")
    for name in live:
        st = latest.get(name)
        if st is None:
            print(f"  {name:10} (live, no status yet)")
            continue
        print(f"  {name:10} {st.rate_hz:8.0f} {st.jitter_p50_us:8.1f}/{st.jitter_p99_us:<9.1f} "
              f"{st.latency_p50_us:9.1f}/{st.latency_p99_us:<9.1f} {100 * st.on_time:7.1f}% {st.received:8d} "
              f"{st.sent:8d} {st.undecodable + st.rejected:5d} {st.uptime_s:7.1f}")
    for line in _status_notes(latest):
        print("  " + line)
    return 0


# A rig's time standing still this long (wall seconds, the bench's last wake-up) is named in
# `rig status`: longer than this VM's stalls, far shorter than a trial's hold limit.
HELD_NOTE_S = 3.0


def _status_notes(latest: dict) -> list[str]:
    """What an operator looks for beyond the figures: the e-stop, a rig whose time stands still,
    a trial being recorded, the lockstep's waits, faults and lost peers."""
    from rig.hosts.distributed import GATE_WORDS

    notes = []
    for name, st in sorted(latest.items()):
        try:
            extra = json.loads(st.json or "{}")
        except ValueError:
            continue
        held, by = extra.get("time_held_s") or 0.0, extra.get("held_by")
        if held >= HELD_NOTE_S and by != "run":      # (a trial's world before its start or after its end)
            notes.append(f"{name}: the rig's time has STOOD STILL for {held:.1f} s"
                         + (f": it waits for {GATE_WORDS.get(by, by)}" if by else ""))
        if name == "servo":
            notes.append(f"servo: e-stop {'LATCHED' if extra.get('estopped') else 'released'}")
        if extra.get("recording"):
            notes.append(f"{name}: recording {extra['recording']} ({extra.get('written', 0)} messages)")
        waits = {k[:-len('_ms')]: v for k, v in extra.items()
                 if (k.endswith("_hold_ms") or k.endswith("_wait_ms")) and v}
        if waits:
            notes.append(f"{name}: lockstep waited " + ", ".join(f"{k} {v / 1e3:.1f} s" for k, v in sorted(waits.items())))
        faults = {k: v for k, v in (extra.get("faults") or {}).items() if v}
        if faults:
            notes.append(f"{name}: faults " + ", ".join(f"{k}={v}" for k, v in sorted(faults.items())))
        lost = extra.get("peers_lost") or {}
        if lost:
            notes.append(f"{name}: lost " + ", ".join(sorted(lost)))
    return notes


def cmd_estop(args: argparse.Namespace) -> int:
    """Latch (or release) the servo's e-stop and wait for the servo to confirm its state."""
    import zenoh

    from rig.core import messages as m
    from rig.core.topics import ESTOP, STATUS, key
    from rig.hosts.session import client_config, open_session

    check_timeout(args.timeout)
    cfg = _cfg(args)
    rig_id = args.rig or cfg.rig_id
    want = not args.reset
    session = open_session(client_config(args.zenoh_config, cfg.services.base_port))
    confirmed = False
    try:
        sub = session.declare_subscriber(key(rig_id, STATUS), zenoh.handlers.FifoChannel(256))
        pub = session.declare_publisher(key(rig_id, ESTOP), congestion_control=zenoh.CongestionControl.BLOCK,
                                        priority=zenoh.Priority.REAL_TIME)
        text = "stop" if want else "reset"
        deadline = time.monotonic() + args.timeout
        seq = 0
        next_put = 0.0
        while time.monotonic() < deadline and not confirmed:
            if time.monotonic() >= next_put:   # again until confirmed: the first may precede the links
                pub.put(m.TrialEvent(header=m.header(time.time_ns(), seq, "operator"), kind=int(m.EventKind.INFO),
                                     text=text).SerializeToString())
                seq += 1
                next_put = time.monotonic() + 0.1
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.01)
                continue
            try:
                st = m.decode(m.ServiceStatus, sample.payload.to_bytes())
                confirmed = st.service == "servo" and bool(json.loads(st.json or "{}").get("estopped")) == want
            except (m.DecodeError, ValueError):
                continue
    finally:
        session.close()
    what = "latched" if want else "released"
    if not confirmed:
        print(f"rig {rig_id!r}: e-stop NOT confirmed: no servo of this rig reported it {what} within "
              f"{args.timeout:g} s", file=sys.stderr)
        return 1
    print(f"rig {rig_id!r}: e-stop {what} (confirmed by the servo)")
    return 0


def cmd_down(args: argparse.Namespace) -> int:
    """Stop the rig that `rig up` runs on this machine (its pid file), as Ctrl-C would."""
    import os
    import signal

    check_timeout(args.timeout)
    cfg = _cfg(args)
    rig_id = args.rig or cfg.rig_id
    pidfile = _pidfile(args, rig_id)
    pid = _pid_in(pidfile)
    if pid is None:
        raise ConfigError(f"no `rig up` of rig {rig_id!r} known here ({pidfile} missing or unreadable); a rig "
                          "under systemd stops with `systemctl stop pts-rig.target`")
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        pidfile.unlink(missing_ok=True)
        raise ConfigError(f"rig {rig_id!r}: its `rig up` (pid {pid}) is not running any more") from None
    deadline = time.monotonic() + args.timeout
    while time.monotonic() < deadline:
        if not _running(pid):
            print(f"rig {rig_id!r}: stopped")
            return 0
        time.sleep(0.1)
    print(f"rig {rig_id!r}: `rig up` (pid {pid}) still running after {args.timeout:g} s", file=sys.stderr)
    return 1


def _running(pid: int) -> bool:
    """Whether process ``pid`` still runs (a zombie, exited but not yet reaped, does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _pidfile(args, rig_id: str) -> Path:
    return Path(getattr(args, "log_dir", None) or ".rig") / f"{rig_id}.pid"


def _pid_in(pidfile: Path) -> int | None:
    try:
        return int(pidfile.read_text().strip())
    except (OSError, ValueError):
        return None


def _refuse_a_second_rig(pidfile: Path, rig_id: str, base_port: int, zenoh_config: str | None) -> None:
    """One line, before anything starts: this rig is up here already, or (the default loopback
    mesh) another rig or program holds its ports. Its services would fail one by one otherwise."""
    from rig.core.config import PORT_PLAN_SPAN
    from rig.hosts.session import plan_is_free

    pid = _pid_in(pidfile)
    if pid is not None and _running(pid):
        raise ConfigError(f"rig {rig_id!r} is up here already (`rig up`, pid {pid}; `rig down --rig {rig_id}` "
                          "stops it)")
    if zenoh_config is None and not plan_is_free(base_port):
        last = base_port + PORT_PLAN_SPAN - 1
        raise ConfigError(f"the rig's loopback ports {base_port}..{last} are in use (another rig is up on them, or "
                          "another program): give this one --set services.base_port=PORT")


def _log_topics(path: str) -> list[str]:
    """The replayable topics of the log (no leading slash, no derived plot channels): from its
    summary, or (a damaged log without one) from the records it still holds."""
    from rig.core.topics import WIRE
    from rig.logs.mcap import DERIVED_PREFIX

    from rig.analysis.info import log_summary

    summary = log_summary(path)
    if summary is not None:
        names = {ch.topic.lstrip("/") for ch in summary.channels.values()}
    else:
        from rig.logs.salvage import ScanReport, log_records

        names = {rec[0] for kind, rec in log_records(path, ScanReport()) if kind == "message"}
    return sorted(t for t in names if t in WIRE and not t.startswith(DERIVED_PREFIX))


def _replay_topics(path: str, text: str) -> set[str]:
    """``--topics``: names as the log's channels (``/camera/boresight``, as `rig info` and Foxglove
    show them) or as keys (``camera/boresight``); one the log does not hold is a user mistake."""
    asked = [t for t in (t.strip().strip("/") for t in text.split(",")) if t]
    if not asked:
        raise ConfigError(f"--topics {text!r}: no topic named (e.g. --topics camera/boresight)")
    have = _log_topics(path)
    unknown = [t for t in asked if t not in have]
    if unknown:
        raise ConfigError(f"--topics: {', '.join(repr(t) for t in unknown)} not in {path} (its topics: "
                          f"{', '.join(have) or 'none'})")
    return set(asked)


def _any_service_live(session, rig_id: str, timeout: float = 1.0) -> bool:
    """Whether a service of the rig holds its liveliness token (as `rig status` lists them)."""
    from rig.core.topics import liveliness_key

    try:
        return any(r.ok for r in session.liveliness().get(liveliness_key(rig_id), timeout=timeout))
    except Exception:  # noqa: BLE001 - a warning only: never fail the replay for it
        return True


def cmd_replay(args: argparse.Namespace) -> int:
    from rig.hosts.replay import check_log, replay
    from rig.hosts.session import client_config, open_session

    check_log(args.file)     # before any session: a wrong file is a one-line error
    cfg = _cfg(args)
    rig_id = args.rig or cfg.rig_id
    speed = parse_speed(args.speed)
    topics = _replay_topics(args.file, args.topics) if args.topics is not None else None
    session = open_session(client_config(args.zenoh_config, cfg.services.base_port))
    try:
        time.sleep(0.5)   # let the links to the live services come up before the first put
        if not _any_service_live(session, rig_id):
            print(f"rig: warning: no service of rig {rig_id!r} is live (`rig status`): nothing may receive the "
                  "replay", file=sys.stderr)
        bar = None if args.quiet else Bar(0, "msg", "replayed")
        show = None if bar is None else (lambda n, total: bar.to(n, total=total))
        try:
            res = replay(args.file, session, rig_id, speed, topics, show)
        finally:
            if bar is not None:
                bar.close()
        time.sleep(0.2)
    finally:
        session.close()
    if res.warning:
        print(f"rig: warning: {res.warning}", file=sys.stderr)
    print(f"replayed {res.messages} messages ({res.log_span_s:.1f} s of log) in {res.wall_s:.1f} s on rig {rig_id!r}"
          + (f"; {res.skipped} skipped" if res.skipped else ""))
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="rig TOML config (defaults < file < RIG_* env < --set)")
    p.add_argument("--rig", metavar="ID", help="rig id (default: the config's rig_id, 'sim')")
    p.add_argument("--zenoh-config", metavar="FILE|DIR",
                   help="Zenoh JSON5 config, or a folder of one per user (DIR/<service>.json5, DIR/operator.json5 "
                        "for the tools; deploy/zenoh/make-service-configs.sh writes them) (default: peer mode on "
                        "loopback, explicit endpoints, no multicast)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="config override, dotted key; repeatable")


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="run one service of a rig (what a systemd unit starts)",
                       description="Run one service as a process: Zenoh session, liveliness token, its node on the "
                                   "wall clock, READY/watchdog to systemd, clean stop on SIGTERM.")
    p.add_argument("name", choices=SERVICE_NAMES, help="the service")
    _common(p)
    p.add_argument("--out-dir", metavar="DIR", help="recorder: where trial MCAPs go (default services.recorder_dir)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: run until SIGTERM)")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("up", help="start all services of a rig locally (virtual hardware), supervised",
                       description="Start every service of the rig as its own process on this machine, restart "
                                   "those that die (a few times), stop all cleanly on Ctrl-C.")
    _common(p)
    p.add_argument("--services", metavar="LIST", help="only these services, comma-separated")
    p.add_argument("--out-dir", metavar="DIR", help="recorder output folder")
    p.add_argument("--log-dir", metavar="DIR", help="write each service's log to DIR/NAME.log (default: terminal)")
    p.add_argument("--live", action="store_true", help="also serve the rig to Foxglove over WebSocket (`rig live`)")
    from rig.cli.common import add_live_options

    add_live_options(p, "with --live: ")
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("status", help="list the live services of a rig with rate, jitter and latency")
    _common(p)
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="how long to listen (default 2)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("replay", help="republish a trial's log over Zenoh on its original keys",
                       description="Put every message of FILE.mcap, with its original bytes, on its original key "
                                   "rig/<rig-id>/<topic>, in log-time order, at 1x, Nx or as fast as possible.")
    p.add_argument("file", metavar="FILE.mcap")
    _common(p)
    p.add_argument("--speed", default="1", metavar="N|max", help="1 = real time (default), 10 = ten times, max (or 0) = as fast as it goes")
    p.add_argument("--topics", metavar="LIST",
                   help="only these topics (comma-separated, e.g. camera/boresight or /camera/boresight, as "
                        "`rig info` names them); a topic the log does not hold is an error")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("estop", help="latch the servo's emergency stop (or --reset it), confirmed by the servo",
                       description="Latch the servo's e-stop (zero drive until released) and wait for the servo to "
                                   "report it latched; exit 1 and 'e-stop NOT confirmed' when it does not within "
                                   "--timeout. --reset releases it deliberately (the servo needs a fresh command "
                                   "before anything moves).")
    _common(p)
    p.add_argument("--reset", action="store_true", help="release the latched e-stop")
    p.add_argument("--timeout", type=float, default=1.0, metavar="S", help="how long to wait for the servo (default 1)")
    p.set_defaults(func=cmd_estop)

    p = sub.add_parser("down", help="stop the rig that `rig up` runs on this machine",
                       description="Send SIGTERM to the `rig up` of the rig (its pid file in .rig/ or --log-dir) and "
                                   "wait for it to stop its services.")
    _common(p)
    p.add_argument("--log-dir", metavar="DIR", help="where `rig up --log-dir` put its pid file (default .rig)")
    p.add_argument("--timeout", type=float, default=30.0, metavar="S", help="how long to wait (default 30)")
    p.set_defaults(func=cmd_down)
