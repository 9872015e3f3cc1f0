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

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from rig.control.blocks import DelayTaps, feedforward_filter
from rig.control.gains import BLEND_CORE_GAIN, Gains, gains_of
from rig.control.kalman import steady_state, transition
from rig.control.models import design_velocity_loop, discretize_plant
from rig.core.config import ConfigError, TrialConfig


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


@dataclass(frozen=True)
class _Timing:
    """Discretisation and camera timing of one frame period, as the bench and scheduler do it."""

    dt_ns: int
    dt: float
    N: int                      # physics ticks per frame
    nc: int                     # physics ticks per controller tick
    ns: int                     # physics ticks per servo tick (drive held between)
    n_e: int                    # physics ticks of the exposure
    window: list[int]           # physics ticks (in the period) whose target samples the frame sees
    lag_periods: int            # whole frames between exposure and arrival
    a_tick: int                 # physics tick (in the period) of the frame's arrival at the controller
    tau_m_ns: int               # the delay the controller uses (tau_m, or the stamp-measured one)
    taps: DelayTaps

    @property
    def dtc(self) -> float:
        return self.nc * self.dt


def _timing(cfg: TrialConfig, measured_delay: bool) -> _Timing:
    b, c, s = cfg.bench, cfg.controller, cfg.servo
    dt_ns = round(1e9 / b.physics_rate_hz)
    dt = dt_ns * 1e-9
    N = round(b.physics_rate_hz / b.frame_rate_hz)
    nc = round(b.physics_rate_hz / c.rate_hz)
    ns = round(b.physics_rate_hz / s.rate_hz)
    # Camera timing, as the bench and scheduler do it (integer ns, delivery at the first tick >= t).
    n_e = max(1, round(round(b.exposure_s * 1e9) / dt_ns)) if b.exposure_s else 1
    stamp_ns = -((n_e - 1) * dt_ns) // 2
    deliver_ns = max(0, stamp_ns + round(b.frame_delay_s * 1e9))
    D = -(-deliver_ns // dt_ns)
    arrival = -(-D // nc) * nc             # first control tick at or after delivery
    lag_periods, a_tick = divmod(arrival, N)
    tau_m_ns = round(c.tau_m_s * 1e9)
    if measured_delay:                     # the controller measures arrival - exposure stamp
        tau_m_ns = arrival * dt_ns - stamp_ns
        taps = DelayTaps.of_ns(tau_m_ns, nc * dt_ns)
    else:
        taps = DelayTaps.of(c.tau_m_s, nc * dt)
    window = [0] + list(range(N - n_e + 1, N)) if n_e > 1 else [0]
    return _Timing(dt_ns, dt, N, nc, ns, n_e, window, lag_periods, a_tick, tau_m_ns, taps)


def _trace(cfg: TrialConfig, tm: _Timing, declare, controller_tick, n_extra_inputs: int = 0):
    """Trace one frame period in the rig's order (bench -> camera -> controller -> servo).

    ``declare(tr)`` declares the controller's states; ``controller_tick(v, n, tr)`` runs one
    controller tick on the coefficient rows ``v`` and sets ``v["vcmd"]``. Inputs are the target
    samples of ``tm.window``, then ``n_extra_inputs`` more (the controller's own, e.g. the blend's
    weighted correction). Returns the tracer, the final rows and the mirror-angle rows.
    """
    s = cfg.servo
    plant, c_rate = discretize_plant(tm.dt)
    Ap, Bp, Cy = plant.A, plant.B[:, 0], plant.C[0]
    Cr = c_rate[0]
    cv = design_velocity_loop(s.rate_hz, s.crossover_hz).controller
    N, nc, ns, n_e = tm.N, tm.nc, tm.ns, tm.n_e

    tr = _Tracer()
    tr.declare("xp", 3)
    tr.declare("drive", 1)
    tr.declare("xv", cv.n)
    tr.declare("vcmd", 1)
    tr.declare("acc", 1 if n_e > 1 else 0)
    tr.declare("fifo", tm.lag_periods + 1)
    tr.declare("e_held", 1)
    declare(tr)
    v = tr.start(len(tm.window) + n_extra_inputs)
    in_index = {tick: i for i, tick in enumerate(tm.window)}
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
            if n == tm.a_tick:
                v["e_held"] = [v["fifo"][tm.lag_periods]]
            controller_tick(v, n, tr)
        # --- servo: C_v on (command - gyro rate)
        if n % ns:
            continue
        ev = v["vcmd"][0] - rate
        xv = v.get("xv", [])
        drive = cv.D[0, 0] * ev + sum(cv.C[0, i] * xv[i] for i in range(cv.n))
        if cv.n:
            v["xv"] = [sum(cv.A[i, j] * xv[j] for j in range(cv.n)) + cv.B[i, 0] * ev for i in range(cv.n)]
        v["drive"] = [drive]
    return tr, v, y_rows


def _since(tm: _Timing, n: int) -> float:
    """Time since the last frame's arrival at physics tick n of the period."""
    return (n - tm.a_tick) * tm.dt if n >= tm.a_tick else (n - tm.a_tick + tm.N) * tm.dt


def _kalman_update(v, taps: DelayTaps, Akf: np.ndarray, Kv: np.ndarray) -> None:
    """Eqs. (8)-(11) at a frame's arrival, on r = e + y_m(t - tau_m)."""
    hist = v["hist"]
    ymd = taps.w0 * hist[taps.q] + taps.w1 * hist[taps.q + 1]
    r_meas = v["e_held"][0] + ymd
    pred = _matvec(Akf, v["kf"])
    innov = r_meas - pred[0]
    v["kf"] = [pred[i] + Kv[i] * innov for i in range(3)]


def lifted_loop(cfg: TrialConfig, weights: tuple[float, float] | None = None,
                gains: Gains | None = None) -> LiftedLoop:
    """Build Phi, Gamma of one frame period for ``cfg`` (one axis, linear, ideal camera); ``gains``
    those of the rig's design (resolved from ``cfg`` when not given).

    For the ``blend`` kind: the loop with its weights frozen at ``weights`` (default: the
    configured ``controller.blend.weights``), i.e. what the node does with ``blend.adapt = false``;
    :func:`analytic_loop` gives the adapted loop.
    """
    if cfg.controller.kind == "blend":
        w = weights if weights is not None else tuple(cfg.controller.blend.weights)
        return blend_loop(cfg).closed(w)
    b, c, s = cfg.bench, cfg.controller, cfg.servo
    tm = _timing(cfg, c.delay_source == "stamp")
    gains = gains if gains is not None else gains_of(c, b.frame_rate_hz)
    kind = c.kind
    taps = tm.taps
    use_model = kind != "dual"
    use_kf = c.uses_prediction or c.uses_feedforward
    dtc = tm.dtc
    F = feedforward_filter(gains.ff_T_s, dtc) if c.uses_feedforward else None
    T_f = tm.N * tm.dt
    if use_kf:
        prior, K = steady_state(c.kalman, T_f)
        Akf = transition(T_f)
        Kv = K[:, 0]

    def declare(tr: _Tracer) -> None:
        if use_model:
            tr.declare("hist", taps.q + 2)
        if use_kf:
            tr.declare("kf", 3)
        if F is not None:
            tr.declare("ff", F.n)

    def tick(v, n: int, tr: _Tracer) -> None:
        if n == tm.a_tick and use_kf:
            _kalman_update(v, taps, Akf, Kv)
        e = v["e_held"][0]
        if not use_model:
            u = gains.cp * e
        else:
            hist = v["hist"]
            ym = hist[0]
            ymd = taps.w0 * hist[taps.q] + taps.w1 * hist[taps.q + 1]
            ref = e + ymd
            # time since the last measurement (estimated exposure time t_arrival - tau_m)
            h = (_since(tm, n) if c.kalman.propagate == "tick" else 0.0) + tm.tau_m_ns * 1e-9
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

    tr, v, y_rows = _trace(cfg, tm, declare, tick)
    Phi, Gamma = tr.matrix(v)
    return LiftedLoop(Phi, Gamma, np.vstack(y_rows), np.array(tm.window), tm.dt, tm.N)


@dataclass(frozen=True)
class BlendLoop:
    """The blend's loop with its weighted correction as an open input: closed for any weights.

    The controller's command is u = cp (r - y_m) + nu with nu = w1 c1 + w2 c2 at each of the J
    controller ticks of a frame. Traced once with nu as J extra inputs and c1, c2 as outputs,
    the loop is x' = Phi x + G_r r + G_nu nu, c = C x + D_r r + D_nu nu, Y = ...; closing
    nu = (w1 c1 + w2 c2) is exact linear algebra (D_nu is strictly lower triangular: a tick's
    correction reaches the corrections of later ticks only), so every weighting costs a few
    small matrix products instead of a trace.
    """

    Phi: np.ndarray
    G_r: np.ndarray
    G_nu: np.ndarray
    c_rows: np.ndarray          # (2J, S + M + J): c1 at each controller tick, then c2
    y_rows: np.ndarray          # (N, S + M + J)
    input_ticks: np.ndarray
    dt: float
    N: int
    J: int

    def closed(self, weights: tuple[float, float]) -> LiftedLoop:
        w1, w2 = weights
        S = self.Phi.shape[0]
        M = self.G_r.shape[1]
        J = self.J
        Wm = np.hstack([w1 * np.eye(J), w2 * np.eye(J)])          # nu = Wm c
        Cx, Cr, Cn = self.c_rows[:, :S], self.c_rows[:, S:S + M], self.c_rows[:, S + M:]
        K = np.linalg.solve(np.eye(J) - Wm @ Cn, Wm)               # nu = K (Cx x + Cr r)
        nu_x, nu_r = K @ Cx, K @ Cr
        Phi = self.Phi + self.G_nu @ nu_x
        Gamma = self.G_r + self.G_nu @ nu_r
        Yx, Yr, Yn = self.y_rows[:, :S], self.y_rows[:, S:S + M], self.y_rows[:, S + M:]
        y_rows = np.hstack([Yx + Yn @ nu_x, Yr + Yn @ nu_r])
        return LiftedLoop(Phi, Gamma, y_rows, self.input_ticks, self.dt, self.N)


def blend_design(cfg: TrialConfig, dtau: float | None = None, back_off: int = 0):
    """The blend's gains for ``cfg``: the rule applied to the delay uncertainty ``dtau``.

    The rule is Section V's in spirit, everything scaling with dtau (default: the configured
    delay_uncertainty x tau_m): core gain 0.7/dtau, W's corner 0.283/dtau rad/s; gains given
    in the config are kept. ``back_off`` lowers W's corner by 15 % and the core gain by 10 %
    per step: a more cautious proposal, for a gain set of the delay schedule that failed its
    stability check (at long delays it is the predictor's own gain near 50 Hz that the loop
    cannot carry, and W's corner is what cuts it).
    """
    from rig.control import blend

    c = cfg.controller
    bc = c.blend
    dtau = c.dtau if dtau is None else dtau
    given = bc.cp if bc.cp is not None else c.cp
    cp = (given if given is not None else BLEND_CORE_GAIN / dtau) * 0.9 ** back_off
    d = blend.design(dtau, cp, bc.corner_hz, bc.poles, tuple(bc.w1), tuple(bc.w2), tuple(bc.weights))
    return dataclasses.replace(d, corner_hz=d.corner_hz * 0.85 ** back_off) if back_off else d


def identified_uncertainty(cfg: TrialConfig) -> float:
    """The delay uncertainty the gains are re-tuned for once the delay is identified (s)."""
    did = cfg.controller.delay_id
    return did.uncertainty_s if did.uncertainty_s is not None else cfg.controller.dtau


def blend_loop(cfg: TrialConfig, design=None) -> BlendLoop:
    """The blend's loop with the weighted correction open (see :class:`BlendLoop`)."""
    from rig.control.blend import complementary_lowpass

    b, c = cfg.bench, cfg.controller
    measured = c.delay_source == "stamp" or c.delay_id.source == "stamp"
    tm = _timing(cfg, measured)
    # With the delay identified, the loop settles at the measured delay and at the schedule's
    # gain set for it.
    d = design if design is not None else (_settled_design(cfg) if measured else blend_design(cfg))
    taps = tm.taps
    dtc = tm.dtc
    Wf = complementary_lowpass(d.corner_hz, d.poles, dtc)
    T_f = tm.N * tm.dt
    _, K = steady_state(c.kalman, T_f)
    Akf = transition(T_f)
    Kv = K[:, 0]
    J = tm.N // tm.nc
    M = len(tm.window)
    c_rows: list = [None] * (2 * J)

    def declare(tr: _Tracer) -> None:
        tr.declare("hist", taps.q + 2)
        tr.declare("kf", 3)
        tr.declare("w1", Wf.n)
        tr.declare("w2", Wf.n)

    def filt(v, name: str, x_in):
        xs = v.get(name, [])
        out = Wf.D[0, 0] * x_in + sum(Wf.C[0, i] * xs[i] for i in range(Wf.n))
        if Wf.n:
            v[name] = [sum(Wf.A[i, j] * xs[j] for j in range(Wf.n)) + Wf.B[i, 0] * x_in for i in range(Wf.n)]
        return out

    def tick(v, n: int, tr: _Tracer) -> None:
        if n == tm.a_tick:
            _kalman_update(v, taps, Akf, Kv)
        hist = v["hist"]
        ym = hist[0]
        r = v["e_held"][0] + taps.w0 * hist[taps.q] + taps.w1 * hist[taps.q + 1]
        h = _since(tm, n) + tm.tau_m_ns * 1e-9
        p, vel, acc = v["kf"]
        rhat = p + vel * h + acc * (0.5 * h * h)
        vhat = vel + acc * h
        j = n // tm.nc
        c_rows[j] = filt(v, "w1", d.cp * (rhat - r))
        c_rows[J + j] = filt(v, "w2", vhat)
        u = d.cp * (r - ym) + tr.input(M + j)
        v["hist"] = [ym + u * dtc] + hist[:-1]
        v["vcmd"] = [u]

    tr, v, y_rows = _trace(cfg, tm, declare, tick, n_extra_inputs=J)
    Phi, G = tr.matrix(v)
    return BlendLoop(Phi, G[:, :M], G[:, M:], np.vstack(c_rows), np.vstack(y_rows), np.array(tm.window), tm.dt,
                     tm.N, J)


class AdaptedBlendLoop:
    """The blend with its weights fitted online, as the analysis sees it.

    On a sine the fit settles at a constant weighting and the loop is the LTI loop
    ``BlendLoop.closed(w)``; the weighting it settles at minimises the error, so the ETF at
    frequency f is min over the allowed box of |S(w, f)| (:meth:`optimum`). Stability is that
    of every weighting in the box (checked on a grid including the corners).
    """

    def __init__(self, loop: BlendLoop, design) -> None:
        self.loop = loop
        self.design = design
        g1 = np.linspace(*design.w1, 5)
        g2 = np.linspace(*design.w2, 5)
        self._grid = [(float(a), float(b)) for a in g1 for b in g2]
        self._closed = {w: loop.closed(w) for w in self._grid}
        self._radius: float | None = None

    @property
    def spectral_radius(self) -> float:
        if self._radius is None:
            self._radius = max(L.spectral_radius for L in self._closed.values())
        return self._radius

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0 - 1e-9

    def optimum(self, f: float, start: tuple[float, float] | None = None) -> tuple[tuple[float, float], complex]:
        """The weighting in the box that minimises |E/R| at ``f``, and E/R there.

        |E/R| over the box is a long, curved valley at low frequency (both weights act on the
        target's velocity there), so: Nelder-Mead on log|E/R| (clipped to the box) from the
        two best points of a 5 x 5 grid, each a few milliseconds an evaluation.
        """
        from scipy.optimize import minimize

        lo = np.array([self.design.w1[0], self.design.w2[0]])
        hi = np.array([self.design.w1[1], self.design.w2[1]])
        cache: dict[tuple[float, float], complex] = {}

        def S(x) -> complex:
            w = tuple(float(v) for v in np.clip(x, lo, hi))
            if w not in cache:
                L = self._closed.get(w) or self.loop.closed(w)
                cache[w] = complex(L.etf([f])[0])
            return cache[w]

        def cost(x) -> float:
            return float(np.log(abs(S(x)) + 1e-300))

        starts = sorted(self._grid, key=cost)[:1 if start is not None else 2] + ([start] if start is not None else [])
        span = hi - lo
        for start in starts:
            x0 = np.array(start, float)
            # a simplex reaching into the box from the start point (which may lie on its edge)
            step = np.where(x0 + 0.15 * span <= hi, 0.15 * span, -0.15 * span)
            simplex = np.array([x0, x0 + [step[0], 0.0], x0 + [0.0, step[1]]])
            minimize(cost, x0, method="Nelder-Mead",
                     options={"initial_simplex": simplex, "xatol": 1e-5, "fatol": 1e-3, "maxfev": 80})
        w = min(cache, key=lambda k: abs(cache[k]))
        return w, cache[w]

    def _sweep(self, freqs_hz) -> list[tuple[tuple[float, float], complex]]:
        """The optimum at each frequency, each search also starting from its neighbour's."""
        f = np.atleast_1d(np.asarray(freqs_hz, float))
        out: list = [None] * f.size
        prev = None
        for i in np.argsort(f):
            out[i] = self.optimum(float(f[i]), prev)
            prev = out[i][0]
        return out

    def weights(self, freqs_hz) -> list[tuple[float, float]]:
        return [w for w, _ in self._sweep(freqs_hz)]

    def etf(self, freqs_hz) -> np.ndarray:
        return np.array([s for _, s in self._sweep(freqs_hz)])

    def etf_db(self, freqs_hz) -> np.ndarray:
        return 20 * np.log10(np.abs(self.etf(freqs_hz)))


def analytic_loop(cfg: TrialConfig, gains: Gains | None = None):
    """The loop the rig analyses for ``cfg``: the lifted loop, or for the adapting blend the
    :class:`AdaptedBlendLoop` (ETF at the settled weights, stability over every weighting);
    ``gains`` those of the rig's design (the paper's five; the blend designs its own)."""
    c = cfg.controller
    if c.kind == "blend" and c.blend.adapt:
        return AdaptedBlendLoop(blend_loop(cfg), _settled_design(cfg))
    return lifted_loop(cfg, gains=gains)


def _settled_design(cfg: TrialConfig):
    """The gains the node settles at: with the delay identified, the schedule's gain set for the
    measured delay (the rule for the identified uncertainty, backed off as the check requires)."""
    c = cfg.controller
    if c.delay_id.source != "stamp":
        return blend_design(cfg)
    tau = _timing(cfg, True).tau_m_ns * 1e-9
    e = blend_schedule(cfg, tau, tau).entry(0)
    if e.gains is None:
        raise ConfigError(f"delay identification: no stable gain set for the measured delay {tau * 1e3:g} ms "
                          f"(re-tuned for +-{identified_uncertainty(cfg) * 1e3:g} ms; worst spectral radius "
                          f"{e.radius:.4f} after {e.backed_off} back-offs)")
    return e.gains


def blend_schedule(cfg: TrialConfig, lo: float, hi: float):
    """The delay identification's schedule of checked gain sets over model delays lo..hi."""
    from rig.control.delay_id import GainSchedule

    did = cfg.controller.delay_id
    dtau = identified_uncertainty(cfg)
    fixed = blend_design(cfg)

    def propose(tau_s: float, back_off: int):
        if did.retune:
            return blend_design(cfg, dtau, back_off)
        return dataclasses.replace(fixed, cp=fixed.cp * 0.9 ** back_off, corner_hz=fixed.corner_hz * 0.85 ** back_off)

    def check(tau_s: float, design) -> float:
        return blend_check(cfg, tau_s, design, 0.5 * did.step_s, dtau)

    return GainSchedule(lo, hi, did.step_s, propose, check)


def blend_check(cfg: TrialConfig, tau_s: float, design, half_cell: float, dtau: float) -> float:
    """Worst spectral radius of the blend with gains ``design`` and model delay near ``tau_s``.

    Covers every weighting of the box (3 x 3 grid), the model delay at the cell's edges
    tau_s +- half_cell with the true delay there, and the model delay tau_s with the true
    delay at tau_s +- dtau/2 and tau_s +- dtau: what a gain set of the delay-identification
    schedule must tolerate (a step of the true delay before the estimate follows it).
    """
    c, b = cfg.controller, cfg.bench
    pairs = [(tau_s - half_cell, tau_s - half_cell), (tau_s + half_cell, tau_s + half_cell)]
    pairs += [(tau_s, tau_s + k * dtau) for k in (-1.0, -0.5, 0.5, 1.0)]
    worst = 0.0
    for tau_m, tau in pairs:
        if tau_m <= 0 or tau < 0:
            continue
        cc = dataclasses.replace(c, tau_m_s=tau_m, delay_source="model",
                                 delay_id=dataclasses.replace(c.delay_id, source="off"))
        bb = dataclasses.replace(b, frame_delay_s=tau, frame_delay_steps=(), frame_jitter_s=0.0)
        loop = blend_loop(dataclasses.replace(cfg, controller=cc, bench=bb), design)
        for w in design.weights_grid(3):
            worst = max(worst, loop.closed(w).spectral_radius)
    return worst


def analytic_etf_db(cfg: TrialConfig, freqs_hz) -> np.ndarray:
    return analytic_loop(cfg).etf_db(freqs_hz)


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
