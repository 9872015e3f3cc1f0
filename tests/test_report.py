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
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, y_freq = 2, y_phase = 0, duration_s = 2},
             {name = "sine", amplitude = "1mrad", freq = 0.5, y_freq = 5, y_phase = 0, duration_s = 3}]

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


def test_report_of_a_file_says_it_reads_a_directory(tmp_path, capsys):
    log = tmp_path / "trial.mcap"
    log.write_bytes(b"")
    assert main(["report", str(log)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rig: error:") and "is a file: rig report reads a campaign's directory" in err


# ----------------------------------------------------------------------------- layout, numbers, phase

LAYOUT_JS = """<script>window.addEventListener('load', () => {
  const d = document.documentElement, body = document.body.getBoundingClientRect();
  const right = body.right - parseFloat(getComputedStyle(document.body).paddingRight);   // the content box
  let img = 0;
  for (const i of document.images) img = Math.max(img, i.getBoundingClientRect().right - right);
  const p = document.createElement('pre'); p.id = 'layout';
  p.textContent = JSON.stringify({scroll: d.scrollWidth, client: d.clientWidth, img: img, n: document.images.length});
  document.body.appendChild(p);
});</script>"""


def chromium() -> str | None:
    import shutil

    return next((p for p in (shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")) if p), None)


def test_every_figure_scales_to_the_page_column_without_a_browser(report):
    """What the Chromium test measures, checked where there is no browser: the page's column has a
    width and every figure is an <img> that the style sheet shrinks to it."""
    _, out = report
    html = (out / "index.html").read_text()
    assert re.search(r"body \{[^}]*max-width: \d+px", html) and re.search(r"img \{[^}]*max-width: 100%", html)
    assert html.count("<img ") == len(FIGURES) and "width=" not in html.split("<body", 1)[1]


@pytest.mark.skipif(chromium() is None, reason="no headless Chromium (Debian: apt-get install chromium)")
def test_the_report_has_no_horizontal_scroll_at_1400_px_in_headless_chromium(report, tmp_path):
    import json
    import subprocess

    _, out = report
    probe = tmp_path / "probe.html"
    probe.write_text((out / "index.html").read_text().replace("</body>", LAYOUT_JS + "</body>"))
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-extensions",
             "--no-first-run", "--disable-sync", "--window-size=1400,1000", "--virtual-time-budget=10000"]
    dom = subprocess.run([chromium(), *flags, "--dump-dom", probe.as_uri()], capture_output=True, text=True,
                         timeout=300).stdout
    found = re.search(r'<pre id="layout">([^<]*)</pre>', dom)
    assert found, dom[-2000:]
    layout = json.loads(found.group(1))
    assert layout["n"] == len(FIGURES)
    assert layout["scroll"] <= layout["client"], layout        # no horizontal scroll bar
    assert layout["img"] <= 0, layout                          # every figure inside the page's column
    shot = out / "screenshot-1400.png"                          # kept beside the report, for people
    subprocess.run([chromium(), *flags, f"--screenshot={shot}", (out / "index.html").as_uri()], capture_output=True,
                   timeout=300)
    assert shot.read_bytes()[:4] == b"\x89PNG"


def test_the_checks_table_summarises_each_criterion_and_lists_only_what_failed():
    from rig.analysis.report import _criteria_table

    index = {"trials": [
        {"id": f"t{i}", "checks": [{"criterion": 0, "what": "dropped <= 0", "where": "", "value": 0.0, "ok": True},
                                   {"criterion": 1, "what": "etf_db <= -20", "where": "x 1 Hz",
                                    "value": -25.0 + 3 * i, "ok": -25.0 + 3 * i <= -20}]}
        for i in range(4)]}
    page = _criteria_table(index)
    rows = re.findall(r"<tr[^>]*><td class='l'>([^<]*)</td><td>(\d+)</td><td>(\d+)</td><td[^>]*>(\d+)</td>"
                      r"<td>([^<]*)</td></tr>", page)
    assert rows == [("dropped &lt;= 0", "4", "4", "0", "0"), ("etf_db &lt;= -20", "4", "4", "2", "-25.0 … -16.0")]
    failed = re.findall(r"<tr class='fail'><td class='l'>(t\d)</td>", page)
    assert failed == ["t2", "t3"]


@pytest.mark.parametrize("x, text", [(2110.4, "2,110"), (21.13, "21.1"), (0.02113, "0.0211"), (1.5e-7, "1.50e-07"),
                                     (0.0, "0"), (-3.456, "-3.46"), (None, "–")])
def test_numbers_are_written_for_people(x, text):
    from rig.analysis.report import human

    assert human(x) == text


def test_measured_phases_join_the_unwrapped_analytic_curve():
    import numpy as np

    from rig.analysis.report import unwrap_onto

    grid = np.logspace(-1, 1, 50)
    curve = np.linspace(-100, -300, 50)                         # unwrapped: past -180
    got = unwrap_onto([0.1, 10.0], [-100.0, 60.0], grid, curve)  # 60 deg is -300 wrapped
    assert got.tolist() == [-100.0, -300.0]
