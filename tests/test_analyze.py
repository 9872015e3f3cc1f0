"""`rig analyze`: exact on constructed logs, H1 curves from a chirp, damaged logs without tracebacks."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rig.analysis.analyze import analyze_path
from rig.cli.main import main
from rig.control.sampled import lifted_loop
from rig.core import messages as m
from rig.core.topics import ALL, BORESIGHT, EVENTS, TELEMETRY, TRUTH, VELOCITY_CMD
from rig.logs.mcap import McapRecorder
from rig.runners.trial import prepare, run_trial
from tests.conftest import trial_cfg

FS = 5000          # truth samples per second
BLOCK = 100        # samples per truth block
A = 1e-3           # target amplitude, rad
FX, GX, PX = 0.5, -30.0, 60.0      # x: 0.5 Hz, E/R = -30 dB at +60 deg
FY, GY, PY = 2.0, 3.0, -120.0      # y: 2 Hz, E/R = +3 dB at -120 deg
DELAY = 0.020      # r lags the target by this much in the constructed telemetry
DURATION, SETTLE = 5.0, 1.0


def _blocks(cls, topic, source, t, dt_ns, n, **signals):
    out = []
    for seq, i in enumerate(range(0, t.size, n)):
        t0 = int(round(t[i] * 1e9))
        msg = cls(header=m.header(t0, seq, source), t0_ns=t0, dt_ns=dt_ns)
        for name, values in signals.items():
            getattr(msg, name).extend(values[i:i + n].tolist())
        out.append((t0, topic, msg))
    return out


def write_constructed_log(path, drop_cmd_seq=(1234, 1235, 1236)):
    """A log with a known error/target ratio per axis, a lagging r, 20 ms frames and three lost commands."""
    t = np.arange(int(DURATION * FS)) / FS
    rx, ry = A * np.sin(2 * np.pi * FX * t), A * np.sin(2 * np.pi * FY * t)
    ex = A * 10 ** (GX / 20) * np.sin(2 * np.pi * FX * t + math.radians(PX))
    ey = A * 10 ** (GY / 20) * np.sin(2 * np.pi * FY * t + math.radians(PY))
    msgs = _blocks(m.BenchTruthBlock, TRUTH.name, "bench", t, 200_000, BLOCK, target_x=rx, target_y=ry,
                   mirror_x=rx - ex, mirror_y=ry - ey)
    tc = np.arange(int(DURATION * 1000)) / 1000
    tel = {name: np.zeros(tc.size) for name in m.TELEMETRY_SIGNALS}
    for ax, f in (("x", FX), ("y", FY)):
        tel[f"r_{ax}"] = A * np.sin(2 * np.pi * f * (tc - DELAY))
        tel[f"rhat_{ax}"] = A * np.sin(2 * np.pi * f * tc)
    msgs += _blocks(m.ControllerTelemetryBlock, TELEMETRY.name, "controller", tc, 1_000_000, 20, **tel)
    for k in range(int(DURATION * 50)):
        stamp = k * 20_000_000
        msgs.append((stamp + 20_000_000, BORESIGHT.name, m.BoresightError(
            header=m.header(stamp, k, "bench.ideal_camera"), status=0, frame_seq=k, available_ns=stamp + 20_000_000)))
    for k in range(tc.size):
        if k not in drop_cmd_seq:
            msgs.append((k * 1_000_000, VELOCITY_CMD.name,
                         m.VelocityCommand(header=m.header(k * 1_000_000, k, "controller"), frame_seq=max(0, k // 20 - 1))))
    end = int(DURATION * 1e9)
    msgs.append((0, EVENTS.name, m.TrialEvent(header=m.header(0, 0, "trial"), kind=m.EventKind.TRIAL_START)))
    msgs.append((end, EVENTS.name, m.TrialEvent(header=m.header(end, 1, "trial"), kind=m.EventKind.TRIAL_STOP)))
    msgs.sort(key=lambda x: x[0])
    waveform = {"x": {"type": "sine", "amplitude": A, "freq": FX, "phase": 0.0, "offset": 0.0},
                "y": {"type": "sine", "amplitude": A, "freq": FY, "phase": 0.0, "offset": 0.0}}
    with McapRecorder(path) as rec:
        for topic in ALL:
            rec.declare(topic.name, topic.cls)
        rec.metadata("trial", {"controller": "dccc", "waveform_json": json.dumps(waveform),
                               "stimulus_hz": json.dumps([FX, FY]), "duration_s": str(DURATION),
                               "settle_s": str(SETTLE)})
        for t0, topic, msg in msgs:
            rec.put(topic, msg, t0)
    return path


@pytest.fixture(scope="module")
def constructed(tmp_path_factory):
    return write_constructed_log(tmp_path_factory.mktemp("an") / "constructed.mcap")


def analyze_json(capsys, *args):
    code = main(["analyze", "--json", *map(str, args)])
    out = capsys.readouterr()
    return code, json.loads(out.out), out.err


def test_analysis_gives_the_constructed_etf_to_a_tenth_of_a_db_and_a_degree(constructed, capsys):
    code, doc, _ = analyze_json(capsys, constructed)
    assert code == 0
    axes = doc["trials"][0]["axes"]
    for ax, f, g, p in (("x", FX, GX, PX), ("y", FY, GY, PY)):
        (pt,) = axes[ax]["points"]
        assert pt["freq_hz"] == f
        assert pt["etf_db"] == pytest.approx(g, abs=0.1)
        assert pt["etf_phase_deg"] == pytest.approx(p, abs=1.0)
        # The error is a pure sine: RMS = amplitude / sqrt(2), peak = amplitude.
        amp = A * 10 ** (g / 20) * 1e6
        assert axes[ax]["rms_urad"] == pytest.approx(amp / math.sqrt(2), rel=1e-3)
        assert axes[ax]["peak_urad"] == pytest.approx(amp, rel=1e-3)


def test_prediction_is_measured_against_the_true_target_on_the_telemetry_ticks(constructed):
    a = analyze_path(constructed)
    for ax, f in (("x", FX), ("y", FY)):
        p = a.axes[ax].points[0]
        # r lags by DELAY: -360 f DELAY degrees; rhat is the target itself.
        assert math.degrees(np.angle(p.past)) == pytest.approx(-360 * f * DELAY, abs=0.05)
        assert abs(p.pred - 1) < 1e-3
        assert a.axes[ax].pred_rms < 1e-3 * A
        assert a.axes[ax].past_rms == pytest.approx(A * 2 * math.sin(math.pi * f * DELAY) / math.sqrt(2), rel=0.02)


def test_latency_jitter_and_dropped_messages_come_from_the_headers(constructed):
    a = analyze_path(constructed)
    assert a.timing.frame_latency.mean == pytest.approx(20.0) and a.timing.frame_latency.std == 0
    assert a.timing.tick_interval.mean == pytest.approx(1.0, rel=1e-3)
    assert a.timing.tick_interval.max == pytest.approx(4.0)       # the three missing commands leave a 4 ms gap
    assert a.dropped == {"controller/velocity_cmd[controller]": 3}
    assert a.ok and a.faults_total == 0


@pytest.fixture(scope="module")
def chirp_log(tmp_path_factory):
    cfg = trial_cfg(controller={"kind": "sp"}, bench={"camera": {"backend": "ideal"}}, duration_s=16.0, settle_s=1.0,
                    log={"frames": "none"},
                    waveform={"name": "chirp", "params": {"amplitude": "1mrad", "f0": "0.3", "f1": "6", "duration": "15",
                                                          "axes": "x"}})
    out = tmp_path_factory.mktemp("chirp") / "chirp.mcap"
    run_trial(prepare(cfg), out)
    return out, cfg


def test_a_chirp_trial_gives_an_etf_curve_matching_the_analytic_one_where_coherence_is_high(chirp_log):
    path, cfg = chirp_log
    a = analyze_path(path)
    (curve,) = a.curves
    assert curve.axis == "x"
    tr = curve.trusted
    assert tr.sum() >= 20 and np.all(curve.coherence[tr] >= 0.9)
    measured = 20 * np.log10(np.abs(curve.h[tr]))
    analytic = lifted_loop(cfg).etf_db(curve.freqs[tr])
    assert np.max(np.abs(measured - analytic)) < 1.0
    # The trusted bins span the sweep, not just a corner of it.
    assert curve.freqs[tr].min() < 1.2 and curve.freqs[tr].max() > 5.0


@pytest.fixture(scope="module")
def sine_log(tmp_path_factory):
    cfg = trial_cfg(controller={"kind": "dccc"}, bench={"camera": {"backend": "ideal"}}, duration_s=4.0, settle_s=1.0,
                    log={"frames": "none"}, waveform={"name": "sine", "params": {"amplitude": "1mrad", "freq": "1",
                                                                                 "axes": "x"}})
    out = tmp_path_factory.mktemp("sine") / "sine.mcap"
    run_trial(prepare(cfg), out)
    return out


def test_a_truncated_log_is_analysed_with_a_warning_saying_how_much_was_lost(sine_log, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    data = sine_log.read_bytes()
    cut.write_bytes(data[: len(data) * 85 // 100])
    code = main(["analyze", str(cut)])
    out = capsys.readouterr()
    assert code == 0 and "Traceback" not in out.err
    assert "rig: warning:" in out.err and "damaged log" in out.err and "lost" in out.err
    # Metadata sits at the start of the file: the stimulus frequency survives the truncation.
    a = analyze_path(cut)
    assert a.truncated and not a.ok and 0 < a.covered_s < 4.0
    assert a.axes["x"].points and a.axes["x"].points[0].freq_hz == 1.0


def test_garbage_is_reported_with_exit_status_1_not_a_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"garbage" * 500)
    assert main(["analyze", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "nothing readable" in err and "Traceback" not in err


def test_a_missing_path_is_a_one_line_error_with_status_2(tmp_path, capsys):
    assert main(["analyze", str(tmp_path / "nope.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rig: error:") and err.count("\n") == 1
