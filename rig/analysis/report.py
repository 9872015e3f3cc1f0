"""Campaign report: the paper's figures as PNGs and one self-contained HTML page (``rig report``).

Drawing only: every number comes from :mod:`rig.analyze` (the logs) and :mod:`rig.sampled`
(the analytic curves, through :meth:`rig.analyze.SweepCurve.analytic`). The figures:

* ``fig09_etf.png``          ETF |E/R| and phase of dual, SP, SP+TP, SP+VFF, DCCC: measured points over
                             the exact ETF of the sampled loop (Fig. 9);
* ``fig09b_delay.png``       the same for the delay-mismatch trials (tau_m != tau), SP and DCCC;
* ``fig09c_h1.png``          ETF curves from single chirp / multisine trials (H1, trusted bins solid);
* ``fig08_prediction.png``   target R, reconstructed past trajectory r and prediction rhat (Fig. 8);
* ``fig10_residuals.png``    true error over a few periods, SP vs DCCC, per frequency (Fig. 10);
* ``fig11_trajectories.png`` / ``fig12_errors.png``  the manoeuvring target (Figs. 11-12);
* ``figmc_<group>.png``      a Monte-Carlo group: the distribution of each figure over the draws
                             (histograms with median and 5-95 %) and the main one against each
                             dispersed parameter; a table gives median and 5-95 % of every figure.
                             Monte-Carlo trials stay out of the ETF sweep figures (one loop per draw).

A figure is drawn when the campaign has the trials it needs; the HTML page inlines every PNG
(base64), the table of every trial, the criteria checks (from ``index.json`` when the directory
is a campaign's), the campaign file and the provenance of the logs.
"""

from __future__ import annotations

import base64
import html
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from rig.analysis.analyze import (  # noqa: E402
    SweepCurve,
    TrialAnalysis,
    analyze_paths,
    loop_config,
    sweep,
)
from rig.analysis.distribution import Cell, montecarlo_cells  # noqa: E402
from rig.core.config import ConfigError  # noqa: E402
from rig.core.files import write_whole  # noqa: E402
from rig.logs.segments import trial_logs  # noqa: E402

COLORS = {"dual": "tab:gray", "sp": "tab:blue", "sp_tp": "tab:green", "sp_vff": "tab:orange", "dccc": "tab:red",
          "blend": "tab:purple"}
NAMES = {"dual": "dual loop", "sp": "SP", "sp_tp": "SP+TP", "sp_vff": "SP+VFF", "dccc": "DCCC", "blend": "blend"}


@dataclass
class Report:
    html: Path
    figures: list[Path] = field(default_factory=list)
    trials: int = 0
    warnings: list[str] = field(default_factory=list)
    damaged: list[str] = field(default_factory=list)     # trials whose logs are damaged (listed, drawn as far as read)


def build_report(src: str | Path, out: str | Path, workers: int = 1) -> Report:
    """Raises ConfigError when the folder has no readable trial log but had (or lists) some."""
    src, out = Path(src), Path(out)
    paths = trial_logs(src)        # a trial recorded in segments is one trial
    notes: list[str] = []
    index = _read_index(src, notes)
    missing = _missing_logs(src, index)
    if missing:
        notes.append(f"{len(missing)} trial log(s) listed in {src / 'index.json'} are missing, left out of the "
                     f"report: {_names(missing)} (run the campaign again to redo them)")
    analyses = analyze_paths(paths, traces=True, workers=workers)
    if (paths or missing) and not any(any(a.counts.values()) for a in analyses):
        what = "; ".join(notes + ([f"unreadable: {_names([p.name for p in paths])}"] if paths else []))
        raise ConfigError(f"{src}: no readable trial log, nothing to report ({what})")
    out.mkdir(parents=True, exist_ok=True)
    rep = Report(out / "index.html", trials=len(analyses), warnings=notes)
    for a in analyses:
        rep.warnings += [f"{a.trial_id}: {w}" for w in a.warnings]
        if a.truncated:
            rep.damaged.append(a.trial_id)
    cells = montecarlo_cells(index)
    drawn = {r["id"] for r in (index or {}).get("trials", []) if "montecarlo" in r}
    curves = sweep([a for a in analyses if a.trial_id not in drawn])
    baseline = [c for c in curves if c.label == c.controller]
    mismatch = [c for c in curves if c.label != c.controller and c.points]
    figs: list[tuple[str, str, Path]] = []     # (title, caption, path)

    def add(name: str, title: str, caption: str, fig) -> None:
        if fig is None:
            return
        p = out / name
        try:
            write_whole(p, lambda f: fig.savefig(f, dpi=110, format="png"))
        finally:
            plt.close(fig)
        rep.figures.append(p)
        figs.append((title, caption, p))

    add("fig09_etf.png", "Error transfer function (Fig. 9)",
        "Measured |E/R| (markers: DFT over whole periods of sine trials, true target and error) over the exact ETF of "
        "the same sampled-data loop (lines, rig.sampled.lifted_loop). As in the paper, SP improves on the dual loop, "
        "trajectory prediction (SP+TP) and velocity feedforward (SP+VFF) each add to SP at low frequency, and DCCC "
        "is far better than SP below its crossing with SP and worse above it (see the README: 1.73 Hz here, not the "
        "paper's 3.98 Hz).", fig_etf(baseline, "ETF with matched delay (tau_m = tau)"))
    add("fig09b_delay.png", "Delay uncertainty", "SP and DCCC with the model delay tau_m off the true 20 ms "
        "(default gains for dtau = 10 ms); dashed/dotted lines are the analytic ETFs of the mismatched loops. "
        "Trials the rig refused (unstable sampled loop) are listed in the table.",
        fig_etf([c for c in baseline if c.controller in ("sp", "dccc")] + mismatch, "ETF with delay mismatch",
                phase=False) if mismatch else None)
    add("fig09c_h1.png", "ETF from one broadband trial (H1)",
        "H1 = Pre/Prr (Welch) of a chirp/multisine trial; bins where the coherence is >= 0.9 and the stimulus "
        "excites the bin are drawn solid, the others faint. Lines: the analytic ETF.", fig_h1(curves))
    add("fig08_prediction.png", "Trajectory before and after prediction (Fig. 8)",
        "DCCC telemetry: the reconstructed past trajectory r = e + y_m(t - tau_m) lags the true target R by the "
        "delay; the Kalman prediction rhat removes the lag below 1 Hz and only partly at 2 Hz, with some amplitude "
        "overshoot, as the paper describes.", fig_prediction(analyses, baseline))
    add("fig10_residuals.png", "Residual tracking errors, SP vs DCCC (Fig. 10)",
        "True error R - Y over whole periods after settling, per stimulus frequency.", fig_residuals(analyses, baseline))
    man = _manoeuvre(analyses)
    add("fig11_trajectories.png", "Manoeuvring target: trajectories (Fig. 11)",
        "Target and mirror angle on x, SP and DCCC (synthetic camera: rendered and centroided frames).",
        fig_manoeuvre(man, errors=False))
    add("fig12_errors.png", "Manoeuvring target: errors (Fig. 12)", "True tracking error R - Y, SP and DCCC.",
        fig_manoeuvre(man, errors=True))
    mc_setup = (index or {}).get("campaign", {}).get("montecarlo", {})
    for group in sorted({c.group for c in cells}):
        setup = mc_setup.get(group, {})
        spread = "; ".join(f"{k}: {d.get('describe', '')}" for k, d in setup.get("disperse", {}).items())
        add(f"figmc_{group}.png", f"Monte-Carlo: {group}",
            f"{setup.get('n', '?')} draws (seed {setup.get('seed', '?')}), each with its own noise seed"
            + (f"; dispersed: {spread}" if spread else "") + ". Histograms of each figure over the draws; solid "
            "line: median, dashed: 5 % and 95 %. Right: the first figure against each dispersed parameter.",
            fig_montecarlo([c for c in cells if c.group == group]))
    if any(c.controller == "blend" for c in curves) or any(a.controller == "blend" for a in analyses):
        from rig.analysis import report_beyond as rb

        for name, title, caption, fig in rb.figures(analyses, baseline):
            add(name, title, caption, fig)
    page = _html(src, analyses, index, figs, curves, cells)
    write_whole(rep.html, lambda f: f.write_text(page))
    return rep


def _read_index(src: Path, notes: list[str]) -> dict | None:
    """The campaign's index.json (None: there is none, or it is damaged: a note says it was ignored)."""
    p = src / "index.json"
    if not p.is_file():
        return None
    try:
        index = json.loads(p.read_text())
    except (OSError, ValueError) as exc:      # unreadable, not UTF-8, not JSON
        why = f"not JSON ({exc.msg})" if isinstance(exc, json.JSONDecodeError) else f"unreadable ({exc})"
    else:
        if isinstance(index, dict) and isinstance(index.get("trials", []), list):
            return index
        why = "not a campaign index"
    notes.append(f"{p}: {why}, ignored: the report has no criteria checks, campaign file or Monte-Carlo figures")
    return None


def _missing_logs(src: Path, index: dict | None) -> list[str]:
    """The trials the index lists with a log that is not in the folder."""
    rows = (index or {}).get("trials", [])
    return [str(r.get("id", r["file"])) for r in rows
            if isinstance(r, dict) and isinstance(r.get("file"), str) and not (src / r["file"]).is_file()]


def _names(items: list[str], n: int = 10) -> str:
    return ", ".join(items[:n]) + (", ..." if len(items) > n else "")


# ----------------------------------------------------------------------------- figures

def _grid(points: list[float]) -> np.ndarray:
    lo = min(points + [0.1]) / 1.5
    hi = max(points + [10.0]) * 1.5
    return np.logspace(math.log10(lo), math.log10(min(hi, 24.9)), 240)


def _style(i: int) -> str:
    return ("-", "--", ":", "-.")[i % 4]


def fig_etf(curves: list[SweepCurve], title: str, phase: bool = True):
    curves = [c for c in curves if c.points]
    if not curves:
        return None
    f = _grid([p.freq_hz for c in curves for p in c.points])
    rows = 2 if phase else 1
    fig, axs = plt.subplots(rows, 1, figsize=(8, 7 if phase else 4.8), sharex=True, squeeze=False)
    seen: dict[str, int] = {}
    for c in curves:
        k = seen.get(c.controller, 0)
        seen[c.controller] = k + 1
        color = COLORS.get(c.controller, "k")
        name = NAMES.get(c.controller, c.controller) + c.label[len(c.controller):]
        fc = f if c.controller != "blend" else f[::6]     # (the adapted blend's analysis is an optimisation)
        h = c.analytic(fc)
        axs[0, 0].semilogx(fc, 20 * np.log10(np.maximum(np.abs(h), 1e-6)), _style(k), color=color, lw=1.2, label=name)
        pf = [p.freq_hz for p in c.points]
        axs[0, 0].semilogx(pf, [p.db for p in c.points], "o", color=color, ms=5, mfc="none")
        if phase:
            ph = np.degrees(np.unwrap(np.angle(h)))
            axs[1, 0].semilogx(fc, ph, _style(k), color=color, lw=1.2)
            axs[1, 0].semilogx(pf, unwrap_onto(pf, [p.phase_deg for p in c.points], fc, ph), "o", color=color,
                               ms=5, mfc="none")
    axs[0, 0].set_ylabel("|E/R| [dB]")
    axs[0, 0].set_title(title + " (lines: analytic; circles: measured)")
    axs[0, 0].legend(fontsize=8, loc="lower right")
    axs[0, 0].grid(True, which="both", alpha=0.3)
    if phase:
        axs[1, 0].set_ylabel("phase [deg] (unwrapped)")
        axs[1, 0].yaxis.set_major_locator(matplotlib.ticker.MultipleLocator(90))
        axs[1, 0].grid(True, which="both", alpha=0.3)
    axs[-1, 0].set_xlabel("frequency [Hz]")
    fig.tight_layout()
    return fig


def unwrap_onto(freqs, phases_deg, grid, curve_deg) -> np.ndarray:
    """Measured phases shifted by whole turns onto an unwrapped curve (the nearest branch)."""
    ref = np.interp(np.log(np.asarray(freqs, float)), np.log(grid), curve_deg)
    ph = np.asarray(phases_deg, float)
    return ph + 360.0 * np.round((ref - ph) / 360.0)


def fig_h1(curves: list[SweepCurve]):
    items = [(c, tid, cv) for c in curves for tid, cv in c.curves]
    if not items:
        return None
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    for c, tid, cv in items:
        color = COLORS.get(c.controller, "k")
        mag = 20 * np.log10(np.maximum(np.abs(cv.h), 1e-300))
        a0.semilogx(cv.freqs, mag, ".", color=color, ms=2, alpha=0.25)
        a0.semilogx(cv.freqs[cv.trusted], mag[cv.trusted], ".", color=color, ms=4,
                    label=f"{NAMES.get(c.controller, c.controller)} H1 ({tid})")
        f = np.logspace(math.log10(max(cv.band[0], 0.05)), math.log10(min(cv.band[1] * 1.5, 24.9)), 200)
        a0.semilogx(f, 20 * np.log10(np.abs(c.analytic(f))), "-", color=color, lw=1)
        if c.points:
            a0.semilogx([p.freq_hz for p in c.points], [p.db for p in c.points], "o", color=color, mfc="none", ms=6)
        a1.semilogx(cv.freqs, cv.coherence, "-", color=color, lw=1)
    a1.axhline(0.9, color="k", lw=0.8, ls="--")
    a0.set_ylabel("|E/R| [dB]")
    a0.set_title("ETF from one chirp trial: H1 (dots), analytic (lines), sine trials (circles)")
    a0.legend(fontsize=8, loc="lower right")
    a0.grid(True, which="both", alpha=0.3)
    lo = min(cv.band[0] for _, _, cv in items)
    hi = max(cv.band[1] for _, _, cv in items)
    a0.set_xlim(lo / 1.5, min(hi * 1.5, 25))
    a1.set_ylabel("coherence")
    a1.set_ylim(0, 1.05)
    a1.set_xlabel("frequency [Hz]")
    a1.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return fig


def _sine_trials(analyses: list[TrialAnalysis], controller: str, baseline: list[SweepCurve]):
    """{freq: (analysis, axis)} of the controller's baseline-loop sine trials with telemetry traces."""
    loops = {json.dumps(c.loop, sort_keys=True) for c in baseline if c.controller == controller}
    out: dict[float, tuple[TrialAnalysis, str]] = {}
    for a in analyses:
        if a.controller != controller or a.traces is None or json.dumps(loop_config(a.config), sort_keys=True) not in loops:
            continue
        for ax, r in a.axes.items():
            if len(r.points) == 1 and (a.waveform or {}).get(ax, {}).get("type") == "sine":
                out.setdefault(r.points[0].freq_hz, (a, ax))
    return out


def _periods(a: TrialAnalysis, f: float, n: float):
    """Slice of the traces: n periods (or what there is) from settling."""
    t = a.traces.t
    t0 = a.settle_s
    t1 = min(t0 + n / f, t[-1])
    sel = (t >= t0) & (t <= t1)
    return sel


def fig_prediction(analyses: list[TrialAnalysis], baseline: list[SweepCurve]):
    trials = _sine_trials(analyses, "dccc", baseline)
    # Good below 1 Hz, partial at 2 Hz, none at 5 Hz (a 0.2 Hz lag of 1.4 deg would not show).
    freqs = [f for f in (0.5, 1.0, 2.0, 5.0) if f in trials] or sorted(trials)[:4]
    if not freqs:
        return None
    n = len(freqs)
    cols = 2 if n > 1 else 1
    rows = math.ceil(n / cols)
    fig, axs = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.4 * rows), squeeze=False)
    for i, f in enumerate(freqs):
        a, ax = trials[f]
        tr = a.traces
        sel = _periods(a, f, 2)
        t = tr.t[sel]
        axp = axs[i // cols, i % cols]
        axp.plot(t, tr[f"target_{ax}"][sel] * 1e3, "k-", lw=1.6, label="R (true target)")
        axp.plot(t, tr[f"r_{ax}"][sel] * 1e3, "-", color="tab:blue", lw=1, label="r (before prediction)")
        axp.plot(t, tr[f"rhat_{ax}"][sel] * 1e3, "--", color="tab:red", lw=1, label="rhat (after)")
        p = a.axes[ax].points[0]
        note = ""
        if p.past is not None and p.pred is not None:
            note = (f"\nr: {np.degrees(np.angle(p.past)):+.1f} deg, rhat: {np.degrees(np.angle(p.pred)):+.1f} deg, "
                    f"|rhat/R| {abs(p.pred):.3f}")
        axp.set_title(f"{f:g} Hz ({ax} axis){note}", fontsize=9)
        axp.set_xlabel("t [s]")
        axp.set_ylabel("angle [mrad]")
        axp.grid(True, alpha=0.3)
        if i == 0:
            axp.legend(fontsize=7, loc="lower left")
    for j in range(n, rows * cols):
        axs[j // cols, j % cols].axis("off")
    fig.suptitle("DCCC: trajectory before and after prediction")
    fig.tight_layout()
    return fig


def fig_residuals(analyses: list[TrialAnalysis], baseline: list[SweepCurve]):
    sp = _sine_trials(analyses, "sp", baseline)
    dc = _sine_trials(analyses, "dccc", baseline)
    common = sorted(set(sp) & set(dc))
    freqs = [f for f in (0.1, 0.2, 0.5, 1.0, 2.0, 5.0) if f in common] or common[:6]
    if not freqs:
        return None
    cols = min(3, len(freqs))
    rows = math.ceil(len(freqs) / cols)
    fig, axs = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.2 * rows), squeeze=False)
    for i, f in enumerate(freqs):
        axp = axs[i // cols, i % cols]
        for kind, trials in (("sp", sp), ("dccc", dc)):
            a, ax = trials[f]
            sel = _periods(a, f, 2)
            axp.plot(a.traces.t[sel], a.traces[f"error_{ax}"][sel] * 1e6, color=COLORS[kind], lw=1,
                     label=f"{NAMES[kind]} (rms {human(a.axes[ax].rms * 1e6)} urad)")
        axp.set_title(f"{f:g} Hz, 1 mrad", fontsize=9)
        axp.set_xlabel("t [s]")
        axp.set_ylabel("R - Y [urad]")
        axp.grid(True, alpha=0.3)
        axp.legend(fontsize=7, loc="upper right")
    for j in range(len(freqs), rows * cols):
        axs[j // cols, j % cols].axis("off")
    fig.suptitle("Residual tracking errors: SP vs DCCC")
    fig.tight_layout()
    return fig


def _manoeuvre(analyses: list[TrialAnalysis]) -> dict[str, TrialAnalysis]:
    """The lowest-seed manoeuvre trial of each controller."""
    out: dict[str, TrialAnalysis] = {}
    for a in sorted(analyses, key=lambda a: ((a.config or {}).get("seed", 0), a.trial_id)):
        if a.traces is None or not a.controller:
            continue
        if any(d.get("type") == "manoeuvre" for d in (a.waveform or {}).values()):
            out.setdefault(a.controller, a)
    return out


def fig_manoeuvre(man: dict[str, TrialAnalysis], errors: bool):
    if not man:
        return None
    kinds = [k for k in ("dual", "sp", "sp_tp", "sp_vff", "dccc", "blend") if k in man]
    ax_name = next((ax for ax, d in (man[kinds[0]].waveform or {}).items() if d.get("type") == "manoeuvre"), "x")
    first = man[kinds[0]]
    if errors:
        fig, axp = plt.subplots(1, 1, figsize=(8, 4.2))
        panels = [axp]
    else:
        fig, panels = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [2, 1]})
        # Zoom on the hardest turn (largest target acceleration), where the mirrors part from the target.
        t, R = first.traces.t, first.traces[f"target_{ax_name}"]
        acc = np.abs(np.gradient(np.gradient(R, t), t))
        tc = float(t[int(np.argmax(acc))])
        for axp in panels:
            axp.plot(t, R * 1e3, "k-", lw=2, label="target")
    for k in kinds:
        a = man[k]
        tr = a.traces
        if errors:
            panels[0].plot(tr.t, tr[f"error_{ax_name}"] * 1e6, color=COLORS[k], lw=1,
                           label=f"{NAMES[k]} (rms {human(a.axes[ax_name].rms * 1e6)}, peak "
                                 f"{human(a.axes[ax_name].peak * 1e6)} urad)")
        else:
            for axp in panels:
                axp.plot(tr.t, tr[f"mirror_{ax_name}"] * 1e3, "--", color=COLORS[k], lw=1.2, label=f"{NAMES[k]} mirror")
    for axp in panels:
        axp.set_xlabel("t [s]")
        axp.set_ylabel("R - Y [urad]" if errors else f"{ax_name} angle [mrad]")
        axp.grid(True, alpha=0.3)
    panels[0].legend(fontsize=8)
    panels[0].set_title("Manoeuvring target: " + ("tracking errors" if errors else "trajectories"))
    if not errors:
        z = panels[1]
        sel = (t >= tc - 0.3) & (t <= tc + 0.3)
        z.set_xlim(tc - 0.3, tc + 0.3)
        lo, hi = float(R[sel].min()) * 1e3, float(R[sel].max()) * 1e3
        pad = 0.15 * (hi - lo) + 1e-3
        z.set_ylim(lo - pad, hi + pad)
        z.set_title(f"zoom at the sharpest turn (t = {tc:.2f} s)", fontsize=9)
    fig.tight_layout()
    return fig


MC_MAIN = ("etf_db", "etf_phase_deg", "rms_urad", "peak_urad")


def _mc_main(cell: Cell) -> list:
    """The spreads worth a histogram: ETF, phase, RMS and peak error of the axes that carry a stimulus."""
    driven = {s.figure[-1] for s in cell.spreads if s.figure.startswith("etf_db_")}
    return [s for s in cell.spreads
            if s.figure[:-2] in MC_MAIN and (not driven or s.figure[-1] in driven)][:4]


def fig_montecarlo(cells: list[Cell]):
    figures = []
    for c in cells:
        figures += [s.figure for s in _mc_main(c) if s.figure not in figures]
    figures = figures[:4]
    params = sorted({k for c in cells for k in c.parameters})[:2]
    if not figures:
        return None
    ncol = len(figures) + len(params)
    fig, axs = plt.subplots(1, ncol, figsize=(3.6 * ncol, 3.4), squeeze=False)
    controllers = {c.controller for c in cells}
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, c in enumerate(cells):
        color = COLORS.get(c.controller, "k") if len(controllers) == len(cells) else palette[i % len(palette)]
        name = f"{c.name} ({c.draws} draws" + (f", {len(c.failed)} failed)" if c.failed else ")")
        for j, f in enumerate(figures):
            s, ax = c.spread(f), axs[0, j]
            if s is None or not s.n:
                continue
            ax.hist(s.values, bins=min(30, max(5, s.n // 5)), color=color, alpha=0.45, label=name)
            ax.axvline(s.median, color=color, lw=1.6)
            for q in (s.p5, s.p95):
                ax.axvline(q, color=color, lw=1, ls="--")
            ax.set_xlabel(s.label)
        main = c.spread(figures[0])
        for j, k in enumerate(params):
            ax, prm = axs[0, len(figures) + j], c.parameters.get(k)
            if main is None or prm is None:
                continue
            by_draw = dict(zip(prm.draws.tolist(), prm.values.tolist()))
            xs = [by_draw.get(d) for d in main.draws.tolist()]
            pts = [(x, y) for x, y in zip(xs, main.values.tolist()) if x is not None]
            ax.plot([x for x, _ in pts], [y for _, y in pts], "o", color=color, ms=3, alpha=0.6)
            ax.set_xlabel(k)
            ax.set_ylabel(main.label)
    for j in range(ncol):
        axs[0, j].grid(True, alpha=0.3)
    axs[0, 0].set_ylabel("draws")
    axs[0, 0].legend(fontsize=7, loc="upper left")
    fig.suptitle(f"Monte-Carlo group {cells[0].group}: distribution over the draws (median, 5-95 %)", fontsize=10)
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------- HTML

_CSS = """
body { font-family: sans-serif; margin: 2em auto; padding: 0 1em; max-width: 1200px; color: #222; }
img { max-width: 100%; height: auto; display: block; }
.wide { max-width: 100%; overflow-x: auto; }
table { border-collapse: collapse; font-size: 12px; }
th, td { border: 1px solid #ccc; padding: 2px 6px; text-align: right; vertical-align: top; }
th { background: #eee; } td.l { text-align: left; } td.warn { max-width: 28em; overflow-wrap: anywhere; }
tr.fail td { background: #fdd; } tr.refused td { color: #777; } td.bad { color: #b00; font-weight: bold; }
pre { background: #f6f6f6; padding: 1em; overflow-x: auto; font-size: 12px; white-space: pre-wrap; }
figure { margin: 1.5em 0; } figcaption { font-size: 13px; color: #444; max-width: 900px; }
.warn { color: #a40; }
"""


def _e(x) -> str:
    return html.escape(str(x))


def _num(x, spec: str = ".2f") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return format(x, spec)


def human(x, digits: int = 3) -> str:
    """A number as people write it: ``digits`` significant digits without an exponent in the usual
    range (2110, 21.1, 0.0211), thousands grouped; exponents only far out (1.2e-07)."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–" if x is None or math.isnan(x) else ("∞" if x > 0 else "-∞")
    if x == 0:
        return "0"
    mag = math.floor(math.log10(abs(x)))
    if mag < -4 or mag >= 9:
        return f"{x:.{digits - 1}e}"
    decimals = max(0, digits - 1 - mag)
    return f"{x:,.{decimals}f}"


def _html(src: Path, analyses: list[TrialAnalysis], index: dict | None, figs, curves: list[SweepCurve],
          cells: list[Cell] = ()) -> str:
    name = (index or {}).get("campaign", {}).get("name") or src.name
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>pts-rig report: {_e(name)}</title>"
             f"<style>{_CSS}</style></head><body>", f"<h1>pts-rig campaign report: {_e(name)}</h1>"]
    if index:
        s = index.get("summary", {})
        desc = index.get("campaign", {}).get("description", "")
        verdict = "all criteria passed" if s.get("passed") else f"FAILED: {', '.join(s.get('failed_trials', []))}"
        parts.append(f"<p>{_e(desc)}</p><p><b>{s.get('trials', len(analyses))} trials</b> ({s.get('ran', 0)} run, "
                     f"{s.get('skipped', 0)} complete from before, {s.get('refused', 0)} refused as expected); "
                     f"<b>{_e(verdict)}</b>.</p>")
    parts.append(f"<p>{len(analyses)} logs analysed from <code>{_e(src)}</code>.</p>")
    parts.append(_damaged_table(analyses))
    for title, caption, path in figs:
        data = base64.b64encode(path.read_bytes()).decode()
        parts.append(f"<figure><h2>{_e(title)}</h2><img src='data:image/png;base64,{data}' alt='{_e(path.name)}'>"
                     f"<figcaption>{_e(caption)}</figcaption></figure>")
    parts.append(_montecarlo_table(cells))
    parts.append(_sweep_table(curves))
    parts.append(_trial_table(analyses, index))
    parts.append(_criteria_table(index))
    parts.append(_provenance(analyses, index))
    parts.append("</body></html>")
    return "\n".join(parts)


def _damaged_table(analyses: list[TrialAnalysis]) -> str:
    """The trials whose logs are damaged: what was lost; they are drawn as far as they read."""
    rows = [f"<tr class='fail'><td class='l'>{_e(a.trial_id)}</td><td class='l warn'>{_e('; '.join(a.warnings))}</td></tr>"
            for a in analyses if a.truncated]
    if not rows:
        return ""
    return (f"<h2>Damaged logs ({len(rows)})</h2><p>What could not be read of each; the figures use what could.</p>"
            "<table><tr><th>trial</th><th>what was lost</th></tr>" + "".join(rows) + "</table>")


def _montecarlo_table(cells: list[Cell]) -> str:
    """Median and 5-95 % of every figure of every Monte-Carlo cell (and the range of what was drawn)."""
    if not cells:
        return ""
    out = ["<h2>Monte-Carlo distributions: median and 5-95 %</h2>"]
    for c in cells:
        note = f"{c.draws} draws" + (f", {len(c.failed)} without results: " + "; ".join(c.failed[:5])
                                     + (" ..." if len(c.failed) > 5 else "") if c.failed else "")
        rows = [f"<tr><td class='l'>{_e(s.label)}</td><td class='l'><code>{_e(s.figure)}</code></td><td>{s.n}</td>"
                f"<td>{_num(s.median, '.4g')}</td><td>{_num(s.p5, '.4g')}</td><td>{_num(s.p95, '.4g')}</td>"
                f"<td>{_num(float(s.values.min()), '.4g')}</td><td>{_num(float(s.values.max()), '.4g')}</td></tr>"
                for s in list(c.parameters.values()) + c.spreads if s.n]
        out.append(f"<h3>{_e(c.name)}</h3><p>{_e(note)}</p><table><tr><th>figure</th><th>column</th><th>n</th>"
                   "<th>median</th><th>5 %</th><th>95 %</th><th>min</th><th>max</th></tr>" + "".join(rows)
                   + "</table>")
    return "\n".join(out)


def _sweep_table(curves: list[SweepCurve]) -> str:
    curves = [c for c in curves if c.points]
    if not curves:
        return ""
    freqs = sorted({p.freq_hz for c in curves for p in c.points})
    head = "".join(f"<th>{_e(c.label)}</th>" for c in curves)
    rows = []
    for f in freqs:
        cells = []
        for c in curves:
            v = [p for p in c.points if math.isclose(p.freq_hz, f)]
            if v:
                an = 20 * math.log10(abs(c.analytic([f])[0]))
                cells.append(f"<td>{v[0].db:.2f} <small>({an:.2f})</small></td>")
            else:
                cells.append("<td>–</td>")
        rows.append(f"<tr><td>{f:g}</td>{''.join(cells)}</tr>")
    return ("<h2>ETF |E/R| [dB]: measured (analytic)</h2><div class='wide'><table><tr><th>f [Hz]</th>" + head
            + "</tr>" + "".join(rows) + "</table></div>")


_STATUS = {"skipped": "complete (earlier run)", "ran": "ran"}


def _trial_table(analyses: list[TrialAnalysis], index: dict | None) -> str:
    by_id = {r["id"]: r for r in (index or {}).get("trials", [])}
    settings = varying_settings(list(by_id.values()))
    head = ("<tr><th>trial</th><th>controller</th><th>settings</th><th>status</th><th>pass</th><th>axis</th>"
            "<th>f [Hz]</th>"
            "<th>ETF [dB]</th><th>phase [deg]</th><th>rms [urad]</th><th>peak [urad]</th><th>pred rms [urad]</th>"
            "<th>frame lat. [ms]</th><th>tick jitter [ms]</th><th>dropped</th><th>faults</th><th>notes</th></tr>")
    rows = []
    seen = set()
    for a in analyses:
        seen.add(a.trial_id)
        r = by_id.get(a.trial_id, {})
        ok = r.get("pass", a.ok)
        cls = "" if ok else " class='fail'"
        first = True
        axes = [ax for ax in a.axes.values() if ax.driven] or list(a.axes.values())[:1]
        for ax in axes:
            for p in ax.points or [None]:
                lead = (f"<td class='l'>{_e(a.trial_id)}</td><td class='l'>{_e(a.controller)}</td>"
                        f"<td class='l'>{_e(settings.get(a.trial_id, ''))}</td>"
                        f"<td class='l'>{_e(_STATUS.get(r.get('status', ''), r.get('status', '')))}</td><td>{'yes' if ok else 'NO'}</td>") if first else \
                    "<td></td>" * 5
                tm = a.timing
                tail = (f"<td>{_num(tm.frame_latency.mean if tm.frame_latency else None, '.2f')}</td>"
                        f"<td>{_num(tm.tick_interval.std if tm.tick_interval else None, '.4f')}</td>"
                        f"<td>{a.dropped_total}</td><td>{a.faults_total}</td>"
                        f"<td class='l warn'>{_e('; '.join(a.warnings))}</td>") if first else "<td></td>" * 5
                rows.append(f"<tr{cls}>{lead}<td>{ax.axis}</td><td>{_num(p.freq_hz if p else None, 'g')}</td>"
                            f"<td>{_num(p.db if p else None)}</td><td>{_num(p.phase_deg if p else None, '.1f')}</td>"
                            f"<td>{human(ax.rms * 1e6)}</td><td>{human(ax.peak * 1e6)}</td>"
                            f"<td>{human(ax.pred_rms * 1e6 if ax.pred_rms is not None else None)}</td>{tail}</tr>")
                first = False
    for tid, r in by_id.items():
        if tid not in seen:   # refused or failed trials have no log
            rows.append(f"<tr class='refused'><td class='l'>{_e(tid)}</td><td class='l'>{_e(r.get('controller'))}</td>"
                        f"<td class='l'>{_e(settings.get(tid, ''))}</td>"
                        f"<td class='l'>{_e(r.get('status'))}</td><td>{'yes' if r.get('pass') else 'NO'}</td>"
                        f"<td colspan='11'></td><td class='l'>{_e(r.get('reason', ''))}</td></tr>")
    return "<h2>Trials</h2><div class='wide'><table>" + head + "".join(rows) + "</table></div>"


def _criteria_table(index: dict | None) -> str:
    """One row per criterion: how many checks, how many failed, the measured range; then only the
    failed checks, one row each (a criterion that holds on every trial is one line, not forty)."""
    if not index:
        return ""
    by_crit: dict[int, list[tuple[str, dict]]] = {}
    for r in index.get("trials", []):
        for c in r.get("checks", []):
            by_crit.setdefault(c["criterion"], []).append((r["id"], c))
    if not by_crit:
        return ""
    rows, failed = [], []
    for k in sorted(by_crit):
        checks = by_crit[k]
        values = [c["value"] for _, c in checks if isinstance(c.get("value"), (int, float))]
        bad = [(tid, c) for tid, c in checks if not c["ok"]]
        span = "–" if not values else (human(min(values)) if min(values) == max(values)
                                       else f"{human(min(values))} … {human(max(values))}")
        trials = len({tid for tid, _ in checks})
        rows.append(f"<tr{' class=fail' if bad else ''}><td class='l'>{_e(checks[0][1]['what'])}</td>"
                    f"<td>{trials}</td><td>{len(checks)}</td><td{' class=bad' if bad else ''}>{len(bad)}</td>"
                    f"<td>{span}</td></tr>")
        failed += [(tid, c) for tid, c in bad]
    out = ("<h2>Criteria</h2><div class='wide'><table><tr><th>criterion</th><th>trials</th><th>checks</th>"
           "<th>failed</th><th>measured (min … max)</th></tr>" + "".join(rows) + "</table></div>")
    if failed:
        out += ("<h3>Failed checks</h3><div class='wide'><table><tr><th>trial</th><th>criterion</th><th>where</th>"
                "<th>measured</th></tr>"
                + "".join(f"<tr class='fail'><td class='l'>{_e(tid)}</td><td class='l'>{_e(c['what'])}</td>"
                          f"<td class='l'>{_e(c['where'])}</td><td>{human(c.get('value'), 4)}</td></tr>"
                          for tid, c in failed)
                + "</table></div>")
    else:
        out += "<p>Every check passed.</p>"
    return out


def varying_settings(rows: list[dict]) -> dict[str, str]:
    """{trial id: the settings that differ between the trials, as 'key=value, ...'} from index rows."""
    params = [r.get("params", {}) for r in rows]
    keys = sorted({k for p in params for k in p})
    varying = [k for k in keys if len({json.dumps(p.get(k), sort_keys=True) for p in params}) > 1
               and not k.startswith("waveform") and k != "controller.kind" and k != "seed"]
    return {r["id"]: ", ".join(f"{k.rsplit('.', 1)[-1]}={_setting_value(r['params'][k])}"
                               for k in varying if k in r.get("params", {})) for r in rows}


def _setting_value(v) -> str:
    return human(v, 4) if isinstance(v, float) else str(v)


def _provenance(analyses: list[TrialAnalysis], index: dict | None) -> str:
    prov: dict[str, set[str]] = {}
    seeds = set()
    for a in analyses:
        for k, v in a.metadata.get("provenance", {}).items():
            prov.setdefault(k, set()).add(v)
        if a.config and "seed" in a.config:
            seeds.add(a.config["seed"])
    rows = "".join(f"<tr><td class='l'>{_e(k)}</td><td class='l'>{_e(', '.join(sorted(v)))}</td></tr>"
                   for k, v in sorted(prov.items()))
    rows += f"<tr><td class='l'>seeds</td><td class='l'>{_e(', '.join(sorted(map(str, seeds))))}</td></tr>"
    out = "<h2>Provenance</h2><div class='wide'><table>" + rows + "</table></div>"
    if index:
        c = index.get("campaign", {})
        out += (f"<h2>Campaign file</h2><p><code>{_e(c.get('source', ''))}</code> (sha256 {_e(c.get('sha256', ''))})"
                f"</p><pre>{_e(c.get('text', ''))}</pre>")
    configs = {json.dumps(a.config, sort_keys=True) for a in analyses if a.config}
    if configs:
        example = json.loads(sorted(configs)[0])
        out += ("<h2>Trial config (first trial; every log stores its own in its metadata)</h2><pre>"
                + _e(json.dumps(example, indent=1, sort_keys=True)) + "</pre>")
    return out
