"""Section V design rule, (22) warnings, the velocity loop, and robustness to delay mismatch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rig.control.gains import gains_of
from rig.control.models import design_velocity_loop
from rig.control.sampled import lifted_loop
from rig.runners.trial import prepare, run_trial
from tests.conftest import trial_cfg


def test_autotune_gives_the_papers_gains_for_50_percent_uncertainty():
    sp = trial_cfg(controller={"kind": "sp"})
    dccc = trial_cfg(controller={"kind": "dccc"})
    assert gains_of(sp.controller, sp.bench.frame_rate_hz).cp == pytest.approx(100.0)
    g = gains_of(dccc.controller, dccc.bench.frame_rate_hz)
    assert g.cp == pytest.approx(50.0) and 1.0 / g.ff_T_s == pytest.approx(50.0)
    assert not g.warnings


def test_gains_breaking_condition_22_are_warned_about():
    cfg = trial_cfg(controller={"kind": "dccc", "cp": 80.0, "ff_T_s": 0.02})
    warnings = gains_of(cfg.controller, cfg.bench.frame_rate_hz).warnings
    assert any("(22)" in w for w in warnings)


def test_velocity_loop_at_5khz_has_over_100hz_bandwidth_and_margins():
    d = design_velocity_loop(5000.0)
    assert d.stable and d.bandwidth_hz > 100.0
    assert d.phase_margin_deg > 40.0 and d.gain_margin_db > 10.0


def test_velocity_loop_is_redesigned_for_a_1khz_distributed_loop():
    d = design_velocity_loop(1000.0)
    assert d.stable and d.phase_margin_deg > 45.0 and d.gain_margin_db > 10.0
    assert d.crossover_hz < design_velocity_loop(5000.0).crossover_hz


def test_model_loop_at_the_frame_rate_rings_at_nyquist_with_the_papers_sp_gain():
    # With V = 1, C_p T = 100 * 0.02 = 2 puts the artificial loop's pole at z = 1 - C_p T = -1.
    # The real velocity loop's lag pulls it just inside (|z| ~ 0.96): a 25 Hz ringing that takes
    # seconds to die, with the ETF peaking far above 0 dB. At 1 kHz the same gain is well damped.
    # (a command every frame: the servo's command timeout must exceed two controller periods)
    at_frame_rate = lifted_loop(trial_cfg(controller={"kind": "sp", "rate_hz": 50.0},
                                          servo={"cmd_timeout_frames": 3.0}))
    at_1khz = lifted_loop(trial_cfg(controller={"kind": "sp", "rate_hz": 1000.0}))
    assert at_frame_rate.spectral_radius > 0.95
    assert at_frame_rate.etf_db([24.0])[0] > 15.0
    assert at_1khz.spectral_radius < 0.9 and at_1khz.etf_db([24.0])[0] < 6.0


def test_controller_rates_1khz_and_5khz_differ_by_at_most_0_2_db():
    f = [0.1, 0.5, 1, 2, 5]
    for kind in ("sp", "dccc"):
        a = lifted_loop(trial_cfg(controller={"kind": kind, "rate_hz": 1000.0})).etf_db(f)
        b = lifted_loop(trial_cfg(controller={"kind": kind, "rate_hz": 5000.0})).etf_db(f)
        assert np.max(np.abs(a - b)) <= 0.2


@pytest.mark.parametrize("tau_m", [0.010, 0.030])
def test_dccc_stays_stable_with_tau_m_off_by_50_percent(tau_m):
    # Gains stay those of the defaults (dtau = 10 ms): only the model delay is wrong.
    cfg = trial_cfg(controller={"kind": "dccc", "tau_m_s": tau_m, "delay_uncertainty": 0.010 / tau_m},
                    bench={"camera": {"backend": "ideal"}}, duration_s=6.0, settle_s=1.0,
                    waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "1"}})
    assert gains_of(cfg.controller, cfg.bench.frame_rate_hz).cp == pytest.approx(50.0)
    assert lifted_loop(cfg).stable
    res = run_trial(prepare(cfg))
    tr = res.truth
    e = tr["target_x"] - tr["mirror_x"]
    late, early = np.abs(e[tr.t > 5.0]).max(), np.abs(e[(tr.t > 1.0) & (tr.t < 2.0)]).max()
    assert math.isfinite(late) and late < 1.5 * early  # bounded, not growing


def test_trial_refuses_unstable_gains_before_running():
    from rig.core.config import ConfigError

    with pytest.raises(ConfigError, match="unstable gains"):
        prepare(trial_cfg(controller={"kind": "sp", "cp": 2500.0}))
