"""CLI commands for campaigns, analysis, reports and re-simulation.

    rig campaign FILE|NAME [-o DIR]     run a campaign (a file, or a built-in: see its --help) on a Dask cluster
    rig analyze FILE...|DIR [--json]    analyse trial logs (ETF, errors, prediction, timing, drops)
    rig report DIR [-o OUT]             figures and a self-contained HTML page for a campaign dir
    rig resim FILE --controller KIND    re-run a logged trial with another controller (or --open-loop)

Exit status: 0 success; 1 a criterion failed or a trial failed (campaign), or a log held nothing
usable (analyze); 2 a user mistake (bad campaign file, missing file, bad option), one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

from rig.cli.common import existing_log, writable_dir, writable_later
from rig.core.config import CONTROLLERS, ConfigError
from rig.logs.segments import trial_logs


def cmd_campaign(args: argparse.Namespace) -> int:
    from rig.campaigns.campaign import load_campaign, print_summary, run_campaign
    from rig.campaigns.cluster import (
        DASHBOARD_DEFAULT,
        dashboard_address,
        scheduler_address,
    )

    if args.list:
        return _list(load_campaign(args.file, distributed=args.distributed, placed=False), args.distributed)
    campaign = load_campaign(args.file, distributed=args.distributed)
    if args.workers is not None and args.workers < 1:
        raise ConfigError("--workers must be >= 1")
    if args.scheduler and args.workers is not None:
        raise ConfigError("--workers sizes the local cluster; with --scheduler the cluster's workers run the trials")
    if args.distributed and (args.scheduler or args.workers is not None):
        raise ConfigError("--distributed runs one trial at a time on the live services: no --scheduler or --workers")
    scheduler = scheduler_address(args.scheduler) if args.scheduler else None
    if args.scheduler and args.dashboard is not None:
        raise ConfigError("--dashboard is for the local cluster; a scheduler serves its own (its address is printed)")
    dashboard = dashboard_address(args.dashboard or DASHBOARD_DEFAULT)

    def say(line: str) -> None:
        if not args.quiet:
            print(line, file=sys.stderr, flush=True)

    junit = Path(args.junit) if args.junit else None
    if junit is not None and junit.is_dir():
        raise ConfigError(f"--junit {junit}: a directory (give a file name, e.g. {junit / 'junit.xml'})")
    if junit is not None:
        writable_later(junit, "--junit")   # before any trial runs, as -o is
    out = Path(args.out or f"campaign-{campaign.name}")
    made = not out.exists()
    writable_dir(out)     # the last check: it makes the folder

    def bar(total_cost: float, n: int):
        return _TrialsBar(total_cost, n)

    try:
        result = run_campaign(campaign, out, workers=args.workers, force=args.force,
                              progress=None if args.quiet else bar, log=say, distributed=args.distributed,
                              scheduler=scheduler, dashboard=dashboard)
    except ConfigError:
        if made and out.is_dir() and not any(out.iterdir()):
            out.rmdir()           # (no cluster to run on: the folder this run made stays nothing's)
        raise
    print_summary(result)
    if junit is not None:
        from rig.campaigns.junit import write_junit

        write_junit(result, junit)
        print(f"  JUnit: {junit}")
    if result.failures:
        names = ", ".join(o.spec.id for o in result.failures)
        print(f"rig: campaign {campaign.name} failed: {len(result.failures)} trial(s) did not pass: {names}",
              file=sys.stderr)
        return 1
    return 0


class _TrialsBar:
    """The campaign's progress: the CLI's one bar, over trial cost (simulated s, frames weigh double)."""

    def __init__(self, total_cost: float, n: int) -> None:
        from rig.cli.common import Bar

        self.n, self.done = n, 0
        self.bar = Bar(total_cost, "s", "campaign", "{desc}: {percentage:3.0f}% {bar} {postfix} [{elapsed}<{remaining}]")

    def update(self, cost: float, trial_id: str) -> None:
        self.done += 1
        self.bar.advance(cost, f"{self.done}/{self.n} trials, last {trial_id}")

    def close(self) -> None:
        self.bar.close()


def _list(campaign, distributed: bool) -> int:
    """``--list``: the trials, each one whose faults need the other mode (``--distributed`` or
    not) marked, rather than the listing refused as the run would be."""
    from rig.core.faultplan import misplaced

    other = "without --distributed" if distributed else "with --distributed"
    for t in campaign.trials:
        extra = " (expected refused)" if t.expect == "refused" else ""
        if misplaced(t.cfg.faults, distributed):
            extra += f" (runs {other})"
        print(f"{t.id}  {t.cfg.duration_s:g} s{extra}")
    print(f"{len(campaign.trials)} trials, {sum(t.cfg.duration_s for t in campaign.trials):g} s simulated, "
          f"{len(campaign.criteria)} criteria")
    return 0


def _log_paths(items: list[str]) -> list[Path]:
    paths: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = trial_logs(p)       # a trial recorded in segments is one trial
            if not found:
                raise ConfigError(f"{p}: no .mcap files in this directory")
            paths += found
        else:
            paths.append(existing_log(p))     # (one line for a missing file, a device or a FIFO)
    return paths


def cmd_analyze(args: argparse.Namespace) -> int:
    from rig.analysis.analyze import analyze_log, format_sweep, format_trial, sweep
    from rig.logs.mcap import read_messages

    paths = _log_paths(args.paths)
    if args.settle is not None and not 0 <= args.settle < math.inf:     # (False for NaN)
        raise ConfigError(f"--settle must be a finite number of seconds >= 0, got {args.settle:g}")
    results = [analyze_log(read_messages(p), settle_s=args.settle) for p in paths]
    empty = [a for a in results if not any(a.counts.values())]
    for a in results:
        for w in a.warnings:
            print(f"rig: warning: {a.trial_id}: {w}", file=sys.stderr)
    curves = sweep(results) if len(results) > 1 else []
    if args.json:
        doc = {"trials": [a.to_dict() for a in results], "sweep": [c.to_dict() for c in curves]}
        print(json.dumps(doc, indent=1, default=lambda x: x.tolist() if hasattr(x, "tolist") else str(x)))
    else:
        for a in results:
            if not any(a is e for e in empty):      # (an empty table says nothing: its error below)
                print(format_trial(a))
        if curves:
            print(format_sweep(curves))
    for a in empty:
        print(f"rig: error: {a.path}: nothing readable in this log", file=sys.stderr)
    return 1 if empty else 0


def cmd_report(args: argparse.Namespace) -> int:
    from rig.analysis.report import build_report

    src = Path(args.dir)
    if args.workers is not None and args.workers < 1:
        raise ConfigError("--workers must be >= 1")
    if src.is_file():
        raise ConfigError(f"{src} is a file: rig report reads a campaign's directory (rig analyze reads one log)")
    if not src.is_dir():
        raise ConfigError(f"no such directory: {src}")
    if not any(src.glob("*.mcap")) and not (src / "index.json").is_file():
        raise ConfigError(f"{src}: no campaign here (no index.json and no trial logs *.mcap); give the output "
                          "directory of `rig campaign` or a directory of trial logs")
    out = writable_dir(Path(args.out or (src / "report")))
    t0 = time.perf_counter()
    rep = build_report(src, out, workers=args.workers or os.cpu_count() or 1)
    for w in rep.warnings:
        print(f"rig: warning: {w}", file=sys.stderr)
    damaged = ""
    if rep.damaged:
        names = ", ".join(rep.damaged[:10]) + (", ..." if len(rep.damaged) > 10 else "")
        damaged = f" ({len(rep.damaged)} damaged: {names})"
    print(f"report: {len(rep.figures)} figures, {rep.trials} trials{damaged} -> {rep.html} "
          f"({time.perf_counter() - t0:.1f} s)")
    return 0


def cmd_resim(args: argparse.Namespace) -> int:
    from rig.runners import resim

    src = existing_log(args.file)
    if args.open_loop:
        rep = resim.open_loop(src, args.set or [])
        print(resim.format_open_loop(rep))
        if not any(a.n for a in rep.axes.values()):     # (a log that ends before the trial settled)
            print(f"rig: error: {src}: no tick after the settling time to compare", file=sys.stderr)
            return 1
        return 0
    if not args.out:
        raise ConfigError("resim needs -o NEW.mcap (or --open-loop)")
    from rig.logs.durable import RecordingError

    out = Path(args.out)
    if out.resolve() == src.resolve() or (out.exists() and _same_file(out, src)):  # (a hard link too)
        raise ConfigError(f"-o must differ from the input log ({out} is {src})")
    if out.exists() and not args.force:
        raise ConfigError(f"{out} exists (use --force to overwrite)")
    try:
        rep = resim.closed_loop(src, out, args.controller, args.set or [])
    except RecordingError as exc:   # disk full, read-only, ulimit -f: stopped at once, the log sealed
        raise ConfigError(f"the resim stopped: {exc}") from None
    print(resim.format_closed_loop(rep))
    from rig.runners.verdict import EXIT_ABORTED

    return EXIT_ABORTED if rep.verdict is not None and rep.verdict.aborted else 0


def _same_file(a: Path, b: Path) -> bool:
    """``a`` and ``b`` are one file (a hard link, a symlink, another path to it)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register this module's subcommands on the ``rig`` parser."""
    p = sub.add_parser(
        "campaign", help="run a campaign of trials (TOML matrix) on the virtual rig, with an index and criteria",
        description="Expand a campaign file (controllers x waveforms x delay settings x seeds, or Monte-Carlo "
                    "draws) into trials, run them in parallel on the deterministic virtual rig (one MCAP each) on "
                    "a Dask cluster, write index.csv and index.json, and check the criteria. By default a local "
                    "cluster of one worker process per core is started (and closed at the end); --scheduler runs "
                    "the trials on an existing cluster (deploy/dask.md). Re-running skips complete trials and "
                    "redoes missing, damaged or changed ones. Ctrl-C stops the trials, closes the cluster and "
                    "removes partial logs (exit 130). Exit 1 if a criterion or a trial fails, 2 on a bad "
                    "campaign file or option.",
        epilog="Built-in campaigns: paper (Section VI of the DCCC paper), montecarlo (200 draws of the delay), "
               "example (every key, commented), faults (every in-process fault kind: what the rig did, peak "
               "error, recovery, verdict; the table is written to DIR/faults.md), beyond (the blend controller "
               "against SP and DCCC, docs/beyond.md), service-faults (every service stopped, killed and "
               "restarted: needs --distributed).")
    p.add_argument("file", metavar="FILE",
                   help="campaign TOML file, or the name of a built-in campaign (below)")
    p.add_argument("-o", "--out", metavar="DIR", help="output directory (default campaign-<name>/); with "
                   "--scheduler it must be shared storage at the same path on every worker")
    p.add_argument("--workers", type=int, metavar="N", help="worker processes of the local Dask cluster "
                   "(default: one per core, at most one per trial)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on the Dask cluster of this scheduler "
                   "(tcp://HOST:8786, started with `dask scheduler`, workers with `dask worker ADDRESS`) instead "
                   "of a local one")
    p.add_argument("--dashboard", metavar="[HOST]:PORT",
                   help="where the local cluster serves the Dask dashboard (default 127.0.0.1:0, a free port; "
                        "the address is printed); 'off' for none")
    p.add_argument("--force", action="store_true", help="redo every trial, complete or not; and replace the "
                   "record (index, campaign file) of another campaign held in DIR, which is refused without it")
    p.add_argument("--list", action="store_true", help="list the trials and exit")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--junit", metavar="FILE",
                   help="also write the checks as JUnit XML (one test case per trial and criterion, with the "
                        "measured value and the limit) for CI (GitLab, Jenkins)")
    p.add_argument("--distributed", action="store_true", help="run each trial across the live services, on the rig's clock (one at a time; "
                        "the services are started for each trial)")
    p.set_defaults(func=cmd_campaign)

    p = sub.add_parser(
        "analyze", help="analyse trial logs: ETF, RMS/peak error, prediction, latency, drops, faults",
        description="Analyse MCAP trial logs (read through the mcap library only). A damaged log is analysed as "
                    "far as it goes, with a warning saying how much is missing.",
        epilog="Exit status: 0 analysed (warnings on stderr for damaged logs); 1 a log held nothing readable; "
               "2 no such file / no logs in a directory.")
    p.add_argument("paths", nargs="+", metavar="FILE|DIR", help="MCAP files, or directories of them")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--settle", type=float, metavar="S", help="analyse after S seconds (default: the trial's settle_s)")
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser(
        "report", help="figures (PNG) and one self-contained HTML page for a campaign directory",
        description="Analyse every MCAP in DIR and draw the paper's figures (ETF over the analytic curves, "
                    "prediction, residuals, manoeuvre), a table of every trial, the campaign's config and "
                    "provenance.")
    p.add_argument("dir", metavar="DIR", help="campaign output directory (or any directory of trial logs)")
    p.add_argument("-o", "--out", metavar="OUT", help="report directory (default DIR/report)")
    p.add_argument("--workers", type=int, metavar="N", help="analysis processes (default: number of cores)")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser(
        "resim", help="re-simulate a logged trial with another controller or settings (or replay the estimator)",
        description="Closed loop: rerun the recorded trial (its config, waveform and seed from the MCAP metadata) "
                    "with the controller replaced and any --set overrides, writing a new MCAP. --open-loop: feed "
                    "the recorded boresight errors and model outputs to a fresh Kalman predictor (with --set "
                    "controller.kalman.* overrides) and compare its predictions with the recorded rhat and the "
                    "true target.",
        epilog="Exit status: 0 done (closed loop: the new run completed); 1 (--open-loop) nothing to compare (a "
               "log that ends before the trial settled); 2 a user mistake (nothing run); 3 the new run aborted (its "
               "verdict is the last line).")
    p.add_argument("file", metavar="FILE.mcap", help="recorded trial")
    p.add_argument("--controller", metavar="KIND", choices=CONTROLLERS, help=f"one of {', '.join(CONTROLLERS)}")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="config override (dotted key); repeatable")
    p.add_argument("-o", "--out", metavar="NEW.mcap", help="output log (closed loop)")
    p.add_argument("--force", action="store_true", help="overwrite the output log")
    p.add_argument("--open-loop", action="store_true", help="replay the recorded errors through a fresh estimator")
    p.set_defaults(func=cmd_resim)
