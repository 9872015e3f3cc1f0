"""Every topic of a rig, written down in one place.

A topic is ``<service>/<name>``. On Zenoh its key expression is ``rig/<rig-id>/<service>/<name>``;
in MCAP its channel is ``/<service>/<name>``. Topics marked ``link`` are the in-process stand-ins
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

    def key(self, rig_id: str) -> str:
        return f"rig/{rig_id}/{self.name}"

    @property
    def channel(self) -> str:
        return "/" + self.name


CAMERA_FRAME = Topic("camera/frame", m.CameraFrame, "camera frames (full or cropped) from the camera driver")
BORESIGHT = Topic("camera/boresight", m.BoresightError, "boresight error per frame (centroid, status)")
VELOCITY_CMD = Topic("controller/velocity_cmd", m.VelocityCommand, "velocity command to the servo")
TELEMETRY = Topic("controller/telemetry", m.ControllerTelemetryBlock, "controller internals, blocks")
GYRO = Topic("servo/gyro", m.GyroRateBlock, "gyro rate the velocity loop used, blocks")
MOTOR = Topic("servo/motor", m.MotorCommandBlock, "motor drive and velocity command, blocks")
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

ALL = (CAMERA_FRAME, BORESIGHT, VELOCITY_CMD, TELEMETRY, GYRO, MOTOR, TARGET, TRUTH, EVENTS, FAULTS, ADAPTATION)
BY_NAME = {t.name: t for t in ALL}
# Topics that exist on the wire of a distributed rig only (the in-process trial has no services).
WIRE_ONLY = (STATUS, RAW_FRAMES, ESTOP, CLOCK)
WIRE = {t.name: t for t in ALL + WIRE_ONLY}


def topic_of_key(key: str, rig_id: str) -> Topic | None:
    """The topic of a Zenoh key ``rig/<rig-id>/<service>/<name>``, or None."""
    prefix = f"rig/{rig_id}/"
    return WIRE.get(key[len(prefix):]) if key.startswith(prefix) else None
