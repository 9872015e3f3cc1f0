"""`rig report`: PNG figures and one self-contained HTML page from a (small) campaign directory."""

from __future__ import annotations

import base64
import re
import textwrap

import pytest

from rig.cli.main import main

CAMPAIGN = """
[campaign]
name = "tiny"
description = "report test"

[base]
settle_s = 1.0
bench.camera.backend = "ideal"
log.frames = "none"

[[group]]
name = "etf"
controllers = ["sp", "dccc"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, y_freq = 2, y_phase = 0, duration_s = 2}]

[[group]]
name = "chirp"
controllers = ["dccc"]
waveforms = [{name = "chirp", amplitude = "1mrad", f0 = 0.5, f1 = 5, duration = 4, axes = "x", duration_s = 5}]

[[group]]
name = "manoeuvre"
controllers = ["sp", "dccc"]
waveforms = [{name = "manoeuvre", amplitude = "1mrad", duration = 3, turn = 0.3, axes = "x", duration_s = 3}]
config = {settle_s = 0.0}

[[criteria]]
group = "etf"
controller = "dccc"
freq = 1.0
metric = "etf_db"
max = -22.0
"""

FIGURES = ["fig08_prediction.png", "fig09_etf.png", "fig09c_h1.png", "fig10_residuals.png",
           "fig11_trajectories.png", "fig12_errors.png"]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    src = tmp / "tiny.toml"
    src.write_text(textwrap.dedent(CAMPAIGN))
    runs = tmp / "runs"
    assert main(["campaign", str(src), "-o", str(runs), "--quiet"]) == 0
    out = tmp / "report"
    assert main(["report", str(runs), "-o", str(out), "--workers", "2"]) == 0
    return runs, out


def test_report_draws_the_paper_figures_as_png(report):
    _, out = report
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    # No delay-mismatch trials in this campaign: no mismatch figure.
    assert not (out / "fig09b_delay.png").exists()


def test_the_html_page_is_self_contained_with_every_figure_inlined(report):
    runs, out = report
    page = (out / "index.html").read_text()
    images = re.findall(r"<img src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page)
    assert len(images) == len(FIGURES)
    assert all(base64.b64decode(img)[:4] == b"\x89PNG" for img in images)
    # Nothing is fetched from elsewhere: no file or network references.
    assert not re.search(r"src=['\"](?!data:)", page) and "<link" not in page


def test_the_html_page_lists_every_trial_the_criteria_the_campaign_and_the_provenance(report):
    runs, out = report
    page = (out / "index.html").read_text()
    for mcap in runs.glob("*.mcap"):
        assert mcap.stem in page
    assert "etf_db at 1 Hz &lt;= -22" in page and "all criteria passed" in page
    assert 'name = &quot;tiny&quot;' in page                      # the campaign file, verbatim
    assert "git_revision" in page and "numpy" in page and "seeds" in page


def test_report_of_a_missing_directory_is_a_one_line_error(tmp_path, capsys):
    assert main(["report", str(tmp_path / "nope")]) == 2
    assert capsys.readouterr().err.startswith("rig: error:")
