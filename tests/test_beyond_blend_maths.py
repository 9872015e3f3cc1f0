"""The blend controller's maths: W, the box-constrained fit, the frame average, the delay tools."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from rig.control.blend import (
    BlendDesign,
    WeightFit,
    box_least_squares,
    complementary_lowpass,
    frame_average,
)
from rig.control.delay_id import GainSchedule, StampDelayEstimator, follow
from rig.control.lti import DiscreteSS


@pytest.mark.parametrize("poles", [2, 3, 4])
def test_w_is_the_tustin_of_the_type2_complementary_lowpass(poles):
    w = 2 * math.pi * 4.5
    den = np.array([1.0])
    for _ in range(poles):
        den = np.polymul(den, [1 / w, 1.0])
    ref = DiscreteSS.from_continuous_tf([poles / w, 1.0], den, 1e-3, "bilinear")
    W = complementary_lowpass(4.5, poles, 1e-3)
    f = np.array([0.01, 0.3, 2.0, 4.5, 10.0, 40.0, 200.0])
    assert np.allclose(W.freqresp(f), ref.freqresp(f), rtol=1e-9, atol=1e-12)


def test_w_keeps_the_prediction_exact_at_low_frequency_and_rolls_off_above_its_corner():
    W = complementary_lowpass(4.5, 3, 1e-3)
    lo = W.freqresp([0.05, 0.1])
    # type 2: 1 - W = O(s^2), so the error at 0.1 Hz is 4x that at 0.05 Hz (and no phase slope)
    err = np.abs(1 - lo)
    assert err[1] / err[0] == pytest.approx(4.0, rel=0.02)
    assert err[1] < 2e-3
    hi = np.abs(W.freqresp([20.0, 40.0]))
    assert hi[0] < 0.25 and hi[1] / hi[0] == pytest.approx(0.25, rel=0.15)   # -40 dB/decade


def test_box_least_squares_finds_the_constrained_minimum():
    rng = np.random.default_rng(3)
    lo, hi = np.array([-0.5, -0.75]), np.array([1.0, 1.1])
    grid = np.array(list(itertools.product(np.linspace(lo[0], hi[0], 301), np.linspace(lo[1], hi[1], 301))))
    for _ in range(20):
        M = rng.normal(size=(2, 2))
        A = M @ M.T + 1e-3 * np.eye(2)
        b = rng.normal(size=2) * 2
        w = box_least_squares(A, b, lo, hi)
        cost = lambda x: x @ A @ x - 2 * b @ x  # noqa: E731
        brute = grid[np.argmin(np.einsum("ij,jk,ik->i", grid, A, grid) - 2 * grid @ b)]
        assert np.all(w >= lo - 1e-12) and np.all(w <= hi + 1e-12)
        assert cost(w) <= cost(brute) + 1e-9


def _design(w1=(-0.5, 1.0), w2=(-0.75, 1.1), prior=(1.0, 1.0)):
    return BlendDesign(70.0, 4.5, 3, w1, w2, prior)


def test_weight_fit_recovers_the_weights_that_explain_the_error():
    rng = np.random.default_rng(1)
    fit = WeightFit(_design(), lam=0.98, ridge=1e-3, alpha=1.0)
    true = np.array([0.3, -0.4])
    for k in range(300):
        phi = rng.normal(size=2)
        w = fit.update(float(true @ phi + 1e-3 * rng.normal()), phi[0], phi[1])
    assert w == pytest.approx(tuple(true), abs=0.01)


def test_weight_fit_stays_in_its_box_at_the_constrained_optimum():
    rng = np.random.default_rng(2)
    fit = WeightFit(_design(), lam=0.98, ridge=0.0, alpha=1.0)
    true = np.array([0.5, 2.0])            # w2 outside [-0.75, 1.1]
    phis = rng.normal(size=(300, 2)) + np.array([1.0, 0.5])
    for phi in phis:
        w = fit.update(float(true @ phi), phi[0], phi[1])
    assert w[1] == pytest.approx(1.1)
    # the best w1 given w2 = 1.1 (not w1 = 0.5, which clipping the unconstrained fit would keep)
    lam = 0.98 ** np.arange(len(phis))[::-1]
    r = phis @ true - 1.1 * phis[:, 1]
    best_w1 = np.sum(lam * phis[:, 0] * r) / np.sum(lam * phis[:, 0] ** 2)
    assert w[0] == pytest.approx(best_w1, abs=1e-6)
    assert abs(w[0] - 0.5) > 0.05


def test_weight_fit_leans_on_its_prior_where_the_data_cannot_decide():
    # Collinear regressors (as at low frequency, where both terms are the target's velocity):
    # every w with w1 + 2 w2 = 3 explains the data; the fit takes the one nearest the prior.
    fit = WeightFit(_design(prior=(1.0, 1.0)), lam=0.98, ridge=1e-2, alpha=1.0)
    for k in range(200):
        x = math.sin(0.1 * k)
        w = fit.update(3.0 * x, x, 2.0 * x)
    assert w == pytest.approx((1.0, 1.0), abs=1e-3)


def test_frame_average_is_exact_for_cubics():
    T = 0.02
    for coeffs in ([1.0, 0, 0, 0], [0.3, 2.0, 0, 0], [0, 0, 5.0, 0], [0.1, -1, 3, 40.0]):
        p = np.polynomial.Polynomial(coeffs)
        samples = [p(-T), p(0.0), p(T), p(2 * T)]
        exact = p.integ()(T) - p.integ()(0.0)
        assert frame_average(samples) == pytest.approx(exact / T, rel=1e-12, abs=1e-15)


def test_stamp_estimator_is_the_median_of_its_window():
    est = StampDelayEstimator(5)
    for d in (20_000_000, 20_000_000, 60_000_000, 20_000_000):
        value = est.add(d)
    assert value == 20_000_000                       # one late frame does not move it
    for d in (28_000_000, 28_000_000, 28_000_000):
        value = est.add(d)
    assert value == 28_000_000


def test_follow_moves_at_most_its_step():
    assert follow(0.020, 0.028, 0.0001) == pytest.approx(0.0201)
    assert follow(0.020, 0.01995, 0.0001) == 0.01995
    assert follow(0.028, 0.020, 0.0001) == pytest.approx(0.0279)


def test_schedule_backs_off_until_the_check_passes_and_never_hands_out_a_failing_set():
    checked = []

    def design(tau, k):
        return {"tau": tau, "gain": 100.0 * 0.5 ** k}

    def check(tau, g):
        checked.append((tau, g["gain"]))
        return g["gain"] / 60.0 if tau < 0.025 else 2.0      # above 25 ms nothing is stable

    s = GainSchedule(0.010, 0.030, 0.005, design, check, margin=0.995, tries=3)
    e = s.entry(s.index(0.020))
    assert e.gains["gain"] == 50.0 and e.backed_off == 1 and e.radius < 0.995
    bad = s.entry(s.index(0.030))
    assert bad.gains is None and bad.radius >= 0.995
    assert s.usable_range(s.index(0.020), s.index(0.030)) == s.index(0.020)
    n = len(checked)
    s.entry(s.index(0.020))                  # built once, then remembered
    assert len(checked) == n
