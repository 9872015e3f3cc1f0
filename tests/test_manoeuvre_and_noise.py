"""The manoeuvring target (Figs. 11-12) and the sensor noise floor."""

from __future__ import annotations

import pytest

from rig.trial import prepare, run_trial
from tests.conftest import trial_cfg


def manoeuvre_rms(kind):
    cfg = trial_cfg(controller={"kind": kind}, bench={"camera": {"backend": "ideal"}}, duration_s=16.0, settle_s=1.0,
                    waveform={"name": "manoeuvre", "params": {"amplitude": "1mrad", "axes": "x"}})
    return run_trial(prepare(cfg)).metrics.axes["x"].rms


def test_dccc_tracks_the_manoeuvring_target_about_four_times_better_than_sp():
    ratio = manoeuvre_rms("sp") / manoeuvre_rms("dccc")
    assert ratio > 3.0


def test_synthetic_frames_track_like_the_ideal_camera_above_the_noise_floor():
    def etf_db(backend):
        cfg = trial_cfg(controller={"kind": "dccc"}, bench={"camera": {"backend": backend}}, duration_s=3.0,
                        settle_s=1.0, waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "1"}})
        return run_trial(prepare(cfg)).metrics.axes["x"].etf_db

    assert etf_db("synthetic") == pytest.approx(etf_db("ideal"), abs=0.5)
