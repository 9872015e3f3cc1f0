"""The rig graph, written once: its services, the node each runs, what links it to the others.

    target -> bench (target mirror, tracking mirror, CCD) -> camera (centroid) -> controller ->
    servo (velocity loop) -> bench;   the recorder hears everything.

Both runners build their nodes here: the in-process trial (:mod:`rig.runners.trial`, every node on
the deterministic scheduler, in :data:`STEP_ORDER`) and the services (``services/<name>.py``, one
node per process behind its drivers). ``rig up``, ``rig status``, ``rig trial --distributed``, the
Zenoh port plan and the supervisor take the service list and its orders from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from rig.core.config import TrialConfig
from rig.core.node import Node
from rig.core.topics import (
    ADAPTATION,
    BORESIGHT,
    CAMERA_FRAME,
    CLOCK,
    ESTOP,
    EVENTS,
    GYRO,
    LINK_DRIVE,
    LINK_FRAME,
    LINK_GYRO,
    LINK_TARGET,
    MOTOR,
    RAW_FRAMES,
    SERVO_STATE,
    TARGET,
    TELEMETRY,
    TRUTH,
    VELOCITY_CMD,
    Topic,
)
from rig.nodes.design import RigDesign


@dataclass(frozen=True)
class ServiceSpec:
    """One service of the rig: its node (None for the recorder, which the service builds around
    its output folder), the schema topics it publishes, the driver links it owns, and whether a
    config runs it at all (``present``)."""

    name: str
    role: str
    node: Callable[[RigDesign, bool], Node] | None
    publishes: tuple[Topic, ...]
    links: tuple[Topic, ...] = ()
    can_bus: bool = False                 # on the rig's CAN bus (motor, gyro, target-mirror frames)
    present: Callable[[TrialConfig], bool] = lambda cfg: True
    # The config keys (dotted prefixes) the running service depends on, and those of them a trial
    # attached to a standing rig may set (the service then rebuilds its node): a trial that needs
    # any other of them changed is refused (`rig trial --distributed --attach`).
    uses: tuple[str, ...] = ()
    adjustable: tuple[str, ...] = ()


def rng_for(cfg: TrialConfig, service: str) -> np.random.Generator:
    """The random stream of ``service`` for ``cfg.seed`` (only the bench draws: noise, jitter,
    rendering): the same in both runners, so a seed means one thing."""
    streams = {"bench": 0}
    return np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(2)[streams[service]])


def _bench(d: RigDesign, as_service: bool) -> Node:
    from rig.nodes.bench import Bench

    return Bench(d.cfg.bench, d.cfg.log, rng_for(d.cfg, "bench"))


def _servo(d: RigDesign, as_service: bool) -> Node:
    from rig.nodes.servo import Servo

    # In-process the servo hears the motor driver's state (link/motor_status); a service host has
    # no driver link for it yet (the Status_MotorDriver frame), and the servo re-arms a tripped
    # driver on its own after a restart, a freeze or a gyro loss (rig.nodes.servo).
    return Servo(d.cfg.servo, d.cfg.bench.frame_rate_hz, d.cfg.log, d.velocity_loop, motor_status=not as_service)


def _target(d: RigDesign, as_service: bool) -> Node:
    from rig.nodes.target import Target

    cfg = d.cfg
    s = cfg.services
    # In-process it plays from t = 0 exactly on time; so does a service started for one trial in
    # exact lockstep (its clock runs the lead ahead of the bench's). A standing rig's target idles
    # until TRIAL_START; without exact lockstep it computes each block the lead ahead of its time
    # (the virtual target mirror buffers the setpoints by their slot).
    return Target(d.waveform, cfg.bench.physics_rate_hz, cfg.log.block_s,
                  wait_for_start=as_service and not (s.exact and s.mode == "trial"),
                  lead_ns=s.target_lead_ns if as_service and not s.exact else 0,
                  idle_at_zero=as_service and s.exact)


def _camera(d: RigDesign, as_service: bool) -> Node:
    from rig.nodes.camera import Camera

    return Camera(d.cfg.bench.camera, d.cfg.log, period_ns=0)   # event-driven: one step per frame


def _controller(d: RigDesign, as_service: bool) -> Node:
    if d.cfg.controller.kind == "blend":      # beyond the paper (docs/beyond.md)
        from rig.nodes.blend import BlendController

        return BlendController(d.cfg.controller, d.cfg.bench, d.cfg.log, d.gains, trial=d.cfg)
    from rig.nodes.controller import Controller

    return Controller(d.cfg.controller, d.cfg.bench, d.cfg.log, d.gains)


def _synthetic_camera(cfg: TrialConfig) -> bool:
    # With the ideal camera the bench publishes the boresight error itself: no camera service.
    return cfg.bench.camera.backend == "synthetic"


# The port plan follows this order (base_port + index, rig.hosts.session).
SERVICES: tuple[ServiceSpec, ...] = (
    ServiceSpec("bench", "the virtual hardware: bench physics behind CAN, the synthetic camera's frames", _bench,
                (TRUTH, CLOCK, RAW_FRAMES, BORESIGHT), (LINK_DRIVE, LINK_TARGET, LINK_GYRO, LINK_FRAME), can_bus=True,
                uses=("bench", "servo.rate_hz", "log.block_s", "seed", "services")),
    ServiceSpec("servo", "gyro and motor drivers over CAN, velocity loop C_v, safety (timeout ramp, limits, e-stop)",
                _servo, (GYRO, MOTOR, SERVO_STATE), (LINK_GYRO, LINK_DRIVE), can_bus=True,
                uses=("servo", "bench.frame_rate_hz", "log.block_s", "controller.rate_hz")),
    ServiceSpec("target", "waveform generation -> target mirror over CAN, the commanded trajectory", _target,
                (TARGET,), (LINK_TARGET,), can_bus=True,
                uses=("waveform", "bench.physics_rate_hz", "log.block_s"), adjustable=("waveform",)),
    ServiceSpec("camera", "camera driver + centroiding -> boresight error, frames", _camera, (BORESIGHT, CAMERA_FRAME),
                (LINK_FRAME,), present=_synthetic_camera, uses=("bench.camera", "log.frames", "log.frame_decimation",
                                                                "log.frame_crop", "log.full_frame_s")),
    ServiceSpec("controller", "the DCCC family (and the blend) at its configured rate", _controller,
                (VELOCITY_CMD, TELEMETRY, ADAPTATION),
                uses=("controller", "bench.frame_rate_hz", "bench.frame_delay_s", "bench.frame_jitter_s", "bench.exposure_s",
                      "log.block_s"),
                adjustable=("controller",)),
    ServiceSpec("recorder", "every message of the rig -> one MCAP per trial", None, (),
                uses=("log.compression",), adjustable=("log.compression",)),
)
BY_NAME = {s.name: s for s in SERVICES}
NAMES = tuple(s.name for s in SERVICES)
CAN_MEMBERS = tuple(s.name for s in SERVICES if s.can_bus)
OPERATOR_TOPICS = (ESTOP, EVENTS)   # what operators and trial runners put on a rig

# In-process, at each instant the nodes step in this order (a message reaches the nodes after its
# sender at the same instant): the target's block is in the mirror driver's buffer when the bench
# plays it, the frame delivered at t is centroided at t, the command of t closes C_v at t.
STEP_ORDER = ("target", "bench", "camera", "controller", "servo")
# The velocity loop closes every physics tick between these two (gyro one way, drive the other):
# in-process the scheduler runs them fused where nothing else is due (rig.runners.scheduler.fuse).
FUSED_LOOP = ("bench", "servo", LINK_GYRO.name, LINK_DRIVE.name)
# Started producers-last (the recorder hears the first messages, the bench's clock runs before its
# followers look for it); stopped producers-first (the servo commands its motors safe before the
# bench stops, the recorder finishes its file last).
START_ORDER = ("recorder", "bench", "servo", "target", "camera", "controller")
STOP_ORDER = ("controller", "target", "camera", "servo", "bench", "recorder")


def services_for(cfg: TrialConfig, only: list[str] | None = None) -> list[str]:
    """The services ``cfg`` runs, in start order (``only``: a subset of them)."""
    names = [n for n in START_ORDER if BY_NAME[n].present(cfg)]
    return [n for n in names if only is None or n in only]


def in_process_nodes(d: RigDesign) -> list[Node]:
    """The nodes of one in-process trial, in :data:`STEP_ORDER`."""
    return [BY_NAME[n].node(d, False) for n in STEP_ORDER if BY_NAME[n].present(d.cfg)]


def service_node(d: RigDesign, name: str) -> Node:
    """The node the service ``name`` runs."""
    return BY_NAME[name].node(d, True)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and k != "params":
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = _plain(v)
    return out


def _plain(v):
    """A value as JSON gives it back (tuples as lists): a config that went over the wire compares
    equal to the same config in memory."""
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def _under(key: str, prefixes: tuple[str, ...]) -> bool:
    return any(key == p or key.startswith(p + ".") for p in prefixes)


def config_changes(name: str, running: dict, wanted: dict) -> tuple[list[str], list[str]]:
    """What a trial ``wanted`` (a config as a dict) changes for service ``name`` running ``running``:
    (keys it may set, keys it cannot), each as ``key: running -> wanted``."""
    spec = BY_NAME[name]
    a, b = _flat(running), _flat(wanted)
    diff = sorted(k for k in set(a) | set(b) if _under(k, spec.uses) and a.get(k) != b.get(k))
    fmt = [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in diff]
    ok = [f for k, f in zip(diff, fmt) if _under(k, spec.adjustable)]
    refused = [f for k, f in zip(diff, fmt) if not _under(k, spec.adjustable)]
    return ok, refused
