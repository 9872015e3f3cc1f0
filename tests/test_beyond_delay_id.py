"""A step of the bench's frame delay mid-trial, and the blend identifying its delay online."""

from __future__ import annotations

import numpy as np
import pytest

from rig.analysis.analyze import analyze_path
from rig.cli.main import main
from rig.control.sampled import blend_schedule
from rig.core import messages as m
from rig.core.config import ConfigError
from rig.core.topics import BORESIGHT
from rig.logs.mcap import read_messages
from rig.runners.trial import prepare, run_trial
from tests.conftest import trial_cfg

# The blend controller's studies: long trials of a slow controller (skipped unless --slow).
pytestmark = pytest.mark.slow

STEP_S = 4.0


def step_cfg(kind: str, duration: float = 12.0, settle: float = 7.0, **controller):
    return trial_cfg(controller={"kind": kind, **controller},
                     bench={"camera": {"backend": "ideal"}, "frame_delay_steps": [[STEP_S, 0.028]]},
                     duration_s=duration, settle_s=settle, log={"frames": "none"},
                     waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "1", "y_freq": "0.5",
                                                          "y_phase": "0"}})


def test_the_bench_delivers_frames_exposed_after_a_step_with_the_new_delay(tmp_path):
    path = tmp_path / "step.mcap"
    run_trial(prepare(step_cfg("sp", duration=6.0, settle=1.0)), path)
    frames = read_messages(path).messages[BORESIGHT.name]
    delay = {b.header.stamp_ns: b.available_ns - b.header.stamp_ns for b in frames}
    assert {d for s, d in delay.items() if s < STEP_S * 1e9} == {20_000_000}
    assert {d for s, d in delay.items() if s >= STEP_S * 1e9} == {28_000_000}


@pytest.mark.parametrize("steps,match", [([[2.0, 0.03], [1.0, 0.02]], "increasing"), ([[1.0, 2.0]], "0..1 s"),
                                         ([[1.0]], "list of 2")])
def test_bad_delay_steps_are_refused_naming_the_key(steps, match):
    with pytest.raises(ConfigError, match=match):
        trial_cfg(bench={"frame_delay_steps": steps})


def test_delay_identification_is_for_the_blend_only(capsys):
    with pytest.raises(ConfigError, match="needs kind = 'blend'"):
        trial_cfg(controller={"kind": "dccc", "delay_id": {"source": "stamp"}})
    assert main(["trial", "--controller", "blend", "--no-log", "--set", "controller.delay_id.source=guess"]) == 2
    assert capsys.readouterr().err.startswith("rig: error: ")


_runs: dict = {}


def analysed(tmp_path_factory, kind: str, **controller):
    key = (kind, str(controller))
    if key not in _runs:
        path = tmp_path_factory.mktemp("step") / f"{kind}.mcap"
        res = run_trial(prepare(step_cfg(kind, **controller)), path)
        _runs[key] = (analyze_path(path), res.faults)
    return _runs[key]


def test_the_estimate_is_within_1_ms_of_the_true_delay_within_2_s_of_a_step(tmp_path_factory):
    a, _ = analysed(tmp_path_factory, "blend", delay_id={"source": "stamp"})
    (step,) = a.adaptation.steps
    assert step.t_s == pytest.approx(STEP_S + 0.028, abs=0.02)          # the first frame with the new delay
    assert (step.from_s, step.to_s) == pytest.approx((0.020, 0.028))
    assert step.estimate_settle_s is not None and step.estimate_settle_s <= 2.0
    assert step.model_settle_s is not None and step.model_settle_s <= 2.0
    assert a.adaptation.delay_error <= 0.001
    assert a.adaptation.tau_m[-1] == pytest.approx(0.028, abs=1e-6)


def test_the_model_delay_moves_at_its_bounded_rate(tmp_path_factory):
    a, _ = analysed(tmp_path_factory, "blend", delay_id={"source": "stamp"})
    ad = a.adaptation
    rate = np.abs(np.diff(ad.tau_m)) / np.diff(ad.t)
    assert rate.max() <= 0.005 * 1.001


def test_tracking_after_the_step_beats_fixed_tau_m_dccc(tmp_path_factory):
    ident, faults = analysed(tmp_path_factory, "blend", delay_id={"source": "stamp"})
    dccc, _ = analysed(tmp_path_factory, "dccc")
    for ax in ("x", "y"):
        assert ident.axes[ax].rms < dccc.axes[ax].rms
    # every gain set it moved through passed its check (none had to be given up)
    assert not any("unstable" in k for k in faults)


def test_every_gain_set_of_the_schedule_on_the_way_was_checked_stable():
    cfg = step_cfg("blend", delay_id={"source": "stamp"})
    sched = blend_schedule(cfg, 0.010, 0.030)
    for tau in (0.020, 0.024, 0.028):
        e = sched.entry(sched.index(tau))
        assert e.gains is not None and e.radius < 0.995


def test_a_measured_delay_without_a_stable_gain_set_is_refused_before_the_trial():
    # gains re-tuned for a 1 ms residual uncertainty are far too high for this loop
    with pytest.raises(ConfigError, match="no stable gain set"):
        prepare(step_cfg("blend", delay_id={"source": "stamp", "uncertainty_s": 0.001}))


def test_adaptation_blocks_are_logged_once_a_frame():
    cfg = step_cfg("blend", duration=2.0, settle=1.0)
    outs = [o for _, topic, msg in _collect(cfg) if topic == "controller/adaptation" for o in [msg]]
    n = sum(len(b.w1_x) for b in outs)
    assert 95 <= n <= 100 and all(isinstance(b, m.AdaptationBlock) for b in outs)


def _collect(cfg):
    res = run_trial(prepare(cfg), keep_payloads=True)
    from rig.core.topics import BY_NAME

    return [(t, topic, BY_NAME[topic].cls.FromString(data)) for topic, t, data in res.payloads]
