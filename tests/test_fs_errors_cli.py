"""A full disk, a hard link and an unwritable --junit through the CLI: one line naming the path,
exit 2, nothing recorded lost and no stray or partial file left behind.

The full and read-only file systems are small tmpfs mounts the test makes (root only; skipped
elsewhere, see tests/test_file_errors.py).
"""

from __future__ import annotations

import os
import shutil
import textwrap
from pathlib import Path

import pytest

from rig.core.protofiles import proto_files
from rig.logs.mcap import read_messages
from tests.test_file_errors import one_line_error, rig, tmpfs

SHORT = ["--duration", "1", "--frames", "none", "--camera", "ideal", "--quiet"]

TINY = """
[campaign]
name = "tiny"

[base]
log.frames = "none"
bench.camera.backend = "ideal"

[[group]]
name = "g"
controllers = ["dccc"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, duration_s = 1}]
"""


def fill(d: Path, leave_pages: int = 0) -> Path:
    """Fill the tmpfs ``d`` up, but for ``leave_pages`` pages of 4 KiB."""
    st = os.statvfs(d)
    filler = d / "filler"
    with open(filler, "wb") as f:
        try:
            f.write(b"\0" * (st.f_bavail * st.f_frsize - leave_pages * 4096))
        except OSError:
            pass
    return filler


@pytest.fixture(scope="module")
def trial_log(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fs") / "t.mcap"
    p = rig("trial", *SHORT, "--out", out)
    assert p.returncode == 0, p.stderr
    return out


@pytest.mark.parametrize("leave_pages", [0, 1], ids=["no-room-for-the-header", "no-room-for-a-chunk"])
def test_a_log_refused_by_a_full_disk_from_its_start_is_named_and_removed_so_a_retry_works(
        tmp_path, trial_log, leave_pages):
    with tmpfs(tmp_path / "full", "4m") as d:      # (room for both logs once the filler is gone)
        filler = fill(d, leave_pages)
        x, r = d / "x.mcap", d / "r.mcap"
        err = one_line_error(rig("trial", *SHORT, "--out", x))
        assert str(x) in err and "No space left on device" in err and "nothing was recorded" in err
        err = one_line_error(rig("resim", trial_log, "-o", r))
        assert str(r) in err and "No space left on device" in err and "nothing was recorded" in err
        assert sorted(p.name for p in d.iterdir()) == ["filler"]     # no empty log blocking a retry
        if leave_pages:
            return
        filler.unlink()
        assert rig("trial", *SHORT, "--out", x).returncode == 0
        assert rig("resim", trial_log, "-o", r).returncode == 0
        assert read_messages(x).count("controller/velocity_cmd") > 100
        assert read_messages(r).count("controller/velocity_cmd") > 100


def test_a_campaign_on_a_full_disk_names_the_folder_and_leaves_no_probe_file(tmp_path):
    src = tmp_path / "tiny.toml"
    src.write_text(textwrap.dedent(TINY))
    with tmpfs(tmp_path / "full", "100k") as d:
        fill(d)
        out = d / "c"
        err = one_line_error(rig("campaign", src, "-o", out, "--workers", "1", "--dashboard", "off", "--quiet"))
        assert str(out) in err and "No space left on device" in err
        assert not out.exists()            # no probe file, and the folder this run made is gone


def test_schema_on_a_full_disk_names_the_file_and_leaves_no_partial_one(tmp_path):
    with tmpfs(tmp_path / "full", "4k") as d:
        out = d / "s"
        err = one_line_error(rig("schema", "--out", out))
        assert "No space left on device" in err
        texts = proto_files()
        named = [name for name in texts if str(out / name) in err]
        assert len(named) == 1, err
        # What is there is whole: a file written completely or not at all, no temporary file.
        for p in out.rglob("*"):
            if p.is_file():
                assert texts[p.relative_to(out).as_posix()] == p.read_text(), p
        assert not (out / named[0]).exists()


def test_report_on_a_full_disk_names_the_file_and_leaves_no_partial_page(tmp_path, trial_log):
    camp = tmp_path / "camp"
    camp.mkdir()
    shutil.copy(trial_log, camp / "t.mcap")
    with tmpfs(tmp_path / "full", "4k") as d:         # the page (several KiB) does not fit
        out = d / "rep"
        err = one_line_error(rig("report", camp, "-o", out))
        assert str(out / "index.html") in err and "No space left on device" in err
        assert not [p for p in out.iterdir()], list(out.iterdir())


def test_resim_into_a_hard_link_of_its_input_is_refused_and_the_input_kept(tmp_path, trial_log):
    src = tmp_path / "in.mcap"
    shutil.copy(trial_log, src)
    hard = tmp_path / "hard.mcap"
    os.link(src, hard)
    before = src.read_bytes()
    err = one_line_error(rig("resim", src, "-o", hard, "--force"))
    assert "must differ from the input log" in err and str(hard) in err
    assert src.read_bytes() == before


def test_an_unwritable_junit_file_is_refused_before_any_trial_runs(tmp_path):
    src = tmp_path / "tiny.toml"
    src.write_text(textwrap.dedent(TINY))
    with tmpfs(tmp_path / "ro", "100k", read_only=True) as d:
        runs = tmp_path / "runs"
        for junit in (d / "j.xml", d / "sub" / "j.xml"):
            p = rig("campaign", src, "-o", runs, "--junit", junit, "--workers", "1", "--dashboard", "off", "--quiet",
                    timeout=120)
            err = one_line_error(p)
            assert f"--junit {junit}" in err and "Read-only file system" in err
            assert not runs.exists()                    # nothing ran, no folder made
