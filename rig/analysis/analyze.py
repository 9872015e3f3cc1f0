"""Analysis of trial logs, from the MCAP alone (``rig analyze``; the campaign index and the report).

Everything comes from :func:`rig.mcaplog.read_messages` (messages and the trial metadata the
recorder writes); nothing is read from side files, so any log can be analysed later, anywhere.
Per trial (:func:`analyze_log` -> :class:`TrialAnalysis`):

* **ETF** E/R at every stimulus frequency of each axis, from the bench's true target R and true
  error E = R - Y: a DFT over a whole number of periods after ``settle_s`` (the common period of
  the axis' lines for a multisine), so a noise-free linear loop gives its exact ETF;
* **chirp / multisine curves**: the H1 estimate Pre/Prr (Welch, Hann, ~4 averages) with the
  coherence; a bin is *trusted* only where coherence >= 0.9 and the stimulus really excites it
  (inside the swept band by three bin widths, or next to a multisine line), because on a
  noise-free bench leakage keeps the coherence high where there is no stimulus;
* **RMS and peak** true error per axis (over the same whole periods; after settling otherwise);
* **prediction**: telemetry ``r`` (reconstructed past trajectory) and ``rhat`` (Kalman prediction)
  against the true target interpolated onto the telemetry ticks: RMS errors, and the gain/phase
  of r/R and rhat/R at the stimulus frequency (the paper's Fig. 8 in numbers);
* **timing** from the headers: frame latency (boresight ``available_ns - stamp_ns``), frame
  interval jitter, controller tick period and jitter (velocity-command stamps), and the latency
  from a frame's arrival to the first command that used it;
* **adaptation** (the blend controller): the weights it settled at per axis, and the delay
  estimate and model delay against the true delay of each frame (``available_ns - stamp_ns``):
  after each change of the true delay, how long until the estimate (and the model delay) stay
  within 1 ms of it;
* **integrity**: header sequence gaps per topic and source (dropped messages), fault counts
  (final count per source and code from ``rig/faults``), undecodable payloads, TRIAL_STOP;
* **verdict**: completed or aborted and why (the TRIAL_STOP event's JSON), and the effect of each
  injected fault (its FAULT_START / FAULT_END events: rig.analysis.effects), measured from the log.

A damaged log is analysed as far as it goes: :func:`read_messages` keeps every complete chunk,
and the warning here says how much of the trial is missing. If the metadata did not survive,
the stimulus frequencies are estimated from the target itself (and the warning says so);
metadata normally survives truncation, since it is written at the start of the file.

Over several logs, :func:`sweep` collects one ETF curve per loop configuration (controller and
the loop's settings, the waveform aside), with the exact analytic curve of
:func:`rig.sampled.lifted_loop` for comparison (Fig. 9).
"""

from __future__ import annotations

import json
import math
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from rig.core import messages as m
from rig.core.config import loop_part
from rig.analysis.effects import FaultEffect, fault_effects, verdict_of_event
from rig.core.topics import ADAPTATION, BORESIGHT, EVENTS, FAULTS, MOTOR, TELEMETRY, TRUTH, VELOCITY_CMD
from rig.logs.mcap import LogContents, read_messages
from rig.signals.metrics import (
    Signals,
    concat_blocks,
    db,
    dft_bin,
    rms_peak,
    whole_period_window,
)

AXES = ("x", "y")
COHERENCE_MIN = 0.9
# Keys of a trial config that do not change the loop (its ETF): a sweep groups trials without them.


# ----------------------------------------------------------------------------- result objects

class _ComplexGain:
    """A complex ratio ``h`` (E/R) with its magnitude in dB and phase in degrees."""

    h: complex

    @property
    def db(self) -> float:
        return db(self.h)

    @property
    def phase_deg(self) -> float:
        return math.degrees(np.angle(self.h))


@dataclass
class EtfPoint(_ComplexGain):
    """E/R at one stimulus frequency on one axis, plus the prediction's r/R and rhat/R there."""

    freq_hz: float
    axis: str
    h: complex
    periods: int                         # whole periods in the DFT window
    past: complex | None = None          # r / R (telemetry)
    pred: complex | None = None          # rhat / R


    def to_dict(self) -> dict:
        d = {"freq_hz": self.freq_hz, "axis": self.axis, "etf_db": self.db, "etf_phase_deg": self.phase_deg,
             "periods": self.periods}
        for name, v in (("past", self.past), ("pred", self.pred)):
            if v is not None:
                d[f"{name}_gain_db"] = db(v)
                d[f"{name}_phase_deg"] = math.degrees(np.angle(v))
        return d


@dataclass
class EtfCurve:
    """An H1 ETF estimate over frequency from one trial (chirp or multisine) on one axis."""

    axis: str
    freqs: np.ndarray
    h: np.ndarray
    coherence: np.ndarray
    trusted: np.ndarray                  # bool: coherence >= 0.9 and the stimulus excites the bin
    segment_s: float
    band: tuple[float, float]

    def to_dict(self) -> dict:
        return {"axis": self.axis, "segment_s": self.segment_s, "band_hz": list(self.band),
                "freq_hz": self.freqs.tolist(), "etf_db": (20 * np.log10(np.maximum(np.abs(self.h), 1e-300))).tolist(),
                "etf_phase_deg": np.degrees(np.angle(self.h)).tolist(), "coherence": self.coherence.tolist(),
                "trusted": self.trusted.tolist()}


@dataclass
class AxisResult:
    axis: str
    driven: bool
    rms: float = math.nan                # rad, true error after settling
    peak: float = math.nan
    points: list[EtfPoint] = field(default_factory=list)
    pred_rms: float | None = None        # rad, rhat - R
    past_rms: float | None = None        # rad, r - R

    def to_dict(self) -> dict:
        return {"axis": self.axis, "driven": self.driven, "rms_urad": _u(self.rms), "peak_urad": _u(self.peak),
                "pred_rms_urad": _u(self.pred_rms), "past_rms_urad": _u(self.past_rms),
                "points": [p.to_dict() for p in self.points]}


@dataclass
class Stats:
    """Summary of a set of durations (ms)."""

    n: int
    mean: float
    std: float
    min: float
    max: float

    @staticmethod
    def of(values_ns: np.ndarray) -> "Stats | None":
        v = np.asarray(values_ns, float) * 1e-6
        if v.size == 0:
            return None
        return Stats(int(v.size), float(v.mean()), float(v.std()), float(v.min()), float(v.max()))

    def to_dict(self) -> dict:
        return {"n": self.n, "mean_ms": self.mean, "std_ms": self.std, "min_ms": self.min, "max_ms": self.max}


@dataclass
class Timing:
    frame_latency: Stats | None = None       # available_ns - stamp_ns of each boresight error
    frame_interval: Stats | None = None      # between consecutive frame stamps
    tick_interval: Stats | None = None       # between consecutive velocity-command stamps
    command_latency: Stats | None = None     # frame available -> first command that used it

    def to_dict(self) -> dict:
        return {k: (v.to_dict() if v else None) for k, v in self.__dict__.items()}


@dataclass
class Traces:
    """Time series for plots, on the controller's ticks (truth interpolated onto them)."""

    t: np.ndarray
    values: dict[str, np.ndarray]            # target_x, mirror_x, error_x, r_x, rhat_x (and _y)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.values[key]


DELAY_TOLERANCE_S = 0.001   # "within 1 ms of the truth"


@dataclass
class DelayStep:
    """A change of the true frame delay and how the controller's delay estimate followed it."""

    t_s: float
    from_s: float
    to_s: float
    estimate_settle_s: float | None      # after the change, until the estimate stays within tolerance
    model_settle_s: float | None         # the same for the model delay in use

    def to_dict(self) -> dict:
        return {"t_s": self.t_s, "from_ms": self.from_s * 1e3, "to_ms": self.to_s * 1e3,
                "estimate_settle_s": self.estimate_settle_s, "model_settle_s": self.model_settle_s}


@dataclass
class Adaptation:
    """The blend controller's adaptation stream (``controller/adaptation``)."""

    t: np.ndarray
    weights: dict[str, tuple[float, float]]      # axis -> the final (w1, w2)
    tau_hat: np.ndarray                          # s
    tau_m: np.ndarray                            # s
    cp: np.ndarray
    steps: list[DelayStep] = field(default_factory=list)
    delay_error: float | None = None             # |estimate - truth| at the end, s
    truth: np.ndarray | None = None              # the true delay (last frame's) at each sample, s

    @property
    def delay_settle_s(self) -> float | None:
        """The longest time any delay step took to be estimated within tolerance (None: no step,
        or one was never followed)."""
        return _longest([s.estimate_settle_s for s in self.steps])

    @property
    def model_delay_settle_s(self) -> float | None:
        return _longest([s.model_settle_s for s in self.steps])

    def to_dict(self) -> dict:
        return {"weights": {ax: list(w) for ax, w in self.weights.items()},
                "tau_hat_ms_final": float(self.tau_hat[-1] * 1e3) if self.tau_hat.size else None,
                "tau_m_ms_final": float(self.tau_m[-1] * 1e3) if self.tau_m.size else None,
                "cp_final": float(self.cp[-1]) if self.cp.size else None,
                "delay_steps": [s.to_dict() for s in self.steps],
                "delay_settle_s": self.delay_settle_s, "model_delay_settle_s": self.model_delay_settle_s,
                "delay_error_ms": None if self.delay_error is None else self.delay_error * 1e3}


def _longest(vals: list[float | None]) -> float | None:
    return None if not vals or any(v is None for v in vals) else max(vals)


@dataclass
class TrialAnalysis:
    path: str
    trial_id: str
    controller: str | None
    config: dict | None                      # the trial's config (metadata config_json)
    waveform: dict | None                    # describe() of both axes
    stimulus_hz: list[float]
    duration_s: float | None
    settle_s: float
    axes: dict[str, AxisResult]
    curves: list[EtfCurve] = field(default_factory=list)
    timing: Timing = field(default_factory=Timing)
    dropped: dict[str, int] = field(default_factory=dict)        # "topic[source]" -> missing messages
    reordered: dict[str, int] = field(default_factory=dict)      # duplicate / out-of-order sequence numbers
    faults: dict[str, int] = field(default_factory=dict)         # "source.code" -> count
    undecodable: int = 0
    counts: dict[str, int] = field(default_factory=dict)         # messages per topic
    complete: bool = False                   # the log holds the TRIAL_STOP event
    truncated: bool = False
    covered_s: float = 0.0                   # simulated time the truth stream covers
    warnings: list[str] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    traces: Traces | None = None
    mirror_peak: float | None = None         # rad, the largest |mirror angle| of the trial (stops: 50 mrad)
    verdict: str = "incomplete"              # completed | aborted | incomplete (no TRIAL_STOP)
    reason: str = ""
    fault_effects: list[FaultEffect] = field(default_factory=list)
    adaptation: Adaptation | None = None

    @property
    def aborted(self) -> bool:
        return self.verdict == "aborted"

    @property
    def worst_recovery_s(self) -> float | None:
        """The longest recovery of the faults that ended (inf: one never recovered; None: no fault)."""
        ended = [e for e in self.fault_effects if e.end_s is not None]
        if not ended:
            return None
        return max(math.inf if e.recovery_s is None else e.recovery_s for e in ended)

    @property
    def ok(self) -> bool:
        """Read without damage and finished (what a campaign calls complete)."""
        return self.complete and not self.truncated

    def point(self, freq: float, axis: str | None = None) -> EtfPoint | None:
        for ax in ([axis] if axis else AXES):
            for p in self.axes[ax].points if ax in self.axes else ():
                if math.isclose(p.freq_hz, freq, rel_tol=1e-9, abs_tol=1e-12):
                    return p
        return None

    @property
    def dropped_total(self) -> int:
        return sum(self.dropped.values())

    @property
    def faults_total(self) -> int:
        return sum(self.faults.values())

    def results(self) -> dict:
        """Flat per-axis results for an index row: freq, ETF, RMS/peak, prediction, timing, integrity."""
        out: dict[str, Any] = {}
        for ax, a in self.axes.items():
            pts = a.points
            out[f"freq_hz_{ax}"] = [p.freq_hz for p in pts] if len(pts) > 1 else (pts[0].freq_hz if pts else None)
            out[f"etf_db_{ax}"] = [p.db for p in pts] if len(pts) > 1 else (pts[0].db if pts else None)
            out[f"etf_phase_deg_{ax}"] = ([p.phase_deg for p in pts] if len(pts) > 1
                                          else (pts[0].phase_deg if pts else None))
            out[f"rms_urad_{ax}"] = _u(a.rms)
            out[f"peak_urad_{ax}"] = _u(a.peak)
            out[f"pred_rms_urad_{ax}"] = _u(a.pred_rms)
        tm = self.timing
        out["frame_latency_ms"] = tm.frame_latency.mean if tm.frame_latency else None
        out["tick_jitter_ms"] = tm.tick_interval.std if tm.tick_interval else None
        out["command_latency_ms"] = tm.command_latency.mean if tm.command_latency else None
        out["dropped"] = self.dropped_total
        out["faults"] = self.faults_total
        out["verdict"] = self.verdict
        out["aborted"] = float(self.aborted)
        out["recovery_s"] = self.worst_recovery_s
        peaks = [e.peak_urad for e in self.fault_effects if e.peak_urad is not None]
        out["fault_peak_urad"] = max(peaks) if peaks else None
        out["mirror_peak_mrad"] = None if self.mirror_peak is None else self.mirror_peak * 1e3
        return out

    def to_dict(self) -> dict:
        return {"path": self.path, "trial_id": self.trial_id, "controller": self.controller,
                "waveform": self.waveform, "stimulus_hz": self.stimulus_hz, "duration_s": self.duration_s,
                "settle_s": self.settle_s, "axes": {k: v.to_dict() for k, v in self.axes.items()},
                "curves": [c.to_dict() for c in self.curves], "timing": self.timing.to_dict(),
                "dropped": self.dropped, "reordered": self.reordered, "faults": self.faults,
                "undecodable": self.undecodable, "counts": self.counts, "complete": self.complete,
                "truncated": self.truncated, "covered_s": self.covered_s, "warnings": self.warnings,
                "provenance": self.metadata.get("provenance", {}), "design": self.metadata.get("design", {}),
                "verdict": self.verdict, "reason": self.reason,
                "mirror_peak_mrad": None if self.mirror_peak is None else self.mirror_peak * 1e3,
                "fault_effects": [e.to_dict() for e in self.fault_effects],
                "adaptation": self.adaptation.to_dict() if self.adaptation is not None else None}



def _u(x: float | None) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x * 1e6


# ----------------------------------------------------------------------------- per-trial analysis

def analyze_path(path: str | Path, traces: bool = False) -> TrialAnalysis:
    """Read ``path`` with :func:`read_messages` and analyse it (never raises on a damaged log)."""
    return analyze_log(read_messages(path), traces=traces)


def analyze_paths(paths: Iterable[str | Path], traces: bool = False, workers: int = 1) -> list[TrialAnalysis]:
    """Analyse several logs, in parallel processes when ``workers`` > 1 (the order is kept)."""
    paths = [str(p) for p in paths]
    if workers <= 1 or len(paths) < 2:
        return [analyze_path(p, traces) for p in paths]
    with ProcessPoolExecutor(max_workers=min(workers, len(paths))) as pool:
        return list(pool.map(analyze_path, paths, [traces] * len(paths)))


def analyze_log(log: LogContents, traces: bool = False, settle_s: float | None = None) -> TrialAnalysis:
    """Analyse decoded log contents; ``settle_s`` overrides the trial's."""
    warnings: list[str] = []
    if log.warning:
        warnings.append(log.warning)
    meta = log.metadata
    trial_md = meta.get("trial", {})
    config = _valid_config(_json(trial_md.get("config_json")), warnings)
    waveform = _json(trial_md.get("waveform_json"))
    stimulus = _json(trial_md.get("stimulus_hz")) or []
    duration = _float(trial_md.get("duration_s")) or (config or {}).get("duration_s")
    controller = trial_md.get("controller") or ((config or {}).get("controller") or {}).get("kind")

    # Times from the trial's start (its TRIAL_START stamp: 0 in-process and in exact lockstep, the
    # rig's clock then for a standing rig), and only within the trial (not the return to zero after).
    events = log.messages.get(EVENTS.name, [])
    starts = [e.header.stamp_ns for e in events if e.kind == m.EventKind.TRIAL_START]
    origin_s = starts[0] * 1e-9 if starts else 0.0
    truth = _contiguous(_trial_span(concat_blocks(log.messages.get(TRUTH.name, [])), origin_s, duration), warnings,
                        "bench/truth")
    tel = _contiguous(_trial_span(concat_blocks(log.messages.get(TELEMETRY.name, [])), origin_s, duration), warnings,
                      "controller/telemetry")
    covered = float(truth.t[-1] + (truth.t[1] - truth.t[0])) if truth.t.size > 1 else 0.0
    if settle_s is None:
        settle_s = _float(trial_md.get("settle_s"))
    if settle_s is None:
        settle_s = min(2.0, (duration or covered) / 4.0)   # the config's auto rule

    stops = [e for e in events if e.kind == m.EventKind.TRIAL_STOP]
    complete = bool(stops)
    # A TRIAL_STOP from before verdicts existed meant the trial ran to its end.
    stated = verdict_of_event(stops[-1]) if stops else {}
    verdict = stated.get("verdict", "completed") if stops else "incomplete"
    reason = stated.get("reason", "") if stops else "the log holds no TRIAL_STOP event"
    if log.truncated or not complete:
        warnings.append(_loss_note(log, covered, duration, complete))
    if not trial_md:
        warnings.append("no trial metadata in the log: controller, config and stimulus unknown")

    per_axis = _axis_stimuli(waveform, truth, settle_s, stimulus, warnings)
    axes = {}
    for ax in AXES:
        axes[ax] = _analyze_axis(ax, truth, tel, settle_s, per_axis.get(ax, ([], None)), warnings)
    curves = []
    for ax in AXES:
        spec = per_axis.get(ax, ([], None))[1]
        if spec is not None and axes[ax].driven and truth.t.size:
            try:
                curves.append(h1_curve(truth.t, truth[f"target_{ax}"], truth[f"target_{ax}"] - truth[f"mirror_{ax}"],
                                       settle_s, ax, spec))
            except ValueError as exc:
                warnings.append(f"{ax}: no H1 curve ({exc})")

    dropped, reordered = sequence_gaps(log)
    res = TrialAnalysis(
        path=str(log.path), trial_id=Path(log.path).stem, controller=controller, config=config, waveform=waveform,
        stimulus_hz=[float(f) for f in stimulus], duration_s=_float(duration), settle_s=float(settle_s), axes=axes,
        curves=curves, timing=_timing(log), dropped=dropped, reordered=reordered, faults=fault_counts(log),
        undecodable=log.undecodable, counts={k: len(v) for k, v in log.messages.items()}, complete=complete,
        truncated=log.truncated, covered_s=covered, warnings=warnings, metadata=meta, verdict=str(verdict),
        mirror_peak=(float(max(np.abs(truth["mirror_x"]).max(), np.abs(truth["mirror_y"]).max()))
                     if truth.t.size else None),
        reason=str(reason),
        fault_effects=fault_effects(truth, _trial_span(concat_blocks(log.messages.get(MOTOR.name, [])), origin_s,
                                                       duration),
                                    events, log.messages.get(FAULTS.name, []), float(settle_s),
                                    stops[-1].header.stamp_ns * 1e-9 - origin_s if stops else None, origin_s))
    if log.undecodable:
        warnings.append(f"{log.undecodable} undecodable payload(s)")
    if traces and truth.t.size and tel.t.size:
        res.traces = _traces(truth, tel)
    res.adaptation = _adaptation(log)
    return res


def _adaptation(log: LogContents) -> Adaptation | None:
    blocks = log.messages.get(ADAPTATION.name, [])
    if not blocks:
        return None
    ad = concat_blocks(blocks)
    if not ad.t.size:
        return None
    weights = {ax: (float(ad[f"w1_{ax}"][-1]), float(ad[f"w2_{ax}"][-1])) for ax in AXES}
    out = Adaptation(ad.t, weights, ad["tau_hat"], ad["tau_m"], ad["cp"])
    frames = sorted((b.available_ns, b.available_ns - b.header.stamp_ns)
                    for b in log.messages.get(BORESIGHT.name, []) if b.available_ns)
    if not frames:
        return out
    ft = np.array([f[0] for f in frames], np.int64) * 1e-9
    fd = np.array([f[1] for f in frames], np.int64) * 1e-9
    # The true delay at each adaptation sample: that of the last frame delivered by then.
    idx = np.searchsorted(ft, ad.t, side="right") - 1
    ok = idx >= 0
    truth = np.where(ok, fd[np.maximum(idx, 0)], np.nan)
    out.truth = truth
    out.delay_error = float(abs(ad["tau_hat"][-1] - truth[-1])) if ok[-1] else None
    changes = np.nonzero(np.abs(np.diff(fd)) > 0.5 * DELAY_TOLERANCE_S)[0]
    for k in changes:
        t0, before, after = float(ft[k + 1]), float(fd[k]), float(fd[k + 1])
        nxt = float(ft[changes[changes > k][0] + 1]) if np.any(changes > k) else math.inf
        win = (ad.t >= t0) & (ad.t < nxt)
        out.steps.append(DelayStep(t0, before, after, _settle(ad.t[win], ad["tau_hat"][win], truth[win], t0),
                                   _settle(ad.t[win], ad["tau_m"][win], truth[win], t0)))
    return out


def _settle(t: np.ndarray, est: np.ndarray, truth: np.ndarray, t0: float) -> float | None:
    """Time from t0 after which ``est`` stays within DELAY_TOLERANCE_S of ``truth`` (None: never)."""
    if not t.size:
        return None
    bad = np.nonzero(~(np.abs(est - truth) <= DELAY_TOLERANCE_S))[0]
    if not bad.size:
        return max(0.0, float(t[0] - t0))
    if bad[-1] == t.size - 1:
        return None
    return float(t[bad[-1] + 1] - t0)


def _json(text: str | None) -> Any:
    if not text:
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return None


def _valid_config(config: Any, warnings: list[str]) -> dict | None:
    """The logged config if it still is one (damaged metadata can parse as JSON and be none)."""
    if config is None:
        return None
    from rig.core.config import ConfigError, load_config

    try:
        if not isinstance(config, dict):
            raise ConfigError("not a JSON object")
        load_config(cli=config, environ={})
    except (ConfigError, TypeError, ValueError) as exc:
        warnings.append(f"the trial config in the log's metadata is damaged ({exc}): left out of comparisons")
        return None
    return config


def _float(x: Any) -> float | None:
    try:
        return float(x) if x not in (None, "", "None") else None
    except (TypeError, ValueError):
        return None


def _trial_span(sig: Signals, origin_s: float, duration: float | None) -> Signals:
    """``sig`` on the trial's time (0 at its start), within [0, duration)."""
    if not sig.t.size or (origin_s == 0.0 and duration is None):
        return sig
    t = sig.t - origin_s
    keep = (t >= -1e-12) & (t < float(duration) - 1e-12) if duration else t >= -1e-12
    return Signals(t[keep], {k: v[keep] for k, v in sig.values.items()})


def _contiguous(sig: Signals, warnings: list[str], name: str) -> Signals:
    """The gap-free run from the start: a DFT over a window with holes would be wrong."""
    t = sig.t
    if t.size < 3:
        return sig
    d = np.diff(t)
    dt = np.median(d)
    bad = np.nonzero(np.abs(d - dt) > 1e-3 * dt)[0]
    if bad.size == 0:
        return sig
    stop = int(bad[0]) + 1
    warnings.append(f"{name}: gap in the samples at t = {t[stop - 1]:.3f} s of the trial; analysing the "
                    f"{t[stop - 1] - t[0]:.3f} s before it")
    return Signals(t[:stop], {k: v[:stop] for k, v in sig.values.items()})


def _loss_note(log: LogContents, covered: float, duration: float | None, complete: bool) -> str:
    what = "damaged log" if log.truncated else "unfinished log"
    if not any(log.messages.values()):
        return f"{what}: not one complete chunk, nothing of the trial could be read"
    stop = "" if complete else ", no TRIAL_STOP event"
    if duration:
        lost = max(0.0, 1.0 - covered / float(duration))
        return (f"{what}: the data cover t = 0-{covered:.2f} s of the {float(duration):g} s trial "
                f"({100 * lost:.0f}% lost{stop}); results are from what is left")
    return f"{what}: the data cover t = 0-{covered:.2f} s (trial length unknown{stop}); results are from what is left"


# Per axis: (stimulus lines, H1 spec or None). An H1 spec is ("chirp", band) or ("multisine", lines).
AxisStimulus = tuple[list[float], tuple | None]


def _axis_stimuli(waveform: dict | None, truth: Signals, settle_s: float, stimulus: list,
                  warnings: list[str]) -> dict[str, AxisStimulus]:
    out: dict[str, AxisStimulus] = {}
    for ax in AXES:
        desc = (waveform or {}).get(ax)
        if desc is None:
            continue
        kind = desc.get("type")
        if kind == "sine":
            out[ax] = ([float(desc["freq"])], None)
        elif kind == "multisine":
            lines = [float(f) for f in desc["freqs"]]
            out[ax] = (lines, ("multisine", tuple(lines)))
        elif kind == "chirp":
            end = float(truth.t[-1]) if truth.t.size else float(desc["duration"])
            out[ax] = ([], ("chirp", chirp_band(desc, settle_s, end)))
        else:
            out[ax] = ([], None)
    if waveform is None and truth.t.size:
        # Metadata lost (damaged log): take the target's strongest spectral line per axis.
        for ax in AXES:
            f = estimate_frequency(truth.t, truth[f"target_{ax}"])
            if f is not None:
                out[ax] = ([f], None)
                warnings.append(f"{ax}: stimulus frequency estimated from the target: {f:g} Hz (the metadata naming it is unreadable)")
    elif waveform is None and stimulus:
        out = {ax: ([float(f) for f in stimulus], None) for ax in AXES}
    return out


def chirp_band(desc: dict, start: float, end: float) -> tuple[float, float]:
    """Frequencies a chirp (``describe()`` dict) sweeps between ``start`` and ``end`` seconds."""
    f0, f1, T = float(desc["f0"]), float(desc["f1"]), float(desc["duration"])

    def inst(t: float) -> float:
        u = min(max(t, 0.0), T) / T
        return f0 + (f1 - f0) * u if desc.get("method") == "linear" else f0 * (f1 / f0) ** u

    a, b = inst(start), inst(end)
    return (min(a, b), max(a, b))


def estimate_frequency(t: np.ndarray, x: np.ndarray, start_s: float = 0.05) -> float | None:
    """The strongest line of ``x`` after ``start_s``: zero-padded FFT peak, refined by a least-squares
    sine fit (exact for a pure sine, even over a period or two), rounded to 4 significant digits."""
    from scipy.optimize import minimize_scalar

    sel = t >= start_s
    if np.count_nonzero(sel) < 16:
        return None
    ts, xs = t[sel], x[sel] - np.mean(x[sel])
    if not np.any(xs):
        return None
    dt = ts[1] - ts[0]
    pad = 16 * xs.size
    spec = np.abs(np.fft.rfft(xs * np.hanning(xs.size), pad))
    freqs = np.fft.rfftfreq(pad, dt)
    f0 = float(freqs[int(np.argmax(spec[1:]) + 1)])
    df = 1.0 / (ts[-1] - ts[0])

    def residual(f: float) -> float:
        w = 2 * np.pi * f * ts
        basis = np.column_stack([np.sin(w), np.cos(w), np.ones_like(ts)])
        coef, *_ = np.linalg.lstsq(basis, xs, rcond=None)
        r = xs - basis @ coef
        return float(r @ r)

    best = minimize_scalar(residual, bounds=(max(f0 - df, df / 8), f0 + df), method="bounded",
                           options={"xatol": 1e-7 * max(f0, 1e-3)})
    return float(f"{best.x:.4g}")


def _common_fundamental(freqs: list[float]) -> float | None:
    """Largest f with every line an integer multiple of it (lines taken as fractions)."""
    fr = [Fraction(f).limit_denominator(100000) for f in freqs]
    if not fr or any(x <= 0 for x in fr):
        return None
    num = math.gcd(*[x.numerator for x in fr])
    den = math.lcm(*[x.denominator for x in fr])
    return float(Fraction(num, den))


def _window(t: np.ndarray, settle_s: float, freqs: list[float], f: float) -> tuple[np.ndarray, int]:
    """Whole periods of the lines' common period if they fit after settling, else of ``f`` alone."""
    base = _common_fundamental(freqs)
    for g in ((base, f) if base and base != f else (f,)):
        try:
            sel = whole_period_window(t, settle_s, g)
            if np.count_nonzero(sel) < 2:       # (a damaged log: nothing left after settling)
                continue
            return sel, int(round((t[sel][-1] - t[sel][0] + (t[1] - t[0])) * f))
        except ValueError:
            continue
    raise ValueError(f"less than one period of {f:g} Hz after {settle_s:g} s")


def _analyze_axis(ax: str, truth: Signals, tel: Signals, settle_s: float, stim: AxisStimulus,
                  warnings: list[str]) -> AxisResult:
    if not truth.t.size:
        return AxisResult(ax, False)
    t = truth.t
    r = truth[f"target_{ax}"]
    e = r - truth[f"mirror_{ax}"]
    driven = bool(np.ptp(r) > 0)
    lines = stim[0] if driven else []
    res = AxisResult(ax, driven)
    sel_rms = t >= settle_s
    have_tel = tel.t.size > 1 and f"rhat_{ax}" in tel.values
    if have_tel:
        R_tel = np.interp(tel.t, t, r)
    for f in lines:
        try:
            sel, periods = _window(t, settle_s, lines, f)
        except ValueError as exc:
            warnings.append(f"{ax}: no ETF at {f:g} Hz ({exc})")
            continue
        if len(lines) == 1:
            sel_rms = sel
        rb = dft_bin(t[sel], r[sel], f)
        if abs(rb) == 0:
            continue
        point = EtfPoint(f, ax, dft_bin(t[sel], e[sel], f) / rb, periods)
        if have_tel:
            try:
                st, _ = _window(tel.t, settle_s, lines, f)
                Rb = dft_bin(tel.t[st], R_tel[st], f)
                point.past = dft_bin(tel.t[st], tel[f"r_{ax}"][st], f) / Rb
                point.pred = dft_bin(tel.t[st], tel[f"rhat_{ax}"][st], f) / Rb
            except ValueError:
                pass
        res.points.append(point)
    es = e[sel_rms]
    if es.size:
        res.rms, res.peak = rms_peak(es)
    if have_tel:
        st = tel.t >= settle_s
        if np.any(st):
            res.pred_rms = float(np.sqrt(np.mean((tel[f"rhat_{ax}"][st] - R_tel[st]) ** 2)))
            res.past_rms = float(np.sqrt(np.mean((tel[f"r_{ax}"][st] - R_tel[st]) ** 2)))
    return res


def h1_curve(t: np.ndarray, r: np.ndarray, e: np.ndarray, settle_s: float, axis: str = "x",
             spec: tuple | None = None, segment_s: float | None = None) -> EtfCurve:
    """H1 = Pre / Prr with coherence (Welch, Hann, 50 % overlap) on the samples after ``settle_s``.

    Segments default to 40 % of the record (four averages). ``spec`` says what the stimulus
    excites: ("chirp", (fa, fb)) trusts bins three bin widths inside the band, ("multisine",
    lines) the bins next to a line; coherence must be >= 0.9 as well.
    """
    from scipy import signal

    sel = t >= settle_s
    ts, rs, es = t[sel], r[sel], e[sel]
    if ts.size < 64:
        raise ValueError("too few samples after settling")
    fs = 1.0 / (ts[1] - ts[0])
    seg = segment_s or 0.4 * ts.size / fs
    n = max(16, min(ts.size, int(round(seg * fs))))
    seg = n / fs
    f, Prr = signal.welch(rs, fs, window="hann", nperseg=n)
    _, Pre = signal.csd(rs, es, fs, window="hann", nperseg=n)     # conj(R) E: H1 = Pre / Prr
    _, Pee = signal.welch(es, fs, window="hann", nperseg=n)
    kind, info = spec if spec is not None else ("chirp", (0.0, fs / 2))
    top = max(info) if kind == "multisine" else info[1]
    keep = (f > 0) & (f <= min(fs / 2, max(2.0 * top, top + 4.0 / seg)))
    f, Prr, Pre, Pee = f[keep], Prr[keep], Pre[keep], Pee[keep]
    with np.errstate(divide="ignore", invalid="ignore"):
        h = np.where(Prr > 0, Pre / Prr, np.nan + 0j)
        coh = np.where((Prr > 0) & (Pee > 0), np.abs(Pre) ** 2 / (Prr * Pee), 0.0)
    bw = 1.0 / seg
    if kind == "multisine":
        lines = np.asarray(info, float)
        excited = np.min(np.abs(f[:, None] - lines[None, :]), axis=1) <= bw
        band = (float(lines.min()), float(lines.max()))
    else:
        band = (float(info[0]), float(info[1]))
        excited = (f >= band[0] + 3 * bw) & (f <= band[1] - 3 * bw)
    trusted = excited & (coh >= COHERENCE_MIN) & np.isfinite(h)
    return EtfCurve(axis, f, h, np.clip(coh, 0.0, 1.0), trusted, seg, band)


def _timing(log: LogContents) -> Timing:
    tm = Timing()
    bs = log.messages.get(BORESIGHT.name, [])
    if bs:
        stamp = np.array([b.header.stamp_ns for b in bs], np.int64)
        avail = np.array([b.available_ns for b in bs], np.int64)
        tm.frame_latency = Stats.of(avail - stamp)
        order = np.argsort(stamp, kind="stable")
        if stamp.size > 1:
            tm.frame_interval = Stats.of(np.diff(stamp[order]))
    cmds = log.messages.get(VELOCITY_CMD.name, [])
    if len(cmds) > 1:
        cs = np.array([c.header.stamp_ns for c in cmds], np.int64)
        order = np.argsort(cs, kind="stable")
        cs = cs[order]
        tm.tick_interval = Stats.of(np.diff(cs))
        if bs:
            cf = np.maximum.accumulate(np.array([cmds[i].frame_seq for i in order], np.int64))
            used = [(b.frame_seq, b.available_ns) for b in bs if b.status == m.SpotStatus.OK]
            if used:
                fseq = np.array([u[0] for u in used], np.int64)
                av = np.array([u[1] for u in used], np.int64)
                # The first command after the frame's arrival whose frame_seq reaches it.
                idx = np.searchsorted(cf, fseq, side="left")
                ok = idx < cs.size
                lat = cs[idx[ok]] - av[ok]
                tm.command_latency = Stats.of(lat[lat >= 0])
    return tm


def sequence_gaps(log: LogContents) -> tuple[dict[str, int], dict[str, int]]:
    """Missing header sequence numbers per topic and source (stride: the smallest step seen).

    The sequence numbers are taken in arrival (log) order and split into runs: one that goes back
    to or below where its run began starts a new run (a restarted publisher counts again from 0,
    under the same source name), and gaps are counted within each run only. One that goes back
    less (a late or repeated message) stays in its run and fills its gap; it, like every step
    back, is counted in ``reordered``."""
    dropped: dict[str, int] = {}
    reordered: dict[str, int] = {}
    for topic, msgs in log.messages.items():
        by_src: dict[str, list[int]] = {}
        for msg in msgs:
            hdr = getattr(msg, "header", None)
            if hdr is not None:
                by_src.setdefault(hdr.source, []).append(int(hdr.seq))
        for src, seqs in by_src.items():
            if len(seqs) < 2:
                continue
            key = f"{topic}[{src}]"
            arr = np.asarray(seqs, np.int64)
            raw = np.diff(arr)
            bad = int(np.sum(raw <= 0))
            if bad:
                reordered[key] = bad
            steps = [np.diff(np.unique(run)) for run in _seq_runs(arr, raw)]
            pos = np.concatenate(steps)
            pos = pos[pos > 0]
            if pos.size == 0:
                continue
            stride = int(pos.min())
            missing = int(np.sum(pos // stride - 1))
            if missing:
                dropped[key] = missing
    return dropped, reordered


def _seq_runs(seqs: np.ndarray, steps: np.ndarray) -> list[np.ndarray]:
    """``seqs`` (in arrival order) cut where one goes back to or below its run's first: the runs
    of one publisher each (see :func:`sequence_gaps`)."""
    cuts = []
    first = seqs[0]
    for i in np.flatnonzero(steps <= 0) + 1:   # only the steps back can start a run (few)
        if seqs[i] <= first:
            cuts.append(i)
            first = seqs[i]
    return np.split(seqs, cuts) if cuts else [seqs]


def fault_counts(log: LogContents) -> dict[str, int]:
    out: dict[str, int] = {}
    for f in log.messages.get(FAULTS.name, []):
        key = f"{f.header.source}.{f.code}"
        out[key] = max(out.get(key, 0), int(f.count))
    return out


def _traces(truth: Signals, tel: Signals) -> Traces:
    vals: dict[str, np.ndarray] = {}
    for ax in AXES:
        R = np.interp(tel.t, truth.t, truth[f"target_{ax}"])
        Y = np.interp(tel.t, truth.t, truth[f"mirror_{ax}"])
        vals[f"target_{ax}"], vals[f"mirror_{ax}"], vals[f"error_{ax}"] = R, Y, R - Y
        vals[f"r_{ax}"] = tel[f"r_{ax}"]
        vals[f"rhat_{ax}"] = tel[f"rhat_{ax}"]
    return Traces(tel.t, vals)


# ----------------------------------------------------------------------------- sweeps

def loop_config(config: dict | None) -> dict:
    """The parts of a trial config that set the loop (and so its ETF)."""
    return loop_part(config)


@dataclass
class SweepPoint(_ComplexGain):
    freq_hz: float
    h: complex
    trial_id: str
    axis: str



@dataclass
class SweepCurve:
    """Measured ETF points (and H1 curves) of every trial that shares one loop configuration."""

    controller: str
    label: str
    config: dict                              # a representative full trial config (for the analytic ETF)
    points: list[SweepPoint] = field(default_factory=list)
    curves: list[tuple[str, EtfCurve]] = field(default_factory=list)
    trials: list[str] = field(default_factory=list)
    _lifted: Any = field(default=None, repr=False, compare=False)   # built once, on first use

    @property
    def loop(self) -> dict:
        return loop_config(self.config)

    def analytic(self, freqs) -> np.ndarray:
        """The exact ETF of this sampled-data loop (rig.control.sampled.analytic_loop) at ``freqs``."""
        if self._lifted is None:
            from rig.control.sampled import analytic_loop
            from rig.core.config import load_config

            self._lifted = analytic_loop(load_config(cli=self.config, environ={}))
        return self._lifted.etf(freqs)

    def to_dict(self) -> dict:
        return {"controller": self.controller, "label": self.label, "trials": self.trials,
                "points": [{"freq_hz": p.freq_hz, "etf_db": p.db, "etf_phase_deg": p.phase_deg, "trial": p.trial_id,
                            "axis": p.axis} for p in self.points]}


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _fmt_value(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


# Delay settings first, in the paper's symbols; anything else by its key.
_LABEL_ORDER = {"controller.tau_m_s": 0, "bench.frame_delay_s": 1, "controller.cp": 2, "controller.ff_T_s": 3,
                "controller.delay_uncertainty": 4}
_LABEL_NAMES = {"controller.tau_m_s": ("tau_m", 1e3, " ms"), "bench.frame_delay_s": ("tau", 1e3, " ms"),
                "controller.cp": ("C_p", 1.0, ""), "controller.ff_T_s": ("T", 1e3, " ms"),
                "controller.delay_uncertainty": ("dtau/tau_m", 1.0, "")}


def _setting(key: str, v: Any) -> str:
    if key in _LABEL_NAMES and isinstance(v, (int, float)) and not isinstance(v, bool):
        name, scale, unit = _LABEL_NAMES[key]
        return f"{name}={v * scale:.4g}{unit}"
    return f"{key.rsplit('.', 1)[-1]}={_fmt_value(v)}"


def sweep(analyses: Iterable[TrialAnalysis]) -> list[SweepCurve]:
    """One curve per loop configuration; labels are the controller plus what differs from the baseline.

    The baseline is the most common loop configuration (the controller aside), so a campaign's
    mismatch trials read e.g. ``sp (tau_m_s=0.03, delay_uncertainty=0.3333)``.
    """
    analyses = [a for a in analyses if a.config and (any(ax.points for ax in a.axes.values()) or a.curves)]
    if not analyses:
        return []

    def without_kind(cfg: dict) -> dict:
        loop = json.loads(json.dumps(loop_config(cfg)))
        loop.get("controller", {}).pop("kind", None)
        return loop

    keys = Counter(json.dumps(without_kind(a.config), sort_keys=True) for a in analyses)
    baseline = _flat(json.loads(keys.most_common(1)[0][0]))
    curves: dict[str, SweepCurve] = {}
    for a in analyses:
        key = json.dumps(loop_config(a.config), sort_keys=True)
        c = curves.get(key)
        if c is None:
            flat = _flat(without_kind(a.config))
            diffs = [_setting(k, v) for k, v in sorted(flat.items(), key=lambda kv: _LABEL_ORDER.get(kv[0], 9))
                     if baseline.get(k, object()) != v]
            kind = a.controller or "?"
            c = curves[key] = SweepCurve(kind, kind + (f" ({', '.join(diffs)})" if diffs else ""), a.config)
        c.trials.append(a.trial_id)
        for ax in a.axes.values():
            for p in ax.points:
                c.points.append(SweepPoint(p.freq_hz, p.h, a.trial_id, p.axis))
        for cv in a.curves:
            c.curves.append((a.trial_id, cv))
    for c in curves.values():
        c.points.sort(key=lambda p: p.freq_hz)
    order = {k: i for i, k in enumerate(("dual", "sp", "sp_tp", "sp_vff", "dccc", "blend"))}
    return sorted(curves.values(), key=lambda c: (c.label != c.controller, order.get(c.controller, 9), c.label))


# ----------------------------------------------------------------------------- text output

def format_trial(a: TrialAnalysis) -> str:
    head = [a.controller or "controller unknown"]
    head += [f"{ax} {d.get('type')}" for ax, d in (a.waveform or {}).items()]
    head += [f"{a.duration_s:g} s"] if a.duration_s else []
    head.append(f"analysed after {a.settle_s:g} s")
    lines = [f"{a.trial_id}: {', '.join(head)}" + ("" if a.ok else "  [INCOMPLETE]")]
    lines.append("  axis  f [Hz]    ETF [dB]  phase [deg]  rms [urad]  peak [urad]  pred rms [urad]")
    for ax, r in a.axes.items():
        if not r.driven:
            continue
        pts = r.points or [None]
        for i, p in enumerate(pts):
            first = i == 0
            lines.append(f"  {ax if first else ' ':4}  {_c(p.freq_hz if p else None, '7g')} {_c(p.db if p else None, '10.2f')} "
                         f"{_c(p.phase_deg if p else None, '11.1f')}  {_c(_u(r.rms) if first else None, '10.3f')}  "
                         f"{_c(_u(r.peak) if first else None, '10.3f')}  {_c(_u(r.pred_rms) if first else None, '14.3f')}")
    for c in a.curves:
        tr = c.trusted
        lines.append(f"  {c.axis}: H1 curve {c.band[0]:.3g}-{c.band[1]:.3g} Hz, {int(tr.sum())} of {tr.size} bins trusted "
                     f"(coherence >= {COHERENCE_MIN}), {c.segment_s:.1f} s segments")
    tm = a.timing
    parts = []
    if tm.frame_latency:
        parts.append(f"frame latency {tm.frame_latency.mean:.2f} ms (std {tm.frame_latency.std:.3f})")
    if tm.command_latency:
        parts.append(f"frame->command {tm.command_latency.mean:.2f} ms (max {tm.command_latency.max:.2f})")
    if tm.tick_interval:
        parts.append(f"tick {tm.tick_interval.mean:.3f} ms (jitter {tm.tick_interval.std:.4f})")
    if parts:
        lines.append("  timing: " + ", ".join(parts))
    ad = a.adaptation
    if ad is not None:
        ws = ", ".join(f"{ax} ({w[0]:+.3f}, {w[1]:+.3f})" for ax, w in ad.weights.items())
        lines.append(f"  blend: settled weights (w1, w2) {ws}; core C_p {ad.cp[-1]:.4g}; delay estimate "
                     f"{ad.tau_hat[-1] * 1e3:.2f} ms, model delay {ad.tau_m[-1] * 1e3:.2f} ms")
        for s in ad.steps:
            est = "never" if s.estimate_settle_s is None else f"{s.estimate_settle_s:.2f} s"
            mod = "never" if s.model_settle_s is None else f"{s.model_settle_s:.2f} s"
            lines.append(f"  delay step at {s.t_s:.2f} s: {s.from_s * 1e3:.1f} -> {s.to_s * 1e3:.1f} ms; estimate within "
                         f"1 ms after {est}, model delay after {mod}")
    lines.append(f"  dropped {a.dropped_total}" + (f" ({', '.join(f'{k}={v}' for k, v in a.dropped.items())})"
                                                   if a.dropped else "")
                 + f", faults {a.faults_total}" + (f" ({', '.join(f'{k}={v}' for k, v in sorted(a.faults.items()))})"
                                                   if a.faults else ""))
    for e in a.fault_effects:
        rec = ("to the end" if e.end_s is None else "not recovered" if e.recovery_s is None
               else f"recovered in {e.recovery_s:.3f} s")
        lines.append(f"  fault {e.label}: peak {_c(e.peak_urad, '.1f').strip()} urad, {rec}"
                     + (f", drive 0 after {e.drive_zero_ms:.1f} ms" if e.drive_zero_ms is not None else "")
                     + (f"; {', '.join(e.actions)}" if e.actions else ""))
    lines.append(f"  verdict: {a.verdict}" + (f": {a.reason}" if a.aborted else ""))
    return "\n".join(lines)


def _c(x: float | None, spec: str) -> str:
    width = int("".join(ch for ch in spec.split(".")[0] if ch.isdigit()) or 7)
    return f"{'-':>{width}}" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def format_sweep(curves: list[SweepCurve]) -> str:
    if not curves:
        return ""
    freqs = sorted({p.freq_hz for c in curves for p in c.points})
    if not freqs:
        return ""
    labels = [c.label for c in curves]
    widths = [max(7, len(s)) for s in labels]
    out = ["ETF |E/R| [dB] per loop configuration (measured)",
           "  f [Hz]  " + "  ".join(f"{s:>{w}}" for s, w in zip(labels, widths))]
    for f in freqs:
        row = []
        for c, w in zip(curves, widths):
            v = [p.db for p in c.points if math.isclose(p.freq_hz, f)]
            row.append(f"{v[0]:>{w}.1f}" if v else f"{'-':>{w}}")
        out.append(f"  {f:6g}  " + "  ".join(row))
    return "\n".join(out)
