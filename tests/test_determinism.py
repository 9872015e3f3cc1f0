"""Same seed and config -> byte-identical logged payloads; another seed -> other noise."""

from __future__ import annotations

from rig.runners.trial import prepare, run_trial
from tests.conftest import trial_cfg


def payloads(seed):
    cfg = trial_cfg(duration_s=1.0, settle_s=0.5, seed=seed,
                    bench={"gyro_noise": 1e-4, "frame_jitter_s": 0.001})
    return run_trial(prepare(cfg), keep_payloads=True).payloads


def test_two_runs_with_the_same_seed_log_identical_payloads():
    a, b = payloads(3), payloads(3)
    assert len(a) > 100 and a == b


def test_a_different_seed_changes_the_noisy_payloads():
    a, b = payloads(3), payloads(4)
    assert a != b
