"""The manoeuvring target (Figs. 11-12) and the sensor noise floor."""

from __future__ import annotations

import pytest

from rig.runners.trial import prepare, run_trial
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


def test_measured_boresight_error_has_the_centroid_noise_floor_and_gives_the_true_etf(tmp_path):
    import numpy as np

    from rig.logs.mcap import read_messages
    from rig.signals.metrics import db, dft_bin, whole_period_window

    cfg = trial_cfg(controller={"kind": "dccc"}, duration_s=6.0, settle_s=2.0, log={"frames": "none"},
                    waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "0.5", "axes": "x"}})
    res = run_trial(prepare(cfg), tmp_path / "n.mcap")
    b = read_messages(tmp_path / "n.mcap").messages["camera/boresight"]
    t = np.array([m.header.stamp_ns for m in b]) * 1e-9
    ex = np.array([m.ex for m in b])
    tr = res.truth
    r = np.interp(t, tr.t, tr["target_x"])
    e_true = np.interp(t, tr.t, tr["target_x"] - tr["mirror_x"])
    sel = whole_period_window(t, 2.0, 0.5)
    floor = np.sqrt(np.mean((ex - e_true)[sel] ** 2))
    assert 0.1e-6 < floor < 0.4e-6  # ~0.01 px of 20 urad/px at read noise sigma 2 DN
    measured = db(dft_bin(t[sel], ex[sel], 0.5) / dft_bin(t[sel], r[sel], 0.5))
    true = db(dft_bin(t[sel], e_true[sel], 0.5) / dft_bin(t[sel], r[sel], 0.5))
    assert measured == pytest.approx(true, abs=0.5)
