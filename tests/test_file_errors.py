"""File-system problems on the command line: one line ``rig: error: ...``, no traceback.

A full disk and the file size limit (``ulimit -f``) mid-trial stop the in-process trial at once:
exit 3 and an aborted verdict (the trial did not do what it was asked); the log is sealed at its
last complete chunk and reads back. A read-only folder is refused before anything runs (exit 2). The full
and read-only file systems are tmpfs mounts the test makes (root only; skipped elsewhere).
"""

from __future__ import annotations

import contextlib
import os
import re
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from rig.logs.mcap import read_messages

TRIAL = ["--duration", "30", "--frames", "none", "--camera", "ideal", "--quiet"]


def rig(*argv, limit_fsize: int | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    def limits():
        if limit_fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_fsize, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
    return subprocess.run([sys.executable, "-m", "rig.cli", *map(str, argv)], capture_output=True, text=True,
                          timeout=timeout, preexec_fn=limits)


def stopped_mid_trial(p: subprocess.CompletedProcess) -> str:
    """A trial stopped by its log: one error line, and the aborted verdict as its last line."""
    assert p.returncode == 3, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr and p.stderr.startswith("rig: error: ") and p.stderr.count("\n") == 1, p.stderr
    assert p.stdout.splitlines()[-1].startswith("verdict: aborted: the log could not be written ("), p.stdout
    return p.stderr


def one_line_error(p: subprocess.CompletedProcess) -> str:
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr and p.stderr.startswith("rig: error: ") and p.stderr.count("\n") == 1, p.stderr
    return p.stderr


@contextlib.contextmanager
def tmpfs(path: Path, size: str, read_only: bool = False):
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    path.mkdir()
    opts = f"size={size}" + (",ro" if read_only else "")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def test_a_full_disk_stops_the_trial_at_once_and_keeps_everything_before_it(tmp_path):
    with tmpfs(tmp_path / "full", "400k") as d:
        p = rig("trial", *TRIAL, "--out", d / "t.mcap")
        err = stopped_mid_trial(p)
        assert "the trial stopped" in err and "No space left on device" in err and "safe in it" in err
        safe = int(re.search(r"(\d+) messages up to log time", err).group(1))
        log = read_messages(d / "t.mcap", derived=True)     # (the plot channels too)
    # Everything the error calls safe reads back, gap-free, from t = 0.
    assert sum(log.count(t) for t in log.messages) == safe > 100
    cmds = log.messages["controller/velocity_cmd"]
    assert [c.header.seq for c in cmds] == list(range(len(cmds)))
    assert "No space left on device" in log.warning and "were not written" in log.warning


def test_the_file_size_limit_stops_the_trial_at_once(tmp_path):
    out = tmp_path / "t.mcap"
    err = stopped_mid_trial(rig("trial", *TRIAL, "--out", out, limit_fsize=300_000))
    assert "File too large" in err
    assert read_messages(out).count("controller/velocity_cmd") > 100


def test_force_onto_a_log_replaces_it_only_once_the_new_log_is_whole(tmp_path):
    out = tmp_path / "t.mcap"
    short = ["--duration", "1", "--frames", "none", "--camera", "ideal", "--quiet"]
    assert rig("trial", *short, "--out", out).returncode == 0
    old = out.read_bytes()
    # The new log cannot be written whole (the file size limit): the old one stays as it was,
    # the new one's part beside it, readable.
    err = stopped_mid_trial(rig("trial", *TRIAL, "--out", out, "--force", limit_fsize=300_000))
    assert "File too large" in err and f"{out} (the log --force was to replace) is kept as it was" in err
    assert out.read_bytes() == old
    part = tmp_path / "t.mcap.part"
    assert read_messages(part).count("controller/velocity_cmd") > 100
    # Written whole, it replaces the old one, and nothing is left beside it.
    p = rig("trial", *short, "--seed", "7", "--out", out, "--force")
    assert p.returncode == 0 and f"-> {out}" in p.stdout, p.stderr
    assert out.read_bytes() != old and sorted(x.name for x in tmp_path.iterdir()) == ["t.mcap"]


def test_force_through_a_link_replaces_the_log_it_points_to_and_keeps_the_link(tmp_path):
    (tmp_path / "runs").mkdir()
    log, link = tmp_path / "runs" / "a.mcap", tmp_path / "latest.mcap"
    short = ["--duration", "1", "--frames", "none", "--camera", "ideal", "--quiet"]
    assert rig("trial", *short, "--out", log).returncode == 0
    old = log.read_bytes()
    link.symlink_to(log)
    assert rig("trial", *short, "--seed", "7", "--out", link, "--force").returncode == 0
    assert link.is_symlink() and link.resolve() == log and log.read_bytes() != old
    assert sorted(p.name for p in log.parent.iterdir()) == ["a.mcap"]


def test_force_onto_a_fifo_or_a_device_is_refused_in_one_line(tmp_path):
    fifo = tmp_path / "fifo.mcap"
    os.mkfifo(fifo)
    short = ["--duration", "1", "--frames", "none", "--camera", "ideal", "--quiet"]
    assert "is not a regular file" in one_line_error(rig("trial", *short, "--out", fifo, "--force"))
    assert "is not a regular file" in one_line_error(rig("trial", *short, "--out", "/dev/null", "--force"))
    assert os.path.exists("/dev/null") and fifo.exists() and not fifo.is_file()


def test_a_log_that_cannot_replace_the_old_one_keeps_the_verdict_and_says_where_it_is(tmp_path, monkeypatch, capsys):
    import errno
    import importlib

    cli = importlib.import_module("rig.cli.main")
    out = tmp_path / "t.mcap"
    out.write_bytes(b"an older trial's log")
    real = os.replace

    def busy(src, dst):            # what a bind-mounted file gives (Device or resource busy)
        if Path(dst) == out:
            raise OSError(errno.EBUSY, os.strerror(errno.EBUSY), str(src))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", busy)
    rc = cli.main(["trial", "--duration", "1", "--frames", "none", "--camera", "ideal", "--quiet", "--out", str(out),
                   "--force"])
    last = capsys.readouterr().out.splitlines()[-1]
    assert rc == 5 and last.startswith(f"verdict: completed, not as asked: {out} could not be replaced ("), last
    assert last.endswith(f"this trial's log is {out}.part")
    assert out.read_bytes() == b"an older trial's log" and read_messages(Path(f"{out}.part")).count("servo/motor") > 0


def test_free_name_never_takes_a_name_in_use(tmp_path):
    from rig.cli.main import _free_name

    kept = tmp_path / "t.mcap.replaced"
    assert _free_name(kept) == kept
    kept.write_bytes(b"kept before")
    (tmp_path / "t.mcap.replaced.1").symlink_to(tmp_path / "nowhere")       # a dangling link is in use too
    assert _free_name(kept) == tmp_path / "t.mcap.replaced.2"


def test_a_read_only_folder_is_refused_before_the_trial_runs(tmp_path):
    with tmpfs(tmp_path / "ro", "100k", read_only=True) as d:
        assert "Read-only file system" in one_line_error(rig("trial", *TRIAL, "--out", d / "t.mcap"))
        assert "Read-only file system" in one_line_error(rig("campaign", "example", "-o", d))
        assert "Read-only file system" in one_line_error(rig("campaign", "example", "-o", d / "sub"))
        (tmp_path / "index.json").write_text("{}")      # a campaign to report on, so the output is checked
        assert "Read-only file system" in one_line_error(rig("report", tmp_path, "-o", d / "report"))


def test_proc_and_a_directory_as_output_are_one_line_errors(tmp_path):
    one_line_error(rig("trial", *TRIAL, "--out", "/proc/x.mcap"))
    one_line_error(rig("trial", *TRIAL, "--out", tmp_path, "--force"))
    one_line_error(rig("report", tmp_path, "-o", "/proc/x"))


def test_a_binary_file_as_campaign_or_config_is_one_line(tmp_path):
    binary = tmp_path / "bin.toml"
    binary.write_bytes(bytes(range(256)) * 8)
    assert "not a UTF-8 text" in one_line_error(rig("campaign", binary))
    assert "not a UTF-8 text" in one_line_error(rig("trial", "--config", binary, "--no-log"))
    assert "not a UTF-8 text" in one_line_error(rig("campaign", binary, "--list"))
