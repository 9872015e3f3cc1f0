"""Reading logs back: complete files, truncated files, garbage."""

from __future__ import annotations

import pytest

from rig.logs.mcap import read_messages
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
