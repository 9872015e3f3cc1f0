"""The simulated ETF of every controller matches the exact ETF of the sampled-data loop.

Each trial drives x and y at two different frequencies, so one trial measures two points.
The bench is noise-free with the ideal camera, so the measured error is the loop's, not the sensor's.
"""

from __future__ import annotations

import pytest

from rig.control.sampled import lifted_loop
from rig.core.config import PAPER_CONTROLLERS
from rig.runners.trial import prepare, run_trial
from rig.signals.metrics import db, etf
from tests.conftest import trial_cfg

PAIRS = [(0.1, 0.2, 11.0), (0.5, 1.0, 3.0), (2.0, 5.0, 2.0)]
SETTLE = 1.0

# An independent reference's ETF (dB) for the documented defaults (matched delay, C_p = 100, k = 1/T = 50).
REFERENCE = {
    "dccc": {0.1: -75, 0.5: -41, 1.0: -23, 2.0: -6},
    "sp": {0.1: -34, 0.5: -20, 1.0: -14, 2.0: -8},
}


def sine_pair_cfg(kind: str, fx: float, fy: float, duration: float, **extra):
    return trial_cfg(controller={"kind": kind, **extra.pop("controller", {})},
                     bench={"camera": {"backend": "ideal"}, **extra.pop("bench", {})},
                     duration_s=duration, settle_s=SETTLE,
                     waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": str(fx), "y_freq": str(fy)}},
                     **extra)


def measured_etf_db(res, axis: str, f: float) -> float:
    tr = res.truth
    r = tr[f"target_{axis}"]
    return db(etf(tr.t, r, r - tr[f"mirror_{axis}"], f, SETTLE))


_cache: dict = {}


def simulated(kind: str, fx: float, fy: float, duration: float) -> tuple[float, float]:
    key = (kind, fx, fy)
    if key not in _cache:
        res = run_trial(prepare(sine_pair_cfg(kind, fx, fy, duration)))
        _cache[key] = (measured_etf_db(res, "x", fx), measured_etf_db(res, "y", fy))
    return _cache[key]


@pytest.mark.parametrize("kind", PAPER_CONTROLLERS)   # the blend: tests/test_beyond_etf.py
@pytest.mark.parametrize("fx,fy,duration", PAIRS)
def test_simulated_etf_matches_analytic_within_half_db(kind, fx, fy, duration):
    sim = simulated(kind, fx, fy, duration)
    analytic = lifted_loop(sine_pair_cfg(kind, fx, fy, duration)).etf_db([fx, fy])
    assert sim[0] == pytest.approx(analytic[0], abs=0.5)
    assert sim[1] == pytest.approx(analytic[1], abs=0.5)


@pytest.mark.parametrize("kind", ["dccc", "sp"])
def test_defaults_reproduce_the_reference_etf_within_one_db(kind):
    measured = {}
    for fx, fy, duration in PAIRS:
        measured[fx], measured[fy] = simulated(kind, fx, fy, duration)
    for f, ref in REFERENCE[kind].items():
        assert measured[f] == pytest.approx(ref, abs=1.0), f"{kind} at {f} Hz"


def test_dccc_beats_sp_below_the_crossing_and_loses_above_it():
    from rig.control.sampled import crossing_frequency

    f = crossing_frequency(sine_pair_cfg("dccc", 1, 1, 2), sine_pair_cfg("sp", 1, 1, 2))
    assert f is not None and 1.5 < f < 2.0
    assert simulated("dccc", 2.0, 5.0, 2.0)[1] > simulated("sp", 2.0, 5.0, 2.0)[1]


def test_stamp_mode_matches_the_analytic_loop_and_ignores_a_wrong_tau_m():
    from rig.control.sampled import lifted_loop

    cfg = sine_pair_cfg("dccc", 0.5, 1.0, 3.0, controller={"delay_source": "stamp", "tau_m_s": 0.01,
                                                           "delay_uncertainty": 1.0})
    sim = simulated_cfg(cfg, 0.5, 1.0)
    analytic = lifted_loop(cfg).etf_db([0.5, 1.0])
    matched = lifted_loop(sine_pair_cfg("dccc", 0.5, 1.0, 3.0)).etf_db([0.5, 1.0])
    assert sim == pytest.approx(tuple(analytic), abs=0.5)
    assert tuple(analytic) == pytest.approx(tuple(matched), abs=0.01)


def test_stamp_mode_tolerates_frame_delay_jitter_better_than_the_fixed_model_delay():
    def rms(source):
        cfg = sine_pair_cfg("dccc", 0.5, 0.5, 6.0, controller={"delay_source": source},
                            bench={"frame_jitter_s": 0.030})
        return run_trial(prepare(cfg)).metrics.axes["x"].rms

    # 30 ms of delivery jitter: the stamped exposure time keeps the error at its jitter-free level.
    assert rms("stamp") < 0.85 * rms("model")
    assert rms("stamp") < 1.05 * rms_without_jitter()


def rms_without_jitter():
    return run_trial(prepare(sine_pair_cfg("dccc", 0.5, 0.5, 6.0))).metrics.axes["x"].rms


def simulated_cfg(cfg, fx, fy):
    res = run_trial(prepare(cfg))
    return measured_etf_db(res, "x", fx), measured_etf_db(res, "y", fy)
