"""Fault scenarios in campaign files (``[[faults]]``): expansion, the index's verdict and fault
columns, the fault table, and the built-in ``faults`` campaign."""

from __future__ import annotations

import csv
import json
import tomllib

import pytest

from rig.campaigns.campaign import build_campaign, load_campaign, run_campaign
from rig.core.config import ConfigError
from rig.core.faultplan import DISTRIBUTED_KINDS, KINDS, FaultSpec

CAMPAIGN = """
[campaign]
name = "f"

[base]
duration_s = 1.5
settle_s = 0.5
bench.camera.backend = "ideal"
log.frames = "none"

[[faults]]
label = "none"

[[faults]]
label = "burst"
kind = "frame_drop"
at = 0.8
duration = 0.2

[[group]]
name = "g"
controllers = ["dccc"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1}]

[[group]]
name = "only"
controllers = ["sp"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1}]
faults = ["burst"]

[[criteria]]
metric = "aborted"
max = 0

[[criteria]]
fault = "burst"
metric = "recovery_s"
max = 1.0
"""


def campaign(text: str = CAMPAIGN):
    return build_campaign(tomllib.loads(text), "f.toml", text)


def test_every_group_runs_once_per_fault_scenario_unless_it_picks_some():
    c = campaign()
    assert [t.id for t in c.trials] == ["g-dccc-sine1hz-none-s1", "g-dccc-sine1hz-burst-s1", "only-sp-sine1hz-burst-s1"]
    by_id = {t.id: t for t in c.trials}
    assert by_id["g-dccc-sine1hz-none-s1"].cfg.faults == ()
    assert by_id["only-sp-sine1hz-burst-s1"].cfg.faults == (FaultSpec("frame_drop", 0.8, 0.2, {"p": 1.0}),)
    assert by_id["only-sp-sine1hz-burst-s1"].fault == "burst"


def test_a_group_with_an_empty_fault_list_runs_without_faults():
    text = CAMPAIGN.replace('faults = ["burst"]', "faults = []")
    ids = [t.id for t in campaign(text).trials]
    assert "only-sp-sine1hz-s1" in ids


@pytest.mark.parametrize("change,needle", [
    (('faults = ["burst"]', 'faults = ["nope"]'), "no [[faults]] scenario labelled 'nope'"),
    (('kind = "frame_drop"', 'kind = "frame_dorp"'), "faults[1]: unknown fault kind 'frame_dorp'"),
    (('label = "none"', 'label = "none"\nat = 1.0'), "faults[0]: give kind and at"),
    (('label = "burst"', 'label = "none"'), "duplicate scenario label 'none'"),
    (("at = 0.8", "at = 2.0"), "not before the trial ends"),
])
def test_a_bad_fault_scenario_is_refused_naming_it(change, needle):
    with pytest.raises(ConfigError, match=None) as exc:
        campaign(CAMPAIGN.replace(*change))
    assert needle in str(exc.value)


def test_the_index_holds_each_trials_fault_and_verdict_and_the_campaign_writes_the_fault_table(tmp_path):
    res = run_campaign(campaign(), tmp_path, workers=1)
    assert not res.failures
    rows = {r["id"]: r for r in json.loads((tmp_path / "index.json").read_text())["trials"]}
    burst = rows["g-dccc-sine1hz-burst-s1"]
    assert burst["fault"] == "burst" and burst["verdict"] == "completed"
    assert [e["label"] for e in burst["fault_effects"]] == ["frame_drop@0.8s:0.2s"]
    assert burst["results"]["aborted"] == 0.0 and burst["results"]["recovery_s"] < 1.0
    assert rows["g-dccc-sine1hz-none-s1"]["fault_effects"] == [] and rows["g-dccc-sine1hz-none-s1"]["fault"] == "none"
    with open(tmp_path / "index.csv") as fh:
        table = list(csv.DictReader(fh))
    assert {r["verdict"] for r in table} == {"completed"} and {r["fault"] for r in table} == {"none", "burst"}
    md = (tmp_path / "faults.md").read_text().splitlines()
    assert md[0].startswith("| trial | fault | what the rig did |") and len(md) == 2 + 2
    assert "controller.frames_stale" in md[2] and md[2].endswith("| completed |")


def test_the_builtin_faults_campaign_injects_every_kind_and_has_a_reference_and_an_abort():
    c = load_campaign("faults")
    kinds = {f.kind for t in c.trials for f in t.cfg.faults}
    assert kinds == set(KINDS) - set(DISTRIBUTED_KINDS)   # a campaign runs in-process
    assert any(not t.cfg.faults for t in c.trials)
    assert any(any(f.duration is None for f in t.cfg.faults) for t in c.trials if t.group == "abort")


def test_the_builtin_service_faults_campaign_stops_kills_and_restarts_the_services_and_needs_distributed():
    with pytest.raises(ConfigError, match="run the campaign with --distributed"):
        load_campaign("service-faults")
    c = load_campaign("service-faults", distributed=True)
    faults = [f for t in c.trials for f in t.cfg.faults]
    assert {f.kind for f in faults} == {"stop", "kill", "restart"} <= set(DISTRIBUTED_KINDS)
    assert {f["service"] for f in faults if f.kind == "stop"} == {"bench", "servo", "target", "controller", "recorder"}
    assert any(not t.cfg.faults for t in c.trials)
    with pytest.raises(ConfigError, match="injected in-process only"):
        load_campaign("faults", distributed=True)
