"""The one message schema of pts-rig: wire (Zenoh) and log (MCAP) share these bytes.

Every message is a protobuf message whose descriptor is built here, in Python, from
a compact field table (no protoc step). The serialized bytes a node publishes are
the bytes the recorder writes, and the MCAP channel carries the FileDescriptorSet
of the message, so Foxglove and ``mcap`` readers decode them without this package.

Every message has a ``header`` (sample time in integer ns, sequence number, source).
Camera frames are ``foxglove.RawImage`` (same field names and numbers as Foxglove's
schema) with the rig header and ROI offset as extra fields: Foxglove's image panel
shows them and any decoder holding the official schema skips the extras.

kHz streams (gyro rate, motor drive, target setpoint, controller telemetry, bench
truth) travel as *blocks*: ``t0_ns``, ``dt_ns`` and packed arrays of samples, the way
sensor drivers batch data, so a 5 kHz stream costs 50 messages per second, not 5000.

Decoding untrusted bytes goes through :func:`decode`, which raises exactly one
exception type, :class:`DecodeError`, for anything malformed.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, Iterable

from google.protobuf import (
    descriptor_pb2,
    descriptor_pool,
    message_factory,
    timestamp_pb2,
)
from google.protobuf.message import DecodeError as _PbDecodeError
from google.protobuf.message import Message

_F = descriptor_pb2.FieldDescriptorProto

# Field-table shorthand: (name, number, type, label, type_name)
_DOUBLE, _INT64, _UINT64, _UINT32, _STRING, _BYTES, _BOOL, _FIXED32, _MSG, _ENUM = (
    _F.TYPE_DOUBLE, _F.TYPE_INT64, _F.TYPE_UINT64, _F.TYPE_UINT32, _F.TYPE_STRING,
    _F.TYPE_BYTES, _F.TYPE_BOOL, _F.TYPE_FIXED32, _F.TYPE_MESSAGE, _F.TYPE_ENUM,
)
_ONE, _REP = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED


class SpotStatus(enum.IntEnum):
    """Why a boresight error is (or is not) usable (the centroiding's verdict, rig.vision.centroid)."""

    OK = 0
    NO_SPOT = 1
    SATURATED = 2
    MULTIPLE_BLOBS = 3
    EDGE = 4            # the spot touches the frame border (or is larger than the window): biased centroid
    BAD_FRAME = 5       # not a non-empty 2-D uint8/uint16 array, or ROI off the frame


class EventKind(enum.IntEnum):
    TRIAL_START = 0
    TRIAL_STOP = 1      # json: the trial's verdict (rig.runners.verdict)
    INFO = 2
    WARNING = 3
    FAULT_START = 4     # an injected fault begins (json: the fault, rig.core.faultplan)
    FAULT_END = 5       # ... and ends


class CommandState(enum.IntEnum):
    """What a velocity command is worth (the controller's state when it computed it)."""

    TRACKING = 0        # from fresh frames (or coasting through one missing frame)
    LOST = 1            # no usable frame within the timeout: ramped to zero, the servo holds, then cuts


class DriveState(enum.IntEnum):
    """The servo's drive: driving, or cut (zero drive, C_v at rest) for a reason."""

    DRIVING = 0
    CUT = 1         # the servo cannot drive (gyro, motor driver, e-stop, a gap): the loop is open
    STANDBY = 2     # no tracking command for the hold time: the next tracking command re-arms it


class Severity(enum.IntEnum):
    INFO = 0
    WARNING = 1
    ERROR = 2
    FATAL = 3


def _hdr() -> tuple:
    return ("header", 1, _MSG, _ONE, ".rig.Header")


def _block(*signals: str) -> list[tuple]:
    """A block of uniformly sampled signals: t0, dt and one packed array per signal."""
    fields = [_hdr(), ("t0_ns", 2, _INT64, _ONE, None), ("dt_ns", 3, _INT64, _ONE, None)]
    fields += [(name, 10 + i, _DOUBLE, _REP, None) for i, name in enumerate(signals)]
    return fields


# Per-axis block signals, named once so that nodes, analysis and schema agree.
GYRO_SIGNALS = ("rate_x", "rate_y")
MOTOR_SIGNALS = ("drive_x", "drive_y", "vcmd_x", "vcmd_y")
TARGET_SIGNALS = ("x", "y")
TRUTH_SIGNALS = ("target_x", "target_y", "mirror_x", "mirror_y")
# The drive the motor driver applied to the coils over the tick that ends at the sample (after its
# command watchdog, its drive limit and the limit switch): what the motor did, whoever commanded it.
# Optional signals: logs written before they existed lack them (their arrays are empty).
TRUTH_OPTIONAL = ("drive_x", "drive_y")
TELEMETRY_SIGNALS = (
    "u_x", "u_y",            # velocity command sent (rad/s)
    "ym_x", "ym_y",          # Smith-predictor model output y_m = (1/s) u (rad)
    "ymd_x", "ymd_y",        # delayed model output y_m(t - tau_m) (rad)
    "e_x", "e_y",            # boresight error held since the last frame (rad)
    "r_x", "r_y",            # reconstructed past trajectory r = e + y_m(t - tau_m) (rad)
    "rhat_x", "rhat_y",      # Kalman prediction of the current target position (rad)
    "vhat_x", "vhat_y",      # velocity fed forward before F (rad/s)
    "ff_x", "ff_y",          # velocity feedforward after F (rad/s)
)
# The blend controller's adaptation, one sample per frame (docs/beyond.md).
ADAPTATION_SIGNALS = (
    "w1_x", "w1_y",          # weight of the prediction's position correction
    "w2_x", "w2_y",          # weight of the predicted velocity fed forward
    "tau_hat",               # delay estimate (s; the model delay when not identified)
    "tau_m",                 # model delay in use (s): follows tau_hat at a bounded rate
    "cp",                    # core gain in use (1/s): re-tuned with the model delay
)

_RIG_MESSAGES: dict[str, list[tuple]] = {
    "Header": [
        ("stamp_ns", 1, _INT64, _ONE, None),   # sample time (exposure time for frames)
        ("seq", 2, _UINT64, _ONE, None),
        ("source", 3, _STRING, _ONE, None),
    ],
    "BoresightError": [
        _hdr(),
        ("ex", 2, _DOUBLE, _ONE, None),           # rad, line-of-sight error x (target - mirror)
        ("ey", 3, _DOUBLE, _ONE, None),
        ("cx", 4, _DOUBLE, _ONE, None),           # px, spot centroid (full-frame coordinates)
        ("cy", 5, _DOUBLE, _ONE, None),
        ("status", 6, _ENUM, _ONE, ".rig.SpotStatus"),
        ("peak_dn", 7, _DOUBLE, _ONE, None),
        ("frame_seq", 8, _UINT64, _ONE, None),
        ("available_ns", 9, _INT64, _ONE, None),  # when the frame reached the camera node
    ],
    "VelocityCommand": [
        _hdr(),
        ("vx", 2, _DOUBLE, _ONE, None),           # rad/s
        ("vy", 3, _DOUBLE, _ONE, None),
        ("frame_seq", 4, _UINT64, _ONE, None),    # the latest frame this command used
        ("frame_available_ns", 5, _INT64, _ONE, None),  # when that frame reached the camera node
        ("state", 6, _ENUM, _ONE, ".rig.CommandState"),   # unset (TRACKING) in a healthy loop
    ],
    "GyroRateBlock": _block(*GYRO_SIGNALS),
    "MotorCommandBlock": _block(*MOTOR_SIGNALS),
    "TargetSetpointBlock": _block(*TARGET_SIGNALS),
    "ControllerTelemetryBlock": _block(*TELEMETRY_SIGNALS),
    "BenchTruthBlock": _block(*TRUTH_SIGNALS, *TRUTH_OPTIONAL),
    "AdaptationBlock": _block(*ADAPTATION_SIGNALS),
    "TrialEvent": [
        _hdr(),
        ("kind", 2, _ENUM, _ONE, ".rig.EventKind"),
        ("text", 3, _STRING, _ONE, None),
        ("json", 4, _STRING, _ONE, None),
    ],
    "ServiceStatus": [
        _hdr(),
        ("service", 2, _STRING, _ONE, None),
        ("rate_hz", 3, _DOUBLE, _ONE, None),          # achieved tick rate
        ("jitter_p50_us", 4, _DOUBLE, _ONE, None),    # tick start lateness vs schedule
        ("jitter_p99_us", 5, _DOUBLE, _ONE, None),
        ("latency_p50_us", 6, _DOUBLE, _ONE, None),   # input latency from message headers
        ("latency_p99_us", 7, _DOUBLE, _ONE, None),
        ("on_time", 8, _DOUBLE, _ONE, None),          # fraction of ticks on time
        ("received", 9, _UINT64, _ONE, None),
        ("sent", 10, _UINT64, _ONE, None),
        ("undecodable", 11, _UINT64, _ONE, None),
        ("rejected", 12, _UINT64, _ONE, None),
        ("uptime_s", 13, _DOUBLE, _ONE, None),
        ("state", 14, _STRING, _ONE, None),
        ("json", 15, _STRING, _ONE, None),            # service-specific counters
    ],
    "BenchClock": [
        _hdr(),                                   # stamp_ns: the virtual bench's time now
        ("wall_ns", 2, _INT64, _ONE, None),       # the bench's wall clock at that moment
        ("paused_ns", 3, _INT64, _ONE, None),     # total pause so far: wall = stamp + paused
        # The newest camera frame the bench exposed and the instant it becomes available to the
        # camera (lockstep "loop": the controller waits for it before stepping past that instant);
        # next_frame_ns = 0: none.
        ("next_frame_seq", 4, _UINT64, _ONE, None),
        ("next_frame_ns", 5, _INT64, _ONE, None),
        ("epoch", 6, _UINT64, _ONE, None),        # one per bench start: followers reset on a new one
        # No frame not announced yet becomes available before this instant (0: unknown).
        ("horizon_ns", 7, _INT64, _ONE, None),
        # Exact lockstep: the newest target setpoint instant the bench holds (-1: none yet), when
        # setpoints_known. A target whose newer setpoints the bench still lacks after a while sends
        # them again (they were lost on the way: the bench would otherwise wait for them for good).
        ("setpoints_known", 8, _BOOL, _ONE, None),
        ("setpoints_until_ns", 9, _INT64, _ONE, None),
    ],
    # One sample of a per-axis signal (true error, angles, prediction, drive), one message per
    # sample at a decimated rate: what Foxglove's Plot panel draws over time (it cannot draw the
    # arrays of a block). Derived from the blocks where they are logged (rig.logs.plot).
    "PlotSample": [
        _hdr(),                                   # stamp_ns: the sample's time
        ("x", 2, _DOUBLE, _ONE, None),
        ("y", 3, _DOUBLE, _ONE, None),
    ],
    "ServoState": [                               # on change only: a healthy loop sends none
        _hdr(),
        ("state", 2, _ENUM, _ONE, ".rig.DriveState"),
        ("reason", 3, _STRING, _ONE, None),       # why the drive is cut
    ],
    "Fault": [
        _hdr(),
        ("code", 2, _STRING, _ONE, None),         # machine-readable, e.g. "velocity_cmd_nan"
        ("severity", 3, _ENUM, _ONE, ".rig.Severity"),
        ("text", 4, _STRING, _ONE, None),
        ("count", 5, _UINT64, _ONE, None),        # how many times this code has fired
    ],
}

_RAW_IMAGE: list[tuple] = [
    # Foxglove's RawImage numbering, then the rig's own fields from 100 up.
    ("timestamp", 1, _MSG, _ONE, ".google.protobuf.Timestamp"),
    ("frame_id", 7, _STRING, _ONE, None),
    ("width", 2, _FIXED32, _ONE, None),
    ("height", 3, _FIXED32, _ONE, None),
    ("encoding", 4, _STRING, _ONE, None),
    ("step", 5, _FIXED32, _ONE, None),
    ("data", 6, _BYTES, _ONE, None),
    ("header", 100, _MSG, _ONE, ".rig.Header"),
    ("roi_x", 101, _UINT32, _ONE, None),         # offset of this (cropped) image in the sensor
    ("roi_y", 102, _UINT32, _ONE, None),
    ("sensor_width", 103, _UINT32, _ONE, None),
    ("sensor_height", 104, _UINT32, _ONE, None),
    ("exposure_ns", 105, _INT64, _ONE, None),
    # When the frame becomes available to the camera (the virtual bench sends frames ahead of that
    # instant, on its clock); 0: when it arrives.
    ("available_ns", 106, _INT64, _ONE, None),
]

_ENUMS = {"SpotStatus": SpotStatus, "EventKind": EventKind, "Severity": Severity, "CommandState": CommandState,
          "DriveState": DriveState}


def _message_proto(name: str, fields: Iterable[tuple]) -> descriptor_pb2.DescriptorProto:
    proto = descriptor_pb2.DescriptorProto(name=name)
    for fname, number, ftype, label, type_name in fields:
        field = proto.field.add(name=fname, number=number, type=ftype, label=label)
        if type_name:
            field.type_name = type_name
    return proto


def _build_files() -> tuple[descriptor_pb2.FileDescriptorProto, ...]:
    rig = descriptor_pb2.FileDescriptorProto(name="rig/messages.proto", package="rig", syntax="proto3")
    for ename, enum_cls in _ENUMS.items():
        e = rig.enum_type.add(name=ename)
        for member in enum_cls:
            e.value.add(name=f"{ename.upper()}_{member.name}", number=int(member))
    for mname, fields in _RIG_MESSAGES.items():
        rig.message_type.append(_message_proto(mname, fields))
    fox = descriptor_pb2.FileDescriptorProto(
        name="foxglove/RawImage.proto", package="foxglove", syntax="proto3",
        dependency=["google/protobuf/timestamp.proto", "rig/messages.proto"],
    )
    fox.message_type.append(_message_proto("RawImage", _RAW_IMAGE))
    ts = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts)
    return ts, rig, fox


_POOL = descriptor_pool.DescriptorPool()
_FILES = _build_files()
for _file in _FILES:
    _POOL.Add(_file)


def _cls(full_name: str) -> type[Message]:
    return message_factory.GetMessageClass(_POOL.FindMessageTypeByName(full_name))


Header = _cls("rig.Header")
BoresightError = _cls("rig.BoresightError")
VelocityCommand = _cls("rig.VelocityCommand")
GyroRateBlock = _cls("rig.GyroRateBlock")
MotorCommandBlock = _cls("rig.MotorCommandBlock")
TargetSetpointBlock = _cls("rig.TargetSetpointBlock")
ControllerTelemetryBlock = _cls("rig.ControllerTelemetryBlock")
BenchTruthBlock = _cls("rig.BenchTruthBlock")
AdaptationBlock = _cls("rig.AdaptationBlock")
TrialEvent = _cls("rig.TrialEvent")
Fault = _cls("rig.Fault")
ServoState = _cls("rig.ServoState")
ServiceStatus = _cls("rig.ServiceStatus")
BenchClock = _cls("rig.BenchClock")
PlotSample = _cls("rig.PlotSample")
CameraFrame = _cls("foxglove.RawImage")

MESSAGE_TYPES: tuple[type[Message], ...] = (
    BoresightError, VelocityCommand, GyroRateBlock, MotorCommandBlock, TargetSetpointBlock,
    ControllerTelemetryBlock, BenchTruthBlock, TrialEvent, Fault, CameraFrame, ServiceStatus, BenchClock, PlotSample,
    ServoState, AdaptationBlock,
)
_BY_NAME = {cls.DESCRIPTOR.full_name: cls for cls in MESSAGE_TYPES}

BLOCK_SIGNALS: dict[str, tuple[str, ...]] = {
    "rig.GyroRateBlock": GYRO_SIGNALS,
    "rig.MotorCommandBlock": MOTOR_SIGNALS,
    "rig.TargetSetpointBlock": TARGET_SIGNALS,
    "rig.ControllerTelemetryBlock": TELEMETRY_SIGNALS,
    "rig.BenchTruthBlock": TRUTH_SIGNALS,
    "rig.AdaptationBlock": ADAPTATION_SIGNALS,
}
# Signals a block may lack (empty arrays: a log from before they existed); when present, as long as the rest.
BLOCK_OPTIONAL: dict[str, tuple[str, ...]] = {"rig.BenchTruthBlock": TRUTH_OPTIONAL}


class DecodeError(ValueError):
    """A payload that is not a well-formed rig message of the expected type."""


def schema_name(cls_or_msg: Any) -> str:
    return cls_or_msg.DESCRIPTOR.full_name


def message_class(name: str) -> type[Message]:
    try:
        return _BY_NAME[name]
    except KeyError:
        raise DecodeError(f"unknown message type {name!r}") from None


def file_descriptor_set(cls: type[Message]) -> bytes:
    """Serialized FileDescriptorSet for ``cls`` (its file and dependencies), for MCAP schemas."""
    fds = descriptor_pb2.FileDescriptorSet()
    fds.file.extend(_FILES)  # three small files: including all keeps the set self-contained
    return fds.SerializeToString()


def file_descriptors() -> tuple[descriptor_pb2.FileDescriptorProto, ...]:
    """The schema's files (protobuf's timestamp, rig/messages.proto, foxglove/RawImage.proto)."""
    return _FILES


def header(stamp_ns: int, seq: int, source: str) -> Any:
    return Header(stamp_ns=stamp_ns, seq=seq, source=source)


def encode(msg: Message) -> bytes:
    return msg.SerializeToString()


def decode(cls_or_name: type[Message] | str, data: bytes | bytearray | memoryview) -> Message:
    """Parse ``data`` as ``cls_or_name``; raise :class:`DecodeError` if it is not one.

    Protobuf accepts many byte strings (an empty payload parses as an empty message),
    so a message also has to carry a header with a source to count as well-formed.
    """
    cls = message_class(cls_or_name) if isinstance(cls_or_name, str) else cls_or_name
    msg = cls()
    try:
        msg.ParseFromString(bytes(data))
    except (_PbDecodeError, RuntimeError, ValueError, TypeError) as exc:
        raise DecodeError(f"malformed {schema_name(cls)}: {exc}") from None
    if not msg.HasField("header") or not msg.header.source:
        raise DecodeError(f"malformed {schema_name(cls)}: no header")
    if msg.header.stamp_ns < 0:
        raise DecodeError(f"malformed {schema_name(cls)}: negative stamp {msg.header.stamp_ns}")
    if schema_name(cls) in BLOCK_SIGNALS:
        _check_block(msg)
    return msg


def _check_block(msg: Message) -> None:
    name = schema_name(msg)
    lengths = {len(getattr(msg, s)) for s in BLOCK_SIGNALS[name]}
    if len(lengths) != 1:
        raise DecodeError(f"malformed {name}: signal arrays of unequal length {sorted(lengths)}")
    n = next(iter(lengths))
    for s in BLOCK_OPTIONAL.get(name, ()):
        if len(getattr(msg, s)) not in (0, n):
            raise DecodeError(f"malformed {name}: optional signal {s} has {len(getattr(msg, s))} samples, not {n}")
    if msg.dt_ns <= 0:
        raise DecodeError(f"malformed {schema_name(msg)}: dt_ns={msg.dt_ns}")


def all_finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


@dataclass
class BlockBuilder:
    """Accumulates uniformly sampled signals and emits one block message per ``length`` samples."""

    cls: type[Message]
    source: str
    dt_ns: int
    length: int
    seq: int = 0

    def __post_init__(self) -> None:
        name = schema_name(self.cls)
        self.signals = BLOCK_SIGNALS[name] + BLOCK_OPTIONAL.get(name, ())   # a producer fills them all
        self._rows: list[tuple[float, ...]] = []   # one tuple per sample: one append per add()
        self._t0 = 0

    def add(self, t_ns: int, *values: float) -> Message | None:
        """Add one sample; returns a block when one is complete. A sample off the block's time grid
        (the producer skipped ahead after a stall) closes the block first, so that its sample times
        stay true; that block is returned and the sample starts the next one."""
        rows = self._rows
        if rows and t_ns != self._t0 + len(rows) * self.dt_ns:
            done = self.flush()
            self._t0 = t_ns
            self._rows.append(values)
            return done   # (length 1 never gets here: rows is empty after each add)
        if not rows:
            self._t0 = t_ns
        rows.append(values)
        if len(rows) >= self.length:
            return self.flush()
        return None

    def extend(self, t0_ns: int, rows: list) -> list[tuple[int, Message]]:
        """Add the samples ``rows`` (each a sequence of the signals' values), the first at ``t0_ns``
        and the next on the block's time grid: what :meth:`add` of each in turn does, in one call.
        Returns ``(index of the sample that completed it, block)`` for each block completed."""
        have = self._rows
        if have and t0_ns != self._t0 + len(have) * self.dt_ns:   # off the grid: one by one
            done = ((k, self.add(t0_ns + k * self.dt_ns, *row)) for k, row in enumerate(rows))
            return [(k, b) for k, b in done if b is not None]
        done = []
        i, n = 0, len(rows)
        while i < n:
            if not self._rows:
                self._t0 = t0_ns + i * self.dt_ns
            take = min(self.length - len(self._rows), n - i)
            self._rows.extend(rows[i:i + take])
            i += take
            if len(self._rows) >= self.length:
                done.append((i - 1, self.flush()))
        return done

    def flush(self) -> Message | None:
        if not self._rows:
            return None
        msg = self.cls(header=Header(stamp_ns=self._t0, seq=self.seq, source=self.source),
                       t0_ns=self._t0, dt_ns=self.dt_ns)
        for name, column in zip(self.signals, zip(*self._rows)):
            getattr(msg, name).extend(column)
        self.seq += 1
        self._rows = []
        return msg
