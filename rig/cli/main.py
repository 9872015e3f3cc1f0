"""The ``rig`` command line.

    rig trial   run one virtual trial in-process (simulated time) and log it to MCAP
    rig design  print the resolved gains, the velocity-loop margins and the analytic ETF

A user mistake (bad option, bad config, unstable gains) prints one line ``rig: error: ...``
and exits with status 2, before any file is written.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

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
    return merge(cli, parse_set(args.set or []))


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
        params = {"amplitude": "1mrad", "freq": "1"}
    elif name in ("manoeuvre", "maneuver"):
        params = {"amplitude": "1mrad"}
    if name == "chirp" and "duration" not in given and "duration" not in params:
        given["duration"] = str(args.duration or (base.duration_s if base else 20.0))
    params.update(given)
    return {"name": name, "params": params}


def _load_trial_config(args: argparse.Namespace) -> TrialConfig:
    cli = _trial_overrides(args)
    base = load_config(args.config, cli)
    wf = _waveform_params(args, base)
    if wf is not None:
        cli["waveform"] = wf
        return load_config(args.config, cli)
    return base


def _progress(stream):
    last = {"t": 0.0}
    tty = stream.isatty()

    def show(sim_s: float, total_s: float) -> None:
        now = time.monotonic()
        if tty or now - last["t"] > 5.0 or sim_s >= total_s:
            end = "\r" if tty and sim_s < total_s else "\n"
            stream.write(f"  {sim_s:6.1f} / {total_s:g} s simulated ({100 * sim_s / total_s:3.0f}%){end}")
            stream.flush()
            last["t"] = now
    return show


def _fmt(x: float | None, scale: float = 1.0, spec: str = "9.3f") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return f"{'-':>9}"
    return format(x * scale, spec)


def cmd_trial(args: argparse.Namespace) -> int:
    from rig.runners.trial import prepare, run_trial

    cfg = _load_trial_config(args)
    if args.distributed:
        from rig.hosts.distributed import distributed_defaults

        cfg = distributed_defaults(cfg)
    prep = prepare(cfg)
    for w in prep.warnings:
        print(f"rig: warning: {w}", file=sys.stderr)
    out = None if args.no_log else Path(args.out)
    if out is not None and out.exists() and not args.force:
        raise ConfigError(f"{out} exists (use --force to overwrite)")
    show = None if args.quiet or cfg.duration_s < 5 else _progress(sys.stderr)
    if args.distributed:
        return _distributed_trial(args, prep, out, show)
    res = run_trial(prep, out, show)
    print(f"trial: {cfg.controller.kind}, {cfg.waveform.name}, {cfg.duration_s:g} s simulated in "
          f"{res.wall_s:.2f} s ({res.realtime_factor:.1f}x real time), {res.messages} messages"
          + (f" -> {out}" if out else ""))
    _print_metrics(res.metrics, cfg.settle_s)
    if res.faults:
        print("  faults: " + ", ".join(f"{k}={v}" for k, v in sorted(res.faults.items())))
    return 0


def _print_metrics(metrics, settle_s: float) -> None:
    f = metrics.freq_hz
    print(f"  true error R - Y after {settle_s:g} s" + (f", ETF at {f:g} Hz" if f else ""))
    print("  axis   rms [urad]  peak [urad]  ETF [dB]  phase [deg]")
    for ax, am in metrics.axes.items():
        print(f"  {ax:4} {_fmt(am.rms, 1e6)}    {_fmt(am.peak, 1e6)} {_fmt(am.etf_db, 1, '9.2f')} "
              f"{_fmt(am.etf_phase_deg, 1, '9.1f')}")


def _distributed_trial(args, prep, out, show) -> int:
    from rig.hosts.distributed import run_distributed

    if out is None:
        raise ConfigError("--distributed needs an MCAP: the recorder service writes it (drop --no-log)")
    if out.exists():
        out.unlink()  # --force was given (checked above)
    res = run_distributed(prep, out, attach=args.attach, zenoh_config=args.zenoh_config,
                          log_dir=Path(args.log_dir) if args.log_dir else None, progress=show)
    cfg = prep.cfg
    rec = res.recorder
    s = cfg.services
    timing = ("in real time" if s.clock == "wall" or s.lockstep == "off"
              else f"on the bench's clock in lockstep ({s.lockstep}), {res.wall_s:.1f} s of wall time in all")
    print(f"trial (distributed): {cfg.controller.kind}, {cfg.waveform.name}, {cfg.duration_s:g} s {timing}, "
          f"{rec.get('written', 0)} messages recorded, {rec.get('missing', 0)} missing -> {out}")
    _print_metrics(res.metrics, cfg.settle_s)
    return 0


def cmd_design(args: argparse.Namespace) -> int:
    import numpy as np

    from rig.control.models import design_velocity_loop
    from rig.control.sampled import analytic_loop
    from rig.core.config import resolve_gains

    cfg = _load_trial_config(args)
    try:
        freqs = [float(x) for x in args.freqs_out.split(",")]
    except ValueError:
        raise ConfigError(f"--freqs-out expects comma-separated frequencies in Hz, got {args.freqs_out!r}") from None
    if cfg.controller.kind == "blend":
        from rig.cli.design import print_blend_design

        return print_blend_design(cfg, freqs)
    g = resolve_gains(cfg.controller, cfg.bench)
    print(f"controller {cfg.controller.kind} at {cfg.controller.rate_hz:g} Hz: C_p = {g.cp:g}"
          + (f", F = 1/(1 + {g.ff_T_s:g} s)" if g.ff_T_s else "")
          + f"{' (auto-tuned, Section V)' if g.auto else ''}; dtau = {cfg.controller.dtau * 1e3:g} ms")
    for w in g.warnings:
        print(f"  warning: {w}")
    print("  " + design_velocity_loop(cfg.servo.rate_hz, cfg.servo.crossover_hz).summary())
    loop = analytic_loop(cfg)
    print(f"  sampled loop: spectral radius {loop.spectral_radius:.4f} ({'stable' if loop.stable else 'UNSTABLE'})")
    e = loop.etf(freqs)
    print("  f [Hz]   |E/R| [dB]   phase [deg]")
    for fi, ei in zip(freqs, e):
        print(f"  {fi:6g}   {20 * np.log10(abs(ei)):9.2f}   {np.degrees(np.angle(ei)):9.1f}")
    return 0


def _add_trial_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="TOML config file (defaults < file < RIG_* env < options)")
    p.add_argument("--controller", metavar="KIND", help=f"one of {', '.join(CONTROLLERS)} (default dccc)")
    p.add_argument("--waveform", metavar="NAME", help="sine, multisine, chirp, steps, manoeuvre, csv (default sine)")
    p.add_argument("--amplitude", metavar="ANGLE", help="target amplitude, e.g. 1mrad, 250urad (default 1mrad)")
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


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="rig", description="pts-rig: HIL test rig for a CCD-based photoelectric tracking "
                                             "system (DCCC control, virtual bench, MCAP logs).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    p = sub.add_parser("trial", help="run one virtual trial (in-process, simulated time) and log it to MCAP",
                       description="Run the whole loop (target -> bench -> camera -> centroid -> controller -> "
                                   "velocity loop -> bench) on a simulated clock and log every message to MCAP.")
    _add_trial_options(p)
    p.add_argument("--out", default="trial.mcap", metavar="FILE", help="MCAP output (default trial.mcap)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("--no-log", action="store_true", help="do not write an MCAP (summary only)")
    p.add_argument("--frames", choices=("all", "none"), help="log camera frames (default all)")
    p.add_argument("--frame-decimation", type=int, metavar="N", help="log every Nth frame (default 1)")
    p.add_argument("--frame-crop", type=int, metavar="N", help="log NxN crops around the spot (default 0: full)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--distributed", action="store_true",
                   help="run across the services, on their clocks (real time, or the virtual bench's clock in "
                        "lockstep: services.lockstep; starts them locally unless --attach)")
    p.add_argument("--attach", action="store_true", help="with --distributed: use services already running")
    p.add_argument("--zenoh-config", metavar="FILE", help="with --distributed: Zenoh JSON5 config")
    p.add_argument("--log-dir", metavar="DIR", help="with --distributed: write service logs to DIR")
    p.set_defaults(func=cmd_trial)
    p = sub.add_parser("design", help="print gains, velocity-loop margins and the analytic ETF of a config",
                       description="Resolve the controller gains (Section V auto-tune), design C_v for the servo "
                                   "rate and compute the exact ETF of the sampled-data loop.")
    _add_trial_options(p)
    # (dest freqs_out: "--freqs" is the multisine's, from the trial options)
    p.add_argument("--freqs-out", dest="freqs_out", default="0.1,0.2,0.5,1,2,5,10", metavar="LIST",
                   help="frequencies to print (default 0.1,0.2,0.5,1,2,5,10)")
    p.set_defaults(func=cmd_design)
    # Commands of other modules register themselves here (campaigns/analysis; services).
    from rig.cli import campaign as campaign_cli
    from rig.cli import services as services_cli

    campaign_cli.add_commands(sub)
    services_cli.add_commands(sub)
    return parser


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


if __name__ == "__main__":
    sys.exit(main())
