"""Re-simulation of a logged trial (``rig resim``).

Closed loop (:func:`closed_loop`): the recorded trial's config (MCAP metadata ``config_json``)
with the controller replaced and any ``--set`` overrides, rerun on the virtual bench with the
same waveform and seed into a new MCAP. The virtual rig is deterministic, so the same controller
and seed reproduce the original trial bit for bit; another controller answers "what would DCCC
have done on this trial?".

Open loop (:func:`open_loop`): the estimator alone. The recorded boresight errors
(``camera/boresight``) and the recorded model outputs (telemetry ``ymd`` = y_m(t - tau_m)) are
fed to a fresh :class:`rig.kalman.TrajectoryPredictor` exactly as the controller feeds its own:
each error at the first control tick at or after its delivery, as r = e + ymd, stamped at that
tick minus tau_m; the prediction is taken at every tick. With ``--set controller.kalman.*``
overrides this tries other noise values on recorded data; with none it reproduces the recorded
``rhat`` (a check of the log and of the estimator).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rig.analysis.analyze import TrialAnalysis, analyze_path
from rig.core import messages as m
from rig.core.config import ConfigError, TrialConfig, load_config, merge, parse_set
from rig.core.topics import BORESIGHT, TELEMETRY, TRUTH
from rig.logs.mcap import read_messages
from rig.signals.metrics import concat_blocks


def recorded_config(path: str | Path, overrides: list[str] | None = None, controller: str | None = None) -> TrialConfig:
    """The trial config stored in a log, with a controller and ``KEY=VALUE`` overrides applied."""
    log = read_messages(path, topics=set())
    text = log.metadata.get("trial", {}).get("config_json")
    if not text:
        raise ConfigError(f"{path}: no trial config in the log's metadata"
                          + (" (damaged log)" if log.truncated else ""))
    try:
        data = json.loads(text)
    except ValueError:
        data = None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the trial config in the log's metadata is damaged (not a JSON object)")
    over = parse_set(overrides or [])
    if controller:
        over = merge(over, {"controller": {"kind": controller}})
    # (config's layering: a waveform parameter set keeps the others; another waveform named starts
    # from its own parameters)
    return load_config(cli=merge(data, over), environ={})


@dataclass
class ClosedLoopReport:
    source: Path
    out: Path
    cfg: TrialConfig
    original: TrialAnalysis
    new: TrialAnalysis
    wall_s: float
    warnings: tuple[str, ...] = ()
    verdict: object = None               # the new run's (rig.runners.verdict.Verdict)


def closed_loop(path: str | Path, out: str | Path, controller: str | None = None,
                overrides: list[str] | None = None) -> ClosedLoopReport:
    from rig.runners.trial import prepare, run_trial

    cfg = recorded_config(path, overrides, controller)
    prep = prepare(cfg)
    res = run_trial(prep, out)
    original = analyze_path(path)          # (a damaged log's figures are from what it holds: said so)
    return ClosedLoopReport(Path(path), Path(out), cfg, original, analyze_path(out), res.wall_s,
                            tuple(prep.warnings) + tuple(f"the original log: {w}" for w in original.warnings),
                            res.verdict)


def format_closed_loop(rep: ClosedLoopReport) -> str:
    lines = [f"resim: {rep.original.controller} -> {rep.cfg.controller.kind}, seed {rep.cfg.seed}, "
             f"{rep.cfg.duration_s:g} s simulated in {rep.wall_s:.2f} s -> {rep.out}"]
    for w in rep.warnings:
        lines.append(f"  warning: {w}")
    lines.append("  axis  f [Hz]   ETF [dB] orig -> new    rms [urad] orig -> new")
    for ax in ("x", "y"):
        a, b = rep.original.axes.get(ax), rep.new.axes.get(ax)
        if a is None or b is None or not (a.driven or b.driven):
            continue
        pts = list(zip(a.points, b.points)) or [(None, None)]
        for i, (pa, pb) in enumerate(pts):
            f = ("     -" if not pa else f"{pa.freq_hz:6g}" if pa.freq_hz == pb.freq_hz
                 else f"{pa.freq_hz:g}->{pb.freq_hz:g}")     # (the stimulus changed: both said)
            etf = f"{pa.db:8.2f} -> {pb.db:8.2f}" if pa and pb else f"{'-':>8}    {'-':>8}"
            rms = f"{a.rms * 1e6:10.3f} -> {b.rms * 1e6:10.3f}" if i == 0 else ""
            lines.append(f"  {ax if i == 0 else ' ':4}  {f}  {etf}   {rms}")
    if rep.verdict is not None:
        lines.append(rep.verdict.line())     # the new run's, as `rig trial` ends
    return "\n".join(lines)


@dataclass
class OpenLoopAxis:
    axis: str
    n: int                               # ticks compared (after settling)
    fresh_vs_recorded: float             # rms of (fresh prediction - recorded rhat), rad
    fresh_vs_truth: float                # rms of (fresh prediction - true target), rad
    recorded_vs_truth: float             # rms of (recorded rhat - true target), rad
    past_vs_truth: float                 # rms of (recorded r - true target), rad: no prediction at all
    max_abs_diff: float                  # max |fresh - recorded rhat|, rad


@dataclass
class OpenLoopReport:
    source: Path
    cfg: TrialConfig
    recorded_kind: str
    frames: int
    axes: dict[str, OpenLoopAxis] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def open_loop(path: str | Path, overrides: list[str] | None = None) -> OpenLoopReport:
    """Replay the recorded errors and model outputs through a fresh predictor; compare its output."""
    from rig.control.kalman import TrajectoryPredictor

    cfg = recorded_config(path, overrides)
    log = read_messages(path, topics={BORESIGHT.name, TELEMETRY.name, TRUTH.name})
    rep = OpenLoopReport(Path(path), cfg, log.metadata.get("trial", {}).get("controller", "?"), 0)
    if log.warning:
        rep.warnings.append(log.warning)
    tel = concat_blocks(log.messages.get(TELEMETRY.name, []))
    truth = concat_blocks(log.messages.get(TRUTH.name, []))
    if tel.t.size < 2 or truth.t.size < 2:
        raise ConfigError(f"{path}: the log has no controller telemetry or bench truth to replay against")
    blocks = _contiguous_blocks(log.messages[TELEMETRY.name])
    if len(blocks) < len(log.messages[TELEMETRY.name]):
        rep.warnings.append(f"controller/telemetry has a gap after {len(blocks)} blocks: replaying the part before it")
        tel = concat_blocks(blocks)
    t0_ns, dt_ns = blocks[0].t0_ns, blocks[0].dt_ns
    ticks_ns = t0_ns + np.arange(tel.t.size, dtype=np.int64) * dt_ns
    tau_m_ns = round(cfg.controller.tau_m_s * 1e9)
    every_tick = cfg.controller.kalman.propagate == "tick"
    # Each error reaches the controller at the first tick at or after its delivery (the log time).
    frames = sorted(zip(log.log_times.get(BORESIGHT.name, []), log.messages.get(BORESIGHT.name, [])),
                    key=lambda x: x[0])
    at_tick = np.searchsorted(ticks_ns, np.array([d for d, _ in frames], np.int64), side="left")
    preds = {ax: np.full(ticks_ns.size, np.nan) for ax in ("x", "y")}
    kfs = {ax: TrajectoryPredictor(cfg.controller.kalman, 1.0 / cfg.bench.frame_rate_hz) for ax in ("x", "y")}
    j = 0
    used = 0
    for i, t_ns in enumerate(ticks_ns):
        while j < len(frames) and at_tick[j] == i:
            msg = frames[j][1]
            j += 1
            if msg.status != m.SpotStatus.OK or not m.all_finite(msg.ex, msg.ey):
                continue
            used += 1
            for ax, e in (("x", msg.ex), ("y", msg.ey)):
                kfs[ax].update(e + tel[f"ymd_{ax}"][i], int(t_ns) - tau_m_ns)
        for ax, kf in kfs.items():
            if kf.initialised:
                t_pred = int(t_ns) if every_tick else kf.t_meas_ns + tau_m_ns
                preds[ax][i] = kf.position_at(t_pred)
    rep.frames = used
    settle = cfg.settle_s or 0.0
    for ax in ("x", "y"):
        R = np.interp(tel.t, truth.t, truth[f"target_{ax}"])
        sel = (tel.t >= settle) & np.isfinite(preds[ax])
        if not np.any(sel):
            continue
        p, rec, past, r = preds[ax][sel], tel[f"rhat_{ax}"][sel], tel[f"r_{ax}"][sel], R[sel]
        rms = lambda x: float(np.sqrt(np.mean(x * x)))  # noqa: E731
        rep.axes[ax] = OpenLoopAxis(ax, int(sel.sum()), rms(p - rec), rms(p - r), rms(rec - r), rms(past - r),
                                    float(np.max(np.abs(p - rec))))
    return rep


def _contiguous_blocks(blocks: list) -> list:
    """The blocks from the first one up to the first gap (a damaged log's lost chunk), in order."""
    blocks = sorted(blocks, key=lambda b: b.t0_ns)
    out = blocks[:1]
    for b in blocks[1:]:
        prev = out[-1]
        if b.t0_ns != prev.t0_ns + len(prev.r_x) * prev.dt_ns:
            break
        out.append(b)
    return out


def format_open_loop(rep: OpenLoopReport) -> str:
    k = rep.cfg.controller.kalman
    lines = [f"open-loop replay of {rep.source} (recorded controller {rep.recorded_kind}): {rep.frames} frames into a "
             f"fresh predictor (I/J = {k.ratio:.3g}, propagate {k.propagate})"]
    for w in rep.warnings:
        lines.append(f"  warning: {w}")
    lines.append("  axis  ticks   rms [urad]: fresh-recorded  fresh-truth  recorded-truth  r-truth   max|fresh-recorded|")
    for ax, a in rep.axes.items():
        lines.append(f"  {ax:4}  {a.n:6d}   {a.fresh_vs_recorded * 1e6:14.6f}  {a.fresh_vs_truth * 1e6:11.4f}  "
                     f"{a.recorded_vs_truth * 1e6:14.4f}  {a.past_vs_truth * 1e6:7.4f}   {a.max_abs_diff * 1e6:.3g}")
    if rep.recorded_kind not in ("sp_tp", "dccc"):
        lines.append(f"  note: {rep.recorded_kind} does not predict; its recorded rhat is r itself")
    return "\n".join(lines)


def bit_identical(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()

