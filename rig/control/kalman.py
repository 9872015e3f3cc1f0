"""Trajectory prediction Q of the DCCC: the constant-acceleration Kalman filter of eqs. (6)-(12).

The filter runs on filterpy's ``KalmanFilter`` at the frame rate, on the reconstructed past
trajectory r_k, which describes the target at the (estimated) exposure time t_k - tau_m. Between
frames the prediction is propagated analytically to every control tick with horizon
h = tau_m + (time since the frame), which handles fractional frames exactly; holding it
for a whole frame instead costs ~30 dB at 0.1 Hz.

The covariance starts at the steady-state prior (discrete Riccati solution), so the filter has
its steady-state gain from the first frame and the loop is the LTI system the analysis predicts.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.linalg import solve_discrete_are

from rig.core.config import KalmanConfig


def transition(T: float) -> np.ndarray:
    """A of eq. (7)."""
    return np.array([[1.0, T, 0.5 * T * T], [0.0, 1.0, T], [0.0, 0.0, 1.0]])


def noise_input(T: float) -> np.ndarray:
    """G of eq. (7): the jerk enters position, velocity and acceleration."""
    return np.array([[T ** 3 / 6.0], [T * T / 2.0], [T]])


H = np.array([[1.0, 0.0, 0.0]])


def steady_state(cfg: KalmanConfig, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state prior covariance P (eq. 9 fixed point) and gain K (eq. 10)."""
    P, K = _steady_state(cfg.ratio, cfg.meas_std, T)
    return P.copy(), K.copy()


@functools.lru_cache(maxsize=64)
def _steady_state(ratio: float, meas_std: float, T: float) -> tuple[np.ndarray, np.ndarray]:
    # (cached: the sampled-data analysis solves the same DARE for every loop it builds)
    A = transition(T)
    G = noise_input(T)
    # Solve in units of J (only I/J matters for the gain), then scale back: keeps the DARE well conditioned.
    Q = G @ G.T * ratio
    P = solve_discrete_are(A.T, H.T, Q, np.array([[1.0]]))
    K = P @ H.T / (H @ P @ H.T + 1.0)[0, 0]
    return P * meas_std ** 2, K


class TrajectoryPredictor:
    """One axis of Q: filterpy Kalman filter plus analytic propagation to any horizon."""

    def __init__(self, cfg: KalmanConfig, frame_period_s: float) -> None:
        self.cfg = cfg
        prior, K = steady_state(cfg, frame_period_s)
        self.P0 = (np.eye(3) - K @ H) @ prior  # steady-state posterior: predict() turns it into the prior
        # Imported here: filterpy's package imports scipy.stats (~0.6 s), which the design maths,
        # `rig design` and a command's error paths never need.
        from filterpy.kalman import KalmanFilter

        self.kf = KalmanFilter(dim_x=3, dim_z=1)
        self.kf.H = H.copy()
        self.kf.R = np.array([[cfg.meas_std ** 2]])
        self._T = None
        self._set_period(frame_period_s)
        self.t_meas_ns: int | None = None
        self.initialised = False

    def _set_period(self, T: float) -> None:
        if T != self._T:
            G = noise_input(T)
            self.kf.F = transition(T)
            self.kf.Q = G @ G.T * self.cfg.jerk_std ** 2
            self._T = T

    def update(self, r: float, t_meas_ns: int) -> None:
        """Eqs. (8)-(12) for a measurement r of the target at time ``t_meas_ns``."""
        if not self.initialised:
            self.kf.x = np.array([[r], [0.0], [0.0]])
            self.kf.P = self.P0.copy()
            self.initialised = True
        else:
            T = (t_meas_ns - self.t_meas_ns) * 1e-9
            if T <= 0:
                return  # out-of-order or duplicate measurement: nothing to add
            self._set_period(T)
            self.kf.predict()
            self.kf.update(np.array([[r]]))
        self.t_meas_ns = t_meas_ns
        x = self.kf.x
        self._p, self._v, self._a = float(x[0, 0]), float(x[1, 0]), float(x[2, 0])

    def position_at(self, t_ns: int) -> float:
        h = (t_ns - self.t_meas_ns) * 1e-9
        return self._p + self._v * h + 0.5 * self._a * h * h

    def velocity_at(self, t_ns: int) -> float:
        h = (t_ns - self.t_meas_ns) * 1e-9
        return self._v + self._a * h

    @property
    def velocity(self) -> float:
        """Velocity estimate at the measurement time (no prediction)."""
        return self._v

    @property
    def acceleration(self) -> float:
        """Acceleration estimate (constant between measurements: the model's)."""
        return self._a
