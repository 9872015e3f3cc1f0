"""Target-mirror stimulus waveforms: pure functions of time, two axes, radians.

The target mirror moves the laser spot along a commanded trajectory. The same waveform
object is evaluated inside the deterministic simulation and on the real-time service, and
the analysis later computes the error transfer function at the stimulus frequencies, so
every waveform here is a *pure* function of t:

* it is a frozen dataclass whose parameters are validated (and normalised to floats in
  SI units) once, in ``__post_init__``; evaluation reads no clock, keeps no state and
  draws no random numbers, so the same t always gives the same value, in any order, as a
  scalar or inside an array;
* ``value(t)`` / ``velocity(t)`` take seconds since the trial start as a float (-> float)
  or an array of any shape (-> a new float64 array of that shape);
* ``frequencies()`` gives the stimulus frequencies (Hz) the analysis should look at
  (empty for non-periodic stimuli), ``describe()`` a JSON-able dict for trial metadata.

Units: angles in radians, frequencies in Hz, times in seconds, everywhere (``describe()``
included). Constructors and :func:`make_waveform` also accept the strings the CLI passes,
e.g. ``"1mrad"``, ``"250µrad"``, ``"2deg"``, ``"200mHz"``, ``"500ms"``; bare numbers are
radians / Hz / seconds. Every user mistake raises :class:`WaveformError` (a ValueError)
with a one-line message naming the parameter and the bad value.

Behaviour outside the nominal time span (chosen so no waveform ever jumps):

==============  ===============================================================
Sine/MultiSine  periodic, defined for all t
Chirp           0 for t < 0; after ``duration`` it continues phase-continuously
                at the final frequency f1 (stopping at 0 would be a step)
Steps           0 for t < 0 (the mirror starts at rest, so the first level is a
                step out of rest at t = 0); holds the last level afterwards
Manoeuvre       0 and at rest for t < 0; holds its final position afterwards
CsvPlayback     holds the first / last sample
==============  ===============================================================

Peak-angle and slew limits are deliberately not enforced here: they depend on the mirror
and belong to the driver / safety layer.
"""

from __future__ import annotations

import abc
import csv
import difflib
import hashlib
import io
import math
import numbers
import os
import re
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import numpy.typing as npt

__all__ = [
    "WaveformError", "parse_angle", "parse_frequency", "parse_duration",
    "Waveform", "Constant", "Sine", "MultiSine", "Chirp", "Steps", "Manoeuvre", "CsvPlayback",
    "Waveform2D", "make_waveform", "waveform_parameters", "WAVEFORMS",
    "MANOEUVRE_X_LEGS", "MANOEUVRE_Y_LEGS",
]

FloatOrArray = float | npt.NDArray[np.float64]


class WaveformError(ValueError):
    """A user mistake in a waveform specification (one line, names the parameter)."""


# ----------------------------------------------------------------------------- parsing

# A plain decimal/scientific number followed by an optional unit; anything else is junk.
_QUANTITY_RE = re.compile(r"^(?P<num>[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?)\s*(?P<unit>.*)$")

_ANGLE_UNITS: dict[str, float] = {
    "rad": 1.0, "mrad": 1e-3, "urad": 1e-6, "μrad": 1e-6, "nrad": 1e-9,
    "deg": math.pi / 180.0, "°": math.pi / 180.0,
    "arcmin": math.pi / (180.0 * 60.0), "arcsec": math.pi / (180.0 * 3600.0),
}
# Case matters for frequency prefixes (mHz vs MHz), so these are matched exactly.
_FREQUENCY_UNITS: dict[str, float] = {"Hz": 1.0, "hz": 1.0, "HZ": 1.0, "mHz": 1e-3, "kHz": 1e3}
_DURATION_UNITS: dict[str, float] = {
    "s": 1.0, "sec": 1.0, "ms": 1e-3, "us": 1e-6, "μs": 1e-6, "min": 60.0, "h": 3600.0,
}
_ANGLE_HELP = "rad, mrad, urad, µrad, nrad, deg, arcmin, arcsec"
_FREQUENCY_HELP = "Hz, mHz, kHz"
_DURATION_HELP = "s, ms, us, min, h"


def _split_quantity(value: Any, name: str, what: str, units: Mapping[str, float],
                    fold_case: bool, unit_help: str, example: str) -> tuple[float, bool]:
    """Return (value in SI units, whether a unit was written)."""
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, str)):
        raise WaveformError(f"{name}={value!r}: expected a number or a string such as {example!r}")
    if isinstance(value, numbers.Real):
        number, has_unit = float(value), False
    else:
        # NFKC folds the micro sign U+00B5 into Greek mu U+03BC; U+2212 is a typographic minus.
        text = unicodedata.normalize("NFKC", value).replace("\u2212", "-").strip()
        match = _QUANTITY_RE.match(text)
        if match is None:
            raise WaveformError(f"{name}={value!r}: cannot parse as {what}; use a number or a "
                                f"number with a unit ({unit_help}), e.g. {example!r}")
        unit = match["unit"].strip()
        key = unit.lower() if fold_case else unit
        if unit and key not in units:
            raise WaveformError(f"{name}={value!r}: unknown unit {unit!r} for {what}; "
                                f"valid units: {unit_help}")
        number = float(match["num"]) * (units[key] if unit else 1.0)
        has_unit = bool(unit)
    if not math.isfinite(number):
        raise WaveformError(f"{name}={value!r}: {what} must be finite")
    return number, has_unit


def _angle(value: Any, name: str) -> tuple[float, bool]:
    return _split_quantity(value, name, "an angle", _ANGLE_UNITS, True, _ANGLE_HELP, "1mrad")


def _frequency(value: Any, name: str) -> tuple[float, bool]:
    f, has_unit = _split_quantity(value, name, "a frequency", _FREQUENCY_UNITS, False,
                                  _FREQUENCY_HELP, "0.5Hz")
    if f < 0:
        raise WaveformError(f"{name}={value!r}: frequency must be >= 0")
    return f, has_unit


def _duration(value: Any, name: str) -> tuple[float, bool]:
    d, has_unit = _split_quantity(value, name, "a duration", _DURATION_UNITS, True,
                                  _DURATION_HELP, "500ms")
    if d < 0:
        raise WaveformError(f"{name}={value!r}: duration must be >= 0")
    return d, has_unit


def parse_angle(value: Any, name: str = "angle") -> float:
    """Angle in radians from a number (radians) or a string such as ``"0.5 mrad"``.

    Units: rad, mrad, urad/µrad, nrad, deg/°, arcmin, arcsec. NaN, inf and junk raise
    :class:`WaveformError` naming ``name``.
    """
    return _angle(value, name)[0]


def parse_frequency(value: Any, name: str = "frequency") -> float:
    """Frequency in Hz (>= 0) from a number (Hz) or ``"1Hz"``, ``"200mHz"``, ``"2kHz"``."""
    return _frequency(value, name)[0]


def parse_duration(value: Any, name: str = "duration") -> float:
    """Duration in seconds (>= 0) from a number (s) or ``"20s"``, ``"500ms"``, ``"2min"``."""
    return _duration(value, name)[0]


def _parse_list(value: Any, name: str,
                one: Callable[[Any, str], tuple[float, bool]]) -> tuple[float, ...]:
    """A comma-separated string, a single value or a sequence -> tuple of floats."""
    if isinstance(value, str):
        items: list[Any] = [part.strip() for part in value.split(",")]
        if any(not item for item in items):
            raise WaveformError(f"{name}={value!r}: empty element in comma-separated list")
    elif isinstance(value, (numbers.Real, bool)):
        items = [value]
    else:
        try:
            items = list(value)
        except TypeError:
            raise WaveformError(f"{name}={value!r}: expected a list or a comma-separated string") from None
    if not items:
        raise WaveformError(f"{name}={value!r}: must not be empty")
    parsed = [one(item, f"{name}[{i}]") for i, item in enumerate(items)]
    # "1,2mrad" almost certainly means mrad throughout, but would read as 1 rad: refuse.
    if any(u for _, u in parsed) and any(not u and v != 0.0 for (v, u) in parsed):
        raise WaveformError(f"{name}={value!r}: give a unit on every non-zero element or on none "
                            "(bare numbers are SI units)")
    return tuple(v for v, _ in parsed)


def _plain(value: Any, name: str) -> tuple[float, bool]:
    """A unitless finite number."""
    return _split_quantity(value, name, "a number", {}, False, "none", "0.5")


def _set(obj: object, **values: Any) -> None:
    # Frozen dataclasses normalise their own fields once, here, and never again.
    for key, val in values.items():
        object.__setattr__(obj, key, val)


def _check(ok: bool, name: str, raw: Any, message: str) -> None:
    if not ok:
        raise WaveformError(f"{name}={raw!r}: {message}")


def _choice(value: Any, name: str, choices: tuple[str, ...]) -> str:
    text = value.strip().lower() if isinstance(value, str) else value
    if text not in choices:
        raise WaveformError(f"{name}={value!r}: must be one of {', '.join(choices)}")
    return text


# Raised-cosine blend 0 -> 1 on u in [0, 1] with zero slope at both ends: C1 steps,
# and (integrated) C2 positions in Manoeuvre.
def _blend(u: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 - np.cos(np.pi * u))


def _blend_slope(u: np.ndarray) -> np.ndarray:
    return 0.5 * np.pi * np.sin(np.pi * u)


def _blend_integral(u: np.ndarray) -> np.ndarray:
    return 0.5 * (u - np.sin(np.pi * u) / np.pi)


def _wrap_phase(phi: float) -> float:
    return float((phi + math.pi) % (2.0 * math.pi) - math.pi)


# ----------------------------------------------------------------------------- waveforms

def _flatten_time(t: npt.ArrayLike) -> tuple[np.ndarray, tuple[int, ...]]:
    try:
        arr = np.asarray(t, dtype=np.float64)
    except (TypeError, ValueError):
        raise WaveformError(f"t={t!r}: expected seconds as a float or an array of floats") from None
    # Subclasses always see a fresh 1-D array, so they never alias or mutate the caller's t.
    return arr.reshape(-1).copy(), arr.shape


def _restore(out: np.ndarray, shape: tuple[int, ...]) -> FloatOrArray:
    out = np.asarray(out, dtype=np.float64)
    return float(out[0]) if shape == () else out.reshape(shape)


@dataclass(frozen=True)
class Waveform(abc.ABC):
    """One axis of a stimulus: angle (rad) as a pure function of t (s).

    Subclasses implement ``_value`` (and ``_velocity`` where an analytic derivative
    exists) on 1-D float64 arrays; the public methods handle scalars and shapes.
    """

    def value(self, t: npt.ArrayLike) -> FloatOrArray:
        """Angle (rad) at t (s); a float for a scalar t, else an array shaped like t."""
        flat, shape = _flatten_time(t)
        return _restore(self._value(flat), shape)

    def velocity(self, t: npt.ArrayLike) -> FloatOrArray:
        """Angular velocity (rad/s) at t (s), shaped like :meth:`value`."""
        flat, shape = _flatten_time(t)
        return _restore(self._velocity(flat), shape)

    def frequencies(self) -> tuple[float, ...]:
        """Stimulus frequencies (Hz) for the analysis; empty for non-periodic stimuli."""
        return ()

    @abc.abstractmethod
    def describe(self) -> dict[str, Any]:
        """JSON-able parameters (rad, Hz, s) with a ``"type"`` key, for trial metadata."""

    @abc.abstractmethod
    def _value(self, t: np.ndarray) -> np.ndarray:
        ...

    def _velocity(self, t: np.ndarray) -> np.ndarray:
        # Fallback for waveforms without an analytic derivative: central difference.
        h = self._fd_step()
        return (self._value(t + h) - self._value(t - h)) / (2.0 * h)

    def _fd_step(self) -> float:
        return 1e-6


@dataclass(frozen=True)
class Constant(Waveform):
    """A constant angle; ``Constant(0.0)`` is the idle axis of a one-axis stimulus."""

    value_rad: float = 0.0

    def __post_init__(self) -> None:
        _set(self, value_rad=parse_angle(self.value_rad, "value_rad"))

    def _value(self, t: np.ndarray) -> np.ndarray:
        return np.full_like(t, self.value_rad)

    def _velocity(self, t: np.ndarray) -> np.ndarray:
        return np.zeros_like(t)

    def describe(self) -> dict[str, Any]:
        return {"type": "constant", "value_rad": self.value_rad}


@dataclass(frozen=True)
class Sine(Waveform):
    """``offset + amplitude * sin(2*pi*freq*t + phase)``."""

    amplitude: float
    freq: float
    phase: float = 0.0
    offset: float = 0.0

    def __post_init__(self) -> None:
        amplitude = parse_angle(self.amplitude, "amplitude")
        _check(amplitude > 0, "amplitude", self.amplitude, "must be > 0")
        freq = parse_frequency(self.freq, "freq")
        _check(freq > 0, "freq", self.freq, "must be > 0")
        _set(self, amplitude=amplitude, freq=freq, phase=parse_angle(self.phase, "phase"),
             offset=parse_angle(self.offset, "offset"))

    def _value(self, t: np.ndarray) -> np.ndarray:
        return self.offset + self.amplitude * np.sin(2.0 * np.pi * self.freq * t + self.phase)

    def _velocity(self, t: np.ndarray) -> np.ndarray:
        w = 2.0 * np.pi * self.freq
        return self.amplitude * w * np.cos(w * t + self.phase)

    def frequencies(self) -> tuple[float, ...]:
        return (self.freq,)

    def describe(self) -> dict[str, Any]:
        return {"type": "sine", "amplitude": self.amplitude, "freq": self.freq,
                "phase": self.phase, "offset": self.offset}


def schroeder_phases(amplitudes: tuple[float, ...]) -> tuple[float, ...]:
    """Schroeder (1970) phases for components with these amplitudes, in order.

    phi_k = -2*pi * sum_{l<k} (k - l) * p_l with p_l the relative power of component l;
    for equal amplitudes this is -pi*k*(k-1)/N. Optimal for harmonic frequency sets, and
    still far better than equal phases for non-harmonic ones.
    """
    power = np.asarray(amplitudes, dtype=float) ** 2
    power = power / power.sum()
    phases = []
    for k in range(len(power)):
        phases.append(_wrap_phase(-2.0 * math.pi * float(np.sum((k - np.arange(k)) * power[:k]))))
    return tuple(phases)


@dataclass(frozen=True)
class MultiSine(Waveform):
    """``sum_k amplitudes[k] * sin(2*pi*freqs[k]*t + phases[k])``.

    A single amplitude is used for every component. Components are stored sorted by
    frequency (amplitudes and phases follow), so :meth:`frequencies` is ascending. With
    ``phases=None`` the Schroeder phases of :func:`schroeder_phases` are used to keep the
    crest factor (peak / rms) low, i.e. the most excitation for a given mirror excursion.
    """

    amplitudes: tuple[float, ...]
    freqs: tuple[float, ...]
    phases: tuple[float, ...] | None = None
    _schroeder: bool = field(init=False, repr=False, compare=False, default=False)

    def __post_init__(self) -> None:
        freqs = _parse_list(self.freqs, "freqs", _frequency)
        amps = _parse_list(self.amplitudes, "amplitudes", _angle)
        if len(amps) == 1:
            amps = amps * len(freqs)
        _check(len(amps) == len(freqs), "amplitudes", self.amplitudes,
               f"has {len(amps)} values but freqs has {len(freqs)}")
        for i, (a, f) in enumerate(zip(amps, freqs)):
            _check(f > 0, f"freqs[{i}]", f, "must be > 0")
            _check(a > 0, f"amplitudes[{i}]", a, "must be > 0")
        order = sorted(range(len(freqs)), key=lambda i: freqs[i])
        freqs = tuple(freqs[i] for i in order)
        amps = tuple(amps[i] for i in order)
        for lo, hi in zip(freqs, freqs[1:]):
            _check(hi - lo > 1e-12 * hi, "freqs", self.freqs, f"duplicate frequency {hi:g} Hz")
        if self.phases is None:
            phases, schroeder = schroeder_phases(amps), True
        else:
            given = _parse_list(self.phases, "phases", _angle)
            _check(len(given) == len(freqs), "phases", self.phases,
                   f"has {len(given)} values but freqs has {len(freqs)}")
            phases, schroeder = tuple(given[i] for i in order), False
        _set(self, amplitudes=amps, freqs=freqs, phases=phases, _schroeder=schroeder)

    def _value(self, t: np.ndarray) -> np.ndarray:
        # Accumulate per component: O(len(t)) memory however many components there are.
        out = np.zeros_like(t)
        for a, f, p in zip(self.amplitudes, self.freqs, self.phases):
            out += a * np.sin(2.0 * np.pi * f * t + p)
        return out

    def _velocity(self, t: np.ndarray) -> np.ndarray:
        out = np.zeros_like(t)
        for a, f, p in zip(self.amplitudes, self.freqs, self.phases):
            w = 2.0 * np.pi * f
            out += a * w * np.cos(w * t + p)
        return out

    def frequencies(self) -> tuple[float, ...]:
        return self.freqs

    def describe(self) -> dict[str, Any]:
        return {"type": "multisine", "amplitudes": list(self.amplitudes), "freqs": list(self.freqs),
                "phases": list(self.phases), "phase_rule": "schroeder" if self._schroeder else "given"}


CHIRP_METHODS = ("log", "linear")


@dataclass(frozen=True)
class Chirp(Waveform):
    """Phase-continuous sweep ``amplitude * sin(phi(t))`` from f0 to f1 over ``duration``.

    phi(0) = 0, so the chirp starts at zero value. ``method="log"`` sweeps exponentially
    (equal time per octave, f(t) = f0 * (f1/f0)**(t/T)); ``"linear"`` sweeps f linearly.
    t < 0 gives 0. After ``duration`` the chirp *continues* at f1 with continuous phase
    rather than holding 0, because stopping mid-cycle would step the mirror. Down-sweeps
    (f1 < f0) are allowed. ``frequencies()`` is empty (a sweep, not discrete lines); the
    band is in :meth:`describe` and :meth:`instantaneous_frequency`.
    """

    amplitude: float
    f0: float
    f1: float
    duration: float
    method: str = "log"

    def __post_init__(self) -> None:
        amplitude = parse_angle(self.amplitude, "amplitude")
        _check(amplitude > 0, "amplitude", self.amplitude, "must be > 0")
        method = _choice(self.method, "method", CHIRP_METHODS)
        f0, f1 = parse_frequency(self.f0, "f0"), parse_frequency(self.f1, "f1")
        if method == "log":
            _check(f0 > 0, "f0", self.f0, "must be > 0 for a log chirp")
            _check(f1 > 0, "f1", self.f1, "must be > 0 for a log chirp")
        _check(f1 != f0, "f1", self.f1, "must differ from f0 (use a sine for a single frequency)")
        duration = parse_duration(self.duration, "duration")
        _check(duration > 0, "duration", self.duration, "must be > 0")
        _set(self, amplitude=amplitude, f0=f0, f1=f1, duration=duration, method=method)

    def _phase(self, t: np.ndarray) -> np.ndarray:
        T = self.duration
        tc = np.clip(t, 0.0, T)
        if self.method == "linear":
            phase = 2.0 * np.pi * (self.f0 * tc + 0.5 * (self.f1 - self.f0) * tc * tc / T)
        else:
            lnk = math.log(self.f1 / self.f0)
            # expm1 keeps precision for sweeps with f1 close to f0.
            phase = 2.0 * np.pi * self.f0 * T * np.expm1(lnk * tc / T) / lnk
        return phase + 2.0 * np.pi * self.f1 * np.maximum(t - T, 0.0)

    def _frequency(self, t: np.ndarray) -> np.ndarray:
        u = np.clip(t, 0.0, self.duration) / self.duration
        if self.method == "linear":
            return self.f0 + (self.f1 - self.f0) * u
        return self.f0 * (self.f1 / self.f0) ** u

    def instantaneous_frequency(self, t: npt.ArrayLike) -> FloatOrArray:
        """dphi/dt / 2pi in Hz: f0 for t <= 0, f1 for t >= duration."""
        flat, shape = _flatten_time(t)
        return _restore(self._frequency(flat), shape)

    def _value(self, t: np.ndarray) -> np.ndarray:
        return np.where(t >= 0.0, self.amplitude * np.sin(self._phase(t)), 0.0)

    def _velocity(self, t: np.ndarray) -> np.ndarray:
        return np.where(t >= 0.0, self.amplitude * np.cos(self._phase(t))
                        * 2.0 * np.pi * self._frequency(t), 0.0)

    def describe(self) -> dict[str, Any]:
        return {"type": "chirp", "amplitude": self.amplitude, "f0": self.f0, "f1": self.f1,
                "duration": self.duration, "method": self.method, "after_duration": "continue_f1"}


@dataclass(frozen=True)
class Steps(Waveform):
    """Piecewise-constant levels, ``levels[i]`` from ``i*dwell`` on.

    The value is 0 for t < 0 and the last level is held after the sequence. With
    ``rise > 0`` each transition (including the first, out of 0 at t = 0) is a raised
    cosine lasting ``rise`` seconds from the start of its dwell, so the trajectory is C1
    (velocity continuous, zero at both ends of every transition). With ``rise = 0`` the
    velocity is reported as 0 everywhere (the steps' impulses are not representable).
    """

    levels: tuple[float, ...]
    dwell: float
    rise: float = 0.0

    def __post_init__(self) -> None:
        levels = _parse_list(self.levels, "levels", _angle)
        dwell = parse_duration(self.dwell, "dwell")
        _check(dwell > 0, "dwell", self.dwell, "must be > 0")
        rise = parse_duration(self.rise, "rise")
        _check(rise <= dwell, "rise", self.rise, f"must be <= dwell ({dwell:g} s)")
        _set(self, levels=levels, dwell=dwell, rise=rise)

    @property
    def span(self) -> float:
        """Time (s) at which the last dwell ends."""
        return len(self.levels) * self.dwell

    def _segments(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        # Index of the dwell t falls in (-1 before t = 0) via searchsorted: O(n log m).
        starts = np.arange(len(self.levels)) * self.dwell
        idx = np.searchsorted(starts, t, side="right") - 1
        padded = np.concatenate(([0.0], self.levels))
        current, previous = padded[idx + 1], padded[np.maximum(idx, 0)]
        tau = t - starts[np.maximum(idx, 0)]
        rising = (idx >= 0) & (tau < self.rise)
        return current, previous, tau, rising

    def _value(self, t: np.ndarray) -> np.ndarray:
        current, previous, tau, rising = self._segments(t)
        out = current.copy()
        if self.rise > 0:
            u = tau[rising] / self.rise
            out[rising] = previous[rising] + (current[rising] - previous[rising]) * _blend(u)
        return out

    def _velocity(self, t: np.ndarray) -> np.ndarray:
        out = np.zeros_like(t)
        if self.rise > 0:
            current, previous, tau, rising = self._segments(t)
            u = tau[rising] / self.rise
            out[rising] = (current[rising] - previous[rising]) * _blend_slope(u) / self.rise
        return out

    def describe(self) -> dict[str, Any]:
        return {"type": "steps", "levels": list(self.levels), "dwell": self.dwell, "rise": self.rise}


# Relative velocities of the default manoeuvre legs, in the spirit of Figs. 11-12 of the
# paper: drift slowly, turn and speed up, reverse fast, keep going while turning, slow
# down, then accelerate back. x and y differ so the 2-D track really turns.
MANOEUVRE_X_LEGS: tuple[float, ...] = (0.4, 0.6, -1.2, -0.8, 0.2, 1.0)
MANOEUVRE_Y_LEGS: tuple[float, ...] = (0.1, 0.8, -0.4, -1.0, -0.2, 0.6)


@dataclass(frozen=True)
class Manoeuvre(Waveform):
    """Manoeuvring target: constant-velocity legs joined by smooth, C2 turns.

    The velocity starts at 0 (at rest at 0 for t <= 0), blends to ``legs[0]``, ``legs[1]``,
    ... and finally back to 0 at ``duration``, after which the position is held. Each of
    the len(legs)+1 velocity changes is a raised cosine lasting ``turn`` seconds, so the
    acceleration is continuous (position C2) and bounded. ``legs`` only sets the shape:
    the whole profile is scaled so that max |value| over the run equals ``amplitude``
    exactly. With the defaults (16 s, 1.2 s turns) almost all the energy is below 0.5 Hz.
    """

    amplitude: float
    duration: float = 16.0
    turn: float = 1.2
    legs: tuple[float, ...] = MANOEUVRE_X_LEGS
    _starts: np.ndarray = field(init=False, repr=False, compare=False)
    _v_before: np.ndarray = field(init=False, repr=False, compare=False)
    _v_after: np.ndarray = field(init=False, repr=False, compare=False)
    _p_start: np.ndarray = field(init=False, repr=False, compare=False)
    _scale: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        amplitude = parse_angle(self.amplitude, "amplitude")
        _check(amplitude > 0, "amplitude", self.amplitude, "must be > 0")
        duration = parse_duration(self.duration, "duration")
        _check(duration > 0, "duration", self.duration, "must be > 0")
        legs = _parse_list(self.legs, "legs", _plain)
        _check(any(v != 0.0 for v in legs), "legs", self.legs, "must not all be zero")
        turn = parse_duration(self.turn, "turn")
        limit = duration / (len(legs) + 1)
        _check(0 < turn <= limit, "turn", self.turn,
               f"must be > 0 and <= duration/(len(legs)+1) = {limit:g} s so every leg has a "
               "constant-velocity stretch")
        v = np.concatenate(([0.0], legs, [0.0]))
        v_before, v_after = v[:-1], v[1:]
        leg = (duration - turn) / len(legs)
        starts = np.arange(len(legs) + 1) * leg
        # Position at the start of each transition: transition, then constant leg.
        step = turn * 0.5 * (v_before + v_after) + v_after * (leg - turn)
        p_start = np.concatenate(([0.0], np.cumsum(step)[:-1]))
        _set(self, amplitude=amplitude, duration=duration, turn=turn, legs=legs,
             _starts=starts, _v_before=v_before, _v_after=v_after, _p_start=p_start, _scale=1.0)
        _set(self, _scale=amplitude / self._raw_peak())

    def _raw_peak(self) -> float:
        # Position is monotone between velocity zeros, so its extremes lie at transition
        # ends or where a transition's velocity crosses zero: exact, no grid needed.
        candidates = [self._starts, self._starts + self.turn]
        dv = self._v_after - self._v_before
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -self._v_before / dv
        cross = (dv != 0) & (s > 0) & (s < 1)
        u = np.arccos(1.0 - 2.0 * s[cross]) / np.pi
        candidates.append(self._starts[cross] + u * self.turn)
        return float(np.max(np.abs(self._raw(np.concatenate(candidates))[0])))

    def _raw(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unscaled (position, velocity)."""
        idx = np.searchsorted(self._starts, t, side="right") - 1
        k = np.maximum(idx, 0)
        tau = t - self._starts[k]
        vb, va, p0 = self._v_before[k], self._v_after[k], self._p_start[k]
        u = np.clip(tau / self.turn, 0.0, 1.0)
        in_turn = tau < self.turn
        pos = np.where(in_turn,
                       p0 + vb * tau + (va - vb) * self.turn * _blend_integral(u),
                       p0 + self.turn * 0.5 * (vb + va) + va * (tau - self.turn))
        vel = np.where(in_turn, vb + (va - vb) * _blend(u), va)
        before = idx < 0
        return np.where(before, 0.0, pos), np.where(before, 0.0, vel)

    def _value(self, t: np.ndarray) -> np.ndarray:
        return self._scale * self._raw(t)[0]

    def _velocity(self, t: np.ndarray) -> np.ndarray:
        return self._scale * self._raw(t)[1]

    def describe(self) -> dict[str, Any]:
        dv = np.abs(self._v_after - self._v_before)
        return {"type": "manoeuvre", "amplitude": self.amplitude, "duration": self.duration,
                "turn": self.turn, "legs": list(self.legs),
                "peak_velocity": self._scale * float(np.max(np.abs(self.legs))),
                "peak_acceleration": self._scale * float(np.max(dv)) * 0.5 * math.pi / self.turn}


CSV_INTERPOLATIONS = ("linear", "cubic")


def _csv_skip(row: list[str]) -> bool:
    return not row or all(not cell.strip() for cell in row) or row[0].lstrip().startswith("#")


def _csv_number(text: str, path: Path, line: int, column: str) -> float:
    try:
        number = float(text.strip())
    except ValueError:
        raise WaveformError(f"{path}:{line}: column {column!r}: {text!r} is not a number") from None
    if not math.isfinite(number):
        raise WaveformError(f"{path}:{line}: column {column!r}: value {text!r} is not finite")
    return number


def _load_csv(path: Path, time_column: str, column: str) -> tuple[np.ndarray, np.ndarray, str]:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise WaveformError(f"{path}: cannot read CSV file ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise WaveformError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    reader = csv.reader(io.StringIO(text))
    header: list[str] | None = None
    for row in reader:
        if not _csv_skip(row):
            header, header_line = [cell.strip() for cell in row], reader.line_num
            break
    if header is None:
        raise WaveformError(f"{path}: empty CSV file; expected a header line such as 't,x,y'")
    dupes = sorted({h for h in header if header.count(h) > 1})
    if dupes:
        raise WaveformError(f"{path}:{header_line}: duplicate column(s) {', '.join(dupes)} in header")
    for name in (time_column, column):
        if name not in header:
            raise WaveformError(f"{path}:{header_line}: no column {name!r} in header; "
                                f"columns are: {', '.join(header)}")
    it, iy = header.index(time_column), header.index(column)
    times: list[float] = []
    values: list[float] = []
    for row in reader:
        if _csv_skip(row):
            continue
        line = reader.line_num
        if len(row) != len(header):
            raise WaveformError(f"{path}:{line}: expected {len(header)} fields, found {len(row)}")
        t = _csv_number(row[it], path, line, time_column)
        if times and t <= times[-1]:
            raise WaveformError(f"{path}:{line}: time column {time_column!r} must be strictly "
                                f"increasing ({t:g} after {times[-1]:g})")
        times.append(t)
        values.append(_csv_number(row[iy], path, line, column))
    if len(times) < 2:
        raise WaveformError(f"{path}: need at least 2 data rows, found {len(times)}")
    t_arr, y_arr = np.array(times), np.array(values)
    t_arr.setflags(write=False)
    y_arr.setflags(write=False)
    return t_arr, y_arr, hashlib.sha256(raw).hexdigest()


@dataclass(frozen=True)
class CsvPlayback(Waveform):
    """Play back one column of a CSV file (header line, t in s, signals in rad).

    The file is read and validated once, at construction (monotonic time, finite values,
    >= 2 rows; errors name the file and line), so evaluation stays pure even if the file
    later changes; :meth:`describe` records its SHA-256. Blank lines and lines starting
    with ``#`` are skipped. Outside the time range the end values are held (velocity 0).
    ``"cubic"`` is a not-a-knot cubic spline with its analytic derivative; ``"linear"``
    uses the numerical central-difference velocity (the segment slope away from knots).
    """

    path: str | os.PathLike[str]
    column: str
    time_column: str = "t"
    interpolation: str = "linear"
    _t: np.ndarray = field(init=False, repr=False, compare=False)
    _y: np.ndarray = field(init=False, repr=False, compare=False)
    _spline: Any = field(init=False, repr=False, compare=False)
    _sha256: str = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        interpolation = _choice(self.interpolation, "interpolation", CSV_INTERPOLATIONS)
        for name in ("column", "time_column"):
            raw = getattr(self, name)
            _check(isinstance(raw, str) and raw.strip() != "", name, raw, "must be a column name")
        column, time_column = self.column.strip(), self.time_column.strip()
        _check(column != time_column, "column", self.column, "must differ from time_column")
        t, y, sha = _load_csv(Path(self.path), time_column, column)
        spline = None
        if interpolation == "cubic":
            from scipy.interpolate import (
                CubicSpline,  # lazy: keeps the real-time import light
            )
            spline = CubicSpline(t, y)
        _set(self, column=column, time_column=time_column, interpolation=interpolation,
             _t=t, _y=y, _spline=spline, _sha256=sha)

    def _value(self, t: np.ndarray) -> np.ndarray:
        tc = np.clip(t, self._t[0], self._t[-1])
        if self._spline is not None:
            return np.asarray(self._spline(tc), dtype=np.float64)
        return np.interp(tc, self._t, self._y)

    def _velocity(self, t: np.ndarray) -> np.ndarray:
        if self._spline is not None:
            vel = np.asarray(self._spline(np.clip(t, self._t[0], self._t[-1]), 1), dtype=np.float64)
        else:
            vel = super()._velocity(t)
        return np.where((t < self._t[0]) | (t > self._t[-1]), 0.0, vel)

    def _fd_step(self) -> float:
        # A quarter of the finest sample spacing: the exact slope mid-segment, a mean of
        # the neighbouring slopes at a knot.
        return float(np.min(np.diff(self._t))) / 4.0

    def describe(self) -> dict[str, Any]:
        return {"type": "csv", "path": os.fspath(self.path), "column": self.column,
                "time_column": self.time_column, "interpolation": self.interpolation,
                "rows": int(self._t.size), "t_start": float(self._t[0]),
                "t_end": float(self._t[-1]), "sha256": self._sha256}


# ----------------------------------------------------------------------------- two axes

@dataclass(frozen=True)
class Waveform2D:
    """The two-axis target trajectory: ``x`` and ``y`` angles (rad)."""

    x: Waveform
    y: Waveform

    def __post_init__(self) -> None:
        for name in ("x", "y"):
            axis = getattr(self, name)
            if not isinstance(axis, Waveform):
                raise WaveformError(f"{name}={axis!r}: must be a Waveform")

    def value(self, t: npt.ArrayLike) -> tuple[FloatOrArray, FloatOrArray]:
        return self.x.value(t), self.y.value(t)

    def velocity(self, t: npt.ArrayLike) -> tuple[FloatOrArray, FloatOrArray]:
        return self.x.velocity(t), self.y.velocity(t)

    def frequencies(self) -> tuple[float, ...]:
        """Sorted union of both axes' stimulus frequencies (per axis: ``.x.frequencies()``)."""
        return tuple(sorted(set(self.x.frequencies()) | set(self.y.frequencies())))

    def describe(self) -> dict[str, Any]:
        return {"x": self.x.describe(), "y": self.y.describe()}


# ----------------------------------------------------------------------------- factory

WAVEFORMS: tuple[str, ...] = ("sine", "multisine", "chirp", "steps", "manoeuvre", "csv")
_ALIASES = {"maneuver": "manoeuvre"}
_AXES = ("xy", "x", "y")

Params = dict[str, Any]


@dataclass(frozen=True)
class _Spec:
    required: tuple[str, ...]
    optional: tuple[str, ...]
    build: Callable[[Params, str], Waveform]
    # (x params, y_ overrides, built x waveform) -> y params, for axes="xy".
    companion: Callable[[Params, Params, Waveform], Params]


def _inherit(base: Params, over: Params, _x: Waveform) -> Params:
    return {**base, **over}


def _sine_companion(base: Params, over: Params, x: Waveform) -> Params:
    y = {**base, **over}
    if "phase" not in over:
        assert isinstance(x, Sine)
        y["phase"] = x.phase + 0.5 * math.pi  # 90 deg behind x: a circular spot path
    return y


def _build_multisine(p: Params, _axis: str) -> Waveform:
    if "amplitude" in p and "amplitudes" in p:
        raise WaveformError("multisine: give amplitude (same for every component) or amplitudes, not both")
    if "amplitude" not in p and "amplitudes" not in p:
        raise WaveformError("multisine: missing required parameter amplitude (or amplitudes)")
    return MultiSine(p.get("amplitudes", p.get("amplitude")), p["freqs"], p.get("phases"))


def _multisine_companion(base: Params, over: Params, x: Waveform) -> Params:
    y = dict(base)
    if "amplitude" in over or "amplitudes" in over:
        y.pop("amplitude", None)
        y.pop("amplitudes", None)
    y.update(over)
    if "phases" not in over:
        if over.keys() & {"freqs", "amplitude", "amplitudes"}:
            y.pop("phases", None)          # a different component set: its own Schroeder phases
        else:
            assert isinstance(x, MultiSine)
            y["phases"] = tuple(_wrap_phase(p + 0.5 * math.pi) for p in x.phases)
    return y


def _build_manoeuvre(p: Params, axis: str) -> Waveform:
    legs = p.get("legs", MANOEUVRE_Y_LEGS if axis == "y" else MANOEUVRE_X_LEGS)
    return Manoeuvre(p["amplitude"], p.get("duration", 16.0), p.get("turn", 1.2), legs)


def _build_csv(p: Params, axis: str) -> Waveform:
    return CsvPlayback(p["path"], p.get("column", axis), p.get("time_column", "t"),
                       p.get("interpolation", "linear"))


def _csv_companion(base: Params, over: Params, _x: Waveform) -> Params:
    # y reads y_column if given, else the column named "y" (not x's column).
    return {**{k: v for k, v in base.items() if k != "column"}, **over}


_SPECS: dict[str, _Spec] = {
    "sine": _Spec(("amplitude", "freq"), ("phase", "offset"),
                  lambda p, _a: Sine(**p), _sine_companion),
    "multisine": _Spec(("freqs",), ("amplitude", "amplitudes", "phases"),
                       _build_multisine, _multisine_companion),
    "chirp": _Spec(("amplitude", "f0", "f1", "duration"), ("method",),
                   lambda p, _a: Chirp(**p), _inherit),
    "steps": _Spec(("levels", "dwell"), ("rise",), lambda p, _a: Steps(**p), _inherit),
    "manoeuvre": _Spec(("amplitude",), ("duration", "turn", "legs"), _build_manoeuvre, _inherit),
    "csv": _Spec(("path",), ("column", "time_column", "interpolation"), _build_csv, _csv_companion),
}


def _resolve_name(name: Any) -> str:
    key = name.strip().lower() if isinstance(name, str) else name
    key = _ALIASES.get(key, key)
    if key not in _SPECS:
        raise WaveformError(f"unknown waveform {name!r}; valid: {', '.join(WAVEFORMS)} "
                            "(alias: maneuver)")
    return key


def waveform_parameters(name: str) -> dict[str, tuple[str, ...]]:
    """``{"required": ..., "optional": ...}`` factory parameter names for ``name``.

    Every parameter p may also be given for the y axis alone as ``y_p``; ``axes`` is
    always optional.
    """
    spec = _SPECS[_resolve_name(name)]
    return {"required": spec.required, "optional": spec.optional + ("axes",)}


def make_waveform(name: str, **params: Any) -> Waveform2D:
    """Build a two-axis stimulus from CLI-style parameters.

    Values may be numbers (SI units), strings with units (``"1mrad"``, ``"200mHz"``,
    ``"500ms"``), comma-separated lists (``freqs="0.1,0.5,1"``) or sequences; ``None``
    counts as not given. Parameters (required first):

    * ``sine``: amplitude, freq; phase=0, offset=0
    * ``multisine``: freqs, amplitude (one for all) or amplitudes (list); phases=Schroeder
    * ``chirp``: amplitude, f0, f1, duration; method="log" | "linear"
    * ``steps``: levels (list), dwell; rise=0
    * ``manoeuvre`` (alias ``maneuver``): amplitude; duration=16s, turn=1.2s, legs=built-in
    * ``csv``: path; column="x" (y axis: "y"), time_column="t", interpolation="linear"|"cubic"

    ``axes="xy"`` (default) drives both axes, ``"x"`` / ``"y"`` only one (the other is
    identically zero). With two axes y uses the same parameters as x, overridable one by
    one with a ``y_`` prefix (``y_amplitude``, ``y_freq``, ``y_phase``, ``y_column``,
    ...), except: sine y is 90 deg behind x (``phase + 90deg``: a circular spot path)
    unless ``y_phase`` is given; multisine y shifts every x phase by 90 deg unless
    ``y_phases``, ``y_freqs`` or ``y_amplitude(s)`` is given; manoeuvre y follows the
    built-in y track unless ``legs``/``y_legs`` is given; csv y reads column "y".
    """
    key = _resolve_name(name)
    spec = _SPECS[key]
    params = {k: v for k, v in params.items() if v is not None}
    axes = _choice(params.pop("axes", "xy"), "axes", _AXES)
    known = spec.required + spec.optional
    base = {k: v for k, v in params.items() if not k.startswith("y_")}
    over = {k[2:]: v for k, v in params.items() if k.startswith("y_")}
    unknown = sorted([k for k in base if k not in known] + [f"y_{k}" for k in over if k not in known])
    if unknown:
        valid = list(known) + [f"y_{k}" for k in known] + ["axes"]
        hints = {u: difflib.get_close_matches(u, valid, n=1) for u in unknown}
        hint = "".join(f" (did you mean {h[0]!r} for {u!r}?)" for u, h in hints.items() if h)
        raise WaveformError(f"{key}: unknown parameter(s) {', '.join(unknown)}{hint}; valid: "
                            f"{', '.join(known)}, axes, and y_<param> for the y axis")
    missing = [k for k in spec.required if k not in base]
    if missing:
        raise WaveformError(f"{key}: missing required parameter(s) {', '.join(missing)}; "
                            f"required: {', '.join(spec.required)}")
    if axes == "x" and over:
        raise WaveformError(f"{key}: {', '.join('y_' + k for k in over)} given but axes='x' "
                            "makes y identically zero")
    zero = Constant(0.0)
    if axes == "x":
        return Waveform2D(spec.build(base, "x"), zero)
    if axes == "y":
        return Waveform2D(zero, _build_y(spec, {**base, **over}))
    x = spec.build(base, "x")
    return Waveform2D(x, _build_y(spec, spec.companion(base, over, x)))


def _build_y(spec: _Spec, params: Params) -> Waveform:
    try:
        return spec.build(params, "y")
    except WaveformError as exc:
        raise WaveformError(f"y axis: {exc}") from None
