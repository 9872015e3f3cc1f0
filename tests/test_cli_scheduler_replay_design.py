"""Through the CLI: `rig campaign --scheduler` at a server that is no Dask scheduler (one line, bounded,
no hang or traceback), `rig replay --topics` with the channel names `rig info` shows (and unknown ones),
`rig design` of an unstable loop."""

from __future__ import annotations

import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from rig.cli.main import main
from tests.conftest import one_error_line

CAMPAIGN = """
[campaign]
name = "r3"

[base]
settle_s = 0.5
bench.camera.backend = "ideal"
log.frames = "none"

[[group]]
name = "etf"
controllers = ["sp"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, duration_s = 1.0}]
"""


def rig(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rig.cli", *argv], capture_output=True, text=True, timeout=timeout)


# ----------------------------------------------------------------------------- --scheduler at a non-Dask server

class _Server:
    """A loopback TCP server of the test's own: it accepts, sends ``greeting`` (may be empty) and
    then holds the connection open, saying nothing more."""

    def __init__(self, greeting: bytes) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen()
        self.port = self.sock.getsockname()[1]
        self.greeting, self.conns, self.stop = greeting, [], False
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while not self.stop:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(c)
            try:
                c.sendall(self.greeting)
            except OSError:
                pass

    def close(self) -> None:
        self.stop = True
        for c in [*self.conns, self.sock]:
            c.close()


# b"": the hang case (accepts, says nothing). The other: a frame count of 1 then a frame length
# of ~3 EiB, as garbage from another protocol reads (Dask tried to allocate it: a MemoryError).
@pytest.mark.parametrize("greeting, why", [
    (b"", "did not answer Dask's handshake"),
    (struct.pack("<Q", 1) + struct.pack("<Q", 3_540_000_000_000_000_000) + b"x" * 64, "not in Dask's protocol"),
    (b"HTTP/1.0 400 Bad request\r\n\r\n" * 8, "not in Dask's protocol"),
], ids=["silent", "huge-frame", "http"])
def test_a_scheduler_address_that_is_no_dask_scheduler_is_one_line_exit_2_bounded(tmp_path, monkeypatch, capsys,
                                                                                  greeting, why):
    from rig.campaigns import cluster

    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 2)     # the bound, shortened: not what is tested
    src = tmp_path / "c.toml"
    src.write_text(textwrap.dedent(CAMPAIGN))
    server = _Server(greeting)
    result: list = []
    t = threading.Thread(target=lambda: result.append(main(["campaign", str(src), "-o", str(tmp_path / "out"),
                                                            "--quiet", "--scheduler", f"127.0.0.1:{server.port}"])),
                         daemon=True)
    t0 = time.monotonic()
    t.start()
    t.join(60)          # the old code hung for ever here
    server.close()
    assert not t.is_alive(), "rig campaign --scheduler hung on a server that is no Dask scheduler"
    assert time.monotonic() - t0 < 30
    err = capsys.readouterr().err
    line = one_error_line(err)
    assert result == [2]
    assert f"no Dask scheduler at tcp://127.0.0.1:{server.port}" in line and why in line, line
    assert not (tmp_path / "out").exists()         # nothing ran: no empty output folder left


# ----------------------------------------------------------------------------- rig replay --topics

@pytest.fixture(scope="module")
def log(tmp_path_factory):
    out = tmp_path_factory.mktemp("r3") / "t.mcap"
    assert main(["trial", "--camera", "ideal", "--frames", "none", "--duration", "0.5", "--out", str(out),
                 "--quiet"]) == 0
    return out


def test_replay_takes_the_topic_as_rig_info_names_it_and_warns_when_no_service_is_live(log):
    from rig.hosts.session import free_port_plan

    port = free_port_plan()     # a rig of its own on loopback, with no service: nothing live
    slash = rig("replay", str(log), "--topics", "/camera/boresight", "--speed", "max", "--rig", "r3x",
                "--set", f"services.base_port={port}")
    plain = rig("replay", str(log), "--topics", "camera/boresight", "--speed", "max", "--rig", "r3x",
                "--set", f"services.base_port={port}")
    assert slash.returncode == 0 and plain.returncode == 0, slash.stderr + plain.stderr
    n = slash.stdout.split()[1]
    assert int(n) > 0 and slash.stdout.split()[:2] == plain.stdout.split()[:2], (slash.stdout, plain.stdout)
    assert "rig: warning: no service of rig 'r3x' is live" in slash.stderr and "Traceback" not in slash.stderr


def test_replay_of_a_damaged_log_replays_what_is_readable_and_counts_what_it_read(log, tmp_path):
    from rig.hosts.session import free_port_plan

    cut = tmp_path / "cut.mcap"
    data = log.read_bytes()
    cut.write_bytes(data[:len(data) * 3 // 5])      # a log whose end is lost (a full disk, a kill)
    r = rig("replay", str(cut), "--speed", "max", "--rig", "r3d", "--set", f"services.base_port={free_port_plan()}")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    sent = int(r.stdout.split()[1])
    warning = next(ln for ln in r.stderr.splitlines() if "damaged log" in ln)
    read = int(warning.rsplit("(", 1)[1].split()[0])     # (every topic: the plot channels, not replayed, too)
    assert read >= sent > 0 and warning.endswith(f"({read} messages read)"), (r.stdout, warning)


@pytest.mark.parametrize("topics", ["nosuch", "/camera/boresight,nosuch"])
def test_replay_refuses_a_topic_the_log_does_not_hold_naming_it_and_the_logs_topics(log, topics):
    r = rig("replay", str(log), "--topics", topics, "--speed", "max")
    assert r.returncode == 2 and r.stdout == ""
    line = one_error_line(r.stderr)
    assert "'nosuch'" in line and "camera/boresight" in line and "servo/state" in line, line


# ----------------------------------------------------------------------------- rig design of an unstable loop

@pytest.mark.parametrize("args, rho", [
    (["--controller", "sp", "--tau-m", "0.01", "--delay", "0.03"], "1.1447"),
    (["--cp", "1e9"], "1e+120"),
])
def test_design_of_an_unstable_loop_prints_no_etf_and_exits_1(args, rho):
    r = rig("design", *args)
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"spectral radius {rho} (UNSTABLE)" in r.stdout, r.stdout
    assert "|E/R|" not in r.stdout and "Traceback" not in r.stderr
    assert max(len(w) for w in r.stdout.split()) < 40, r.stdout     # no 120-digit number


def test_design_help_names_its_exit_status():
    r = rig("design", "--help")
    assert r.returncode == 0 and "exit status" in r.stdout and "1 the sampled loop is unstable" in " ".join(r.stdout.split())
