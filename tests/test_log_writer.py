"""The MCAP writer process (rig.logs.writer): the same log as the writer thread, and a log that
survives whatever ends the trial: the writer's own death, the trial's, a Ctrl-C."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from rig.logs.mcap import McapRecorder, read_messages
from rig.logs.writer import ProcessRecorder
from rig.runners.trial import prepare, run_trial
from tests.conftest import trial_cfg

# Long enough that the trial is still running when the test acts on it (each test ends it early).
LONG_TRIAL = ["trial", "--duration", "900", "--frames", "none", "--camera", "ideal", "--quiet"]
PATIENCE_S = 120       # generous: a busy machine starts slowly; no result depends on it


def test_the_writer_process_logs_exactly_what_the_writer_thread_logs(tmp_path):
    cfg = trial_cfg(duration_s=2.0)
    logs = {}
    for writer in ("thread", "process"):
        run_trial(prepare(cfg), tmp_path / f"{writer}.mcap", writer=writer)
        logs[writer] = read_messages(tmp_path / f"{writer}.mcap", derived=True)
    thread, process = logs["thread"], logs["process"]
    assert process.warning is None and not process.truncated
    assert {t: [m.SerializeToString() for m in v] for t, v in thread.messages.items()} == \
           {t: [m.SerializeToString() for m in v] for t, v in process.messages.items()}
    assert thread.schemas == process.schemas and thread.metadata.keys() == process.metadata.keys()
    assert sum(map(len, process.messages.values())) > 1000


@pytest.fixture
def rig_trial(tmp_path):
    """Start a long ``rig trial`` logging to ``tmp_path/t.mcap``: (process, log path). Whatever the
    test does, the trial is gone afterwards."""
    started = []

    def start(**popen) -> tuple[subprocess.Popen, Path]:
        out = tmp_path / "t.mcap"
        # SIGINT as in a terminal's foreground job: a test run in the background (CI, `cmd &`)
        # inherits it ignored, and the trial would never see the Ctrl-C.
        p = subprocess.Popen([sys.executable, "-m", "rig.cli", *LONG_TRIAL, "--out", str(out)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL), **popen)
        started.append(p)
        return p, out
    yield start
    for p in started:
        if p.poll() is None:
            p.kill()
            p.communicate()


def _cmdline(proc: psutil.Process) -> str:
    try:
        return " ".join(proc.cmdline())
    except psutil.NoSuchProcess:      # a short-lived child (the provenance's git) already gone
        return ""


def _running(p: subprocess.Popen, out: Path) -> psutil.Process:
    """The trial's writer process, once the log holds a few chunks."""
    deadline = time.monotonic() + PATIENCE_S
    while time.monotonic() < deadline:
        assert p.poll() is None, p.communicate()
        writers = [c for c in psutil.Process(p.pid).children() if "rig.logs.writer" in _cmdline(c)]
        if writers and out.exists() and out.stat().st_size > 200_000:
            return writers[0]
        time.sleep(0.05)
    p.kill()
    pytest.fail(f"the trial did not start logging within {PATIENCE_S} s")


def test_a_trial_whose_writer_process_dies_stops_with_one_line_and_a_sealed_log(rig_trial):
    p, out = rig_trial()
    _running(p, out).kill()
    _, err = p.communicate(timeout=PATIENCE_S)
    assert p.returncode == 3 and err.count("\n") == 1 and "Traceback" not in err, err
    assert "the log writer process ended (signal 9)" in err and "safe in it" in err, err
    log = read_messages(out)
    assert "the log writer process ended" in log.warning, log.warning
    cmds = log.messages["controller/velocity_cmd"]
    assert len(cmds) > 100 and [c.header.seq for c in cmds] == list(range(len(cmds)))


def test_a_killed_trial_leaves_a_complete_log_of_what_it_had_sent(rig_trial):
    p, out = rig_trial()
    writer = _running(p, out)
    p.kill()                         # the trial, not its writer: the writer sees its input end
    p.communicate(timeout=PATIENCE_S)
    writer.wait(timeout=PATIENCE_S)
    log = read_messages(out)
    assert log.warning is None and not log.truncated      # summary and index written
    cmds = log.messages["controller/velocity_cmd"]
    assert len(cmds) > 100 and [c.header.seq for c in cmds] == list(range(len(cmds)))


def test_ctrl_c_ends_the_trial_with_a_complete_log(rig_trial):
    p, out = rig_trial(start_new_session=True)
    writer = _running(p, out)
    os.killpg(p.pid, signal.SIGINT)  # as the terminal does: the writer gets it too, and ignores it
    _, err = p.communicate(timeout=PATIENCE_S)
    assert p.returncode == 130 and "interrupted" in err, err
    assert not writer.is_running() or writer.status() == psutil.STATUS_ZOMBIE
    log = read_messages(out)
    assert log.warning is None and not log.truncated
    assert log.count("controller/velocity_cmd") > 100


@pytest.mark.parametrize("recorder", [McapRecorder, ProcessRecorder])
def test_either_writer_finishes_the_file_when_the_caller_fails(tmp_path, recorder):
    out = tmp_path / "fail.mcap"
    with pytest.raises(RuntimeError):
        with recorder(out) as rec:
            rec.metadata("trial", {"seed": "1"})
            raise RuntimeError("node crashed")
    log = read_messages(out)
    assert not log.truncated and log.metadata["trial"]["seed"] == "1"


@pytest.mark.parametrize("recorder", [McapRecorder, ProcessRecorder])
def test_either_writer_rejects_and_counts_a_message_stamped_before_the_epoch(tmp_path, recorder):
    from rig.core import messages as m
    out = tmp_path / "neg.mcap"
    with recorder(out) as rec:
        rec.put("servo/estop", m.TrialEvent(header=m.header(-3_000_000, 0, "t"), text="early"), log_ns=1000)
        rec.put("servo/estop", m.TrialEvent(header=m.header(-1, 1, "t"), text="bad"), log_ns=-1)
        for i in range(2, 100):
            rec.put("servo/estop", m.TrialEvent(header=m.header(i, i, "t"), text="x"), log_ns=1000 + i)
    log = read_messages(out)
    stamps = [e.header.stamp_ns for e in log.messages["servo/estop"]]
    assert stamps == list(range(2, 100)) and rec.rejected["servo/estop"] == 2 and rec.count == 98


def test_the_writer_process_seals_the_log_at_the_file_size_limit_and_the_next_put_says_so(tmp_path):
    import resource

    from rig.core import messages as m
    from rig.logs.durable import RecordingError

    out = tmp_path / "s.mcap"
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (60_000, hard))    # the writer process inherits it
    try:
        rec = ProcessRecorder(out)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    with pytest.raises(RecordingError) as err:
        for i in range(1_000_000):
            rec.put("servo/estop", m.TrialEvent(header=m.header(i * 1_000_000, i, "t"), text="x" * 50),
                    log_ns=i * 1_000_000)
        rec.close()
    rec.close()                                   # already reported: closing again is quiet
    assert "File too large" in str(err.value) and err.value.safe_messages > 0
    log = read_messages(out)
    assert log.count("servo/estop") == err.value.safe_messages == rec.safe_messages
    assert "File too large" in log.warning


def test_a_writer_process_that_dies_before_its_first_chunk_leaves_a_valid_log_that_names_the_loss(tmp_path):
    from rig.core import messages as m
    from rig.logs.durable import RecordingError

    out = tmp_path / "early.mcap"
    rec = ProcessRecorder(out)
    rec.metadata("trial", {"seed": "1"})
    rec.put("servo/estop", m.TrialEvent(header=m.header(1, 0, "t"), text="x"), log_ns=1)
    rec._proc.kill()
    rec._proc.wait(timeout=PATIENCE_S)         # (dead before its first chunk was complete)
    with pytest.raises(RecordingError) as err:
        rec.close()
    assert "the log writer process ended (signal 9)" in str(err.value) and err.value.safe_messages == 0
    assert err.value.lost_messages == 1
    log = read_messages(out)
    assert log.truncated and "the log writer process ended" in log.warning and not log.messages
