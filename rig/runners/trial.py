"""A virtual trial in one process: the whole loop on the deterministic scheduler, logged to MCAP.

target -> bench (target mirror, tracking mirror, CCD) -> camera (centroid) -> controller ->
servo (velocity loop) -> bench. Every message delivered between nodes is logged (link topics,
the CAN-level stand-ins, are logged through the blocks their consumers publish), with the
trial's config, seed, package version and git revision as MCAP metadata.

:func:`prepare` validates everything (config, waveform, gains, loop stability) before any file
is written; :func:`run_trial` runs a prepared trial.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Callable

import numpy as np

from rig.control.models import design_velocity_loop
from rig.control.sampled import analytic_loop
from rig.core import messages as m
from rig.core.config import ConfigError, TrialConfig, as_dict, resolve_gains
from rig.core.topics import ALL, BY_NAME, EVENTS, TRUTH
from rig.logs.mcap import McapRecorder
from rig.nodes.bench import Bench
from rig.nodes.camera import Camera
from rig.nodes.controllers import make_controller
from rig.nodes.servo import Servo
from rig.nodes.target import Target
from rig.runners.scheduler import Scheduler
from rig.signals.metrics import Signals, TrialMetrics, concat_blocks, trial_metrics
from rig.signals.waveforms import WaveformError, make_waveform


@dataclass(frozen=True)
class PreparedTrial:
    cfg: TrialConfig
    waveform: object
    warnings: tuple[str, ...]
    spectral_radius: float
    velocity_loop: str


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

    @property
    def realtime_factor(self) -> float:
        return self.cfg.duration_s / self.wall_s if self.wall_s > 0 else float("inf")


def package_version() -> str:
    try:
        return importlib_metadata.version("pts-rig")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def git_revision() -> str:
    root = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def prepare(cfg: TrialConfig) -> PreparedTrial:
    """Validate waveform, gains and stability; raise ConfigError with a one-line reason."""
    try:
        waveform = make_waveform(cfg.waveform.name, **dict(cfg.waveform.params))
    except WaveformError as exc:
        raise ConfigError(f"waveform: {exc}") from None
    gains = resolve_gains(cfg.controller, cfg.bench)
    vl = design_velocity_loop(cfg.servo.rate_hz, cfg.servo.crossover_hz)
    if not vl.stable:
        raise ConfigError(f"velocity loop unstable at {cfg.servo.rate_hz:g} Hz: {vl.summary()}")
    loop = analytic_loop(cfg)   # the blend: every weighting it may settle at
    if not loop.stable:
        raise ConfigError(f"unstable gains: {cfg.controller.kind} with C_p={gains.cp:g}"
                          + (f", T={gains.ff_T_s:g} s" if gains.ff_T_s else "")
                          + f" at {cfg.controller.rate_hz:g} Hz has a closed-loop pole at |z|="
                          f"{loop.spectral_radius:.4f} >= 1 (tau={cfg.bench.frame_delay_s:g} s, "
                          f"tau_m={cfg.controller.tau_m_s:g} s)")
    return PreparedTrial(cfg, waveform, gains.warnings, loop.spectral_radius, vl.summary())


def build_nodes(cfg: TrialConfig, waveform) -> list:
    seeds = np.random.SeedSequence(cfg.seed).spawn(2)
    bench = Bench(cfg.bench, cfg.log, np.random.default_rng(seeds[0]))
    # The target runs first so that the block it publishes at t is in the driver's buffer at t.
    nodes = [Target(waveform, cfg.bench.physics_rate_hz, cfg.log.block_s), bench]
    if cfg.bench.camera.backend == "synthetic":
        nodes.append(Camera(cfg.bench.camera, cfg.log, period_ns=0))
    nodes.append(make_controller(cfg))
    nodes.append(Servo(cfg.servo, cfg.bench.frame_rate_hz, cfg.log))
    return nodes


def trial_metadata(prep: PreparedTrial) -> dict[str, dict[str, str]]:
    cfg = prep.cfg
    gains = resolve_gains(cfg.controller, cfg.bench)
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
        "provenance": {
            "package": "pts-rig",
            "version": package_version(),
            "git_revision": git_revision(),
            "python": sys.version.split()[0],
            "numpy": np.__version__,
        },
        "design": {
            "cp": f"{gains.cp:.12g}",
            "ff_T_s": "" if gains.ff_T_s is None else f"{gains.ff_T_s:.12g}",
            "auto_tuned": str(gains.auto),
            "warnings": json.dumps(list(prep.warnings)),
            "velocity_loop": prep.velocity_loop,
            "loop_spectral_radius": f"{prep.spectral_radius:.6f}",
        },
    }


def run_trial(prep: PreparedTrial, out: str | Path | None = None,
              progress: Callable[[float, float], None] | None = None,
              keep_payloads: bool = False, profile: bool = False) -> TrialResult:
    """Run a prepared trial; log to ``out`` if given. Always finishes the MCAP.

    ``profile`` records where the time goes (per node, encoding, logging) in ``result.timing``.
    """
    cfg = prep.cfg
    nodes = build_nodes(cfg, prep.waveform)
    sched = Scheduler(round(1e9 / cfg.bench.physics_rate_hz))
    for node in nodes:
        sched.add(node)
    if profile:
        sched.profile()
    encode_s = 0.0
    truth_blocks: list = []
    payloads: list[tuple[str, int, bytes]] | None = [] if keep_payloads else None
    recorder = McapRecorder(out, cfg.log.compression) if out is not None else None
    count = 0

    def tap(t_ns: int, topic: str, msg) -> None:
        nonlocal count, encode_s
        count += 1
        if topic == TRUTH.name:
            truth_blocks.append(msg)
        if recorder is not None or payloads is not None:
            if profile:
                t0 = time.perf_counter()
                data = msg.SerializeToString()
                encode_s += time.perf_counter() - t0
            else:
                data = msg.SerializeToString()
            if recorder is not None:
                recorder.put(topic, msg, t_ns, data)
            if payloads is not None:
                payloads.append((topic, t_ns, data))

    # Link topics (CAN-level stand-ins) are not tapped: they are logged through their consumers' blocks.
    sched.tap(tap, BY_NAME)
    end_ns = round(cfg.duration_s * 1e9)
    t_wall = time.perf_counter()
    try:
        if recorder is not None:
            for topic in ALL:
                recorder.declare(topic.name, topic.cls)
            for name, data in trial_metadata(prep).items():
                recorder.metadata(name, data)
        _event(sched, tap, 0, m.EventKind.TRIAL_START, "trial start", prep)
        every = max(1, round(cfg.bench.physics_rate_hz))  # once per simulated second
        sched.run_until(end_ns, (lambda t: progress(t * 1e-9, cfg.duration_s)) if progress else None, every)
        sched.finish()
        _event(sched, tap, sched.t_ns, m.EventKind.TRIAL_STOP, "trial stop", prep)
    finally:
        t_close = time.perf_counter()
        if recorder is not None:
            recorder.close()
        close_s = time.perf_counter() - t_close
    wall = time.perf_counter() - t_wall
    timing = {}
    if profile:
        timing = {f"step:{k}": v for k, v in (sched.step_seconds or {}).items()}
        timing["encode"] = encode_s
        timing["log_wait_at_close"] = close_s
        if recorder is not None:
            timing["log_writer_thread"] = recorder.busy_s
    truth = concat_blocks(truth_blocks)
    freqs = prep.waveform.frequencies()
    metrics = trial_metrics(truth, freqs[0] if len(freqs) == 1 else None, cfg.settle_s)
    faults: dict[str, int] = {}
    for node in nodes:
        fc = getattr(node, "faults", None)
        if fc is not None:
            for code, n in fc.counts.items():
                faults[f"{node.name}.{code}"] = n
    return TrialResult(cfg, metrics, Path(out) if out else None, count, wall, prep.warnings, faults, truth, payloads,
                       timing)


_event_seq = {"n": 0}


def _event(sched: Scheduler, tap, t_ns: int, kind: m.EventKind, text: str, prep: PreparedTrial) -> None:
    msg = m.TrialEvent(header=m.header(t_ns, 0 if kind == m.EventKind.TRIAL_START else 1, "trial"),
                       kind=int(kind), text=text,
                       json=json.dumps({"controller": prep.cfg.controller.kind, "seed": prep.cfg.seed}))
    tap(t_ns, EVENTS.name, msg)
