"""A campaign's folder keeps its record: `rig campaign` refuses to write another campaign over it
(unless --force) and resumes the same one; `rig report` says what it ignored or found missing in a
damaged folder, and refuses bad --workers, in one line."""

from __future__ import annotations

import json
import shutil
import textwrap

import pytest

from rig.cli.main import main
from tests.conftest import one_error_line

TINY = """
[campaign]
name = "tiny"

[base]
bench.camera.backend = "ideal"
log.frames = "none"

[[group]]
name = "g"
controllers = ["sp", "dccc"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, duration_s = 1}]
"""
OTHER = TINY.replace('"tiny"', '"other"').replace('name = "g"', 'name = "h"').replace('["sp", "dccc"]', '["sp"]')
IDS = ["g-sp-sine1hz-s1", "g-dccc-sine1hz-s1"]


def write(tmp_path, text, name):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def run(argv, capsys):
    code = main([*map(str, argv)])
    out = capsys.readouterr()
    return code, out.out, out.err


def index(out_dir):
    return json.loads((out_dir / "index.json").read_text())


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """The tiny campaign, run once; tests work on a copy."""
    tmp = tmp_path_factory.mktemp("folder")
    src = write(tmp, TINY, "tiny.toml")
    out = tmp / "camp"
    assert main(["campaign", str(src), "-o", str(out), "--workers", "2", "--quiet"]) == 0
    return src, out


@pytest.fixture
def camp(finished, tmp_path):
    src, out = finished
    dst = tmp_path / "camp"
    shutil.copytree(out, dst)
    return src, dst


def snapshot(out):
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}


# ----------------------------------------------------------------------------- rig campaign -o

def test_another_campaign_into_a_campaigns_folder_is_refused_in_one_line_and_changes_nothing(camp, tmp_path, capsys):
    _, out = camp
    before = snapshot(out)
    other = write(tmp_path, OTHER, "other.toml")
    code, stdout, err = run(["campaign", other, "-o", out, "--quiet"], capsys)
    assert code == 2 and stdout == ""
    line = one_error_line(err)
    assert str(out) in line and "'tiny'" in line and "-o" in line and "--force" in line
    assert snapshot(out) == before          # index, criteria results, campaign file and logs as they were
    assert index(out)["campaign"]["name"] == "tiny"


def test_the_campaign_file_copy_still_names_the_campaign_when_the_index_is_damaged(camp, tmp_path, capsys):
    _, out = camp
    (out / "index.json").write_text("{ damaged")
    other = write(tmp_path, OTHER, "other.toml")
    code, _, err = run(["campaign", other, "-o", out, "--quiet"], capsys)
    assert code == 2 and "'tiny'" in one_error_line(err)
    assert not (out / "h-sp-sine1hz-s1.mcap").exists()


def test_the_same_campaign_again_resumes_as_before(camp, capsys):
    src, out = camp
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("*.mcap")}
    code, stdout, _ = run(["campaign", src, "-o", out, "--quiet"], capsys)
    assert code == 0 and "0 ran" in stdout
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.mcap")} == before
    assert {r["id"]: r["status"] for r in index(out)["trials"]} == {i: "skipped" for i in IDS}


def test_force_replaces_another_campaigns_record_and_keeps_its_logs(camp, tmp_path, capsys):
    _, out = camp
    other = write(tmp_path, OTHER, "other.toml")
    code, _, _ = run(["campaign", other, "-o", out, "--quiet", "--force"], capsys)
    assert code == 0
    assert index(out)["campaign"]["name"] == "other"
    assert (out / "campaign.toml").read_text() == other.read_text()
    assert all((out / f"{i}.mcap").is_file() for i in IDS)       # the first campaign's logs stay


# ----------------------------------------------------------------------------- rig report

@pytest.mark.parametrize("workers", ["0", "-2"])
def test_report_refuses_workers_below_one_in_one_line(camp, tmp_path, capsys, workers):
    _, out = camp
    code, _, err = run(["report", out, "-o", tmp_path / "rep", "--workers", workers], capsys)
    assert code == 2 and "--workers must be >= 1" in one_error_line(err)
    assert not (tmp_path / "rep").exists()


def test_report_warns_in_one_line_of_a_damaged_index_it_ignores(camp, tmp_path, capsys):
    _, out = camp
    (out / "index.json").write_text("{ damaged")
    code, stdout, err = run(["report", out, "-o", tmp_path / "rep", "--workers", "1"], capsys)
    assert code == 0 and "2 trials" in stdout
    (line,) = [ln for ln in err.splitlines() if "index.json" in ln]
    assert line.startswith("rig: warning: ") and str(out / "index.json") in line and "ignored" in line


def test_report_warns_of_a_trial_log_the_index_lists_but_the_folder_lost(camp, tmp_path, capsys):
    _, out = camp
    (out / f"{IDS[0]}.mcap").unlink()
    code, stdout, err = run(["report", out, "-o", tmp_path / "rep", "--workers", "1"], capsys)
    assert code == 0 and "1 trials" in stdout
    (line,) = [ln for ln in err.splitlines() if "missing" in ln]
    assert line.startswith("rig: warning: ") and IDS[0] in line and IDS[1] not in line


def test_report_of_a_campaign_whose_every_trial_log_is_gone_is_one_line_and_non_zero(camp, tmp_path, capsys):
    _, out = camp
    for i in IDS:
        (out / f"{i}.mcap").unlink()
    code, stdout, err = run(["report", out, "-o", tmp_path / "rep", "--workers", "1"], capsys)
    assert code == 2 and stdout == ""
    line = one_error_line(err)
    assert "no readable trial" in line and all(i in line for i in IDS)
    assert not (tmp_path / "rep" / "index.html").exists()


def test_report_of_a_folder_of_unreadable_logs_only_is_one_line_and_non_zero(tmp_path, capsys):
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap at all")
    code, _, err = run(["report", tmp_path, "-o", tmp_path / "rep", "--workers", "1"], capsys)
    assert code == 2 and "junk.mcap" in one_error_line(err)



@pytest.mark.parametrize(("name", "flags", "marked"), [
    ("service-faults", [], "(runs with --distributed)"),
    ("faults", ["--distributed"], "(runs without --distributed)")])
def test_list_shows_a_campaign_meant_for_the_other_mode_marking_the_trials_it_would_refuse(name, flags, marked,
                                                                                         tmp_path, capsys):
    assert main(["campaign", name, "--list", *flags]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[-1].endswith("criteria") and int(out[-1].split()[0]) == len(out) - 1
    assert any(line.endswith(marked) for line in out[:-1])
    # Running it so is still refused in one line, naming the mode it needs.
    assert main(["campaign", name, *flags, "-o", str(tmp_path / "c")]) == 2
    assert marked.strip("()").replace("runs ", "run the campaign ") in one_error_line(capsys.readouterr().err)
