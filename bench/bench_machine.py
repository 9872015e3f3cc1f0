"""What this machine lets a 1 kHz loop do, with nothing else of the rig running.

    python bench/bench_machine.py [--seconds 3] [--rate 1000]

One Python loop sleeps to just before each deadline and spins the rest (the best a user-space
process can do without real-time scheduling), for ``--seconds``. Prints the lateness p50/p99/max,
how many wake-ups were more than 10 ms late (the host descheduling the vCPU), and the fraction of
cycles on time (less than half a period late): the floor under the distributed rig's figures
(``bench/bench_distributed.py``), which runs six such processes on the same cores.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def run(seconds: float, rate_hz: float) -> np.ndarray:
    period = round(1e9 / rate_hz)
    n = int(seconds * rate_hz)
    late = np.empty(n, dtype=np.int64)
    deadline = time.perf_counter_ns() + period
    for i in range(n):
        wait = deadline - time.perf_counter_ns() - 200_000
        if wait > 0:
            time.sleep(wait / 1e9)
        while (now := time.perf_counter_ns()) < deadline:
            pass
        late[i] = now - deadline
        deadline += period
        if now - deadline > 100 * period:   # stalled for long: resynchronise rather than burst
            deadline = now + period
    return late


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=3.0, help="how long the loop runs (default 3)")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate in Hz (default 1000)")
    args = ap.parse_args()
    if not 0 < args.seconds <= 60 or not 0 < args.rate <= 20000:
        ap.error("--seconds must be in (0, 60] and --rate in (0, 20000]")
    load = os.getloadavg()[0]
    late = run(args.seconds, args.rate) / 1e3   # us
    half = 0.5e6 / args.rate
    print(f"load average {load:.1f} on {os.cpu_count()} CPUs before the run")
    print(f"lone {args.rate:g} Hz loop for {args.seconds:g} s: lateness p50 {np.percentile(late, 50):.0f} us, "
          f"p99 {np.percentile(late, 99):.0f} us, max {late.max() / 1e3:.1f} ms; "
          f"{int((late > 10_000).sum())} wake-ups more than 10 ms late; "
          f"{100 * np.mean(late < half):.2f} % of cycles on time (< {half:.0f} us late)")


if __name__ == "__main__":
    main()
