"""The ``rig`` command line.

    rig trial   run one virtual trial in-process (simulated time) and log it to MCAP
    rig design  print the resolved gains, the velocity-loop margins and the analytic ETF

A user mistake (bad option, bad config, unstable gains) prints one line ``rig: error: ...``
and exits with status 2, before any file is written. A trial ends with its verdict as the last
line; a trial aborted by a fault exits with status 3, a distributed trial that completed but
whose log is not whole (the recorder restarted, a damaged segment) with 4 (rig.runners.verdict).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from rig.cli.common import check_live_options, parse_speed, simulated_progress, writable_file
from rig.core.config import (
    CONTROLLERS,
    ConfigError,
    TrialConfig,
    load_config,
    merge,
    parse_set,
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, status 2, like every other user mistake
        self.exit(2, f"rig: error: {message}\n")


def _trial_overrides(args: argparse.Namespace) -> dict:
    cli: dict = {}

    def put(path: str, value) -> None:
        if value is None:
            return
        d = cli
        keys = path.split(".")
        for k in keys[:-1]:
            d = d.setdefault(k, {})
        d[keys[-1]] = value

    put("controller.kind", args.controller)
    put("controller.rate_hz", args.controller_rate)
    put("controller.tau_m_s", args.tau_m)
    put("controller.cp", args.cp)
    put("controller.ff_T_s", args.ff_T)
    put("bench.frame_delay_s", args.delay)
    put("bench.camera.backend", args.camera)
    put("duration_s", args.duration)
    put("seed", args.seed)
    put("log.frames", getattr(args, "frames", None))
    put("log.frame_decimation", getattr(args, "frame_decimation", None))
    put("log.frame_crop", getattr(args, "frame_crop", None))
    put("log.full_frame_s", getattr(args, "full_frame_s", None))
    put("rig_id", getattr(args, "rig", None))
    out = merge(cli, parse_set(args.set or []))
    if getattr(args, "fault", None):
        out["faults"] = list(args.fault)    # replaces the config file's faults
    return out


DEFAULT_AMPLITUDE = "1mrad"     # --amplitude's default, for every waveform that has an amplitude


def _waveform_params(args: argparse.Namespace, base: TrialConfig | None) -> dict | None:
    """Waveform section from --waveform and its options; params of a different waveform are dropped."""
    given = {k: v for k, v in (("amplitude", args.amplitude), ("freq", args.freq), ("freqs", args.freqs),
                                ("f0", args.f0), ("f1", args.f1), ("axes", args.axes)) if v is not None}
    for item in args.param or []:
        if "=" not in item:
            raise ConfigError(f"--param expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        given[k.strip()] = v.strip()
    if args.waveform is None and not given:
        return None
    name = args.waveform or (base.waveform.name if base else "sine")
    params: dict = {}
    if base is not None and base.waveform.name == name:
        params = dict(base.waveform.params)
    elif name == "sine":
        params = {"amplitude": DEFAULT_AMPLITUDE, "freq": "1"}
    elif name in ("manoeuvre", "maneuver"):
        params = {"amplitude": DEFAULT_AMPLITUDE}
    if name == "chirp" and "duration" not in given and "duration" not in params:
        given["duration"] = str(args.duration or (base.duration_s if base else 20.0))
    params.update(given)
    if name in ("chirp", "multisine") and not params.keys() & {"amplitude", "amplitudes"}:
        params["amplitude"] = DEFAULT_AMPLITUDE          # (--amplitude's default, as its help says)
    return {"name": name, "params": params}


def _load_trial_config(args: argparse.Namespace) -> TrialConfig:
    cli = _trial_overrides(args)
    base = load_config(args.config, cli)
    wf = _waveform_params(args, base)
    if wf is not None:
        cli["waveform"] = wf
        return load_config(args.config, cli)
    return base


def _fmt(x: float | None, scale: float = 1.0, spec: str = "9.3f") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return f"{'-':>9}"
    return format(x * scale, spec)


# Options that mean something only with another: (option, the one it needs).
_NEEDS = (("live_wait", "live"), ("live_speed", "live"), ("live_host", "live"), ("live_port", "live"),
          ("live_crop", "live"), ("attach", "distributed"), ("zenoh_config", "distributed"),
          ("log_dir", "distributed"), ("rig", "attach"))


def _check_needs(args: argparse.Namespace) -> None:
    """An option given without the one it needs would be ignored in silence: one line instead."""
    parser = args.trial_parser
    for dest, needs in _NEEDS:
        if getattr(args, dest) != parser.get_default(dest) and not getattr(args, needs):
            option, other = (f"--{d.replace('_', '-')}" for d in (dest, needs))
            raise ConfigError(f"{option} has no effect without {other}")


def cmd_trial(args: argparse.Namespace) -> int:
    from rig.core.faultplan import misplaced

    _check_needs(args)
    cfg = _load_trial_config(args)
    why = misplaced(cfg.faults, args.distributed)
    if why:
        raise ConfigError(f"--{why}" + ("" if args.distributed else ": add --distributed"))
    # Where the log goes is checked first: a folder it cannot write is one line at once, not
    # after the trial's design.
    out = None if args.no_log else writable_file(Path(args.out), args.force)
    from rig.runners.trial import prepare, run_trial

    if args.distributed:
        from rig.hosts.distributed import distributed_defaults

        cfg = distributed_defaults(cfg)
    prep = prepare(cfg)
    for w in prep.warnings:
        print(f"rig: warning: {w}", file=sys.stderr)
    if args.distributed and args.live:
        raise ConfigError("--live serves an in-process trial; for a distributed rig run `rig live` beside it")
    live = _live_view(args, cfg) if args.live else None
    show, bar = simulated_progress(cfg.duration_s) if not args.quiet and cfg.duration_s >= 5 else (None, None)
    if args.distributed:
        try:
            return _distributed_trial(args, prep, out, show)
        finally:
            if bar is not None:
                bar.close()
    from rig.logs.durable import RecordingError
    from rig.runners.verdict import EXIT_ABORTED, EXIT_DEVIATED

    # --force onto a log that is there: the new log is written beside it and replaces it once it
    # is written whole, so that a disk that fills, a Ctrl-C or a kill never leaves the old log
    # replaced by a part of the new one.
    target = out
    kept = ""
    if out is not None and out.exists():
        kept = f"; {out} (the log --force was to replace) is kept as it was"
        target = out.resolve()         # (a link to the log: the log it points to is replaced, the link kept)
        out = _part(target)
    try:
        res = run_trial(prep, out, show, live=live, writer="process")
    except RecordingError as exc:   # disk full, read-only, ulimit -f: stopped at once, the log sealed
        if exc.removed:             # nothing recorded: as if nothing ran (free the space, run it again)
            raise ConfigError(f"the trial stopped: {exc}{kept}") from None
        print(f"rig: error: the trial stopped: {exc}{kept}", file=sys.stderr)
        print(f"verdict: aborted: the log could not be written ({exc.why}); what it holds is complete up to there")
        return EXIT_ABORTED
    except KeyboardInterrupt:
        if kept:
            print(f"rig: this trial's log, up to the interrupt, is {out}{kept}", file=sys.stderr)
        raise
    finally:
        if bar is not None:
            bar.close()
        if live is not None:
            live.close()
    not_replaced = None
    if out != target:
        try:
            os.replace(out, target)
            out = target
        except OSError as exc:          # (a bind-mounted file, another user's in a sticky folder)
            not_replaced = f"{target} could not be replaced ({exc.strerror}): this trial's log is {out}"
    print(f"trial: {cfg.controller.kind}, {cfg.waveform.name}, {cfg.duration_s:g} s simulated in "
          f"{res.wall_s:.2f} s ({res.realtime_factor:.1f}x real time), {res.messages} messages"
          + (f" -> {out}" if out else ""))
    _print_metrics(res.metrics, cfg.settle_s)
    if res.faults:
        print("  faults: " + ", ".join(f"{k}={v}" for k, v in sorted(res.faults.items())))
    _print_effects(res.verdict.effects)
    if not_replaced and not res.verdict.aborted:
        print(f"rig: trial completed, but not as asked: {not_replaced}", file=sys.stderr)
        print(f"verdict: completed, not as asked: {not_replaced}")
        return EXIT_DEVIATED
    if not_replaced:
        print(f"rig: {not_replaced}", file=sys.stderr)
    print(res.verdict.line())
    return EXIT_ABORTED if res.verdict.aborted else 0


def _part(path: Path) -> Path:
    """Where a log that is to replace ``path`` is written until it is whole; a stale one from an
    interrupted run is replaced (the log it was meant to replace is still there)."""
    part = path.with_name(path.name + ".part")
    if part.is_dir() and not part.is_symlink():
        raise ConfigError(f"{part} is a directory: the log that replaces {path} is written there first")
    part.unlink(missing_ok=True)
    return part


def _free_name(path: Path) -> Path:
    """``path``, or ``path.1``, ``path.2`` ...: the first name that is not taken."""
    n, free = 0, path
    while free.exists() or free.is_symlink():
        n += 1
        free = path.with_name(f"{path.name}.{n}")
    return free


def _print_effects(effects) -> None:
    if not effects:
        return
    print("  injected fault                       peak [urad]  recovered after [s]  drive 0 after [ms]  what the rig did")
    for e in effects:
        rec = "to the end" if e.end_s is None else ("never" if e.recovery_s is None else f"{e.recovery_s:.3f}")
        dz = "-" if e.drive_zero_ms is None else f"{e.drive_zero_ms:.1f}"
        print(f"  {e.label:36} {_fmt(e.peak_urad)}  {rec:>19}  {dz:>18}  {', '.join(e.actions) or '-'}")


def _live_view(args: argparse.Namespace, cfg: TrialConfig):
    """Start the live view's server (and wait for a viewer with --live-wait)."""
    from rig.core.topics import ALL, PLOT
    from rig.logs.live import LiveView

    speed = parse_speed(args.live_speed, "--live-speed")
    check_live_options(args)
    live = LiveView(args.live_host, args.live_port, speed, frame_crop=args.live_crop)
    live.declare(ALL + PLOT)
    pace = "as fast as it runs" if speed is None else f"at {speed:g}x real time"
    print(f"live view: {live.url} (Foxglove: open connection, Foxglove WebSocket; layout deploy/foxglove/"
          f"pts-rig.json); the trial runs {pace}", file=sys.stderr, flush=True)
    if args.live_wait:
        print("live view: waiting for a viewer to subscribe (Ctrl-C to stop)", file=sys.stderr, flush=True)
        try:
            while not live.wait_for_viewer(0.5):
                pass
        except BaseException:
            live.close()
            raise
    return live


def _print_metrics(metrics, settle_s: float) -> None:
    f = metrics.freq_hz
    print(f"  true error R - Y after {settle_s:g} s" + (f", ETF at {f:g} Hz" if f else ""))
    print("  axis   rms [urad]  peak [urad]  ETF [dB]  phase [deg]")
    for ax, am in metrics.axes.items():
        print(f"  {ax:4} {_fmt(am.rms, 1e6)}    {_fmt(am.peak, 1e6)} {_fmt(am.etf_db, 1, '9.2f')} "
              f"{_fmt(am.etf_phase_deg, 1, '9.1f')}")


def _distributed_trial(args, prep, out, show) -> int:
    from rig.hosts.distributed import run_distributed
    from rig.runners.verdict import EXIT_ABORTED, EXIT_DATA_LOST, EXIT_DEVIATED

    if out is None:
        raise ConfigError("--distributed needs an MCAP: the recorder service writes it (drop --no-log)")
    # --force onto a log that is there (checked above): the recorder writes the trial's log where
    # asked (in segments if it restarts), so the old log is set aside until this one is whole.
    replaced = old = None
    if out.exists():
        old = out.resolve()            # (a link to the log: the log it points to is set aside)
        replaced = _free_name(old.with_name(old.name + ".replaced"))   # (never over one kept before)
        os.replace(old, replaced)

    def keep_replaced(why: str) -> None:
        if replaced is None:
            return
        if not out.exists():                       # nothing recorded: the old log goes back
            os.replace(replaced, old)
        else:
            print(f"rig: the log --force was to replace is kept as {replaced} ({why})", file=sys.stderr)

    def on_rig(rig_id: str, base_port: int) -> None:
        print(f"rig: this trial runs on a rig of its own, '{rig_id}'; to e-stop it: rig estop --rig {rig_id} "
              f"--set services.base_port={base_port}", file=sys.stderr, flush=True)

    try:
        res = run_distributed(prep, out, attach=args.attach, zenoh_config=args.zenoh_config,
                              log_dir=Path(args.log_dir) if args.log_dir else None, progress=show, on_rig=on_rig)
    except KeyboardInterrupt:
        # run_distributed has stopped the services and finished the log (its verdict: aborted:
        # interrupted); the verdict is the last line here too, as for every trial.
        keep_replaced("this trial was interrupted")
        print("rig: trial aborted: interrupted", file=sys.stderr)
        print("verdict: aborted: interrupted", flush=True)
        return 130
    except BaseException:
        keep_replaced("this trial did not finish")
        raise
    if res.log_warning or res.rode_through or not out.exists():
        # (not out: an attached trial's log is in the recorder's folder; the old one goes back)
        keep_replaced("this trial's log is not whole")
    elif replaced is not None:
        replaced.unlink()
    cfg = prep.cfg
    rec = res.recorder
    s = cfg.services
    timing = ("in real time" if s.clock == "wall" or s.lockstep == "off"
              else f"on the bench's clock in lockstep ({s.lockstep}) at {res.realtime_factor:.2f}x real time "
                   f"({res.wall_s:.1f} s of wall time with start-up)")
    ran = f"{cfg.duration_s:g} s" if res.completed else f"{res.sim_s:.3f} of {cfg.duration_s:g} s"
    print(f"trial (distributed, rig {res.rig_id}): {cfg.controller.kind}, {cfg.waveform.name}, {ran} "
          f"{timing}, {res.on_disk} messages on disk, {rec.get('missing', 0)} missing in transit -> {res.out}")
    if res.metrics is not None:
        _print_metrics(res.metrics, cfg.settle_s)
    for note in res.injected:
        print(f"  injected: {note}")
    for note in res.rode_through:
        print(f"  rode through: {note}")
    for note in res.deviations:
        print(f"  not as asked: {note}")
    sys.stdout.flush()
    if not res.completed:
        print(f"rig: trial aborted: {res.reason}", file=sys.stderr)
        if res.log_warning:
            print(f"rig: {res.log_warning}", file=sys.stderr)
        print(f"verdict: aborted: {res.reason}")
        return EXIT_ABORTED
    if res.rode_through or res.log_warning:
        print(f"rig: trial completed, but its log is not whole: {res.log_warning or '; '.join(res.rode_through)}",
              file=sys.stderr)
        print(f"verdict: completed, log not whole: {'; '.join(res.rode_through) or res.log_warning}")
        return EXIT_DATA_LOST
    if res.deviations:
        print(f"rig: trial completed, but not as asked: {'; '.join(res.deviations)}", file=sys.stderr)
        print(f"verdict: completed, not as asked: {'; '.join(res.deviations)}")
        return EXIT_DEVIATED
    print("verdict: completed")
    return 0


def cmd_design(args: argparse.Namespace) -> int:
    import numpy as np

    from rig.control.sampled import lifted_loop
    from rig.nodes.design import design

    try:
        freqs = [float(x) for x in args.freqs_out.split(",")]
    except ValueError:
        raise ConfigError(f"--freqs-out expects frequencies in Hz separated by commas, got {args.freqs_out!r}") from None
    if not freqs or any(not (f > 0 and math.isfinite(f)) for f in freqs):
        raise ConfigError(f"--freqs-out frequencies must be > 0, got {args.freqs_out!r}")
    cfg = _load_trial_config(args)
    d = design(cfg)
    g = d.gains
    if cfg.controller.kind == "blend":      # beyond the paper: its own design (rig.cli.design)
        from rig.cli.design import print_blend_design

        return print_blend_design(d, freqs)
    print(f"controller {cfg.controller.kind} at {cfg.controller.rate_hz:g} Hz: C_p = {g.cp:g}"
          + (f", F = 1/(1 + {g.ff_T_s:g} s)" if g.ff_T_s else "")
          + f"{' (auto-tuned, Section V)' if g.auto else ''}; dtau = {cfg.controller.dtau * 1e3:g} ms")
    for w in g.warnings:
        print(f"  warning: {w}")
    print("  " + d.velocity_loop.summary())
    loop = lifted_loop(cfg, gains=g)
    rho = loop.spectral_radius      # a normal number, never 120 digits (4 decimals near 1, as before)
    print(f"  sampled loop: spectral radius {format(rho, '.4f' if rho < 10 else '.4g')} ({'stable' if loop.stable else 'UNSTABLE'})")
    if not loop.stable:     # an unstable loop has no steady state: no ETF to print
        print("  no ETF: the sampled loop is unstable (`rig trial` refuses these gains)")
        return 1
    e = loop.etf(freqs)
    print("  f [Hz]   |E/R| [dB]   phase [deg]")
    for fi, ei in zip(freqs, e):
        print(f"  {fi:6g}   {20 * np.log10(abs(ei)):9.2f}   {np.degrees(np.angle(ei)):9.1f}")
    return 0


def _add_trial_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="TOML config file (defaults < file < RIG_* env < options)")
    p.add_argument("--controller", metavar="KIND", help=f"one of {', '.join(CONTROLLERS)} (default dccc)")
    p.add_argument("--waveform", metavar="NAME", help="sine, multisine, chirp, steps, manoeuvre, csv (default sine)")
    p.add_argument("--amplitude", metavar="ANGLE", help=f"target amplitude, e.g. 1mrad, 250urad (default {DEFAULT_AMPLITUDE})")
    p.add_argument("--freq", metavar="HZ", help="sine frequency (default 1)")
    p.add_argument("--freqs", metavar="LIST", help="multisine frequencies, e.g. 0.1,0.5,1")
    p.add_argument("--f0", metavar="HZ", help="chirp start frequency")
    p.add_argument("--f1", metavar="HZ", help="chirp end frequency")
    p.add_argument("--axes", choices=("xy", "x", "y"), help="axes driven (default xy: circular path for a sine)")
    p.add_argument("--param", action="append", metavar="KEY=VALUE", help="other waveform parameter (repeatable)")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default 20)")
    p.add_argument("--seed", type=int, help="random seed (default 1)")
    p.add_argument("--controller-rate", type=float, metavar="HZ", help="controller rate (default 1000)")
    p.add_argument("--tau-m", type=float, metavar="S", help="model delay tau_m (default 0.02)")
    p.add_argument("--delay", type=float, metavar="S", help="bench frame delay tau (default 0.02)")
    p.add_argument("--cp", type=float, help="C_p = k (default: auto-tune from the delay uncertainty)")
    p.add_argument("--ff-T", type=float, metavar="S", help="T of F = 1/(1+Ts) (default: auto-tune)")
    p.add_argument("--camera", choices=("synthetic", "ideal"), help="virtual camera backend (default synthetic)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="any config key, dotted (e.g. bench.frame_jitter_s=0.001); repeatable")
    p.add_argument("--fault", action="append", metavar="KIND@T[:DUR][,K=V]",
                   help="inject a fault on the simulated clock at T s for DUR s (none: to the end), e.g. "
                        "frame_drop@3:0.5,p=0.3 or can_busoff@2:100ms,node=servo; repeatable, replaces the config "
                        "file's faults; the kinds are listed below")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="rig", description="pts-rig: HIL test rig for a CCD-based photoelectric tracking "
                                             "system (DCCC control, virtual bench, MCAP logs).")
    parser.add_argument("--version", action=_Version, help="print the package version and git revision, and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    from rig.cli.common import add_live_options
    from rig.core.faultplan import kinds_help
    from rig.runners.verdict import CUT_ABORT_S, EXIT_ABORTED, EXIT_DATA_LOST, EXIT_DEVIATED

    p = sub.add_parser("trial", help="run one virtual trial (in-process, simulated time) and log it to MCAP",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Run the whole loop (target -> bench -> camera -> centroid -> controller -> "
                                   "velocity loop -> bench) on a simulated clock and log every message to MCAP.",
                       epilog="fault kinds (--fault KIND@T[:DURATION][,KEY=VALUE...], times in s, ms or us):\n  "
                              + kinds_help().replace("\n", "\n  ")
                              + "\n\nverdict: the last line of the output. A trial is aborted when a node reports a "
                                "FATAL fault\n(the bench's limit switch: the mirror reached bench.safe_angle; an e-stop), "
                                f"when the drive at\nthe motor has been cut for {CUT_ABORT_S:g} s without a break, or when a "
                                "node raises;\nwith --distributed also when a service is lost (its liveliness token goes; "
                                "the recorder\nalone may restart); and when its log cannot be written (a disk that fills: "
                                "what the\nlog holds up to there stays complete; a disk full from the start: exit 2, "
                                "no file left).\n\nexit status: 0 completed (faults ridden through are listed with their "
                                f"effect), 2 a user\nmistake (nothing run), {EXIT_ABORTED} aborted (the last line names "
                                "what, where, when and the\nactive faults), "
                                f"{EXIT_DATA_LOST} (--distributed) completed but its log is not whole (the\nrecorder "
                                "restarted: the trial is in segments with a gap, named),\n"
                                f"{EXIT_DEVIATED} (--distributed) completed but not as asked (a trial attached to a\n"
                                "standing rig whose start reached the target late).")
    _add_trial_options(p)
    p.add_argument("--out", default="trial.mcap", metavar="FILE", help="MCAP output (default trial.mcap), written by a process of its own: a "
                   "killed or interrupted trial leaves a complete log of what it ran")
    p.add_argument("--force", action="store_true", help="replace an existing output file, once the new log is written whole (until then the new one "
                        "is written beside it as FILE.part; a distributed trial sets the old one aside as "
                        "FILE.replaced, kept if the new log is not whole)")
    p.add_argument("--no-log", action="store_true", help="do not write an MCAP (summary only)")
    p.add_argument("--frames", choices=("all", "none"), help="log camera frames (default all)")
    p.add_argument("--frame-decimation", type=int, metavar="N", help="log every Nth frame (default 1)")
    p.add_argument("--frame-crop", type=int, metavar="N",
                   help="log NxN crops around the spot (default 64; 0: every frame whole, ~13 MB/s)")
    p.add_argument("--full-frame-every", type=float, metavar="S", dest="full_frame_s",
                   help="with crops, also log a whole frame every S seconds (default 1; 0: never)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--distributed", action="store_true",
                   help="run across the services, on their clocks (real time, or the virtual bench's clock in "
                        "lockstep: services.lockstep; starts them locally unless --attach)")
    p.add_argument("--attach", action="store_true",
                   help="with --distributed: run on a standing rig (`rig up`, systemd): its target, controller and "
                        "recorder take the trial's config; a trial needing anything else changed is refused")
    p.add_argument("--rig", metavar="ID", help="with --attach: the standing rig's id (default: the config's rig_id)")
    p.add_argument("--zenoh-config", metavar="FILE|DIR",
                   help="with --distributed: Zenoh JSON5 config, or a folder of one per user (DIR/<service>.json5 "
                        "for each service, DIR/operator.json5 for this command: each its own credentials)")
    p.add_argument("--log-dir", metavar="DIR", help="with --distributed: write service logs to DIR")
    p.add_argument("--live", action="store_true",
                   help="serve the trial's channels to Foxglove over WebSocket while it runs (frames cropped around "
                        "the spot, boresight, true error, angles, prediction, drive, faults); the trial is then paced "
                        "to --live-speed")
    add_live_options(p, "with --live: ")
    p.add_argument("--live-speed", default="1", metavar="N|max",
                   help="with --live: run at N times real time (default 1, so that it can be watched) or 'max'")
    p.add_argument("--live-wait", action="store_true",
                   help="with --live: start the trial only when a viewer has subscribed")
    p.set_defaults(trial_parser=p)      # (its defaults: an option given without the one it needs)
    p.set_defaults(func=cmd_trial)
    p = sub.add_parser("design", help="print gains, velocity-loop margins and the analytic ETF of a config",
                       description="Resolve the controller gains (Section V auto-tune), design C_v for the servo "
                                   "rate and compute the exact ETF of the sampled-data loop.",
                       epilog="exit status: 0 designed (the sampled loop is stable, its ETF printed); 1 the sampled "
                              "loop is unstable (the design figures and the spectral radius are printed, no ETF: "
                              "`rig trial` refuses these gains); 2 a user mistake.")
    _add_trial_options(p)
    p.add_argument("--freqs-out", default="0.1,0.2,0.5,1,2,5,10", metavar="LIST",
                   help="frequencies to print (default 0.1,0.2,0.5,1,2,5,10)")
    p.set_defaults(func=cmd_design)
    # Commands of other modules register themselves here (campaigns/analysis; services).
    from rig.cli import campaign as campaign_cli
    from rig.cli import services as services_cli
    from rig.cli import tools as tools_cli

    campaign_cli.add_commands(sub)
    services_cli.add_commands(sub)
    tools_cli.add_commands(sub)
    return parser


class _Version(argparse.Action):
    """--version, computed only when asked (the git revision costs a subprocess)."""

    def __init__(self, option_strings, dest, **kw):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        from rig.core.provenance import git_revision, package_version

        print(f"rig (pts-rig) {package_version()}, git {git_revision()}, python {sys.version.split()[0]}")
        parser.exit(0)


def os_error(exc: OSError) -> str:
    """An OSError as one line: the file and the system's reason."""
    if exc.filename is not None and exc.strerror and str(exc.filename) not in exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    return str(exc)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"rig: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rig: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:     # (an OSError: before the next clause)
        # The reader of our output went away (`rig analyze --json ... | head`): stop quietly, as
        # a shell tool does; point stdout at /dev/null so that the exit flush cannot fail again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except OSError as exc:   # a file-system problem (unwritable, missing, full, /proc): one line
        print(f"rig: error: {os_error(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
