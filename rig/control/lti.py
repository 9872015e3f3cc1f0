"""Small discrete LTI systems shared by the nodes (stepping) and the analysis (matrices).

A node steps a 1-3 state system thousands of times per simulated second; numpy's per-call
overhead dominates at that size, so :class:`FloatStepper` steps with plain Python floats.
The matrices come from scipy's ``cont2discrete``: the analytic ETF and the simulation use
the very same coefficients, which is what makes them comparable to a fraction of a dB.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DiscreteSS:
    """x[n+1] = A x[n] + B u[n],  y[n] = C x[n] + D u[n]  (SISO), sample time ``dt`` (s)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @staticmethod
    def from_continuous_ss(A, B, C, D, dt: float, method: str = "zoh") -> "DiscreteSS":
        import scipy.signal as sig  # imported when first needed: it costs seconds at a service's start

        Ad, Bd, Cd, Dd, _ = sig.cont2discrete((np.atleast_2d(A), np.atleast_2d(B), np.atleast_2d(C),
                                               np.atleast_2d(D)), dt, method=method)
        return DiscreteSS(np.asarray(Ad, float), np.asarray(Bd, float).reshape(-1, 1),
                          np.asarray(Cd, float).reshape(1, -1), np.asarray(Dd, float).reshape(1, 1), dt)

    @staticmethod
    def from_continuous_tf(num, den, dt: float, method: str = "bilinear") -> "DiscreteSS":
        import scipy.signal as sig

        A, B, C, D = sig.tf2ss(num, den)
        if A.size == 0:  # a pure gain
            return DiscreteSS(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)),
                              np.atleast_2d(D).astype(float), dt)
        return DiscreteSS.from_continuous_ss(A, B, C, D, dt, method)

    def freqresp(self, f_hz: np.ndarray | float) -> np.ndarray:
        """Frequency response at ``f_hz`` (Hz) of the discrete system."""
        f = np.atleast_1d(np.asarray(f_hz, float))
        z = np.exp(2j * np.pi * f * self.dt)
        out = np.empty(f.shape, complex)
        eye = np.eye(self.n)
        for i, zi in enumerate(z):
            g = self.D[0, 0]
            if self.n:
                g = g + (self.C @ np.linalg.solve(zi * eye - self.A, self.B))[0, 0]
            out[i] = g
        return out


def _compile_advance(A: tuple, B: tuple):
    """Generate ``advance(x, u) -> new x`` with the coefficients unrolled (no loops, no sums).

    For the 1-3 state systems stepped every physics tick this is ~4x faster than generic loops,
    and exact: the same floating-point operations in a fixed order.
    """
    n = len(A)
    if n == 0:
        return lambda x, u: x
    terms = []
    for i in range(n):
        parts = [f"{A[i][j]!r}*x[{j}]" for j in range(n) if A[i][j] != 0.0]
        if B[i] != 0.0:
            parts.append(f"{B[i]!r}*u")
        terms.append(" + ".join(parts) or "0.0")
    src = f"def advance(x, u):\n    return [{', '.join(terms)}]\n"
    ns: dict = {}
    exec(compile(src, "<FloatStepper>", "exec"), ns)  # noqa: S102 - generated from float literals only
    return ns["advance"]


def _compile_output(C: tuple, D: float):
    parts = [f"{c!r}*x[{j}]" for j, c in enumerate(C) if c != 0.0]
    if D != 0.0:
        parts.append(f"{D!r}*u")
    src = f"def output(x, u):\n    return {' + '.join(parts) or '0.0'}\n"
    ns: dict = {}
    exec(compile(src, "<FloatStepper>", "exec"), ns)  # noqa: S102
    return ns["output"]


class FloatStepper:
    """Steps a :class:`DiscreteSS` with plain floats (fast for tiny systems)."""

    __slots__ = ("_adv", "_out", "x")

    def __init__(self, ss: DiscreteSS) -> None:
        A = tuple(tuple(float(v) for v in row) for row in ss.A)
        B = tuple(float(v) for v in ss.B[:, 0]) if ss.n else ()
        C = tuple(float(v) for v in ss.C[0]) if ss.n else ()
        self._adv = _compile_advance(A, B)
        self._out = _compile_output(C, float(ss.D[0, 0]))
        self.x = [0.0] * ss.n

    def output(self, u: float) -> float:
        """y[n] for input u[n] (does not advance)."""
        return self._out(self.x, u)

    def advance(self, u: float) -> None:
        self.x = self._adv(self.x, u)

    def step(self, u: float) -> float:
        x = self.x
        y = self._out(x, u)
        self.x = self._adv(x, u)
        return y

    def reset(self) -> None:
        self.x = [0.0] * len(self.x)
