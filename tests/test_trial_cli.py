"""`rig trial` end to end, through the same entry point a user types."""

from __future__ import annotations

import json

import pytest
from mcap.reader import make_reader

from rig.cli.main import main
from rig.core import messages as m
from rig.core.topics import ALL
from rig.logs.mcap import read_messages


@pytest.fixture(scope="module")
def trial_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("trial") / "trial.mcap"
    rc = main(["trial", "--controller", "dccc", "--waveform", "sine", "--freq", "1", "--amplitude", "1mrad",
               "--duration", "3", "--out", str(out), "--quiet"])
    assert rc == 0
    return out


def test_trial_log_reads_back_in_full_with_a_schema_for_every_message_type(trial_log):
    with open(trial_log, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        n = sum(1 for _ in reader.iter_messages())
    assert n == sum(summary.statistics.channel_message_counts.values()) > 0
    topics = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    for topic in ALL:
        assert topic.channel in topics, f"no channel for {topic.name}"
        schema = topics[topic.channel]
        assert schema.encoding == "protobuf" and schema.name == m.schema_name(topic.cls)
        assert len(schema.data) > 0


def test_trial_log_holds_every_frame_and_decodes_them_as_foxglove_raw_images(trial_log):
    log = read_messages(trial_log)
    frames = log.messages["camera/frame"]
    assert len(frames) == 3 * 50
    # The default: a 64x64 crop around the spot every frame, a whole frame every second (the first too).
    whole = [i for i, f in enumerate(frames) if (f.width, f.height) == (640, 480)]
    assert whole == [0, 50, 100]
    f = frames[50]
    assert (f.width, f.height, f.encoding, f.step) == (640, 480, "mono8", 640) and len(f.data) == 640 * 480
    assert (f.roi_x, f.roi_y) == (0, 0)
    crop = frames[10]
    assert (crop.width, crop.height, crop.step, crop.sensor_width) == (64, 64, 64, 640) and len(crop.data) == 64 * 64
    assert 0 < crop.roi_x < 640 - 64 and 0 < crop.roi_y < 480 - 64
    assert [fr.header.seq for fr in frames] == list(range(len(frames)))
    assert log.count("camera/boresight") == 150
    assert log.count("controller/velocity_cmd") == 3000
    assert log.warning is None and log.undecodable == 0


def test_trial_log_records_config_seed_version_and_git_revision(trial_log):
    md = read_messages(trial_log).metadata
    cfg = json.loads(md["trial"]["config_json"])
    assert cfg["controller"]["kind"] == "dccc" and md["trial"]["seed"] == "1"
    assert md["provenance"]["version"] and md["provenance"]["git_revision"]
    assert json.loads(md["trial"]["stimulus_hz"]) == [1.0]
    # ... and the BLAS kernels that rounded its design (this machine's: the same environment)
    import scipy.linalg  # noqa: F401  (loaded, as in the trial: its OpenBLAS is named too)

    from rig.core.provenance import blas_kernels
    assert md["provenance"]["blas"] == blas_kernels()


def test_trial_prints_rms_peak_and_etf_per_axis(tmp_path, capsys):
    assert main(["trial", "--duration", "3", "--camera", "ideal", "--out", str(tmp_path / "t.mcap")]) == 0
    out = capsys.readouterr().out
    assert "ETF at 1 Hz" in out
    rows = [line.split() for line in out.splitlines() if line.strip().startswith(("x ", "y "))]
    assert len(rows) == 2 and all(float(r[3]) == pytest.approx(-23.5, abs=1.0) for r in rows)


@pytest.mark.parametrize("argv,needle", [
    (["--controller", "pid"], "unknown controller"),
    (["--controller-rate", "-5"], "rate_hz must be > 0"),
    (["--cp", "2500", "--controller", "sp"], "unstable gains"),
    (["--waveform", "square"], "waveform"),
    (["--amplitude", "lots"], "amplitude"),
    (["--set", "bench.no_such_key=1"], "unknown key"),
    # beyond the bench's physical range (issue 10)
    (["--amplitude", "5rad"], "beyond the bench's tracking range"),
    (["--amplitude", "1e9mrad"], "beyond the bench's tracking range"),
    (["--set", "servo.drive_limit=1e9"], "exceeds the motor driver's limit"),
    (["--set", "bench.drive_limit=1e9"], "bench.drive_limit must be <= 10"),
    (["--set", "servo.angle_limit=0.045"], "inside the bench's limit switch"),
    (["--amplitude", "20mrad", "--freq", "10"], "faster than the servo's rate limit"),
    (["--fault", "bogus@1"], "unknown fault kind 'bogus'"),
    (["--fault", "frame_drop"], "KIND@T"),
    (["--fault", "frame_drop@5"], "not before the trial ends"),
    (["--fault", "frame_drop@0.5:-1"], "duration must be > 0"),
    (["--fault", "frame_drop@0.5,q=1"], "unknown parameter 'q'"),
    (["--fault", "frame_drop@0.5,p=2"], "probability"),
    (["--fault", "stall@0.5"], "missing parameter node"),
    (["--fault", "stall@0.5,node=camera", "--camera", "ideal"], "no camera node"),
])
def test_bad_config_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, argv, needle):
    out = tmp_path / "t.mcap"
    rc = main(["trial", "--duration", "1", "--out", str(out), *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and not out.exists()
    assert err.startswith("rig: error:") and needle in err and len(err.splitlines()) == 1


def test_existing_output_is_not_overwritten_without_force(tmp_path, capsys):
    out = tmp_path / "t.mcap"
    out.write_bytes(b"keep")
    assert main(["trial", "--duration", "1", "--out", str(out)]) == 2
    assert out.read_bytes() == b"keep"


def test_frames_can_be_decimated_and_cropped(tmp_path):
    out = tmp_path / "t.mcap"
    assert main(["trial", "--duration", "2", "--out", str(out), "--frame-decimation", "5", "--frame-crop", "48",
                 "--full-frame-every", "0", "--quiet"]) == 0
    frames = read_messages(out).messages["camera/frame"]
    assert len(frames) == 20 and {(f.width, f.height) for f in frames} == {(48, 48)}
    assert all(f.sensor_width == 640 for f in frames)


def test_every_frame_is_logged_whole_with_frame_crop_0(tmp_path):
    out = tmp_path / "t.mcap"
    assert main(["trial", "--duration", "0.5", "--out", str(out), "--frame-crop", "0", "--quiet"]) == 0
    frames = read_messages(out).messages["camera/frame"]
    assert len(frames) == 25 and {(f.width, f.height, len(f.data)) for f in frames} == {(640, 480, 640 * 480)}


def test_a_whole_frame_is_logged_as_often_as_full_frame_every_says(tmp_path):
    out = tmp_path / "t.mcap"
    assert main(["trial", "--duration", "2", "--out", str(out), "--full-frame-every", "0.5", "--quiet"]) == 0
    frames = read_messages(out).messages["camera/frame"]
    whole = [f.header.stamp_ns for f in frames if f.width == 640]
    assert whole == [0, 500_000_000, 1_000_000_000, 1_500_000_000]


def test_a_1_khz_velocity_loop_logs_one_cycle_per_period_with_nothing_rejected(tmp_path):
    """servo.rate_hz = 1000 below the 5 kHz physics (the distributed rig's setting, compared
    in-process): the servo samples the gyro at its own rate, and every message reads back."""
    out = tmp_path / "servo1k.mcap"
    assert main(["trial", "--duration", "1", "--set", "servo.rate_hz=1000", "--frames", "none", "--quiet",
                 "--out", str(out)]) == 0
    log = read_messages(out)
    assert log.undecodable == 0 and not log.truncated
    t0 = [b.t0_ns for b in log.messages["servo/motor"]]
    n = sum(len(b.drive_x) for b in log.messages["servo/motor"])
    assert t0 == sorted(t0) and t0[0] >= 0 and 990 <= n <= 1001, (t0[:3], n)
