"""Dropped messages from header sequence gaps: a publisher restarted mid-trial (its sequence
numbers start again from 0 under the same source name) is not a gap, through `rig info` and
`rig analyze` on a log written with the project's MCAP writer."""

from __future__ import annotations

import json

import pytest

from rig.analysis.analyze import sequence_gaps
from rig.cli.main import main
from rig.core import messages as m
from rig.core.topics import ALL, EVENTS, GYRO
from rig.logs.mcap import LogContents, McapRecorder

MS = 1_000_000


def write_log(path, seqs: list[int]):
    """A trial log whose servo/gyro blocks (source "servo") carry ``seqs``, in this order, 1 ms apart."""
    with McapRecorder(path) as rec:
        for topic in ALL:
            rec.declare(topic.name, topic.cls)
        rec.metadata("trial", {"controller": "dccc", "duration_s": str(len(seqs) * 1e-3)})
        rec.put(EVENTS.name, m.TrialEvent(header=m.header(0, 0, "trial"), kind=m.EventKind.TRIAL_START), 0)
        for i, seq in enumerate(seqs):
            t = (i + 1) * MS
            block = m.GyroRateBlock(header=m.header(t, seq, "servo"), t0_ns=t, dt_ns=MS)
            rec.put(GYRO.name, block, t)
        end = (len(seqs) + 1) * MS
        rec.put(EVENTS.name, m.TrialEvent(header=m.header(end, 1, "trial"), kind=m.EventKind.TRIAL_STOP), end)
    return path


RESTARTED = list(range(100)) + list(range(100))                 # a publisher restarted: 0..99, then 0..99
LOST_TEN = list(range(50)) + list(range(60, 100))               # 50..59 lost
# A standing rig: the recorder saw the old servo from 2961 on, then the restarted one from 0.
STANDING = list(range(2961, 3061)) + list(range(0, 80))
RESTARTED_AND_LOST = list(range(100)) + list(range(30)) + list(range(35, 100))   # the restarted one lost 5


@pytest.mark.parametrize("seqs, dropped", [(RESTARTED, 0), (LOST_TEN, 10), (STANDING, 0), (RESTARTED_AND_LOST, 5)],
                         ids=["restarted", "lost-ten", "standing-rig-restart", "restarted-and-lost"])
def test_rig_info_and_analyze_count_gaps_within_each_run_of_a_publisher(tmp_path, capsys, seqs, dropped):
    log = write_log(tmp_path / "t.mcap", seqs)
    assert main(["info", str(log)]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("dropped:"))
    assert line.split()[1] == str(dropped), out
    if dropped:
        assert f"servo/gyro[servo]={dropped}" in line
    main(["analyze", "--json", str(log)])
    doc = json.loads(capsys.readouterr().out)
    assert doc["trials"][0]["dropped"] == ({"servo/gyro[servo]": dropped} if dropped else {})


def test_a_message_arriving_late_fills_its_gap_and_is_counted_as_reordered():
    hdr = lambda s: m.GyroRateBlock(header=m.header(s * MS, s, "servo"))  # noqa: E731
    log = LogContents(path=None, messages={GYRO.name: [hdr(s) for s in (0, 1, 2, 4, 3, 5, 6)]})
    assert sequence_gaps(log) == ({}, {"servo/gyro[servo]": 1})
    log = LogContents(path=None, messages={GYRO.name: [hdr(s) for s in (0, 2, 4, 8, 10)]})    # stride 2
    assert sequence_gaps(log) == ({"servo/gyro[servo]": 1}, {})
