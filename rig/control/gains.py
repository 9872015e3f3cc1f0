"""The controller gains of Section V, from numbers: the one place gains are resolved.

Auto-tune: SP gets k = C_p = 1/dtau; with feedforward (SP+VFF, DCCC) k = 1/T = 1/(2 dtau), where
dtau = delay_uncertainty * tau_m. Gains given by hand that break the stability condition (22)
(k + 1/T <= 1/dtau) are returned with a warning; whether the sampled loop is stable is
:func:`rig.control.sampled.lifted_loop`'s question.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Gains:
    """Resolved controller gains and the Section V check."""

    cp: float
    ff_T_s: float | None
    auto: bool
    warnings: tuple[str, ...]


def section_v_gains(*, uses_model: bool, uses_feedforward: bool, tau_m_s: float, delay_uncertainty: float,
                    frame_rate_hz: float, rate_hz: float, cp: float | None = None,
                    ff_T_s: float | None = None) -> Gains:
    """Auto-tune by Section V where ``cp`` / ``ff_T_s`` are None; check (22) where they are given.

    The dual loop (no model) gets its gain from the delay alone: C_p = 0.5/(tau_m + T_f/2) gives
    about 60 deg of phase margin on 1/s with the delay and the frame hold.
    """
    warnings: list[str] = []
    dtau = delay_uncertainty * tau_m_s
    auto = cp is None
    if not uses_model:
        return Gains(cp if cp is not None else 0.5 / (tau_m_s + 0.5 / frame_rate_hz), None, auto, ())
    if uses_feedforward:
        k = cp if cp is not None else 1.0 / (2.0 * dtau)
        T = ff_T_s if ff_T_s is not None else 2.0 * dtau
        auto = auto and ff_T_s is None
        if k + 1.0 / T > 1.0 / dtau * (1 + 1e-9):
            warnings.append(f"k + 1/T = {k + 1 / T:.1f} exceeds 1/dtau = {1 / dtau:.1f}: the stability "
                            f"condition (22) for a {100 * delay_uncertainty:.0f}% delay uncertainty is broken")
    else:
        k = cp if cp is not None else 1.0 / dtau
        T = None
        if k > 1.0 / dtau * (1 + 1e-9):
            warnings.append(f"C_p = {k:.1f} exceeds 1/dtau = {1 / dtau:.1f}: the SP stability condition "
                            f"(22 with 1/T -> 0) for a {100 * delay_uncertainty:.0f}% delay uncertainty is broken")
    if k / rate_hz > 0.5:
        warnings.append(f"C_p T = {k / rate_hz:.2f} at the {rate_hz:g} Hz controller rate: raise controller.rate_hz")
    return Gains(k, T, auto, tuple(warnings))


BLEND_CORE_GAIN = 0.7   # blend: core C_p = BLEND_CORE_GAIN / dtau (docs/beyond.md)


def gains_of(c, frame_rate_hz: float) -> Gains:
    """:func:`section_v_gains` for a ControllerConfig ``c`` (the numbers it holds); for the
    ``blend`` kind (beyond the paper) its core SP gain."""
    if c.kind == "blend":
        # The core SP loop 30 % inside Section V's bound 1/dtau: SP's sampled loop at 1/dtau is
        # unstable with tau_m = tau - dtau, and the blend must stay stable at every weighting.
        given = c.blend.cp if c.blend.cp is not None else c.cp
        cp = given if given is not None else BLEND_CORE_GAIN / c.dtau
        return Gains(cp, None, given is None, ())
    return section_v_gains(uses_model=c.uses_model, uses_feedforward=c.uses_feedforward, tau_m_s=c.tau_m_s,
                           delay_uncertainty=c.delay_uncertainty, frame_rate_hz=frame_rate_hz, rate_hz=c.rate_hz,
                           cp=c.cp, ff_T_s=c.ff_T_s)
