"""Behaviour is pinned: the payloads of a fixed in-process trial and a small campaign's index.

The digests were recorded before the layered-house refactoring (9c1fe43) and must not change
unless a change of behaviour is meant (then say so in the commit and update them here).

Issue 10 (verdicts, fault injection) added fields and nothing else: the drive applied at the motor
in every bench/truth block (drive_x, drive_y), the verdict in the TRIAL_STOP event's JSON, and the
fault and verdict columns of the index. The LEGACY digests are the ones recorded before: with those
fields taken out again, the same trial and campaign still give them, byte for byte.
"""

from __future__ import annotations

import hashlib
import json

from rig.campaigns.campaign import build_campaign, run_campaign
from rig.core import messages as m
from rig.runners.trial import prepare, run_trial
from tests.conftest import trial_cfg

TRIAL_DIGEST = "6d6bdcd3613c6fd8621dcbd9baccc20cb5698aa908f75ccf5178c23a6f7c3973"
INDEX_DIGEST = "2cff3052f683d3c85a72768f51a6439bef5a21a82d75a6f95d5fb0fbd9bc6cc2"
LEGACY_TRIAL_DIGEST = "26772d4567cbf90a666952dd10faf180abdcddcd16a98101f798d20c6d317e63"
LEGACY_INDEX_DIGEST = "39b00e23ea2012ebd9aac1d80157f01acb9c8edd3e2055877569d993d266ec97"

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


def without_issue10_fields(topic: str, data: bytes) -> bytes:
    """A payload as it was before issue 10 added its fields."""
    if topic == "bench/truth":
        block = m.decode(m.BenchTruthBlock, data)
        del block.drive_x[:]
        del block.drive_y[:]
        return block.SerializeToString()
    if topic == "trial/events":
        ev = m.decode(m.TrialEvent, data)
        if ev.kind == m.EventKind.TRIAL_STOP:
            d = json.loads(ev.json)
            ev.json = json.dumps({k: d[k] for k in ("controller", "seed")})
            return ev.SerializeToString()
    return data


def trial_digests(**over) -> tuple[str, str]:
    """(digest, legacy digest) of the fixed trial's payloads."""
    cfg = trial_cfg(duration_s=1.5, settle_s=0.5, seed=7,
                    bench={"gyro_noise": 1e-4, "frame_jitter_s": 0.001, "gyro_lsb": 1e-6},
                    # (full_frame_s = 0: crops only, as every crop was logged when the digest was recorded)
                    log={"frame_crop": 32, "full_frame_s": 0}, **over)
    h, legacy = hashlib.sha256(), hashlib.sha256()
    for topic, t_ns, data in run_trial(prepare(cfg), keep_payloads=True).payloads:
        for digest, payload in ((h, data), (legacy, without_issue10_fields(topic, data))):
            digest.update(topic.encode())
            digest.update(t_ns.to_bytes(8, "little", signed=True))
            digest.update(payload)
    return h.hexdigest(), legacy.hexdigest()


def index_digests(tmp_path) -> tuple[str, str]:
    import tomllib

    c = build_campaign(tomllib.loads(CAMPAIGN), "digest", CAMPAIGN)
    run_campaign(c, tmp_path, workers=1)
    rows = json.loads((tmp_path / "index.json").read_text())["trials"]
    for r in rows:
        r.pop("wall_s", None)
        r.pop("reason", None)
    now = hashlib.sha256(json.dumps(rows, sort_keys=True).encode()).hexdigest()
    for r in rows:
        for k in ("fault", "verdict", "verdict_reason", "fault_effects"):
            r.pop(k)
        for k in ("aborted", "recovery_s", "fault_peak_urad", "mirror_peak_mrad"):
            r["results"].pop(k)
    return now, hashlib.sha256(json.dumps(rows, sort_keys=True).encode()).hexdigest()


def test_a_fixed_in_process_trial_logs_the_recorded_payload_digest():
    assert trial_digests() == (TRIAL_DIGEST, LEGACY_TRIAL_DIGEST)


def test_a_fixed_campaign_writes_the_recorded_index_digest(tmp_path):
    assert index_digests(tmp_path) == (INDEX_DIGEST, LEGACY_INDEX_DIGEST)
