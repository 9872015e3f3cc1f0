"""Real-time factor of a virtual trial and where the time goes.

    python bench/bench_trial.py [--duration 20] [--compression lz4] [--frames all|none] [--camera synthetic|ideal]

Default: the acceptance case, a 20 s two-axis DCCC trial at the paper's rates (5 kHz physics and
velocity loop, 1 kHz controller, 50 Hz full 640x480 frames rendered and centroided), everything
logged to MCAP. Prints the real-time factor and a breakdown: physics, control, rendering,
centroiding, encoding, logging.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rig.vision import render as vcam

from rig.core.config import load_config
from rig.runners.trial import prepare, run_trial


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--compression", default="lz4", choices=("lz4", "zstd", "none"))
    ap.add_argument("--frames", default="all", choices=("all", "none"))
    ap.add_argument("--camera", default="synthetic", choices=("synthetic", "ideal"))
    ap.add_argument("--crop", type=int, default=0, help="log NxN frame crops (0: full frames)")
    args = ap.parse_args()

    render_s = [0.0]
    original = vcam.SyntheticCamera.render

    def timed_render(self, *a, **k):
        t0 = time.perf_counter()
        try:
            return original(self, *a, **k)
        finally:
            render_s[0] += time.perf_counter() - t0

    vcam.SyntheticCamera.render = timed_render
    cfg = load_config(cli={"duration_s": args.duration, "bench": {"camera": {"backend": args.camera}},
                           "log": {"compression": args.compression, "frames": args.frames,
                                   "frame_crop": args.crop}}, environ={})
    prep = prepare(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        res = run_trial(prep, out, profile=True)
        size = out.stat().st_size
    t = res.timing
    steps = {k[5:]: v for k, v in t.items() if k.startswith("step:")}
    rows = [
        ("physics (bench, less rendering)", steps.get("bench", 0.0) - render_s[0]),
        ("rendering (synthetic frames)", render_s[0]),
        ("centroiding (camera node)", steps.get("camera", 0.0)),
        ("control (controller + servo + target)",
         steps.get("controller", 0.0) + steps.get("servo", 0.0) + steps.get("target", 0.0)),
        ("encoding (protobuf)", t.get("encode", 0.0)),
        ("logging: waiting for the writer at close", t.get("log_wait_at_close", 0.0)),
    ]
    accounted = sum(v for _, v in rows)
    rows.append(("scheduler, routing, queue hand-off (rest)", res.wall_s - accounted))
    print(f"{args.duration:g} s two-axis {cfg.controller.kind} trial, camera {args.camera}, frames {args.frames}, "
          f"{args.compression}: {res.messages} messages, {size / 1e6:.1f} MB")
    print(f"wall {res.wall_s:.2f} s -> real-time factor {res.realtime_factor:.1f}x (goal >= 20x)")
    for name, v in rows:
        print(f"  {name:45} {v:7.3f} s  {100 * v / res.wall_s:5.1f} %")
    print(f"  {'(writer thread, in parallel: MCAP chunks + compression)':45} {t.get('log_writer_thread', 0.0):7.3f} s")


if __name__ == "__main__":
    main()
