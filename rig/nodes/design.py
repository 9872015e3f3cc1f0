"""A rig's derived design, computed once from its validated config: the waveform, the controller
gains (Section V) and the velocity loop C_v. Every node, runner and command that needs one of
them takes it from here, so the same config never yields two designs."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rig.control.gains import Gains, gains_of
from rig.control.models import VelocityLoopDesign, design_velocity_loop
from rig.core.config import ConfigError, TrialConfig
from rig.signals.waveforms import WaveformError, make_waveform


@dataclass(frozen=True)
class RigDesign:
    cfg: TrialConfig
    waveform: object
    gains: Gains
    velocity_loop: VelocityLoopDesign


def design(cfg: TrialConfig) -> RigDesign:
    """The design of ``cfg``; a bad waveform, one beyond the bench's range, or an unstable velocity
    loop is a ConfigError."""
    try:
        waveform = make_waveform(cfg.waveform.name, **dict(cfg.waveform.params))
    except WaveformError as exc:
        raise ConfigError(f"waveform: {exc}") from None
    check_range(waveform, cfg)
    vl = design_velocity_loop(cfg.servo.rate_hz, cfg.servo.crossover_hz)
    if not vl.stable:
        raise ConfigError(f"velocity loop unstable at {cfg.servo.rate_hz:g} Hz: {vl.summary()}")
    return RigDesign(cfg, waveform, gains_of(cfg.controller, cfg.bench.frame_rate_hz), vl)


RANGE_CHECK_HZ = 2000.0     # the waveform is checked on this grid over the whole trial
RANGE_CHECK_CHUNK = 1 << 20  # grid points evaluated at once


def check_range(waveform, cfg: TrialConfig) -> None:
    """Refuse a stimulus the bench cannot follow: the target beyond the tracking range (the
    servo's soft angle limit, inside the limit switch and the mechanical stops), or faster than
    the servo's rate limit. Checked on a grid over the whole trial (every waveform is a pure
    function of time, so this is what the trial will ask for)."""
    n = max(2, int(cfg.duration_s * RANGE_CHECK_HZ) + 1)
    step = cfg.duration_s / (n - 1)
    s = cfg.servo
    for axis, wf in (("x", waveform.x), ("y", waveform.y)):
        # (peak, its time) of the angle and of the rate over the whole grid, a chunk at a time:
        # a day-long trial's grid does not have to fit in memory at once.
        # The first non-finite value, else the largest (np.max's answer on the whole grid).
        worst = {"angle": (0.0, 0.0), "rate": (0.0, 0.0)}
        for j0 in range(0, n, RANGE_CHECK_CHUNK):
            t = np.arange(j0, min(n, j0 + RANGE_CHECK_CHUNK)) * step
            for what, values in (("angle", wf.value(t)), ("rate", wf.velocity(t))):
                if not math.isfinite(worst[what][0]):
                    continue
                v = np.abs(np.broadcast_to(np.asarray(values, float), t.shape))
                bad = ~np.isfinite(v)
                i = int(np.argmax(bad)) if bad.any() else int(np.argmax(v))
                if bad.any() or v[i] > worst[what][0]:
                    worst[what] = (float(v[i]), float(t[i]))
        (peak, at), (fastest, at_rate) = worst["angle"], worst["rate"]
        if not math.isfinite(peak) or peak > s.angle_limit:
            raise ConfigError(f"waveform: the target reaches {peak:.4g} rad on {axis} at {at:.3g} s, beyond the "
                              f"bench's tracking range servo.angle_limit = {s.angle_limit:g} rad")
        if not math.isfinite(fastest) or fastest > s.rate_limit:
            raise ConfigError(f"waveform: the target moves at {fastest:.4g} rad/s on {axis} at {at_rate:.3g} s, faster "
                              f"than the servo's rate limit servo.rate_limit = {s.rate_limit:g} rad/s")
