"""A rig's derived design, computed once from its validated config: the waveform, the controller
gains (Section V) and the velocity loop C_v. Every node, runner and command that needs one of
them takes it from here, so the same config never yields two designs."""

from __future__ import annotations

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


def check_range(waveform, cfg: TrialConfig) -> None:
    """Refuse a stimulus the bench cannot follow: the target beyond the tracking range (the
    servo's soft angle limit, inside the limit switch and the mechanical stops), or faster than
    the servo's rate limit. Checked on a grid over the whole trial (every waveform is a pure
    function of time, so this is what the trial will ask for)."""
    n = max(2, int(cfg.duration_s * RANGE_CHECK_HZ) + 1)
    t = np.linspace(0.0, cfg.duration_s, n)
    s = cfg.servo
    for axis, wf in (("x", waveform.x), ("y", waveform.y)):
        angle = np.abs(np.asarray(wf.value(t), float))
        rate = np.abs(np.asarray(wf.velocity(t), float))
        peak, i = float(np.max(angle)), int(np.argmax(angle))
        if not np.isfinite(peak) or peak > s.angle_limit:
            raise ConfigError(f"waveform: the target reaches {peak:.4g} rad on {axis} at {t[i]:.3g} s, beyond the "
                              f"bench's tracking range servo.angle_limit = {s.angle_limit:g} rad")
        fastest, i = float(np.max(rate)), int(np.argmax(rate))
        if not np.isfinite(fastest) or fastest > s.rate_limit:
            raise ConfigError(f"waveform: the target moves at {fastest:.4g} rad/s on {axis} at {t[i]:.3g} s, faster "
                              f"than the servo's rate limit servo.rate_limit = {s.rate_limit:g} rad/s")
