"""Campaigns on Dask: a separate scheduler and workers give what a local run gives; Ctrl-C is clean.

The processes started here run in sessions of their own and are ended (SIGTERM, then SIGKILL)
whatever happens; every wait is bounded, and the bounds are generous (a loaded machine is slow,
not wrong).
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import pytest

from rig.cli.main import main

CAMPAIGN = """
[campaign]
name = "dask"

[base]
settle_s = 0.5
bench.camera.backend = "ideal"
bench.gyro_noise = 1e-5
log.frames = "none"

[[group]]
name = "etf"
controllers = ["sp", "dccc"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, y_freq = 2, y_phase = 0, duration_s = 1.5}]

[[group]]
name = "mc"
controllers = ["dccc"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, axes = "x", duration_s = 1.5}]
montecarlo = {n = 2, seed = 3, disperse = {"bench.frame_delay_s" = {rel_uniform = 0.2}}}

[[criteria]]
metric = "dropped"
max = 0
"""

RIG = [sys.executable, "-m", "rig.cli"]
DASK = [sys.executable, "-m", "dask"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def session_pids(sid: int) -> list[int]:
    """Every live process of the session ``sid`` (a process started with start_new_session)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(OSError):
                if os.getsid(int(entry)) == sid and _alive(int(entry)):
                    out.append(int(entry))
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_until(predicate, bound_s: float, step_s: float = 0.2) -> bool:
    deadline = time.monotonic() + bound_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step_s)
    return predicate()


def end_session(proc: subprocess.Popen) -> None:
    """SIGTERM the whole session, then SIGKILL what is left; reap the leader. Bounded."""
    for sig, grace in ((signal.SIGTERM, 30), (signal.SIGKILL, 10)):
        pids = session_pids(proc.pid)
        if not pids:
            break
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        wait_until(lambda: proc.poll() is not None and not session_pids(proc.pid), grace)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)


@contextlib.contextmanager
def processes():
    started: list[subprocess.Popen] = []

    def start(args, log):
        started.append(subprocess.Popen(args, start_new_session=True, stdout=log, stderr=subprocess.STDOUT))
        return started[-1]

    try:
        yield start
    finally:
        for p in reversed(started):
            end_session(p)


def mcap_digest(path) -> str:
    """Every message of a log (topic, log time on the trial's own clock, payload), in the order it
    was written. An in-process trial's log times are anchored at when it ran (the offset is in the
    ``log_time`` metadata, rig.logs.mcap.TIME_METADATA): taken off, two runs compare alike."""
    from mcap.reader import make_reader

    from rig.logs.mcap import TIME_METADATA

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        offset = next((int(md.metadata["offset_ns"]) for md in reader.iter_metadata() if md.name == TIME_METADATA), 0)
        for _, channel, msg in reader.iter_messages(log_time_order=False):
            h.update(channel.topic.encode())
            h.update((msg.log_time - offset).to_bytes(8, "little"))
            h.update(msg.data)
    return h.hexdigest()


def results(out_dir):
    rows = json.loads((out_dir / "index.json").read_text())["trials"]
    for r in rows:
        r.pop("wall_s")
        r.pop("reason")
    digests = {p.name: mcap_digest(p) for p in sorted(out_dir.glob("*.mcap"))}
    return rows, digests


def test_a_campaign_on_a_separate_scheduler_and_two_workers_matches_a_local_run(tmp_path, capsys):
    src = tmp_path / "dask.toml"
    src.write_text(textwrap.dedent(CAMPAIGN))
    local = tmp_path / "local"
    assert main(["campaign", str(src), "-o", str(local), "--workers", "2", "--dashboard", "off", "--quiet"]) == 0
    capsys.readouterr()

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    logs = tmp_path / "logs"
    logs.mkdir()
    with processes() as start:
        start([*DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard",
               "--dashboard-address", f"127.0.0.1:{free_port()}"], open(logs / "scheduler.log", "w"))
        for i in range(2):
            start([*DASK, "worker", address, "--host", "127.0.0.1", "--nworkers", "1", "--nthreads", "1",
                   "--worker-port", str(free_port()), "--nanny-port", str(free_port()), "--no-dashboard",
                   "--dashboard-address", f"127.0.0.1:{free_port()}", "--local-directory", str(tmp_path / f"w{i}"),
                   "--name", f"w{i}"], open(logs / f"worker{i}.log", "w"))
        from distributed import Client

        with Client(address, timeout="120s") as client:
            client.wait_for_workers(2, timeout=300)
            assert len(client.scheduler_info(n_workers=-1)["workers"]) == 2
        remote = tmp_path / "remote"
        run = subprocess.run([*RIG, "campaign", str(src), "-o", str(remote), "--scheduler", address],
                             capture_output=True, text=True, timeout=900)
        assert run.returncode == 0, run.stderr + "".join(p.read_text() for p in logs.iterdir())
        assert f"Dask scheduler {address} (2 worker(s))" in run.stderr
    assert results(remote) == results(local)
    rows, digests = results(remote)
    assert len(rows) == 4 and len(digests) == 4 and all(r["status"] == "ran" for r in rows)
    assert not list(remote.glob("*.part")) and not list(remote.glob(".rig-probe-*"))


def test_ctrl_c_stops_the_campaign_closes_the_cluster_and_removes_partial_logs(tmp_path):
    src = tmp_path / "long.toml"
    src.write_text(textwrap.dedent("""
        [base]
        bench.camera.backend = "ideal"
        log.frames = "none"

        [[group]]
        name = "long"
        controllers = ["dccc"]
        waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, axes = "x", duration_s = 8}]
        seeds = [1, 2, 3, 4, 5, 6]
        """))
    out = tmp_path / "out"
    # As from a terminal: SIGINT at its default, so Python turns it into KeyboardInterrupt. A test
    # run started in the background of a script (`./.ci/run &`) has SIGINT ignored, and a process
    # inherits that: the campaign would then rightly ignore the Ctrl-C, as a background job does.
    proc = subprocess.Popen([*RIG, "campaign", str(src), "-o", str(out), "--workers", "2", "--dashboard", "off"],
                            start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert wait_until(lambda: glob.glob(str(out / "*.mcap.part")) or proc.poll() is not None, 300)
        assert proc.poll() is None, proc.communicate()
        workers = [p for p in session_pids(proc.pid) if p != proc.pid]
        assert workers, "the local cluster's worker processes"
        os.killpg(proc.pid, signal.SIGINT)           # what Ctrl-C in a terminal does
        out_text, err = proc.communicate(timeout=180)
        assert proc.returncode == 130, err + out_text
        assert "rig: interrupted" in err and "Traceback" not in err, err
        assert wait_until(lambda: not session_pids(proc.pid), 60), "worker processes outlived the campaign"
        assert not list(out.glob("*.part"))
        assert not (out / "index.json").exists()
    finally:
        end_session(proc)


@pytest.mark.parametrize("args, message", [
    (["--scheduler", "tcp://127.0.0.1:notaport"], "--scheduler"),
    (["--scheduler", "127.0.0.1:8786", "--workers", "2"], "--workers sizes the local cluster"),
    (["--scheduler", "127.0.0.1:8786", "--dashboard", ":8787"], "--dashboard is for the local cluster"),
    (["--dashboard", "here"], "--dashboard 'here'"),
])
def test_a_bad_cluster_option_is_one_line_and_exit_2(tmp_path, capsys, args, message):
    src = tmp_path / "dask.toml"
    src.write_text(textwrap.dedent(CAMPAIGN))
    code = main(["campaign", str(src), "-o", str(tmp_path / "out"), *args])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("rig: error:") and err.count("\n") == 1 and message in err, err


def test_a_scheduler_that_is_not_there_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    from rig.campaigns import cluster

    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 2)   # how long it tries is not what is tested
    src = tmp_path / "dask.toml"
    src.write_text(textwrap.dedent(CAMPAIGN))
    code = main(["campaign", str(src), "-o", str(tmp_path / "out"), "--scheduler", f"127.0.0.1:{free_port()}"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("rig: error: cannot reach the Dask scheduler at tcp://127.0.0.1:"), err
    assert err.count("\n") == 1
