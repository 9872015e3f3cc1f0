"""The blend on an undriven axis with the synthetic camera, and on two manoeuvring targets."""

from __future__ import annotations

import numpy as np
import pytest

from rig.runners.trial import prepare, run_trial
from rig.signals.waveforms import make_waveform
from tests.conftest import trial_cfg

# The blend controller's studies: long trials of a slow controller (skipped unless --slow).
pytestmark = pytest.mark.slow

AGILE = {"duration": 16, "turn": 0.5, "legs": "0.6,-0.9,1.0,-0.5,0.8,-1.0,0.4,-0.7,0.9,-0.8,0.5,-0.6,1.0,-0.9,0.7,"
                                                "-0.4,0.8,-1.0,0.6,-0.7,0.9,-0.5,0.7,-0.8,1.0,-0.6,0.5,-0.9,0.8,-0.7"}


def test_noise_driven_error_on_an_undriven_axis_is_at_most_twice_dcccs():
    def rms_y(kind: str) -> float:
        cfg = trial_cfg(controller={"kind": kind}, duration_s=8.0, settle_s=2.0, log={"frames": "none"},
                        waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "0.5", "axes": "x"}})
        return run_trial(prepare(cfg)).metrics.axes["y"].rms

    dccc, blend = rms_y("dccc"), rms_y("blend")
    assert 0.1e-6 < dccc < 1e-6          # the synthetic camera's centroid noise, through the loop
    assert blend <= 2.0 * dccc


def _spectra(params: dict):
    wf = make_waveform("manoeuvre", amplitude="1mrad", axes="x", **params)
    t = np.arange(0.0, 20.0, 1e-3)
    v = wf.x.velocity(t)
    a = np.gradient(v, t)
    f = np.fft.rfftfreq(t.size, 1e-3)
    return f, np.abs(np.fft.rfft(v)) ** 2, np.abs(np.fft.rfft(a)) ** 2


def test_the_agile_manoeuvre_has_its_acceleration_content_near_1_hz():
    f, V, A = _spectra(AGILE)
    assert 0.8 < f[np.argmax(A[1:]) + 1] < 1.2
    assert A[(f >= 0.5) & (f < 2.0)].sum() / A.sum() > 0.95
    assert V[f < 0.5].sum() / V.sum() < 0.1
    f, V, A = _spectra({})                # the paper's profile: 98 % of its velocity energy below 0.5 Hz
    assert V[f < 0.5].sum() / V.sum() > 0.95


def _rms_x(kind: str, profile: dict) -> float:
    cfg = trial_cfg(controller={"kind": kind}, duration_s=16.0, settle_s=0.0, log={"frames": "none"},
                    bench={"camera": {"backend": "ideal"}},
                    waveform={"name": "manoeuvre", "params": {"amplitude": "1mrad", "axes": "x", **profile}})
    return run_trial(prepare(cfg)).metrics.axes["x"].rms


def test_blend_tracks_the_agile_manoeuvre_better_than_dccc():
    assert _rms_x("blend", AGILE) < _rms_x("dccc", AGILE)


def test_on_the_papers_manoeuvre_the_blend_stays_within_10_percent_of_dccc_both_far_below_sp():
    # The paper's profile is slow (98 % of its velocity energy below 0.5 Hz): DCCC's prediction is
    # near the ideal predictor there and the blend, fitting its weights to the same frames, comes
    # close to it without passing it. Measured with this noise-free camera: blend 0.2226, DCCC
    # 0.2056, SP 8.9 urad rms; with the synthetic camera both sit on its centroid-noise floor
    # (0.319 and 0.322 urad, docs/beyond.md section 6).
    blend, dccc, sp = (_rms_x(kind, {}) for kind in ("blend", "dccc", "sp"))
    assert blend <= 1.1 * dccc and max(blend, dccc) < sp / 20
