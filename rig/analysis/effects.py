"""What each injected fault did to the loop, from a trial's messages alone (log or live).

For every fault (its FAULT_START / FAULT_END events, rig.core.faultplan) :func:`fault_effects`
measures, on the bench's truth (true error E = R - Y, the drive applied at the motor) and the
servo's motor blocks (the velocity command it used):

* ``peak_urad``: the largest true error (either axis) from the fault's start until the loop has
  recovered (or the trial ended);
* ``recovery_s``: from the fault's end until the error is back within tolerance and stays there
  for :data:`SETTLED_S` (None: not recovered before the trial ended); the tolerance is twice the
  trial's peak error away from every fault (after settling, outside each fault and the
  :data:`AFTER_S` that follow it), and at least :data:`FLOOR_URAD`;
* ``drive_zero_ms`` / ``vcmd_zero_ms``: when, after the fault's start, the drive at the motor and
  the velocity command the servo used first reached zero on both axes (None: they never did);
* ``actions``: the faults the rig's own nodes raised in that span (``source.code``): what it did.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from rig.core import messages as m
from rig.core.faults import is_summary
from rig.signals.metrics import Signals

SETTLED_S = 0.2          # the error must stay within tolerance this long to count as recovered
FLOOR_URAD = 10.0        # the tolerance is never tighter than this
AFTER_S = 1.0            # the error's reference excludes this long after each fault


@dataclass
class FaultEffect:
    index: int
    kind: str
    label: str
    start_s: float
    end_s: float | None
    peak_urad: float | None = None
    recovery_s: float | None = None
    drive_zero_ms: float | None = None
    vcmd_zero_ms: float | None = None
    actions: tuple[str, ...] = ()

    @property
    def recovered(self) -> bool:
        return self.recovery_s is not None

    def to_dict(self) -> dict:
        return {"index": self.index, "kind": self.kind, "label": self.label, "start_s": self.start_s,
                "end_s": self.end_s, "peak_urad": self.peak_urad, "recovery_s": self.recovery_s,
                "drive_zero_ms": self.drive_zero_ms, "vcmd_zero_ms": self.vcmd_zero_ms,
                "actions": list(self.actions)}

    def summary(self) -> str:
        """One phrase: ``frame_drop@3s:0.5s (peak 80.1 urad, recovered in 0.14 s)``."""
        parts = []
        if self.peak_urad is not None:
            parts.append(f"peak {self.peak_urad:.1f} urad")
        if self.end_s is None:
            parts.append("to the end")
        elif self.recovery_s is None:
            parts.append("not recovered")
        else:
            parts.append(f"recovered in {self.recovery_s:.2f} s")
        return f"{self.label} ({', '.join(parts)})"


def faults_of_events(events: list, origin_s: float = 0.0) -> list[tuple[int, dict, float, float | None]]:
    """(index, description, start s, end s or None) of every fault the events announce, in s from
    ``origin_s`` (the trial's start on the clock that stamped them)."""
    found: dict[int, list] = {}
    for ev in events:
        if ev.kind not in (m.EventKind.FAULT_START, m.EventKind.FAULT_END):
            continue
        try:
            d = json.loads(ev.json)
            i = int(d["index"])
        except (ValueError, KeyError, TypeError):
            continue
        entry = found.setdefault(i, [d, None, None])
        entry[1 if ev.kind == m.EventKind.FAULT_START else 2] = ev.header.stamp_ns * 1e-9 - origin_s
    return [(i, d, s, e) for i, (d, s, e) in sorted(found.items()) if s is not None]


def fault_effects(truth: Signals, motor: Signals, events: list, faults: list, settle_s: float,
                  end_s: float | None = None, origin_s: float = 0.0) -> list[FaultEffect]:
    """The effect of every announced fault (``events``: TrialEvents, ``faults``: Fault messages);
    ``truth`` and ``motor`` on the trial's time, the messages stamped ``origin_s`` later."""
    t = truth.t
    if not t.size:
        return []
    err = np.maximum(np.abs(truth["target_x"] - truth["mirror_x"]), np.abs(truth["target_y"] - truth["mirror_y"]))
    end = float(t[-1]) if end_s is None else end_s
    drive_zero = ((truth["drive_x"] == 0.0) & (truth["drive_y"] == 0.0)) if "drive_x" in truth.values else None
    vcmd_zero = ((motor["vcmd_x"] == 0.0) & (motor["vcmd_y"] == 0.0)) if motor.t.size else None
    raised = [f for f in faults if not is_summary(f)]
    announced = faults_of_events(events, origin_s)
    quiet = t >= settle_s                       # the loop away from every fault: the reference
    for _, _, start, stop in announced:
        quiet &= (t < start) | (t > (end if stop is None else stop) + AFTER_S)
    base = err[quiet]
    tol = max(2.0 * float(base.max()) if base.size else 0.0, FLOOR_URAD * 1e-6)
    out = []
    for index, d, start, stop in announced:
        fe = FaultEffect(index, str(d.get("kind")), str(d.get("label", d.get("kind"))), start, stop)
        until = end
        if stop is not None:
            rec = _settled_from(t, err, stop, tol)
            if rec is not None:
                fe.recovery_s = max(0.0, rec - stop)
                until = max(rec, stop)
        span = (t >= start) & (t <= until)
        if span.any():
            fe.peak_urad = float(err[span].max()) * 1e6
        fe.drive_zero_ms = _first_ms(t, drive_zero, start, stop if stop is not None else end)
        if vcmd_zero is not None:
            fe.vcmd_zero_ms = _first_ms(motor.t, vcmd_zero, start, stop if stop is not None else end)
        lo, hi = int((start + origin_s) * 1e9), int((until + 0.1 + origin_s) * 1e9)
        fe.actions = tuple(sorted({f"{f.header.source}.{f.code}" for f in raised if lo <= f.header.stamp_ns <= hi}))
        out.append(fe)
    return out


def _settled_from(t: np.ndarray, err: np.ndarray, after: float, tol: float) -> float | None:
    """The first time >= ``after`` from which ``err`` stays <= ``tol`` for SETTLED_S (None: never)."""
    sel = t >= after
    ts, bad = t[sel], err[sel] > tol
    if not ts.size:
        return None
    idx = np.flatnonzero(bad)
    # Candidates: the first sample and each sample after a violation, if within tolerance itself.
    cands = np.concatenate(([0], idx + 1))
    cands = cands[cands < ts.size]
    cands = cands[~bad[cands]]
    if not cands.size:
        return None
    nxt = np.searchsorted(idx, cands)           # the next violation after each candidate
    nxt_t = np.where(nxt < idx.size, ts[idx[np.minimum(nxt, max(idx.size - 1, 0))]] if idx.size else np.inf, np.inf)
    ok = (nxt_t - ts[cands] >= SETTLED_S) & (ts[-1] - ts[cands] >= SETTLED_S)
    hits = np.flatnonzero(ok)
    return float(ts[cands[hits[0]]]) if hits.size else None


def _first_ms(t: np.ndarray, flag: np.ndarray | None, start: float, stop: float) -> float | None:
    if flag is None:
        return None
    sel = np.flatnonzero(flag & (t >= start) & (t <= stop))
    return None if not sel.size else (float(t[sel[0]]) - start) * 1e3


def verdict_of_event(ev) -> dict:
    """The verdict a TRIAL_STOP event carries (rig.runners.verdict; {} for logs from before verdicts)."""
    try:
        d = json.loads(ev.json or "{}")
    except ValueError:
        return {}
    return d if isinstance(d, dict) and "verdict" in d else {}
