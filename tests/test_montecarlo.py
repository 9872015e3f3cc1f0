"""Monte-Carlo groups: deterministic, stable draws; refused draws fail; the report shows the distribution."""

from __future__ import annotations

import json
import re
import textwrap
import tomllib

import numpy as np
import pytest

from rig.campaigns.campaign import build_campaign, load_campaign
from rig.cli.main import main

MC = """
[campaign]
name = "mc"

[base]
settle_s = 0.5
bench.camera.backend = "ideal"
bench.gyro_noise = 1e-5
log.frames = "none"

[[group]]
name = "mc"
controllers = ["sp", "dccc"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, axes = "x", duration_s = 1.5}]
montecarlo = {n = 6, seed = 11, disperse = {"bench.frame_delay_s" = {rel_uniform = 0.2}}}

[[criteria]]
metric = "dropped"
max = 0
"""


def campaign(text: str):
    return build_campaign(tomllib.loads(textwrap.dedent(text)), "mc", text)


def delays(c) -> dict[str, float]:
    return {t.id: t.dispersed["bench.frame_delay_s"] for t in c.trials}


def test_draws_are_deterministic_and_stay_the_same_when_n_grows_or_a_key_is_added():
    a, b = campaign(MC), campaign(MC)
    assert [t.config_json for t in a.trials] == [t.config_json for t in b.trials]
    assert [t.id for t in a.trials if t.controller == "dccc"] == [f"mc-dccc-sine1hz-x-mc{i:03d}" for i in range(6)]
    more = campaign(MC.replace("n = 6", "n = 9").replace(
        '{rel_uniform = 0.2}}', '{rel_uniform = 0.2}, "controller.cp" = {normal = [100, 5]}}'))
    grown = delays(more)
    assert len(grown) == 18 and all(grown[k] == v for k, v in delays(a).items())
    assert {t.id: t.seed for t in a.trials}.items() <= {t.id: t.seed for t in more.trials}.items()
    assert len({t.seed for t in more.trials if t.controller == "dccc"}) == 9
    # Another campaign seed: other draws.
    assert set(delays(campaign(MC.replace("seed = 11", "seed = 12"))).values()).isdisjoint(delays(a).values())


def test_every_controller_of_a_group_gets_the_same_draws():
    c = campaign(MC)
    by = {(t.controller, t.draw): (t.seed, t.dispersed) for t in c.trials}
    assert all(by["sp", i] == by["dccc", i] for i in range(6))
    assert all(t.cfg.bench.frame_delay_s == t.dispersed["bench.frame_delay_s"] and t.cfg.seed == t.seed
               for t in c.trials)


def test_the_built_in_montecarlo_campaign_draws_200_delays_within_20_percent():
    c = load_campaign("montecarlo")
    assert len(c.trials) == 200 and {t.controller for t in c.trials} == {"dccc"}
    d = np.array([t.cfg.bench.frame_delay_s for t in c.trials])
    assert d.min() >= 0.016 and d.max() <= 0.024 and d.max() - d.min() > 0.007
    assert all(t.cfg.controller.tau_m_s == 0.020 and t.cfg.bench.camera.backend == "ideal"
               and t.cfg.log.frames == "none" and t.cfg.duration_s <= 5 for t in c.trials)
    assert len({t.id for t in c.trials}) == 200 and len({t.seed for t in c.trials}) == 200


@pytest.mark.parametrize("change, message", [
    (("{rel_uniform = 0.2}", "{gauss = 0.2}"), "unknown distribution 'gauss'"),
    (("{rel_uniform = 0.2}", "{uniform = [0.03, 0.01]}"), "lo <= hi"),
    (("{rel_uniform = 0.2}", "{rel_uniform = 1.5}"), "0 <= f < 1"),
    (("n = 6", "n = 0"), "montecarlo.n"),
    (("n = 6", "n = 6, draws = 2"), "unknown key 'draws'"),
    (('"bench.frame_delay_s"', '"bench.frame_delay"'), "frame_delay"),
    (('"bench.frame_delay_s" = {rel_uniform = 0.2}', '"controller.cp" = {rel_uniform = 0.2}'), "numeric nominal"),
    (('"bench.frame_delay_s"', '"seed"'), "cannot be dispersed"),
    (("montecarlo =", "seeds = [1]\nmontecarlo ="), "not both"),
])
def test_a_bad_montecarlo_table_is_one_line_and_exit_2(tmp_path, capsys, change, message):
    src = tmp_path / "mc.toml"
    src.write_text(textwrap.dedent(MC).replace(*change))
    code = main(["campaign", str(src), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("rig: error:") and err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mc")
    src = tmp / "mc.toml"
    src.write_text(textwrap.dedent(MC))
    out = tmp / "out"
    code = main(["campaign", str(src), "-o", str(out), "--workers", "2", "--dashboard", "off", "--quiet"])
    return src, out, code


def test_a_montecarlo_campaign_indexes_each_draw_with_its_values(finished):
    _, out, code = finished
    assert code == 0
    rows = json.loads((out / "index.json").read_text())
    assert rows["campaign"]["montecarlo"]["mc"]["n"] == 6
    trials = rows["trials"]
    assert len(trials) == 12 and all(r["status"] == "ran" and r["pass"] for r in trials)
    for r in trials:
        assert r["params"]["bench.frame_delay_s"] == r["montecarlo"]["values"]["bench.frame_delay_s"]
        assert r["params"]["seed"] == r["seed"] and (out / r["file"]).is_file()


def test_the_report_shows_median_and_5_to_95_percent_of_each_figure(finished, capsys):
    _, out, _ = finished
    assert main(["report", str(out), "--workers", "2"]) == 0
    capsys.readouterr()
    page = (out / "report" / "index.html").read_text()
    assert (out / "report" / "figmc_mc.png").is_file() and "Monte-Carlo distributions" in page
    rows = [r for r in json.loads((out / "index.json").read_text())["trials"] if r["controller"] == "dccc"]
    etf = np.array([r["results"]["etf_db_x"] for r in rows])
    table = page[page.index("<h3>mc / dccc / sine1hz-x</h3>"):]
    cells = re.search(r"<code>etf_db_x</code></td><td>(\d+)</td><td>([-\d.e]+)</td><td>([-\d.e]+)</td>"
                      r"<td>([-\d.e]+)</td>", table).groups()
    assert int(cells[0]) == 6
    assert [float(x) for x in cells[1:]] == pytest.approx(
        [np.median(etf), np.percentile(etf, 5), np.percentile(etf, 95)], rel=1e-3)


def test_a_draw_the_rig_refuses_is_a_failed_trial_and_the_others_run(tmp_path, capsys):
    # SP with dtau = tau_m: C_p = 1/tau_m; at tau_m = 10 ms that sampled loop is unstable (the paper campaign).
    text = MC.replace('controllers = ["sp", "dccc"]',
                      'controllers = ["sp"]\nconfig = {controller = {delay_uncertainty = 1.0}}')
    text = text.replace('"bench.frame_delay_s" = {rel_uniform = 0.2}',
                        '"controller.tau_m_s" = {choice = [0.010, 0.020]}')
    c = campaign(text)
    refused = {t.id for t in c.trials if t.cfg.controller.tau_m_s == 0.010}
    assert 0 < len(refused) < len(c.trials)
    src = tmp_path / "mc.toml"
    src.write_text(textwrap.dedent(text))
    out = tmp_path / "out"
    code = main(["campaign", str(src), "-o", str(out), "--workers", "2", "--dashboard", "off", "--quiet"])
    err = capsys.readouterr().err
    assert code == 1 and all(tid in err for tid in refused)
    rows = {r["id"]: r for r in json.loads((out / "index.json").read_text())["trials"]}
    for tid, r in rows.items():
        if tid in refused:
            assert r["status"] == "error" and not r["pass"] and "refused by the rig: unstable gains" in r["reason"]
        else:
            assert r["status"] == "ran" and r["pass"]
