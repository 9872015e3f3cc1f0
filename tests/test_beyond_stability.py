"""The blend's auto-tune, its robustness to delay mismatch, refusals and ``rig design``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rig.cli.main import main
from rig.control.gains import gains_of
from rig.control.sampled import AdaptedBlendLoop, analytic_loop, blend_check, blend_design, blend_loop
from rig.core.config import ConfigError
from rig.runners.trial import prepare, run_trial
from tests.conftest import trial_cfg


def test_autotune_scales_the_core_gain_and_ws_corner_with_the_delay_uncertainty():
    cfg = trial_cfg(controller={"kind": "blend"})
    d = blend_design(cfg)
    assert gains_of(cfg.controller, cfg.bench.frame_rate_hz).cp == pytest.approx(70.0) == d.cp
    assert d.corner_hz == pytest.approx(0.283 / 0.010 / (2 * math.pi))
    wide = blend_design(trial_cfg(controller={"kind": "blend", "delay_uncertainty": 1.0}))
    assert wide.cp == pytest.approx(35.0) and wide.corner_hz == pytest.approx(d.corner_hz / 2)


@pytest.mark.parametrize("tau_m", [0.010, 0.030])
def test_every_weighting_stays_stable_with_the_model_delay_off_by_50_percent(tau_m):
    # The paper's mismatch study: the gains of dtau = 10 ms, the model delay 10 or 30 ms, tau = 20 ms.
    cfg = trial_cfg(controller={"kind": "blend", "tau_m_s": tau_m, "delay_uncertainty": 0.010 / tau_m})
    assert gains_of(cfg.controller, cfg.bench.frame_rate_hz).cp == pytest.approx(70.0)
    loop = analytic_loop(cfg)
    assert isinstance(loop, AdaptedBlendLoop) and loop.stable


@pytest.mark.parametrize("tau", [0.010, 0.030])
def test_every_weighting_stays_stable_with_the_true_delay_anywhere_in_tau_m_plus_minus_dtau(tau):
    cfg = trial_cfg(controller={"kind": "blend"}, bench={"frame_delay_s": tau})
    assert analytic_loop(cfg).stable


def test_the_schedules_check_of_the_default_gain_set_passes():
    cfg = trial_cfg(controller={"kind": "blend"})
    assert blend_check(cfg, 0.020, blend_design(cfg), 0.001, 0.010) < 0.995


@pytest.mark.parametrize("tau_m", [0.010, 0.030])
def test_a_mismatched_blend_trial_stays_bounded(tau_m):
    cfg = trial_cfg(controller={"kind": "blend", "tau_m_s": tau_m, "delay_uncertainty": 0.010 / tau_m},
                    bench={"camera": {"backend": "ideal"}}, duration_s=6.0, settle_s=1.0, log={"frames": "none"},
                    waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "1"}})
    tr = run_trial(prepare(cfg)).truth
    e = tr["target_x"] - tr["mirror_x"]
    late, early = np.abs(e[tr.t > 5.0]).max(), np.abs(e[(tr.t > 1.0) & (tr.t < 2.0)]).max()
    assert math.isfinite(late) and late < 1.5 * early


def test_trial_refuses_a_blend_whose_box_holds_an_unstable_weighting():
    with pytest.raises(ConfigError, match="unstable gains"):
        prepare(trial_cfg(controller={"kind": "blend", "blend": {"cp": 2500.0}}))


def test_blend_config_mistakes_are_one_line_errors(capsys):
    assert main(["design", "--controller", "blend", "--set", "controller.blend.w1=[1.0, 0.5]"]) == 2
    assert main(["design", "--controller", "blend", "--set", "controller.blend.weights=[2.0, 1.0]"]) == 2
    assert main(["design", "--controller", "blend", "--freqs-out", "0.1,fast"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("rig: error: ") for line in err)


def test_rig_design_prints_the_blends_robustness_and_settled_weights(capsys):
    assert main(["design", "--controller", "blend", "--freqs-out", "0.5,5"]) == 0
    out = capsys.readouterr().out
    assert "core C_p = 70" in out and "over every weighting of the box (stable)" in out
    assert "true delay tau -+ dtau (10 / 30 ms)" in out and "settled weights" in out
    rows = [line.split() for line in out.splitlines() if line.strip().startswith(("0.5 ", "5 "))]
    assert len(rows) == 2 and float(rows[0][1]) < -45.0


def test_rig_design_still_works_for_the_papers_controllers(capsys):
    # (--freqs-out used to collide with the multisine's --freqs: rig design failed for every kind)
    assert main(["design", "--controller", "dccc", "--freqs-out", "0.1,1"]) == 0
    out = capsys.readouterr().out
    vals = [float(line.split()[1]) for line in out.splitlines() if line.strip().startswith(("0.1 ", "1 "))]
    assert vals == pytest.approx([-75.16, -23.55], abs=0.01)


def test_the_adapted_loop_is_the_best_weighting_of_the_box():
    cfg = trial_cfg(controller={"kind": "blend"})
    loop = blend_loop(cfg)
    adapted = AdaptedBlendLoop(loop, blend_design(cfg))
    grid = [(a, b) for a in np.linspace(-0.5, 1.0, 7) for b in np.linspace(-0.75, 1.1, 7)]
    for f in (1.0, 3.0, 7.0):
        best_on_grid = min(abs(loop.closed(w).etf([f])[0]) for w in grid)
        w, s = adapted.optimum(f)
        assert abs(s) <= best_on_grid * (1 + 1e-9)
        assert -0.5 <= w[0] <= 1.0 and -0.75 <= w[1] <= 1.1
