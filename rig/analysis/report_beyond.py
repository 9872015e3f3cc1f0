"""Report figures of the ``beyond`` campaign (docs/beyond.md): drawing only.

* ``figB1_vs_sp.png``      ETF of DCCC and the blend relative to SP's: measured points (sine trials)
                           over the exact analysis (the blend: at its settled weights); below 0 dB
                           is better than SP;
* ``figB2_weights.png``    the weights the blend settled at in each sine trial (from its
                           adaptation stream) against the analysis' optimum over the box;
* ``figB3_delay.png``      the delay step: the blend's delay estimate and model delay against the
                           true delay of each frame, and the tracking errors through the step;
* ``figB4_manoeuvres.png`` tracking errors on each manoeuvring target (the paper's, the agile one);
* ``figB5_noise.png``      the error on the undriven axis with the synthetic camera (centroid noise).
"""

from __future__ import annotations

import json
import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rig.analysis.analyze import SweepCurve, TrialAnalysis, loop_config  # noqa: E402

COLORS = {"sp": "tab:blue", "dccc": "tab:red", "blend": "tab:purple"}
NAMES = {"sp": "SP", "dccc": "DCCC", "blend": "blend"}


def figures(analyses: list[TrialAnalysis], baseline: list[SweepCurve]) -> list[tuple[str, str, str, object]]:
    out = []
    by_kind = {c.controller: c for c in baseline if c.points}
    if "sp" in by_kind and ("blend" in by_kind or "dccc" in by_kind):
        out.append(("figB1_vs_sp.png", "ETF relative to SP",
                    "|E/R| of DCCC and the blend minus SP's, at matched delay (ideal camera). Circles: measured from "
                    "sine trials (DFT over whole periods); lines: the exact sampled-data analysis, for the blend at the "
                    "weighting its online fit settles at (the minimum over the allowed box; its nulls are cut at the "
                    "plot's floor). Below 0 dB the controller is better than SP.", fig_vs_sp(by_kind)))
    if "blend" in by_kind:
        fig = fig_weights(analyses, by_kind["blend"])
        if fig is not None:
            out.append(("figB2_weights.png", "The blend's settled weights",
                        "Weights of the prediction's position correction (w1) and velocity feedforward (w2) at the end "
                        "of each sine trial, per axis at its frequency (markers, from the controller's adaptation "
                        "stream in the log), and the weighting that minimises the analysed |E/R| (lines).", fig))
    fig = fig_delay_step(analyses)
    if fig is not None:
        out.append(("figB3_delay.png", "A step of the loop delay, 20 -> 28 ms",
                    "Top: the true delay of each frame (exposure stamp to delivery), the blend's delay estimate "
                    "(median of the last five frames' measured delays) and the model delay it uses (following the "
                    "estimate at no more than 5 ms/s, gains from a schedule of sets checked stable). Bottom: the "
                    "tracking error on x, DCCC and blend with the model delay fixed at 20 ms and the blend "
                    "identifying it.", fig))
    fig = fig_manoeuvres(analyses)
    if fig is not None:
        out.append(("figB4_manoeuvres.png", "Manoeuvring targets",
                    "True tracking error on x for the paper's manoeuvre (almost all its energy below 0.5 Hz) and the "
                    "agile one (acceleration content near 1 Hz), synthetic camera.", fig))
    fig = fig_noise(analyses)
    if fig is not None:
        out.append(("figB5_noise.png", "Centroid noise on an undriven axis",
                    "RMS error on y (not driven) while x tracks a 0.5 Hz sine, synthetic camera: the loop's response "
                    "to the centroid noise alone, per controller and seed.", fig))
    return out


def _floor(db: np.ndarray, lo: float = -120.0) -> np.ndarray:
    return np.maximum(db, lo)


def fig_vs_sp(by_kind: dict[str, SweepCurve]):
    sp = by_kind["sp"]
    pts = sorted({p.freq_hz for c in by_kind.values() for p in c.points})
    f = np.logspace(math.log10(min(pts) / 1.2), math.log10(max(pts) * 1.2), 40)
    sp_db = 20 * np.log10(np.abs(sp.analytic(f)))
    fig, ax = plt.subplots(figsize=(8, 4.8))
    for kind in ("dccc", "blend"):
        c = by_kind.get(kind)
        if c is None:
            continue
        ax.semilogx(f, _floor(20 * np.log10(np.abs(c.analytic(f)) + 1e-300)) - sp_db, "-", color=COLORS[kind],
                    lw=1.2, label=f"{NAMES[kind]} (analysis)")
        pf = np.array([p.freq_hz for p in c.points])
        ax.semilogx(pf, [p.db for p in c.points] - 20 * np.log10(np.abs(sp.analytic(pf))), "o", color=COLORS[kind],
                    mfc="none", label=f"{NAMES[kind]} (measured)")
    ax.axhline(0.0, color=COLORS["sp"], lw=1, ls="--", label="SP")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("|E/R| - |E/R|_SP [dB]")
    ax.set_title("ETF relative to SP (below 0: better than SP)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return fig


def fig_weights(analyses: list[TrialAnalysis], blend: SweepCurve):
    loop = json.dumps(blend.loop, sort_keys=True)
    meas = []
    for a in analyses:
        if a.controller != "blend" or a.adaptation is None or json.dumps(loop_config(a.config), sort_keys=True) != loop:
            continue
        for ax, r in a.axes.items():
            if len(r.points) == 1:
                meas.append((r.points[0].freq_hz, a.adaptation.weights[ax]))
    if not meas:
        return None
    from rig.control.sampled import analytic_loop
    from rig.core.config import load_config

    adapted = analytic_loop(load_config(cli=blend.config, environ={}))
    fs = sorted({m[0] for m in meas})
    f = np.logspace(math.log10(fs[0] / 1.2), math.log10(fs[-1] * 1.2), 40)
    w = np.array(adapted.weights(f))
    fig, axs = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for i, name in enumerate(("w1 (position correction)", "w2 (velocity feedforward)")):
        axs[i].semilogx(f, w[:, i], "-", color=COLORS["blend"], lw=1.2, label="optimum of the analysis")
        axs[i].semilogx([m[0] for m in meas], [m[1][i] for m in meas], "o", color=COLORS["blend"], mfc="none",
                        label="settled in the trial")
        axs[i].set_ylabel(name)
        axs[i].grid(True, which="both", alpha=0.3)
    axs[0].legend(fontsize=8)
    axs[-1].set_xlabel("frequency [Hz]")
    fig.tight_layout()
    return fig


def _delay_trials(analyses: list[TrialAnalysis]) -> list[TrialAnalysis]:
    return [a for a in analyses if a.config and a.config.get("bench", {}).get("frame_delay_steps") and a.traces]


def fig_delay_step(analyses: list[TrialAnalysis]):
    trials = _delay_trials(analyses)
    ident = [a for a in trials if a.adaptation is not None and a.adaptation.steps]
    if not ident:
        return None
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    ad = ident[0].adaptation
    a0.step(ad.t, ad.truth * 1e3, where="post", color="k", lw=2, label="true delay")
    a0.plot(ad.t, ad.tau_hat * 1e3, "--", color="tab:orange", lw=1.2, label="estimate")
    a0.plot(ad.t, ad.tau_m * 1e3, "-", color=COLORS["blend"], lw=1.2, label="model delay in use")
    s = ad.steps[0]
    a0.set_title(f"estimate within 1 ms after {s.estimate_settle_s:.2f} s, model delay after "
                 f"{s.model_settle_s:.2f} s" if s.estimate_settle_s is not None and s.model_settle_s is not None
                 else "delay step", fontsize=9)
    a0.set_ylabel("delay [ms]")
    a0.legend(fontsize=8)
    a0.grid(True, alpha=0.3)
    for a in trials:
        ident_on = a.adaptation is not None and a.adaptation.steps and (a.config["controller"].get("delay_id") or {}).get(
            "source") == "stamp"
        label = f"{NAMES.get(a.controller, a.controller)}{' (identifying)' if ident_on else ' (model delay fixed)'}"
        rms = a.axes["x"].rms * 1e6
        a1.plot(a.traces.t, a.traces["error_x"] * 1e6, lw=0.9, color=COLORS.get(a.controller, "k"),
                ls="-" if ident_on or a.controller != "blend" else ":", label=f"{label}: rms {rms:.3g} urad after "
                                                                          f"{a.settle_s:g} s")
    a1.set_xlabel("t [s]")
    a1.set_ylabel("R - Y on x [urad]")
    a1.legend(fontsize=8)
    a1.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig


def _profile(a: TrialAnalysis) -> str | None:
    d = (a.waveform or {}).get("x", {})
    if d.get("type") != "manoeuvre":
        return None
    return f"{len(d['legs'])} legs, {d['turn']:g} s turns"


def fig_manoeuvres(analyses: list[TrialAnalysis]):
    groups: dict[str, dict[str, TrialAnalysis]] = {}
    for a in sorted(analyses, key=lambda a: ((a.config or {}).get("seed", 0), a.trial_id)):
        p = _profile(a)
        if p is not None and a.traces is not None and a.controller in COLORS:
            groups.setdefault(p, {}).setdefault(a.controller, a)
    if not groups:
        return None
    fig, axs = plt.subplots(len(groups), 1, figsize=(9, 3.4 * len(groups)), squeeze=False)
    for axp, (p, trials) in zip(axs[:, 0], sorted(groups.items(), reverse=True)):
        for kind in ("sp", "dccc", "blend"):
            a = trials.get(kind)
            if a is None:
                continue
            axp.plot(a.traces.t, a.traces["error_x"] * 1e6, lw=0.9, color=COLORS[kind],
                     label=f"{NAMES[kind]} (rms {a.axes['x'].rms * 1e6:.3g}, peak {a.axes['x'].peak * 1e6:.3g} urad)")
        axp.set_title(f"manoeuvre: {p}", fontsize=9)
        axp.set_ylabel("R - Y [urad]")
        axp.grid(True, alpha=0.3)
        axp.legend(fontsize=8)
    axs[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    return fig


def fig_noise(analyses: list[TrialAnalysis]):
    rows = []
    for a in analyses:
        d = a.waveform or {}
        cam = ((a.config or {}).get("bench", {}).get("camera", {}) or {}).get("backend")
        if cam == "synthetic" and d.get("y", {}).get("type") == "constant" and d.get("x", {}).get("type") == "sine":
            rows.append((a.controller, (a.config or {}).get("seed", 0), a.axes["y"].rms * 1e6))
    if not rows:
        return None
    kinds = [k for k in ("sp", "dccc", "blend") if any(r[0] == k for r in rows)]
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for i, k in enumerate(kinds):
        vals = sorted((s, v) for kk, s, v in rows if kk == k)
        for j, (s, v) in enumerate(vals):
            ax.bar(i + 0.35 * (j - (len(vals) - 1) / 2), v, width=0.33, color=COLORS[k], alpha=0.6 + 0.4 * (j % 2))
            ax.text(i + 0.35 * (j - (len(vals) - 1) / 2), v, f"{v:.3f}", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(range(len(kinds)), [NAMES[k] for k in kinds])
    ax.set_ylabel("rms error on the undriven axis [urad]")
    ax.set_title("Centroid noise through the loop (bars: seeds)")
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    return fig
