"""Tests for rig.waveforms: values, derivatives, parsing, CSV playback, factory, purity."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from rig.signals.waveforms import (
    MANOEUVRE_X_LEGS,
    MANOEUVRE_Y_LEGS,
    WAVEFORMS,
    Chirp,
    Constant,
    CsvPlayback,
    Manoeuvre,
    MultiSine,
    Sine,
    Steps,
    Waveform,
    Waveform2D,
    WaveformError,
    make_waveform,
    parse_angle,
    parse_duration,
    parse_frequency,
    waveform_parameters,
)

MRAD = 1e-3


def numeric_derivative(f, t: np.ndarray, h: float = 1e-6) -> np.ndarray:
    return (f(t + h) - f(t - h)) / (2 * h)


def crest_factor(x: np.ndarray) -> float:
    return float(np.max(np.abs(x)) / np.sqrt(np.mean(x ** 2)))


def write_csv(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


# ----------------------------------------------------------------------------- parsing

@pytest.mark.parametrize("text, expected", [
    ("1mrad", 1e-3), ("0.5 mrad", 5e-4), ("250urad", 250e-6), ("250\u00b5rad", 250e-6),
    ("250\u03bcrad", 250e-6), ("0.01rad", 0.01), ("2deg", 2 * math.pi / 180),
    ("30arcsec", 30 * math.pi / 648000), ("1e-3", 1e-3), (" -1.5 mrad ", -1.5e-3),
    ("\u22122mrad", -2e-3), ("1.5e-1 MRAD", 1.5e-4), (0.002, 0.002), (3, 3.0),
    (np.float64(1e-4), 1e-4),
])
def test_parse_angle_accepts_units_and_numbers(text, expected):
    assert parse_angle(text) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("junk", [
    "", "abc", "mrad", "1 mrad rad", "1 furlong", "1e", "1,5mrad", "nan", "inf", "-inf",
    "1e999", float("nan"), float("inf"), None, True, [1.0],
])
def test_parse_angle_rejects_junk_nan_and_inf(junk):
    with pytest.raises(WaveformError):
        parse_angle(junk)


def test_parse_errors_name_the_parameter_and_value_on_one_line():
    with pytest.raises(WaveformError) as info:
        parse_angle("12 parsecs", name="amplitude")
    message = str(info.value)
    assert "amplitude" in message and "'12 parsecs'" in message and "\n" not in message


@pytest.mark.parametrize("text, expected", [
    ("1Hz", 1.0), ("0.5", 0.5), ("200mHz", 0.2), ("2kHz", 2000.0), ("3 Hz", 3.0), (7, 7.0),
])
def test_parse_frequency_units(text, expected):
    assert parse_frequency(text) == pytest.approx(expected)


@pytest.mark.parametrize("junk", ["1MHz", "-1Hz", "1 s", "fast", "nan"])
def test_parse_frequency_rejects_bad_values(junk):
    with pytest.raises(WaveformError):
        parse_frequency(junk)


@pytest.mark.parametrize("text, expected", [
    ("20s", 20.0), ("500ms", 0.5), ("2min", 120.0), ("20", 20.0), (1.5, 1.5), ("250 us", 250e-6),
])
def test_parse_duration_units(text, expected):
    assert parse_duration(text) == pytest.approx(expected)


@pytest.mark.parametrize("junk", ["-1s", "20Hz", "abc", "inf"])
def test_parse_duration_rejects_bad_values(junk):
    with pytest.raises(WaveformError):
        parse_duration(junk)


def test_list_with_unit_on_some_elements_only_is_rejected():
    # "1,2mrad" would silently mean 1 rad and 2 mrad.
    with pytest.raises(WaveformError, match="unit"):
        Steps("1,2mrad", 1.0)
    assert Steps("0,2mrad", 1.0).levels == (0.0, 2e-3)


# ----------------------------------------------------------------------------- sine

def test_sine_value_velocity_and_frequencies():
    w = Sine("1mrad", "2Hz", phase="30deg", offset="0.1mrad")
    t = np.linspace(-1.0, 3.0, 2001)
    expected = 0.1 * MRAD + MRAD * np.sin(2 * np.pi * 2.0 * t + math.pi / 6)
    np.testing.assert_allclose(w.value(t), expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(w.velocity(t), numeric_derivative(w.value, t), rtol=1e-6, atol=1e-9)
    assert w.frequencies() == (2.0,)


@pytest.mark.parametrize("kwargs, bad", [
    ({"amplitude": 0, "freq": 1}, "amplitude"), ({"amplitude": "-1mrad", "freq": 1}, "amplitude"),
    ({"amplitude": "1mrad", "freq": 0}, "freq"), ({"amplitude": "1mrad", "freq": "x"}, "freq"),
])
def test_sine_rejects_bad_parameters_naming_them(kwargs, bad):
    with pytest.raises(WaveformError, match=bad):
        Sine(**kwargs)


# ----------------------------------------------------------------------------- multisine

def test_multisine_frequencies_sorted_with_amplitudes_and_phases_following():
    w = MultiSine([1e-3, 2e-3, 3e-3], "1,0.1,0.5", phases=[0.1, 0.2, 0.3])
    assert w.frequencies() == (0.1, 0.5, 1.0)
    assert w.amplitudes == (2e-3, 3e-3, 1e-3)
    assert w.phases == (0.2, 0.3, 0.1)


def test_multisine_value_is_sum_of_components_and_velocity_is_its_derivative():
    w = MultiSine("1mrad", "0.1,0.5,1")
    t = np.linspace(0.0, 10.0, 4001)
    expected = sum(MRAD * np.sin(2 * np.pi * f * t + p) for f, p in zip(w.freqs, w.phases))
    np.testing.assert_allclose(w.value(t), expected, atol=1e-15)
    np.testing.assert_allclose(w.velocity(t), numeric_derivative(w.value, t), rtol=1e-6, atol=1e-9)
    assert w.amplitudes == (MRAD,) * 3


def test_multisine_schroeder_phases_keep_crest_factor_low():
    freqs = [0.1 * k for k in range(1, 11)]
    t = np.linspace(0.0, 10.0, 20001)  # one common period
    schroeder = crest_factor(MultiSine(1.0, freqs).value(t))
    zero_phase = crest_factor(MultiSine(1.0, freqs, phases=[0.0] * 10).value(t))
    assert zero_phase > 3.0
    assert schroeder < 2.0


@pytest.mark.parametrize("kwargs, bad", [
    ({"amplitudes": [1e-3, 1e-3], "freqs": [0.1, 0.2, 0.3]}, "amplitudes"),
    ({"amplitudes": 1e-3, "freqs": [0.1, 0.1]}, "duplicate"),
    ({"amplitudes": 1e-3, "freqs": [0.1, 0.0]}, "freqs"),
    ({"amplitudes": 1e-3, "freqs": [0.1, 0.2], "phases": [0.0]}, "phases"),
    ({"amplitudes": 1e-3, "freqs": ""}, "freqs"),
])
def test_multisine_rejects_inconsistent_parameters(kwargs, bad):
    with pytest.raises(WaveformError, match=bad):
        MultiSine(**kwargs)


# ----------------------------------------------------------------------------- chirp

def zero_crossing_frequencies(w, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    """Local frequency estimates 1/(2*spacing) at the midpoints of successive zero crossings."""
    t = np.linspace(t0, t1, 400001)
    v = w.value(t)
    i = np.nonzero(np.signbit(v[:-1]) != np.signbit(v[1:]))[0]
    crossings = t[i] - v[i] * (t[i + 1] - t[i]) / (v[i + 1] - v[i])
    return 0.5 * (crossings[1:] + crossings[:-1]), 0.5 / np.diff(crossings)


@pytest.mark.parametrize("method", ["log", "linear"])
def test_chirp_instantaneous_frequency_at_start_and_end(method):
    f0, f1, T = 0.5, 4.0, 20.0
    w = Chirp("1mrad", f0, f1, T, method=method)
    assert w.instantaneous_frequency(0.0) == pytest.approx(f0)
    assert w.instantaneous_frequency(T) == pytest.approx(f1)
    law = (lambda t: f0 * (f1 / f0) ** (t / T)) if method == "log" else (lambda t: f0 + (f1 - f0) * t / T)
    mid, est = zero_crossing_frequencies(w, 0.01, T)
    np.testing.assert_allclose(est[:3], law(mid[:3]), rtol=0.02)
    np.testing.assert_allclose(est[-3:], law(mid[-3:]), rtol=0.02)
    assert mid[0] < 2.0 and mid[-1] > T - 0.2          # the estimates really sample both ends
    assert est[-1] == pytest.approx(f1, rel=0.03)


@pytest.mark.parametrize("method", ["log", "linear"])
def test_chirp_starts_at_zero_and_continues_phase_continuously_at_f1(method):
    w = Chirp("1mrad", 0.5, 4.0, 20.0, method=method)
    assert w.value(0.0) == 0.0
    np.testing.assert_array_equal(w.value(np.array([-5.0, -1e-3])), 0.0)
    assert w.velocity(-1.0) == 0.0
    eps = 1e-7
    assert abs(w.value(20.0 + eps) - w.value(20.0 - eps)) < 1e-8 * MRAD * 1e3
    mid, est = zero_crossing_frequencies(w, 20.0, 25.0)
    np.testing.assert_allclose(est[1:], 4.0, rtol=1e-3)
    t = np.linspace(0.001, 25.0, 5001)
    np.testing.assert_allclose(w.velocity(t), numeric_derivative(w.value, t), rtol=1e-5, atol=1e-8)
    assert w.frequencies() == ()


@pytest.mark.parametrize("kwargs, bad", [
    ({"f0": 1.0, "f1": 1.0}, "f1"), ({"f0": 0.0, "f1": 1.0}, "f0"),
    ({"f0": 1.0, "f1": 2.0, "method": "quadratic"}, "log, linear"),
    ({"f0": 1.0, "f1": 2.0, "duration": 0}, "duration"),
])
def test_chirp_rejects_bad_parameters(kwargs, bad):
    params = {"amplitude": "1mrad", "duration": 10.0, **kwargs}
    with pytest.raises(WaveformError, match=bad):
        Chirp(**params)


def test_linear_chirp_may_start_at_dc():
    w = Chirp("1mrad", 0.0, 2.0, 10.0, method="linear")
    assert w.instantaneous_frequency(5.0) == pytest.approx(1.0)


# ----------------------------------------------------------------------------- steps

def test_steps_hold_each_level_for_its_dwell_starting_from_rest():
    levels = (1 * MRAD, -0.5 * MRAD, 0.25 * MRAD)
    w = Steps(levels, "2s", rise="0.4s")
    assert w.value(-0.1) == 0.0
    for i, level in enumerate(levels):
        np.testing.assert_allclose(w.value(np.linspace(i * 2 + 0.4, i * 2 + 1.99, 50)), level, atol=1e-18)
    assert w.value(100.0) == levels[-1]
    assert w.span == 6.0


def test_steps_without_rise_are_exactly_piecewise_constant():
    w = Steps("1mrad,2mrad", 1.0)
    assert w.value(0.0) == MRAD and w.value(0.999) == MRAD
    assert w.value(1.0) == 2 * MRAD
    np.testing.assert_array_equal(w.velocity(np.linspace(-1, 3, 101)), 0.0)


def test_steps_smoothing_is_c1():
    w = Steps("1mrad,-1mrad,0", 1.0, rise=0.3)
    dt = 1e-5
    t = np.arange(-0.5, 3.5, dt)
    v, vel = w.value(t), w.velocity(t)
    max_slope = 2 * MRAD * math.pi / (2 * 0.3)
    assert np.max(np.abs(vel)) == pytest.approx(max_slope, rel=1e-6)
    assert np.max(np.abs(np.diff(v))) <= max_slope * dt * 1.001          # no value jumps
    max_accel = 2 * MRAD * math.pi ** 2 / (2 * 0.3 ** 2)
    assert np.max(np.abs(np.diff(vel))) <= max_accel * dt * 1.001        # no velocity jumps
    for edge in (0.0, 0.3, 1.0, 1.3, 2.0, 2.3):
        assert abs(w.velocity(edge)) < 1e-9
    inner = t[(t > 0) & (t < 3)][::97]
    # atol covers the finite difference straddling a transition start (where the
    # acceleration jumps); slopes there are ~5e-3 rad/s.
    np.testing.assert_allclose(vel[(t > 0) & (t < 3)][::97], numeric_derivative(w.value, inner),
                               rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("kwargs, bad", [
    ({"levels": "1mrad", "dwell": 1.0, "rise": 1.5}, "rise"),
    ({"levels": "1mrad", "dwell": 0}, "dwell"),
    ({"levels": [], "dwell": 1.0}, "levels"),
    ({"levels": "1mrad,,2mrad", "dwell": 1.0}, "levels"),
])
def test_steps_reject_bad_parameters(kwargs, bad):
    with pytest.raises(WaveformError, match=bad):
        Steps(**kwargs)


# ----------------------------------------------------------------------------- manoeuvre

@pytest.mark.parametrize("legs", [MANOEUVRE_X_LEGS, MANOEUVRE_Y_LEGS, (1.0, -2.0, 0.5)])
def test_manoeuvre_is_continuous_in_value_velocity_and_acceleration(legs):
    w = Manoeuvre("1mrad", legs=legs)
    d = w.describe()
    dt = 1e-4
    t = np.arange(-1.0, 18.0, dt)
    x, v = w.value(t), w.velocity(t)
    assert np.max(np.abs(v)) <= d["peak_velocity"] * (1 + 1e-9)
    assert np.max(np.abs(np.diff(x))) <= d["peak_velocity"] * dt * 1.001
    assert np.max(np.abs(np.diff(v))) <= d["peak_acceleration"] * dt * 1.001
    accel = np.diff(v) / dt
    jerk_bound = d["peak_acceleration"] * math.pi / w.turn
    assert np.max(np.abs(np.diff(accel))) <= jerk_bound * dt * 1.01      # C2: acceleration continuous


def test_manoeuvre_peak_equals_amplitude_and_starts_and_ends_at_rest():
    w = Manoeuvre("2mrad")
    t = np.linspace(0.0, w.duration, 160001)
    x = w.value(t)
    assert np.max(np.abs(x)) == pytest.approx(2 * MRAD, rel=1e-6)
    assert np.max(np.abs(x)) <= 2 * MRAD * (1 + 1e-12)
    assert x.max() > 0.5 * 2 * MRAD and x.min() < -0.5 * 2 * MRAD   # it really swings both ways
    assert w.value(0.0) == 0.0 and w.velocity(0.0) == 0.0 and w.value(-3.0) == 0.0
    after = np.linspace(w.duration, w.duration + 10, 11)
    np.testing.assert_allclose(w.value(after), w.value(w.duration), atol=1e-18)
    np.testing.assert_allclose(w.velocity(after), 0.0, atol=1e-15)
    inner = np.linspace(0.01, 15.99, 3001)
    np.testing.assert_allclose(w.velocity(inner), numeric_derivative(w.value, inner), rtol=1e-5, atol=1e-10)


def test_manoeuvre_content_is_dominantly_below_1hz():
    w = Manoeuvre("1mrad")
    t = np.arange(0.0, w.duration, 1e-3)
    x = w.value(t)
    x = x - np.linspace(x[0], x[-1], x.size)   # remove the wrap-around step before the FFT
    power = np.abs(np.fft.rfft(x)) ** 2
    f = np.fft.rfftfreq(x.size, 1e-3)
    assert power[f < 1.0].sum() / power.sum() > 0.999


def test_manoeuvre_rejects_turns_longer_than_legs_and_zero_legs():
    with pytest.raises(WaveformError, match="turn"):
        Manoeuvre("1mrad", duration=10, turn=3)
    with pytest.raises(WaveformError, match="legs"):
        Manoeuvre("1mrad", legs="0,0")


def test_two_axis_manoeuvre_axes_differ_and_both_peak_at_amplitude():
    w = make_waveform("maneuver", amplitude="1mrad", duration="20s")
    t = np.linspace(0.0, 20.0, 20001)
    x, y = w.value(t)
    assert np.max(np.abs(x)) == pytest.approx(MRAD, rel=1e-5)
    assert np.max(np.abs(y)) == pytest.approx(MRAD, rel=1e-5)
    assert not np.allclose(x, y)
    assert w.frequencies() == ()


# ----------------------------------------------------------------------------- csv

def test_csv_linear_playback_interpolates_and_holds_end_values(tmp_path):
    path = write_csv(tmp_path / "traj.csv", "# recorded trajectory\nt,x,y\n0,0,1e-3\n1,2e-3,1e-3\n\n3,0,0\n")
    w = CsvPlayback(path, "x")
    assert w.value(0.5) == pytest.approx(1e-3)
    assert w.value(1.0) == pytest.approx(2e-3)
    assert w.value(2.0) == pytest.approx(1e-3)
    assert w.value(-5.0) == 0.0 and w.value(10.0) == 0.0
    assert w.velocity(0.5) == pytest.approx(2e-3)
    assert w.velocity(2.0) == pytest.approx(-1e-3)
    assert w.velocity(1.0) == pytest.approx(0.5e-3)       # mean of neighbouring slopes at a knot
    assert w.velocity(-1.0) == 0.0 and w.velocity(4.0) == 0.0
    d = w.describe()
    assert d["rows"] == 3 and d["t_end"] == 3.0 and len(d["sha256"]) == 64
    json.dumps(d)


def test_csv_cubic_playback_passes_through_samples_and_beats_linear(tmp_path):
    ts = np.linspace(0.0, 2.0, 21)
    rows = "\n".join(f"{float(t)!r},{math.sin(2 * math.pi * 0.5 * t)!r}" for t in ts)
    path = write_csv(tmp_path / "sine.csv", "t,x\n" + rows + "\n")
    cubic, linear = CsvPlayback(path, "x", interpolation="cubic"), CsvPlayback(path, "x")
    np.testing.assert_allclose(cubic.value(ts), np.sin(np.pi * ts), atol=1e-12)
    fine = np.linspace(0.2, 1.8, 801)
    truth = np.sin(np.pi * fine)
    assert np.max(np.abs(cubic.value(fine) - truth)) < 0.1 * np.max(np.abs(linear.value(fine) - truth))
    np.testing.assert_allclose(cubic.velocity(fine), np.pi * np.cos(np.pi * fine), atol=5e-3)
    assert cubic.value(5.0) == pytest.approx(math.sin(2 * math.pi * 0.5 * 2.0), abs=1e-12)


@pytest.mark.parametrize("text, fragment", [
    ("t,y\n0,1\n1,2\n", "no column 'x'"),
    ("t,x\n0,1\n2,2\n1,3\n", ":4:"),
    ("t,x\n0,1\n1,nan\n", ":3:"),
    ("t,x\n0,1\n", "at least 2 data rows"),
    ("t,x\n0,1\n1,abc\n", "not a number"),
    ("t,x\n0,1\n1\n", "expected 2 fields"),
    ("", "empty"),
])
def test_csv_bad_files_raise_errors_naming_the_file(tmp_path, text, fragment):
    path = write_csv(tmp_path / "bad.csv", text)
    with pytest.raises(WaveformError) as info:
        CsvPlayback(path, "x")
    assert str(path) in str(info.value) and fragment in str(info.value)


def test_csv_missing_file_and_bad_interpolation(tmp_path):
    with pytest.raises(WaveformError, match="nope.csv"):
        CsvPlayback(tmp_path / "nope.csv", "x")
    path = write_csv(tmp_path / "ok.csv", "t,x\n0,0\n1,1\n")
    with pytest.raises(WaveformError, match="linear, cubic"):
        CsvPlayback(path, "x", interpolation="spline")


def test_csv_playback_is_unaffected_by_later_file_changes(tmp_path):
    path = write_csv(tmp_path / "traj.csv", "t,x\n0,0\n1,1e-3\n")
    w = CsvPlayback(path, "x")
    write_csv(path, "t,x\n0,5\n1,5\n")
    assert w.value(1.0) == pytest.approx(1e-3)


def test_csv_factory_reads_x_and_y_columns(tmp_path):
    path = write_csv(tmp_path / "xy.csv", "t,x,y,az\n0,0,0,0\n1,1e-3,-1e-3,3e-3\n")
    w = make_waveform("csv", path=str(path))
    assert w.value(0.5) == (pytest.approx(0.5e-3), pytest.approx(-0.5e-3))
    w = make_waveform("csv", path=path, column="az", y_column="x", interpolation="cubic")
    assert w.value(1.0) == (pytest.approx(3e-3), pytest.approx(1e-3))
    xonly = write_csv(tmp_path / "x.csv", "t,x\n0,0\n1,1e-3\n")
    assert make_waveform("csv", path=xonly, axes="x").value(1.0) == (pytest.approx(1e-3), 0.0)
    with pytest.raises(WaveformError, match="y axis.*no column 'y'"):
        make_waveform("csv", path=xonly)


# ----------------------------------------------------------------------------- factory

def test_factory_two_axis_sine_is_a_circle_by_default():
    w = make_waveform("sine", amplitude="1mrad", freq="1")
    t = np.linspace(0.0, 2.0, 1001)
    x, y = w.value(t)
    np.testing.assert_allclose(np.hypot(x, y), MRAD, rtol=1e-12)
    np.testing.assert_allclose(y, MRAD * np.cos(2 * np.pi * t), atol=1e-15)
    assert w.frequencies() == (1.0,)
    w = make_waveform("sine", amplitude="1mrad", freq="1", y_phase="0deg", y_freq="2Hz")
    x, y = w.value(t)
    np.testing.assert_allclose(y, MRAD * np.sin(4 * np.pi * t), atol=1e-15)
    assert w.frequencies() == (1.0, 2.0)


def test_factory_single_axis_makes_the_other_identically_zero():
    t = np.linspace(-1.0, 5.0, 601)
    x, y = make_waveform("sine", amplitude="1mrad", freq=1, axes="x").value(t)
    assert np.any(x != 0) and np.all(y == 0)
    vx, vy = make_waveform("chirp", amplitude="1mrad", f0=1, f1=2, duration=3, axes="y").velocity(t)
    assert np.all(vx == 0) and np.any(vy != 0)


def test_factory_multisine_accepts_cli_strings_and_shifts_y_by_90_degrees():
    w = make_waveform("multisine", amplitude="1mrad", freqs="0.1,0.5,1")
    assert w.frequencies() == (0.1, 0.5, 1.0)
    assert w.x.amplitudes == (MRAD,) * 3
    for px, py in zip(w.x.phases, w.y.phases):
        assert math.cos(py - px - math.pi / 2) == pytest.approx(1.0)
    w = make_waveform("multisine", amplitudes=[1e-3, 2e-3], freqs=[0.2, 0.4], y_freqs="0.3,0.7")
    assert w.x.frequencies() == (0.2, 0.4) and w.y.frequencies() == (0.3, 0.7)
    assert w.frequencies() == (0.2, 0.3, 0.4, 0.7)


def test_factory_steps_and_chirp_take_cli_strings():
    w = make_waveform("steps", levels="0,1mrad,-1mrad", dwell="500ms", rise="100ms", axes="x")
    assert w.x.levels == (0.0, MRAD, -MRAD) and w.x.dwell == 0.5 and w.x.rise == pytest.approx(0.1)
    c = make_waveform("chirp", amplitude="250urad", f0="200mHz", f1="5Hz", duration="20", method="linear")
    assert (c.x.f0, c.x.f1, c.x.duration, c.x.method) == (0.2, 5.0, 20.0, "linear")
    assert c.x == c.y


def test_factory_unknown_name_lists_valid_choices():
    with pytest.raises(WaveformError) as info:
        make_waveform("square", amplitude="1mrad")
    for name in WAVEFORMS:
        assert name in str(info.value)


def test_factory_unknown_parameter_lists_valid_parameters_and_suggests():
    with pytest.raises(WaveformError) as info:
        make_waveform("sine", amplitude="1mrad", frq="1")
    message = str(info.value)
    assert "frq" in message and "freq" in message and "did you mean" in message


def test_factory_missing_parameter_is_named():
    with pytest.raises(WaveformError, match="missing.*freq"):
        make_waveform("sine", amplitude="1mrad")
    with pytest.raises(WaveformError, match="amplitude"):
        make_waveform("multisine", freqs="0.1,0.2")


def test_factory_rejects_y_parameters_for_x_only_and_bad_axes():
    with pytest.raises(WaveformError, match="y_phase"):
        make_waveform("sine", amplitude="1mrad", freq=1, axes="x", y_phase="90deg")
    with pytest.raises(WaveformError, match="axes"):
        make_waveform("sine", amplitude="1mrad", freq=1, axes="z")
    with pytest.raises(WaveformError, match="y axis.*amplitude"):
        make_waveform("sine", amplitude="1mrad", freq=1, y_amplitude="-1mrad")


def test_factory_treats_none_as_not_given_and_names_are_case_insensitive():
    w = make_waveform("Manoeuvre", amplitude="1mrad", duration=None, legs=None)
    assert w.x.duration == 16.0 and w.x.legs == MANOEUVRE_X_LEGS and w.y.legs == MANOEUVRE_Y_LEGS


def test_waveform_parameters_reports_required_and_optional():
    p = waveform_parameters("maneuver")
    assert p["required"] == ("amplitude",) and "turn" in p["optional"] and "axes" in p["optional"]
    assert set(WAVEFORMS) == {"sine", "multisine", "chirp", "steps", "manoeuvre", "csv"}


# ----------------------------------------------------------------------------- purity and shapes

def all_waveforms(tmp_path: Path) -> list[Waveform2D]:
    csv_path = write_csv(tmp_path / "p.csv", "t,x,y\n0,0,0\n0.5,1e-3,2e-4\n1.5,-1e-3,1e-4\n3,0,0\n")
    return [
        make_waveform("sine", amplitude="1mrad", freq="1.3"),
        make_waveform("multisine", amplitude="0.3mrad", freqs="0.1,0.7,2.3"),
        make_waveform("chirp", amplitude="1mrad", f0=0.2, f1=5, duration=10),
        make_waveform("steps", levels="1mrad,-1mrad,0.5mrad", dwell=1, rise=0.2),
        make_waveform("manoeuvre", amplitude="1mrad"),
        make_waveform("csv", path=csv_path),
        make_waveform("csv", path=csv_path, interpolation="cubic"),
    ]


def test_waveforms_are_pure_functions_of_time(tmp_path):
    t = np.linspace(-2.0, 25.0, 1357)
    shuffled = np.random.default_rng(0).permutation(t.size)
    for w in all_waveforms(tmp_path):
        first = w.value(t)
        for axis in (0, 1):
            np.testing.assert_array_equal(first[axis], w.value(t)[axis])           # same t, same value
            reordered = w.value(t[shuffled])[axis]
            np.testing.assert_array_equal(reordered, first[axis][shuffled])        # order-independent
            scalars = np.array([w.value(float(s))[axis] for s in t[::50]])
            np.testing.assert_allclose(scalars, first[axis][::50], rtol=1e-13, atol=1e-18)
            vel = w.velocity(t)[axis]
            vel_scalars = np.array([w.velocity(float(s))[axis] for s in t[::50]])
            np.testing.assert_allclose(vel_scalars, vel[::50], rtol=1e-9, atol=1e-15)


def test_scalar_in_float_out_and_array_shape_preserved(tmp_path):
    grid = np.linspace(0.0, 2.0, 12).reshape(3, 4)
    for w in all_waveforms(tmp_path):
        x, y = w.value(0.25)
        assert type(x) is float and type(y) is float
        vx, vy = w.value(grid)
        assert vx.shape == (3, 4) and vy.shape == (3, 4)
        assert w.velocity(grid)[0].shape == (3, 4)
        assert w.value([0.1, 0.2])[0].shape == (2,)


def test_evaluation_does_not_modify_the_time_array(tmp_path):
    t = np.linspace(-1.0, 5.0, 101)
    before = t.copy()
    for w in all_waveforms(tmp_path):
        w.value(t)
        w.velocity(t)
    np.testing.assert_array_equal(t, before)


def test_describe_is_json_able_and_typed(tmp_path):
    for w in all_waveforms(tmp_path):
        d = json.loads(json.dumps(w.describe()))
        assert set(d) == {"x", "y"} and "type" in d["x"] and "type" in d["y"]
    assert make_waveform("sine", amplitude=1e-3, freq=1, axes="x").describe()["y"] == {
        "type": "constant", "value_rad": 0.0}


def test_waveforms_are_frozen_hashable_and_base_is_abstract():
    w = Sine(1e-3, 1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        w.amplitude = 2.0  # type: ignore[misc]
    assert w == Sine("1mrad", "1Hz") and hash(w) == hash(Sine("1mrad", "1Hz"))
    with pytest.raises(TypeError):
        Waveform()  # type: ignore[abstract]
    with pytest.raises(WaveformError, match="Waveform"):
        Waveform2D(w, "not a waveform")  # type: ignore[arg-type]
    assert Constant(0.0).velocity(3.0) == 0.0


def test_non_numeric_time_is_rejected():
    with pytest.raises(WaveformError, match="t="):
        Sine(1e-3, 1.0).value("soon")
