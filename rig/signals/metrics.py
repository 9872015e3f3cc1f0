"""Trial metrics from logged signals: RMS/peak error per axis and the ETF at the stimulus frequency.

The ETF |E/R| is estimated by a single-bin DFT over a whole number of stimulus periods after
settling, on the true target R and error E = R - Y that the virtual bench logs (the measured
boresight error is also available; it hits the sensor's noise floor on noisy frames).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rig.core import messages as m


@dataclass(frozen=True)
class Signals:
    """Uniformly sampled signals from concatenated block messages."""

    t: np.ndarray                    # s
    values: dict[str, np.ndarray]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.values[name]


def concat_blocks(blocks: list) -> Signals:
    """Join block messages (sorted by t0) into arrays; gaps are kept as they are (times tell)."""
    if not blocks:
        return Signals(np.zeros(0), {})
    blocks = sorted(blocks, key=lambda b: b.t0_ns)
    schema = m.schema_name(blocks[0])
    names = m.BLOCK_SIGNALS[schema]
    # Optional signals (added to the schema later) only when every block carries them.
    names += tuple(s for s in m.BLOCK_OPTIONAL.get(schema, ()) if all(len(getattr(b, s)) for b in blocks))
    ts = []
    vals: dict[str, list] = {n: [] for n in names}
    for b in blocks:
        n = len(getattr(b, names[0]))
        ts.append(b.t0_ns + np.arange(n, dtype=np.int64) * b.dt_ns)
        for name in names:
            vals[name].append(np.asarray(getattr(b, name), float))
    return Signals(np.concatenate(ts) * 1e-9, {k: np.concatenate(v) for k, v in vals.items()})


@dataclass(frozen=True)
class AxisMetrics:
    rms: float
    peak: float
    etf_db: float | None = None
    etf_phase_deg: float | None = None


@dataclass(frozen=True)
class TrialMetrics:
    axes: dict[str, AxisMetrics]
    freq_hz: float | None
    window_s: tuple[float, float]
    extra: dict = field(default_factory=dict)


def whole_period_window(t: np.ndarray, start: float, freq: float) -> np.ndarray:
    """Index mask of the longest span from ``start`` that holds a whole number of periods."""
    dt = t[1] - t[0]
    end = t[-1] + dt
    periods = math.floor((end - start) * freq + 1e-9)
    if periods < 1:
        raise ValueError(f"less than one period of {freq:g} Hz after {start:g} s")
    stop = start + periods / freq
    return (t >= start - dt / 2) & (t < stop - dt / 2)


def dft_bin(t: np.ndarray, x: np.ndarray, freq: float) -> complex:
    return complex(np.mean(x * np.exp(-2j * np.pi * freq * t)))


def etf(t: np.ndarray, r: np.ndarray, e: np.ndarray, freq: float, settle_s: float) -> complex:
    """E/R at ``freq`` from a DFT over whole periods after ``settle_s``."""
    sel = whole_period_window(t, settle_s, freq)
    return dft_bin(t[sel], e[sel], freq) / dft_bin(t[sel], r[sel], freq)


def rms_peak(e: np.ndarray) -> tuple[float, float]:
    """RMS and peak |e| of an error signal (NaN for an empty one)."""
    if not e.size:
        return float("nan"), float("nan")
    return float(np.sqrt(np.mean(e * e))), float(np.max(np.abs(e)))


def db(x: complex | float) -> float:
    return 20.0 * math.log10(max(abs(x), 1e-300))


def trial_metrics(truth: Signals, freq: float | None, settle_s: float) -> TrialMetrics:
    """Per-axis RMS/peak of the true error after settling, and the ETF at ``freq`` if given."""
    t = truth.t
    axes = {}
    window = (settle_s, float(t[-1]) if len(t) else 0.0)
    sel = t >= settle_s
    if freq:
        try:
            sel = whole_period_window(t, settle_s, freq)
            window = (float(t[sel][0]), float(t[sel][-1]))
        except ValueError:
            freq = None  # shorter than a period after settling: no ETF, RMS and peak still count
    for ax in ("x", "y"):
        r = truth[f"target_{ax}"]
        e = r - truth[f"mirror_{ax}"]
        es = e[sel]
        rms, peak = rms_peak(es)
        etf_db = phase = None
        if freq and np.any(np.abs(r[sel]) > 0):
            h = dft_bin(t[sel], es, freq) / dft_bin(t[sel], r[sel], freq)
            if abs(dft_bin(t[sel], r[sel], freq)) > 0:
                etf_db, phase = db(h), math.degrees(np.angle(h))
        axes[ax] = AxisMetrics(rms, peak, etf_db, phase)
    return TrialMetrics(axes, freq, window)
