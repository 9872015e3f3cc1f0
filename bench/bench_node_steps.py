"""CPU cost of the closed in-process loop, per simulated second and per node step (the price of
the safety chain and of anything else the nodes do).

    python bench/bench_node_steps.py [--seconds 2] [--repeats 5]

Runs the fault-free in-process trial (ideal camera, nothing logged) for ``--seconds`` of simulated
time ``--repeats`` times and prints the best (least disturbed) process CPU time of the whole loop,
then, from a profiled run, each node's share: on a shared machine the minimum over repeats is the
figure that means something. The loop runs as trials run it (fused, in lifted spans:
rig.nodes.loop_span), fused without the spans, and with the bench and the servo stepped one by
one, interleaved: the ratios are the spans' and the fused loop's gains.

Last, the floor: the arithmetic alone of the bench's and the servo's 5 kHz tick (physics, rate
observer, C_v, the three blocks' rows), with the nodes' own generated functions, in local
variables, with no message, check or method call. No per-tick Python stepping of this model can
go below it. Run it against another checkout
(``PYTHONPATH=/path/to/other python bench/bench_node_steps.py``) to compare.
"""

from __future__ import annotations

import argparse
import time

from rig.core.config import load_config
from rig.nodes.graph import FUSED_LOOP, in_process_nodes
from rig.nodes.loop_span import lifted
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

    modes = {"spans": "in lifted spans, as trials run", "fused": "the bench and the servo fused, no spans",
             "one by one": "the bench and the servo not fused"}

    def loop(profile: bool, mode: str = "spans") -> Scheduler:
        sched = Scheduler(round(1e9 / cfg.bench.physics_rate_hz))
        for n in in_process_nodes(prep.design):
            sched.add(n)
        if mode != "one by one":
            sched.fuse(*FUSED_LOOP, span=lifted if mode == "spans" else None)
        if profile:
            sched.profile()
        return sched

    cpu: dict[str, list[float]] = {mode: [] for mode in modes}
    for _ in range(args.repeats):
        for mode in modes:
            sched = loop(False, mode)
            t0 = time.process_time()
            sched.run_until(end_ns)
            cpu[mode].append(time.process_time() - t0)
    for mode, label in modes.items():
        c = cpu[mode]
        print(f"{mode}: {min(c) / args.seconds * 1e3:.0f} ms CPU per simulated second "
              f"(best of {args.repeats}; median {sorted(c)[len(c) // 2] / args.seconds * 1e3:.0f}): {label}")
    print(f"the spans' gain: {min(cpu['fused']) / min(cpu['spans']):.2f}x; the fused loop's: "
          f"{min(cpu['one by one']) / min(cpu['fused']):.2f}x")
    sched = loop(True)
    sched.run_until(end_ns)
    total = sum(sched.step_seconds.values())
    for name, s in sched.step_seconds.items():
        print(f"  {name:11s} {100 * s / total:5.1f} % of the node steps")
    nodes = {n.name: n for n in in_process_nodes(prep.design)}
    ticks = round(args.seconds * cfg.bench.physics_rate_hz)
    floor = min(_floor(nodes["bench"], nodes["servo"], ticks) for _ in range(args.repeats))
    print(f"floor (the bench's and the servo's arithmetic alone): {floor / args.seconds * 1e3:.0f} ms CPU per "
          f"simulated second, {floor / ticks * 1e6:.2f} us a tick")


def _floor(bench, servo, ticks: int) -> float:
    """CPU seconds of ``ticks`` bare ticks of the bench's and the servo's arithmetic (see above)."""
    tick = bench._tick
    cv_adv, cv_out = servo._cv_compiled
    observe = servo.observer.step
    alpha = servo.residual_alpha
    px, py, tx, ty = [0.0] * 3, [0.0] * 3, [0.0] * 2, [0.0] * 2
    cx, cy, ox, oy = [0.0] * 2, [0.0] * 2, [0.0] * 3, [0.0] * 3
    dx = dy = r0 = r1 = 0.0
    truth, gyro, motor = [], [], []
    vx, vy = 1e-3, 2e-3
    t0 = time.process_time()
    for k in range(ticks):
        px, py, tx, ty, rx_, ry_, yx, yy, wx, wy = tick(px, py, tx, ty, dx, dy, 1e-7 * k, 2e-7 * k)
        truth.append((rx_, ry_, yx, yy, dx, dy))
        r0 += alpha * (observe(ox, dx, wx) - r0)
        r1 += alpha * (observe(oy, dy, wy) - r1)
        ex, ey = vx - wx, vy - wy
        dx = cv_out(cx, ex)
        cx = cv_adv(cx, ex)
        dy = cv_out(cy, ey)
        cy = cv_adv(cy, ey)
        gyro.append((wx, wy))
        motor.append((dx, dy, vx, vy))
    return time.process_time() - t0

if __name__ == "__main__":
    main()
