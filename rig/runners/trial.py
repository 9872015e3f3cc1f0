"""A virtual trial in one process: the whole loop on the deterministic scheduler, logged to MCAP.

target -> bench (target mirror, tracking mirror, CCD) -> camera (centroid) -> controller ->
servo (velocity loop) -> bench. Every message delivered between nodes is logged (link topics,
the CAN-level stand-ins, are logged through the blocks their consumers publish), with the
trial's config, seed, package version and git revision as MCAP metadata.

:func:`prepare` validates everything (config, waveform, gains, loop stability) before any file
is written; :func:`run_trial` runs a prepared trial, with the config's faults injected
(rig.nodes.inject), and ends it with a verdict (rig.runners.verdict): it stops early when the
judge aborts it, or when a node raises, and the TRIAL_STOP event says why.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from rig.analysis.effects import fault_effects
from rig.control.sampled import analytic_loop
from rig.core import messages as m
from rig.core.config import ConfigError, TrialConfig, as_dict
from rig.core.faultplan import FaultSchedule, misplaced
from rig.core.provenance import software
from rig.core.topics import ALL, BY_NAME, EVENTS, FAULTS, MOTOR, PLOT, TRUTH
from rig.logs.durable import RecordingError, discard_unrecorded
from rig.logs.plot import PlotDeriver
from rig.logs.writer import open_recorder
from rig.nodes.design import RigDesign, design
from rig.nodes.graph import FUSED_LOOP, in_process_nodes
from rig.nodes.inject import FaultAnnouncer, inject
from rig.nodes.loop_span import lifted
from rig.runners.scheduler import NodeError, Scheduler
from rig.runners.verdict import TrialJudge, Verdict
from rig.signals.metrics import Signals, TrialMetrics, concat_blocks, trial_metrics

SLICE_S = 0.02           # the judge is asked whether to go on this often (simulated time)


@dataclass(frozen=True)
class PreparedTrial:
    """A trial that may run: its design (waveform, gains, C_v) and the sampled loop's stability."""

    design: RigDesign
    spectral_radius: float

    @property
    def cfg(self) -> TrialConfig:
        return self.design.cfg

    @property
    def waveform(self):
        return self.design.waveform

    @property
    def warnings(self) -> tuple[str, ...]:
        return self.design.gains.warnings


@dataclass
class TrialResult:
    cfg: TrialConfig
    metrics: TrialMetrics
    out: Path | None
    messages: int
    wall_s: float
    warnings: tuple[str, ...]
    faults: dict[str, int] = field(default_factory=dict)
    truth: Signals | None = None
    payloads: list[tuple[str, int, bytes]] | None = None
    timing: dict[str, float] = field(default_factory=dict)
    verdict: Verdict | None = None

    @property
    def realtime_factor(self) -> float:
        return self.cfg.duration_s / self.wall_s if self.wall_s > 0 else float("inf")


def prepare(cfg: TrialConfig) -> PreparedTrial:
    """Validate waveform, gains and stability; raise ConfigError with a one-line reason."""
    d = design(cfg)
    gains = d.gains
    loop = analytic_loop(cfg, gains)   # the blend: every weighting it may settle at
    if not loop.stable:
        raise ConfigError(f"unstable gains: {cfg.controller.kind} with C_p={gains.cp:g}"
                          + (f", T={gains.ff_T_s:g} s" if gains.ff_T_s else "")
                          + f" at {cfg.controller.rate_hz:g} Hz has a closed-loop pole at |z|="
                          f"{loop.spectral_radius:.4f} >= 1 (tau={cfg.bench.frame_delay_s:g} s, "
                          f"tau_m={cfg.controller.tau_m_s:g} s)")
    return PreparedTrial(d, loop.spectral_radius)


def trial_metadata(prep: PreparedTrial) -> dict[str, dict[str, str]]:
    cfg = prep.cfg
    gains = prep.design.gains
    return {
        "trial": {
            "config_json": json.dumps(as_dict(cfg), sort_keys=True, default=str),
            "seed": str(cfg.seed),
            "controller": cfg.controller.kind,
            "waveform_json": json.dumps(prep.waveform.describe(), sort_keys=True, default=str),
            "stimulus_hz": json.dumps(list(prep.waveform.frequencies())),
            "duration_s": str(cfg.duration_s),
            "settle_s": str(cfg.settle_s),
            "mode": "in-process",
        },
        "provenance": software(),
        "design": {
            "cp": f"{gains.cp:.12g}",
            "ff_T_s": "" if gains.ff_T_s is None else f"{gains.ff_T_s:.12g}",
            "auto_tuned": str(gains.auto),
            "warnings": json.dumps(list(prep.warnings)),
            "velocity_loop": prep.design.velocity_loop.summary(),
            "loop_spectral_radius": f"{prep.spectral_radius:.6f}",
        },
    }


def run_trial(prep: PreparedTrial, out: str | Path | None = None,
              progress: Callable[[float, float], None] | None = None,
              keep_payloads: bool = False, profile: bool = False, live=None, fuse: bool = True,
              spans: bool = True, writer: str = "thread") -> TrialResult:
    """Run a prepared trial; log to ``out`` if given. Always finishes the MCAP.

    The MCAP's log times start at the trial's real start time (the simulated time plus that
    offset; header stamps stay simulated), and the blocks are also logged as per-sample plot
    channels (``log.plot_rate_hz``). ``live`` (a :class:`rig.logs.live.LiveView`) gets every
    message too, and paces the simulation (``live.pace(t_ns)``, every 10 ms simulated).
    ``profile`` records where the time goes (per node, encoding, logging) in ``result.timing``.
    ``fuse=False`` steps the bench and the servo one by one (the same messages, slower: to compare);
    ``spans=False`` keeps them fused but never as lifted spans (rig.nodes.loop_span: the same
    messages to the last bits, slower).
    ``writer``: the MCAP writer, ``thread`` (in this process) or ``process`` (its own, off this
    process's GIL: rig.logs.writer; the same log).
    """
    cfg = prep.cfg
    why = misplaced(cfg.faults, distributed=False)
    if why:   # never silently ignored: an in-process trial has no processes to kill
        raise ConfigError(f"{why} (rig trial --distributed)")
    schedule = FaultSchedule(cfg.faults, cfg.seed)
    nodes = inject(in_process_nodes(prep.design), schedule)
    base_ns = round(1e9 / cfg.bench.physics_rate_hz)
    sched = Scheduler(base_ns)
    if schedule:
        sched.add(FaultAnnouncer(schedule, base_ns))   # first: a fault's event precedes its effects
    for node in nodes:
        sched.add(node)
    if fuse:
        sched.fuse(*FUSED_LOOP, span=lifted if spans else None)
    if profile:
        sched.profile()
    encode_s = 0.0
    truth_blocks: list = []
    motor_blocks: list = []
    fault_msgs: list = []
    judge = TrialJudge()
    payloads: list[tuple[str, int, bytes]] | None = [] if keep_payloads else None
    start_ns = time.time_ns()
    try:
        recorder = open_recorder(writer, out, cfg.log.compression, start_ns) if out is not None else None
    except RecordingError as exc:       # (the header did not fit: a full disk)
        discard_unrecorded(exc)
        raise
    # The plot channels of the blocks (rig.logs.plot): derived by the log's writer (its own process
    # with writer="process": the trial's time less ~10 %), or here for a live view, which shows them.
    plots = PlotDeriver(cfg.log.plot_rate_hz) if live is not None else None
    if live is not None:
        live.declare(ALL + PLOT)
        live.start(start_ns)
    count = 0

    def tap(t_ns: int, topic: str, msg) -> None:
        nonlocal count, encode_s
        count += 1
        judge.see(t_ns, topic, msg)
        if topic == TRUTH.name:
            truth_blocks.append(msg)
        elif topic == MOTOR.name:
            motor_blocks.append(msg)
        elif topic == FAULTS.name:
            fault_msgs.append(msg)
        if recorder is not None or payloads is not None or live is not None:
            if profile:
                t0 = time.perf_counter()
                data = msg.SerializeToString()
                encode_s += time.perf_counter() - t0
            else:
                data = msg.SerializeToString()
            if recorder is not None:
                recorder.put(topic, msg, t_ns, data)
            if live is not None:
                live.put(topic, msg, t_ns, data)
            if payloads is not None:
                payloads.append((topic, t_ns, data))
            if plots is not None:
                for plot_topic, plot_ns, plot_data in plots.derive(topic, msg):
                    if recorder is not None:
                        recorder.put_bytes(plot_topic, m.PlotSample, plot_data, plot_ns, plot_ns)
                    if live is not None:
                        live.put_bytes(plot_topic, m.PlotSample, plot_data, plot_ns)

    # Link topics (CAN-level stand-ins) are not tapped: they are logged through their consumers' blocks.
    sched.tap(tap, BY_NAME)
    end_ns = round(cfg.duration_s * 1e9)
    t_wall = time.perf_counter()
    try:
        if recorder is not None:
            if plots is None:
                recorder.derive_plots(cfg.log.plot_rate_hz)
            for topic in ALL + PLOT:
                recorder.declare(topic.name, topic.cls)
            for name, data in trial_metadata(prep).items():
                recorder.metadata(name, data)
        _event(sched, tap, 0, m.EventKind.TRIAL_START, "trial start", prep)
        every = max(1, round(cfg.bench.physics_rate_hz))  # once per simulated second
        tick = progress and (lambda t: progress(t * 1e-9, cfg.duration_s))
        if live is not None:
            every = max(1, every // 100)       # every 10 ms simulated: the live view paces the run
            tick = _paced(live, tick, every * sched.base_period_ns)
        slice_ns = max(1, round(SLICE_S * 1e9 / base_ns)) * base_ns
        try:
            while sched.t_ns < end_ns and judge.abort is None:
                sched.run_until(min(end_ns, sched.t_ns + slice_ns), tick, every)
        except NodeError as exc:
            judge.node_failed(exc.t_ns, exc.node, exc.exc)
        try:
            sched.finish()          # also after an abort: blocks flushed, motors commanded safe
        except NodeError as exc:
            judge.node_failed(exc.t_ns, exc.node, exc.exc)
        truth = concat_blocks(truth_blocks)
        effects = fault_effects(truth, concat_blocks(motor_blocks), judge.events, fault_msgs, cfg.settle_s,
                                sched.t_ns * 1e-9)
        verdict = judge.verdict(effects)
        _event(sched, tap, sched.t_ns, m.EventKind.TRIAL_STOP, "trial stop" if not verdict.aborted else
               "trial aborted", prep, verdict.to_dict())
    finally:
        t_close = time.perf_counter()
        if live is not None:
            live.finish(sched.t_ns)
        if recorder is not None:
            try:
                recorder.close()
            finally:
                # A log the file system refused from its start holds nothing: it must not block a
                # retry (one with recorded messages is always kept).
                if isinstance(recorder.error, RecordingError):
                    discard_unrecorded(recorder.error)
        close_s = time.perf_counter() - t_close
    wall = time.perf_counter() - t_wall
    timing = {}
    if profile:
        timing = {f"step:{k}": v for k, v in (sched.step_seconds or {}).items()}
        timing["encode"] = encode_s
        timing["log_wait_at_close"] = close_s
        if recorder is not None:
            timing["log_writer"] = recorder.busy_s
    freqs = prep.waveform.frequencies()
    metrics = trial_metrics(truth, freqs[0] if len(freqs) == 1 else None, cfg.settle_s)
    faults: dict[str, int] = {}
    for node in nodes:
        fc = getattr(node, "faults", None)
        if fc is not None:
            for code, n in fc.counts.items():
                faults[f"{node.name}.{code}"] = n
    return TrialResult(cfg, metrics, Path(out) if out else None, count, wall, prep.warnings, faults, truth, payloads,
                       timing, verdict)


def _paced(live, progress: Callable[[int], None] | None, every_ns: int) -> Callable[[int], None]:
    """The scheduler's callback with a live view: pace the run, and show progress once a second."""
    def tick(t_ns: int) -> None:
        live.pace(t_ns)
        if progress is not None and t_ns % 1_000_000_000 < every_ns:
            progress(t_ns)
    return tick


def _event(sched: Scheduler, tap, t_ns: int, kind: m.EventKind, text: str, prep: PreparedTrial,
           extra: dict | None = None) -> None:
    msg = m.TrialEvent(header=m.header(t_ns, 0 if kind == m.EventKind.TRIAL_START else 1, "trial"),
                       kind=int(kind), text=text,
                       json=json.dumps({"controller": prep.cfg.controller.kind, "seed": prep.cfg.seed, **(extra or {})}))
    tap(t_ns, EVENTS.name, msg)
