"""What the per-sample plot channels (plot/*) cost a trial: deriving and encoding them on the loop's
thread, and writing them on the MCAP writer's thread.

    python bench/bench_plot.py [--duration 10] [--rate 1000]

Runs the same trial (ideal camera, no frames: the plot channels' share is largest there) with
``log.plot_rate_hz`` = 0 and = RATE, and prints, per simulated second, the CPU time of the calling
thread (time.thread_time: steadier than wall time on a shared machine) and of the writer thread,
the messages and the file size added.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rig.core.config import load_config
from rig.logs import mcap as mcaplog
from rig.runners.trial import prepare, run_trial


def one(duration: float, rate: float, out: Path) -> dict:
    cfg = load_config(cli={"duration_s": duration, "bench": {"camera": {"backend": "ideal"}},
                           "log": {"frames": "none", "plot_rate_hz": rate}}, environ={})
    writer = {}
    original = mcaplog.McapRecorder.close

    def close(self):
        original(self)
        writer["busy_s"] = self.busy_s
        writer["count"] = self.count
    mcaplog.McapRecorder.close = close
    try:
        t0 = time.thread_time()
        w0 = time.perf_counter()
        run_trial(prepare(cfg), out)
        cpu = time.thread_time() - t0
        wall = time.perf_counter() - w0
    finally:
        mcaplog.McapRecorder.close = original
    return {"cpu_s": cpu, "wall_s": wall, "writer_s": writer["busy_s"], "messages": writer["count"],
            "bytes": out.stat().st_size}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=500.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        off = one(args.duration, 0.0, Path(d) / "off.mcap")
        on = one(args.duration, args.rate, Path(d) / "on.mcap")
    per = 1.0 / args.duration
    print(f"{args.duration:g} s trial, ideal camera, no frames; plot channels at {args.rate:g} Hz vs none")
    for name, key, scale, unit in (("loop thread CPU", "cpu_s", 1e3, "ms"), ("writer thread", "writer_s", 1e3, "ms"),
                                   ("wall", "wall_s", 1e3, "ms"), ("messages", "messages", 1, ""),
                                   ("file size", "bytes", 1e-6, "MB")):
        a, b = off[key] * per * scale, on[key] * per * scale
        print(f"  {name:16} per simulated s: {a:10.2f} -> {b:10.2f} {unit}  (+{b - a:.2f}, {100 * (b - a) / a:+.0f} %)")
    extra = (on["messages"] - off["messages"]) or 1
    print(f"  per plot message: {(on['cpu_s'] - off['cpu_s']) / extra * 1e6:.2f} us loop thread, "
          f"{(on['writer_s'] - off['writer_s']) / extra * 1e6:.2f} us writer thread, "
          f"{(on['bytes'] - off['bytes']) / extra:.1f} B in the file")


if __name__ == "__main__":
    main()
