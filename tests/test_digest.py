"""Behaviour is pinned: the payloads of a fixed in-process trial and a small campaign's index.

The digests were recorded before the layered-house refactoring (9c1fe43) and must not change
unless a change of behaviour is meant (then say so in the commit and update them here).

Issue 10 (verdicts, fault injection) added fields and nothing else: the drive applied at the motor
in every bench/truth block (drive_x, drive_y), the verdict in the TRIAL_STOP event's JSON, and the
fault and verdict columns of the index. The LEGACY digests are the ones recorded before: with those
fields taken out again, the same trial and campaign still give them, byte for byte.

The bytes depend on the machine in one way: OpenBLAS picks its kernels by CPU (or by
``OPENBLAS_CORETYPE``), and the kernels round the design's small matrix products (the plant's
``expm``, the Kalman filter's updates) differently in the last bit. So the digests are pinned per
kernel family, each run in a process of its own with ``OPENBLAS_CORETYPE`` set: SkylakeX (the
AVX-512 kernels, which the digests above were recorded with) and Haswell (AVX2 + FMA: every
x86-64 CPU of the last decade, recorded 2026-12-25 on an AMD EPYC whose environment sets
``OPENBLAS_CORETYPE=Haswell``). A family the CPU cannot run is skipped, saying so.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from rig.campaigns.campaign import build_campaign, run_campaign
from rig.core import messages as m
from rig.core.provenance import blas_kernels
from rig.runners.trial import prepare, run_trial
from tests.conftest import trial_cfg

TRIAL_DIGEST = "6d6bdcd3613c6fd8621dcbd9baccc20cb5698aa908f75ccf5178c23a6f7c3973"
INDEX_DIGEST = "2cff3052f683d3c85a72768f51a6439bef5a21a82d75a6f95d5fb0fbd9bc6cc2"
LEGACY_TRIAL_DIGEST = "26772d4567cbf90a666952dd10faf180abdcddcd16a98101f798d20c6d317e63"
LEGACY_INDEX_DIGEST = "39b00e23ea2012ebd9aac1d80157f01acb9c8edd3e2055877569d993d266ec97"

# OpenBLAS kernel family: (the CPU flags it needs, trial digests, index digests). The legacy digests
# were recorded with the SkylakeX kernels only (before issue 10): the Haswell family pins its own
# digests of the same payloads, with the same legacy rule applied.
KERNELS = {
    "SkylakeX": ({"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"},
                 (TRIAL_DIGEST, LEGACY_TRIAL_DIGEST), (INDEX_DIGEST, LEGACY_INDEX_DIGEST)),
    "Haswell": ({"avx2", "fma"},
                ("03d3043aae405c3b590309aa2e95d273a0b2d3016deac0bcd4b441e853e16536",
                 "5d08cd1617e2b1c1ee3877396598c01a3ba3ca3fb8bf0ac18a5c24391e15b5b4"),
                ("93f8ff6354e562c7085074ade02f514187d1d0e063d3a718026c5a454b2d3745",
                 "e7bc6b2d885f0d5b3a816e09f331e306237b2fc7483143f1b568487155504c5d")),
}

# The noise-free trial (span_trial_digest) by kernel family: its lifted products round by the kernels too.
SPAN_DIGESTS = {"SkylakeX": "896cecc1a6c4f2031f0f96ea71804e0755374710b4ee2f8de787e857c199eff4",
                "Haswell": "34394765bccbc4fbea0d4471e4f28e2e1392c07f3eeb31bcbf00c5c9274c23b5"}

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


def span_trial_digest() -> str:
    """The digest of a noise-free trial's payloads: the one the lifted spans run (a noisy gyro, as
    above, steps tick by tick: rig.nodes.loop_span). Pinned when the spans came (2026-12-25)."""
    cfg = trial_cfg(duration_s=1.5, settle_s=0.5, seed=7, log={"frame_crop": 32, "full_frame_s": 0})
    h = hashlib.sha256()
    for topic, t_ns, data in run_trial(prepare(cfg), keep_payloads=True).payloads:
        h.update(topic.encode())
        h.update(t_ns.to_bytes(8, "little", signed=True))
        h.update(data)
    return h.hexdigest()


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


def cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


@pytest.fixture(scope="module", params=sorted(KERNELS))
def digests_with(request):
    """(kernel family, {"trial": ..., "index": ...}) computed in a process with that family's kernels."""
    family = request.param
    missing = KERNELS[family][0] - cpu_flags()
    if missing:
        pytest.skip(f"this CPU cannot run OpenBLAS's {family} kernels (no {' '.join(sorted(missing))})")
    env = {**os.environ, "OPENBLAS_CORETYPE": family}
    run = subprocess.run([sys.executable, "-m", "tests.test_digest"], env=env, capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1], timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    got = json.loads(run.stdout.strip().splitlines()[-1])
    if not got["cores"]:
        pytest.skip("numpy and scipy are not on OpenBLAS here: the digests are pinned for OpenBLAS's kernels")
    cores = {c.partition(":")[2].lower() for c in got["cores"].split()}
    assert cores == {family.lower()}, f"OPENBLAS_CORETYPE={family} gave {got['cores']}"
    return family, got


def test_a_fixed_in_process_trial_logs_the_recorded_payload_digest(digests_with):
    family, got = digests_with
    assert tuple(got["trial"]) == KERNELS[family][1]


def test_a_fixed_noise_free_trial_run_in_lifted_spans_logs_the_recorded_payload_digest(digests_with):
    family, got = digests_with
    assert got["spans"] == SPAN_DIGESTS[family]


def test_a_fixed_campaign_writes_the_recorded_index_digest(digests_with):
    family, got = digests_with
    assert tuple(got["index"]) == KERNELS[family][2]


def test_the_same_trial_gives_the_same_bytes_in_this_process_whatever_the_kernels():
    """Whatever kernels this process has (the environment's, not set by the test), a rerun is
    byte-identical."""
    assert trial_digests() == trial_digests()
    assert span_trial_digest() == span_trial_digest()


if __name__ == "__main__":      # the fixture's child: the digests with this process's kernels
    with tempfile.TemporaryDirectory() as folder:
        digests = {"trial": trial_digests(), "index": index_digests(Path(folder)), "spans": span_trial_digest()}
        print(json.dumps({**digests, "cores": blas_kernels()}))     # (after the trial: scipy is loaded then)
