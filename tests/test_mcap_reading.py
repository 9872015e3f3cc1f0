"""Reading logs back: complete files, truncated files, garbage."""

from __future__ import annotations

import pytest

from rig.logs.mcap import McapRecorder, read_messages
from rig.runners.trial import prepare, run_trial
from tests.conftest import trial_cfg


@pytest.fixture(scope="module")
def log_path(tmp_path_factory):
    out = tmp_path_factory.mktemp("log") / "t.mcap"
    run_trial(prepare(trial_cfg(duration_s=4.0, log={"frames": "none"})), out)
    return out


def test_a_complete_log_reads_without_warning(log_path):
    log = read_messages(log_path)
    assert not log.truncated and log.warning is None and log.count("controller/velocity_cmd") == 4000


def test_a_truncated_log_yields_its_complete_chunks_and_a_warning(log_path, tmp_path):
    data = log_path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    log = read_messages(cut)
    assert log.truncated and log.warning and "damaged" in log.warning
    n = log.count("controller/velocity_cmd")
    assert 0 < n < 4000


def test_garbage_is_a_warning_not_a_traceback(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all" * 100)
    log = read_messages(bad)
    assert log.truncated and log.warning and sum(map(len, log.messages.values())) == 0


def test_recorder_finishes_the_file_even_when_the_run_fails(tmp_path):
    out = tmp_path / "fail.mcap"
    with pytest.raises(RuntimeError):
        with McapRecorder(out) as rec:
            rec.metadata("trial", {"seed": "1"})
            raise RuntimeError("node crashed")
    log = read_messages(out)
    assert not log.truncated and log.metadata["trial"]["seed"] == "1"


def test_a_message_stamped_before_the_epoch_is_rejected_and_counted_and_nothing_else_is_lost(tmp_path):
    from rig.core import messages as m
    out = tmp_path / "neg.mcap"
    with McapRecorder(out) as rec:
        rec.put("servo/estop", m.TrialEvent(header=m.header(-3_000_000, 0, "t"), text="early"), log_ns=1000)
        rec.put("servo/estop", m.TrialEvent(header=m.header(-1, 1, "t"), text="bad"), log_ns=-1)
        for i in range(2, 100):
            rec.put("servo/estop", m.TrialEvent(header=m.header(i, i, "t"), text="x"), log_ns=1000 + i)
    log = read_messages(out)
    stamps = [e.header.stamp_ns for e in log.messages["servo/estop"]]
    assert stamps == list(range(2, 100)) and rec.rejected["servo/estop"] == 2 and log.undecodable == 0
