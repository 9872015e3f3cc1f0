"""Small discrete LTI systems shared by the nodes (stepping) and the analysis (matrices).

A node steps a 1-3 state system thousands of times per simulated second; numpy's per-call
overhead dominates at that size, so :class:`FloatStepper` steps with plain Python floats.
The analytic ETF and the simulation use the very same coefficients, which is what makes them
comparable to a fraction of a dB. They are computed as ``scipy.signal.cont2discrete`` and
``tf2ss`` compute them, operation for operation on ``scipy.linalg`` (tests/test_lti.py checks
them bit for bit against scipy.signal): importing scipy.signal costs ~0.9 s of CPU (it pulls
scipy.stats, interpolate and optimize), which every service would pay at each start and restart
for these two conversions.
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
        Ad, Bd, Cd, Dd = cont2discrete(np.atleast_2d(A), np.atleast_2d(B), np.atleast_2d(C), np.atleast_2d(D),
                                       dt, method)
        return DiscreteSS(np.asarray(Ad, float), np.asarray(Bd, float).reshape(-1, 1),
                          np.asarray(Cd, float).reshape(1, -1), np.asarray(Dd, float).reshape(1, 1), dt)

    @staticmethod
    def from_continuous_tf(num, den, dt: float, method: str = "bilinear") -> "DiscreteSS":
        A, B, C, D = tf2ss(num, den)
        if A.size == 0:  # a pure gain
            return DiscreteSS(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)),
                              np.atleast_2d(D).astype(float), dt)
        return DiscreteSS.from_continuous_ss(A, B, C, D, dt, method)

    def freqresp(self, f_hz: np.ndarray | float) -> np.ndarray:
        """Frequency response at ``f_hz`` (Hz) of the discrete system: D + C (zI - A)^-1 B at
        z = exp(2 pi j f dt), solved for every frequency in one batched call."""
        f = np.atleast_1d(np.asarray(f_hz, float))
        z = np.exp(2j * np.pi * f * self.dt)
        if not self.n:
            return np.full(f.shape, self.D[0, 0], complex)
        M = z.reshape(-1, 1, 1) * np.eye(self.n) - self.A
        x = np.linalg.solve(M, np.broadcast_to(self.B, (z.size,) + self.B.shape))
        return (self.D[0, 0] + (self.C @ x)[:, 0, 0]).reshape(f.shape)


def cont2discrete(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, dt: float,
                  method: str = "zoh") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``scipy.signal.cont2discrete((a, b, c, d), dt, method)`` for ``zoh`` and ``bilinear``
    (the generalised bilinear transform at alpha = 1/2), with scipy's own operations in its order."""
    from scipy import linalg

    if method == "zoh":
        em_upper = np.hstack((a, b))
        em_lower = np.hstack((np.zeros((b.shape[1], a.shape[0])), np.zeros((b.shape[1], b.shape[1]))))
        ms = linalg.expm(dt * np.vstack((em_upper, em_lower)))[:a.shape[0], :]
        return ms[:, 0:a.shape[1]], ms[:, a.shape[1]:], c, d
    if method in ("bilinear", "tustin"):
        alpha = 0.5
        ima = np.eye(a.shape[0]) - alpha*dt*a
        ad = linalg.solve(ima, np.eye(a.shape[0]) + (1.0-alpha)*dt*a)
        bd = linalg.solve(ima, dt*b)
        cd = linalg.solve(ima.transpose(), c.transpose()).transpose()
        return ad, bd, cd, d + alpha*np.dot(c, bd)
    raise ValueError(f"unknown discretisation method {method!r} (zoh, bilinear)")


def tf2ss(num, den) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``scipy.signal.tf2ss`` for a proper SISO transfer function: the controller canonical form
    (num and den highest power first)."""
    num = np.atleast_1d(np.asarray(num))
    den = np.trim_zeros(np.atleast_1d(np.asarray(den)), "f")
    if num.ndim != 1 or den.ndim != 1 or not den.size:
        raise ValueError(f"not a SISO transfer function: num={num!r}, den={den!r}")
    if len(num) > len(den):
        raise ValueError("improper transfer function: num is longer than den")
    num, den = num / den[0], den / den[0]
    num = np.hstack((np.zeros(len(den) - len(num), dtype=num.dtype), num))
    D = np.atleast_2d(num[0])
    if len(den) == 1:
        return np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), D
    A = np.r_[-np.array([den[1:]]), np.eye(len(den) - 2, len(den) - 1)]
    B = np.eye(len(den) - 1, 1)
    C = np.array([num[1:]]) - np.outer(num[0], den[1:])
    return A, B, C, D.reshape((1, 1))


def _advance_expr(A: tuple, B: tuple, x: str = "x", u: str = "u") -> str:
    """The new state of x[k+1] = A x[k] + B u[k] as a list display, the coefficients unrolled."""
    terms = []
    for i in range(len(A)):
        parts = [f"{A[i][j]!r}*{x}[{j}]" for j in range(len(A)) if A[i][j] != 0.0]
        if B[i] != 0.0:
            parts.append(f"{B[i]!r}*{u}")
        terms.append(" + ".join(parts) or "0.0")
    return f"[{', '.join(terms)}]"


def _output_expr(C: tuple, D: float, x: str = "x", u: str = "u") -> str:
    parts = [f"{c!r}*{x}[{j}]" for j, c in enumerate(C) if c != 0.0]
    if D != 0.0:
        parts.append(f"{D!r}*{u}")
    return " + ".join(parts) or "0.0"


def _generated(src: str, name: str):
    ns: dict = {}
    exec(compile(src, "<FloatStepper>", "exec"), ns)  # noqa: S102 - generated from float literals only
    return ns[name]


def _compile_advance(A: tuple, B: tuple):
    """Generate ``advance(x, u) -> new x`` with the coefficients unrolled (no loops, no sums).

    For the 1-3 state systems stepped every physics tick this is ~4x faster than generic loops,
    and exact: the same floating-point operations in a fixed order.
    """
    if len(A) == 0:
        return lambda x, u: x
    return _generated(f"def advance(x, u):\n    return {_advance_expr(A, B)}\n", "advance")


def _compile_output(C: tuple, D: float):
    return _generated(f"def output(x, u):\n    return {_output_expr(C, D)}\n", "output")


def compile_tick(systems: list["FloatStepper"], outputs: list[tuple[int, tuple]]):
    """One generated function for a tick of several systems: ``tick(x0, .., u0, ..) -> (new x0,
    .., y0, ..)`` advances system k's state ``xk`` by its input ``uk`` and evaluates each output
    ``(k, C)`` (C x, no feedthrough) on system k's new state. The floating-point operations are
    exactly those of the systems' own ``advance`` and of :func:`_compile_output` with the same C,
    in the same order: only the calls between them are saved (the bench's physics tick)."""
    n = len(systems)
    xs, us = [f"x{k}" for k in range(n)], [f"u{k}" for k in range(n)]
    lines = [f"def tick({', '.join(xs + us)}):"]
    for k, s in enumerate(systems):
        A, B = s.coefficients
        lines.append(f"    {xs[k]} = {_advance_expr(A, B, xs[k], us[k]) if A else xs[k]}")
    ys = [_output_expr(C, 0.0, xs[k]) for k, C in outputs]
    lines.append(f"    return ({', '.join(xs + ys)},)")
    return _generated("\n".join(lines) + "\n", "tick")


class FloatStepper:
    """Steps a :class:`DiscreteSS` with plain floats (fast for tiny systems)."""

    __slots__ = ("_adv", "_out", "x", "coefficients", "output_coefficients")

    def __init__(self, ss: DiscreteSS) -> None:
        A = tuple(tuple(float(v) for v in row) for row in ss.A)
        B = tuple(float(v) for v in ss.B[:, 0]) if ss.n else ()
        C = tuple(float(v) for v in ss.C[0]) if ss.n else ()
        self.coefficients = (A, B)             # (as floats: what the generated functions hold)
        self.output_coefficients = (C, float(ss.D[0, 0]))
        self._adv = _compile_advance(A, B)
        self._out = _compile_output(C, float(ss.D[0, 0]))
        self.x = [0.0] * ss.n

    @property
    def compiled(self) -> tuple:
        """``(advance(x, u) -> new x, output(x, u) -> y)``: the generated functions themselves, for
        a node that steps several systems every tick without a method call per system."""
        return self._adv, self._out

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
