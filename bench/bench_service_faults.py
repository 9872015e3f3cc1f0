"""Every service of a distributed trial killed, stopped for 2 s and restarted, one at a time: what
the rig did and what the trial said, measured from each log alone (the README's table).

    python bench/bench_service_faults.py [--duration 5] [--at 2] [--services bench,servo,...] [--kinds kill,stop,restart]

Each run is `rig trial --distributed --fault KIND@AT[:2s],service=NAME` through the trial
runner (six processes, exact lockstep on the bench's clock, DCCC on a 1 mrad 0.5 Hz circle, ideal
camera; the synthetic camera for the camera service's own rows, which the ideal camera does
without). Printed per run, as a Markdown row: the verdict and `rig trial`'s exit status, the
reason (or what was ridden through), from the log: when the drive at the motor reached zero after
the fault (bench truth: the drive the motor driver applied), when the servo's velocity command did
(its own log), the peak true error from the fault on, the largest mirror angle of the trial
(limit switch 40 mrad, mechanical stops 50 mrad) and the faults the nodes raised.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from rig.analysis.effects import fault_effects
from rig.core.config import load_config
from rig.core.faultplan import parse_faults
from rig.hosts.distributed import distributed_defaults, run_distributed
from rig.logs.mcap import read_messages
from rig.nodes.graph import NAMES
from rig.runners.trial import prepare
from rig.runners.verdict import EXIT_ABORTED, EXIT_DATA_LOST
from rig.signals.metrics import Signals, concat_blocks


def fmt(x, spec=".1f"):
    return "-" if x is None else format(x, spec)


def one(kind: str, service: str, at: float, duration: float, folder: Path) -> str:
    spec = f"{kind}@{at:g}s" + (":2s" if kind == "stop" else "") + f",service={service}"
    camera = "synthetic" if service == "camera" else "ideal"
    cfg = distributed_defaults(load_config(cli={
        "duration_s": duration, "settle_s": 1.0, "bench": {"camera": {"backend": camera}},
        "waveform": {"name": "sine", "params": {"amplitude": "1mrad", "freq": "0.5"}}}, environ={}), quiet=True)
    cfg = dataclasses.replace(cfg, faults=parse_faults([spec]))
    t0 = time.perf_counter()
    res = run_distributed(prepare(cfg), folder / "f.mcap", log_dir=folder / "logs")
    wall = time.perf_counter() - t0
    code = EXIT_ABORTED if not res.completed else EXIT_DATA_LOST if (res.rode_through or res.log_warning) else 0
    log = read_messages(res.out)
    origin = res.origin_ns * 1e-9
    truth = res.truth if res.truth is not None else Signals(np.zeros(0), {})
    motor = concat_blocks(log.messages["servo/motor"]) if log.messages.get("servo/motor") else None
    if motor is not None:
        motor = Signals(motor.t - origin, motor.values)
    events = log.messages.get("trial/events", [])
    effects = fault_effects(truth, motor, events, log.messages.get("rig/faults", []), cfg.settle_s,
                            origin_s=origin) if truth.t.size and motor is not None else []
    fe = effects[0] if effects else None
    mirror = (max(float(np.abs(truth["mirror_x"]).max()), float(np.abs(truth["mirror_y"]).max())) * 1e3
              if truth.t.size else None)
    said = res.reason if not res.completed else ("; ".join(res.rode_through) or "the trial ran to its end")
    actions = ", ".join(a for a in (fe.actions if fe else ()) if not a.startswith("bench.clock"))
    verdict = f"**{res.verdict}**, exit {code}" if code else f"{res.verdict}, exit 0"
    return (f"| `{spec}` | {verdict} | {said} | {fmt(fe.drive_zero_ms if fe else None)} | "
            f"{fmt(fe.vcmd_zero_ms if fe else None)} | {fmt(fe.peak_urad if fe else None, '.0f')} | "
            f"{fmt(mirror, '.2f')} | {actions or '-'} | {wall:.0f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--at", type=float, default=2.0)
    ap.add_argument("--services", default=",".join(NAMES))
    ap.add_argument("--kinds", default="kill,stop,restart")
    args = ap.parse_args()
    services = [s for s in args.services.split(",") if s]
    kinds = [k for k in args.kinds.split(",") if k]
    bad = [s for s in services if s not in NAMES] + [k for k in kinds if k not in ("kill", "stop", "restart")]
    if bad or not 1.0 <= args.at <= args.duration - 1.0:
        ap.error(f"unknown {bad}" if bad else "--at must leave 1 s before and after it")
    print("| fault | verdict | reason / rode through | drive 0 after [ms] | v_cmd 0 after [ms] | peak error "
          "[urad] | mirror max [mrad] | the nodes raised | wall [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for service in services:
        for kind in kinds:
            with tempfile.TemporaryDirectory(prefix="rig-fault-") as d:
                print(one(kind, service, args.at, args.duration, Path(d)), flush=True)


if __name__ == "__main__":
    main()
