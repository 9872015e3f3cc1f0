"""`rig campaign`: a matrix from TOML, resumable runs, an index, criteria and exit statuses."""

from __future__ import annotations

import csv
import json
import shutil
import textwrap

import pytest

from rig.campaigns.campaign import load_campaign
from rig.cli.main import main
from rig.core import messages as m
from rig.core.config import ConfigError
from rig.logs.mcap import read_messages

SMALL = """
[campaign]
name = "small"

[base]
settle_s = 1.0
bench.camera.backend = "ideal"
log.frames = "none"

[[group]]
name = "etf"
controllers = ["sp", "dccc"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, y_freq = 2, y_phase = 0, duration_s = 2}]

[[group]]
name = "unstable"
controllers = ["sp"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, axes = "x", duration_s = 2}]
variants = [{label = "taum10ms", controller = {tau_m_s = 0.010, delay_uncertainty = 1.0}, expect = "refused"}]

[[criteria]]
group = "etf"
controller = "dccc"
freq = 1.0
metric = "etf_db"
min = -25.1
max = -22.1

[[criteria]]
group = "etf"
controller = "sp"
freq = 2.0
metric = "etf_db"
min = -9.9
max = -6.9

[[criteria]]
metric = "dropped"
max = 0
"""

IDS = ["etf-sp-sine1+2hz-s1", "etf-dccc-sine1+2hz-s1"]


def write(tmp_path, text, name="small.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def run(args, capsys):
    code = main(["campaign", *map(str, args)])
    out = capsys.readouterr()
    return code, out.out, out.err


def index(out_dir):
    return {r["id"]: r for r in json.loads((out_dir / "index.json").read_text())["trials"]}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A small campaign, run once (two workers); tests that change it work on a copy."""
    tmp = tmp_path_factory.mktemp("campaign")
    src = write(tmp, SMALL)
    out = tmp / "out"
    code = main(["campaign", str(src), "-o", str(out), "--workers", "2", "--quiet"])
    return src, out, code


def copy_of(finished, tmp_path):
    src, out, _ = finished
    dst = tmp_path / "out"
    shutil.copytree(out, dst)
    return src, dst


def test_a_campaign_runs_every_trial_and_writes_an_index_with_results_and_checks(finished):
    src, out, code = finished
    assert code == 0
    rows = index(out)
    assert sorted(rows) == sorted(IDS + ["unstable-sp-sine1hz-x-taum10ms-s1"])
    for tid in IDS:
        assert (out / f"{tid}.mcap").is_file() and rows[tid]["status"] == "ran" and rows[tid]["pass"]
    dccc = rows["etf-dccc-sine1+2hz-s1"]["results"]
    assert dccc["freq_hz_x"] == 1.0 and dccc["etf_db_x"] == pytest.approx(-23.6, abs=0.2)
    assert dccc["freq_hz_y"] == 2.0 and dccc["etf_db_y"] == pytest.approx(-6.0, abs=0.2)
    assert dccc["rms_urad_x"] > 0 and dccc["peak_urad_x"] >= dccc["rms_urad_x"]
    assert rows["etf-dccc-sine1+2hz-s1"]["params"]["controller.kind"] == "dccc"
    # The rig refuses the unstable SP loop before running it, as the campaign expects.
    refused = rows["unstable-sp-sine1hz-x-taum10ms-s1"]
    assert refused["status"] == "refused" and refused["pass"] and "unstable" in refused["reason"]
    assert not (out / "unstable-sp-sine1hz-x-taum10ms-s1.mcap").exists()
    with open(out / "index.csv") as fh:
        table = {r["id"]: r for r in csv.DictReader(fh)}
    assert float(table["etf-sp-sine1+2hz-s1"]["etf_db_y"]) == pytest.approx(-8.4, abs=0.2)
    assert table["etf-sp-sine1+2hz-s1"]["file"] == "etf-sp-sine1+2hz-s1.mcap"
    assert (out / "campaign.toml").read_text() == src.read_text()


def test_rerunning_a_finished_campaign_redoes_nothing(finished, tmp_path, capsys):
    src, out = copy_of(finished, tmp_path)
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("*.mcap")}
    code, stdout, _ = run([src, "-o", out], capsys)
    assert code == 0
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.mcap")} == before
    assert all(r["status"] in ("skipped", "refused") for r in index(out).values())
    assert "0 ran" in stdout


def test_deleting_or_truncating_one_log_redoes_exactly_that_trial(finished, tmp_path, capsys):
    src, out = copy_of(finished, tmp_path)
    gone, cut = out / f"{IDS[0]}.mcap", out / f"{IDS[1]}.mcap"
    gone.unlink()
    data = cut.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    code, _, err = run([src, "-o", out, "--workers", "1"], capsys)
    assert code == 0
    rows = index(out)
    assert rows[IDS[0]]["status"] == "ran" and rows[IDS[0]]["reason"] == "missing"
    assert rows[IDS[1]]["status"] == "ran" and rows[IDS[1]]["reason"] == "damaged log"
    assert f"redo {IDS[1]}: damaged log" in err
    assert len(cut.read_bytes()) > len(data) // 2


def test_a_changed_trial_config_is_redone_and_only_that_trial(finished, tmp_path, capsys):
    src, out = copy_of(finished, tmp_path)
    changed = write(tmp_path, SMALL.replace('controllers = ["sp", "dccc"]',
                                            'controllers = ["sp", "dccc"]\nconfig = {controller = {velocity_limit = 0.4}}'))
    code, _, err = run([changed, "-o", out, "--workers", "1"], capsys)
    assert code == 0
    rows = index(out)
    assert {tid: rows[tid]["status"] for tid in IDS} == {IDS[0]: "ran", IDS[1]: "ran"}
    assert "config changed" in err
    # Criteria are not part of a trial: changing only a bound redoes nothing.
    looser = write(tmp_path, changed.read_text().replace("max = 0", "max = 1"), "looser.toml")
    run([looser, "-o", out], capsys)
    assert all(r["status"] in ("skipped", "refused") for r in index(out).values())


def test_a_failing_criterion_exits_1_and_names_the_trial(finished, tmp_path, capsys):
    src, out = copy_of(finished, tmp_path)
    strict = write(tmp_path, SMALL.replace("min = -25.1\nmax = -22.1", "max = -60.0"), "strict.toml")
    code, stdout, err = run([strict, "-o", out], capsys)
    assert code == 1
    assert "FAIL etf-dccc-sine1+2hz-s1: etf_db at 1 Hz <= -60" in stdout
    assert "etf-dccc-sine1+2hz-s1" in err and "etf-sp-sine1+2hz-s1" not in err
    assert index(out)["etf-dccc-sine1+2hz-s1"]["pass"] is False


@pytest.mark.parametrize("mistake, text, message", [
    ("toml syntax", SMALL + "\n[[group]\n", "campaign"),
    ("unknown key", SMALL.replace("[base]", "[base]\nbogus = 1"), "unknown key 'bogus'"),
    ("unknown controller", SMALL.replace('["sp", "dccc"]', '["sp", "pid"]'), "unknown controller 'pid'"),
    ("bad config value", SMALL.replace("settle_s = 1.0", "settle_s = -1.0"), "settle_s must be >= 0"),
    ("bad waveform", SMALL.replace('freq = 1, y_freq', 'freq = "fast", y_freq'), "waveform"),
    ("unstable gains", SMALL.replace(', expect = "refused"', ""), "unstable gains"),
    ("criterion matching nothing", SMALL + '\n[[criteria]]\ncontroller = "dual"\nmetric = "rms_urad"\nmax = 1\n',
     "matches no trial"),
    ("bad metric", SMALL + '\n[[criteria]]\nmetric = "speed"\nmax = 1\n', "metric must be one of"),
    ("empty controllers", SMALL.replace('controllers = ["sp", "dccc"]', "controllers = []"), "controllers: empty list"),
    ("empty seeds", SMALL.replace('controllers = ["sp", "dccc"]', 'controllers = ["sp", "dccc"]\nseeds = []'),
     "seeds: empty list"),
])
def test_a_bad_campaign_file_is_one_line_and_exit_2_before_anything_runs(tmp_path, capsys, mistake, text, message):
    src = write(tmp_path, text)
    out = tmp_path / "out"
    code, _, err = run([src, "-o", out], capsys)
    assert code == 2, mistake
    assert err.startswith("rig: error:") and err.count("\n") == 1 and message in err, err
    assert not out.exists()


def test_a_missing_campaign_file_names_the_built_in_ones(tmp_path, capsys):
    code, _, err = run([tmp_path / "nope.toml"], capsys)
    assert code == 2 and "paper" in err


def test_a_directory_given_as_the_campaign_file_is_named_a_directory(tmp_path, capsys):
    code, _, err = run([tmp_path], capsys)
    assert code == 2 and "is a directory: give a campaign file" in err and "paper" in err


@pytest.mark.zenoh
def test_a_distributed_campaign_runs_on_the_live_services_and_resumes(tmp_path, capsys):
    from tests.test_distributed import free_base_port

    base = free_base_port()
    src = write(tmp_path, f"""
        [campaign]
        name = "live"

        [base]
        settle_s = 1.0
        rig_id = "c{base}"
        bench.camera.backend = "ideal"
        services.base_port = {base}
        services.can_channel = "c{base}"

        [[faults]]
        label = "none"

        [[faults]]
        label = "stop-servo"                  # a process fault from the campaign file
        kind = "stop"
        at = 1.0
        duration = 1.0
        service = "servo"

        [[group]]
        name = "etf"
        controllers = ["dccc"]
        waveforms = [{{name = "sine", amplitude = "1mrad", freq = 0.5, axes = "x", duration_s = 4}}]
        faults = ["none", "stop-servo"]

        [[criteria]]
        metric = "rms_urad"
        axis = "x"
        max = 1000.0

        [[criteria]]
        metric = "aborted"
        max = 0
        """, "live.toml")
    out = tmp_path / "live"
    code, _, err = run([src, "-o", out, "--distributed", "--quiet"], capsys)
    assert code == 0, err
    rows = index(out)
    assert len(rows) == 2 and all(r["status"] == "ran" and r["pass"] for r in rows.values())
    for trial in rows.values():
        log = read_messages(out / trial["file"])
        assert log.metadata["trial"]["mode"] == "distributed" and log.count("controller/velocity_cmd") > 3000
        kinds = [e.kind for e in log.messages["trial/events"]]
        assert (m.EventKind.FAULT_START in kinds) == ("stop-servo" in trial["id"])
    code, _, err = run([src, "-o", out, "--distributed", "--quiet"], capsys)
    assert code == 0 and all(r["status"] == "skipped" for r in index(out).values())


def test_trial_ids_are_deterministic_from_the_parameters(tmp_path):
    src = write(tmp_path, SMALL)
    a, b = load_campaign(str(src)), load_campaign(str(src))
    assert [t.id for t in a.trials] == [t.id for t in b.trials]
    assert [t.config_json for t in a.trials] == [t.config_json for t in b.trials]
    # Two trials whose readable ids collide are told apart by a hash of their parameters.
    twin = write(tmp_path, SMALL.replace('freq = 1, y_freq = 2, y_phase = 0, duration_s = 2}',
                                         'freq = 1, y_freq = 2, y_phase = 0, duration_s = 2}, '
                                         '{name = "sine", amplitude = "2mrad", freq = 1, y_freq = 2, y_phase = 0, '
                                         'duration_s = 2}'), "twin.toml")
    ids = [t.id for t in load_campaign(str(twin)).trials]
    assert len(ids) == len(set(ids)) and sum(i.startswith("etf-sp-sine1+2hz-s1-") for i in ids) == 2


def test_the_shorthand_criteria_table_expands_per_controller_and_frequency(tmp_path):
    short = SMALL[:SMALL.index("[[criteria]]")] + '[criteria]\netf_db_max = {dccc = {"1.0" = -20}, sp = {2.0 = -5}}\n'
    # An unquoted 2.0 parses as the dotted key 2 -> 0; it still means 2 Hz.
    c = load_campaign(str(write(tmp_path, short)))
    got = sorted((k.controller, k.freq, k.metric, k.max) for k in c.criteria)
    assert got == [("dccc", 1.0, "etf_db", -20.0), ("sp", 2.0, "etf_db", -5.0)]


def test_the_built_in_paper_campaign_expands_to_the_section_vi_matrix():
    c = load_campaign("paper")
    etf = [t for t in c.trials if t.group == "etf"]
    assert {t.controller for t in etf} == {"dual", "sp", "sp_tp", "sp_vff", "dccc"}
    freqs = {f for t in etf for fs in t.axis_freqs.values() for f in fs}
    assert {0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0} <= freqs
    assert all(t.cfg.bench.camera.backend == "ideal" and t.cfg.log.frames == "none" for t in etf)
    man = [t for t in c.trials if t.group == "manoeuvre"]
    assert {t.controller for t in man} == {"sp", "dccc"} and all(t.cfg.duration_s == 16 for t in man)
    assert {t.cfg.controller.tau_m_s for t in c.trials if t.group == "delay"} == {0.010, 0.030}
    with pytest.raises(ConfigError):
        load_campaign("no-such-campaign")
