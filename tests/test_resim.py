"""`rig resim`: closed-loop re-simulation from a log's config, and open-loop replay of the estimator."""

from __future__ import annotations

import json

import pytest

from rig.cli.main import main
from rig.logs.mcap import read_messages
from rig.runners.resim import bit_identical
from rig.runners.trial import prepare, run_trial
from rig.signals.metrics import concat_blocks
from tests.conftest import trial_cfg


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A noisy DCCC trial (gyro noise, frame jitter): only the same seed can reproduce it."""
    cfg = trial_cfg(controller={"kind": "dccc"}, duration_s=2.0, settle_s=0.5, seed=7,
                    bench={"camera": {"backend": "ideal"}, "gyro_noise": 1e-4, "frame_jitter_s": 0.001},
                    log={"frames": "none"},
                    waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "1", "y_freq": "2"}})
    out = tmp_path_factory.mktemp("resim") / "orig.mcap"
    run_trial(prepare(cfg), out)
    return out


def truth(path):
    return concat_blocks(read_messages(path).messages["bench/truth"])


def config(path):
    return json.loads(read_messages(path, topics=set()).metadata["trial"]["config_json"])


def test_resim_with_the_same_controller_and_seed_reproduces_the_trial_bit_for_bit(recorded, tmp_path, capsys):
    new = tmp_path / "same.mcap"
    assert main(["resim", str(recorded), "--controller", "dccc", "-o", str(new)]) == 0
    a, b = truth(recorded), truth(new)
    assert bit_identical(a.t, b.t)
    for name in ("target_x", "target_y", "mirror_x", "mirror_y"):
        assert bit_identical(a[name], b[name]), name
    assert config(new) == config(recorded)
    assert "dccc -> dccc" in capsys.readouterr().out


def test_resim_with_another_controller_changes_the_controller_and_nothing_else(recorded, tmp_path, capsys):
    new = tmp_path / "sp.mcap"
    assert main(["resim", str(recorded), "--controller", "sp", "--set", "controller.velocity_limit=0.4",
                 "-o", str(new)]) == 0
    old_cfg, new_cfg = config(recorded), config(new)
    assert new_cfg["controller"]["kind"] == "sp" and new_cfg["controller"]["velocity_limit"] == 0.4
    old_cfg["controller"].update(kind="sp", velocity_limit=0.4)
    assert new_cfg == old_cfg
    a, b = truth(recorded), truth(new)
    assert bit_identical(a["target_x"], b["target_x"]) and not bit_identical(a["mirror_x"], b["mirror_x"])
    assert "dccc -> sp" in capsys.readouterr().out


def test_open_loop_replay_of_the_recorded_errors_reproduces_the_recorded_prediction(recorded, capsys):
    from rig.runners.resim import open_loop

    rep = open_loop(recorded)
    assert rep.frames >= 99
    for a in rep.axes.values():
        assert a.max_abs_diff == 0.0 and a.fresh_vs_recorded == 0.0 and a.fresh_vs_truth == a.recorded_vs_truth
    # At 1 Hz (x) the prediction beats the delayed trajectory r; at 2 Hz (y) it no longer does (Fig. 8).
    assert rep.axes["x"].recorded_vs_truth < 0.3 * rep.axes["x"].past_vs_truth
    assert main(["resim", str(recorded), "--open-loop"]) == 0
    out = capsys.readouterr().out
    assert "fresh-recorded" in out and "0.000000" in out


def test_open_loop_replay_with_other_kalman_noise_values_predicts_differently(recorded):
    from rig.runners.resim import open_loop

    # The paper's printed I/J = 100 (see the README): a much slower predictor.
    rep = open_loop(recorded, ["controller.kalman.meas_std=0.1", "controller.kalman.jerk_std=1.0"])
    assert rep.cfg.controller.kalman.ratio == pytest.approx(100.0)
    for a in rep.axes.values():
        assert a.fresh_vs_recorded > 0 and a.fresh_vs_truth > a.recorded_vs_truth


def test_resim_refuses_a_log_without_a_trial_config_and_an_existing_output(recorded, tmp_path, capsys):
    from rig.core import messages as m
    from rig.logs.mcap import McapRecorder

    bare = tmp_path / "bare.mcap"                    # a valid log, but not a trial's: no trial metadata
    with McapRecorder(bare) as rec:
        rec.put("trial/events", m.TrialEvent(header=m.header(0, 0, "test"), text="hello"), 0)
    assert main(["resim", str(bare), "--controller", "sp", "-o", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rig: error:") and "no trial config" in err
    assert main(["resim", str(recorded), "--controller", "sp", "-o", str(recorded)]) == 2
    assert "must differ" in capsys.readouterr().err


def test_resim_to_another_waveform_takes_that_waveforms_parameters_only(recorded, tmp_path, capsys):
    new = tmp_path / "chirp.mcap"
    assert main(["resim", str(recorded), "--set", "waveform.name=chirp", "--set", "waveform.params.amplitude=1mrad",
                 "--set", "waveform.params.f0=0.5", "--set", "waveform.params.f1=2", "--set",
                 "waveform.params.duration=2", "-o", str(new)]) == 0
    assert config(new)["waveform"] == {"name": "chirp", "params": {"amplitude": "1mrad", "f0": 0.5, "f1": 2,
                                                                    "duration": 2}}


def test_resim_of_another_frequency_names_both(recorded, tmp_path, capsys):
    assert main(["resim", str(recorded), "--set", "waveform.params.freq=2", "-o", str(tmp_path / "f2.mcap")]) == 0
    rows = [ln.split() for ln in capsys.readouterr().out.splitlines() if ln.strip().startswith("x ")]
    assert rows[0][1] == "1->2", rows          # x went from 1 Hz to 2 Hz (y stays at its 2 Hz)


def test_resim_whose_new_run_aborts_ends_with_its_verdict_and_exit_3(tmp_path, capsys):
    orig = tmp_path / "orig.mcap"
    cfg = trial_cfg(duration_s=3.5, settle_s=0.5, bench={"camera": {"backend": "ideal"}}, log={"frames": "none"},
                    faults=[{"kind": "can_loss", "at": 0.5, "link": "drive"}])
    run_trial(prepare(cfg), orig)
    assert main(["resim", str(orig), "-o", str(tmp_path / "again.mcap")]) == 3
    assert capsys.readouterr().out.splitlines()[-1].startswith("verdict: aborted: bench.drive_cut")


def test_resim_of_a_damaged_log_says_its_figures_are_from_what_it_holds(recorded, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recorded.read_bytes()[:60_000])
    assert main(["resim", str(cut), "-o", str(tmp_path / "new.mcap")]) == 0
    assert "warning: the original log: " in capsys.readouterr().out


def test_open_loop_replay_of_a_log_that_ends_before_settling_has_nothing_to_compare(recorded, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recorded.read_bytes()[:60_000])
    assert main(["resim", str(cut), "--open-loop"]) == 1
    assert "no tick after the settling time to compare" in capsys.readouterr().err
