"""Building blocks of the Smith-predictor controllers as maths (used by the controller node and by
the exact sampled-data analysis alike): the fractional delay of the model output and F."""

from __future__ import annotations

import math
from dataclasses import dataclass

from rig.control.lti import DiscreteSS


def feedforward_filter(T: float, dt: float) -> DiscreteSS:
    """F = 1/(1 + T s), Tustin at the controller rate."""
    return DiscreteSS.from_continuous_tf([1.0], [T, 1.0], dt, "bilinear")


@dataclass(frozen=True)
class DelayTaps:
    """y(t - tau) = w0 * y[j - q] + w1 * y[j - q - 1] for a piecewise-linear y sampled at dt."""

    q: int
    w0: float
    w1: float

    @staticmethod
    def of_ns(tau_ns: int, dt_ns: int) -> "DelayTaps":
        q, rem = divmod(tau_ns, dt_ns)
        phi = rem / dt_ns
        return DelayTaps(q, 1.0 - phi, phi)

    @staticmethod
    def of(tau_s: float, dt_s: float) -> "DelayTaps":
        ticks = tau_s / dt_s
        q = math.floor(ticks + 1e-9)
        phi = ticks - q
        if phi < 1e-9:
            phi = 0.0
        return DelayTaps(q, 1.0 - phi, phi)
