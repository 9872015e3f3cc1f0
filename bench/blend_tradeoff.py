"""The blend controller's design trade-off: robustness against the margin to SP (docs/beyond.md).

For each design (core gain k/dtau, W's corner, the top of the velocity weight's range) it prints
the worst spectral radius over every weighting of the box for the four delay mismatches that
matter (true delay tau_m -+ dtau with tau_m = 20 ms; model delay tau_m = 10 / 30 ms with
tau = 20 ms, the gains of dtau = 10 ms kept) and the ETF of the adapted loop relative to SP's at
0.5-10 Hz (the worst, and at 3 and 6 Hz where the margin is smallest), from the exact
sampled-data analysis. Run with ``python bench/blend_tradeoff.py`` (a few minutes).
"""

from __future__ import annotations

import itertools
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # tiny matrices: threads only cost time
try:
    import rig  # noqa: F401  (installed editable)
except ImportError:  # plain checkout: make the repo root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from rig.control.sampled import AdaptedBlendLoop, blend_design, blend_loop, lifted_loop
from rig.core.config import load_config

F = [0.5, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
MISMATCH = [("tau 10", 0.020, 0.010), ("tau 30", 0.020, 0.030), ("tau_m 10", 0.010, 0.020), ("tau_m 30", 0.030, 0.020)]


def cfg(**controller):
    return load_config(cli={"controller": {"kind": "blend", **controller}}, environ={})


def main() -> None:
    sp = lifted_loop(load_config(cli={"controller": {"kind": "sp"}}, environ={})).etf_db(F)
    print("core k  corner  w2 top | worst radius: " + "  ".join(f"{m[0]:>8}" for m in MISMATCH)
          + " | vs SP [dB]: worst    3 Hz    6 Hz")
    for k, corner, w2top in itertools.product((0.6, 0.7, 0.8), (3.0, 4.5, 6.0), (1.0, 1.1, 1.25)):
        blend = {"cp": k / 0.010, "corner_hz": corner, "w2": [-0.75, w2top]}
        d = blend_design(cfg(blend=blend))
        radii = []
        for _, tau_m, tau in MISMATCH:
            c = load_config(cli={"controller": {"kind": "blend", "blend": blend, "tau_m_s": tau_m,
                                                "delay_uncertainty": 0.010 / tau_m},
                                 "bench": {"frame_delay_s": tau}}, environ={})
            loop = blend_loop(c, d)
            radii.append(max(loop.closed(w).spectral_radius for w in d.weights_grid(3)))
        e = AdaptedBlendLoop(blend_loop(cfg(blend=blend), d), d).etf_db(F) - sp
        mark = " *" if (k, corner, w2top) == (0.7, 4.5, 1.1) else ""
        print(f"  {k:4.2f}  {corner:4.1f} Hz  {w2top:5.2f} |               "
              + "  ".join(f"{r:8.4f}" for r in radii)
              + f" |          {e.max():+6.2f}  {e[F.index(3)]:+6.2f}  {e[F.index(6)]:+6.2f}{mark}", flush=True)
    print("(*: the default. A radius >= 1 is an unstable weighting in the box for that mismatch.)")


if __name__ == "__main__":
    main()
