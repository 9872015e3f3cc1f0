"""Physical models of the bench and the velocity-loop design, from Section VI of the paper.

* Tracking mirror, eq. (26): rate/drive = 2.3 s / (0.00072 s^2 + 0.0202 s + 1) * 1/(0.0005 s + 1).
  Read as a voice-coil mirror on a flexure: the drive passes a 0.5 ms driver lag, the
  flexure turns it into an angle (resonance ~5.9 Hz, the "7 Hz" peak of Fig. 7), and the
  gyro sees the angle's rate. States: [drive lag i, angle theta, rate omega].
* Target mirror: a well-damped second-order mirror (its own dynamics, default 250 Hz).
* Velocity controller C_v = K (1 + w_i/s)^2: double integral action because the plant's
  rate response has a zero at s = 0 (a flexure mirror holds no rate at DC), proportional
  near the crossover where the plant behaves like an integrator. The crossover follows
  the configured loop rate (f_c = min(150 Hz, f_s/25)) so a 1 kHz loop closed across
  processes is designed as carefully as the bench's 5 kHz one; margins are reported.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from rig.control.lti import DiscreteSS


def tracking_mirror_ss(gain: float = 2.3, a2: float = 0.00072, a1: float = 0.0202, lag: float = 0.0005):
    """Continuous state space of G_v with outputs [angle, rate] rows in C (use C[0] / C[1])."""
    A = np.array([[-1.0 / lag, 0.0, 0.0],
                  [0.0, 0.0, 1.0],
                  [gain / a2, -1.0 / a2, -a1 / a2]])
    B = np.array([[1.0 / lag], [0.0], [0.0]])
    C_angle = np.array([[0.0, 1.0, 0.0]])
    C_rate = np.array([[0.0, 0.0, 1.0]])
    return A, B, C_angle, C_rate


def target_mirror_ss(bandwidth_hz: float = 250.0, damping: float = 0.8):
    """Continuous state space of the target mirror (unit DC gain), states [angle, rate]."""
    wn = 2 * np.pi * bandwidth_hz
    A = np.array([[0.0, 1.0], [-wn * wn, -2 * damping * wn]])
    B = np.array([[0.0], [wn * wn]])
    C = np.array([[1.0, 0.0]])
    return A, B, C


def discretize_plant(dt: float, **params) -> tuple[DiscreteSS, np.ndarray]:
    """ZOH-exact discrete tracking mirror (output: angle) and the rate output row."""
    A, B, C_angle, C_rate = tracking_mirror_ss(**params)
    ss = DiscreteSS.from_continuous_ss(A, B, C_angle, np.zeros((1, 1)), dt, "zoh")
    return ss, C_rate.astype(float)


@dataclass(frozen=True)
class VelocityLoopDesign:
    """C_v discretised at the loop rate, with the margins of the sampled loop."""

    controller: DiscreteSS
    rate_hz: float
    crossover_hz: float
    gain: float
    integral_hz: float
    phase_margin_deg: float
    gain_margin_db: float          # upper gain margin (above crossover)
    bandwidth_hz: float            # -3 dB of the closed loop V = rate / rate command
    peak_db: float                 # resonance peak of V
    stable: bool

    def summary(self) -> str:
        return (f"C_v at {self.rate_hz:g} Hz: crossover {self.crossover_hz:.0f} Hz, PM {self.phase_margin_deg:.0f} deg, "
                f"GM {self.gain_margin_db:.1f} dB, |V| -3 dB at {self.bandwidth_hz:.0f} Hz, peak {self.peak_db:.1f} dB")


@functools.lru_cache(maxsize=64)
def design_velocity_loop(rate_hz: float, crossover_hz: float | None = None, **plant) -> VelocityLoopDesign:
    """Design C_v = K (1 + w_i/s)^2 for the loop rate and report the sampled loop's margins."""
    dt = 1.0 / rate_hz
    fc = crossover_hz if crossover_hz is not None else min(150.0, rate_hz / 25.0)
    wc = 2 * np.pi * fc
    wi = wc / 8.0
    unit = DiscreteSS.from_continuous_tf(np.polymul([1, wi], [1, wi]), [1, 0, 0], dt, "bilinear")
    A, B, _, C_rate = tracking_mirror_ss(**plant)
    plant_rate = DiscreteSS.from_continuous_ss(A, B, C_rate, np.zeros((1, 1)), dt, "zoh")
    k = 1.0 / abs(unit.freqresp(fc)[0] * plant_rate.freqresp(fc)[0])
    ctrl = DiscreteSS(unit.A, unit.B, unit.C * k, unit.D * k, dt)

    f = np.logspace(-1, np.log10(0.499 * rate_hz), 3000)
    L = ctrl.freqresp(f) * plant_rate.freqresp(f)
    V = L / (1 + L)
    mag = np.abs(L)
    cross = np.where(np.diff(np.sign(mag - 1.0)) != 0)[0]
    pm = (min(_wrap180(180.0 + np.degrees(np.angle(L[i]))) for i in cross) if len(cross) else float("nan"))
    above = f > fc
    ph = np.angle(L)
    gm_idx = [i for i in np.where((np.diff(np.sign(ph)) != 0) & (np.abs(ph[:-1]) > np.pi / 2))[0] if above[i]]
    gm = -20 * np.log10(mag[gm_idx[0]]) if gm_idx else float("inf")
    below = np.where(np.abs(V) < 1 / np.sqrt(2))[0]
    below = below[f[below] > 1.0]
    bw = float(f[below[0]]) if len(below) else float(f[-1])
    stable = _closed_loop_stable(ctrl, plant_rate)
    return VelocityLoopDesign(ctrl, rate_hz, fc, k, wi / (2 * np.pi), float(pm), float(gm), bw,
                              float(20 * np.log10(np.abs(V).max())), stable)


def _wrap180(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def _closed_loop_stable(ctrl: DiscreteSS, plant: DiscreteSS) -> bool:
    """Spectral radius < 1 of the loop in the bench's order: measure, compute drive, hold."""
    # plant: x+ = Ap x + Bp m; w = Cp x.  ctrl: m = Cc xc + Dc (-w), xc+ = Ac xc + Bc (-w)
    Ap, Bp, Cp = plant.A, plant.B, plant.C
    Ac, Bc, Cc, Dc = ctrl.A, ctrl.B, ctrl.C, ctrl.D
    top = np.hstack([Ap - Bp @ Dc @ Cp, Bp @ Cc])
    bot = np.hstack([-Bc @ Cp, Ac])
    M = np.vstack([top, bot])
    # The rate plant's zero at s = 0 cancels one of C_v's integrators: one closed-loop pole
    # stays at z = 1. It is the angle integrating the rate (the position plant V/s), which the
    # outer loop closes; every other pole must lie inside the unit circle.
    lam = np.linalg.eigvals(M)
    rest = np.delete(lam, np.argmin(np.abs(lam - 1.0)))
    return bool(np.max(np.abs(rest)) < 1.0 - 1e-9)


@dataclass(frozen=True)
class RateObserver:
    """A state observer of the tracking mirror (26) at a servo's rate: the gyro rate the drive
    should produce, corrected by the measurement (current-estimator form). Its innovation (measured
    minus predicted rate) is near zero while the gyro and the motor behave like the model, and
    grows when either does not (a stuck or biased gyro, a drive that does not reach the coils, a
    mirror at its stop). Gains place the estimator's poles at ``bandwidth_hz``, so it forgets a
    wrong initial state within a few 1/bandwidth.

    ``step(x, u, y)`` advances the estimate ``x`` (a 3-list, in place) over one period of drive
    ``u``, corrects it with the measured rate ``y`` and returns the innovation; it is generated
    with the coefficients unrolled (rig.control.lti), as it runs every servo cycle on both axes."""

    A: tuple
    B: tuple
    C: tuple
    L: tuple
    step: Callable[[list, float, float], float] = field(repr=False, compare=False)

    @staticmethod
    @functools.lru_cache(maxsize=16)
    def design(dt: float, bandwidth_hz: float = 20.0) -> "RateObserver":
        A, B, _, C_rate = tracking_mirror_ss()
        d = DiscreteSS.from_continuous_ss(A, B, C_rate, np.zeros((1, 1)), dt, "zoh")
        w = 2 * np.pi * bandwidth_hz
        poles = np.exp(-dt * w * np.array([1.0, 1.1, 1.2]))
        # Current estimator: e+ = (A - L C A) e, placed as the dual of (A^T, (C A)^T).
        L = _ackermann(d.A.T, (d.C @ d.A).T, poles).T
        Ad = tuple(tuple(float(v) for v in row) for row in d.A)
        Bd = tuple(float(v) for v in d.B[:, 0])
        Cd = tuple(float(v) for v in d.C[0])
        Ld = tuple(float(v) for v in L[:, 0])
        return RateObserver(Ad, Bd, Cd, Ld, _compile_observer(Ad, Bd, Cd, Ld))


def _ackermann(F: np.ndarray, G: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """The state feedback K (1 x n) that puts the poles of F - G K at ``poles``, for one input.

    With one input the gain is unique: Ackermann's formula gives the gain that
    ``scipy.signal.place_poles`` finds iteratively (to 1e-9 relative here: tests/test_lti.py),
    without importing scipy.signal (~0.9 s of CPU at every start of the servo)."""
    n = F.shape[0]
    ctrb = np.hstack([np.linalg.matrix_power(F, k) @ G for k in range(n)])
    p_of_F = np.eye(n)
    for p in poles:
        p_of_F = p_of_F @ (F - p * np.eye(n))
    last = np.zeros((1, n))
    last[0, -1] = 1.0
    return last @ np.linalg.solve(ctrb, p_of_F)


def _compile_observer(A: tuple, B: tuple, C: tuple, L: tuple) -> Callable[[list, float, float], float]:
    n = len(A)
    lines = ["def step(x, u, y):"]
    for i in range(n):
        terms = [f"{A[i][j]!r}*x[{j}]" for j in range(n) if A[i][j] != 0.0] + ([f"{B[i]!r}*u"] if B[i] else [])
        lines.append(f"    p{i} = {' + '.join(terms) or '0.0'}")
    lines.append(f"    innov = y - ({' + '.join(f'{C[i]!r}*p{i}' for i in range(n) if C[i] != 0.0) or '0.0'})")
    for i in range(n):
        lines.append(f"    x[{i}] = p{i} + {L[i]!r}*innov")
    lines.append("    return innov")
    ns: dict = {}
    exec(compile("\n".join(lines) + "\n", "<RateObserver>", "exec"), ns)  # noqa: S102 - float literals only
    return ns["step"]
