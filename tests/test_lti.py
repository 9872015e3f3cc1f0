"""The discretisations the nodes are built from are scipy.signal's, bit for bit, without importing it.

rig.control.lti computes ``cont2discrete`` and ``tf2ss`` on scipy.linalg, and the rate observer's
gain with Ackermann's formula, so that a service's start does not pay scipy.signal's import
(~0.9 s of CPU). These tests hold them to scipy.signal's own results.
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest
import scipy.signal as sig

from rig.control.lti import DiscreteSS, cont2discrete, tf2ss
from rig.control.models import RateObserver, _ackermann, target_mirror_ss, tracking_mirror_ss


def _rig_systems():
    A, B, C_angle, C_rate = tracking_mirror_ss()
    yield "tracking mirror (angle)", (A, B, C_angle, np.zeros((1, 1)))
    yield "tracking mirror (rate)", (A, B, C_rate, np.zeros((1, 1)))
    At, Bt, Ct = target_mirror_ss(250.0)
    yield "target mirror", (At, Bt, Ct, np.zeros((1, 1)))
    rng = np.random.default_rng(7)
    for n in (1, 2, 4):
        yield f"random {n}-state", (rng.normal(size=(n, n)), rng.normal(size=(n, 1)), rng.normal(size=(1, n)),
                                    rng.normal(size=(1, 1)))


@pytest.mark.parametrize("method", ["zoh", "bilinear"])
@pytest.mark.parametrize("dt", [1 / 5000, 1 / 1000, 0.02])
def test_cont2discrete_gives_scipy_signals_matrices_bit_for_bit(method, dt):
    for name, (a, b, c, d) in _rig_systems():
        ours = cont2discrete(np.atleast_2d(a), np.atleast_2d(b), np.atleast_2d(c), np.atleast_2d(d), dt, method)
        theirs = sig.cont2discrete((a, b, c, d), dt, method=method)[:4]
        for got, want in zip(ours, theirs):
            assert np.array_equal(np.asarray(got), np.asarray(want)), (name, method, dt)


@pytest.mark.parametrize("num, den", [
    ([1.0], [0.05, 1.0]),                                    # the feedforward's first-order filters
    (np.polymul([1, 117.8], [1, 117.8]), [1, 0, 0]),          # C_v = K (1 + w_i/s)^2, unit gain
    ([2.0, 3.0, 1.0], [4.0, 1.0, 0.5]),                      # biproper, den not monic
    ([0.0, 1.0], [1.0, 2.0]),                                # a leading zero in num
    ([3.0], [2.0]),                                          # a pure gain
])
def test_tf2ss_and_its_discretisation_match_scipy_signal(num, den):
    ours = tf2ss(num, den)
    with warnings.catch_warnings():           # scipy's word on the leading zero: nothing to see
        warnings.simplefilter("ignore", sig.BadCoefficients)
        theirs = sig.tf2ss(num, den)
    for got, want in zip(ours, theirs):
        assert np.array_equal(got, want)
    got = DiscreteSS.from_continuous_tf(num, den, 1e-3, "bilinear")
    Ad, Bd, Cd, Dd, _ = sig.cont2discrete(theirs, 1e-3, method="bilinear")
    assert np.array_equal(got.A, Ad) and np.array_equal(got.B, Bd)
    assert np.array_equal(got.C, Cd) and np.array_equal(got.D, Dd)


def test_an_improper_or_unknown_system_is_refused():
    with pytest.raises(ValueError, match="improper"):
        tf2ss([1.0, 2.0, 3.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="unknown discretisation"):
        cont2discrete(np.eye(1), np.eye(1), np.eye(1), np.eye(1), 1e-3, "foh")


@pytest.mark.parametrize("rate_hz", [5000.0, 1000.0, 2000.0])
def test_the_rate_observers_gain_is_the_one_place_poles_finds(rate_hz):
    dt = 1.0 / rate_hz
    obs = RateObserver.design(dt)
    A, B, _, C = tracking_mirror_ss()
    d = DiscreteSS.from_continuous_ss(A, B, C, np.zeros((1, 1)), dt, "zoh")
    poles = np.exp(-dt * 2 * np.pi * 20.0 * np.array([1.0, 1.1, 1.2]))
    want = sig.place_poles(d.A.T, (d.C @ d.A).T, poles).gain_matrix.T[:, 0]
    assert np.allclose(obs.L, want, rtol=1e-8, atol=0)
    L = np.array(obs.L).reshape(-1, 1)
    assert np.allclose(sorted(np.linalg.eigvals(d.A - L @ d.C @ d.A).real), sorted(poles), rtol=0, atol=1e-10)
    with pytest.raises(np.linalg.LinAlgError):      # an uncontrollable pair has no such gain
        _ackermann(np.eye(2), np.array([[1.0], [1.0]]), np.array([0.5, 0.6]))


def test_building_a_services_node_does_not_import_scipy_signal():
    # A service pays its imports at every start and restart (fault recovery): scipy.signal alone
    # is ~0.9 s of CPU. The analysis may use it; starting a loop service must not.
    code = ("import sys\n"
            "from rig.core.config import load_config\n"
            "from rig.nodes.design import design\n"
            "from rig.nodes.graph import service_node\n"
            "d = design(load_config(cli={}, environ={}))\n"
            "for name in ('bench', 'servo', 'target', 'camera'):\n"
            "    service_node(d, name)\n"
            "print(sorted(k for k in sys.modules if k.split('.')[:2] == ['scipy', 'signal']))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def test_the_batched_frequency_response_is_the_per_frequency_one_bit_for_bit():
    from rig.control.models import design_velocity_loop, discretize_plant

    f = np.logspace(-1, np.log10(499.0), 500)
    for s in (design_velocity_loop(1000.0).controller, discretize_plant(1 / 5000)[0]):
        z = np.exp(2j * np.pi * f * s.dt)
        one = [s.D[0, 0] + (s.C @ np.linalg.solve(zi * np.eye(s.n) - s.A, s.B))[0, 0] for zi in z]
        assert np.array_equal(s.freqresp(f), np.array(one))
    gain = DiscreteSS(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.array([[2.5]]), 1e-3)
    assert np.array_equal(gain.freqresp([1.0, 2.0]), np.array([2.5, 2.5], complex))
    assert gain.freqresp(3.0).shape == (1,)


def test_a_compiled_tick_steps_and_reads_several_systems_as_their_own_functions_do_bit_for_bit():
    from rig.control.lti import FloatStepper, _compile_output, compile_tick

    rng = np.random.default_rng(3)
    systems = []
    for name, (A, B, C, D) in list(_rig_systems())[:4]:
        ss = DiscreteSS.from_continuous_ss(A, B, C, D, 2e-4, "zoh")
        systems.append((FloatStepper(ss), tuple(float(v) for v in ss.C[0])))
    steppers = [s for s, _ in systems]
    tick = compile_tick(steppers, [(k, C) for k, (_, C) in enumerate(systems)])
    xs = [list(rng.normal(size=len(s.x))) for s in steppers]
    own = [list(x) for x in xs]
    for _ in range(200):
        us = list(rng.normal(size=len(steppers)))
        out = tick(*xs, *us)
        xs = list(out[:len(steppers)])
        own = [s.compiled[0](x, u) for s, x, u in zip(steppers, own, us)]
        assert xs == own
        assert list(out[len(steppers):]) == [_compile_output(C, 0.0)(x, 0.0) for (_, C), x in zip(systems, own)]
