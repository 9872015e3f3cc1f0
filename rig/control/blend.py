"""The adaptive prediction blend (controller kind ``blend``) as maths: numbers in, numbers out.

The Smith predictor's artificial loop is kept as the core (gain ``cp``), and the two terms that
DCCC adds to it are fed in with weights that are fitted online to the recent tracking error::

    u  = cp (r - y_m) + w1 c1 + w2 c2
    c1 = W(s) cp (rhat - r)        the prediction's position correction
    c2 = W(s) vhat                 the predicted velocity, fed forward

With ``w = (1, 1)`` the matched-delay ETF is the predictor's own error ``1 - Q e^{-tau s}`` (the
velocity feedforward makes the artificial loop transparent), with ``w = (0, 0)`` it is SP's. The
weights are a least-squares fit, with exponential forgetting, of the error each weighting would
have given over the last frames; that error is known without running the loop twice because the
Smith model is linear in the weights: ``y_m = v0 + w1 v1 + w2 v2`` where ``v_i`` are the model's
responses to its three inputs. On a sine the fit converges to a constant real weighting, so the
loop is LTI again and its ETF is the minimum of ``|S(w)|`` over the allowed weights: never worse
than SP's core, and as good as the predictor where the predictor helps (docs/beyond.md derives it).

``W`` is a type-2 complementary low-pass ``(1 + n w^-1 s) / (1 + s/w)^n``: unity gain and zero
phase slope at low frequency (it does not spoil the prediction's O(s^3) accuracy there) and
n - 1 orders of roll-off above ``w``, which keeps the predictor's high-frequency gain out of the
loop and so makes every weighting in the allowed box robust to the delay uncertainty.

It is built as ``n`` cascaded first-order Tustin sections so that its states are filtered
signals: changing the corner (a re-tune after the delay estimate moved) keeps them meaningful.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rig.control.lti import DiscreteSS

# Frame average of a signal over [t_{k-1}, t_k] from its samples at t_{k-2} .. t_{k+1}: the
# integral of the cubic through the four samples (exact for cubics).
FRAME_AVERAGE = (-1.0 / 24.0, 13.0 / 24.0, 13.0 / 24.0, -1.0 / 24.0)


def complementary_lowpass(corner_hz: float, poles: int, dt: float) -> DiscreteSS:
    """W = (1 + poles s/w) / (1 + s/w)^poles, Tustin, as a cascade of first-order sections.

    States x_1..x_n are the input low-passed 1..n times; the output is n x_{n-1} - (n-1) x_n
    (for n = 1 the input itself: W = 1 needs no filter; n >= 2 is the type-2 filter).
    """
    if poles < 1:
        raise ValueError("poles must be >= 1")
    if poles == 1:
        return DiscreteSS(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.ones((1, 1)), dt)
    w = 2.0 * math.pi * corner_hz
    # One Tustin section y/x = 1/(1 + s/w): y' = a y + b (x + x_prev), written with a state.
    # State form per section (input x, state z = y): z+ = a z + b x + b x_prev is not proper in
    # one state, so use the standard form z+ = a z + (1 - a) x_mid with the bilinear mapping:
    # y[n] = z[n] + g x[n], z[n+1] = a z[n] + (1 - a - g(1 + a)) ... built by cont2discrete below.
    one = DiscreteSS.from_continuous_tf([1.0], [1.0 / w, 1.0], dt, "bilinear")
    a, b, c, d = float(one.A[0, 0]), float(one.B[0, 0]), float(one.C[0, 0]), float(one.D[0, 0])
    n = poles
    # Section k output y_k = c s_k + d y_{k-1} (y_0 = input); state s_k+ = a s_k + b y_{k-1}.
    # Unrolled: y_k depends on s_1..s_k and the input through d^j factors.
    A = np.zeros((n, n))
    B = np.zeros((n, 1))
    Cy = np.zeros((n, n))      # rows: y_k as a function of the states
    Dy = np.zeros(n)           # y_k's direct dependence on the input
    prev_C, prev_D = np.zeros(n), 1.0
    for k in range(n):
        row_C = d * prev_C
        row_C[k] += c
        row_D = d * prev_D
        Cy[k], Dy[k] = row_C, row_D
        A[k] = b * prev_C
        A[k, k] += a
        B[k, 0] = b * prev_D
        prev_C, prev_D = row_C, row_D
    C = (n * Cy[n - 2] - (n - 1) * Cy[n - 1]).reshape(1, n)
    D = np.array([[n * Dy[n - 2] - (n - 1) * Dy[n - 1]]])
    return DiscreteSS(A, B, C, D, dt)


@dataclass(frozen=True)
class BlendDesign:
    """Gains of one blend loop (auto-tuned from the delay, see :func:`design`)."""

    cp: float                       # core SP gain, 1/s
    corner_hz: float                # W's corner
    poles: int                      # W's order
    w1: tuple[float, float]         # allowed range of the position-correction weight
    w2: tuple[float, float]         # allowed range of the velocity-feedforward weight
    prior: tuple[float, float]      # weights before any data, and where the fit leans when data say little

    def weights_grid(self, n: int = 3) -> list[tuple[float, float]]:
        """n x n weightings spanning the allowed box (what a stability check covers)."""
        return [(a, b) for a in np.linspace(*self.w1, n) for b in np.linspace(*self.w2, n)]


# The auto-tune rule for W, in units of the delay uncertainty dtau (from the exact sampled-data
# scan in docs/beyond.md at tau = 20 ms, dtau = 10 ms): corner 0.283/dtau rad/s (4.5 Hz at
# dtau = 10 ms). The core gain's rule is in rig.control.gains.gains_of (with Section V's).
CORNER = 0.283
POLES = 3
W1_RANGE = (-0.5, 1.0)
W2_RANGE = (-0.75, 1.1)
PRIOR = (1.0, 1.0)


def design(dtau: float, cp: float, corner_hz: float | None = None, poles: int = POLES,
           w1: tuple[float, float] = W1_RANGE, w2: tuple[float, float] = W2_RANGE,
           prior: tuple[float, float] = PRIOR) -> BlendDesign:
    """The blend's gains for a delay uncertainty ``dtau`` (s) and core gain ``cp``."""
    if dtau <= 0:
        raise ValueError("dtau must be > 0")
    return BlendDesign(cp, corner_hz if corner_hz is not None else CORNER / dtau / (2.0 * math.pi),
                       poles, tuple(w1), tuple(w2), tuple(prior))


def box_least_squares(A: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """argmin over lo <= w <= hi of w^T A w - 2 b^T w for a 2x2 positive semi-definite A.

    The unconstrained minimiser if it lies in the box; otherwise the best point on the box's
    edges (the minimum of a convex quadratic over a box lies on its boundary then), each edge a
    1-D problem solved exactly. Clipping the unconstrained solution instead is wrong whenever
    the two weights are correlated, which they are.
    """
    try:
        w = np.linalg.solve(A, b)
        if np.all(w >= lo) and np.all(w <= hi) and np.all(np.isfinite(w)):
            return w
    except np.linalg.LinAlgError:
        pass
    best, best_w = math.inf, None
    for i in (0, 1):
        j = 1 - i
        for fixed in (lo[i], hi[i]):
            wj = (b[j] - A[j, i] * fixed) / A[j, j] if A[j, j] > 0 else 0.5 * (lo[j] + hi[j])
            wj = min(max(wj, lo[j]), hi[j])
            w = np.empty(2)
            w[i], w[j] = fixed, wj
            cost = float(w @ A @ w - 2.0 * b @ w)
            if cost < best:
                best, best_w = cost, w
    return best_w


class WeightFit:
    """The weights' least-squares fit for one axis (frame rate).

    Each frame gives one equation ``eps0 = w1 phi1 + w2 phi2`` between frame averages of the
    virtual errors (target minus the model's response to each input); the normal equations are
    kept with forgetting factor ``lam``; ``ridge`` (relative to their trace) leans the solution
    towards ``prior`` in a direction the data do not determine (at low frequency the two terms
    are nearly collinear: both are the target's velocity times a constant). The weights in use
    follow the fit through a first-order smoother with factor ``alpha`` per frame.
    """

    def __init__(self, design: BlendDesign, lam: float, ridge: float, alpha: float) -> None:
        self.lo = np.array([design.w1[0], design.w2[0]])
        self.hi = np.array([design.w1[1], design.w2[1]])
        self.prior = np.clip(np.array(design.prior, float), self.lo, self.hi)
        self.lam, self.ridge, self.alpha = lam, ridge, alpha
        self.reset()

    def reset(self) -> None:
        self.A = np.zeros((2, 2))
        self.b = np.zeros(2)
        self.w = self.prior.copy()

    def set_box(self, design: BlendDesign) -> None:
        self.lo = np.array([design.w1[0], design.w2[0]])
        self.hi = np.array([design.w1[1], design.w2[1]])
        self.w = np.clip(self.w, self.lo, self.hi)

    def update(self, eps0: float, phi1: float, phi2: float) -> tuple[float, float]:
        A, b = self.A, self.b
        lam = self.lam
        A *= lam
        b *= lam
        A[0, 0] += phi1 * phi1
        A[0, 1] += phi1 * phi2
        A[1, 1] += phi2 * phi2
        A[1, 0] = A[0, 1]
        b[0] += phi1 * eps0
        b[1] += phi2 * eps0
        g = self.ridge * (A[0, 0] + A[1, 1]) + 1e-300
        target = box_least_squares(A + g * np.eye(2), b + g * self.prior, self.lo, self.hi)
        self.w = self.w + self.alpha * (target - self.w)
        return float(self.w[0]), float(self.w[1])


def frame_average(samples) -> float:
    """Average over the frame interval between the 2nd and 3rd of four equally spaced samples."""
    s = samples
    return FRAME_AVERAGE[0] * s[0] + FRAME_AVERAGE[1] * s[1] + FRAME_AVERAGE[2] * s[2] + FRAME_AVERAGE[3] * s[3]
