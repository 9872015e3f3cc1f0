"""A rig's derived design, computed once from its validated config: the waveform, the controller
gains (Section V) and the velocity loop C_v. Every node, runner and command that needs one of
them takes it from here, so the same config never yields two designs."""

from __future__ import annotations

from dataclasses import dataclass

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
    """The design of ``cfg``; a bad waveform or an unstable velocity loop is a ConfigError."""
    try:
        waveform = make_waveform(cfg.waveform.name, **dict(cfg.waveform.params))
    except WaveformError as exc:
        raise ConfigError(f"waveform: {exc}") from None
    vl = design_velocity_loop(cfg.servo.rate_hz, cfg.servo.crossover_hz)
    if not vl.stable:
        raise ConfigError(f"velocity loop unstable at {cfg.servo.rate_hz:g} Hz: {vl.summary()}")
    return RigDesign(cfg, waveform, gains_of(cfg.controller, cfg.bench.frame_rate_hz), vl)
