"""Online delay identification and the safe re-tune it drives, as maths (numbers in and out).

* :class:`StampDelayEstimator`: where the camera's clock is shared with the controller (same
  host, or PTP), every frame says when it was exposed; its delay is ``arrival - stamp``. The
  estimate is the median of the last few frames (one late frame does not move it).
* :func:`follow`: the model delay moves towards the estimate at a bounded rate, so the Smith
  model never jumps (a jump of the delayed model output would be a step in r).
* :class:`GainSchedule`: the gain sets the re-tune may use, one per cell of a delay grid, each
  checked before first use by a caller-supplied test (the exact sampled-data loop at every
  allowed weighting, with the model delay at the cell's edges and the true delay anywhere
  within the design uncertainty). A set that fails is backed off (its core gain lowered) until
  it passes or is given up; the model delay is then kept out of that cell. So the loop never
  runs a gain set that the analysis has not found stable.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Callable, Generic, TypeVar


class StampDelayEstimator:
    """Median of the last ``frames`` measured frame delays (ns)."""

    def __init__(self, frames: int) -> None:
        self.window: deque[int] = deque(maxlen=max(1, frames))

    def add(self, delay_ns: int) -> int:
        self.window.append(delay_ns)
        ordered = sorted(self.window)
        n = len(ordered)
        return ordered[n // 2] if n % 2 else (ordered[n // 2 - 1] + ordered[n // 2]) // 2

    @property
    def estimate_ns(self) -> int | None:
        if not self.window:
            return None
        ordered = sorted(self.window)
        n = len(ordered)
        return ordered[n // 2] if n % 2 else (ordered[n // 2 - 1] + ordered[n // 2]) // 2


def follow(current: float, target: float, max_step: float) -> float:
    """``current`` moved towards ``target`` by at most ``max_step``."""
    if target > current + max_step:
        return current + max_step
    if target < current - max_step:
        return current - max_step
    return target


G = TypeVar("G")


@dataclass(frozen=True)
class Entry(Generic[G]):
    """One cell of the schedule: centred on ``tau_s``, the gains, and what the check found."""

    tau_s: float
    gains: G | None             # None: no stable gain set was found for this cell
    radius: float               # worst spectral radius over the check (< 1: stable)
    backed_off: int             # how many times the core gain was lowered to pass


class GainSchedule(Generic[G]):
    """Gain sets on a delay grid ``lo, lo + step, ... <= hi``, built and checked on first use.

    ``design(tau_s, back_off)`` proposes the gains for a cell (``back_off`` = 0, 1, ...: each a
    more cautious proposal), ``check(tau_s, gains)`` returns the worst spectral radius of the
    loop over what the cell must tolerate. A proposal is accepted if it is below ``margin``.
    """

    def __init__(self, lo: float, hi: float, step: float, design: Callable[[float, int], G],
                 check: Callable[[float, G], float], margin: float = 0.995, tries: int = 4) -> None:
        if not (step > 0 and hi >= lo):
            raise ValueError("schedule needs step > 0 and hi >= lo")
        self.lo, self.step = lo, step
        self.n = int(math.floor((hi - lo) / step + 1e-9)) + 1
        self.design, self.check = design, check
        self.margin, self.tries = margin, tries
        self._entries: dict[int, Entry[G]] = {}

    def index(self, tau_s: float) -> int:
        return min(self.n - 1, max(0, int(round((tau_s - self.lo) / self.step))))

    def centre(self, i: int) -> float:
        return self.lo + i * self.step

    def cell(self, i: int) -> tuple[float, float]:
        c = self.centre(i)
        return c - 0.5 * self.step, c + 0.5 * self.step

    def entry(self, i: int) -> Entry[G]:
        e = self._entries.get(i)
        if e is None:
            tau = self.centre(i)
            worst = math.inf
            e = Entry(tau, None, math.inf, self.tries)
            for k in range(self.tries + 1):
                gains = self.design(tau, k)
                radius = self.check(tau, gains)
                worst = min(worst, radius)
                if radius < self.margin:
                    e = Entry(tau, gains, radius, k)
                    break
            else:
                e = Entry(tau, None, worst, self.tries)
            self._entries[i] = e
        return e

    def usable_range(self, i_from: int, i_to: int) -> int:
        """The furthest cell from ``i_from`` towards ``i_to`` reachable through usable cells."""
        step = 1 if i_to >= i_from else -1
        last = i_from
        for i in range(i_from, i_to + step, step):
            if self.entry(i).gains is None:
                break
            last = i
        return last
