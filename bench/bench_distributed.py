"""The distributed rig on this machine: latency, on-time cycles and lost messages.

    python bench/bench_distributed.py [--duration 10] [--camera synthetic|ideal] [--lockstep loop|servo|off]

Runs a real-time two-axis DCCC trial across the services (separate processes, Zenoh on
loopback, the velocity loop closed at 1 kHz over the CAN-over-Zenoh bus) and prints, from the
recorded MCAP: frame-to-command latency (frame received by the camera service -> first velocity
command computed from it received by the servo; measured by the servo from the command header's
frame_available_ns) p50/p99, the fraction of on-time 1 kHz velocity-loop cycles, tick jitter per
service, messages lost (publisher sequence gaps seen by the recorder, CAN frames lost, payloads
undecodable), and the tracking error against the in-process trial.

``--lockstep`` (``services.lockstep``) says what the virtual bench's clock waits for: ``loop``
(the default) gives the virtual world the in-process trial's timing however slow the machine;
``servo`` lets it see the frame-to-command latency the machine makes.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from rig.core.config import LOCKSTEPS, load_config
from rig.hosts.distributed import distributed_defaults, run_distributed
from rig.logs.mcap import read_messages
from rig.runners.trial import prepare, run_trial
from rig.signals.metrics import db


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--camera", default="synthetic", choices=("synthetic", "ideal"))
    ap.add_argument("--freq", default="0.5")
    ap.add_argument("--lockstep", default="loop", choices=LOCKSTEPS)
    args = ap.parse_args()
    cfg = load_config(cli={"duration_s": args.duration, "bench": {"camera": {"backend": args.camera}},
                           "services": {"lockstep": args.lockstep},
                           "waveform": {"name": "sine", "params": {"amplitude": "1mrad", "freq": args.freq}}},
                      environ={})
    cfg = distributed_defaults(cfg)
    prep = prepare(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        res = run_distributed(prep, Path(tmp) / "bench.mcap", log_dir=Path(tmp) / "logs")
        log = read_messages(res.out)
    last = {}
    for st in log.messages.get("rig/status", []):
        if st.state == "running":
            last[st.service] = st
    servo = last["servo"]
    servo_extra = json.loads(servo.json or "{}")
    print(f"{args.duration:g} s real-time distributed DCCC trial, camera {args.camera}, "
          f"servo at {cfg.servo.rate_hz:g} Hz over CAN-over-Zenoh")
    print(f"frame-to-command latency p50 {servo.latency_p50_us / 1e3:.2f} ms, p99 {servo.latency_p99_us / 1e3:.2f} ms "
          f"(goal p99 < 1 ms)")
    print(f"velocity-loop cycles on time: {100 * servo.on_time:.2f} % (goal >= 99 %)")
    print("tick lateness p50/p99 [us]: " + ", ".join(f"{k} {v.jitter_p50_us:.0f}/{v.jitter_p99_us:.0f}"
                                                   for k, v in sorted(last.items())))
    bench_clock = json.loads(last["bench"].json or "{}")
    if "stalls" in bench_clock:
        held = (f", {bench_clock['servo_holds']} wake-ups waiting for the servo ({bench_clock['servo_hold_ms']:.0f} ms, "
                f"gave up {bench_clock['servo_gave_up']}x)" if "servo_holds" in bench_clock else "")
        behind = f", {bench_clock['behind_ms']:.0f} ms of late wake-ups" if "behind_ms" in bench_clock else ""
        print(f"bench clock (lockstep {args.lockstep}): paused {bench_clock['paused_ms']:.0f} ms in total: "
              f"{bench_clock['stalls']} stalls of the bench process ({bench_clock['stall_ms']:.0f} ms){held}{behind}; "
              f"wall {res.wall_s:.1f} s for the whole run")
        ctl = json.loads(last["controller"].json or "{}")
        if "frame_waits" in ctl:
            print(f"barriers: the controller waited for {ctl['frame_waits']} frames ({ctl['frame_wait_ms']:.0f} ms, "
                  f"timed out {ctl['frame_wait_timed_out']}x), the servo for {servo_extra['command_waits']} "
                  f"commands or ticks ({servo_extra['command_wait_ms']:.0f} ms, timed out "
                  f"{servo_extra['command_wait_timed_out']}x)")
        print(f"frame-to-command latency on the bench clock p50 {servo_extra.get('latency_clock_p50_us', 0) / 1e3:.2f} ms, "
              f"p99 {servo_extra.get('latency_clock_p99_us', 0) / 1e3:.2f} ms")
    rec = res.recorder
    undecodable = sum(v.undecodable for v in last.values())
    print(f"lost: {rec.get('missing', 0)} messages (sequence gaps at the recorder), {undecodable} undecodable; "
          f"servo faults {servo_extra.get('faults', {})}")
    local = run_trial(prep)
    for ax in ("x", "y"):
        d, l = res.metrics.axes[ax], local.metrics.axes[ax]
        print(f"axis {ax}: rms error distributed {d.rms * 1e6:.2f} urad vs in-process {l.rms * 1e6:.2f} urad "
              f"({db(d.rms / l.rms):+.2f} dB); ETF {d.etf_db:.2f} vs {l.etf_db:.2f} dB")


if __name__ == "__main__":
    main()
