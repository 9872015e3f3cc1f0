"""Faults injected through `rig trial --fault`, the verdicts, and what the log alone shows.

Every fault kind runs once through the command line; the acceptance of issue 10's in-process half
is checked on the MCAP it wrote: the fault and the verdict are in it, the drive at the motor is
zero within 20 ms where a fault takes its source away, the velocity command is zero within three
frames where it takes the controller or the camera away (and the drive is cut after the servo's
hold), no frame older than the bound is acted on, the mirror never reaches its stops.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from rig.cli.main import main
from rig.core import messages as m
from rig.core.config import MIRROR_STOP_RAD, ServoConfig
from rig.core.faultplan import DISTRIBUTED_KINDS, KINDS
from rig.logs.mcap import read_messages
from rig.signals.metrics import concat_blocks

AT = 1.0
FRAME_S = 0.02
BASE = ["--duration", "2.5", "--camera", "ideal", "--frames", "none", "--quiet", "--set", "settle_s=0.5"]

CASES = {    # one trial per kind (and the sources of the drive taken away)
    "frame_drop": "frame_drop@1:0.3",
    "frame_delay": "frame_delay@1:0.3,by=0.03",
    "frame_jitter": "frame_jitter@1:0.3",
    "spot_loss": "spot_loss@1:0.3",
    "can_loss": "can_loss@1:0.1,link=drive",
    "can_busoff": "can_busoff@1:0.1,node=servo",
    "gyro_stuck": "gyro_stuck@1:0.2",
    "gyro_bias": "gyro_bias@1:0.3,by=0.2",
    "gyro_noise": "gyro_noise@1:0.3,std=0.02",
    "target_stall": "target_stall@1:0.3",
    "stall": "stall@1:0.8,node=controller",
    "stall-servo": "stall@1:0.1,node=servo",
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("faults")
    out = {}
    for name, fault in CASES.items():
        path = d / f"{name}.mcap"
        rc = main(["trial", *BASE, "--fault", fault, "--out", str(path)])
        out[name] = (rc, path, read_messages(path))
    return out


def stop_event(log):
    stops = [e for e in log.messages["trial/events"] if e.kind == m.EventKind.TRIAL_STOP]
    assert len(stops) == 1
    return json.loads(stops[0].json)


def test_there_is_a_case_for_every_fault_kind():
    assert {f.split("@")[0] for f in CASES.values()} == set(KINDS) - set(DISTRIBUTED_KINDS)   # (those: test_distributed)


@pytest.mark.parametrize("name", list(CASES))
def test_every_fault_is_in_the_log_at_its_simulated_time_and_ridden_through(runs, capsys, name):
    rc, path, log = runs[name]
    assert rc == 0
    events = log.messages["trial/events"]
    start = [e for e in events if e.kind == m.EventKind.FAULT_START]
    end = [e for e in events if e.kind == m.EventKind.FAULT_END]
    d = json.loads(start[0].json)
    assert len(start) == len(end) == 1 and start[0].header.stamp_ns == 1_000_000_000
    assert end[0].header.stamp_ns == round((AT + d["duration_s"]) * 1e9) and d["kind"] == CASES[name].split("@")[0]
    v = stop_event(log)
    assert v["verdict"] == "completed" and [f["label"] for f in v["faults"]] == [d["label"]]
    assert v["faults"][0]["recovery_s"] is not None and v["faults"][0]["recovery_s"] < 1.0
    truth = concat_blocks(log.messages["bench/truth"])
    assert max(np.abs(truth["mirror_x"]).max(), np.abs(truth["mirror_y"]).max()) < 0.8 * MIRROR_STOP_RAD


@pytest.mark.parametrize("name", ["can_loss", "can_busoff", "stall-servo"])
def test_where_a_fault_takes_the_drives_source_away_the_drive_at_the_motor_is_zero_within_20_ms(runs, name):
    _, _, log = runs[name]
    truth = concat_blocks(log.messages["bench/truth"])
    zero = truth.t[(truth.t >= AT) & (truth["drive_x"] == 0.0) & (truth["drive_y"] == 0.0)]
    assert zero.size and zero[0] - AT <= 0.020


def test_where_the_controller_goes_away_the_command_is_zero_within_three_frames_and_the_drive_cut_after_the_hold(runs):
    _, _, log = runs["stall"]
    motor = concat_blocks(log.messages["servo/motor"])
    truth = concat_blocks(log.messages["bench/truth"])
    vzero = motor.t[(motor.t >= AT) & (motor["vcmd_x"] == 0.0) & (motor["vcmd_y"] == 0.0)][0]
    assert vzero - AT <= 3 * FRAME_S
    cut = truth.t[(truth.t >= vzero) & (truth["drive_x"] == 0.0) & (truth["drive_y"] == 0.0)][0]
    assert cut - vzero == pytest.approx(ServoConfig().hold_s, abs=0.003)
    assert np.any(truth["drive_x"][truth.t > AT + 0.9] != 0.0)          # re-armed when commands came back
    states = [(s.header.stamp_ns * 1e-9, s.state) for s in log.messages["servo/state"]]
    assert [s for _, s in states] == [m.DriveState.STANDBY, m.DriveState.DRIVING]


@pytest.mark.parametrize("name", ["frame_drop", "spot_loss"])
def test_where_the_camera_goes_away_the_command_is_zero_within_three_frames(runs, name):
    _, _, log = runs[name]
    cmds = [(c.header.stamp_ns * 1e-9, c) for c in log.messages["controller/velocity_cmd"]]
    zero = [t for t, c in cmds if t >= AT and c.vx == 0.0 and c.vy == 0.0 and c.state == m.CommandState.LOST]
    assert zero and zero[0] - AT <= 3 * FRAME_S


def test_no_frame_older_than_the_bound_is_acted_on(runs):
    _, _, log = runs["frame_delay"]
    from rig.core.config import frame_bounds, load_config

    cfg = load_config(cli=json.loads(log.metadata["trial"]["config_json"]), environ={})
    bound = frame_bounds(cfg.controller, cfg.bench)[1]
    assert bound == pytest.approx(0.040)
    stamp = {b.frame_seq: b.header.stamp_ns for b in log.messages["camera/boresight"]}
    first_use: dict[int, int] = {}
    for c in log.messages["controller/velocity_cmd"]:
        if c.frame_seq:
            first_use.setdefault(c.frame_seq, c.header.stamp_ns)
    ages = [(first_use[k] - stamp[k]) * 1e-9 for k in first_use]
    late = [k for k in stamp if AT <= stamp[k] * 1e-9 < AT + 0.3]
    assert ages and max(ages) <= bound + 1e-9
    assert late and not any(k in first_use for k in late)               # the delayed frames: never used


def test_the_trial_prints_the_faults_effect_and_ends_with_its_verdict(tmp_path, capsys):
    rc = main(["trial", *BASE, "--fault", "frame_drop@1:0.2", "--no-log"])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0 and out[-1].startswith("verdict: completed, rode through 1 fault(s): frame_drop@1s:0.2s (peak ")
    assert any(line.strip().startswith("frame_drop@1s:0.2s") for line in out[:-1])


def test_a_drive_that_never_comes_back_aborts_the_trial_with_status_3_naming_the_fault(tmp_path, capsys):
    path = tmp_path / "abort.mcap"
    rc = main(["trial", "--duration", "3.5", "--camera", "ideal", "--frames", "none", "--quiet",
               "--fault", "can_loss@1,link=drive", "--out", str(path)])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert rc == 3
    assert last.startswith("verdict: aborted: bench.drive_cut at 3.01") and last.endswith("during can_loss@1s,link=drive")
    log = read_messages(path)
    v = stop_event(log)
    assert v["verdict"] == "aborted" and v["source"] == "bench" and v["during"] == ["can_loss@1s,link=drive"]
    assert log.warning is None and log.metadata["trial"]["duration_s"] == "3.5"
    assert main(["analyze", str(path)]) == 0
    assert "verdict: aborted: bench.drive_cut" in capsys.readouterr().out


def test_without_its_rate_check_a_stuck_gyro_runs_the_mirror_into_the_limit_switch_and_the_trial_aborts(tmp_path,
                                                                                                        capsys):
    path = tmp_path / "switch.mcap"
    rc = main(["trial", *BASE, "--set", "servo.rate_residual_limit=0", "--fault", "gyro_stuck@1", "--out", str(path)])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert rc == 3 and "bench.limit_switch" in last and last.endswith("during gyro_stuck@1s")
    truth = concat_blocks(read_messages(path).messages["bench/truth"])
    assert max(np.abs(truth["mirror_x"]).max(), np.abs(truth["mirror_y"]).max()) <= MIRROR_STOP_RAD


def test_a_node_that_raises_aborts_the_trial_and_the_log_says_which(tmp_path, monkeypatch):
    from rig.nodes.controller import Controller
    from rig.runners.trial import prepare, run_trial
    from tests.conftest import trial_cfg

    real = Controller.step

    def failing(self, t_ns, inbox):
        if t_ns >= 500_000_000:
            raise ZeroDivisionError("boom")
        return real(self, t_ns, inbox)

    monkeypatch.setattr(Controller, "step", failing)
    res = run_trial(prepare(trial_cfg(duration_s=1.0, bench={"camera": {"backend": "ideal"}})), tmp_path / "r.mcap")
    assert res.verdict.aborted and res.verdict.reason.startswith("controller.raised at 0.500 s: ZeroDivisionError: boom")
    v = stop_event(read_messages(tmp_path / "r.mcap"))
    assert v["verdict"] == "aborted" and v["source"] == "controller"


def test_a_node_that_raises_as_the_trial_ends_is_named_and_the_others_still_flush(tmp_path, monkeypatch):
    """The end of a trial is a step too: a node whose flush raises aborts the trial with its name,
    and every other node still flushes (the servo commands the motors safe, its last blocks are
    logged)."""
    from rig.nodes.controller import Controller
    from rig.runners.trial import prepare, run_trial
    from tests.conftest import trial_cfg

    def failing(self, t_ns):
        raise RuntimeError("flush failed")

    monkeypatch.setattr(Controller, "finish", failing)
    res = run_trial(prepare(trial_cfg(duration_s=1.03, bench={"camera": {"backend": "ideal"}})), tmp_path / "r.mcap")
    assert res.verdict.aborted and res.verdict.reason.startswith("controller.raised at 1.030 s: RuntimeError: flush")
    log = read_messages(tmp_path / "r.mcap")
    assert stop_event(log)["source"] == "controller"
    motor = concat_blocks(log.messages["servo/motor"])
    assert motor.t[-1] >= 1.0298        # the servo's partial last block, flushed after the controller failed


def test_a_csv_target_beyond_the_range_is_refused(tmp_path, capsys):
    csv = tmp_path / "big.csv"
    csv.write_text("t,x,y\n0,0,0\n1,1e6,0\n2,0,0\n")
    rc = main(["trial", "--duration", "1", "--no-log", "--waveform", "csv", "--param", f"path={csv}"])
    assert rc == 2 and "1e+06 rad on x" in capsys.readouterr().err


def test_help_lists_every_fault_kind_and_the_exit_status(capsys):
    with pytest.raises(SystemExit):
        main(["trial", "--help"])
    out = capsys.readouterr().out
    assert all(f"{k}:" in out for k in KINDS) and "3 aborted" in out


def test_random_faults_are_deterministic_for_a_seed():
    from rig.runners.trial import prepare, run_trial
    from tests.conftest import trial_cfg

    def payloads(seed):
        cfg = trial_cfg(duration_s=1.0, seed=seed, bench={"camera": {"backend": "ideal"}},
                        faults=["frame_drop@0.3:0.5,p=0.5", "gyro_noise@0.4:0.2", "can_loss@0.5:0.3,p=0.3"])
        return [d for _, _, d in run_trial(prepare(cfg), keep_payloads=True).payloads]
    assert payloads(3) == payloads(3) != payloads(4)


def test_a_trials_faults_survive_the_toml_the_services_are_handed():
    import tomllib

    from rig.core.config import load_config, to_toml

    cfg = load_config(cli={"faults": ["frame_drop@1:0.5,p=0.5", "stall@2,node=servo"]}, environ={})
    again = load_config(cli=tomllib.loads(to_toml(cfg)), environ={})
    assert again.faults == cfg.faults and again.faults[1].duration is None


def test_faults_are_refused_for_a_distributed_trial_until_the_services_apply_them(capsys):
    rc = main(["trial", "--distributed", "--duration", "1", "--fault", "frame_drop@0.5", "--out", "/nonexistent/x.mcap"])
    assert rc == 2 and "in-process only" in capsys.readouterr().err
