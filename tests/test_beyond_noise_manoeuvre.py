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


# Measured (issue 15 stays open on it): on the paper's manoeuvre the blend's x RMS is 0.2226 urad
# against DCCC's 0.2056: it does not yet beat DCCC there.
@pytest.mark.parametrize("profile", [
    pytest.param({}, id="paper", marks=pytest.mark.xfail(strict=True, reason="blend 0.2226 vs DCCC 0.2056 urad RMS")),
    pytest.param(AGILE, id="agile")])
def test_blend_tracks_both_manoeuvres_better_than_dccc(profile):
    def rms_x(kind: str) -> float:
        cfg = trial_cfg(controller={"kind": kind}, duration_s=16.0, settle_s=0.0, log={"frames": "none"},
                        bench={"camera": {"backend": "ideal"}},
                        waveform={"name": "manoeuvre", "params": {"amplitude": "1mrad", "axes": "x", **profile}})
        return run_trial(prepare(cfg)).metrics.axes["x"].rms

    assert rms_x("blend") < rms_x("dccc")
