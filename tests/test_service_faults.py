"""Faults of a distributed trial's processes and the recorder's continuation, as pure decisions:
the fault plan (what the supervisor does when), the trial runner's watch (ride through a
restarted recorder, end at a fatal fault), the recorder node (continue a killed recorder's trial
in its next segment, stop on a failed write). No Zenoh, no processes."""

from __future__ import annotations

import json
import os
import time

import pytest

from rig.core import messages as m
from rig.core.config import ConfigError
from rig.core.faultplan import FaultPlanError, parse_fault
from rig.hosts.distributed import TrialWatch, bench_waits_for
from rig.hosts.service_faults import ServiceFaultPlan
from rig.nodes.recorder import CONTROL, MCAP, RAW, RecorderNode
from rig.cli.main import main
from services.recorder import RESUME_S, journal_path, read_journal

SERVICES = ["bench", "servo", "target", "camera", "controller", "recorder"]
S = 1_000_000_000


def plan(*faults):
    return ServiceFaultPlan([parse_fault(f) for f in faults], SERVICES)


def test_a_kill_is_done_once_when_the_rigs_time_reaches_it():
    p = plan("kill@2s,service=controller")
    assert p.due(1.9, 0.0) == []
    acts = p.due(2.0, 0.0)
    assert [(a.what, a.service, a.start) for a in acts] == [("kill", "controller", True)]
    assert p.due(3.0, 1.0) == [] and p.active == {0: "kill@2s,service=controller"}


def test_a_stopped_process_is_continued_after_its_duration_of_wall_time_whatever_the_rigs_time():
    p = plan("stop@1s:2s,service=servo")
    assert [a.what for a in p.due(1.0, 100.0)] == ["stop"]
    assert p.due(1.0, 101.9) == []          # the rig's time waits while the servo is stopped
    assert [a.what for a in p.due(1.0, 102.0)] == ["cont"] and p.active == {}


def test_a_process_still_stopped_at_the_end_is_continued():
    p = plan("stop@1s:60s,service=camera")
    p.due(1.0, 0.0)
    assert [(a.what, a.service) for a in p.finish()] == [("cont", "camera")]


def test_a_fault_of_a_service_the_rig_does_not_have_is_refused():
    with pytest.raises(ConfigError, match="no service 'gyro'"):
        plan("kill@1s,service=gyro")


def test_stop_needs_a_duration_and_a_service():
    with pytest.raises(FaultPlanError, match="needs a duration"):
        parse_fault("stop@1s,service=servo")
    with pytest.raises(FaultPlanError, match="missing parameter service"):
        parse_fault("kill@1s")


def test_a_process_fault_in_process_and_a_node_fault_distributed_are_one_line_errors(capsys):
    assert main(["trial", "--duration", "1", "--no-log", "--fault", "kill@0.5s,service=servo"]) == 2
    assert "add --distributed" in capsys.readouterr().err
    assert main(["trial", "--distributed", "--duration", "1", "--fault", "frame_drop@0.5s"]) == 2
    err = capsys.readouterr().err
    assert "in-process only" in err and "kill, restart, stop" in err and "Traceback" not in err


# ----------------------------------------------------------------------------- the runner's watch

def test_a_restarted_recorder_is_ridden_through_and_listed():
    w = TrialWatch(SERVICES, 0, 4 * S, restartable=frozenset({"recorder"}))
    w.lost("recorder", 1 * S)
    assert w.state(2 * S) == "running" and w.reason is None
    assert "recorder lost at t = 1.000 s and restarted" in w.rode[0]
    assert w.state(4 * S) == "done"


def test_a_recorder_that_gives_up_ends_the_trial():
    w = TrialWatch(SERVICES, 0, 4 * S, restartable=frozenset({"recorder"}))
    w.failed(["recorder"], 1 * S)
    assert w.state(1 * S) == "running" and w.state(int(1.5 * S)) == "aborted" and "recorder lost" in w.reason


def test_a_fatal_fault_ends_the_trial_at_once_and_names_the_injected_fault_in_effect():
    w = TrialWatch(SERVICES, 0, 4 * S)
    w.during = ("stop@1s:2s,service=servo",)
    w.fatal("recorder", "recording_failed", "recording t.mcap failed: no space", 2 * S)
    assert w.state(2 * S) == "aborted"
    assert w.reason == ("recorder.recording_failed: recording t.mcap failed: no space at t = 2.000 s "
                        "during stop@1s:2s,service=servo")


def test_a_lost_servo_is_not_ridden_through_even_when_the_recorder_may_be():
    w = TrialWatch(SERVICES, 0, 4 * S, restartable=frozenset({"recorder"}))
    w.lost("servo", 1 * S)
    assert w.state(1 * S) == "running" and w.state(int(1.5 * S)) == "aborted" and "servo lost" in w.reason


def test_a_rig_whose_time_stands_still_past_the_hold_limit_ends_the_trial_and_says_what_the_bench_waits_for():
    w = TrialWatch(SERVICES, 0, 4 * S, hold_limit_ns=10 * S)
    reports = [{"run_holds": 0, "target_holds": 40}, {"run_holds": 0, "target_holds": 90}]
    why = lambda: bench_waits_for(reports)  # noqa: E731
    for wall in range(0, 10):                      # moving: never held, however slowly
        w.held(wall * S // 100, wall * S, why)
    w.held(int(1.5 * S), 20 * S, why)
    w.held(int(1.5 * S), 29 * S, why)              # standing 9 s: still waited for
    assert w.state(int(1.5 * S)) == "running"
    w.held(int(1.5 * S), 30 * S, why)
    assert w.state(int(1.5 * S)) == "aborted"
    assert w.reason == ("the rig's time held at t = 1.500 s for 10 s with every service alive "
                        "(the bench waits for the target's setpoints)")


def test_a_world_that_never_begins_ends_the_trial_at_the_hold_limit():
    w = TrialWatch(SERVICES, 0, 4 * S, hold_limit_ns=5 * S)
    w.held(None, 0, lambda: bench_waits_for([{"run_holds": 3}, {"run_holds": 7}]))
    w.held(None, 5 * S, lambda: bench_waits_for([{"run_holds": 3}, {"run_holds": 7}]))
    assert w.state(None) == "aborted" and w.reason.startswith("the rig's time never began for 5 s")
    assert "(the bench waits for TRIAL_START)" in w.reason
    assert bench_waits_for([]) == "no status report from the bench"


# ----------------------------------------------------------------------------- the recorder node

def inbox(raw=(), control=(), mcap=()):
    return {RAW: list(raw), CONTROL: list(control), MCAP: list(mcap)}


def test_a_trial_file_is_opened_with_its_journal(tmp_path):
    node = RecorderNode("r1", tmp_path)
    outs = node.step(0, inbox(control=[("start", {"file": "t.mcap", "metadata": {"trial": {"seed": "1"}}}, "q")]))
    (open_,) = [o.msg for o in outs if o.topic == MCAP]
    assert open_[0] == "open" and open_[1] == tmp_path / "t.mcap"
    assert open_[4] == {"rig_id": "r1", "first": str(tmp_path / "t.mcap"), "segment": 1,
                        "metadata": {"trial": {"seed": "1"}}}


def test_a_restarted_recorder_continues_the_trial_in_its_next_segment(tmp_path):
    journal = {"rig_id": "r1", "first": str(tmp_path / "t.mcap"), "segment": 1, "metadata": {"trial": {"seed": "1"}}}
    node = RecorderNode("r1", tmp_path, resume=journal)
    (open_,) = [o.msg for o in node.step(0, inbox()) if o.topic == MCAP]
    assert open_[1] == tmp_path / "t.seg2.mcap"
    assert open_[3]["segment"] == {"index": "2", "first": "t.mcap"} and open_[3]["trial"] == {"seed": "1"}
    assert open_[4]["segment"] == 2
    # it answers for the trial by its name (the first segment)
    (reply,) = [o.msg for o in node.step(1, inbox(control=[("info", {}, "q")])) if o.topic == CONTROL]
    assert reply[1]["file"] == str(tmp_path / "t.mcap") and reply[1]["segment"] == 2


def test_a_failed_write_is_a_fatal_fault_and_the_trial_file_is_closed(tmp_path):
    node = RecorderNode("r1", tmp_path)
    node.step(0, inbox(control=[("start", {"file": "t.mcap"}, "q")]))
    outs = node.step(1, inbox(mcap=["write failed: [Errno 28] No space left on device"]))
    (fault,) = [o.msg for o in outs if o.topic == "rig/faults"]
    assert fault.severity == m.Severity.FATAL and fault.code == "recording_failed" and "No space" in fault.text
    assert [o.msg[0] for o in outs if o.topic == MCAP] == ["close"]
    (reply,) = [o.msg for o in node.step(2, inbox(control=[("stop", {}, "q")])) if o.topic == CONTROL]
    assert reply[1]["failure"] is None or "No space" in reply[1]["failure"]


def test_the_recorder_says_how_long_ago_it_last_heard_each_service(tmp_path):
    """Whom the recorder hears (a status of each, by this node's time), asked before an attached
    trial starts: a service cut off from the recorder alone would be missing from its log."""
    from rig.core.topics import STATUS, key

    node = RecorderNode("r1", tmp_path)
    status = lambda svc: (key("r1", STATUS, svc), m.ServiceStatus(header=m.header(0, 0, svc), service=svc)
                          .SerializeToString(), 0)
    node.step(1_000_000_000, inbox(raw=[status("bench"), status("servo")]))
    node.step(3_500_000_000, inbox(raw=[status("servo")]))
    (reply,) = [o.msg for o in node.step(4_000_000_000, inbox(control=[("info", {}, "q")])) if o.topic == CONTROL]
    assert reply[1]["heard_s"] == {"bench": 3.0, "servo": 0.5}


def test_only_a_recent_journal_of_this_rig_is_continued(tmp_path):
    path = journal_path(tmp_path, "r1")
    path.write_text(json.dumps({"rig_id": "r1", "first": "x.mcap", "segment": 1, "metadata": {}}))
    assert read_journal(tmp_path, "r1")["first"] == "x.mcap"
    assert read_journal(tmp_path, "r2") is None                     # another rig's name: not ours
    old = time.time() - RESUME_S - 1
    os.utime(path, (old, old))
    assert read_journal(tmp_path, "r1") is None and not path.exists()   # a stale one is removed
    path.write_text("{not json")
    assert read_journal(tmp_path, "r1") is None


def test_a_partition_cuts_the_link_and_mends_it_after_its_duration_of_wall_time():
    p = plan("partition@1s:3s")
    assert p.partitions
    assert [(a.what, a.start) for a in p.due(1.0, 10.0)] == [("cut", True)]
    assert p.due(1.0, 12.9) == [] and p.active == {0: "partition@1s:3s"}
    assert [(a.what, a.start) for a in p.due(1.0, 13.0)] == [("mend", False)]
    q = plan("partition@1s:3s")
    q.due(1.0, 0.0)
    assert [a.what for a in q.finish()] == ["mend"]     # never left apart


def test_partition_needs_a_duration_and_refuses_a_zenoh_config_of_the_users(capsys, tmp_path):
    with pytest.raises(FaultPlanError, match="needs a duration"):
        parse_fault("partition@1s")
    zc = tmp_path / "z.json5"
    zc.write_text("{}")
    assert main(["trial", "--distributed", "--duration", "1", "--zenoh-config", str(zc),
                 "--fault", "partition@0.5s:1s"]) == 2
    assert "makes the two hosts' Zenoh configs itself" in capsys.readouterr().err
