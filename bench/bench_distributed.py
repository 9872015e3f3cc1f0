"""The distributed rig on this machine: how fast the lockstep runs, each hop's latency, where the
wall time goes, and how the result compares with the in-process trial.

    python bench/bench_distributed.py [--duration 10] [--camera synthetic|ideal] [--lockstep loop|servo|off]
                                      [--frame-crop N] [--loop-cpus auto|off|CPUS]

Runs the default six-service trial (separate processes, Zenoh on loopback, the velocity loop
closed at 1 kHz over the CAN-over-Zenoh bus) with `rig trial --distributed`'s own runner, and
prints from the services' last status and the recorded MCAP:

* the real-time factor while the trial ran (virtual seconds per wall second, start-up excluded;
  >= 1 is faster than real time), and the whole run's wall time with start-up;
* per hop, the latency from publication to receipt (p50/p99; Zenoh's sample timestamps, the CAN
  frames' send stamps): gyro bench -> servo, drive servo -> bench, setpoints target -> bench,
  frames bench -> camera, boresight camera -> controller, commands controller -> servo;
* where the wall time goes: each service's CPU during the trial (its start-up left out), the
  machine's (how much the VM's host stole), and how long the bench's clock held for the servo's
  answers, for the target's setpoints, and through its own process's stalls; which CPUs the
  bench and the servo ran on (``services.loop_cpus``, rig/hosts/affinity.py);
* messages lost, and RMS / ETF against the in-process trial of the same configuration.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import psutil   # installed with dask's distributed

from rig.core.config import LOCKSTEPS, load_config
from rig.hosts.distributed import distributed_defaults, run_distributed
from rig.logs.mcap import read_messages
from rig.runners.trial import prepare, run_trial
from rig.signals.metrics import db

HOPS = [("gyro, bench -> servo", "servo", "link/gyro"), ("drive, servo -> bench", "bench", "link/drive"),
        ("setpoints, target -> bench", "bench", "link/target"), ("frames, bench -> camera", "camera", "link/frame"),
        ("boresight, camera -> controller", "controller", "camera/boresight"),
        ("commands, controller -> servo", "servo", "controller/velocity_cmd")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--camera", default="synthetic", choices=("synthetic", "ideal"))
    ap.add_argument("--freq", default="0.5")
    ap.add_argument("--lockstep", default="loop", choices=LOCKSTEPS)
    ap.add_argument("--frame-crop", type=int, default=None, metavar="N",
                    help="log.frame_crop (default: the config's, 64; 0: every frame logged whole)")
    ap.add_argument("--loop-cpus", default="auto", metavar="auto|off|CPUS",
                    help="services.loop_cpus: where the bench and the servo run (default auto: one CPU)")
    args = ap.parse_args()
    log = {} if args.frame_crop is None else {"frame_crop": args.frame_crop}
    cfg = load_config(cli={"duration_s": args.duration, "bench": {"camera": {"backend": args.camera}},
                           "services": {"lockstep": args.lockstep, "loop_cpus": args.loop_cpus}, "log": log,
                           "waveform": {"name": "sine", "params": {"amplitude": "1mrad", "freq": args.freq}}},
                      environ={})
    cfg = distributed_defaults(cfg, quiet=True)
    prep = prepare(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        before = psutil.cpu_times()
        res = run_distributed(prep, Path(tmp) / "bench.mcap", log_dir=Path(tmp) / "logs")
        machine = psutil.cpu_times()
        log = read_messages(res.out)
    last, first = {}, {}
    origin = log.origin_ns or 0
    for st, t in zip(log.messages.get("rig/status", []), log.log_times.get("rig/status", [])):
        if st.state == "running":
            last[st.service] = (st, json.loads(st.json or "{}"))
            if t >= origin:          # (the first of the trial: its CPU before is the service's start-up)
                first.setdefault(st.service, last[st.service])
    print(f"{args.duration:g} s distributed DCCC trial, camera {args.camera}, servo at {cfg.servo.rate_hz:g} Hz over "
          f"CAN-over-Zenoh, lockstep {args.lockstep}: {res.verdict}")
    print(f"real-time factor while the trial ran: {res.realtime_factor:.2f}x ({res.sim_s:.1f} s in "
          f"{res.run_wall_s:.1f} s of wall time; {res.wall_s:.1f} s with start-up and stop)")
    print("hop latency, publication -> receipt, p50 / p99 [ms]:")
    for label, service, topic in HOPS:
        hop = last.get(service, (None, {}))[1].get("hops_us", {}).get(topic)
        if hop:
            print(f"  {label:34} {hop[0] / 1e3:7.3f} / {hop[1] / 1e3:7.3f}")
    def cpu(k: str) -> str:      # process time between the service's first and last status of the trial
        (a, ja), (b, jb) = first.get(k, last[k]), last[k]
        return f"{k} {jb.get('cpu_s', 0) - ja.get('cpu_s', 0):.1f} in {b.uptime_s - a.uptime_s:.1f}"
    print("CPU per service during the trial [s of CPU in s of wall time, between its first and last status; "
          "2 cores]: " + ", ".join(cpu(k) for k in sorted(last)))
    # (guest time is counted in user time already)
    d = {k: getattr(machine, k) - getattr(before, k) for k in machine._fields if not k.startswith("guest")}
    share = {k: 100 * v / (sum(d.values()) or 1) for k, v in d.items()}
    # steal (Linux): CPU time the VM's host took away from this machine
    print(f"the machine over the whole run: {share['user'] + share.get('nice', 0):.0f} % user, "
          f"{share['system']:.0f} % system, {share['idle']:.0f} % idle, "
          f"{share.get('steal', 0):.0f} % stolen by the VM's host")
    bench = last.get("bench", (None, {}))[1]
    print(f"CPUs the lockstep's pair ran on (services.loop_cpus = {args.loop_cpus}): "
          + ", ".join(f"{k} {','.join(map(str, last[k][1].get('cpus') or ['?']))}" for k in ("bench", "servo")
                      if k in last))
    if "servo_hold_ms" in bench:
        print(f"bench clock held {bench['servo_hold_ms'] / 1e3:.1f} s for the servo's answers, "
              f"{bench.get('target_hold_ms', 0) / 1e3:.1f} s for the target's setpoints; its own process "
              f"stalled {bench['stalls']} times ({bench['stall_ms'] / 1e3:.1f} s)")
    controller = last.get("controller", (None, {}))[1]
    servo = last.get("servo", (None, {}))[1]
    if "frame_wait_ms" in controller:
        print(f"the controller waited {controller['frame_wait_ms'] / 1e3:.2f} s for frames, the servo "
              f"{servo.get('command_wait_ms', 0) / 1e3:.2f} s for commands")
    rec = res.recorder
    undecodable = sum(v[0].undecodable for v in last.values())
    print(f"lost: {rec.get('missing', 0)} messages (sequence gaps at the recorder), {undecodable} undecodable")
    local = run_trial(prep)
    for ax in ("x", "y"):
        d, loc = res.metrics.axes[ax], local.metrics.axes[ax]
        print(f"axis {ax}: rms error distributed {d.rms * 1e6:.3f} urad vs in-process {loc.rms * 1e6:.3f} urad "
              f"({db(d.rms / loc.rms):+.3f} dB); ETF {d.etf_db:.3f} vs {loc.etf_db:.3f} dB")


if __name__ == "__main__":
    main()
