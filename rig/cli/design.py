"""``rig design`` for the blend controller: its gains, robustness and the ETF at the settled weights."""

from __future__ import annotations

import dataclasses

import numpy as np

from rig.nodes.design import RigDesign


def print_blend_design(rig: RigDesign, freqs: list[float]) -> int:
    from rig.control.sampled import AdaptedBlendLoop, analytic_loop, blend_check, blend_design, blend_loop

    cfg = rig.cfg
    c = cfg.controller
    d = blend_design(cfg)
    auto = c.blend.cp is None and c.cp is None
    print(f"controller blend at {c.rate_hz:g} Hz: core C_p = {d.cp:g}{' (auto-tuned: 0.7/dtau)' if auto else ''}, "
          f"W = (1 + {d.poles} s/w)/(1 + s/w)^{d.poles} at {d.corner_hz:.3g} Hz; dtau = {c.dtau * 1e3:g} ms")
    print(f"  weights: w1 (position correction) in [{d.w1[0]:g}, {d.w1[1]:g}], w2 (velocity) in [{d.w2[0]:g}, "
          f"{d.w2[1]:g}], starting at ({d.prior[0]:g}, {d.prior[1]:g}); "
          + (f"fitted online over {c.blend.adapt_s:g} s" if c.blend.adapt else "fixed (blend.adapt = false)"))
    print("  " + rig.velocity_loop.summary())
    loop = analytic_loop(cfg)
    what = "over every weighting of the box" if c.blend.adapt else "at the fixed weights"
    print(f"  sampled loop: spectral radius {loop.spectral_radius:.4f} {what} ({'stable' if loop.stable else 'UNSTABLE'})")
    # Section V's uncertainty: the true delay anywhere in tau_m +- dtau, the gains as designed.
    radii = []
    for k in (-1.0, 1.0):
        bench = dataclasses.replace(cfg.bench, frame_delay_s=cfg.bench.frame_delay_s + k * c.dtau)
        shifted = blend_loop(dataclasses.replace(cfg, bench=bench), d)
        radii.append(AdaptedBlendLoop(shifted, d).spectral_radius if c.blend.adapt
                     else shifted.closed(tuple(c.blend.weights)).spectral_radius)
    print(f"  true delay tau -+ dtau ({(cfg.bench.frame_delay_s - c.dtau) * 1e3:g} / "
          f"{(cfg.bench.frame_delay_s + c.dtau) * 1e3:g} ms): spectral radius {radii[0]:.4f} / {radii[1]:.4f} "
          f"({'stable' if max(radii) < 1 else 'UNSTABLE'})")
    if c.delay_id.source != "off":
        from rig.control.sampled import identified_uncertainty

        u = identified_uncertainty(cfg)
        r = blend_check(cfg, c.tau_m_s, d, 0.5 * c.delay_id.step_s, u)
        print(f"  delay identification ({c.delay_id.source}): gain sets re-tuned for +-{u * 1e3:g} ms, each checked "
              f"before use; at tau_m = {c.tau_m_s * 1e3:g} ms the check's worst radius is {r:.4f}")
    if c.blend.adapt:
        print("  f [Hz]   |E/R| [dB]   phase [deg]   settled weights (w1, w2)")
        for f in freqs:
            w, s = loop.optimum(f)
            print(f"  {f:6g}   {_db(s):9.2f}   {np.degrees(np.angle(s)):9.1f}   ({w[0]:+.3f}, {w[1]:+.3f})")
    else:
        e = loop.etf(freqs)
        print("  f [Hz]   |E/R| [dB]   phase [deg]")
        for f, s in zip(freqs, e):
            print(f"  {f:6g}   {_db(s):9.2f}   {np.degrees(np.angle(s)):9.1f}")
    return 0


def _db(s: complex) -> float:
    return float(20 * np.log10(max(abs(s), 1e-15)))
