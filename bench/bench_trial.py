"""Real-time factor of a virtual trial and where the time goes.

    python bench/bench_trial.py [--duration 20] [--compression lz4] [--frames all|none]
                                [--camera synthetic|ideal] [--crop N] [--full-frame-every S] [--no-log]
    python bench/bench_trial.py --cases      # the issue's cases in one run, with their goals

A 20 s two-axis DCCC trial at the paper's rates (5 kHz physics and velocity loop, 1 kHz
controller, 50 Hz 640x480 frames rendered and centroided), logged to MCAP as the defaults say
(a 64x64 crop around the spot every frame and a whole frame every second). Prints the
real-time factor, the size on disk and a breakdown: physics, control, rendering,
centroiding, encoding, logging.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rig.vision import render as vcam

from rig.core.config import load_config
from rig.logs.writer import WRITERS
from rig.runners.trial import prepare, run_trial


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--compression", default="lz4", choices=("lz4", "zstd", "none"))
    ap.add_argument("--frames", default="all", choices=("all", "none"))
    ap.add_argument("--camera", default="synthetic", choices=("synthetic", "ideal"))
    ap.add_argument("--crop", type=int, default=64, help="log NxN frame crops (0: every frame whole)")
    ap.add_argument("--full-frame-every", type=float, default=1.0, metavar="S",
                    help="with crops, a whole frame every S s (0: never)")
    ap.add_argument("--no-log", action="store_true", help="run without writing an MCAP")
    ap.add_argument("--no-fuse", action="store_true",
                    help="step the bench and the servo one by one, not as one fused loop (to compare)")
    ap.add_argument("--no-spans", action="store_true",
                    help="fused, but never as lifted spans of the velocity loop (to compare)")
    ap.add_argument("--writer", default="process", choices=WRITERS,
                    help="the MCAP writer: its own process (rig trial's) or a thread of the trial's")
    ap.add_argument("--cases", action="store_true", help="run the acceptance cases and print their table")
    args = ap.parse_args()
    if args.cases:
        cases(args)
        return
    one(args, verbose=True)


# (label, crop, whole frame every S, log, fused, spans, goal): issue 13's acceptance cases, and two
# to compare the lifted spans and the fused velocity loop with
CASES = [("default: 64x64 crops + a whole frame every 1 s", 64, 1.0, True, True, True, None),
         ("64x64 crops, every frame", 64, 0.0, True, True, True, 30.0),
         ("every frame whole", 0, 0.0, True, True, True, 12.0),
         ("logging off", 64, 1.0, False, True, True, 45.0),
         ("logging off, fused but no lifted spans", 64, 1.0, False, True, False, None),
         ("logging off, bench and servo stepped one by one", 64, 1.0, False, False, False, None)]


def cases(args) -> None:
    for label, crop, whole, log, fused, spans, goal in CASES:
        args.crop, args.full_frame_every, args.no_log, args.no_fuse, args.no_spans = (
            crop, whole, not log, not fused, not spans)
        rtf, size = one(args, verbose=False)
        print(f"  {label:48} {rtf:5.1f}x  {size / 1e6:7.1f} MB" + (f"  (goal >= {goal:g}x)" if goal else ""),
              flush=True)


def one(args, verbose: bool) -> tuple[float, int]:

    # Rendering is planned in the bench's step (the random draws, the spot patch) and the pixels
    # made when the camera node first reads them (rig.vision.render.SyntheticCamera.plan): both
    # are timed, and taken out of the bench's and the camera node's steps.
    planned_s, pixels_s = [0.0], [0.0]

    def timed(plan):
        def timed_plan(self, *a, **k):
            t0 = time.perf_counter()
            try:
                make = plan(self, *a, **k)
            finally:
                planned_s[0] += time.perf_counter() - t0

            def timed_make():
                t1 = time.perf_counter()
                try:
                    return make()
                finally:
                    pixels_s[0] += time.perf_counter() - t1
            return timed_make
        return timed_plan

    originals = vcam.SyntheticCamera.plan, vcam.SyntheticCamera.plan_blank
    vcam.SyntheticCamera.plan, vcam.SyntheticCamera.plan_blank = (timed(f) for f in originals)
    try:
        return _run_one(args, verbose, planned_s, pixels_s)
    finally:
        vcam.SyntheticCamera.plan, vcam.SyntheticCamera.plan_blank = originals


def _run_one(args, verbose: bool, planned_s, pixels_s) -> tuple[float, int]:
    cfg = load_config(cli={"duration_s": args.duration, "bench": {"camera": {"backend": args.camera}},
                           "log": {"compression": args.compression, "frames": args.frames,
                                   "frame_crop": args.crop, "full_frame_s": args.full_frame_every}},
                      environ={})
    prep = prepare(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        res = run_trial(prep, None if args.no_log else out, profile=verbose, fuse=not args.no_fuse,
                        spans=not args.no_spans,
                        writer=args.writer)
        size = 0 if args.no_log else out.stat().st_size
    if not verbose:
        return res.realtime_factor, size
    t = res.timing
    steps = {k[5:]: v for k, v in t.items() if k.startswith("step:")}
    rows = [
        ("velocity loop spans (bench + servo, lifted)", steps.get("loop span", 0.0)),
        ("physics (bench, less rendering)", steps.get("bench", 0.0) - planned_s[0]),
        ("rendering (synthetic frames)", planned_s[0] + pixels_s[0]),
        ("centroiding (camera node)", steps.get("camera", 0.0) - pixels_s[0]),
        ("control (controller + servo + target)",
         steps.get("controller", 0.0) + steps.get("servo", 0.0) + steps.get("target", 0.0)),
        ("encoding (protobuf)", t.get("encode", 0.0)),
        ("logging: waiting for the writer at close", t.get("log_wait_at_close", 0.0)),
    ]
    accounted = sum(v for _, v in rows)
    rows.append(("scheduler, routing, queue hand-off (rest)", res.wall_s - accounted))
    frames = ("no frames" if args.frames == "none" else "every frame whole" if not args.crop else
              f"{args.crop}x{args.crop} crops" + (f" + a whole frame every {args.full_frame_every:g} s"
                                                  if args.full_frame_every else ""))
    print(f"{args.duration:g} s two-axis {cfg.controller.kind} trial, camera {args.camera}, {frames}, "
          f"{args.compression}: {res.messages} messages, {size / 1e6:.1f} MB" + (" (not logged)" if args.no_log else ""))
    print(f"wall {res.wall_s:.2f} s -> real-time factor {res.realtime_factor:.1f}x")
    for name, v in rows:
        print(f"  {name:45} {v:7.3f} s  {100 * v / res.wall_s:5.1f} %")
    print(f"  {f'(writer {args.writer}, in parallel: MCAP chunks + compression)':45} {t.get('log_writer', 0.0):7.3f} s")
    return res.realtime_factor, size


if __name__ == "__main__":
    main()
