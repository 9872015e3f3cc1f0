"""The rig as separate service processes over Zenoh on loopback (multicast scouting off).

Each test group uses its own port plan so that it never meets another rig on this machine.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh

from rig.core import messages as m
from rig.core.config import to_toml
from rig.core.faultplan import parse_faults
from rig.core.topics import STATUS, VELOCITY_CMD, key
from rig.hosts.clock import FollowedClock
from rig.hosts.distributed import (
    distributed_defaults,
    recorder_call,
    run_distributed,
    wait_live,
)
from rig.hosts.host import ZenohTransport
from rig.hosts.session import client_config, open_session
from rig.hosts.supervisor import Supervisor
from rig.logs.mcap import read_messages
from rig.nodes.graph import services_for
from rig.runners.trial import prepare, run_trial
from rig.signals.metrics import concat_blocks, db
from tests.conftest import trial_cfg


def free_base_port() -> int:
    """A base port whose plan (base..base+5 and the CAN bus at base+20..base+25) is free now,
    below the kernel's ephemeral ports (the product's own choice for an ad-hoc rig)."""
    from rig.hosts.session import free_port_plan

    return free_port_plan()


def rig_cfg(base_port: int, **over):
    over.setdefault("servo", {}).setdefault("rate_hz", 1000.0)
    over.setdefault("controller", {}).setdefault("delay_source", "stamp")
    return trial_cfg(services={"base_port": base_port, "can_channel": f"t{base_port}"}, rig_id=f"t{base_port}", **over)


# ----------------------------------------------------------------------------- exact lockstep

CONTROL_PATH = ("camera/boresight", "controller/velocity_cmd", "servo/motor", "servo/gyro", "bench/truth",
                "target/setpoint", "controller/telemetry")


@contextmanager
def busy_cores(n: int = 3, seconds: float = 600.0):
    """``n`` busy processes beside the test (a loaded CI machine), each bounded by ``seconds``."""
    procs = [subprocess.Popen([sys.executable, "-c", f"import time\nend = time.time() + {seconds}\n"
                               "while time.time() < end: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def control_payloads(path: Path, end_s: float) -> dict[str, list[tuple[int, bytes]]]:
    """The control path's payloads, as (stamp, bytes), of everything stamped within the trial."""
    from mcap.reader import make_reader

    out: dict[str, list] = {t: [] for t in CONTROL_PATH}
    with open(path, "rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages(topics=["/" + t for t in CONTROL_PATH]):
            if message.publish_time < end_s * 1e9:
                out[channel.topic[1:]].append((message.publish_time, message.data))
    return {t: sorted(v) for t, v in out.items()}


def exact_cfg(base: int):
    return rig_cfg(base, duration_s=4.0, settle_s=1.0, seed=5, controller={"kind": "dccc"},
                   bench={"gyro_noise": 1e-5, "camera": {"read_noise_sigma": 2.0}},
                   waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "0.5"}})


@pytest.fixture(scope="module")
def exact_runs(tmp_path_factory):
    """The same seeded trial twice: on the machine as it is, then with both cores kept busy by
    three other processes and the servo, the controller, the camera and the bench each stopped
    (SIGSTOP, what a VM stall does) for 0.5 s of wall time mid-trial, and the bench and the servo
    left where the scheduler puts them (``services.loop_cpus = "off"``: the first run pins them
    to one CPU)."""
    d = tmp_path_factory.mktemp("exact")
    first = run_distributed(prepare(exact_cfg(free_base_port())), d / "a.mcap", log_dir=d / "logs-a")
    # One after the other (while a service is stopped, the rig's time waits for it).
    stops = [("servo", 1.0), ("controller", 1.8), ("camera", 2.6), ("bench", 3.2)]
    cfg = exact_cfg(free_base_port())
    cfg = dataclasses.replace(cfg, services=dataclasses.replace(cfg.services, loop_cpus="off"), faults=parse_faults(
        [f"stop@{at}s:0.5s,service={name}" for name, at in stops]))
    with busy_cores():
        second = run_distributed(prepare(cfg), d / "b.mcap", log_dir=d / "logs-b")
    resumed = {note.split("service=")[1].split(" ")[0] for note in second.injected}
    return first, second, resumed


def test_a_distributed_trial_is_byte_identical_whatever_the_load_and_the_stalls(exact_runs):
    first, second, resumed = exact_runs
    assert first.completed and second.completed, (first.reason, second.reason)
    assert resumed == {"servo", "controller", "camera", "bench"}
    a, b = control_payloads(first.out, 4.0), control_payloads(second.out, 4.0)
    for topic in CONTROL_PATH:
        assert len(a[topic]) > 10, topic
        assert a[topic] == b[topic], f"{topic}: {len(a[topic])} vs {len(b[topic])} messages, first difference at " \
            f"{next((x[0] for x, y in zip(a[topic], b[topic]) if x != y), None)} ns"
    bench = [json.loads(st.json) for st in read_messages(second.out).messages["rig/status"] if st.service == "bench"][-1]
    assert bench["stall_ms"] >= 400 and bench["servo_hold_ms"] >= 400, bench     # the stalls were real
    faults = {f.code for f in read_messages(second.out).messages.get("rig/faults", [])}
    assert not faults & {"velocity_cmd_timeout", "gyro_timeout", "frames_stale"}, faults


def test_a_distributed_trial_agrees_with_the_in_process_trial_to_a_hundredth_of_a_db(exact_runs):
    first, _, _ = exact_runs
    local = run_trial(prepare(exact_cfg(free_base_port())))
    for ax in ("x", "y"):
        d, loc = first.metrics.axes[ax], local.metrics.axes[ax]
        assert abs(d.etf_db - loc.etf_db) < 0.01, f"{ax}: ETF distributed {d.etf_db:.4f} vs in-process {loc.etf_db:.4f} dB"
        assert abs(db(d.rms / loc.rms)) < 0.01, f"{ax}: RMS distributed {d.rms:.5g} vs in-process {loc.rms:.5g} rad"


def test_distributed_trial_logs_frames_and_telemetry_from_every_service(exact_runs):
    first, _, _ = exact_runs
    log = read_messages(first.out)
    assert not log.truncated and log.undecodable == 0
    sources = {s.service for s in log.messages["rig/status"]}
    assert {"bench", "servo", "target", "camera", "controller", "recorder"} <= sources
    frames = log.messages["camera/frame"]
    assert len(frames) >= 4 * 50
    seqs = sorted(f.header.seq for f in frames)
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "gap in the frame sequence"
    assert first.recorder["missing"] == 0
    stop = [e for e in log.messages["trial/events"] if e.kind == m.EventKind.TRIAL_STOP][-1]
    assert json.loads(stop.json)["verdict"] == "completed"
    # The services stopped together at the end: none of them logged the others' going as a fault.
    assert not [f.code for f in log.messages.get("rig/faults", [])], [f.code for f in log.messages["rig/faults"]]
    meta = log.metadata["distributed"]
    assert meta["lockstep"] == "loop" and meta["rig_id"] == first.rig_id


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="pinning the lockstep's pair needs Linux and two CPUs")
def test_the_lockstep_pair_runs_on_one_cpu_by_default_and_where_the_scheduler_puts_it_when_told(exact_runs):
    first, second, _ = exact_runs
    def cpus(res) -> dict[str, list[int]]:
        return {st.service: json.loads(st.json)["cpus"] for st in read_messages(res.out).messages["rig/status"]
                if st.state == "running"}
    mine = sorted(os.sched_getaffinity(0))
    pinned, free = cpus(first), cpus(second)
    assert pinned["bench"] == pinned["servo"] == [mine[-1]], pinned
    assert all(pinned[s] == mine for s in ("target", "camera", "controller", "recorder")), pinned
    assert all(c == mine for c in free.values()), free


# ----------------------------------------------------------------------------- losing a service

def test_a_killed_controller_aborts_the_trial_after_the_servo_ramped_its_command_to_zero(tmp_path):
    base = free_base_port()
    cfg = rig_cfg(base, duration_s=4.0, controller={"kind": "dccc"}, bench={"camera": {"backend": "ideal"}},
                  waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "0.5"}})
    cfg = dataclasses.replace(cfg, faults=parse_faults(["kill@2s,service=controller"]))
    res = run_distributed(prepare(cfg), tmp_path / "kill.mcap", log_dir=tmp_path / "logs")
    killed = {"t": float(res.injected[0].rsplit("t = ", 1)[1].split(" ")[0])}
    assert not res.completed and "controller lost" in res.reason and "kill@2s" in res.reason
    log = read_messages(res.out)
    motor = concat_blocks(log.messages["servo/motor"])
    vcmd = np.hypot(motor["vcmd_x"], motor["vcmd_y"])
    t = motor.t - res.origin_ns * 1e-9
    assert np.abs(vcmd[t < killed["t"]]).max() > 0
    # When the commands stopped, from the servo's own timeout (the controller's log cannot say:
    # its commands travel up to two frames ahead, and the kill loses its last telemetry block).
    timeouts = [f for f in log.messages["rig/faults"] if f.code == "velocity_cmd_timeout"
                and not f.text.endswith("in total")]
    assert len(timeouts) == 1, [(f.code, f.text) for f in log.messages["rig/faults"]]   # (not the summary)
    began = timeouts[0].header.stamp_ns * 1e-9 - res.origin_ns * 1e-9
    last_logged = concat_blocks(log.messages["controller/telemetry"]).t[-1] - res.origin_ns * 1e-9
    timeout_s = cfg.servo.cmd_timeout_frames / cfg.bench.frame_rate_hz
    # Its last command came after its last logged telemetry by at most the block the kill lost and
    # the two frames its commands travel ahead. (The kill's time is the trial runner's view of the
    # rig's time, which lags it on a busy machine: a lower bound only.)
    ahead_s = cfg.log.block_s + 2 / cfg.bench.frame_rate_hz
    assert (max(last_logged, killed["t"]) + timeout_s <= began
            <= last_logged + ahead_s + timeout_s + 0.002), (last_logged, began, killed)
    after = t > began + cfg.servo.ramp_s + 0.002
    assert after.any() and np.all(vcmd[after] == 0.0), vcmd[after][:5]
    stop = [e for e in log.messages["trial/events"] if e.kind == m.EventKind.TRIAL_STOP][-1]
    assert json.loads(stop.json)["verdict"] == "aborted" and "controller" in json.loads(stop.json)["reason"]
    faults = {f.code for f in log.messages.get("rig/faults", [])}
    assert "velocity_cmd_timeout" in faults and "peer_lost:controller" in faults


def cli_trial_with(tmp_path: Path, *args: str):
    """`rig trial --distributed` of a 3 s ideal-camera trial with ``args`` (faults, settings):
    its config, its log's path and the finished run."""
    cfg = rig_cfg(free_base_port(), duration_s=3.0, settle_s=0.5, bench={"camera": {"backend": "ideal"}},
                  waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "0.5"}})
    config = tmp_path / "rig.toml"
    config.write_text(to_toml(cfg))
    out = tmp_path / "trial.mcap"
    run = subprocess.run([sys.executable, "-m", "rig.cli", "trial", "--distributed", "--config", str(config), *args,
                          "--out", str(out), "--quiet", "--log-dir", str(tmp_path / "logs")],
                         capture_output=True, text=True, timeout=900, cwd=tmp_path)
    return cfg, out, run


@pytest.mark.parametrize("service", ["servo", "target"])
def test_a_killed_servo_or_target_aborts_the_trial_naming_it_and_a_killed_servo_leaves_no_drive_within_20_ms(
        tmp_path, service):
    """`rig trial --distributed --fault kill@1s,service=...`: exit 3, the last line names the
    service, the fault and the time; with the servo gone the motor driver's own watchdog cuts the
    drive it applies (the bench's truth) within 20 ms."""
    cfg, out, run = cli_trial_with(tmp_path, "--fault", f"kill@1s,service={service}")
    assert run.returncode == 3, run.stdout + run.stderr
    assert f"rig: trial aborted: {service} lost" in run.stderr and f"during kill@1s,service={service}" in run.stderr
    assert run.stdout.splitlines()[-1].startswith(f"verdict: aborted: {service} lost")
    killed_at = float(run.stdout.split(f"injected: kill@1s,service={service} at t = ")[1].split(" ")[0])
    log = read_messages(out)
    stop = json.loads([e for e in log.messages["trial/events"] if e.kind == m.EventKind.TRIAL_STOP][-1].json)
    assert stop["verdict"] == "aborted" and service in stop["reason"]
    truth = concat_blocks(log.messages["bench/truth"])
    assert np.abs(truth["mirror_x"]).max() < cfg.bench.safe_angle
    if service == "servo":
        # The motor driver's own watchdog: no valid drive frame for 10 ms -> coils off. The servo's
        # last frames are those it sent before the SIGKILL reached it (the runner decides on the
        # rig's time it has seen, a few ms behind the bench's). The bench's truth shows the last
        # new drive it applied: the drive changes at every cycle of a tracking servo, then holds;
        # a repeat of the last frame (answering a gyro frame the bench sent again) may come a
        # cycle or two later with the same value, hence 20 ms, not 10 ms and a tick. (The servo's
        # log is no reference: SIGKILL loses its partial 20 ms block and whatever Zenoh still held
        # to send, a block or two on a busy machine.)
        driving = (truth["drive_x"] != 0.0) | (truth["drive_y"] != 0.0)
        assert driving[truth.t < killed_at].any()
        cut = min(f.header.stamp_ns * 1e-9 for f in log.messages["rig/faults"]
                  if f.header.source == "bench" and f.code == "drive_watchdog" and f.severity == m.Severity.ERROR)
        assert not driving[truth.t > cut + 0.0011].any()                # zero from the cut on
        before = truth.t < cut
        changed = np.flatnonzero(np.diff(truth["drive_x"][before]) != 0.0)
        last_applied = truth.t[before][changed[-1] + 1]
        logged = concat_blocks(log.messages["servo/motor"]).t[-1]
        seen = f"killed at {killed_at}, last drive frame applied at {last_applied}, cut at {cut}, last logged {logged}"
        assert killed_at <= cut <= last_applied + 0.020, seen           # within 20 ms of its last frame
        assert logged <= last_applied + 0.0011, seen


def test_a_rig_stuck_with_every_service_alive_ends_the_trial_at_the_hold_limit_naming_what_the_bench_waits_for(
        tmp_path):
    """The target stopped (SIGSTOP) for longer than the hold limit and shorter than its Zenoh
    lease: every token stays, the bench waits for setpoints that never come. The trial does not
    hang: it ends aborted (exit 3), saying where the rig's time stood and why, in the log too."""
    _, out, run = cli_trial_with(tmp_path, "--fault", "stop@1s:30s,service=target",
                                 "--set", "services.hold_limit_s=2")
    assert run.returncode == 3, run.stdout + run.stderr
    last = run.stdout.splitlines()[-1]
    # Where it held: the target's lead (50 ms) after the rig's time at which the runner, polling
    # its view of that time, stopped the target (1 s, later on a busy machine).
    held = re.match(r"verdict: aborted: the rig's time held at t = ([\d.]+) s for [23] s", last)
    assert held and 1.0 < float(held.group(1)) < 2.0, last
    assert "with every service alive (the bench waits for the target's setpoints)" in last
    # What ran: the log's last truth sample, near the hold (the last partial block may miss the
    # log at the stop; the continued target may let the world on a few ms before its SIGTERM).
    ran = re.search(r"dccc, sine, ([\d.]+) of 3 s on the bench's clock", run.stdout)
    assert ran and abs(float(ran.group(1)) - float(held.group(1))) < 0.5, run.stdout
    log = read_messages(out)
    stop = json.loads([e for e in log.messages["trial/events"] if e.kind == m.EventKind.TRIAL_STOP][-1].json)
    assert stop["verdict"] == "aborted" and "the bench waits for the target's setpoints" in stop["reason"]


def test_a_restarted_recorder_continues_the_trial_in_a_second_segment_and_the_trial_says_its_log_is_not_whole(
        tmp_path):
    """`rig trial --distributed --fault restart@...,service=recorder`: the recorder is killed
    (SIGKILL) mid-trial and restarted; it continues the trial in trial.seg2.mcap; the trial runs
    to its end, lists what it rode through and exits 4; the tools read both files as one trial
    and name the gap; what the killed recorder had taken in is on disk up to its last flush."""
    # long enough for the recorder to be back (a new interpreter, ~2-4 s of wall time) well before the end
    cfg = rig_cfg(free_base_port(), duration_s=6.0, settle_s=0.5, bench={"camera": {"backend": "ideal"}})
    config = tmp_path / "rig.toml"
    config.write_text(to_toml(cfg))
    out = tmp_path / "rec.mcap"
    out.write_bytes(b"an older trial's log")    # --force onto it: kept aside, as this log is not whole
    run = subprocess.run([sys.executable, "-m", "rig.cli", "trial", "--distributed", "--config", str(config),
                          "--fault", "restart@1s,service=recorder", "--out", str(out), "--quiet", "--force"],
                         capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert run.returncode == 4, run.stdout + run.stderr
    replaced = tmp_path / "rec.mcap.replaced"
    assert replaced.read_bytes() == b"an older trial's log"
    assert f"the log --force was to replace is kept as {replaced} (this trial's log is not whole)" in run.stderr
    assert "injected: restart@1s,service=recorder at t = " in run.stdout
    assert "rode through: recorder lost at t = " in run.stdout
    assert "log is not whole" in run.stderr and "the recorder restarted" in run.stderr
    assert run.stdout.splitlines()[-1].startswith("verdict: completed, log not whole: recorder lost at t = ")
    killed_at = float(run.stdout.split("injected: restart@1s,service=recorder at t = ")[1].split(" ")[0])
    log = read_messages(out)
    assert [p.name for p in log.segments] == ["rec.mcap", "rec.seg2.mcap"]
    assert "not recorded between rec.mcap and rec.seg2.mcap (the recorder restarted)" in log.warning
    assert log.metadata["trial"]["seed"] == str(cfg.seed)
    truth = concat_blocks(log.messages["bench/truth"])
    assert truth.t[0] < 0.1 and truth.t[-1] > cfg.duration_s - 0.1      # both ends of the trial
    # The first segment alone: what the killed recorder had on disk, up to shortly before the kill
    # (its last flush, 100 ms of log time; bounded looser here for a loaded machine).
    alone = tmp_path / "first-only.mcap"
    alone.write_bytes(out.read_bytes())
    before = concat_blocks(read_messages(alone).messages["bench/truth"])
    assert killed_at - 0.5 < before.t[-1] <= killed_at + 0.05
    stop = json.loads([e for e in log.messages["trial/events"] if e.kind == m.EventKind.TRIAL_STOP][-1].json)
    assert stop["verdict"] == "completed" and stop["injected"][0].startswith("restart@1s,service=recorder at t = ")
    assert stop["rode_through"][0].startswith("recorder lost at t = ")


def test_a_full_disk_under_the_recorder_ends_the_distributed_trial_at_once_and_keeps_what_is_on_disk(tmp_path):
    """The recorder's folder fills up mid-trial: its failed write is a fatal fault, the trial
    ends at once (exit 3, the reason names the file and the cause), and what is on disk reads."""
    from tests.test_file_errors import tmpfs

    cfg = rig_cfg(free_base_port(), duration_s=8.0, settle_s=0.5, bench={"camera": {"backend": "ideal"}})
    config = tmp_path / "rig.toml"
    config.write_text(to_toml(cfg))
    with tmpfs(tmp_path / "full", "600k") as d:
        run = subprocess.run([sys.executable, "-m", "rig.cli", "trial", "--distributed", "--config", str(config),
                              "--out", str(d / "full.mcap"), "--quiet"], capture_output=True, text=True,
                             timeout=900, cwd=tmp_path)
        assert run.returncode == 3, run.stdout + run.stderr
        assert "trial aborted: recorder.recording_failed: recording full.mcap failed" in run.stderr
        assert "No space left on device" in run.stderr and "Traceback" not in run.stderr
        stopped_at = float(run.stderr.split("recording_failed")[1].split(" at t = ")[1].split(" s")[0])
        log = read_messages(d / "full.mcap")
    truth = concat_blocks(log.messages["bench/truth"])
    assert truth.t[0] < 0.1 and 0.2 < truth.t[-1] and stopped_at - truth.t[-1] < 1.0   # stopped within 1 s
    assert stopped_at < cfg.duration_s - 1.0 and "No space left on device" in log.warning


# ----------------------------------------------------------------------------- a rig without controller

@pytest.fixture(scope="module")
def open_rig(tmp_path_factory):
    """bench, servo, target and recorder up (no controller: the tests play it)."""
    base = free_base_port()
    cfg = rig_cfg(base, bench={"camera": {"backend": "ideal"}})
    d = tmp_path_factory.mktemp("rig")
    config = d / "rig.toml"
    config.write_text(to_toml(cfg))
    sup = Supervisor(["recorder", "bench", "servo", "target"], config, cfg.rig_id, None, d / "rec", d / "logs",
                     echo=False)
    sup.start()
    session = open_session(client_config(None, base))
    try:
        wait_live(session, cfg.rig_id, ["recorder", "bench", "servo", "target"], 600.0, sup=sup)
        yield cfg, sup, session, d
    finally:
        session.close()
        sup.stop()


def statuses(session, rig_id, seconds=1.5):
    sub = session.declare_subscriber(key(rig_id, STATUS), zenoh.handlers.FifoChannel(256))
    latest = {}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        s = sub.try_recv()
        if s is None:
            time.sleep(0.02)
            continue
        st = m.decode(m.ServiceStatus, s.payload.to_bytes())
        latest[st.service] = st
    sub.undeclare()
    return latest


def test_nan_and_out_of_limit_commands_never_reach_the_motor(open_rig):
    """A foreign process puts commands on the controller's key: stamped on the rig's time (one that
    knows it) they reach the servo's rules, which reject NaN/inf and clamp the rest; stamped far
    in the future they are refused before the node (counted in the servo's status)."""
    cfg, sup, session, d = open_rig
    rig = cfg.rig_id
    clock = FollowedClock(max_ahead_ns=0)
    clock.attach(ZenohTransport(session, rig), None, None)
    started = recorder_call(session, rig, "start", {"file": "cmds.mcap"})
    pub = session.declare_publisher(key(rig, VELOCITY_CMD))
    deadline = time.monotonic() + 30
    while clock.now() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    for i in range(200):
        v = [math.nan, math.inf, 50.0, -50.0][i % 4]
        stamp = clock.now() if i % 10 else 10**18       # every tenth one forged far ahead
        pub.put(m.VelocityCommand(header=m.header(stamp, i, "intruder"), vx=v, vy=-v).SerializeToString())
        time.sleep(0.002)
    time.sleep(0.5)
    recorder_call(session, rig, "stop")
    log = read_messages(Path(started["file"]))
    motor = concat_blocks(log.messages["servo/motor"])
    assert np.all(np.isfinite(motor["drive_x"])) and np.all(np.isfinite(motor["vcmd_x"]))
    assert np.abs(motor["drive_x"]).max() <= cfg.servo.drive_limit
    assert np.abs(motor["vcmd_x"]).max() <= cfg.servo.rate_limit     # 50 rad/s asked, clamped
    codes = {f.code for f in log.messages["rig/faults"]}
    assert "velocity_cmd_not_finite" in codes and "motion_limited" in codes
    servo = [json.loads(st.json) for st in log.messages["rig/status"] if st.service == "servo"][-1]
    assert servo["inputs_too_early"] >= 1, servo      # (the last status may predate the last ones)


def test_garbage_on_every_key_is_counted_and_nothing_crashes(open_rig):
    from rig.core.topics import WIRE

    cfg, sup, session, d = open_rig
    rig = cfg.rig_id
    for topic in WIRE:
        for payload in (b"", b"\xff\xfe garbage", os.urandom(64)):
            session.put(f"rig/{rig}/{topic}", payload)
    session.put(f"can/{cfg.services.can_channel}", b"not a CAN frame")
    time.sleep(1.5)
    st = statuses(session, rig, 2.5)
    assert {"bench", "servo", "target", "recorder"} <= set(st)
    assert all(child.proc.poll() is None for child in sup.children.values())
    assert st["servo"].undecodable > 0


# ----------------------------------------------------------------------------- systemd notify

def test_a_service_sends_ready_and_watchdog_to_notify_socket(tmp_path):
    base = free_base_port()
    cfg = rig_cfg(base)
    config = tmp_path / "rig.toml"
    config.write_text(to_toml(cfg))
    sock_path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(0.5)
    env = dict(os.environ, NOTIFY_SOCKET=str(sock_path), WATCHDOG_USEC="400000")
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "serve", "controller", "--config", str(config),
                             "--rig", cfg.rig_id], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    got: list[str] = []

    def receive_until(done) -> None:
        # As long as the service runs (a loaded machine starts an interpreter slowly); the bound
        # only keeps a hung service from hanging the suite.
        deadline = time.monotonic() + 600
        while not done() and time.monotonic() < deadline:
            try:
                got.extend(sock.recv(4096).decode().split("\n"))
            except TimeoutError:
                if proc.poll() is not None and not done():
                    break
    try:
        receive_until(lambda: "READY=1" in got and got.count("WATCHDOG=1") >= 2)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(600) == 0
        receive_until(lambda: "STOPPING=1" in got)
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
    assert "READY=1" in got and got.count("WATCHDOG=1") >= 2 and "STOPPING=1" in got


def test_replay_into_a_live_recorder_gives_the_same_messages(open_rig, tmp_path):
    from rig.cli.main import main

    cfg, sup, session, d = open_rig
    if sup.children["recorder"].proc.poll() is not None:
        pytest.skip("the recorder was stopped by an earlier test")
    src = tmp_path / "src.mcap"
    run_trial(prepare(trial_cfg(duration_s=1.0, log={"frames": "none"}, bench={"camera": {"backend": "ideal"}})), src)
    # Topics that no live service of this rig publishes (no controller).
    topics = ["controller/telemetry", "controller/velocity_cmd"]
    started = recorder_call(session, cfg.rig_id, "start", {"file": "replayed.mcap"})
    rc = main(["replay", str(src), "--rig", cfg.rig_id, "--speed", "max", "--topics", ",".join(topics), "--quiet",
               "--set", f"services.base_port={cfg.services.base_port}"])
    time.sleep(0.5)
    recorder_call(session, cfg.rig_id, "stop")
    assert rc == 0
    original, replayed = read_messages(src), read_messages(Path(started["file"]))
    for topic in topics:
        a = [x.SerializeToString() for x in original.messages[topic]]
        b = [x.SerializeToString() for x in replayed.messages[topic]]
        assert a == b, topic


def test_rig_status_lists_the_live_services_with_their_figures(open_rig, capsys):
    from rig.cli.main import main

    cfg, sup, session, d = open_rig
    rc = main(["status", "--rig", cfg.rig_id, "--json", "--timeout", "3",
               "--set", f"services.base_port={cfg.services.base_port}"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and {"bench", "servo", "target", "recorder"} <= set(out)
    assert out["servo"]["rate_hz"] > 0 and "latency_p99_us" in out["servo"]


def test_rig_status_names_a_rig_whose_time_stands_still_and_what_the_bench_waits_for(open_rig, capsys):
    """The servo stopped (SIGSTOP, shorter than its Zenoh lease: every token stays) and the rig's
    time with it; `rig status` says so, with the gate that holds it. Then the rig runs on."""
    from rig.cli.main import main

    cfg, sup, session, d = open_rig
    status = ["status", "--rig", cfg.rig_id, "--timeout", "2", "--set", f"services.base_port={cfg.services.base_port}"]
    servo = sup.children["servo"].proc
    os.kill(servo.pid, signal.SIGSTOP)
    try:
        time.sleep(5.0)          # (the note from 3 s on; the lease, 10 s, keeps every token)
        rc = main(status)
    finally:
        os.kill(servo.pid, signal.SIGCONT)
    out = capsys.readouterr().out
    assert rc == 0
    held = [ln for ln in out.splitlines() if "STOOD STILL" in ln]
    assert held and held[0].strip().startswith("bench: the rig's time has STOOD STILL for ") \
        and held[0].endswith("it waits for the servo's answer to a gyro sample"), out
    deadline = time.monotonic() + 120       # the servo rejoins; the note goes (bounded: a loaded machine)
    while time.monotonic() < deadline:
        main(status)
        if "STOOD STILL" not in capsys.readouterr().out:
            break
    else:
        raise AssertionError("the rig's time did not move again after SIGCONT")


def test_sigterm_to_the_recorder_leaves_a_complete_mcap(open_rig):
    cfg, sup, session, d = open_rig
    started = recorder_call(session, cfg.rig_id, "start", {"file": "sigterm.mcap"})
    deadline = time.monotonic() + 60       # the rig's time runs slower than the wall on a loaded machine
    while recorder_call(session, cfg.rig_id, "info")["written"] < 100 and time.monotonic() < deadline:
        time.sleep(0.2)
    sup.children["recorder"].proc.send_signal(signal.SIGTERM)
    assert sup.children["recorder"].proc.wait(15) == 0
    sup.children["recorder"].retired = True
    log = read_messages(Path(started["file"]))
    assert not log.truncated and log.warning is None
    assert log.count("servo/motor") > 10 and log.count("bench/truth") > 10
    assert "recorder" in log.metadata


# ----------------------------------------------------------------------------- operator commands, isolation

def test_estop_with_no_rig_listening_is_not_confirmed_and_exits_non_zero(capsys):
    from rig.cli.main import main

    rc = main(["estop", "--rig", "nobody", "--set", f"services.base_port={free_base_port()}", "--timeout", "0.5"])
    err = capsys.readouterr().err
    assert rc == 1 and "e-stop NOT confirmed" in err and "Traceback" not in err


def test_estop_is_confirmed_by_the_servo_latched_and_released(open_rig, capsys):
    from rig.cli.main import main

    cfg, sup, session, d = open_rig
    common = ["--rig", cfg.rig_id, "--set", f"services.base_port={cfg.services.base_port}", "--timeout", "20"]
    assert main(["estop", *common]) == 0
    assert "latched (confirmed by the servo)" in capsys.readouterr().out
    assert main(["status", *common[:4], "--timeout", "3"]) == 0
    assert "servo: e-stop LATCHED" in capsys.readouterr().out
    assert main(["estop", "--reset", *common]) == 0
    assert "released (confirmed by the servo)" in capsys.readouterr().out


def test_two_ad_hoc_trials_at_once_each_get_their_own_rig_and_record_only_their_own(tmp_path):
    """Two `rig trial --distributed` side by side on the default config: each its own rig id and free
    ports, no cross-talk (each log holds only its own services' messages), both complete."""
    import threading

    cfg = distributed_defaults(trial_cfg(duration_s=1.5, settle_s=0.5, bench={"camera": {"backend": "ideal"}},
                                         log={"frames": "none"}), quiet=True)
    results = {}

    def run(name, freq):
        c = dataclasses.replace(cfg, waveform=dataclasses.replace(cfg.waveform, params={"amplitude": "1mrad",
                                                                                         "freq": freq}))
        results[name] = run_distributed(prepare(c), tmp_path / f"{name}.mcap", log_dir=tmp_path / name)

    threads = [threading.Thread(target=run, args=(n, f)) for n, f in (("a", "1"), ("b", "2"))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(900)
    a, b = results["a"], results["b"]
    assert a.completed and b.completed and a.rig_id != b.rig_id
    for res in (a, b):
        log = read_messages(res.out)
        assert json.loads(log.metadata["trial"]["stimulus_hz"]) == [1.0 if res is a else 2.0]
        assert {st.header.source for st in log.messages["rig/status"]} <= set(services_for(cfg))
        assert log.metadata["distributed"]["rig_id"] == res.rig_id
    assert abs(a.metrics.axes["x"].etf_db - b.metrics.axes["x"].etf_db) > 3    # 1 Hz vs 2 Hz: each saw its own


STANDING = ["recorder", "bench", "servo", "target", "controller"]


class RigUp:
    """``wait_live``'s view of a ``rig up`` process: once it has exited, none of its services will
    come, and the wait ends at once instead of at its bound."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc

    def poll(self) -> list[str]:
        return STANDING if self.proc.poll() is not None else []


@contextmanager
def standing_rig(tmp_path: Path, base: int, out_dir: Path, *sets: str, rig: str = "standing",
                 services: list[str] = STANDING, camera: str | None = "ideal"):
    """``rig up`` of the rig ``rig`` (the ``camera`` backend, ``sets`` as --set KEY=VALUE, its
    recorder writing to ``out_dir``), every one of ``services`` live before the body runs; a rig
    the body left running is taken down (``rig down``, then killed: its services get SIGTERM with
    it, PR_SET_PDEATHSIG)."""
    from rig.cli.main import main

    extra = [a for kv in ((f"bench.camera.backend={camera}",) if camera else ()) + sets for a in ("--set", kv)]
    up = subprocess.Popen([sys.executable, "-m", "rig.cli", "up", "--rig", rig, "--set",
                           f"services.base_port={base}", *extra, "--out-dir", str(out_dir), "--log-dir",
                           str(tmp_path / "up")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        session = open_session(client_config(None, base))
        try:
            wait_live(session, rig, services, 600.0, sup=RigUp(up))
        finally:
            session.close()
        yield up
    finally:
        try:
            if up.poll() is None:
                main(["down", "--rig", rig, "--log-dir", str(tmp_path / "up"), "--timeout", "60"])
        finally:
            if up.poll() is None:
                up.kill()
            up.wait()


def test_a_trial_beside_rig_up_meets_nothing_of_it_and_rig_down_stops_the_rig(tmp_path):
    from rig.cli.main import main

    base = free_base_port()
    rec = tmp_path / "standing-recordings"
    with standing_rig(tmp_path, base, rec) as up:
        out = tmp_path / "beside.mcap"
        rc = main(["trial", "--distributed", "--duration", "1.5", "--camera", "ideal", "--frames", "none", "--quiet",
                   "--out", str(out), "--log-dir", str(tmp_path / "trial")])
        assert rc == 0
        log = read_messages(out)
        assert log.metadata["distributed"]["rig_id"] != "standing"
        assert not list(rec.glob("*.mcap")), "the standing rig's recorder recorded the ad-hoc trial"
        assert main(["down", "--rig", "standing", "--log-dir", str(tmp_path / "up"), "--timeout", "60"]) == 0
        assert up.wait(60) == 0


def test_an_attached_trial_configures_the_standing_rig_and_matches_the_ad_hoc_trial(tmp_path, capsys):
    """rig up (one config), then a trial attached to it with another waveform and controller: the
    standing target and controller take them, the log's metadata is what ran, and the ETF is
    within 0.1 dB of the same trial run ad hoc. A trial that needs the plant changed is refused."""
    from rig.analysis.analyze import analyze_path
    from rig.cli.main import main

    base = free_base_port()
    rig = ["--rig", "standing", "--set", f"services.base_port={base}"]
    trial = ["--duration", "4", "--freq", "0.5", "--controller", "dccc", "--camera", "ideal", "--frames", "none",
             "--quiet"]
    (tmp_path / "att.mcap").write_bytes(b"an older trial's log")
    with standing_rig(tmp_path, base, tmp_path / "rec", "controller.kind=sp"):
        assert main(["trial", "--distributed", "--attach", *rig, *trial, "--out", str(tmp_path / "att.mcap"),
                     "--force"]) == 0
        attached = Path(capsys.readouterr().out.split("-> ")[1].split()[0])
        assert attached.parent == (tmp_path / "rec").resolve()          # the recorder's folder, said so
        # ... so the file --force named is left as it was (nothing replaced it)
        assert (tmp_path / "att.mcap").read_bytes() == b"an older trial's log"
        assert not (tmp_path / "att.mcap.replaced").exists()
        rc = main(["trial", "--distributed", "--attach", *rig, *trial, "--delay", "0.03",
                   "--out", str(tmp_path / "refused.mcap")])
        err = capsys.readouterr().err
        assert rc == 2 and "bench.frame_delay_s" in err and "Traceback" not in err
    assert main(["trial", "--distributed", *trial, "--out", str(tmp_path / "adhoc.mcap")]) == 0
    a, b = analyze_path(attached), analyze_path(tmp_path / "adhoc.mcap")
    assert a.controller == "dccc" and json.loads(read_messages(attached).metadata["trial"]["config_json"])[
        "controller"]["kind"] == "dccc"
    for ax in ("x", "y"):
        ea, eb = a.axes[ax].points[0].db, b.axes[ax].points[0].db
        assert abs(ea - eb) < 0.1, f"{ax}: attached {ea:.3f} vs ad hoc {eb:.3f} dB"


def test_a_latched_estop_refuses_attached_trials_and_one_latched_during_a_trial_aborts_it(tmp_path, capsys):
    """A rig whose e-stop is latched runs no trial (one line naming it, exit 2) until it is released;
    an e-stop latched while a trial runs aborts it (exit 3), the e-stop in its verdict and its log.
    The e-stop latched mid-trial is the rig's second: every one is published, not the first only."""
    import threading

    from rig.cli.main import main

    base = free_base_port()
    rig = ["--rig", "standing", "--set", f"services.base_port={base}"]
    rec = tmp_path / "rec"
    trial = ["trial", "--distributed", "--attach", *rig, "--camera", "ideal", "--frames", "none", "--quiet"]
    with standing_rig(tmp_path, base, rec):
        assert main(["estop", *rig, "--timeout", "20"]) == 0
        capsys.readouterr()
        assert main([*trial, "--duration", "2", "--out", str(tmp_path / "refused.mcap")]) == 2
        err = capsys.readouterr().err
        assert "rig 'standing' cannot run a trial now: servo: its e-stop is latched" in err, err
        assert err.count("rig: error:") == 1 and "Traceback" not in err and not list(rec.glob("refused*"))
        assert main(["estop", "--reset", *rig, "--timeout", "20"]) == 0

        def latch_once_recording() -> None:
            # Once the trial records (its file in the recorder's folder), from another "terminal".
            deadline = time.monotonic() + 600
            while not list(rec.glob("latched*.mcap")) and time.monotonic() < deadline:
                time.sleep(0.2)
            main(["estop", *rig, "--timeout", "20"])

        operator = threading.Thread(target=latch_once_recording)
        operator.start()
        rc = main([*trial, "--duration", "60", "--out", str(tmp_path / "latched.mcap")])   # (aborted long before)
        operator.join(60)
        out = capsys.readouterr().out
        assert rc == 3 and "verdict: aborted: servo.estop" in out, out
        log = read_messages(next(rec.glob("latched*.mcap")))
        assert any(f.code == "estop" and f.severity == m.Severity.FATAL for f in log.messages["rig/faults"])
        main(["estop", "--reset", *rig, "--timeout", "20"])


def test_a_recorder_killed_during_an_attached_trial_is_ridden_through_and_its_segment_closed(tmp_path, capsys):
    """`rig up` restarts a recorder killed (SIGKILL) mid-trial; the attached trial rides through it
    (exit 4, log not whole, the loss listed), the restarted recorder finishes the trial's second
    segment at the trial's end (its TRIAL_STOP in it), and records nothing after."""
    import threading

    import psutil

    from rig.cli.main import main

    base = free_base_port()
    rig = ["--rig", "standing", "--set", f"services.base_port={base}"]
    rec = tmp_path / "rec"
    with standing_rig(tmp_path, base, rec) as up:
        def kill_recorder_once_recording() -> None:
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline:
                files = list(rec.glob("killed*.mcap"))
                if files and files[0].stat().st_size > 100_000:
                    break
                time.sleep(0.1)
            for child in psutil.Process(up.pid).children(recursive=True):
                if "serve recorder" in " ".join(child.cmdline()):
                    child.kill()

        operator = threading.Thread(target=kill_recorder_once_recording)
        operator.start()
        # Long enough for the recorder to be back (a new interpreter) well before the end.
        rc = main(["trial", "--distributed", "--attach", *rig, "--duration", "12", "--camera", "ideal", "--frames",
                   "none", "--quiet", "--out", str(tmp_path / "killed.mcap")])
        operator.join(60)
        out, err = capsys.readouterr()
        assert rc == 4, out + err
        assert "rode through: recorder lost at t = " in out and "Traceback" not in err
        log = read_messages(next(rec.glob("killed.mcap")))
        assert [p.name for p in log.segments] == ["killed.mcap", "killed.seg2.mcap"]
        assert any(e.kind == m.EventKind.TRIAL_STOP for e in log.messages["trial/events"])
        assert main(["status", *rig, "--timeout", "5"]) == 0
        assert "recorder: recording" not in capsys.readouterr().out      # the segment was closed


def test_an_ad_hoc_trial_says_how_to_estop_its_rig_and_that_command_aborts_it(tmp_path):
    """A trial's own rig is on free ports: the trial prints the one `rig estop` that reaches it, and
    that command, from another terminal, aborts the trial (exit 3, the e-stop in its verdict)."""
    out = tmp_path / "adhoc.mcap"
    out.write_bytes(b"an older trial's log")    # --force onto it: replaced, as this log is whole
    trial = subprocess.Popen([sys.executable, "-m", "rig.cli", "trial", "--distributed", "--duration", "60",
                              "--camera", "ideal", "--frames", "none", "--quiet", "--out", str(out),
                              "--log-dir", str(tmp_path / "logs"), "--force"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        command = None
        for line in trial.stderr:          # (until the rig is live and the line is printed)
            if "to e-stop it: " in line:
                command = line.split("to e-stop it: ")[1].split()
                break
        assert command and command[:3] == ["rig", "estop", "--rig"], command
        estop = subprocess.run([sys.executable, "-m", "rig.cli", *command[1:], "--timeout", "20"],
                               capture_output=True, text=True, timeout=600)
        assert estop.returncode == 0 and "latched (confirmed by the servo)" in estop.stdout, estop.stderr
        stdout, _ = trial.communicate(timeout=600)
    finally:
        if trial.poll() is None:
            trial.kill()
            trial.wait()
    assert trial.returncode == 3 and "verdict: aborted: servo.estop" in stdout, stdout
    assert read_messages(out).count("servo/motor") > 0 and not (tmp_path / "adhoc.mcap.replaced").exists()


def test_an_attached_trial_with_no_rig_up_says_what_to_check_in_one_line(tmp_path, capsys, monkeypatch):
    """--attach to a rig that is not running: a one-line error after the wait that names the
    rig and how to start it (the wait shortened here: it is a bound, not what is under test)."""
    import rig.hosts.distributed as distributed
    from rig.cli.main import main

    monkeypatch.setattr(distributed, "ATTACH_WAIT_S", 1.0)
    base = free_base_port()
    rc = main(["trial", "--distributed", "--attach", "--rig", "absent", "--set", f"services.base_port={base}",
               "--duration", "1", "--quiet", "--out", str(tmp_path / "t.mcap")])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 2 and err.startswith("rig: error: services not live after 1 s")
    assert "attaching to rig 'absent': is it up? `rig up` starts it" in err
    assert not (tmp_path / "t.mcap").exists()


def test_rig_up_refuses_in_one_line_a_rig_already_up_here_or_ports_another_holds(tmp_path, capsys):
    """Before anything starts: the same rig up already (its pid file names a live process), or
    the port plan taken (here one port held by a listening socket). Its services would fail one
    by one otherwise, each with Zenoh's own multi-line error."""
    from rig.cli.main import main

    logs = tmp_path / "up"
    logs.mkdir()
    (logs / "held.pid").write_text(f"{os.getpid()}\n")          # a live process: this one
    assert main(["up", "--rig", "held", "--log-dir", str(logs)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == f"rig: error: rig 'held' is up here already (`rig up`, pid {os.getpid()}; `rig down --rig held` " \
                  "stops it)"
    assert (logs / "held.pid").read_text() == f"{os.getpid()}\n"  # (not another rig's to remove)
    base = free_base_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", base + 3))
        s.listen()
        assert main(["up", "--rig", "other", "--log-dir", str(logs), "--set", f"services.base_port={base}"]) == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.startswith(f"rig: error: the rig's loopback ports {base}..{base + 25} are in use")
        # A service started on its own (systemd) on a port another holds: one line too.
        r = subprocess.run([sys.executable, "-m", "rig.cli", "serve", "camera", "--set",
                            f"services.base_port={base}"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1] == (
        f"rig: error: cannot listen on tcp/127.0.0.1:{base + 3}: address already in use (another rig, or another "
        "program, holds it: `rig status` lists a rig's services)"), r.stderr
    assert not (logs / "other.pid").exists()
