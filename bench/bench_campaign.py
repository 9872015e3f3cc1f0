"""Campaign throughput: trials per minute and simulated seconds per wall second, across the cores.

    python bench/bench_campaign.py                      # the whole built-in paper campaign
    python bench/bench_campaign.py --groups etf,delay   # a subset (campaign groups)
    python bench/bench_campaign.py --workers 1,2        # compare worker counts
    python bench/bench_campaign.py --campaign FILE      # any campaign file

Each run starts from an empty directory (every trial runs), in a temporary directory. The wall
time counts everything `rig campaign` does after loading the file: checks, runs, per-trial
analysis, the index.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from rig.campaigns.campaign import Campaign, load_campaign, run_campaign


def subset(c: Campaign, groups: list[str] | None) -> Campaign:
    if not groups:
        return c
    unknown = set(groups) - {t.group for t in c.trials}
    if unknown:
        sys.exit(f"bench_campaign: no such group(s): {', '.join(sorted(unknown))}")
    trials = [t for t in c.trials if t.group in groups]
    criteria = [k for k in c.criteria if any(k.matches(t) for t in trials)]
    return Campaign(c.name, c.source, c.text, c.description, c.base, trials, criteria)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--campaign", default="paper", help="campaign file or built-in name (default paper)")
    ap.add_argument("--groups", help="comma-separated campaign groups to run (default: all)")
    ap.add_argument("--workers", default=str(os.cpu_count() or 1), help="worker counts to try, e.g. 1,2")
    args = ap.parse_args()
    t0 = time.perf_counter()
    c = subset(load_campaign(args.campaign), args.groups.split(",") if args.groups else None)
    load_s = time.perf_counter() - t0
    runnable = [t for t in c.trials if t.expect == "ok"]
    sim = sum(t.cfg.duration_s for t in runnable)
    print(f"campaign {c.name}: {len(runnable)} trials to run ({len(c.trials) - len(runnable)} expected refusals), "
          f"{sim:g} s simulated; loading and validating took {load_s:.1f} s; {os.cpu_count()} cores")
    print("  workers   wall [s]   trials/min   simulated s / wall s   per worker")
    for w in (int(x) for x in args.workers.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            res = run_campaign(c, Path(tmp), workers=w)
        n = res.count("ran")
        rate = res.sim_s / res.wall_s
        print(f"  {w:7d}   {res.wall_s:8.1f}   {60 * n / res.wall_s:10.1f}   {rate:20.1f}   {rate / w:10.1f}"
              + ("" if not res.failures else f"   ({len(res.failures)} trial(s) failed)"))


if __name__ == "__main__":
    main()
