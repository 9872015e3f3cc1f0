"""A trial attached to a standing rig in exact lockstep starts at its stamp, or says how late it began.

The runner stamps TRIAL_START ahead of the rig's time (rig.hosts.distributed), the standing
target streams zeros until the stamp and the waveform from it. A start that reaches the target
after its stamp begins the waveform that far into its course: the target reports
``trial_start_late``, the runner lists it in the verdict, and ``rig trial`` exits 5.
"""

from __future__ import annotations

from pathlib import Path

from rig.core import messages as m
from rig.core.faults import TRIAL_START_LATE
from rig.core.topics import EVENTS, FAULTS, TARGET
from rig.hosts.distributed import DistributedResult, _on_fault
from rig.nodes.target import Target
from rig.runners.verdict import EXIT_DEVIATED
from rig.signals.waveforms import make_waveform

MS = 1_000_000


def _standing_target(exact: bool = True) -> Target:
    wave = make_waveform("sine", amplitude=1e-3, freq=1.0)
    return Target(wave, 1000.0, 0.01, wait_for_start=True, lead_ns=0 if exact else 50 * MS, idle_at_zero=exact)


def _start(stamp_ns: int) -> m.TrialEvent:
    return m.TrialEvent(header=m.header(stamp_ns, 0, "trial"), kind=int(m.EventKind.TRIAL_START), text="start")


def _step(node: Target, t_ns: int, events=()) -> tuple[list, list]:
    outs = node.step(t_ns, {EVENTS.name: list(events)})
    blocks = [o.msg for o in outs if o.topic == TARGET.name]
    faults = [o.msg for o in outs if o.topic == FAULTS.name]
    return blocks, faults


def test_a_start_stamped_ahead_holds_zero_until_its_stamp_and_reports_nothing():
    node = _standing_target()
    blocks, faults = _step(node, 100 * MS, [_start(125 * MS)])
    assert not faults
    (block,) = blocks
    assert block.t0_ns == 100 * MS
    assert all(v == 0.0 for v in block.x)                       # 100-109 ms: before the start
    blocks, _ = _step(node, 120 * MS)
    assert all(v == 0.0 for v in blocks[0].x[:5]) and blocks[0].x[6] > 0.0   # moving from 125 ms on
    assert not node.finish(200 * MS)


def test_a_start_that_arrives_after_its_stamp_says_how_far_into_the_waveform_it_began():
    node = _standing_target()
    _step(node, 0)
    blocks, faults = _step(node, 130 * MS, [_start(80 * MS)])
    (fault,) = faults
    assert fault.code == TRIAL_START_LATE and fault.severity == m.Severity.WARNING
    assert "began 50.0 ms into its course" in fault.text, fault.text
    assert blocks[0].x[0] > 0.0                                  # the waveform at 50 ms, not at 0
    _, again = _step(node, 140 * MS)
    assert not again                                             # once per start
    assert [f.msg.code for f in node.finish(200 * MS)] == [TRIAL_START_LATE]   # the count at the end


def test_without_exact_lockstep_a_start_is_never_exact_and_not_reported_late():
    node = _standing_target(exact=False)
    _, faults = _step(node, 130 * MS, [_start(80 * MS)])
    assert not faults


def test_the_runner_lists_a_late_start_and_ends_only_on_fatal_faults():
    fatal, listed = [], []
    late = m.Fault(header=m.header(130 * MS, 0, "target"), code=TRIAL_START_LATE, severity=int(m.Severity.WARNING),
                   text="the waveform began 50.0 ms into its course", count=1)
    other = m.Fault(header=m.header(130 * MS, 1, "servo"), code="drive_limited", severity=int(m.Severity.WARNING),
                    text="drive clamped", count=1)
    total = m.Fault(header=m.header(200 * MS, 2, "target"), code=TRIAL_START_LATE, severity=int(m.Severity.INFO),
                    text="1 in total", count=1)
    for f in (late, other, total):
        _on_fault(f.SerializeToString(), fatal, listed)
    _on_fault(b"\xff\xff not a fault", fatal, listed)
    assert fatal == []
    assert listed == ["target.trial_start_late: the waveform began 50.0 ms into its course"]


def test_rig_trial_exits_5_and_names_the_late_start_in_its_verdict(tmp_path, monkeypatch, capsys):
    import rig.hosts.distributed as dist
    from rig.cli.main import main

    def ran_late(prep, out, **_):
        return DistributedResult(None, Path(out), {}, 3.0, None, 0, sim_s=2.0, run_wall_s=2.0, rig_id="standing",
                                 deviations=["target.trial_start_late: the waveform began 50.0 ms into its course"])

    monkeypatch.setattr(dist, "run_distributed", ran_late)
    rc = main(["trial", "--distributed", "--attach", "--duration", "2", "--camera", "ideal", "--quiet",
               "--out", str(tmp_path / "late.mcap")])
    out, err = capsys.readouterr()
    assert rc == EXIT_DEVIATED
    assert out.splitlines()[-1] == ("verdict: completed, not as asked: target.trial_start_late: the waveform "
                                    "began 50.0 ms into its course")
    assert err.splitlines()[-1].startswith("rig: trial completed, but not as asked: target.trial_start_late")
