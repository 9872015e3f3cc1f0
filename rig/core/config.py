"""Trial configuration: defaults < TOML file < environment < command line, validated once.

Every section is a frozen dataclass. :func:`load_config` merges the layers as plain
dicts, then builds and validates the dataclasses; any mistake raises :class:`ConfigError`
with a one-line message naming the key (the CLI prints it and exits with status 2).

Environment variables are ``RIG_<SECTION>_<KEY>`` (e.g. ``RIG_CONTROLLER_KIND=sp``,
``RIG_BENCH_FRAME_DELAY_S=0.03``); values are parsed as TOML scalars when they can be.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import math
import os
import re
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from rig.core.faultplan import FaultPlanError, FaultSpec, parse_faults

PAPER_CONTROLLERS = ("dual", "sp", "sp_tp", "sp_vff", "dccc")
# Beyond the paper (docs/beyond.md): "blend" feeds DCCC's prediction into SP with weights fitted
# online to where they help.
CONTROLLERS = PAPER_CONTROLLERS + ("blend",)
CONTROLLER_ALIASES = {"dual-loop": "dual", "dual_loop": "dual", "sp+tp": "sp_tp", "sp-tp": "sp_tp",
                      "sp+vff": "sp_vff", "sp-vff": "sp_vff"}
DELAY_ID_SOURCES = ("off", "stamp")


class ConfigError(ValueError):
    """A user mistake in the configuration (one line, names the key)."""


# The virtual bench's physical range, its datasheet: no setting, sender or waveform goes beyond it.
MIRROR_STOP_RAD = 0.05       # the tracking mirror's mechanical stops (+-): it cannot move further
AMPLIFIER_MAX_DRIVE = 10.0   # the motor amplifier's output limit (the DBC's nominal +-10)
GYRO_RANGE = 8.0             # rad/s: the gyro's measuring range (the GyroRate frame carries +-8.3)


@dataclass(frozen=True)
class KalmanConfig:
    """Constant-acceleration target model of eqs. (6)-(12).

    ``jerk_std`` is the standard deviation of the jerk input w (rad/s^3) entering through
    G = [T^3/6, T^2/2, T]^T of (7); ``meas_std`` that of the observation noise v (rad).
    Only the ratio I/J = jerk_std^2/meas_std^2 sets the filter's bandwidth. The paper prints
    I = 1, J = 0.01 (I/J = 100), which with T in seconds gives a predictor that only works
    below ~0.3 Hz; Fig. 8 (good below 1 Hz, partial at 2 Hz) needs I/J ~ 3e8, the default
    here (meas_std 1 urad, jerk_std 17.3 mrad/s^3).
    """

    meas_std: float = 1e-6
    jerk_std: float = 1e-6 * math.sqrt(3e8)
    # "tick": predict to every control tick (horizon tau_m + time since the frame);
    # "frame": predict once per frame to tau_m and hold it (for comparison; ~30 dB worse at 0.1 Hz).
    propagate: str = "tick"

    @property
    def ratio(self) -> float:
        return (self.jerk_std / self.meas_std) ** 2


@dataclass(frozen=True)
class BlendConfig:
    """The ``blend`` kind (rig/control/blend.py, docs/beyond.md). None: auto-tuned from dtau."""

    cp: float | None = None              # core SP gain, 1/s (auto: 0.7/dtau)
    corner_hz: float | None = None       # corner of the complementary low-pass W (auto: 0.283/dtau rad/s)
    poles: int = 3                       # order of W (1: no filter)
    w1: tuple[float, float] = (-0.5, 1.0)    # allowed range of the position-correction weight
    w2: tuple[float, float] = (-0.75, 1.1)   # allowed range of the velocity-feedforward weight
    weights: tuple[float, float] = (1.0, 1.0)  # initial (and prior) weights; the fixed ones if adapt = false
    adapt: bool = True                   # fit the weights online
    adapt_s: float = 1.0                 # memory of the fit (forgetting time constant), s
    smooth_s: float = 0.1                # the weights in use follow the fit with this time constant, s
    ridge: float = 1e-3                  # pull towards the prior where the data do not decide (relative)


@dataclass(frozen=True)
class DelayIdConfig:
    """Online delay identification for the ``blend`` kind (rig/control/delay_id.py).

    ``source = "stamp"``: the delay of each frame from its exposure stamp (the camera's clock is
    shared); the estimate is the median of the last ``frames``; the model delay follows it at no
    more than ``max_rate`` (s per s) and the gains come from a schedule of gain sets, each the
    auto-tune rule for ``uncertainty_s`` re-run at the cell's model delay and checked stable
    (sampled loop, every weighting, true delay within +-uncertainty_s) before first use, on a
    grid of ``step_s`` over ``range_s`` (default: tau_m (1 +- delay_uncertainty)).
    """

    source: str = "off"
    frames: int = 5
    max_rate: float = 0.005
    retune: bool = True
    # The delay uncertainty the identified loop must still tolerate (a step before the estimate
    # follows it), s; the re-tune applies the auto-tune rule to it. None: the configured dtau.
    uncertainty_s: float | None = None
    step_s: float = 0.002
    range_s: tuple[float, float] | None = None


@dataclass(frozen=True)
class ControllerConfig:
    """The DCCC family. Gains left at None are auto-tuned by the Section V design rule."""

    kind: str = "dccc"
    rate_hz: float = 1000.0              # artificial loop rate; >= 1 kHz for C_p = 100 (see README)
    tau_m_s: float = 0.020               # model delay tau_m
    delay_uncertainty: float = 0.5       # fraction of tau_m: dtau = delay_uncertainty * tau_m
    cp: float | None = None              # C_p (= k), 1/s
    ff_T_s: float | None = None          # T of F = 1/(1 + T s), s
    velocity_limit: float = 0.5          # rad/s, clamp on the velocity command
    # No usable frame for this long (in frame periods): the target is lost, the command ramps to zero
    # over lost_ramp_s and the next usable frame re-acquires (predictor and model history reset).
    # None: 1.75 frames (one missing frame is coasted through), longer with bench.frame_jitter_s.
    frame_timeout_frames: float | None = None
    lost_ramp_s: float = 0.01
    # A frame older than this (now - its exposure stamp) is rejected, not acted on. None: the
    # expected delay (bench.frame_delay_s + exposure/2 + 4 jitter std) plus one frame period.
    max_frame_age_s: float | None = None
    max_frame_lead_s: float = 0.002      # a frame stamped further ahead of now is rejected (a bad clock)
    # Where the frame delay comes from: "model" = tau_m (the paper's Smith predictor, and what its
    # mismatch study varies), "stamp" = measured per frame from the frame's exposure stamp (needs
    # the camera's clock: same host, or PTP/NTP), robust to delivery jitter across processes.
    delay_source: str = "model"
    max_delay_s: float = 0.5             # stamp mode: longest delay the model history covers
    kalman: KalmanConfig = field(default_factory=KalmanConfig)
    blend: BlendConfig = field(default_factory=BlendConfig)
    delay_id: DelayIdConfig = field(default_factory=DelayIdConfig)

    @property
    def dtau(self) -> float:
        return self.delay_uncertainty * self.tau_m_s

    @property
    def uses_prediction(self) -> bool:
        return self.kind in ("sp_tp", "dccc", "blend")

    @property
    def uses_feedforward(self) -> bool:
        return self.kind in ("sp_vff", "dccc")

    @property
    def uses_model(self) -> bool:
        return self.kind != "dual"


@dataclass(frozen=True)
class CameraConfig:
    """Virtual camera: 'synthetic' renders 640x480 mono8 frames and centroids them;
    'ideal' hands the exact line-of-sight error to the controller (no pixels, no noise)."""

    backend: str = "synthetic"
    width: int = 640
    height: int = 480
    urad_per_px: float = 20.0
    spot_sigma_px: float = 3.0
    spot_peak: float = 200.0
    background: float = 10.0
    read_noise_sigma: float = 2.0
    shot_noise: bool = False


@dataclass(frozen=True)
class BenchConfig:
    """The simulated bench: plant (26), gyro, target mirror, CCD timing and optics."""

    physics_rate_hz: float = 5000.0
    frame_rate_hz: float = 50.0
    frame_delay_s: float = 0.020         # tau: exposure (mid) to frame available
    frame_jitter_s: float = 0.0          # std of a Gaussian jitter on the delay (clipped at 0)
    exposure_s: float = 0.0              # 0: snapshot; otherwise the spot is averaged over it
    gyro_noise: float = 0.0              # rad/s rms white noise per sample
    gyro_bias: float = 0.0               # rad/s
    gyro_lsb: float = 0.0                # rad/s quantisation step (0: none)
    target_bandwidth_hz: float = 250.0
    # The motor driver (its own safety, whatever the servo sends): a command watchdog (no valid
    # MotorCommand frame for drive_timeout_s: coils off until re-armed by a zero-drive frame), a drive
    # limit, and a limit switch at safe_angle (coils off, latched: the trial aborts); the mirror's
    # mechanical stops are at +-MIRROR_STOP_RAD.
    drive_limit: float = AMPLIFIER_MAX_DRIVE
    drive_timeout_s: float = 0.01
    safe_angle: float = 0.04
    # [[t_s, delay_s], ...]: from simulated time t_s on, frames exposed then are delivered delay_s
    # after exposure (a step in the loop delay mid-trial; frame_delay_s before the first step).
    frame_delay_steps: tuple[tuple[float, float], ...] = ()
    camera: CameraConfig = field(default_factory=CameraConfig)


@dataclass(frozen=True)
class ServoConfig:
    """Velocity loop C_v (closed at the physics rate in-process) and its safety limits."""

    rate_hz: float = 5000.0
    crossover_hz: float | None = None    # None: min(150 Hz, rate/25)
    drive_limit: float = 10.0            # drive units (clamp; the current limit of the motor driver)
    rate_limit: float = 0.5              # rad/s: velocity commands are clamped to this
    angle_limit: float = 0.03            # rad: no command further out once the mirror is past this
    cmd_timeout_frames: float = 2.0      # a command older than this ramps the velocity command to zero
    ramp_s: float = 0.015                # time to ramp the velocity command to zero
    # After the ramp (or once the controller reports the target lost) the velocity loop holds the
    # mirror still for hold_s, then cuts the drive (the flexure returns the mirror to rest) and
    # resets C_v; a fresh tracking command re-arms it.
    hold_s: float = 0.5
    gyro_timeout_s: float = 0.01         # no gyro sample for this long: drive cut, C_v reset
    # rad/s: the gyro disagrees with the rate the drive should produce (a model observer's low-passed
    # innovation: a stuck or biased gyro, a drive that does not reach the coils) by more than this:
    # drive cut until they agree again. 0: no check.
    rate_residual_limit: float = 0.07


MAX_DURATION_S = 86_400.0    # the longest trial: one day (its log, its range check and its analysis fit a machine)


@dataclass(frozen=True)
class WaveformConfig:
    name: str = "sine"
    params: Mapping[str, Any] = field(default_factory=lambda: {"amplitude": "1mrad", "freq": "1"})


@dataclass(frozen=True)
class LogConfig:
    frames: str = "all"                  # all | none
    frame_decimation: int = 1            # log every Nth frame
    # What a user looks at: a crop around the spot every frame and a whole frame every second
    # (about 20 MB for a 20 s trial against 266 MB for every whole frame: README "Disk").
    frame_crop: int = 64                 # N: NxN crop around the spot; 0: every frame whole
    full_frame_s: float = 1.0            # with crops, a whole frame this often (its first frame too); 0: never
    compression: str = "lz4"             # lz4 | zstd | none
    block_s: float = 0.02                # length of logged sample blocks (kHz streams)
    plot_rate_hz: float = 500.0          # per-sample plot channels (plot/*) derived from the blocks; 0: none


LOCKSTEPS = ("loop", "servo", "off")
DEFAULT_BASE_PORT = 7447                 # Zenoh's own default port: the first service of the plan
PORT_PLAN_SPAN = 26     # the rig's ports lie in base_port .. base_port + 25 (rig.hosts.session.port_plan)


@dataclass(frozen=True)
class ServicesConfig:
    """How the services of a distributed rig reach their hardware (ignored in-process)."""

    # Driver backends by name; the names are checked against the driver registries
    # (drivers.check_names) by the commands that open them.
    can_interface: str = "zenoh"         # socketcan (lab) | zenoh (across processes) | virtual (one process)
    can_channel: str = "pts0"            # vcan0 / can0 for socketcan; the bus name for zenoh
    # The zenoh CAN bus's sessions: "auto" = the service's --zenoh-config file when given (a lab's
    # router), else the loopback mesh on base_port + 20; "loopback" = always that mesh (the CAN
    # members share one host while the rig's data goes across hosts).
    can_zenoh: str = "auto"
    camera_driver: str = "virtual"       # virtual (frames from the bench process) | opencv
    camera_device: str = "0"             # opencv: V4L2 index or a video file
    camera_fps: float | None = None
    camera_exposure: float | None = None
    target_can_rate_hz: float = 500.0    # target-mirror setpoint frames per second (the mirror smooths them)
    # How long before its time each setpoint is sent (the virtual target mirror buffers them by
    # their slot and interpolates, services/links.py). None: 50 ms on the bench clock (more than
    # this VM's usual stalls of the target process), 0 on the wall clock (a real driver that plays
    # each frame on arrival would otherwise run early).
    target_lead_s: float | None = None
    host_tick_hz: float = 1000.0         # how often service hosts wake up
    recorder_dir: str = "recordings"     # where the recorder writes one MCAP per trial
    base_port: int = DEFAULT_BASE_PORT   # default loopback port plan (rig/hosts/session.py)
    # Whose time the services run on (rig/clock.py): "bench" = the virtual bench's clock, which
    # pauses through VM stalls and waits for the servo (virtual hardware); "wall" = real hardware.
    clock: str = "bench"
    # What the bench clock waits for (rig/clock.py; on the bench clock only): "loop" = lockstep of
    # the whole loop, servo, controller and camera (the in-process trial's timing on any machine),
    # "servo" = the servo's answer to each gyro sample only (frame-to-command latency as the machine
    # makes it), "off" = nothing but the bench's own stalls.
    lockstep: str = "loop"
    # "rig": a standing rig (rig up) that runs trials as they come (TRIAL_START arms the target);
    # "trial": services started for one trial (rig trial --distributed): on the bench's clock the
    # world holds at t = 0 until TRIAL_START, plays the waveform from t = 0 and stops at
    # duration_s, as the in-process trial does.
    mode: str = "rig"
    # A distributed trial whose rig time stands still this long (wall seconds) while every service
    # is alive ends aborted, naming what the bench waits for: a liveness bound, never a timing
    # rule (the world waits for a slow peer as long as this; a lost one is a loss at once).
    hold_limit_s: float = 120.0
    # Where the lockstep's two ends, the bench and the servo, run (rig serve; Linux CPU affinity,
    # rig/hosts/affinity.py): they answer each other every servo period, so they run one at a
    # time and a hop between CPUs only adds a cross-CPU wake-up. "auto": on the bench's clock
    # with a lockstep, both on the last CPU the service may use (nothing pinned on the wall clock
    # or on one CPU); "off": where the scheduler puts them; or CPUs as taskset -c takes them
    # ("3", "2,3", "0-1").
    loop_cpus: str = "auto"

    @property
    def exact(self) -> bool:
        """Exact lockstep of the whole loop on the virtual bench's clock."""
        return self.clock == "bench" and self.lockstep == "loop"

    @property
    def target_lead_ns(self) -> int:
        lead = self.target_lead_s if self.target_lead_s is not None else (0.05 if self.clock == "bench" else 0.0)
        return round(lead * 1e9)


@dataclass(frozen=True)
class TrialConfig:
    duration_s: float = 20.0
    settle_s: float | None = None        # analysis skips this much at the start (auto: min(2 s, duration/4))
    seed: int = 1
    rig_id: str = "sim"
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    bench: BenchConfig = field(default_factory=BenchConfig)
    servo: ServoConfig = field(default_factory=ServoConfig)
    waveform: WaveformConfig = field(default_factory=WaveformConfig)
    log: LogConfig = field(default_factory=LogConfig)
    services: ServicesConfig = field(default_factory=ServicesConfig)
    # Faults injected on purpose (rig.core.faultplan): tables {kind, at, duration, params} or
    # "KIND@T[:DURATION][,KEY=VALUE]" strings; none in a normal trial.
    faults: tuple[FaultSpec, ...] = ()


# ----------------------------------------------------------------------------- loading

def _parse_scalar(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def env_layer(environ: Mapping[str, str] | None = None) -> dict:
    """``RIG_<SECTION>_<KEY>`` variables that name a config key; others are ignored with a warning
    (a shell may carry unrelated RIG_* variables, and they must not break every command)."""
    environ = os.environ if environ is None else environ
    sections = {f.name: f for f in dataclasses.fields(TrialConfig)}
    out: dict = {}
    for key, value in environ.items():
        if not key.startswith("RIG_"):
            continue
        rest = key[4:].lower()
        section = next((s for s in sorted(sections, key=len, reverse=True) if rest.startswith(s + "_")), None)
        if section is None:
            if rest in sections:
                out[rest] = _parse_scalar(value)
            else:
                _warn_env(key)
            continue
        path = [section] + rest[len(section) + 1:].split("__")
        if not _known_path(TrialConfig, path):
            _warn_env(key)
            continue
        _set_path(out, path, _parse_scalar(value))
    return out


def _known_path(cls: type, path: list[str]) -> bool:
    hints = typing.get_type_hints(cls)
    if path[0] not in hints:
        return False
    hint = hints[path[0]]
    if len(path) == 1:
        return True
    return dataclasses.is_dataclass(hint) and _known_path(hint, path[1:])


def _warn_env(key: str) -> None:
    import sys

    print(f"rig: warning: ignoring environment variable {key} (not a config key)", file=sys.stderr)


def _set_path(d: dict, path: list[str], value: Any) -> None:
    for p in path[:-1]:
        d = d.setdefault(p, {})
    d[path[-1]] = value


def parse_set(items: list[str]) -> dict:
    """``--set section.key=value`` overrides (dotted path, TOML scalar value)."""
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        _set_path(out, key.strip().split("."), _parse_scalar(value.strip()))
    return out


def merge(base: dict, over: Mapping) -> dict:
    """``over`` on top of ``base``, table by table. A waveform's ``params`` are merged too (set one
    parameter, keep the others), unless ``over`` names another waveform: then only its own count."""
    out = dict(base)
    if "name" in over and "params" in out and not _same_name(over["name"], out.get("name")):
        out["params"] = {}                 # another waveform's parameters are not this one's
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge(dict(out[k]), v)
        else:
            out[k] = v
    return out


def _same_name(a: Any, b: Any) -> bool:
    return (a.strip().lower() if isinstance(a, str) else a) == (b.strip().lower() if isinstance(b, str) else b)


def read_text_file(path: str | Path, what: str = "config") -> str:
    """A text file's contents; a missing, unreadable or binary file is a ConfigError (one line)."""
    p = Path(path)
    try:
        return p.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{what} file not found: {p}") from None
    except OSError as exc:
        raise ConfigError(f"{what} file {p}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{what} file {p}: not a UTF-8 text (TOML) file (byte {exc.start} is 0x{exc.object[exc.start]:02x})") from None


def read_toml(path: str | Path) -> dict:
    p = Path(path)
    try:
        return tomllib.loads(read_text_file(p))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {p}: {exc}") from None


def load_config(file: str | Path | None = None, cli: Mapping | None = None,
                environ: Mapping[str, str] | None = None) -> TrialConfig:
    # The default waveform as the first layer: a file or flag that sets one of its parameters
    # keeps the others (merge); one that names another waveform starts from that one's own.
    default = WaveformConfig()
    layers: dict = {"waveform": {"name": default.name, "params": dict(default.params)}}
    if file is not None:
        layers = merge(layers, read_toml(file))
    layers = merge(layers, env_layer(environ))
    if cli:
        layers = merge(layers, cli)
    return build(TrialConfig, layers, "")


def build(cls: type, data: Mapping, where: str) -> Any:
    """Build dataclass ``cls`` from ``data``, type-checking every key; then validate."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where or 'config'}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown key {where + unknown[0]!r} (valid: {', '.join(sorted(names))})")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, f"{where}{name}")
    obj = _normalised(cls(**kwargs))
    _validate(obj, where)
    return obj


def _normalised(obj: Any) -> Any:
    """Aliases resolved and automatic values filled in, as a new frozen object."""
    if isinstance(obj, ControllerConfig) and obj.kind in CONTROLLER_ALIASES:
        return dataclasses.replace(obj, kind=CONTROLLER_ALIASES[obj.kind])
    if isinstance(obj, TrialConfig) and obj.settle_s is None and obj.duration_s > 0:
        return dataclasses.replace(obj, settle_s=min(2.0, obj.duration_s / 4.0))
    return obj


def frame_bounds(c: ControllerConfig, b: BenchConfig) -> tuple[float, float]:
    """(frame timeout in frame periods, the oldest frame acted on in s) of a controller on a bench:
    the configured values, or the automatic ones (left None in the config, so that a config whose
    bench changes, e.g. in a re-simulation, gets bounds that follow it)."""
    frame_s = 1.0 / b.frame_rate_hz
    # Coast through one missing frame; a late frame (jitter) is not a lost one.
    timeout = c.frame_timeout_frames if c.frame_timeout_frames is not None else 1.75 + 4 * b.frame_jitter_s / frame_s
    expected_delay = b.frame_delay_s + b.exposure_s / 2 + 4 * b.frame_jitter_s
    max_age = c.max_frame_age_s if c.max_frame_age_s is not None else expected_delay + frame_s
    return timeout, max_age


def _coerce(hint: Any, value: Any, key: str) -> Any:
    if hint == tuple[FaultSpec, ...]:
        try:
            return parse_faults(value)
        except FaultPlanError as exc:
            raise ConfigError(f"{key}: {exc}") from None
    if dataclasses.is_dataclass(hint):
        return build(hint, value, key + ".")
    args = typing.get_args(hint)
    if type(None) in args:
        if value is None or value == "auto":
            return None
        hint = next(a for a in args if a is not type(None))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} must be a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ConfigError(f"{key} must be finite, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if hint is str:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)   # RIG_SERVICES_CAMERA_DEVICE=0 is a device index, meant as text
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], x, f"{key}[{i}]") for i, x in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key} must be a list of {len(args)} values, got {value!r}")
        return tuple(_coerce(a, x, f"{key}[{i}]") for i, (a, x) in enumerate(zip(args, value)))
    if typing.get_origin(hint) in (collections.abc.Mapping, dict) or hint is Mapping:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} must be a table, got {value!r}")
        return dict(value)
    return value


MAX_CPUS = 8192     # Linux's largest CPU count (NR_CPUS): a CPU list names CPUs below it


def parse_cpu_list(text: str, what: str = "CPU list") -> frozenset[int]:
    """CPUs as ``taskset -c`` and systemd's ``CPUAffinity=`` write them: ``"3"``, ``"0,2"``,
    ``"0-3,6"``. A ConfigError names ``what`` for anything else."""
    cpus: set[int] = set()
    for part in str(text).split(","):
        m = re.fullmatch(r"\s*([0-9]+)\s*(?:-\s*([0-9]+)\s*)?", part)
        first = int(m.group(1)) if m else -1
        last = int(m.group(2) or m.group(1)) if m else -1
        if not 0 <= first <= last < MAX_CPUS:
            raise ConfigError(f"{what} must be 'auto', 'off' or CPUs as taskset -c takes them (e.g. 3, 0,2 or "
                              f"0-3; CPUs 0 to {MAX_CPUS - 1}), got {text!r}")
        cpus.update(range(first, last + 1))
    return frozenset(cpus)


def _positive(obj: Any, where: str, *names: str, allow_zero: bool = False) -> None:
    for n in names:
        v = getattr(obj, n)
        if v is None:
            continue
        if v < 0 or (v == 0 and not allow_zero):
            raise ConfigError(f"{where}{n} must be {'>= 0' if allow_zero else '> 0'}, got {v:g}")


def _validate(obj: Any, where: str) -> None:
    if isinstance(obj, ControllerConfig):
        if obj.kind not in CONTROLLERS:
            raise ConfigError(f"unknown controller {obj.kind!r} (valid: {', '.join(CONTROLLERS)})")
        _positive(obj, where, "rate_hz", "tau_m_s", "cp", "ff_T_s", "velocity_limit", "frame_timeout_frames",
                  "lost_ramp_s", "max_frame_age_s", "max_frame_lead_s")
        _at_most(obj, where, tau_m_s=1.0, max_delay_s=2.0, velocity_limit=GYRO_RANGE, max_frame_age_s=2.0,
                 lost_ramp_s=1.0)
        if obj.frame_timeout_frames is not None and obj.frame_timeout_frames <= 1.0:
            raise ConfigError(f"{where}frame_timeout_frames must be > 1 (a frame is expected every frame), "
                              f"got {obj.frame_timeout_frames:g}")
        _positive(obj, where, "delay_uncertainty", "max_delay_s")
        if obj.delay_source not in ("model", "stamp"):
            raise ConfigError(f"{where}delay_source must be 'model' or 'stamp', got {obj.delay_source!r}")
        if obj.delay_id.source != "off" and obj.kind != "blend":
            raise ConfigError(f"{where}delay_id.source = {obj.delay_id.source!r} needs kind = 'blend' (the paper's "
                              "controllers keep their fixed model delay)")
        if obj.delay_id.source != "off" and obj.delay_source == "stamp":
            raise ConfigError(f"{where}delay_id and delay_source = 'stamp' both set the model delay: use one")
    elif isinstance(obj, BlendConfig):
        _positive(obj, where, "cp", "corner_hz", "adapt_s", "smooth_s")
        _positive(obj, where, "ridge", allow_zero=True)
        if not 1 <= obj.poles <= 6:
            raise ConfigError(f"{where}poles must be 1..6, got {obj.poles}")
        for name in ("w1", "w2"):
            lo, hi = getattr(obj, name)
            if lo > hi:
                raise ConfigError(f"{where}{name} must be [low, high], got [{lo:g}, {hi:g}]")
        for name, (lo, hi), w in (("w1", obj.w1, obj.weights[0]), ("w2", obj.w2, obj.weights[1])):
            if not lo <= w <= hi:
                raise ConfigError(f"{where}weights: {name} = {w:g} is outside its range [{lo:g}, {hi:g}]")
    elif isinstance(obj, DelayIdConfig):
        if obj.source not in DELAY_ID_SOURCES:
            raise ConfigError(f"{where}source must be one of {', '.join(DELAY_ID_SOURCES)}, got {obj.source!r}")
        _positive(obj, where, "frames", "max_rate", "step_s", "uncertainty_s")
        if obj.range_s is not None and not 0 < obj.range_s[0] < obj.range_s[1] <= 1.0:
            raise ConfigError(f"{where}range_s must be [low, high] with 0 < low < high <= 1 s, got {list(obj.range_s)}")
    elif isinstance(obj, KalmanConfig):
        _positive(obj, where, "meas_std", "jerk_std")
        if obj.propagate not in ("tick", "frame"):
            raise ConfigError(f"{where}propagate must be 'tick' or 'frame', got {obj.propagate!r}")
    elif isinstance(obj, CameraConfig):
        if obj.backend not in ("synthetic", "ideal"):
            raise ConfigError(f"unknown camera backend {obj.backend!r} (valid: synthetic, ideal)")
        _positive(obj, where, "width", "height", "urad_per_px", "spot_sigma_px", "spot_peak")
        _positive(obj, where, "background", "read_noise_sigma", allow_zero=True)
    elif isinstance(obj, BenchConfig):
        _positive(obj, where, "physics_rate_hz", "frame_rate_hz", "target_bandwidth_hz")
        _positive(obj, where, "frame_delay_s", "frame_jitter_s", "exposure_s", "gyro_noise", "gyro_lsb",
                  allow_zero=True)
        _at_most(obj, where, frame_delay_s=1.0, frame_jitter_s=0.1)
        if obj.exposure_s >= 1.0 / obj.frame_rate_hz:
            raise ConfigError(f"{where}exposure_s ({obj.exposure_s:g}) must be shorter than a frame")
        _positive(obj, where, "drive_limit", "drive_timeout_s", "safe_angle")
        _at_most(obj, where, drive_limit=AMPLIFIER_MAX_DRIVE, drive_timeout_s=1.0)
        if obj.safe_angle >= MIRROR_STOP_RAD:
            raise ConfigError(f"{where}safe_angle ({obj.safe_angle:g} rad) must be inside the mirror's mechanical "
                              f"stops (+-{MIRROR_STOP_RAD:g} rad)")
        last = -math.inf
        for i, (t, d) in enumerate(obj.frame_delay_steps):
            if t < 0 or t <= last:
                raise ConfigError(f"{where}frame_delay_steps[{i}]: times must be >= 0 and increasing, got {t:g} s")
            if not 0 <= d <= 1.0:
                raise ConfigError(f"{where}frame_delay_steps[{i}]: delay must be 0..1 s, got {d:g} s")
            last = t
    elif isinstance(obj, ServoConfig):
        _positive(obj, where, "rate_hz", "crossover_hz", "drive_limit", "cmd_timeout_frames", "ramp_s",
                  "rate_limit", "angle_limit", "gyro_timeout_s")
        _positive(obj, where, "hold_s", "rate_residual_limit", allow_zero=True)
        _at_most(obj, where, rate_limit=GYRO_RANGE, gyro_timeout_s=1.0, hold_s=60.0)
    elif isinstance(obj, ServicesConfig):
        if obj.clock not in ("bench", "wall"):
            raise ConfigError(f"unknown services.clock {obj.clock!r} (valid: bench = the virtual bench's time, "
                              "wall = real hardware)")
        if obj.can_zenoh not in ("auto", "loopback"):
            raise ConfigError(f"unknown services.can_zenoh {obj.can_zenoh!r} (valid: auto, loopback)")
        if obj.mode not in ("rig", "trial"):
            raise ConfigError(f"unknown services.mode {obj.mode!r} (valid: rig = a standing rig, trial = services "
                              "started for one trial)")
        if obj.lockstep not in LOCKSTEPS:
            raise ConfigError(f"unknown services.lockstep {obj.lockstep!r} (valid: loop = wait for the servo and "
                              "the controller, servo = for the servo only, off)")
        _positive(obj, where, "target_can_rate_hz", "host_tick_hz", "base_port", "camera_fps", "camera_exposure",
                  "hold_limit_s")
        _positive(obj, where, "target_lead_s", allow_zero=True)
        if obj.base_port + PORT_PLAN_SPAN - 1 > 65535:
            raise ConfigError(f"{where}base_port must be at most {65536 - PORT_PLAN_SPAN} (the rig's ports are "
                              f"base_port .. base_port + {PORT_PLAN_SPAN - 1}), got {obj.base_port}")
        if obj.loop_cpus not in ("auto", "off"):
            parse_cpu_list(obj.loop_cpus, f"{where}loop_cpus")
        if obj.target_lead_s is not None and obj.target_lead_s * obj.target_can_rate_hz > 100:
            raise ConfigError(f"{where}target_lead_s ({obj.target_lead_s:g} s) must stay under 100 setpoint slots "
                              f"(the slot counter wraps at 256): at most {100 / obj.target_can_rate_hz:g} s")
    elif isinstance(obj, LogConfig):
        if obj.frames not in ("all", "none"):
            raise ConfigError(f"{where}frames must be 'all' or 'none', got {obj.frames!r}")
        if obj.compression not in ("lz4", "zstd", "none"):
            raise ConfigError(f"{where}compression must be lz4, zstd or none, got {obj.compression!r}")
        _positive(obj, where, "frame_decimation", "block_s")
        _positive(obj, where, "frame_crop", "full_frame_s", "plot_rate_hz", allow_zero=True)
    elif isinstance(obj, TrialConfig):
        _positive(obj, where, "duration_s")
        if obj.duration_s > MAX_DURATION_S:
            raise ConfigError(f"duration_s must be <= {MAX_DURATION_S:g} s (one day; split a longer soak into "
                              f"trials), got {obj.duration_s:g}")
        _positive(obj, where, "settle_s", "seed", allow_zero=True)
        if not obj.rig_id or any(c in obj.rig_id for c in "/*?#$ ") or obj.rig_id.startswith("@"):
            raise ConfigError(f"rig_id must be one Zenoh key segment (no / * ? # $ or spaces), got {obj.rig_id!r}")
        if obj.settle_s >= obj.duration_s:
            raise ConfigError(f"settle_s ({obj.settle_s:g}) must be shorter than duration_s ({obj.duration_s:g})")
        _check_rates(obj)
        _check_range(obj)
        _check_faults(obj)


def _ratio(a: float, b: float, what: str) -> int:
    r = a / b
    n = round(r)
    if n < 1 or abs(r - n) > 1e-9 * max(1.0, r):
        raise ConfigError(f"{what} must be an integer multiple (got {a:g} / {b:g} = {r:g})")
    return n


def _at_most(obj: Any, where: str, **bounds: float) -> None:
    for name, hi in bounds.items():
        v = getattr(obj, name)
        if v is not None and v > hi:
            raise ConfigError(f"{where}{name} must be <= {hi:g}, got {v:g}")


def _check_range(cfg: TrialConfig) -> None:
    """Limits that hand the bench more than it has are refused (the waveform: rig.nodes.design)."""
    b, s = cfg.bench, cfg.servo
    if s.drive_limit > b.drive_limit:
        raise ConfigError(f"servo.drive_limit ({s.drive_limit:g}) exceeds the motor driver's limit bench.drive_limit "
                          f"({b.drive_limit:g}; the amplifier's is {AMPLIFIER_MAX_DRIVE:g})")
    if s.angle_limit >= b.safe_angle:
        raise ConfigError(f"servo.angle_limit ({s.angle_limit:g} rad) must be inside the bench's limit switch "
                          f"bench.safe_angle ({b.safe_angle:g} rad)")


def _check_faults(cfg: TrialConfig) -> None:
    for i, f in enumerate(cfg.faults):
        where = f"faults[{i}] ({f.label})"
        if f.at >= cfg.duration_s:
            raise ConfigError(f"{where} starts at {f.at:g} s, not before the trial ends ({cfg.duration_s:g} s)")
        if f.kind == "stall" and f["node"] == "camera" and cfg.bench.camera.backend != "synthetic":
            raise ConfigError(f"{where}: the ideal camera has no camera node to stall (use frame_drop)")


def _check_rates(cfg: TrialConfig) -> None:
    b, c, s = cfg.bench, cfg.controller, cfg.servo
    if c.delay_source == "stamp" and b.frame_delay_s + b.exposure_s / 2 + 4 * b.frame_jitter_s > c.max_delay_s:
        raise ConfigError(f"controller.max_delay_s ({c.max_delay_s:g}) must cover the frame delay "
                          f"({b.frame_delay_s:g} s + exposure/2 + 4 x jitter) with delay_source = stamp")
    if s.cmd_timeout_frames / b.frame_rate_hz <= 2.0 / c.rate_hz:
        raise ConfigError(f"servo.cmd_timeout_frames ({s.cmd_timeout_frames:g} frames) must be longer than two "
                          f"controller periods")
    for what, timeout in (("bench.drive_timeout_s", b.drive_timeout_s), ("servo.gyro_timeout_s", s.gyro_timeout_s)):
        if timeout <= 2.0 / s.rate_hz:
            raise ConfigError(f"{what} ({timeout:g} s) must be longer than two servo periods")
    _ratio(b.physics_rate_hz, s.rate_hz, "bench.physics_rate_hz / servo.rate_hz")
    _ratio(s.rate_hz, b.frame_rate_hz, "servo.rate_hz / bench.frame_rate_hz")
    _ratio(b.physics_rate_hz, c.rate_hz, "bench.physics_rate_hz / controller.rate_hz")
    _ratio(c.rate_hz, b.frame_rate_hz, "controller.rate_hz / bench.frame_rate_hz")
    if 1e9 / b.physics_rate_hz != int(1e9 / b.physics_rate_hz):
        raise ConfigError(f"bench.physics_rate_hz ({b.physics_rate_hz:g}) must give an integer ns period")


def as_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


# Top-level keys that do not change the closed loop (its ETF): the stimulus, how long, which noise
# draw, what is logged, which rig. Trials that differ only in these share one loop.
NOT_THE_LOOP = ("waveform", "duration_s", "settle_s", "seed", "log", "rig_id", "faults")


def loop_part(config: Mapping | None) -> dict:
    """The part of a config (as a dict) that defines the closed loop."""
    return {k: v for k, v in (config or {}).items() if k not in NOT_THE_LOOP}


def to_toml(cfg: Any) -> str:
    """Serialise a config (dataclass or nested dict) as TOML, so that it can be handed to services."""
    data = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else dict(cfg)
    lines: list[str] = []

    def scalar(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        raise ConfigError(f"cannot write {v!r} to TOML")

    def tables(v: Any) -> bool:
        return isinstance(v, (list, tuple)) and bool(v) and all(isinstance(x, Mapping) for x in v)

    def table(prefix: str, d: Mapping, array: bool = False) -> None:
        plain = {k: v for k, v in d.items() if not isinstance(v, Mapping) and not tables(v) and v is not None}
        nested = {k: v for k, v in d.items() if isinstance(v, Mapping)}
        if prefix:
            lines.append(f"[[{prefix}]]" if array else f"[{prefix}]")
        for k, v in plain.items():
            lines.append(f"{k} = {scalar(v)}")
        for k, v in nested.items():
            table(f"{prefix}.{k}" if prefix else k, v)
        for k, v in d.items():
            if tables(v):   # an array of tables ([[faults]])
                for item in v:
                    table(f"{prefix}.{k}" if prefix else k, item, array=True)

    table("", data)
    return "\n".join(lines) + "\n"
