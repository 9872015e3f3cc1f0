"""The rough edges a new user hits, through the CLI: `rig design`, `--version`, `rig info`,
`rig schema`, `rig campaign --junit`, and bad input that must be one line and a non-zero exit."""

from __future__ import annotations

import fcntl
import json
import os
import pty
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from rig.cli.main import main
from rig.core import messages as m
from tests.conftest import one_error_line

ROOT = Path(__file__).resolve().parents[1]
F_SETPIPE_SZ = 1031        # Linux fcntl: set a pipe's capacity


def rig(*argv: str, **kw) -> subprocess.CompletedProcess:
    """The real `rig` entry point in a subprocess (exit status, stdout, stderr)."""
    return subprocess.run([sys.executable, "-m", "rig.cli", *argv], capture_output=True, text=True, cwd=kw.pop("cwd", None),
                          timeout=600, **kw)


@pytest.fixture(scope="module")
def chirp_log(tmp_path_factory):
    """A short chirp trial (ideal camera, no frames): its analysis JSON is long (H1 curves)."""
    out = tmp_path_factory.mktemp("ux") / "chirp.mcap"
    assert main(["trial", "--waveform", "chirp", "--f0", "0.5", "--f1", "5", "--amplitude", "1mrad", "--camera", "ideal", "--frames", "none",
                 "--duration", "4", "--out", str(out), "--quiet"]) == 0
    return out


# ----------------------------------------------------------------------------- rig design

def test_rig_design_prints_gains_margins_and_the_etf_at_the_asked_frequencies(capsys):
    assert main(["design", "--controller", "dccc", "--freqs-out", "0.5,2"]) == 0
    out = capsys.readouterr().out
    assert "controller dccc at 1000 Hz: C_p = 50" in out and "PM" in out and "spectral radius" in out
    rows = [ln.split() for ln in out.splitlines() if ln.strip() and ln.split()[0] in ("0.5", "2")]
    assert [r[0] for r in rows] == ["0.5", "2"]
    assert float(rows[0][1]) == pytest.approx(-40.8, abs=0.1)      # README's table: DCCC at 0.5 Hz


def test_rig_design_defaults_to_the_readme_frequencies_and_takes_the_trial_options(capsys):
    # --freqs (a trial option, multisine lines) and --freqs-out (what to print) are different options.
    assert main(["design", "--controller", "sp", "--waveform", "multisine", "--freqs", "0.1,0.5",
                 "--amplitude", "1mrad"]) == 0
    out = capsys.readouterr().out
    assert [ln.split()[0] for ln in out.splitlines()[-7:]] == ["0.1", "0.2", "0.5", "1", "2", "5", "10"]


@pytest.mark.parametrize("freqs", ["a,b", "0,1", "-1"])
def test_rig_design_refuses_bad_frequencies_in_one_line(freqs):
    r = rig("design", "--freqs-out", freqs)
    assert r.returncode == 2 and r.stdout == ""
    assert "--freqs-out" in one_error_line(r.stderr)


# ----------------------------------------------------------------------------- --version

def test_version_names_the_package_version_and_the_git_revision():
    from rig.core.provenance import package_version

    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    r = rig("--version")
    assert r.returncode == 0 and r.stderr == ""
    assert r.stdout.startswith(f"rig (pts-rig) {package_version()}, git {head or 'unknown'}")


# ----------------------------------------------------------------------------- bad input

def test_replay_with_a_speed_that_is_no_number_is_one_line_and_exit_2(chirp_log):
    r = rig("replay", str(chirp_log), "--speed", "fast")
    assert r.returncode == 2
    assert "--speed" in one_error_line(r.stderr) and "'fast'" in r.stderr


@pytest.mark.parametrize(("text", "speed"), [("max", None), ("0", None), ("0.0", None), ("0x", None), ("1", 1.0),
                                             ("10x", 10.0), (" 2.5 ", 2.5)])
def test_a_replay_speed_of_zero_in_any_spelling_means_as_fast_as_it_goes(text, speed):
    from rig.cli.common import parse_speed

    assert parse_speed(text) == speed


@pytest.mark.parametrize("text", ["-1", "inf", "nan", "", "x"])
def test_a_replay_speed_below_zero_or_not_finite_is_refused(text):
    from rig.cli.common import parse_speed
    from rig.core.config import ConfigError

    with pytest.raises(ConfigError, match="--speed must be a number > 0"):
        parse_speed(text)


def test_replay_of_a_missing_file_is_one_line_and_exit_2(tmp_path):
    r = rig("replay", str(tmp_path / "nope.mcap"))
    assert r.returncode == 2 and "no such file" in one_error_line(r.stderr).lower()


def test_analyze_json_into_a_pipe_closed_early_stops_quietly(chirp_log, tmp_path):
    # `rig analyze --json ... | head -c 100`: the reader leaves after 100 bytes. The pipe is made
    # small (one page) before rig starts, and the output is several pages, so a write after the
    # reader left must fail: deterministic, whatever the machine's speed.
    read_end, write_end = os.pipe()
    fcntl.fcntl(write_end, F_SETPIPE_SZ, 4096)
    err = tmp_path / "err"
    with open(err, "w") as err_fh:
        proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "analyze", "--json", *[str(chirp_log)] * 4],
                                stdout=write_end, stderr=err_fh)
    os.close(write_end)
    head = os.read(read_end, 100)
    os.close(read_end)
    rc = proc.wait(timeout=600)
    assert head.startswith(b"{")
    assert "Traceback" not in err.read_text() and "BrokenPipe" not in err.read_text(), err.read_text()
    assert rc == 141       # as a shell tool killed by SIGPIPE


def test_report_of_a_folder_that_is_no_campaign_is_one_line_and_exit_2(tmp_path):
    (tmp_path / "notes.txt").write_text("no logs here")
    r = rig("report", str(tmp_path))
    assert r.returncode == 2
    assert "no campaign here" in one_error_line(r.stderr)
    assert not (tmp_path / "report").exists()


def test_a_file_system_problem_is_one_line_and_exit_2(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = rig("trial", "--duration", "0.2", "--camera", "ideal", "--frames", "none", "--out", str(blocker / "t.mcap"))
    assert r.returncode == 2 and str(blocker) in one_error_line(r.stderr)


# ----------------------------------------------------------------------------- progress

def test_progress_is_drawn_on_a_terminal_and_silent_in_a_pipe(tmp_path):
    argv = [sys.executable, "-m", "rig.cli", "trial", "--duration", "5", "--camera", "ideal", "--frames", "none",
            "--no-log"]
    piped = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert piped.returncode == 0 and piped.stderr == ""
    master, slave = pty.openpty()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:          # the pty closes when the process exits
            break
        if not data:
            break
        chunks.append(data)
    assert proc.wait(timeout=600) == 0
    os.close(master)
    tty = b"".join(chunks).decode(errors="replace")
    assert "simulated: 5/5 s" in tty and "\r" in tty


# ----------------------------------------------------------------------------- rig info

def test_info_describes_the_trial_its_channels_and_its_integrity(chirp_log):
    r = rig("info", str(chirp_log))
    assert r.returncode == 0 and r.stderr == "", r.stderr
    out = r.stdout
    assert "trial:      dccc, x: chirp" in out and "4 s" in out and "ideal camera" in out
    assert "finished:   yes" in out and "dropped:    0" in out and "faults:     0" in out
    assert "duration:   4.000 s" in out
    assert "software:   pts-rig" in out and "UTC (simulated time in the headers)" in out
    rows = {ln.split()[0]: ln.split() for ln in out.splitlines() if ln.startswith("  /")}
    assert rows["/plot/true_error"][1] == "rig.PlotSample" and int(rows["/plot/true_error"][2]) == 2000
    assert int(rows["/controller/velocity_cmd"][2]) == 4000


def test_info_of_a_truncated_log_warns_in_one_line_and_describes_what_is_left(chirp_log, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = chirp_log.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    r = rig("info", str(cut))
    assert r.returncode == 0
    warnings = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(warnings) == 1 and warnings[0].startswith("rig: warning: ") and "Traceback" not in r.stderr
    assert "finished:   NO" in r.stdout and "/plot/true_error" in r.stdout and "trial:      dccc" in r.stdout


def test_info_of_a_file_that_is_no_mcap_exits_1_in_one_line(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all")
    r = rig("info", str(junk))
    assert r.returncode == 1 and r.stdout == ""
    assert "nothing readable" in one_error_line(r.stderr)


def test_info_of_a_missing_file_is_exit_2(tmp_path):
    r = rig("info", str(tmp_path / "nope.mcap"))
    assert r.returncode == 2 and "no such file" in one_error_line(r.stderr).lower()


@pytest.mark.parametrize("argv", [["info"], ["resim", "--open-loop"]])
def test_a_directory_given_as_a_trial_log_is_named_a_directory_in_one_line(tmp_path, argv):
    r = rig(*argv, str(tmp_path))
    assert r.returncode == 2 and "is a directory, not a trial log" in one_error_line(r.stderr)


# ----------------------------------------------------------------------------- rig schema

def _our_fields() -> dict[str, list[tuple[str, int, str]]]:
    out = {}
    for fd in m.file_descriptors():
        if fd.name.startswith("google/"):
            continue
        for msg in fd.message_type:
            out[f"{fd.package}.{msg.name}"] = [(f.name, f.number, f.type_name.lstrip(".") or str(f.type))
                                               for f in msg.field]
    return out


def test_schema_writes_proto_files_that_parse_back_to_the_same_messages(tmp_path):
    from proto_schema_parser import ast
    from proto_schema_parser.parser import Parser

    r = rig("schema", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    files = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*.proto"))
    assert files == ["foxglove/RawImage.proto", "rig/messages.proto"]
    ours = _our_fields()
    parsed = {}
    for name in files:
        tree = Parser().parse((tmp_path / name).read_text())
        pkg = next(e.name for e in tree.file_elements if isinstance(e, ast.Package))
        for e in tree.file_elements:
            if isinstance(e, ast.Message):
                parsed[f"{pkg}.{e.name}"] = [(f.name, f.number) for f in e.elements if isinstance(f, ast.Field)]
    assert parsed == {k: [(n, i) for n, i, _ in v] for k, v in ours.items()}
    assert "message PlotSample" in (tmp_path / "rig/messages.proto").read_text()


def test_protoc_compiles_the_exported_schema_to_the_rigs_descriptors(tmp_path):
    protoc = pytest.importorskip("grpc_tools.protoc", reason="grpcio-tools (protoc) not installed")
    from google.protobuf import descriptor_pb2

    assert main(["schema", "--out", str(tmp_path)]) == 0
    include = Path(protoc.__file__).parent / "_proto"      # google/protobuf/timestamp.proto
    out = tmp_path / "set.pb"
    rc = protoc.main(["protoc", f"-I{tmp_path}", f"-I{include}", f"--descriptor_set_out={out}",
                      "rig/messages.proto", "foxglove/RawImage.proto"])
    assert rc == 0
    fds = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes())
    compiled = {f"{fd.package}.{msg.name}": [(f.name, f.number, f.type_name.lstrip(".") or str(f.type))
                                             for f in msg.field]
                for fd in fds.file for msg in fd.message_type}
    assert compiled == _our_fields()


def test_schema_into_a_path_that_is_a_file_is_one_line_and_exit_2(tmp_path):
    f = tmp_path / "f"
    f.write_text("x")
    r = rig("schema", "--out", str(f))
    assert r.returncode == 2 and "not a directory" in one_error_line(r.stderr)


# ----------------------------------------------------------------------------- campaign --junit

CAMPAIGN = """
[campaign]
name = "ci"

[base]
settle_s = 0.5
log.frames = "none"
bench.camera.backend = "ideal"

[[group]]
name = "g"
controllers = ["sp", "dccc"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, duration_s = 1.5}]

[[group]]
name = "r"
controllers = ["sp"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, duration_s = 1.5}]
variants = [{label = "bad", controller = {cp = 4000.0}, expect = "refused"}]

[[group]]
name = "h"
controllers = ["dccc"]
waveforms = [{name = "sine", amplitude = "1mrad", freq = 1, duration_s = 1.5}]

[[criteria]]
group = "g"
metric = "rms_urad"
max = 100

[[criteria]]
group = "g"
controller = "dccc"
freq = 1
metric = "etf_db"
min = -30
max = -20
"""


def test_campaign_junit_has_a_case_per_trial_and_check_with_value_and_limit_and_both_name_the_software(tmp_path):
    src = tmp_path / "ci.toml"
    src.write_text(textwrap.dedent(CAMPAIGN))
    junit = tmp_path / "ci" / "junit.xml"
    r = rig("campaign", str(src), "-o", str(tmp_path / "runs"), "--junit", str(junit), "--quiet")
    assert r.returncode == 1, r.stderr            # sp's rms is over 100 urad: a failure, named
    suite = ET.parse(junit).getroot().find("testsuite")
    cases = suite.findall("testcase")
    by = {(c.get("classname"), c.get("name")): c for c in cases}
    # sp: rms x, y (fail); dccc: rms x, y, etf x, y (pass); the refused trial; h: no criterion.
    assert len(cases) == 2 + 4 + 1 + 1 and suite.get("tests") == "8" and suite.get("failures") == "2"
    sp = by[("ci.g-sp-sine1hz-s1", "criterion 0: rms_urad <= 100 [group=g] [x]")]
    props = {p.get("name"): p.get("value") for p in sp.find("properties")}
    assert props["max"] == "100" and float(props["value"]) > 100 and props["metric"] == "rms_urad"
    assert "limit <= 100" in sp.find("failure").get("message")
    etf = by[("ci.g-dccc-sine1hz-s1", "criterion 1: etf_db at 1 Hz >= -30 and <= -20 [controller=dccc, group=g] [x 1 Hz]")]
    eprops = {p.get("name"): p.get("value") for p in etf.find("properties")}
    assert etf.find("failure") is None and -30 <= float(eprops["value"]) <= -20
    assert eprops["min"] == "-30" and eprops["max"] == "-20"
    assert ("ci.r-sp-sine1hz-bad-s1", "refused as expected") in by
    assert ("ci.h-dccc-sine1hz-s1", "trial completes") in by
    sprops = {p.get("name"): p.get("value") for p in suite.find("properties")}
    assert {"version", "git_revision", "python", "host"} <= set(sprops)
    # The campaign's index identifies the software and the machine too.
    prov = json.loads((tmp_path / "runs" / "index.json").read_text())["provenance"]
    from rig.core.provenance import git_revision, package_version

    assert prov["version"] == package_version() and prov["git_revision"] == git_revision()
    assert prov["python"] == sys.version.split()[0] and prov["host"] and int(prov["cpus"]) >= 1


def test_junit_into_a_directory_is_one_line_and_exit_2_before_anything_runs(tmp_path):
    src = tmp_path / "ci.toml"
    src.write_text(textwrap.dedent(CAMPAIGN))
    r = rig("campaign", str(src), "-o", str(tmp_path / "runs"), "--junit", str(tmp_path))
    assert r.returncode == 2 and "--junit" in one_error_line(r.stderr)
    assert not (tmp_path / "runs").exists()


# ----------------------------------------------------------------------------- bad input, one line

def test_analyze_refuses_a_settle_time_that_is_not_a_finite_number(tmp_path):
    log = tmp_path / "t.mcap"
    assert main(["trial", "--camera", "ideal", "--frames", "none", "--duration", "1", "--out", str(log), "--quiet"]) == 0
    for bad in ("inf", "nan", "-1"):
        r = rig("analyze", str(log), "--settle", bad)
        assert r.returncode == 2 and "--settle must be a finite number of seconds >= 0" in one_error_line(r.stderr)


@pytest.mark.parametrize("argv,needle", [
    (["trial", "--no-log", "--duration", "1e9"], "duration_s must be <= 86400 s"),
    (["design", "--duration", "1e9"], "duration_s must be <= 86400 s"),
    (["trial", "--no-log", "--duration", "1", "--set", "waveform.params=3"], "waveform.params must be a table"),
])
def test_a_huge_duration_or_a_non_table_waveform_params_is_one_line(argv, needle):
    r = rig(*argv)
    assert r.returncode == 2 and needle in one_error_line(r.stderr)


@pytest.mark.parametrize("waveform", [["--waveform", "chirp", "--f0", "0.5", "--f1", "2"],
                                      ["--waveform", "multisine", "--freqs", "0.5,1"]])
def test_the_documented_default_amplitude_applies_to_every_waveform_with_one(waveform, tmp_path):
    log = tmp_path / "w.mcap"
    assert main(["trial", *waveform, "--camera", "ideal", "--frames", "none", "--duration", "1", "--out", str(log),
                 "--quiet"]) == 0
    from mcap.reader import make_reader

    with open(log, "rb") as f:
        trial = next(md.metadata for md in make_reader(f).iter_metadata() if md.name == "trial")
    assert json.loads(trial["config_json"])["waveform"]["params"]["amplitude"] == "1mrad"


def test_a_device_or_fifo_given_as_a_log_is_named_as_such(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    for argv in (["info", "/dev/null"], ["analyze", "/dev/null"], ["info", str(fifo)], ["analyze", str(fifo)]):
        r = rig(*argv)
        assert r.returncode == 2 and "is not a regular file" in one_error_line(r.stderr), argv


def test_an_output_under_a_file_names_the_file_in_the_way(tmp_path):
    (tmp_path / "good.mcap").write_bytes(b"x")
    r = rig("trial", "--camera", "ideal", "--frames", "none", "--duration", "1", "--out", str(tmp_path / "good.mcap" / "x.mcap"))
    assert r.returncode == 2 and f"{tmp_path / 'good.mcap'} is a file, not a folder" in one_error_line(r.stderr)


def test_analyze_of_an_empty_log_prints_no_empty_table(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    r = rig("analyze", str(empty))
    assert r.returncode == 1 and r.stdout.strip() == "" and "nothing readable in this log" in r.stderr


def test_campaign_help_names_every_built_in_campaign():
    from rig.campaigns.campaign import builtin_campaigns

    text = " ".join(rig("campaign", "--help").stdout.split())
    assert [name for name in builtin_campaigns() if f"{name} (" not in text] == []


@pytest.mark.parametrize("given,needs", [(["--live-wait"], "--live"), (["--live-port", "9999"], "--live"),
                                         (["--live-speed", "4"], "--live"), (["--attach"], "--distributed"),
                                         (["--log-dir", "logs"], "--distributed"), (["--rig", "lab"], "--attach")])
def test_a_trial_option_given_without_the_one_it_needs_is_one_line_not_ignored(given, needs, tmp_path):
    r = rig("trial", "--no-log", "--duration", "1", "--camera", "ideal", *given, cwd=tmp_path)
    assert r.returncode == 2 and f"has no effect without {needs}" in one_error_line(r.stderr)
