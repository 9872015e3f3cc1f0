"""CAN layer figures: codec cost, and ZenohCanBus throughput and latency across two processes.

    python bench/bench_can.py [--frames 50000] [--latency-frames 2000] [--rate 1000]

Prints:
* codec encode / decode in us per frame (median of 5 runs, GyroRate and MotorCommand);
* one-way latency p50/p99 of GyroRate frames sent at ``--rate`` Hz from this process to a
  child process over a ZenohCanBus on loopback (receiver's ``time.time()`` minus the sender's
  stamp carried in the frame; one machine, one clock), with the receiver blocking in
  ``bus.recv(timeout)`` as a service would;
* throughput: ``--frames`` frames sent back to back, frames/s received by the child, and loss.

Loopback only: the parent listens on a free tcp/127.0.0.1 port, the child connects, multicast
scouting is off. Every loop is bounded in count and time.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import time
import timeit

import can

from drivers.can.codec import CanCodec

END_LATENCY = 0x7F0
END_BURST = 0x7F1
READY = 0x7F2


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(sorted_xs: list[float], q: float) -> float:
    return sorted_xs[min(len(sorted_xs) - 1, int(q * len(sorted_xs)))]


def bench_codec(n: int = 20000) -> None:
    for name, values in (
        ("GyroRate", {"rate_x": 1.234567, "rate_y": -0.5, "status": 0}),
        ("MotorCommand", {"drive_x": 3.21, "drive_y": -9.5, "enable": 1}),
    ):
        tx = CanCodec()
        enc = min(timeit.repeat(lambda: tx.encode(name, **values), number=n, repeat=5)) / n
        frames = [tx.encode(name, **values) for _ in range(n)]
        rx = CanCodec()
        runs = []
        for _ in range(5):
            rx.reset_counters()
            it = iter(frames)
            runs.append(timeit.timeit(lambda: rx.decode(next(it)), number=n) / n)
        print(f"codec {name:13s} encode {enc * 1e6:5.2f} us   decode {statistics.median(runs) * 1e6:5.2f} us")


def child(endpoint: str, channel: str, timeout_s: float) -> None:
    """Receiver: report one-way latencies, then burst throughput, on stdout."""
    bus = can.Bus(interface="zenoh", channel=channel, connect=[endpoint], ignore_config=True)
    rx = CanCodec()
    try:
        if not bus.wait_for_peers(10.0):
            sys.exit("child: no peer")
        bus.send(can.Message(arbitration_id=READY, data=b"", is_extended_id=False))
        deadline = time.monotonic() + timeout_s
        lat: list[float] = []
        while time.monotonic() < deadline:
            msg = bus.recv(0.5)
            if msg is None:
                continue
            now = time.time()
            if msg.arbitration_id == END_LATENCY:
                break
            rx.decode(msg)
            lat.append(now - msg.timestamp)
        n = 0
        t_first = t_last = 0.0
        while time.monotonic() < deadline:
            msg = bus.recv(0.5)
            if msg is None:
                continue
            if msg.arbitration_id == END_BURST:
                break
            t_last = time.perf_counter()
            if n == 0:
                t_first = t_last
            n += 1
        print(" ".join(f"{x:.9f}" for x in lat))
        print(n, f"{t_last - t_first:.6f}", bus.lost, rx.lost_frames("GyroRate"), sum(bus.rejected.values()))
    finally:
        bus.shutdown()


def bench_bus(frames: int, latency_frames: int, rate: float) -> None:
    endpoint, channel = f"tcp/127.0.0.1:{free_port()}", f"bench{free_port()}"
    bus = can.Bus(interface="zenoh", channel=channel, listen=[endpoint], ignore_config=True)
    proc = subprocess.Popen(
        [sys.executable, __file__, "--child", endpoint, channel, "--timeout", "60"],
        stdout=subprocess.PIPE,
        text=True,
    )
    tx = CanCodec()
    try:
        ready = bus.recv(15.0)
        if ready is None or ready.arbitration_id != READY:
            raise SystemExit("child did not come up")
        period = 1.0 / rate
        t_next = time.perf_counter()
        for i in range(latency_frames):
            t_next += period
            while (left := t_next - time.perf_counter()) > 0:
                if left > 2e-4:
                    time.sleep(left - 1.5e-4)
            bus.send(tx.encode("GyroRate", rate_x=(i % 1000) * 1e-3, rate_y=0.0, status=0))
        bus.send(can.Message(arbitration_id=END_LATENCY, data=b"", is_extended_id=False))
        time.sleep(0.05)
        burst = [can.Message(arbitration_id=0x110, data=i.to_bytes(8, "little"), is_extended_id=False) for i in range(frames)]
        t0 = time.perf_counter()
        for m in burst:
            bus.send(m)
        send_s = time.perf_counter() - t0
        bus.send(can.Message(arbitration_id=END_BURST, data=b"", is_extended_id=False))
        out, _ = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=5)
        bus.shutdown()
    lat_line, stat_line = out.strip().splitlines()[-2:]
    lat = sorted(float(x) for x in lat_line.split())
    n, span, lost, gaps, rejected = stat_line.split()
    print(
        f"zenoh one-way latency at {rate:.0f} Hz: p50 {pct(lat, 0.5) * 1e6:.0f} us  p99 {pct(lat, 0.99) * 1e6:.0f} us  "
        f"max {lat[-1] * 1e6:.0f} us  ({len(lat)}/{latency_frames} frames, counter gaps {gaps})"
    )
    rx_rate = (int(n) - 1) / float(span) if float(span) > 0 else float("nan")
    print(
        f"zenoh burst: {n}/{frames} frames received, {rx_rate:,.0f} frames/s received, "
        f"{frames / send_s:,.0f} frames/s sent, lost {lost}, rejected {rejected}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=50000, help="burst size for throughput")
    ap.add_argument("--latency-frames", type=int, default=2000)
    ap.add_argument("--rate", type=float, default=1000.0, help="send rate of the latency run, Hz")
    ap.add_argument("--child", nargs=2, metavar=("ENDPOINT", "CHANNEL"), help=argparse.SUPPRESS)
    ap.add_argument("--timeout", type=float, default=60.0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child, timeout_s=args.timeout)
        return
    if not (0 < args.frames <= 1_000_000 and 0 < args.latency_frames <= 100_000 and 0 < args.rate <= 20_000):
        raise SystemExit("bench_can: --frames <= 1e6, --latency-frames <= 1e5, --rate <= 20 kHz")
    load1, _, _ = os.getloadavg()
    print(f"load average {load1:.1f} on {os.cpu_count()} CPUs (figures swing with load)")
    bench_codec()
    bench_bus(args.frames, args.latency_frames, args.rate)


if __name__ == "__main__":
    main()
