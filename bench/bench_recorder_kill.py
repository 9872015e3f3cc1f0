"""The recorder killed (SIGKILL) at a random instant of a distributed trial, N times: how much of
the trial the killed recorder had not yet put on disk, how long the restarted one was away, and
what the trial said.

    python bench/bench_recorder_kill.py [--runs 10] [--duration 6] [--seed 1]

Each run is `rig trial --distributed --fault restart@T,service=recorder` (T uniform in
[1, duration - 3] s, from --seed) through the trial runner: the supervisor kills the recorder
and restarts it; the restarted recorder continues the trial in the next segment. Printed per run:
the kill time, the end of what the first segment holds (its last bench/truth sample; salvaged
as a killed writer left it), the loss before the kill (kill time - that end; the flight-recorder
bound is the writer's flush interval, 50 ms of log time, plus what was in flight), the gap until
the second segment begins, the verdict and the trial's exit status as `rig trial` gives it.
"""

from __future__ import annotations

import argparse
import dataclasses
import random
import shutil
import tempfile
from pathlib import Path

from rig.core.config import load_config
from rig.core.faultplan import parse_faults
from rig.hosts.distributed import distributed_defaults, run_distributed
from rig.logs.mcap import read_messages
from rig.runners.trial import prepare
from rig.runners.verdict import EXIT_ABORTED, EXIT_DATA_LOST
from rig.signals.metrics import concat_blocks


def one_run(at: float, duration: float, folder: Path) -> dict:
    cfg = distributed_defaults(load_config(cli={"duration_s": duration, "settle_s": 0.5,
                                                "bench": {"camera": {"backend": "ideal"}}}, environ={}), quiet=True)
    cfg = dataclasses.replace(cfg, faults=parse_faults([f"restart@{at:.3f}s,service=recorder"]))
    out = folder / "kill.mcap"
    res = run_distributed(prepare(cfg), out, log_dir=folder / "logs")   # the services' logs out of the table
    killed = float(res.injected[0].rsplit("t = ", 1)[1].split(" ")[0])
    alone = folder / "first-only.mcap"            # the first segment without its successors
    shutil.copyfile(out, alone)
    first = concat_blocks(read_messages(alone).messages["bench/truth"])
    log = read_messages(out)
    truth = concat_blocks(log.messages["bench/truth"])
    dt = float(truth.t[1] - truth.t[0]) if len(truth.t) > 1 else 0.0
    end_first = float(first.t[-1]) + dt
    later = truth.t[truth.t > end_first + dt / 2]
    code = EXIT_ABORTED if not res.completed else EXIT_DATA_LOST if (res.rode_through or res.log_warning) else 0
    return {"kill_s": killed, "first_ends_s": end_first, "lost_before_ms": (killed - end_first) * 1e3,
            "gap_s": (float(later[0]) - end_first) if len(later) else float("nan"),
            "segments": len(log.segments), "verdict": res.verdict, "exit": code,
            "covers_s": (float(truth.t[0]), float(truth.t[-1]) + dt)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    if not 1 <= args.runs <= 100 or args.duration < 4:
        ap.error("--runs in 1..100, --duration >= 4")
    rnd = random.Random(args.seed)
    rows = []
    print(f"{'run':>3} {'kill s':>7} {'1st ends s':>10} {'lost ms':>8} {'gap s':>6} {'segs':>4} {'covers s':>13} "
          f"{'verdict':>9} {'exit':>4}")
    for i in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="rig-kill-") as d:
            r = one_run(rnd.uniform(1.0, args.duration - 3.0), args.duration, Path(d))
        rows.append(r)
        print(f"{i + 1:3d} {r['kill_s']:7.3f} {r['first_ends_s']:10.3f} {r['lost_before_ms']:8.1f} {r['gap_s']:6.2f} "
              f"{r['segments']:4d} {r['covers_s'][0]:6.2f}-{r['covers_s'][1]:<6.2f} {r['verdict']:>9} {r['exit']:4d}",
              flush=True)
    lost = sorted(r["lost_before_ms"] for r in rows)
    print(f"lost before the kill: max {lost[-1]:.1f} ms, median {lost[len(lost) // 2]:.1f} ms over {len(rows)} runs; "
          f"exit {sorted({r['exit'] for r in rows})}, segments {sorted({r['segments'] for r in rows})}")


if __name__ == "__main__":
    main()
