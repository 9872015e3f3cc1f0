"""The beyond campaign file, and a small campaign of blend trials through the index and the report."""

from __future__ import annotations

import json
import tomllib

import pytest

from rig.analysis.report import build_report
from rig.campaigns.campaign import build_campaign, load_campaign, run_campaign
from rig.cli.main import main

SMALL = """
[campaign]
name = "beyond-small"

[base]
settle_s = 2.0
bench.camera.backend = "ideal"
log.frames = "none"

[[group]]
name = "etf"
controllers = ["sp", "blend"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 2, y_freq = 3, y_phase = 0, duration_s = 4}]

[[group]]
name = "delaystep"
controllers = ["blend"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, y_freq = 0.5, y_phase = 0, duration_s = 8}]
config = {settle_s = 4.0, bench = {frame_delay_steps = [[2.0, 0.028]]}, controller = {delay_id = {source = "stamp"}}}

[[criteria]]
group = "etf"
controller = "blend"
freq = 2
metric = "etf_db"
max = -8.38

[[criteria]]
group = "delaystep"
metric = "delay_settle_s"
max = 2.0

[[criteria]]
group = "delaystep"
metric = "model_delay_settle_s"
max = 2.0
"""


def test_the_beyond_campaign_lists_its_trials(capsys):
    assert main(["campaign", "beyond", "--list"]) == 0
    out = capsys.readouterr().out
    assert "45 trials" in out and "delaystep-blend-sine1+0.5hz-id-s1" in out
    c = load_campaign("beyond")
    assert {t.controller for t in c.trials} == {"sp", "dccc", "blend"}


@pytest.mark.slow
def test_a_small_blend_campaign_checks_its_criteria_and_reports_the_blend_figures(tmp_path):
    c = build_campaign(tomllib.loads(SMALL), "beyond-small", SMALL)
    result = run_campaign(c, tmp_path, workers=1)
    assert not result.failures, [o.checks for o in result.failures]
    rows = {r["id"]: r for r in json.loads((tmp_path / "index.json").read_text())["trials"]}
    step = rows["delaystep-blend-sine1+0.5hz-s1"]["results"]
    assert step["delay_settle_s"] <= 2.0 and step["delay_error_ms"] <= 1.0
    assert "delay_settle_s" not in rows["etf-sp-sine2+3hz-s1"]["results"]      # only the blend adapts
    rep = build_report(tmp_path, tmp_path / "report")
    names = {p.name for p in rep.figures}
    assert {"figB1_vs_sp.png", "figB2_weights.png", "figB3_delay.png"} <= names
    assert "fig09_etf.png" in names
