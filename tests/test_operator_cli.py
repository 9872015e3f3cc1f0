"""The operator's commands on a rig (`rig status`, `estop`, `serve`, `up`, `down`, `replay`,
`live`, `trial --distributed`) through the real entry point: a bad --rig or --timeout is one
line and exit 2 before anything is reached; Ctrl-C of a distributed trial still ends with its
verdict as the last line."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rig.core.config import to_toml
from rig.hosts.distributed import wait_live
from rig.hosts.session import client_config, open_session
from rig.hosts.supervisor import Supervisor
from tests.conftest import one_error_line
from tests.test_distributed import free_base_port, rig_cfg, statuses

RIG_RULE = "rig_id must be one Zenoh key segment"


def rig(*argv: str, cwd: Path | None = None, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """`rig ARGV` in a subprocess of its own session; killed (with what it started) if it is still
    running after ``timeout`` (a command that should have been refused, and ran)."""
    p = subprocess.Popen([sys.executable, "-m", "rig.cli", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=cwd, start_new_session=True)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate()
        pytest.fail(f"`rig {' '.join(argv)}` still ran after {timeout:g} s: {err[-2000:]}")
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


# Every command that takes --rig (grep -n '"--rig"' rig/cli/*.py: services._common, used by
# serve, up, status, replay, estop, down and live; trial's own), each on its own free ports so
# that nothing it might reach is another rig's.
COMMANDS = {
    "status": ["status"],
    "estop": ["estop"],
    "estop --reset": ["estop", "--reset"],
    "serve": ["serve", "servo", "--duration", "5"],
    "up": ["up"],
    "down": ["down"],
    "replay": ["replay", "{log}"],
    "live": ["live", "--duration", "5", "--live-port", "0"],
    "trial --attach": ["trial", "--distributed", "--attach", "--duration", "2", "--out", "{out}"],
}
BAD_IDS = ["*", "si*", "a/b", "a b", "bad id/x", "@x", "$x", ""]
# Every command with a wildcard; the reviewer's cases; every kind of bad id on one command.
CASES = ([(c, "*") for c in COMMANDS] + [("estop", "si*"), ("estop", "a b"), ("up", "bad id/x"), ("serve", "a/b")]
         + [("status", b) for b in BAD_IDS if b != "*"])


@pytest.fixture(scope="module")
def a_log(tmp_path_factory):
    from tests.test_sequence_gaps import write_log

    return write_log(tmp_path_factory.mktemp("op") / "replay.mcap", list(range(10)))


@pytest.mark.parametrize("command, bad", CASES)
def test_every_command_that_takes_a_rig_id_refuses_an_invalid_one_in_one_line(tmp_path, a_log, command, bad):
    argv = [a.format(log=a_log, out=tmp_path / "t.mcap") for a in COMMANDS[command]]
    run = rig(*argv, "--rig", bad, "--set", f"services.base_port={free_base_port()}", cwd=tmp_path, timeout=30)
    line = one_error_line(run.stderr)
    assert run.returncode == 2 and RIG_RULE in line and repr(bad) in line, run.stderr
    assert run.stdout == ""
    assert not (tmp_path / ".rig").exists()          # `up`: nothing materialised, no pid file


def test_estop_with_a_wildcard_rig_id_does_not_latch_another_rigs_servo(tmp_path):
    """The safety case: `rig estop --rig '*'` published on every rig's e-stop key. A standing
    rig's servo (its own id) stays released, and its status says so."""
    base = free_base_port()
    cfg = rig_cfg(base, bench={"camera": {"backend": "ideal"}})
    config = tmp_path / "rig.toml"
    config.write_text(to_toml(cfg))
    names = ["recorder", "bench", "servo", "target"]
    sup = Supervisor(names, config, cfg.rig_id, None, tmp_path / "rec", tmp_path / "logs", echo=False)
    sup.start()
    session = open_session(client_config(None, base))
    try:
        wait_live(session, cfg.rig_id, names, 600.0, sup=sup)
        assert json.loads(statuses(session, cfg.rig_id)["servo"].json)["estopped"] is False
        run = rig("estop", "--config", str(config), "--rig", "*", "--timeout", "3", cwd=tmp_path)
        assert run.returncode == 2 and RIG_RULE in one_error_line(run.stderr)
        assert json.loads(statuses(session, cfg.rig_id)["servo"].json)["estopped"] is False
    finally:
        session.close()
        sup.stop()


@pytest.mark.parametrize("command, timeout", [("status", "-1"), ("estop", "-1"), ("down", "-1"), ("status", "0"),
                                              ("estop", "nan"), ("status", "inf")])
def test_a_timeout_that_is_not_a_positive_number_of_seconds_is_one_line(tmp_path, command, timeout):
    run = rig(command, "--timeout", timeout, "--set", f"services.base_port={free_base_port()}", cwd=tmp_path)
    line = one_error_line(run.stderr)
    assert run.returncode == 2 and line == f"rig: error: --timeout must be a finite number of seconds > 0, got {timeout}"


# ----------------------------------------------------------------------------- Ctrl-C of a distributed trial

def test_ctrl_c_of_a_distributed_trial_ends_with_its_verdict_as_the_last_line(tmp_path):
    cfg = rig_cfg(free_base_port(), duration_s=120.0, settle_s=0.5, bench={"camera": {"backend": "ideal"}},
                  log={"frames": "none"})
    config = tmp_path / "rig.toml"
    config.write_text(to_toml(cfg))
    out = tmp_path / "trial.mcap"
    # SIGINT as in a terminal's foreground job: a test run in the background (CI, `cmd &`)
    # inherits it ignored, and the trial would never see the Ctrl-C.
    p = subprocess.Popen([sys.executable, "-m", "rig.cli", "trial", "--distributed", "--config", str(config),
                          "--out", str(out), "--quiet", "--log-dir", str(tmp_path / "logs")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                         start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 180
        while not (out.exists() and out.stat().st_size > 20_000):     # the recorder is recording the trial
            assert p.poll() is None, p.communicate()
            assert time.monotonic() < deadline, "the distributed trial did not start recording"
            time.sleep(0.2)
        time.sleep(1.0)
        os.killpg(p.pid, signal.SIGINT)                 # as the terminal does on Ctrl-C
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.communicate()
    assert p.returncode == 130, (stdout, stderr)
    assert "Traceback" not in stderr, stderr
    assert stdout.splitlines()[-1] == "verdict: aborted: interrupted", stdout
    info = rig("info", str(out), cwd=tmp_path)
    assert "aborted: interrupted" in info.stdout, info.stdout
