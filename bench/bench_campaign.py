"""Campaign throughput on Dask: trials per minute and simulated seconds per wall second.

    python bench/bench_campaign.py                       # the built-in paper campaign, local cluster of 1 and 2 workers
    python bench/bench_campaign.py --groups etf,delay    # a subset (campaign groups)
    python bench/bench_campaign.py --campaign montecarlo --trials 60   # the first 60 trials of a campaign
    python bench/bench_campaign.py --workers 1,2,4       # other worker counts
    python bench/bench_campaign.py --scheduler tcp://HOST:8786   # on a running cluster (deploy/dask.md)
    python bench/bench_campaign.py --baseline-tree /tmp/old      # also the pre-Dask process pool, same run

Each run starts from an empty directory (every trial runs), in a temporary directory. The wall
time counts everything `rig campaign` does after loading the file: starting (and closing) the
local cluster, checks, runs, per-trial analysis, the index; the cluster's start is also shown
apart. ``--baseline-tree DIR``: DIR is a checkout of an older pts-rig (e.g. ``git archive 411b0ca |
tar -x -C DIR``, the last commit with the home-made process pool); its own bench/bench_campaign.py
runs the same campaign with the same worker count right before each Dask run (interleaved, so a
change of the machine's load hits both), and the ratios are printed. The campaign file must then
be one the old tree reads (no Monte-Carlo groups).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rig.campaigns.campaign import Campaign, load_campaign, run_campaign


def subset(c: Campaign, groups: list[str] | None, limit: int | None) -> Campaign:
    trials = c.trials
    if groups:
        unknown = set(groups) - {t.group for t in trials}
        if unknown:
            sys.exit(f"bench_campaign: no such group(s): {', '.join(sorted(unknown))}")
        trials = [t for t in trials if t.group in groups]
    if limit:
        trials = trials[:limit]
    criteria = [k for k in c.criteria if any(k.matches(t) for t in trials)]
    return Campaign(c.name, c.source, c.text, c.description, c.base, trials, criteria, c.montecarlo)


def baseline(tree: Path, campaign: str, groups: str | None, workers: int) -> tuple[float, float] | None:
    """(trials/min, simulated s per wall s) of the old tree's own bench at ``workers``; None if it failed."""
    args = [sys.executable, str(tree / "bench" / "bench_campaign.py"), "--campaign", campaign,
            "--workers", str(workers)]
    if groups:
        args += ["--groups", groups]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    run = subprocess.run(args, capture_output=True, text=True, env=env, cwd=tree, timeout=3600)
    m = re.search(rf"^\s+{workers}\s+[\d.]+\s+([\d.]+)\s+([\d.]+)", run.stdout, re.M)
    if run.returncode != 0 or m is None:
        print(f"  (baseline failed: {run.stderr.strip().splitlines()[-1:] or run.stdout})")
        return None
    return float(m.group(1)), float(m.group(2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--campaign", default="paper", help="campaign file or built-in name (default paper)")
    ap.add_argument("--groups", help="comma-separated campaign groups to run (default: all)")
    ap.add_argument("--trials", type=int, help="only the first N trials (after --groups)")
    ap.add_argument("--workers", default="1,2", help="local cluster sizes to try (default 1,2)")
    ap.add_argument("--scheduler", help="a running Dask scheduler instead of a local cluster (one run)")
    ap.add_argument("--baseline-tree", type=Path, metavar="DIR", help="an older pts-rig checkout to compare with")
    args = ap.parse_args()
    t0 = time.perf_counter()
    c = subset(load_campaign(args.campaign), args.groups.split(",") if args.groups else None, args.trials)
    load_s = time.perf_counter() - t0
    runnable = [t for t in c.trials if t.expect == "ok"]
    sim = sum(t.cfg.duration_s for t in runnable)
    print(f"campaign {c.name}: {len(runnable)} trials to run ({len(c.trials) - len(runnable)} expected refusals), "
          f"{sim:g} s simulated; loading and validating took {load_s:.1f} s; {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}")
    print("  engine              workers   wall [s]   start [s]   trials/min   simulated s / wall s   per worker"
          "   load after")
    counts = [0] if args.scheduler else [int(x) for x in args.workers.split(",")]
    dask: dict[int, tuple[float, float]] = {}
    old: dict[int, tuple[float, float]] = {}
    for w in counts:
        if args.baseline_tree and not args.scheduler:
            got = baseline(args.baseline_tree, args.campaign, args.groups, w)
            if got:
                old[w] = got
                print(f"  process pool (old)  {w:7d}   {'':8}   {'':9}   {got[0]:10.1f}   {got[1]:20.1f}   "
                      f"{got[1] / w:10.1f}   {os.getloadavg()[0]:10.1f}", flush=True)
        with tempfile.TemporaryDirectory() as tmp:
            res = run_campaign(c, Path(tmp), workers=w or None, scheduler=args.scheduler, dashboard=None)
        n = res.count("ran")
        rate = res.sim_s / res.wall_s
        per_min = 60 * n / res.wall_s
        dask[res.workers] = (per_min, rate)
        label = "Dask scheduler" if args.scheduler else "Dask local"
        print(f"  {label:18}  {res.workers:7d}   {res.wall_s:8.1f}   {res.start_s:9.1f}   {per_min:10.1f}   "
              f"{rate:20.1f}   {rate / res.workers:10.1f}   {os.getloadavg()[0]:10.1f}"
              + ("" if not res.failures else f"   ({len(res.failures)} trial(s) failed)"), flush=True)
    if 1 in dask and 2 in dask:
        print(f"  Dask local, 2 workers / 1 worker: {dask[2][0] / dask[1][0]:.2f}x trials/min")
    for w in sorted(set(old) & set(dask)):
        print(f"  Dask local / old process pool at {w} worker(s): {dask[w][0] / old[w][0]:.2f}x trials/min, "
              f"{dask[w][1] / old[w][1]:.2f}x simulated s per wall s")


if __name__ == "__main__":
    main()
