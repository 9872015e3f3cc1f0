"""Behaviour is pinned: the payloads of a fixed in-process trial and a small campaign's index.

The digests were recorded before the layered-house refactoring (9c1fe43) and must not change
unless a change of behaviour is meant (then say so in the commit and update them here).
"""

from __future__ import annotations

import hashlib
import json

from rig.campaigns.campaign import build_campaign, run_campaign
from rig.runners.trial import prepare, run_trial
from tests.conftest import trial_cfg

TRIAL_DIGEST = "26772d4567cbf90a666952dd10faf180abdcddcd16a98101f798d20c6d317e63"
INDEX_DIGEST = "39b00e23ea2012ebd9aac1d80157f01acb9c8edd3e2055877569d993d266ec97"

CAMPAIGN = """
[campaign]
name = "digest"

[base]
settle_s = 0.5
log.frames = "none"

[[group]]
name = "g"
controllers = ["sp", "dccc", "dual"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, y_freq = 2, y_phase = 0, duration_s = 1.5}]
config = {bench = {gyro_noise = 1e-5, frame_jitter_s = 0.0005, camera = {backend = "ideal"}}}

[[criteria]]
metric = "dropped"
max = 0
"""


def trial_digest(**over) -> str:
    cfg = trial_cfg(duration_s=1.5, settle_s=0.5, seed=7,
                    bench={"gyro_noise": 1e-4, "frame_jitter_s": 0.001, "gyro_lsb": 1e-6},
                    log={"frame_crop": 32}, **over)
    h = hashlib.sha256()
    for topic, t_ns, data in run_trial(prepare(cfg), keep_payloads=True).payloads:
        h.update(topic.encode())
        h.update(t_ns.to_bytes(8, "little", signed=True))
        h.update(data)
    return h.hexdigest()


def index_digest(tmp_path) -> str:
    import tomllib

    c = build_campaign(tomllib.loads(CAMPAIGN), "digest", CAMPAIGN)
    run_campaign(c, tmp_path, workers=1)
    rows = json.loads((tmp_path / "index.json").read_text())["trials"]
    for r in rows:
        r.pop("wall_s", None)
        r.pop("reason", None)
    return hashlib.sha256(json.dumps(rows, sort_keys=True).encode()).hexdigest()


def test_a_fixed_in_process_trial_logs_the_recorded_payload_digest():
    assert trial_digest() == TRIAL_DIGEST


def test_a_fixed_campaign_writes_the_recorded_index_digest(tmp_path):
    assert index_digest(tmp_path) == INDEX_DIGEST
