"""Encode and decode the rig's CAN frames with the shipped DBC (``drivers/can/pts.dbc``).

The database is classic CAN 2.0A: 11-bit ids, every frame 8 bytes, little-endian signals, and a
rolling 8-bit ``counter`` (0..255, +1 per frame, wraps) in byte 7 of every message.

==========  ====================  =========================  =======================================
id          message               sender -> receiver          signals (type, factor, physical range)
==========  ====================  =========================  =======================================
0x100       MotorCommand          servo -> motor drivers      drive_x, drive_y: int24, 2e-6, [-16, 16]
                                                              (dimensionless, limit +-10, ~1e-3
                                                              when tracking); enable: bit 0 of
                                                              byte 6 (flags byte)
0x110       GyroRate              gyro -> servo               rate_x, rate_y: int24, 1e-6 rad/s,
                                                              [-8.3, 8.3] rad/s; status: uint8 bits
0x120       TargetSetpoint        target -> target mirror     x, y: int24, 1e-7 rad, [-0.83, 0.83] rad
0x130       MirrorAngle           bench -> servo (optional)   angle_x, angle_y: as TargetSetpoint
0x700+node  Status_<node>         node -> anyone              code: uint16, count: uint16,
                                                              severity: uint8 0..3 (info, warning,
                                                              error, fatal)
==========  ====================  =========================  =======================================

Nodes (``NODE_IDS``): 1 Servo, 2 MotorDriver, 3 Gyro, 4 Target, 5 TargetMirror, 6 Bench. The node
is in the frame id (not a signal) because two nodes sending one id would collide on a real bus.

Each physical range lies strictly inside its raw range (e.g. raw int24 reaches +-8.388607 rad/s,
the range is +-8.3), so a decoded value outside the range means a corrupt or foreign frame.

:class:`CanCodec` never wraps or clips: NaN, infinities, out-of-range or non-integral values for
integer signals raise :class:`CanFrameError` on encode; unknown ids, wrong lengths, error and
remote frames, out-of-range raw values and repeated counters raise it on decode. Every refusal is
counted by reason (``rejected`` for received frames, ``encode_rejected`` for outgoing ones), and
counter gaps give ``lost_frames(name)``. A codec keeps per-message counter state, so use one
codec per sending/receiving context (it is not thread-safe).

Cost on this machine: encode ~4.5 us (can.Message included), decode ~2.7 us per frame. cantools
does the bit packing; the range checks here replace cantools' strict mode, which alone costs
~3.5 us more per encode and misses NaN.
"""

from __future__ import annotations

import collections
import functools
import importlib.resources
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import can
import cantools
import cantools.database

__all__ = [
    "CanCodec",
    "CanFrameError",
    "NODE_IDS",
    "STATUS_BASE_ID",
    "SEVERITY",
    "default_dbc_text",
]

#: Status/fault frame id of node ``n`` is ``STATUS_BASE_ID + n``.
STATUS_BASE_ID = 0x700
#: Node ids used in the Status_<node> frame ids.
NODE_IDS: dict[str, int] = {
    "Servo": 1,
    "MotorDriver": 2,
    "Gyro": 3,
    "Target": 4,
    "TargetMirror": 5,
    "Bench": 6,
}
#: Meaning of the ``severity`` signal of the Status frames.
SEVERITY: dict[int, str] = {0: "info", 1: "warning", 2: "error", 3: "fatal"}

COUNTER = "counter"


class CanFrameError(ValueError):
    """A frame or a value the codec refuses; ``reason`` is the short key it was counted under."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class RepeatedFrame(CanFrameError):
    """A frame repeating the previous one's counter on a message the receiver takes repeats of
    (:attr:`CanCodec.repeats_ok`): a retransmission, not a fault. Not counted as a rejection."""

    def __init__(self, name: str, counter: int) -> None:
        super().__init__("repeated_counter", f"{name} counter {counter} repeated (a retransmission)")
        self.name = name
        self.counter = counter


@dataclass(frozen=True, slots=True)
class _SignalSpec:
    name: str
    minimum: float
    maximum: float
    # Decoded values are compared with half an LSB of slack so that a value sitting exactly on
    # the bound (8.3 -> raw 8300000 -> 8.300000000000001) is not refused for float rounding.
    lo: float
    hi: float
    integral: bool
    choices: dict[str, int]


@dataclass(frozen=True, slots=True)
class _MessageSpec:
    name: str
    frame_id: int
    length: int
    message: cantools.database.Message
    signals: dict[str, _SignalSpec]
    has_counter: bool


def default_dbc_text() -> str:
    """The DBC shipped as package data (``drivers/can/pts.dbc``)."""
    return importlib.resources.files("drivers.can").joinpath("pts.dbc").read_text(encoding="utf-8")


@functools.lru_cache(maxsize=8)
def _load_database(path: str | None) -> cantools.database.Database:
    # Parsing takes tens of ms; several codecs in one process share one read-only database.
    text = default_dbc_text() if path is None else Path(path).read_text(encoding="utf-8")
    db = cantools.database.load_string(text, database_format="dbc", strict=True)
    if not isinstance(db, cantools.database.Database):
        raise TypeError(f"{path or 'pts.dbc'} is not a CAN database")
    return db


def _raw_bounds(sig: cantools.database.Signal) -> tuple[int, int]:
    if sig.is_signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


def _signal_spec(msg: cantools.database.Message, sig: cantools.database.Signal) -> _SignalSpec:
    if sig.is_float:
        raise ValueError(f"{msg.name}.{sig.name}: float signals are not supported")
    if sig.is_multiplexer or sig.multiplexer_ids:
        raise ValueError(f"{msg.name}.{sig.name}: multiplexed signals are not supported")
    raw_lo, raw_hi = _raw_bounds(sig)
    phys_a = raw_lo * sig.scale + sig.offset
    phys_b = raw_hi * sig.scale + sig.offset
    raw_min_phys, raw_max_phys = min(phys_a, phys_b), max(phys_a, phys_b)
    minimum = raw_min_phys if sig.minimum is None else float(sig.minimum)
    maximum = raw_max_phys if sig.maximum is None else float(sig.maximum)
    # Encoding skips cantools' strict mode (it costs ~3.5 us); that is only safe if every value
    # that passes our range check also fits the raw field, so check the DBC once here.
    half = 0.5 * abs(sig.scale)
    if minimum < raw_min_phys - half or maximum > raw_max_phys + half:
        raise ValueError(
            f"{msg.name}.{sig.name}: range [{minimum}, {maximum}] exceeds the raw field "
            f"[{raw_min_phys}, {raw_max_phys}]; values would wrap"
        )
    choices = {str(v): int(k) for k, v in (sig.choices or {}).items()}
    integral = sig.scale == 1 and sig.offset == 0
    return _SignalSpec(sig.name, minimum, maximum, minimum - half, maximum + half, integral, choices)


class CanCodec:
    """Encode/decode the rig's frames with range checks, rolling counters and loss counts.

    ``dbc_path`` overrides the shipped ``pts.dbc`` (same rules: classic frames, no multiplexing).
    ``reject_repeated``: refuse a frame whose counter equals the previous one of that message
    (a stuck or replaying sender), as AUTOSAR E2E does; on by default.
    """

    def __init__(self, dbc_path: str | os.PathLike[str] | None = None, *, reject_repeated: bool = True) -> None:
        self.database = _load_database(None if dbc_path is None else os.fspath(dbc_path))
        self.reject_repeated = reject_repeated
        # Messages whose sender retransmits an unanswered frame (exact lockstep): a repeat is
        # raised as RepeatedFrame and counted in `repeated`, not as a rejection.
        self.repeats_ok: set[str] = set()
        self.repeated: collections.Counter[str] = collections.Counter()
        self._by_name: dict[str, _MessageSpec] = {}
        # Keyed by (arbitration id, is_extended) so that an extended frame never aliases a
        # standard one with the same number.
        self._by_id: dict[tuple[int, bool], _MessageSpec] = {}
        for m in self.database.messages:
            if m.is_fd or m.length > 8:
                raise ValueError(f"{m.name}: only classic CAN frames (<= 8 bytes) are supported")
            spec = _MessageSpec(
                name=m.name,
                frame_id=m.frame_id,
                length=m.length,
                message=m,
                signals={s.name: _signal_spec(m, s) for s in m.signals},
                has_counter=any(s.name == COUNTER for s in m.signals),
            )
            self._by_name[m.name] = spec
            self._by_id[(m.frame_id, bool(m.is_extended_frame))] = spec
        self._tx_counter: dict[str, int] = {}
        self._rx_counter: dict[str, int] = {}
        #: Received frames refused by :meth:`decode`, by reason.
        self.rejected: collections.Counter[str] = collections.Counter()
        #: Values refused by :meth:`encode`, by reason.
        self.encode_rejected: collections.Counter[str] = collections.Counter()
        #: Frames decoded, by message name.
        self.received: collections.Counter[str] = collections.Counter()
        #: Frames encoded, by message name.
        self.sent: collections.Counter[str] = collections.Counter()
        #: Frames missing according to counter gaps, by message name.
        self.lost: collections.Counter[str] = collections.Counter()

    # ---------------------------------------------------------------- lookup

    @property
    def names(self) -> tuple[str, ...]:
        """Message names in the database."""
        return tuple(self._by_name)

    def frame_id(self, name: str) -> int:
        """Arbitration id of message ``name``."""
        return self._spec(name).frame_id

    def signal_names(self, name: str) -> tuple[str, ...]:
        """Signal names of message ``name`` (``counter`` included)."""
        return tuple(self._spec(name).signals)

    def signal_range(self, name: str, signal: str) -> tuple[float, float]:
        """Physical (minimum, maximum) of ``signal`` in message ``name``."""
        s = self._spec(name).signals[signal]
        return s.minimum, s.maximum

    def _spec(self, name: str) -> _MessageSpec:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"unknown CAN message {name!r}; known: {', '.join(self._by_name)}") from None

    # ---------------------------------------------------------------- encode

    def _refuse_encode(self, reason: str, detail: str) -> CanFrameError:
        self.encode_rejected[reason] += 1
        return CanFrameError(reason, detail)

    def encode(self, name: str, /, **signals: float | int | str) -> can.Message:
        """Frame ``name`` with the given physical values; ``counter`` is filled in unless given.

        Raises :class:`CanFrameError` (reason ``unknown_message``, ``unknown_signal``,
        ``missing_signal``, ``not_finite``, ``out_of_range``, ``not_integer``, ``bad_type``);
        nothing is clipped or wrapped.
        """
        spec = self._by_name.get(name)
        if spec is None:
            raise self._refuse_encode("unknown_message", f"{name!r} is not in the database")
        sigspecs = spec.signals
        if spec.has_counter and COUNTER not in signals:
            signals[COUNTER] = self._tx_counter.get(name, 0)
        for key, value in signals.items():
            s = sigspecs.get(key)
            if s is None:
                raise self._refuse_encode("unknown_signal", f"{name} has no signal {key!r}")
            if isinstance(value, str):
                if value not in s.choices:
                    raise self._refuse_encode("bad_type", f"{name}.{key}={value!r} is not a named value")
                value = s.choices[value]
                signals[key] = value
            elif value.__class__ is not int and value.__class__ is not float:
                # bool, numpy scalars, ...: accept numbers, refuse the rest.
                try:
                    value = float(value)
                except (TypeError, ValueError):
                    raise self._refuse_encode("bad_type", f"{name}.{key}={value!r} is not a number") from None
                signals[key] = value
            if not (s.minimum <= value <= s.maximum):
                # NaN fails every comparison and lands here too.
                if value != value or value in (math.inf, -math.inf):
                    raise self._refuse_encode("not_finite", f"{name}.{key}={value!r}")
                raise self._refuse_encode(
                    "out_of_range", f"{name}.{key}={value!r} outside [{s.minimum}, {s.maximum}]"
                )
            if s.integral and value != int(value):
                raise self._refuse_encode("not_integer", f"{name}.{key}={value!r} must be an integer")
        if len(signals) != len(sigspecs):
            missing = sorted(set(sigspecs) - set(signals))
            raise self._refuse_encode("missing_signal", f"{name} needs {', '.join(missing)}")
        data = spec.message.encode(signals, scaling=True, padding=False, strict=False)
        if spec.has_counter:
            self._tx_counter[name] = (int(signals[COUNTER]) + 1) & 0xFF
        self.sent[name] += 1
        return can.Message(
            timestamp=time.time(),
            arbitration_id=spec.frame_id,
            is_extended_id=bool(spec.message.is_extended_frame),
            dlc=spec.length,
            data=data,
        )

    # ---------------------------------------------------------------- decode

    def _refuse(self, reason: str, detail: str) -> CanFrameError:
        self.rejected[reason] += 1
        return CanFrameError(reason, detail)

    def standard_ids(self) -> set[int]:
        """The standard (11-bit) ids the database defines."""
        return {fid for fid, ext in self._by_id if not ext}

    def name_of(self, msg: can.Message) -> str | None:
        """The database message name of a frame's id (None if unknown), without decoding it."""
        spec = self._by_id.get((msg.arbitration_id, msg.is_extended_id))
        return spec.name if spec is not None else None

    def decode(self, msg: can.Message) -> tuple[str, dict[str, float | int]]:
        """``(message name, {signal: physical value})`` of a received frame.

        Raises :class:`CanFrameError`, counted in ``rejected`` under its reason:
        ``error_frame``, ``remote_frame``, ``fd_frame``, ``unknown_id``, ``bad_dlc``,
        ``out_of_range``, ``repeated_counter``.
        """
        if msg.is_error_frame:
            raise self._refuse("error_frame", f"error frame id=0x{msg.arbitration_id:X}")
        if msg.is_remote_frame:
            raise self._refuse("remote_frame", f"remote frame id=0x{msg.arbitration_id:X}")
        if msg.is_fd:
            raise self._refuse("fd_frame", f"CAN FD frame id=0x{msg.arbitration_id:X} on a classic database")
        spec = self._by_id.get((msg.arbitration_id, msg.is_extended_id))
        if spec is None:
            raise self._refuse("unknown_id", f"id=0x{msg.arbitration_id:X} extended={msg.is_extended_id}")
        data = msg.data
        if len(data) != spec.length or msg.dlc != spec.length:
            raise self._refuse(
                "bad_dlc", f"{spec.name} needs {spec.length} bytes, got dlc={msg.dlc} len={len(data)}"
            )
        values = spec.message.decode(bytes(data), decode_choices=False, scaling=True)
        sigspecs = spec.signals
        for key, value in values.items():
            s = sigspecs[key]
            if not (s.lo <= value <= s.hi):
                raise self._refuse(
                    "out_of_range", f"{spec.name}.{key}={value!r} outside [{s.minimum}, {s.maximum}]"
                )
        if spec.has_counter:
            c = int(values[COUNTER])
            last = self._rx_counter.get(spec.name)
            if last is not None:
                gap = (c - last - 1) & 0xFF
                if gap == 0xFF:  # same counter as the previous frame
                    if spec.name in self.repeats_ok:
                        self.repeated[spec.name] += 1
                        raise RepeatedFrame(spec.name, c)
                    if self.reject_repeated:
                        raise self._refuse("repeated_counter", f"{spec.name} counter {c} repeated")
                elif gap:
                    self.lost[spec.name] += gap
            self._rx_counter[spec.name] = c
        self.received[spec.name] += 1
        return spec.name, values

    # ---------------------------------------------------------------- accounting

    def lost_frames(self, name: str) -> int:
        """Frames of ``name`` missing between the received ones (from counter gaps, mod 256)."""
        self._spec(name)
        return self.lost[name]

    @property
    def counters(self) -> collections.Counter[str]:
        """Everything counted, flat, for a service's status report.

        Keys: ``rx.<name>``, ``tx.<name>``, ``lost.<name>``, ``rejected.<reason>``,
        ``encode_rejected.<reason>``.
        """
        out: collections.Counter[str] = collections.Counter()
        for prefix, counter in (
            ("rx", self.received),
            ("tx", self.sent),
            ("lost", self.lost),
            ("rejected", self.rejected),
            ("encode_rejected", self.encode_rejected),
        ):
            for key, n in counter.items():
                out[f"{prefix}.{key}"] = n
        return out

    def reset_counters(self) -> None:
        """Forget counts and counter history (e.g. when a trial starts)."""
        for c in (self.rejected, self.encode_rejected, self.received, self.sent, self.lost):
            c.clear()
        self._tx_counter.clear()
        self._rx_counter.clear()
