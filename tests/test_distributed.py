"""The rig as separate service processes over Zenoh on loopback (multicast scouting off).

Each test group uses its own port plan so that it never meets another rig on this machine.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from rig.core import messages as m
from rig.core.config import to_toml
from rig.hosts.distributed import recorder_call, run_distributed, wait_live
from rig.hosts.session import client_config, open_session
from rig.hosts.supervisor import Supervisor
from rig.logs.mcap import read_messages
from rig.runners.trial import prepare, run_trial
from rig.signals.metrics import concat_blocks, db
from tests.conftest import trial_cfg


def free_base_port() -> int:
    """A base port whose plan (base..base+5 and the CAN bus at base+20..base+25) is free now."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base + 30 > 65000:
            continue
        ok = True
        for p in list(range(base, base + 6)) + list(range(base + 20, base + 26)):
            with socket.socket() as s:
                try:
                    s.bind(("127.0.0.1", p))
                except OSError:
                    ok = False
                    break
        if ok:
            return base
    raise RuntimeError("no free port plan")


def rig_cfg(base_port: int, **over):
    over.setdefault("servo", {}).setdefault("rate_hz", 1000.0)
    over.setdefault("controller", {}).setdefault("delay_source", "stamp")
    return trial_cfg(services={"base_port": base_port, "can_channel": f"t{base_port}"}, rig_id=f"t{base_port}", **over)


# ----------------------------------------------------------------------------- full distributed trial

@pytest.fixture(scope="module")
def distributed_trial(tmp_path_factory):
    base = free_base_port()
    cfg = rig_cfg(base, duration_s=10.0, settle_s=2.0, controller={"kind": "dccc"},
                  waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "0.5"}})
    out = tmp_path_factory.mktemp("dist") / "dist.mcap"
    res = run_distributed(prepare(cfg), out, log_dir=out.parent / "logs")
    return cfg, res


def test_distributed_trial_logs_frames_and_telemetry_from_every_service(distributed_trial):
    cfg, res = distributed_trial
    log = read_messages(res.out)
    assert not log.truncated and log.undecodable == 0
    sources = {s.service for s in log.messages["rig/status"]}
    assert {"bench", "servo", "target", "camera", "controller", "recorder"} <= sources
    frames = log.messages["camera/frame"]
    assert len(frames) >= 9 * 50
    seqs = [f.header.seq for f in frames]
    camera = [json.loads(st.json) for st in log.messages["rig/status"] if st.service == "camera"][-1]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), f"gap in the frame sequence ({camera})"
    for topic in ("controller/telemetry", "servo/gyro", "servo/motor", "target/setpoint", "bench/truth",
                  "camera/boresight"):
        assert log.count(topic) > 0, topic
    assert res.recorder["missing"] == 0


def test_distributed_tracking_error_matches_the_in_process_trial_within_1_db(distributed_trial):
    """The same trial across processes, on the virtual bench's clock in lockstep with the loop
    (services.lockstep = "loop", rig/clock.py): the bench advances in whole servo periods once the
    servo has answered each gyro sample, the servo waits for each instant's velocity command, the
    controller for each frame's measurement, and the target mirror plays timed setpoints sent
    ahead. The virtual world then sees the in-process trial's timing whatever the machine does
    (a lone 1 kHz loop on this VM is tens of ms late at p99). Measured here (bench_distributed.py):
    RMS -0.01 to +0.02 dB in three runs; +0.8 / +1.1 dB with lockstep = "servo", +22 to +67 dB with
    "off" (the loop goes unstable through some of the VM's stalls)."""
    cfg, res = distributed_trial
    local = run_trial(prepare(cfg))
    for ax in ("x", "y"):
        d, l = res.metrics.axes[ax], local.metrics.axes[ax]
        # The goal is 3 dB; in lockstep the figures agree to hundredths of a dB, so 1 dB already
        # catches a timing regression (a staircase target, a late command, a skipped frame).
        assert abs(d.etf_db - l.etf_db) < 1.0, f"{ax}: ETF distributed {d.etf_db:.2f} vs in-process {l.etf_db:.2f} dB"
        assert abs(db(d.rms / l.rms)) < 1.0, f"{ax}: distributed {d.rms:.3g} vs in-process {l.rms:.3g} rad rms"
    last = {st.service: json.loads(st.json) for st in read_messages(res.out).messages["rig/status"]
            if st.state == "running"}
    bench, controller, servo = last["bench"], last["controller"], last["servo"]
    assert bench["clock"] == "bench (master)" and bench["lockstep"] == "loop" and bench["step_us"] == 1000, bench
    assert bench["servo_gave_up"] <= 1, bench   # 1: at start-up at most
    assert controller["frame_waits"] > 0 and controller["frame_wait_timed_out"] <= 1, controller
    assert servo["command_waits"] > 0 and servo["command_wait_timed_out"] <= 1, servo


# ----------------------------------------------------------------------------- killing the controller

def test_killing_the_controller_ramps_the_servo_to_zero_within_the_timeout(tmp_path):
    base = free_base_port()
    cfg = rig_cfg(base, duration_s=6.0, controller={"kind": "dccc"}, bench={"camera": {"backend": "ideal"}},
                  waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "0.5"}})
    killed = {}

    def during(t, sup):   # t: the trial's time on the rig's (bench) clock
        if t > 3.0 and not killed:
            sup.kill("controller")
            killed["t"] = t

    res = run_distributed(prepare(cfg), tmp_path / "kill.mcap", during=during, log_dir=tmp_path / "logs")
    motor = concat_blocks(read_messages(res.out).messages["servo/motor"])
    t = motor.t - res.origin_ns * 1e-9
    timeout_s = cfg.servo.cmd_timeout_frames / cfg.bench.frame_rate_hz
    # + 0.1 s: a command still in flight when the controller died is received (and timed) late on a
    # VM that stalls for tens of ms; the ramp then starts from its receipt.
    after = t > killed["t"] + timeout_s + cfg.servo.ramp_s + 0.1
    before = t < killed["t"]
    assert after.any() and np.abs(motor["vcmd_x"][before]).max() > 0
    assert np.all(motor["vcmd_x"][after] == 0.0) and np.all(motor["vcmd_y"][after] == 0.0)
    faults = [f.code for f in read_messages(res.out).messages.get("rig/faults", [])]
    assert "velocity_cmd_timeout" in faults


# ----------------------------------------------------------------------------- stopping a process

def test_a_stopped_process_pauses_the_virtual_bench_instead_of_opening_the_loop(tmp_path):
    """SIGSTOP (what a VM stall does to a process) of the servo, the controller, then the bench, for
    0.3 s each: the bench waits for the servo and the controller, pauses with its own process, and
    the loop never opens: no command or gyro timeout, and no error excursion."""
    base = free_base_port()
    cfg = rig_cfg(base, duration_s=6.0, controller={"kind": "dccc"}, bench={"camera": {"backend": "ideal"}},
                  waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "0.5"}})
    plan = [("servo", 1.5), ("controller", 3.0), ("bench", 4.5)]
    stopped: dict[str, float] = {}
    resumed: set[str] = set()

    def during(t, sup):
        for name, at in plan:
            if t > at and name not in stopped and all(n in resumed for n in stopped):
                sup.kill(name, signal.SIGSTOP)
                stopped[name] = time.monotonic()
            elif name in stopped and name not in resumed and time.monotonic() - stopped[name] >= 0.3:
                sup.kill(name, signal.SIGCONT)
                resumed.add(name)

    res = run_distributed(prepare(cfg), tmp_path / "stop.mcap", during=during, log_dir=tmp_path / "logs")
    assert resumed == {"servo", "controller", "bench"}
    log = read_messages(res.out)
    bench = [json.loads(st.json) for st in log.messages["rig/status"] if st.service == "bench"][-1]
    assert bench["servo_hold_ms"] >= 250, bench
    assert bench["servo_gave_up"] == 0, bench
    servo = [json.loads(st.json) for st in log.messages["rig/status"] if st.service == "servo"][-1]
    assert servo["command_wait_ms"] >= 250 and servo["command_wait_timed_out"] == 0, servo   # the controller
    assert bench["stall_ms"] >= 250, bench
    faults = {f.code for f in log.messages.get("rig/faults", [])}
    assert not faults & {"velocity_cmd_timeout", "gyro_timeout"}, faults
    for ax in ("x", "y"):
        assert res.metrics.axes[ax].peak < 60e-6, (ax, res.metrics.axes[ax])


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
        wait_live(session, cfg.rig_id, ["recorder", "bench", "servo", "target"], 30.0)
        yield cfg, sup, session, d
    finally:
        session.close()
        sup.stop()


def statuses(session, rig_id, seconds=1.5):
    sub = session.declare_subscriber(f"rig/{rig_id}/rig/status", zenoh.handlers.FifoChannel(256))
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
    cfg, sup, session, d = open_rig
    rig = cfg.rig_id
    started = recorder_call(session, rig, "start", {"file": "cmds.mcap"})
    pub = session.declare_publisher(f"rig/{rig}/controller/velocity_cmd")
    for i in range(200):
        v = [math.nan, math.inf, 50.0, -50.0][i % 4]
        pub.put(m.VelocityCommand(header=m.header(time.time_ns(), i, "intruder"), vx=v, vy=-v).SerializeToString())
        time.sleep(0.002)
    time.sleep(0.3)
    recorder_call(session, rig, "stop")
    log = read_messages(Path(started["file"]))
    motor = concat_blocks(log.messages["servo/motor"])
    assert np.all(np.isfinite(motor["drive_x"])) and np.all(np.isfinite(motor["vcmd_x"]))
    assert np.abs(motor["drive_x"]).max() <= cfg.servo.drive_limit
    assert np.abs(motor["vcmd_x"]).max() <= cfg.servo.rate_limit     # 50 rad/s asked, clamped
    codes = {f.code for f in log.messages["rig/faults"]}
    assert "velocity_cmd_not_finite" in codes and "motion_limited" in codes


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
    sock.settimeout(20)
    env = dict(os.environ, NOTIFY_SOCKET=str(sock_path), WATCHDOG_USEC="400000")
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "serve", "controller", "--config", str(config),
                             "--rig", cfg.rig_id], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    got: list[str] = []
    try:
        deadline = time.monotonic() + 25
        while time.monotonic() < deadline and not ("READY=1" in got and got.count("WATCHDOG=1") >= 2):
            got += sock.recv(4096).decode().split("\n")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(15) == 0
        while "STOPPING=1" not in got:
            got += sock.recv(4096).decode().split("\n")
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
    # Topics that no live service of this rig publishes (no controller; the target is not armed).
    topics = ["controller/telemetry", "controller/velocity_cmd", "target/setpoint"]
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


def test_sigterm_to_the_recorder_leaves_a_complete_mcap(open_rig):
    cfg, sup, session, d = open_rig
    started = recorder_call(session, cfg.rig_id, "start", {"file": "sigterm.mcap"})
    time.sleep(1.5)
    sup.children["recorder"].proc.send_signal(signal.SIGTERM)
    assert sup.children["recorder"].proc.wait(15) == 0
    sup.children["recorder"].restarts = sup.max_restarts
    log = read_messages(Path(started["file"]))
    assert not log.truncated and log.warning is None
    assert log.count("servo/motor") > 10 and log.count("bench/truth") > 10
    assert "recorder" in log.metadata
