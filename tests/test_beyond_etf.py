"""The blend controller's ETF: simulated trials against its exact sampled-data analysis, and SP.

As tests/test_etf_sim_vs_analytic.py does for the paper's five: each trial drives x and y at two
frequencies (ideal camera, noise-free bench) and is logged to MCAP; the measured ETF and the
weights the controller settled at are read back from the log (``rig analyze``'s path).
"""

from __future__ import annotations

import numpy as np
import pytest

from rig.analysis.analyze import analyze_path
from rig.control.sampled import analytic_loop, lifted_loop
from rig.runners.trial import prepare, run_trial
from tests.conftest import trial_cfg

# The blend controller's studies: long trials of a slow controller (skipped unless --slow).
pytestmark = pytest.mark.slow

# (x, y, duration): 2 s to settle, then whole periods of both axes
PAIRS = [(0.1, 0.2, 12.0), (0.5, 1.0, 6.0), (2.0, 3.0, 4.0), (4.0, 5.0, 4.0), (6.0, 7.0, 4.0), (8.0, 10.0, 4.0)]
SETTLE = 2.0


def pair_cfg(fx: float, fy: float, duration: float, settle: float = SETTLE, **controller):
    return trial_cfg(controller={"kind": "blend", **controller}, bench={"camera": {"backend": "ideal"}},
                     duration_s=duration, settle_s=settle, log={"frames": "none"},
                     waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": str(fx), "y_freq": str(fy),
                                                          "y_phase": "0"}})


_cache: dict = {}


def measured(tmp_path_factory, fx: float, fy: float, duration: float, settle: float = SETTLE, **controller):
    """{axis: (freq, ETF dB, settled weights)} of one logged trial, analysed from its MCAP."""
    key = (fx, fy, duration, settle, tuple(sorted((k, str(v)) for k, v in controller.items())))
    if key not in _cache:
        path = tmp_path_factory.mktemp("blend") / "trial.mcap"
        run_trial(prepare(pair_cfg(fx, fy, duration, settle, **controller)), path)
        a = analyze_path(path)
        _cache[key] = {ax: (p.freq_hz, p.db, a.adaptation.weights[ax]) for ax in ("x", "y")
                       for p in a.axes[ax].points}
    return _cache[key]


SP = lifted_loop(trial_cfg(controller={"kind": "sp"}))


@pytest.mark.parametrize("fx,fy,duration", PAIRS)
def test_blend_is_never_worse_than_sp_measured_from_sine_trials(tmp_path_factory, fx, fy, duration):
    m = measured(tmp_path_factory, fx, fy, duration)
    for ax, (f, etf_db, _) in m.items():
        assert etf_db <= SP.etf_db([f])[0], f"{f} Hz: blend {etf_db:.2f} dB, SP {SP.etf_db([f])[0]:.2f} dB"


def test_blend_is_at_least_35_db_better_than_sp_at_0_1_hz(tmp_path_factory):
    f, etf_db, _ = measured(tmp_path_factory, *PAIRS[0])["x"]
    assert f == 0.1 and etf_db <= SP.etf_db([0.1])[0] - 35.0


@pytest.mark.parametrize("fx,fy,duration", PAIRS[1:])
def test_measured_etf_matches_the_analysed_adapted_loop_within_1_db(tmp_path_factory, fx, fy, duration):
    # The analysis: the ETF at the weighting that minimises it (what the online fit settles at).
    adapted = analytic_loop(pair_cfg(fx, fy, duration))
    for ax, (f, etf_db, _) in measured(tmp_path_factory, fx, fy, duration).items():
        expect = adapted.etf_db([f])[0]
        if expect < -40.0:
            continue        # a null of |E/R| over the weights: the fit's precision, not the loop, sets the depth
        assert etf_db == pytest.approx(expect, abs=1.0), f"{f} Hz"


# The weights move for the first seconds of a trial, longest at the lowest frequencies (the fit
# sees one frame average per frame of a slow signal): there the measurement starts once they have
# settled, still over whole periods. Measured: at 0.5 Hz the ETF over 2-6 s is 1.1 dB off the LTI
# loop at the final weights, over 6-10 s 0.3 dB (the weights differ in the third digit); at
# 0.2 Hz over 2-12 s 14 dB (-68.4 against -82.7), over 12-22 s 0.4 dB.
SETTLED = {(0.1, 0.2, 12.0): (22.0, 12.0), (0.5, 1.0, 6.0): (10.0, 6.0)}
DEEP_DB = -80.0   # below this |E/R| is < 1e-4: compared as a ratio to 1e-5 (0.01 urad a mrad), not in dB


@pytest.mark.parametrize("fx,fy,duration", PAIRS)
def test_an_adapted_trial_is_the_lti_loop_at_the_weights_it_settled_at(tmp_path_factory, fx, fy, duration):
    duration, settle = SETTLED.get((fx, fy, duration), (duration, SETTLE))
    cfg = pair_cfg(fx, fy, duration, settle)
    for ax, (f, etf_db, w) in measured(tmp_path_factory, fx, fy, duration, settle).items():
        lti_db = lifted_loop(cfg, w).etf_db([f])[0]
        if lti_db > DEEP_DB:
            assert etf_db == pytest.approx(lti_db, abs=0.5), f"{f} Hz at w = {w}"
        else:   # a null over the weights: the last digits of the fit set its depth in dB
            assert abs(10 ** (etf_db / 20) - 10 ** (lti_db / 20)) < 1e-5, f"{f} Hz: {etf_db:.1f} vs {lti_db:.1f} dB"


@pytest.mark.parametrize("weights,fx,fy,duration", [((0.5, 0.5), 0.5, 1.0, 6.0), ((1.0, 1.0), 2.0, 5.0, 4.0),
                                                    ((-0.5, -0.75), 0.2, 4.0, 7.0)])
def test_fixed_weights_simulation_matches_the_exact_analysis_within_half_db(tmp_path_factory, weights, fx, fy,
                                                                           duration):
    controller = {"blend": {"adapt": False, "weights": list(weights)}}
    m = measured(tmp_path_factory, fx, fy, duration, **controller)
    loop = lifted_loop(pair_cfg(fx, fy, duration, **controller))
    for ax, (f, etf_db, w) in m.items():
        assert w == pytest.approx(weights)
        assert etf_db == pytest.approx(loop.etf_db([f])[0], abs=0.5)


def test_blend_without_its_corrections_is_sp_at_the_core_gain():
    # An independent path through the analysis: the blend's loop closed at w = (0, 0) is the
    # paper's SP branch of lifted_loop with C_p = 70.
    f = [0.1, 1.0, 5.0, 12.0]
    blend = lifted_loop(trial_cfg(controller={"kind": "blend"}), (0.0, 0.0))
    sp70 = lifted_loop(trial_cfg(controller={"kind": "sp", "cp": 70.0}))
    assert np.allclose(blend.etf(f), sp70.etf(f), rtol=1e-9, atol=1e-12)
    # The blend's loop also holds its predictor's states, unobservable at w = 0 but stable: its
    # spectral radius is SP's or that of those modes, never more than either, and below 1.
    assert sp70.spectral_radius <= blend.spectral_radius + 1e-12 < 1.0
