"""`rig info` shows the trial's verdict: the one its TRIAL_STOP event states (completed, or aborted
with the reason), and "unknown" for a log that never got one (a killed trial)."""

from __future__ import annotations

import subprocess
import sys

import pytest


def rig(*argv: str) -> subprocess.CompletedProcess:
    """The real `rig` entry point in a subprocess (exit status, stdout, stderr)."""
    return subprocess.run([sys.executable, "-m", "rig.cli", *argv], capture_output=True, text=True, timeout=600)


def verdict_line(out: str) -> str:
    (line,) = [ln for ln in out.splitlines() if ln.startswith("verdict:")]
    return line


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("info")
    ok, ab = tmp / "ok.mcap", tmp / "ab.mcap"
    common = ["trial", "--camera", "ideal", "--frames", "none", "--quiet"]
    r_ok = rig(*common, "--duration", "1", "--out", str(ok))
    assert r_ok.returncode == 0, r_ok.stderr
    # The drive link lost at 0.2 s: the judge aborts the trial 2 s later (no drive at the motor).
    r_ab = rig(*common, "--duration", "2.5", "--fault", "can_loss@0.2,link=drive", "--out", str(ab))
    assert r_ab.returncode == 3, r_ab.stdout + r_ab.stderr
    return ok, r_ok.stdout.splitlines()[-1], ab, r_ab.stdout.splitlines()[-1]


def test_info_shows_a_passing_trials_verdict(logs):
    ok, said, _, _ = logs
    assert said == "verdict: completed"
    r = rig("info", str(ok))
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert verdict_line(r.stdout) == "verdict:    completed: the trial ran to its end"


def test_info_shows_an_aborted_trials_verdict_and_its_reason(logs):
    _, _, ab, said = logs
    assert said.startswith("verdict: aborted: bench.drive_cut at 2.2")
    r = rig("info", str(ab))
    # Described: exit 0 whatever the verdict (as `rig info --help` says); the line says it.
    assert r.returncode == 0 and r.stderr == "", r.stderr
    line = verdict_line(r.stdout)
    assert line.startswith("verdict:    aborted: ")
    assert line.split(":", 1)[1].strip() == said.split(":", 1)[1].strip()     # the reason `rig trial` gave
    assert "finished:   yes" in r.stdout
    assert "whatever the trial's verdict" in " ".join(rig("info", "--help").stdout.split())


def test_info_of_a_killed_trial_says_the_verdict_is_unknown(logs, tmp_path):
    _, _, ab, _ = logs
    cut = tmp_path / "killed.mcap"
    data = ab.read_bytes()
    cut.write_bytes(data[: len(data) // 2])         # its writer stopped before the TRIAL_STOP event
    r = rig("info", str(cut))
    assert r.returncode == 0 and "Traceback" not in r.stderr
    assert verdict_line(r.stdout).startswith("verdict:    unknown (no TRIAL_STOP event")
    assert "finished:   NO" in r.stdout
