"""Distributions of a Monte-Carlo campaign's figures: median and 5-95 % per figure, from its index.

A Monte-Carlo group's trials (rows of ``index.json`` with a ``montecarlo`` entry) fall into
cells (controller x waveform x variant); in each cell every figure of the index (ETF, phase,
RMS and peak error, prediction error, latencies, drops, faults) gets its spread over the draws
that ran. Draws that failed (e.g. a loop the rig refused) are counted, not averaged in. The
report (:mod:`rig.analysis.report`) only renders these objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# Figures of an index row's results, in the order they are shown; a trailing _x / _y is the axis.
FIGURES = ("etf_db", "etf_phase_deg", "rms_urad", "peak_urad", "pred_rms_urad",
           "frame_latency_ms", "command_latency_ms", "tick_jitter_ms", "dropped", "faults")
LABELS = {"etf_db": "ETF |E/R| [dB]", "etf_phase_deg": "ETF phase [deg]", "rms_urad": "RMS error [urad]",
          "peak_urad": "peak error [urad]", "pred_rms_urad": "prediction RMS error [urad]",
          "frame_latency_ms": "frame latency [ms]", "command_latency_ms": "command latency [ms]",
          "tick_jitter_ms": "tick jitter [ms]", "dropped": "dropped messages", "faults": "faults"}


@dataclass
class Spread:
    """One figure over the draws of a cell."""
    figure: str                  # index column, e.g. "etf_db_x"
    values: np.ndarray           # per draw that gave a value, in draw order
    draws: np.ndarray            # the draw numbers of those values

    @property
    def n(self) -> int:
        return int(self.values.size)

    def percentile(self, q: float) -> float:
        return float(np.percentile(self.values, q)) if self.n else math.nan

    @property
    def median(self) -> float:
        return self.percentile(50)

    @property
    def p5(self) -> float:
        return self.percentile(5)

    @property
    def p95(self) -> float:
        return self.percentile(95)

    @property
    def label(self) -> str:
        base, axis = _split(self.figure)
        return LABELS.get(base, base) + (f", {axis} axis" if axis else "")


@dataclass
class Cell:
    """The draws of one controller x waveform x variant of a Monte-Carlo group."""
    group: str
    controller: str
    waveform: str
    variant: str
    draws: int = 0               # trials in the index
    failed: list[str] = field(default_factory=list)        # "id: reason" of draws without results
    spreads: list[Spread] = field(default_factory=list)
    parameters: dict[str, Spread] = field(default_factory=dict)   # dispersed key -> its drawn values

    @property
    def name(self) -> str:
        return " / ".join(s for s in (self.group, self.controller, self.waveform, self.variant) if s)

    def spread(self, figure: str) -> Spread | None:
        return next((s for s in self.spreads if s.figure == figure), None)


def _split(figure: str) -> tuple[str, str]:
    if figure[-2:] in ("_x", "_y"):
        return figure[:-2], figure[-1]
    return figure, ""


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def montecarlo_cells(index: dict | None) -> list[Cell]:
    """The cells of every Monte-Carlo group in a campaign index (empty without any)."""
    cells: dict[tuple, Cell] = {}
    rows: dict[tuple, list[dict]] = {}
    for r in (index or {}).get("trials", []):
        if "montecarlo" not in r:
            continue
        key = (r.get("group", ""), r.get("controller", ""), r.get("waveform", ""), r.get("variant", ""))
        cells.setdefault(key, Cell(*key))
        rows.setdefault(key, []).append(r)
    for key, cell in cells.items():
        mine = sorted(rows[key], key=lambda r: r["montecarlo"]["draw"])
        cell.draws = len(mine)
        ok = [r for r in mine if r.get("status") in ("ran", "skipped") and r.get("results")]
        cell.failed = [f"{r['id']}: {r.get('reason', '')}" for r in mine if r not in ok]
        names = sorted({k for r in ok for k, v in r["results"].items() if _number(v) and _split(k)[0] in FIGURES},
                       key=lambda k: (FIGURES.index(_split(k)[0]), _split(k)[1]))
        for name in names:
            pairs = [(r["montecarlo"]["draw"], float(r["results"][name])) for r in ok
                     if _number(r["results"].get(name))]
            cell.spreads.append(Spread(name, np.array([v for _, v in pairs]), np.array([d for d, _ in pairs])))
        keys = sorted({k for r in mine for k in r["montecarlo"].get("values", {})})
        for k in keys:
            pairs = [(r["montecarlo"]["draw"], r["montecarlo"]["values"][k]) for r in ok
                     if _number(r["montecarlo"]["values"].get(k))]
            cell.parameters[k] = Spread(k, np.array([v for _, v in pairs]), np.array([d for d, _ in pairs]))
    return [cells[k] for k in sorted(cells)]
