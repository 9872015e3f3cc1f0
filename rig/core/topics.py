"""Every topic of a rig, written down in one place.

A topic is ``<service>/<name>``. On Zenoh its key expression is ``rig/<rig-id>/<service>/<name>``
(:func:`key`, the one place the key scheme is written; a service's liveliness token is
:func:`liveliness_key`); in MCAP its channel is ``/<service>/<name>``. Topics marked ``link`` are the in-process stand-ins
for CAN-level links between the bench and the servo/target drivers (plain tuples, one sample per
physics tick); they are not messages of the schema and are logged through the blocks their
consumers publish.
"""

from __future__ import annotations

from dataclasses import dataclass

from rig.core import messages as m


@dataclass(frozen=True)
class Topic:
    name: str
    cls: type | None
    doc: str

    @property
    def link(self) -> bool:
        return self.cls is None

    @property
    def channel(self) -> str:
        return "/" + self.name


CAMERA_FRAME = Topic("camera/frame", m.CameraFrame, "camera frames (full or cropped) from the camera driver")
BORESIGHT = Topic("camera/boresight", m.BoresightError, "boresight error per frame (centroid, status)")
VELOCITY_CMD = Topic("controller/velocity_cmd", m.VelocityCommand, "velocity command to the servo")
TELEMETRY = Topic("controller/telemetry", m.ControllerTelemetryBlock, "controller internals, blocks")
GYRO = Topic("servo/gyro", m.GyroRateBlock, "gyro rate the velocity loop used, blocks")
MOTOR = Topic("servo/motor", m.MotorCommandBlock, "motor drive and velocity command, blocks")
SERVO_STATE = Topic("servo/state", m.ServoState, "the servo's drive on change: cut (and why) or driving again")
TARGET = Topic("target/setpoint", m.TargetSetpointBlock, "commanded target trajectory, blocks")
TRUTH = Topic("bench/truth", m.BenchTruthBlock, "true target and mirror angles (virtual bench only)")
ADAPTATION = Topic("controller/adaptation", m.AdaptationBlock, "blend controller: weights, delay estimate, gains")
EVENTS = Topic("trial/events", m.TrialEvent, "trial start/stop and notes")
FAULTS = Topic("rig/faults", m.Fault, "faults and counted rejections of every service")
STATUS = Topic("rig/status", m.ServiceStatus, "per-service heartbeat: rate, jitter, latency, counters (1 Hz)")
RAW_FRAMES = Topic("bench/frames", m.CameraFrame, "virtual camera driver stream: full frames from the bench")
ESTOP = Topic("servo/estop", m.TrialEvent, "emergency stop: text 'stop' latches the servo at zero, 'reset' releases")
CLOCK = Topic("bench/clock", m.BenchClock, "the virtual bench's time (services.clock = 'bench'), every bench wake-up")
RECORDER_CONTROL = "recorder/control"   # queryable: start / stop / info (not a message topic)

LINK_GYRO = Topic("link/gyro", None, "bench -> servo: (rate_x, rate_y) measured by the gyro")
LINK_DRIVE = Topic("link/drive", None, "servo -> bench: (drive_x, drive_y)")
LINK_TARGET = Topic("link/target", None, "target -> bench: a TargetSetpointBlock for the target-mirror driver")
LINK_FRAME = Topic("link/frame", None, "camera driver -> camera node: a RawFrame (image and timing)")
LINK_MOTOR = Topic("link/motor_status", None, "motor driver -> servo: its state on change (Status_MotorDriver "
                   "0x702): 0 following, else a MotorState code (rig.nodes.motor)")

# Per-sample scalar channels derived from the blocks where messages are logged (rig/logs/plot.py):
# in the MCAP and the live view only, never on the wire (the blocks are the data).
PLOT_ERROR = Topic("plot/true_error", m.PlotSample, "true error R - Y per axis (rad), one message per sample")
PLOT_TARGET = Topic("plot/target", m.PlotSample, "true target angle R per axis (rad)")
PLOT_MIRROR = Topic("plot/mirror", m.PlotSample, "tracking-mirror angle Y per axis (rad)")
PLOT_PREDICTION = Topic("plot/prediction", m.PlotSample, "Kalman prediction rhat of the target per axis (rad)")
PLOT_DRIVE = Topic("plot/drive", m.PlotSample, "motor drive per axis (drive units)")
PLOT = (PLOT_ERROR, PLOT_TARGET, PLOT_MIRROR, PLOT_PREDICTION, PLOT_DRIVE)

ALL = (CAMERA_FRAME, BORESIGHT, VELOCITY_CMD, TELEMETRY, GYRO, MOTOR, TARGET, TRUTH, EVENTS, FAULTS, SERVO_STATE,
       ADAPTATION)
BY_NAME = {t.name: t for t in ALL}
# Topics that exist on the wire of a distributed rig only (the in-process trial has no services).
WIRE_ONLY = (STATUS, RAW_FRAMES, ESTOP, CLOCK)
WIRE = {t.name: t for t in ALL + WIRE_ONLY}


# Control-path topics go first in Zenoh's queues; camera frames (300 KB each) last, from a
# background thread (they must never back-pressure the control tick).
REALTIME = frozenset({BORESIGHT.name, VELOCITY_CMD.name, ESTOP.name, EVENTS.name})
BULK = frozenset({CAMERA_FRAME.name, RAW_FRAMES.name})


def prefix(rig_id: str) -> str:
    """Every key of rig ``rig_id`` starts with this."""
    return f"rig/{rig_id}/"


# Topics every service publishes (its faults, its heartbeat): on the wire each sender has its own
# key under the topic, rig/<rig-id>/rig/status/<service>, so that an access-control list can let
# each service write only its own (deploy/zenoh/router.json5); in MCAP they are one channel.
SHARED = frozenset({FAULTS.name, STATUS.name})


def key(rig_id: str, topic: "Topic | str", sender: str | None = None) -> str:
    """The Zenoh key of ``topic`` (a Topic or its name, or ``RECORDER_CONTROL``) on rig ``rig_id``.

    A shared topic's key names its ``sender``; without one it is the key expression of every
    sender's (what a subscriber wants; Zenoh refuses to publish on it)."""
    name = topic.name if isinstance(topic, Topic) else topic
    if name in SHARED:
        return f"{prefix(rig_id)}{name}/{sender or '*'}"
    return prefix(rig_id) + name


def liveliness_key(rig_id: str, service: str = "*") -> str:
    """The liveliness token of ``service`` of rig ``rig_id`` (``*``: every service's)."""
    return prefix(rig_id) + service


def service_of_token(token_key: str) -> str:
    """The service a liveliness token key names."""
    return token_key.rsplit("/", 1)[-1]


def topic_of_key(k: str, rig_id: str) -> Topic | None:
    """The topic of a Zenoh key ``rig/<rig-id>/<service>/<name>`` (a shared topic's with its
    sender after it), or None."""
    p = prefix(rig_id)
    if not k.startswith(p):
        return None
    name = k[len(p):]
    topic = WIRE.get(name)
    if topic is None:
        head, _, sender = name.rpartition("/")
        topic = WIRE.get(head) if head in SHARED and sender and "*" not in sender else None
    elif name in SHARED:
        return None        # a shared topic is never published without its sender
    return topic
