"""Exact ETF of the sampled-data, multi-rate loop that the virtual rig simulates (one axis).

The loop is linear and periodic with the frame period (50 Hz camera, 1 kHz controller, 5 kHz
velocity loop and physics). Its state at the start of a frame period maps to the state at the
start of the next one by x' = Phi x + Gamma w, where w are the target samples the camera sees
in the period. ``Phi`` and ``Gamma`` are built exactly by tracing, tick by tick and in the
rig's order (bench -> camera -> controller -> servo), the coefficient rows of every state
variable; the matrices are the same as the nodes use (plant ZOH, C_v and F Tustin, Kalman
steady-state gain, fractional delay taps).

For R = exp(j w t) the periodic steady state is X = (exp(j w T_f) I - Phi)^-1 Gamma w, and the
ETF is the fundamental Fourier coefficient of E = R - Y over the period: exactly what a DFT
over whole periods of a long enough simulated trial measures. ``spectral_radius(Phi) < 1`` is
the loop's stability, which `rig trial` checks before it runs.

Assumptions (those of the virtual bench with its noise and jitter off): ideal camera (exact
line-of-sight error), no limits hit, the Kalman filter at its steady-state gain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rig.control.blocks import DelayTaps, feedforward_filter
from rig.control.gains import Gains, gains_of
from rig.control.kalman import steady_state, transition
from rig.control.models import design_velocity_loop, discretize_plant
from rig.core.config import TrialConfig


@dataclass(frozen=True)
class LiftedLoop:
    Phi: np.ndarray
    Gamma: np.ndarray
    y_rows: np.ndarray          # (N, S + M): mirror angle Y at each physics tick of the period
    input_ticks: np.ndarray     # physics tick (in the period) of each input sample
    dt: float
    N: int

    @property
    def spectral_radius(self) -> float:
        """Largest |eigenvalue| of Phi over the modes that reach the mirror angle.

        The Smith predictor's integrating model leaves one mode at exactly z = 1: a constant
        offset of y_m (and of the Kalman position) cancels in r - y_m and never reaches the
        loop. It is excluded here; every mode that the mirror angle sees is kept.
        """
        if not self.Phi.size:
            return 0.0
        lam, vec = np.linalg.eig(self.Phi)
        S = self.Phi.shape[0]
        keep = []
        for i, li in enumerate(lam):
            if abs(li - 1.0) < 1e-7:
                seen = np.linalg.norm(self.y_rows[:, :S] @ vec[:, i]) / np.linalg.norm(vec[:, i])
                if seen < 1e-7:
                    continue
            keep.append(abs(li))
        return float(max(keep)) if keep else 0.0

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0 - 1e-9

    def etf(self, freqs_hz) -> np.ndarray:
        """Complex E/R at each frequency (fundamental component)."""
        f = np.atleast_1d(np.asarray(freqs_hz, float))
        out = np.empty(f.shape, complex)
        S = self.Phi.shape[0]
        eye = np.eye(S)
        t = np.arange(self.N) * self.dt
        for i, fi in enumerate(f):
            w = 2 * np.pi * fi
            r_in = np.exp(1j * w * self.input_ticks * self.dt)
            X = np.linalg.solve(np.exp(1j * w * self.N * self.dt) * eye - self.Phi, self.Gamma @ r_in)
            y = self.y_rows[:, :S] @ X + self.y_rows[:, S:] @ r_in
            e = np.exp(1j * w * t) - y
            out[i] = np.mean(e * np.exp(-1j * w * t))
        return out

    def etf_db(self, freqs_hz) -> np.ndarray:
        return 20 * np.log10(np.abs(self.etf(freqs_hz)))


class _Tracer:
    """Coefficient rows over [state at period start | inputs] for every variable of the loop."""

    def __init__(self) -> None:
        self.sizes: dict[str, int] = {}

    def declare(self, name: str, n: int) -> None:
        if n > 0:
            self.sizes[name] = n

    def start(self, n_inputs: int) -> dict[str, list[np.ndarray]]:
        self.S = sum(self.sizes.values())
        self.M = n_inputs
        width = self.S + self.M
        rows, k = {}, 0
        for name, n in self.sizes.items():
            rows[name] = [np.eye(1, width, k + i)[0] for i in range(n)]
            k += n
        return rows

    def input(self, i: int) -> np.ndarray:
        return np.eye(1, self.S + self.M, self.S + i)[0]

    def zero(self) -> np.ndarray:
        return np.zeros(self.S + self.M)

    def matrix(self, rows: dict[str, list[np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
        full = np.vstack([r for name in self.sizes for r in rows[name]]) if self.sizes else np.zeros((0, self.M))
        return full[:, :self.S], full[:, self.S:]


def _matvec(A: np.ndarray, xs: list[np.ndarray]) -> list[np.ndarray]:
    return [sum(A[i, j] * xs[j] for j in range(len(xs))) for i in range(A.shape[0])]


def lifted_loop(cfg: TrialConfig, gains: Gains | None = None) -> LiftedLoop:
    """Build Phi, Gamma of one frame period for ``cfg`` (one axis, linear, ideal camera); ``gains``
    those of the rig's design (resolved from ``cfg`` when not given)."""
    b, c, s = cfg.bench, cfg.controller, cfg.servo
    dt_ns = round(1e9 / b.physics_rate_hz)
    dt = dt_ns * 1e-9
    N = round(b.physics_rate_hz / b.frame_rate_hz)
    nc = round(b.physics_rate_hz / c.rate_hz)
    ns = round(b.physics_rate_hz / s.rate_hz)   # servo ticks every ns physics ticks, drive held between
    dtc = nc * dt
    gains = gains if gains is not None else gains_of(c, b.frame_rate_hz)
    kind = c.kind

    plant, c_rate = discretize_plant(dt)
    Ap, Bp, Cy = plant.A, plant.B[:, 0], plant.C[0]
    Cr = c_rate[0]
    cv = design_velocity_loop(s.rate_hz, s.crossover_hz).controller
    taps = None  # set below, once the camera timing is known (stamp mode measures the delay)
    use_model = kind != "dual"
    use_kf = c.uses_prediction or c.uses_feedforward
    F = feedforward_filter(gains.ff_T_s, dtc) if c.uses_feedforward else None
    T_f = N * dt
    if use_kf:
        prior, K = steady_state(c.kalman, T_f)
        Akf = transition(T_f)
        Kv = K[:, 0]

    # Camera timing, as the bench and scheduler do it (integer ns, delivery at the first tick >= t).
    n_e = max(1, round(round(b.exposure_s * 1e9) / dt_ns)) if b.exposure_s else 1
    stamp_ns = -((n_e - 1) * dt_ns) // 2
    deliver_ns = max(0, stamp_ns + round(b.frame_delay_s * 1e9))
    D = -(-deliver_ns // dt_ns)
    arrival = -(-D // nc) * nc             # first control tick at or after delivery
    lag_periods, a_tick = divmod(arrival, N)
    tau_m_ns = round(c.tau_m_s * 1e9)
    if c.delay_source == "stamp":          # the controller measures arrival - exposure stamp
        tau_m_ns = arrival * dt_ns - stamp_ns
        taps = DelayTaps.of_ns(tau_m_ns, nc * dt_ns)
    else:
        taps = DelayTaps.of(c.tau_m_s, dtc)

    tr = _Tracer()
    tr.declare("xp", 3)
    tr.declare("drive", 1)
    tr.declare("xv", cv.n)
    tr.declare("vcmd", 1)
    tr.declare("acc", 1 if n_e > 1 else 0)
    tr.declare("fifo", lag_periods + 1)
    tr.declare("e_held", 1)
    if use_model:
        tr.declare("hist", taps.q + 2)
    if use_kf:
        tr.declare("kf", 3)
    if F is not None:
        tr.declare("ff", F.n)
    window = [0] + list(range(N - n_e + 1, N)) if n_e > 1 else [0]
    v = tr.start(len(window))
    in_index = {tick: i for i, tick in enumerate(window)}
    y_rows = []

    for n in range(N):
        # --- bench: advance with the held drive, measure
        v["xp"] = [row + Bp[i] * v["drive"][0] for i, row in enumerate(_matvec(Ap, v["xp"]))]
        y = sum(Cy[i] * v["xp"][i] for i in range(3))
        rate = sum(Cr[i] * v["xp"][i] for i in range(3))
        y_rows.append(y)
        if n in in_index:
            err = tr.input(in_index[n]) - y
            if n_e > 1:
                v["acc"] = [v["acc"][0] + err / n_e]
            else:
                captured = err
        if n == 0:
            if n_e > 1:
                captured, v["acc"] = v["acc"][0], [tr.zero()]
            v["fifo"] = [captured] + v["fifo"][:-1]
        # --- controller
        if n % nc == 0:
            if n == a_tick:
                e_new = v["fifo"][lag_periods]
                v["e_held"] = [e_new]
                if use_kf:
                    hist = v["hist"]
                    ymd = taps.w0 * hist[taps.q] + taps.w1 * hist[taps.q + 1]
                    r_meas = e_new + ymd
                    pred = _matvec(Akf, v["kf"])
                    innov = r_meas - pred[0]
                    v["kf"] = [pred[i] + Kv[i] * innov for i in range(3)]
            e = v["e_held"][0]
            if not use_model:
                u = gains.cp * e
            else:
                hist = v["hist"]
                ym = hist[0]
                ymd = taps.w0 * hist[taps.q] + taps.w1 * hist[taps.q + 1]
                ref = e + ymd
                # time since the last measurement (estimated exposure time t_arrival - tau_m)
                since = (n - a_tick) * dt if n >= a_tick else (n - a_tick + N) * dt
                h = (since if c.kalman.propagate == "tick" else 0.0) + tau_m_ns * 1e-9
                if kind in ("sp_tp", "dccc"):
                    p, vel, acc = v["kf"]
                    ref = p + vel * h + acc * (0.5 * h * h)
                u = gains.cp * (ref - ym)
                if F is not None:
                    p, vel, acc = v["kf"]
                    vhat = vel + acc * h if kind == "dccc" else vel
                    xf = v["ff"]
                    ff = F.D[0, 0] * vhat + sum(F.C[0, i] * xf[i] for i in range(F.n))
                    v["ff"] = [sum(F.A[i, j] * xf[j] for j in range(F.n)) + F.B[i, 0] * vhat for i in range(F.n)]
                    u = u + ff
                v["hist"] = [ym + u * dtc] + hist[:-1]
            v["vcmd"] = [u]
        # --- servo: C_v on (command - gyro rate)
        if n % ns:
            continue
        ev = v["vcmd"][0] - rate
        xv = v.get("xv", [])
        drive = cv.D[0, 0] * ev + sum(cv.C[0, i] * xv[i] for i in range(cv.n))
        if cv.n:
            v["xv"] = [sum(cv.A[i, j] * xv[j] for j in range(cv.n)) + cv.B[i, 0] * ev for i in range(cv.n)]
        v["drive"] = [drive]

    Phi, Gamma = tr.matrix(v)
    return LiftedLoop(Phi, Gamma, np.vstack(y_rows), np.array(window), dt, N)


def analytic_etf_db(cfg: TrialConfig, freqs_hz) -> np.ndarray:
    return lifted_loop(cfg).etf_db(freqs_hz)


def crossing_frequency(cfg_a: TrialConfig, cfg_b: TrialConfig, f_lo: float = 0.1, f_hi: float = 20.0) -> float | None:
    """Lowest frequency where loop b's |ETF| becomes smaller than loop a's (None if never)."""
    f = np.logspace(math.log10(f_lo), math.log10(f_hi), 400)
    da = analytic_etf_db(cfg_a, f)
    db_ = analytic_etf_db(cfg_b, f)
    diff = da - db_
    idx = np.where((diff[:-1] < 0) & (diff[1:] >= 0))[0]
    if not len(idx):
        return None
    i = idx[0]
    # linear interpolation in log f
    x0, x1 = math.log10(f[i]), math.log10(f[i + 1])
    return 10 ** (x0 + (x1 - x0) * (-diff[i]) / (diff[i + 1] - diff[i]))
