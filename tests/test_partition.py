"""A network partition between two hosts of one rig: bench, servo and target in one network
namespace ("host A"), camera, controller and recorder in another ("host B"), joined by a veth
pair, the way a lab splits the rig over two machines (deploy/systemd/pts-rig-host-*.target).

The link goes down for 3 s mid-trial. Zenoh's lease (10 s) outlives it, so no service is lost:
in exact lockstep the bench waits for the servo, the servo for the controller's commands, and the
virtual world holds still through the partition and carries on after it: the trial completes, no
command or frame timeout fires, and the tracking error is that of a trial without a partition.

Runs where network namespaces can be made (root, iproute2); skips with the reason elsewhere.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rig.core.config import to_toml
from tests.conftest import trial_cfg

A, B = "ptsrig-a", "ptsrig-b"
ADDR = {A: "10.87.0.1", B: "10.87.0.2"}
HOSTS = {"bench": A, "servo": A, "target": A, "camera": B, "controller": B, "recorder": B}
BASE = 7447


def _can_make_namespaces() -> str | None:
    if os.geteuid() != 0:
        return "needs root to make network namespaces"
    if shutil.which("ip") is None:
        return "needs iproute2 (ip)"
    r = subprocess.run(["ip", "netns", "add", f"ptsrig-probe-{os.getpid()}"], capture_output=True, text=True)
    if r.returncode != 0:
        return f"cannot make a network namespace here: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "delete", f"ptsrig-probe-{os.getpid()}"], capture_output=True)
    return None


why_not = _can_make_namespaces()
pytestmark = [pytest.mark.zenoh, pytest.mark.skipif(why_not is not None, reason=why_not or "")]


def sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True, text=True)


@pytest.fixture
def two_hosts():
    for ns in (A, B):
        subprocess.run(["ip", "netns", "delete", ns], capture_output=True)
        sh("ip", "netns", "add", ns)
        sh("ip", "-n", ns, "link", "set", "lo", "up")
    sh("ip", "link", "add", "pa0", "netns", A, "type", "veth", "peer", "name", "pb0", "netns", B)
    for ns, dev in ((A, "pa0"), (B, "pb0")):
        sh("ip", "-n", ns, "addr", "add", f"{ADDR[ns]}/24", "dev", dev)
        sh("ip", "-n", ns, "link", "set", dev, "up")
    try:
        yield
    finally:
        for ns in (A, B):
            subprocess.run(["ip", "netns", "delete", ns], capture_output=True)


def endpoint(service: str) -> str:
    return f"tcp/{ADDR[HOSTS[service]]}:{BASE + list(HOSTS).index(service)}"


def zenoh_file(tmp: Path, name: str, listen: list[str], connect: list[str]) -> Path:
    p = tmp / f"{name}.json5"
    p.write_text(json.dumps({"mode": "peer", "scouting": {"multicast": {"enabled": False}},
                             "listen": {"endpoints": listen}, "connect": {"endpoints": connect},
                             "timestamping": {"enabled": {"router": True, "peer": True, "client": True}}}))
    return p


def test_a_three_second_partition_between_the_hosts_holds_the_virtual_world_and_the_trial_completes(two_hosts,
                                                                                                 tmp_path):
    cfg = trial_cfg(duration_s=6.0, settle_s=1.0, rig_id="split", bench={"camera": {"backend": "synthetic"}},
                    servo={"rate_hz": 1000.0}, controller={"delay_source": "stamp"},
                    services={"can_channel": "split", "can_zenoh": "loopback"}, log={"frame_crop": 32},
                    waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "0.5"}})
    config = tmp_path / "rig.toml"
    config.write_text(to_toml(cfg))
    procs = []
    logs = tmp_path / "logs"
    logs.mkdir()
    try:
        for name, ns in HOSTS.items():
            others = [endpoint(s) for s in HOSTS if s != name]
            zc = zenoh_file(tmp_path, name, [endpoint(name)], others)
            # The CAN bus stays on host A (bench, servo and target are its members): loopback there.
            procs.append(subprocess.Popen(
                ["ip", "netns", "exec", ns, sys.executable, "-m", "rig.cli", "serve", name, "--config", str(config),
                 "--zenoh-config", str(zc), "--set", f"services.base_port={BASE}"] +
                (["--out-dir", str(tmp_path / "rec")] if name == "recorder" else []),
                stdout=open(logs / f"{name}.log", "wb"), stderr=subprocess.STDOUT))
        runner = zenoh_file(tmp_path, "runner", [], [endpoint(s) for s in HOSTS])
        out = tmp_path / "split.mcap"
        trial = subprocess.Popen(
            ["ip", "netns", "exec", B, sys.executable, "-m", "rig.cli", "trial", "--distributed", "--attach",
             "--rig", "split", "--config", str(config), "--zenoh-config", str(runner), "--quiet",
             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        # Cut the link once the trial runs (the recorder has opened its file), for 3 s.
        deadline = time.monotonic() + 600
        while not list((tmp_path / "rec").glob("*.mcap")) and time.monotonic() < deadline and trial.poll() is None:
            time.sleep(0.2)
        time.sleep(2.0)
        sh("ip", "-n", A, "link", "set", "pa0", "down")
        time.sleep(3.0)
        sh("ip", "-n", A, "link", "set", "pa0", "up")
        output, _ = trial.communicate(timeout=900)
        assert trial.returncode == 0, output
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    from rig.logs.mcap import read_messages
    from rig.signals.metrics import concat_blocks

    log = read_messages(next((tmp_path / "rec").glob("*.mcap")))
    faults = {f.code for f in log.messages.get("rig/faults", [])}
    assert not faults & {"velocity_cmd_timeout", "gyro_timeout", "frames_stale"} and not any(
        c.startswith("peer_lost") for c in faults), faults
    bench = [json.loads(st.json) for st in log.messages["rig/status"] if st.service == "bench"][-1]
    assert bench["servo_hold_ms"] >= 2500, bench                # the world held through the partition
    truth = concat_blocks(log.messages["bench/truth"])
    assert (truth.t[1:] - truth.t[:-1]).max() < 1e-3            # and has no gap
    err = truth["target_x"] - truth["mirror_x"]
    start = [e.header.stamp_ns for e in log.messages["trial/events"]][0] * 1e-9
    during = (truth.t > start + 1.0) & (truth.t < start + 6.0)
    assert abs(err[during]).max() < 60e-6, abs(err[during]).max()
