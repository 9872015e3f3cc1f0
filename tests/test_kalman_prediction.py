"""Trajectory prediction Q against Fig. 8: good below 1 Hz, partial (with amplitude distortion) at 2 Hz.

Measured in closed loop from the log, as a user would: the controller's telemetry (r and the
prediction r-hat) against the bench's true target.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rig.control.sampled import lifted_loop
from rig.logs.mcap import read_messages
from rig.runners.trial import prepare, run_trial
from rig.signals.metrics import concat_blocks, dft_bin, whole_period_window
from tests.conftest import trial_cfg


def prediction_vs_truth(tmp_path, f, **controller):
    cfg = trial_cfg(controller={"kind": "dccc", **controller}, bench={"camera": {"backend": "ideal"}},
                    duration_s=max(6.0, 2 + 4 / f), log={"frames": "none"},
                    waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": str(f), "axes": "x"}})
    out = tmp_path / f"kf{f}.mcap"
    run_trial(prepare(cfg), out)
    log = read_messages(out)
    tel = concat_blocks(log.messages["controller/telemetry"])
    truth = concat_blocks(log.messages["bench/truth"])
    R = np.interp(tel.t, truth.t, truth["target_x"])
    sel = whole_period_window(tel.t, 2.0, f)
    ref = dft_bin(tel.t[sel], R[sel], f)
    past = dft_bin(tel.t[sel], tel["r_x"][sel], f) / ref
    pred = dft_bin(tel.t[sel], tel["rhat_x"][sel], f) / ref
    return past, pred


@pytest.mark.parametrize("f", [0.2, 0.5, 1.0])
def test_prediction_compensates_the_delay_below_one_hz(tmp_path, f):
    past, pred = prediction_vs_truth(tmp_path, f)
    # r is the target delayed by tau = 20 ms: a phase lag of 360 f tau degrees.
    assert math.degrees(np.angle(past)) == pytest.approx(-360 * f * 0.020, abs=0.5)
    assert abs(pred - 1) < 0.3 * abs(past - 1)
    assert abs(abs(pred) - 1) < 0.03


def test_prediction_is_partial_with_amplitude_distortion_at_two_hz(tmp_path):
    past, pred = prediction_vs_truth(tmp_path, 2.0)
    assert abs(math.degrees(np.angle(pred))) < abs(math.degrees(np.angle(past)))
    assert abs(pred) > 1.1  # the "slight distortion of the amplitude" of Fig. 8


def test_holding_the_prediction_for_a_frame_costs_about_30_db_at_0_1_hz():
    tick = lifted_loop(trial_cfg(controller={"kind": "dccc"})).etf_db([0.1])[0]
    frame = lifted_loop(trial_cfg(controller={"kind": "dccc", "kalman": {"propagate": "frame"}})).etf_db([0.1])[0]
    assert frame - tick == pytest.approx(30.0, abs=5.0)


def test_printed_kalman_noise_values_give_a_predictor_worse_than_sp_at_0_1_hz():
    printed = trial_cfg(controller={"kind": "dccc", "kalman": {"meas_std": 0.1, "jerk_std": 1.0}})  # I=1, J=0.01
    sp = trial_cfg(controller={"kind": "sp"})
    assert lifted_loop(printed).etf_db([0.1])[0] > lifted_loop(sp).etf_db([0.1])[0]
