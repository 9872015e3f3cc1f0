"""CPU cost of the closed in-process loop, per simulated second and per node step (the price of
the safety chain and of anything else the nodes do).

    python bench/bench_node_steps.py [--seconds 2] [--repeats 5]

Runs the fault-free in-process trial (ideal camera, nothing logged) for ``--seconds`` of simulated
time ``--repeats`` times and prints the best (least disturbed) process CPU time of the whole loop,
then, from a profiled run, each node's share: on a shared machine the minimum over repeats is the
figure that means something. The loop runs with the bench and the servo fused (as trials run) and,
interleaved with it, stepped one by one: the ratio of the two is the fused loop's gain. Run it against another checkout
(``PYTHONPATH=/path/to/other python bench/bench_node_steps.py``) to compare.
"""

from __future__ import annotations

import argparse
import time

from rig.core.config import load_config
from rig.nodes.graph import FUSED_LOOP, in_process_nodes
from rig.runners.scheduler import Scheduler
from rig.runners.trial import prepare


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    cfg = load_config(cli={"duration_s": max(args.seconds, 1.0), "bench": {"camera": {"backend": "ideal"}}},
                      environ={})
    prep = prepare(cfg)
    end_ns = round(args.seconds * 1e9)

    def loop(profile: bool, fuse: bool = True) -> Scheduler:
        sched = Scheduler(round(1e9 / cfg.bench.physics_rate_hz))
        for n in in_process_nodes(prep.design):
            sched.add(n)
        if fuse:
            sched.fuse(*FUSED_LOOP)
        if profile:
            sched.profile()
        return sched

    cpu: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(args.repeats):
        for fuse in (True, False):
            sched = loop(False, fuse)
            t0 = time.process_time()
            sched.run_until(end_ns)
            cpu[fuse].append(time.process_time() - t0)
    for fuse, label in ((True, "whole loop"), (False, "one by one")):
        c = cpu[fuse]
        print(f"{label}: {min(c) / args.seconds * 1e3:.0f} ms CPU per simulated second "
              f"(best of {args.repeats}; median {sorted(c)[len(c) // 2] / args.seconds * 1e3:.0f})"
              + (" with the bench and the servo fused" if fuse else ": the bench and the servo not fused"))
    print(f"fused loop's gain: {min(cpu[False]) / min(cpu[True]):.2f}x")
    sched = loop(True)
    sched.run_until(end_ns)
    total = sum(sched.step_seconds.values())
    for name, s in sched.step_seconds.items():
        print(f"  {name:11s} {100 * s / total:5.1f} % of the node steps")

if __name__ == "__main__":
    main()
