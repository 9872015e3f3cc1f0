"""Logs that plot: per-sample scalar channels derived from the blocks, and log times anchored at
the trial's real start (the simulated time stays in the headers; old logs still read alike)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from mcap.reader import make_reader

from rig.cli.main import main
from rig.core import messages as m
from rig.core.topics import PLOT, TELEMETRY, TRUTH
from rig.logs.mcap import McapRecorder, read_messages
from rig.logs.plot import PlotDeriver
from rig.signals.metrics import concat_blocks

DURATION = 2.0


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    out = tmp_path_factory.mktemp("plot") / "t.mcap"
    before = time.time_ns()
    assert main(["trial", "--duration", str(DURATION), "--camera", "ideal", "--frames", "none", "--out", str(out),
                 "--quiet"]) == 0
    return out, before, time.time_ns()


def raw_messages(path, topic: str):
    """(log time, publish time, decoded message) of one channel, through the mcap library alone."""
    out = []
    with open(path, "rb") as fh:
        for schema, channel, msg in make_reader(fh).iter_messages(topics=["/" + topic]):
            out.append((msg.log_time, msg.publish_time, m.decode(schema.name, msg.data)))
    return out


def test_the_true_error_per_axis_is_a_scalar_channel_at_500_samples_per_second(log):
    path, _, _ = log
    samples = raw_messages(path, "plot/true_error")
    assert len(samples) >= 500 * DURATION                 # the acceptance: >= 500 samples per second
    assert len(samples) == 500 * DURATION                 # the default, log.plot_rate_hz = 500
    stamps = np.array([s.header.stamp_ns for _, _, s in samples])
    assert np.all(np.diff(stamps) == 2_000_000)
    truth = concat_blocks(read_messages(path).messages[TRUTH.name])
    t_ns = np.round(truth.t * 1e9).astype(np.int64)
    idx = np.searchsorted(t_ns, stamps)
    assert np.array_equal(t_ns[idx], stamps)
    ex = np.array([s.x for _, _, s in samples])
    ey = np.array([s.y for _, _, s in samples])
    np.testing.assert_array_equal(ex, truth["target_x"][idx] - truth["mirror_x"][idx])
    np.testing.assert_array_equal(ey, truth["target_y"][idx] - truth["mirror_y"][idx])
    assert np.max(np.abs(ex)) > 1e-5                       # a real error signal, not zeros


def test_angles_prediction_and_drive_are_scalar_channels_too(log):
    path, _, _ = log
    contents = read_messages(path, derived=True)
    for topic in PLOT:
        assert contents.count(topic.name) == 500 * DURATION, topic.name
    tel = concat_blocks(contents.messages[TELEMETRY.name])
    pred = contents.messages["plot/prediction"]
    t = np.array([p.header.stamp_ns for p in pred]) * 1e-9
    np.testing.assert_allclose([p.x for p in pred], np.interp(t, tel.t, tel["rhat_x"]), rtol=0, atol=1e-15)


def test_log_times_start_at_the_real_start_and_headers_keep_the_simulated_time(log):
    path, before, after = log
    samples = raw_messages(path, "plot/true_error")
    log_t0, pub_t0, first = samples[0]
    assert first.header.stamp_ns == 0                      # simulated: t = 0 at the start
    assert before <= log_t0 <= after                       # anchored at when it ran
    assert pub_t0 == log_t0
    offset = log_t0 - first.header.stamp_ns
    for log_t, _, s in samples[::97]:
        assert log_t - s.header.stamp_ns == offset
    md = read_messages(path).metadata["log_time"]
    assert int(md["offset_ns"]) == offset


def test_the_reader_gives_simulated_log_times_for_old_and_new_logs_alike(tmp_path):
    blocks = [m.VelocityCommand(header=m.header(t, i, "c"), vx=0.1) for i, t in enumerate((0, 1_000_000, 2_000_000))]
    for name, offset in (("old", 0), ("new", 1_765_000_000_000_000_000)):
        with McapRecorder(tmp_path / f"{name}.mcap", time_offset_ns=offset) as rec:
            for b in blocks:
                rec.put("controller/velocity_cmd", b, b.header.stamp_ns + 500)
    old, new = read_messages(tmp_path / "old.mcap"), read_messages(tmp_path / "new.mcap")
    assert old.log_times == new.log_times == {"controller/velocity_cmd": [500, 1_000_500, 2_000_500]}
    assert new.log_time_offset_ns == 1_765_000_000_000_000_000 and old.log_time_offset_ns == 0


def test_plot_samples_sit_on_a_fixed_grid_wherever_the_blocks_start():
    def block(t0_ns: int, n: int):
        return m.BenchTruthBlock(header=m.header(t0_ns, 0, "bench"), t0_ns=t0_ns, dt_ns=200_000,
                                 target_x=[float(t0_ns + i * 200_000) for i in range(n)], target_y=[0.0] * n,
                                 mirror_x=[0.0] * n, mirror_y=[0.0] * n)

    def stamps(blocks) -> list[int]:
        d = PlotDeriver(1000.0)
        return [t for b in blocks for topic, t, _ in d.derive(TRUTH.name, b) if topic == "plot/true_error"]

    whole = stamps([block(0, 100)])
    split = stamps([block(0, 37), block(37 * 200_000, 63)])
    assert whole == split == list(range(0, 20_000_000, 1_000_000))


def test_a_plot_rate_of_zero_logs_no_plot_channel(tmp_path):
    out = tmp_path / "t.mcap"
    assert main(["trial", "--duration", "0.5", "--camera", "ideal", "--frames", "none", "--out", str(out),
                 "--quiet", "--set", "log.plot_rate_hz=0"]) == 0
    assert all(read_messages(out, derived=True).count(t.name) == 0 for t in PLOT)


def test_a_plot_rate_of_1_khz_gives_every_controller_tick(tmp_path):
    out = tmp_path / "t.mcap"
    assert main(["trial", "--duration", "0.5", "--camera", "ideal", "--frames", "none", "--out", str(out),
                 "--quiet", "--set", "log.plot_rate_hz=1000"]) == 0
    assert read_messages(out, derived=True).count("plot/prediction") == 500


def test_the_analysis_reads_past_the_plot_channels_unless_asked(log):
    path, _, _ = log
    assert read_messages(path).count("plot/true_error") == 0


@pytest.mark.parametrize("writer", ["thread", "process"])
def test_the_writer_derives_the_plot_messages_a_caller_would_put_after_each_block(tmp_path, writer):
    from rig.logs.writer import open_recorder

    blocks = [m.BenchTruthBlock(header=m.header(k * 20_000_000, k, "bench"), t0_ns=k * 20_000_000, dt_ns=200_000,
                                target_x=[0.001 * i for i in range(100)], target_y=[0.0] * 100,
                                mirror_x=[0.0005 * i for i in range(100)], mirror_y=[1e-4] * 100,
                                drive_x=[0.0] * 100, drive_y=[0.0] * 100) for k in range(3)]
    by_caller, by_writer = tmp_path / "caller.mcap", tmp_path / "writer.mcap"
    deriver = PlotDeriver(500.0)
    with McapRecorder(by_caller) as rec:
        for b in blocks:
            rec.put(TRUTH.name, b, b.t0_ns)
            for topic, t_ns, data in deriver.derive(TRUTH.name, b):
                rec.put_bytes(topic, m.PlotSample, data, t_ns, t_ns)
    rec = open_recorder(writer, by_writer)
    rec.derive_plots(500.0)
    for b in blocks:
        rec.put(TRUTH.name, b, b.t0_ns)
    rec.close()

    def records(path):
        with open(path, "rb") as fh:
            return [(c.topic, msg.log_time, msg.sequence, msg.data) for _, c, msg in make_reader(fh).iter_messages()]

    assert records(by_writer) == records(by_caller)
    assert sum(topic == "/plot/true_error" for topic, *_ in records(by_writer)) == 30
