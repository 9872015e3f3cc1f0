"""CanCodec: DBC round trips, range/NaN refusal, decode rejections by reason, counters, resolution."""

from __future__ import annotations

import math
import random

import can
import pytest

from drivers.can.codec import (
    NODE_IDS,
    STATUS_BASE_ID,
    CanCodec,
    CanFrameError,
    default_dbc_text,
)

EXPECTED_IDS = {
    "MotorCommand": 0x100,
    "GyroRate": 0x110,
    "TargetSetpoint": 0x120,
    "MirrorAngle": 0x130,
    **{f"Status_{node}": STATUS_BASE_ID + n for node, n in NODE_IDS.items()},
}

# Representative physical values per message, bounds included.
SAMPLES: dict[str, list[dict[str, float | int]]] = {
    "MotorCommand": [
        {"drive_x": 0.0, "drive_y": 0.0, "enable": 0},
        {"drive_x": 9.87654, "drive_y": -3.21, "enable": 1},
        {"drive_x": 16.0, "drive_y": -16.0, "enable": 1},
    ],
    "GyroRate": [
        {"rate_x": 0.0, "rate_y": 0.0, "status": 0},
        {"rate_x": 1.2345674, "rate_y": -0.000001, "status": 5},
        {"rate_x": 8.3, "rate_y": -8.3, "status": 255},
    ],
    "TargetSetpoint": [
        {"x": 0.0, "y": 0.0},
        {"x": 1.234567e-3, "y": -0.5},
        {"x": 0.83, "y": -0.83},
    ],
    "MirrorAngle": [
        {"angle_x": 2e-7, "angle_y": -0.1234567},
        {"angle_x": -0.83, "angle_y": 0.83},
    ],
    **{
        f"Status_{node}": [
            {"code": 0, "count": 0, "severity": 0},
            {"code": 65535, "count": 65535, "severity": 3},
            {"code": 0x1234, "count": 17, "severity": 2},
        ]
        for node in NODE_IDS
    },
}


@pytest.fixture
def codec() -> CanCodec:
    return CanCodec()


def _frame(arb_id: int, data: bytes, **kw) -> can.Message:
    return can.Message(arbitration_id=arb_id, data=data, is_extended_id=False, **kw)


def test_database_has_every_rig_message_at_its_documented_id(codec: CanCodec) -> None:
    assert {n: codec.frame_id(n) for n in codec.names} == EXPECTED_IDS


def test_every_message_has_a_counter_and_every_signal_a_range_and_comment(codec: CanCodec) -> None:
    for m in codec.database.messages:
        assert m.length == 8 and not m.is_extended_frame and not m.is_fd, m.name
        assert m.comment, m.name
        counter = m.get_signal_by_name("counter")
        assert (counter.length, counter.start, counter.is_signed) == (8, 56, False), m.name
        for s in m.signals:
            assert s.minimum is not None and s.maximum is not None, f"{m.name}.{s.name}"
            assert s.comment, f"{m.name}.{s.name} has no CM_"


def test_shipped_dbc_is_package_data() -> None:
    assert "BO_ 272 GyroRate: 8 Gyro" in default_dbc_text()


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_every_message_round_trips_within_half_an_lsb(codec: CanCodec, name: str) -> None:
    rx = CanCodec()
    spec = codec.database.get_message_by_name(name)
    for values in SAMPLES[name]:
        msg = codec.encode(name, **values)
        assert (msg.arbitration_id, msg.dlc, len(msg.data), msg.is_extended_id) == (EXPECTED_IDS[name], 8, 8, False)
        got_name, got = rx.decode(msg)
        assert got_name == name
        assert set(got) == set(values) | {"counter"}
        for key, want in values.items():
            lsb = spec.get_signal_by_name(key).scale
            assert abs(got[key] - want) <= 0.5 * lsb + 1e-12, (key, got[key], want)


def test_encode_fills_a_rolling_counter_per_message_that_wraps(codec: CanCodec) -> None:
    seen = [codec.decode(codec.encode("TargetSetpoint", x=0.0, y=0.0))[1]["counter"] for _ in range(300)]
    assert seen[:3] == [0, 1, 2]
    assert seen[255:258] == [255, 0, 1]
    # Another message keeps its own counter.
    assert codec.encode("MirrorAngle", angle_x=0.0, angle_y=0.0).data[7] == 0


def test_an_explicit_counter_is_used_and_the_sequence_continues_from_it(codec: CanCodec) -> None:
    assert codec.encode("GyroRate", rate_x=0, rate_y=0, status=0, counter=200).data[7] == 200
    assert codec.encode("GyroRate", rate_x=0, rate_y=0, status=0).data[7] == 201


@pytest.mark.parametrize(
    ("name", "values"),
    [
        ("MotorCommand", {"drive_x": 16.0006, "drive_y": 0.0, "enable": 1}),
        ("MotorCommand", {"drive_x": 0.0, "drive_y": -17.0, "enable": 1}),
        ("MotorCommand", {"drive_x": 0.0, "drive_y": 0.0, "enable": 2}),
        ("GyroRate", {"rate_x": 8.300001, "rate_y": 0.0, "status": 0}),
        ("GyroRate", {"rate_x": 0.0, "rate_y": -8.5, "status": 0}),
        ("TargetSetpoint", {"x": 0.8301, "y": 0.0}),
        ("MirrorAngle", {"angle_x": 0.0, "angle_y": -1.0}),
        ("Status_Gyro", {"code": 65536, "count": 0, "severity": 0}),
        ("Status_Servo", {"code": 1, "count": -1, "severity": 0}),
        ("Status_Bench", {"code": 1, "count": 1, "severity": 4}),
        ("GyroRate", {"rate_x": 0.0, "rate_y": 0.0, "status": 0, "counter": 256}),
    ],
)
def test_encode_refuses_out_of_range_values_instead_of_wrapping(codec: CanCodec, name: str, values: dict) -> None:
    with pytest.raises(CanFrameError) as exc:
        codec.encode(name, **values)
    assert exc.value.reason == "out_of_range"
    assert codec.encode_rejected["out_of_range"] == 1
    assert codec.sent[name] == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(("name", "key"), [("GyroRate", "rate_x"), ("MotorCommand", "drive_y"), ("TargetSetpoint", "x")])
def test_encode_refuses_nan_and_infinity(codec: CanCodec, name: str, key: str, bad: float) -> None:
    values = {k: 0 for k in codec.signal_names(name) if k != "counter"}
    values[key] = bad
    with pytest.raises(CanFrameError) as exc:
        codec.encode(name, **values)
    assert exc.value.reason == "not_finite"


def test_encode_refuses_numpy_nan_too(codec: CanCodec) -> None:
    np = pytest.importorskip("numpy")
    with pytest.raises(CanFrameError, match="not_finite"):
        codec.encode("GyroRate", rate_x=np.float64("nan"), rate_y=np.float32(0.5), status=0)
    _, got = CanCodec().decode(codec.encode("GyroRate", rate_x=np.float64(0.25), rate_y=np.float32(0.5), status=np.uint8(1)))
    assert (got["rate_x"], got["rate_y"], got["status"]) == (0.25, 0.5, 1)


@pytest.mark.parametrize(
    ("name", "values", "reason"),
    [
        ("NoSuchMessage", {}, "unknown_message"),
        ("GyroRate", {"rate_x": 0.0, "rate_y": 0.0, "status": 0, "rate_z": 1.0}, "unknown_signal"),
        ("GyroRate", {"rate_x": 0.0, "status": 0}, "missing_signal"),
        ("GyroRate", {"rate_x": 0.0, "rate_y": 0.0, "status": 1.5}, "not_integer"),
        ("GyroRate", {"rate_x": "fast", "rate_y": 0.0, "status": 0}, "bad_type"),
        ("GyroRate", {"rate_x": None, "rate_y": 0.0, "status": 0}, "bad_type"),
    ],
)
def test_encode_refuses_malformed_calls_by_reason(codec: CanCodec, name: str, values: dict, reason: str) -> None:
    with pytest.raises(CanFrameError) as exc:
        codec.encode(name, **values)
    assert exc.value.reason == reason
    assert codec.encode_rejected == {reason: 1}


def test_encode_accepts_named_values_from_the_dbc(codec: CanCodec) -> None:
    msg = codec.encode("MotorCommand", drive_x=1.0, drive_y=-1.0, enable="on")
    assert CanCodec().decode(msg)[1]["enable"] == 1
    with pytest.raises(CanFrameError, match="bad_type"):
        codec.encode("Status_Gyro", code=1, count=1, severity="catastrophic")


@pytest.mark.parametrize(
    ("msg", "reason"),
    [
        (_frame(0x101, bytes(8)), "unknown_id"),
        (can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=True), "unknown_id"),
        (_frame(0x110, bytes(7)), "bad_dlc"),
        (_frame(0x110, bytes(8), dlc=7), "bad_dlc"),
        (_frame(0x110, b""), "bad_dlc"),
        (can.Message(arbitration_id=0x110, is_extended_id=False, is_error_frame=True, data=bytes(8)), "error_frame"),
        (can.Message(arbitration_id=0x110, is_extended_id=False, is_remote_frame=True, dlc=8), "remote_frame"),
        (can.Message(arbitration_id=0x110, is_extended_id=False, is_fd=True, data=bytes(8)), "fd_frame"),
    ],
    ids=["unknown_id", "extended_alias", "short", "dlc_mismatch", "empty", "error", "remote", "fd"],
)
def test_decode_refuses_bad_frames_and_counts_them_by_reason(codec: CanCodec, msg: can.Message, reason: str) -> None:
    with pytest.raises(CanFrameError) as exc:
        codec.decode(msg)
    assert exc.value.reason == reason
    assert isinstance(exc.value, ValueError)
    assert codec.rejected == {reason: 1}
    assert sum(codec.received.values()) == 0


@pytest.mark.parametrize(
    ("arb_id", "raw_bytes"),
    [
        (0x110, (0x7FFFFF).to_bytes(3, "little") + bytes(5)),  # rate_x = +8.388607 > 8.3
        (0x110, bytes(3) + (0x800000).to_bytes(3, "little") + bytes(2)),  # rate_y = -8.388608
        (0x120, (0x7F0000).to_bytes(3, "little") + bytes(5)),  # x = +0.8323072 > 0.83
        (0x100, (8_200_000).to_bytes(3, "little", signed=True) + bytes(5)),  # drive_x = 16.4 > 16
        (0x703, bytes(4) + b"\x04" + bytes(3)),  # severity 4 > 3
    ],
    ids=["rate_x_hi", "rate_y_lo", "setpoint_hi", "drive_hi", "severity"],
)
def test_decode_refuses_raw_values_outside_the_physical_range(codec: CanCodec, arb_id: int, raw_bytes: bytes) -> None:
    with pytest.raises(CanFrameError) as exc:
        codec.decode(_frame(arb_id, raw_bytes))
    assert exc.value.reason == "out_of_range"
    assert codec.rejected["out_of_range"] == 1


def test_reserved_bits_of_the_flags_byte_do_not_change_enable(codec: CanCodec) -> None:
    assert codec.decode(_frame(0x100, bytes(6) + b"\xfe" + bytes(1)))[1]["enable"] == 0
    assert codec.decode(_frame(0x100, bytes(6) + b"\x01" + b"\x01"))[1]["enable"] == 1


def test_decode_accepts_values_exactly_on_the_range_bounds(codec: CanCodec) -> None:
    raw = (8300000).to_bytes(3, "little", signed=True) + (-8300000).to_bytes(3, "little", signed=True) + bytes(2)
    _, got = codec.decode(_frame(0x110, raw))
    assert got["rate_x"] == pytest.approx(8.3) and got["rate_y"] == pytest.approx(-8.3)


def test_counter_gaps_give_lost_frames_per_message_across_the_wrap(codec: CanCodec) -> None:
    tx = CanCodec()
    frames = [tx.encode("GyroRate", rate_x=0.0, rate_y=0.0, status=0) for _ in range(520)]
    dropped = {3, 7, 8, 9, 254, 255, 256, 257, 511}  # 254..257 straddle the 255 -> 0 wrap
    for i, f in enumerate(frames):
        if i not in dropped:
            codec.decode(f)
    assert codec.lost_frames("GyroRate") == len(dropped)
    assert codec.received["GyroRate"] == len(frames) - len(dropped)
    assert codec.lost_frames("MotorCommand") == 0
    with pytest.raises(KeyError):
        codec.lost_frames("Nope")


def test_a_repeated_counter_is_refused_as_stale_unless_allowed(codec: CanCodec) -> None:
    tx = CanCodec()
    first = tx.encode("MirrorAngle", angle_x=0.1, angle_y=0.2)
    codec.decode(first)
    with pytest.raises(CanFrameError) as exc:
        codec.decode(first)
    assert exc.value.reason == "repeated_counter"
    assert codec.lost_frames("MirrorAngle") == 0
    lenient = CanCodec(reject_repeated=False)
    lenient.decode(first)
    assert lenient.decode(first)[0] == "MirrorAngle"
    assert lenient.lost_frames("MirrorAngle") == 0


def test_rate_resolution_is_one_microradian_per_second(codec: CanCodec) -> None:
    rng = random.Random(7)
    rx = CanCodec(reject_repeated=False)
    worst = 0.0
    for _ in range(2000):
        rate = rng.uniform(-8.3, 8.3)
        _, got = rx.decode(codec.encode("GyroRate", rate_x=rate, rate_y=-rate, status=0))
        worst = max(worst, abs(got["rate_x"] - rate), abs(got["rate_y"] + rate))
    assert worst <= 0.5e-6 + 1e-12
    # Two rates 1 urad/s apart stay distinguishable; 0.4 urad/s apart may not.
    a = rx.decode(codec.encode("GyroRate", rate_x=0.5, rate_y=0.0, status=0))[1]["rate_x"]
    b = rx.decode(codec.encode("GyroRate", rate_x=0.500001, rate_y=0.0, status=0))[1]["rate_x"]
    assert b - a == pytest.approx(1e-6, abs=1e-12)


def test_counters_summary_is_flat_for_status_reports(codec: CanCodec) -> None:
    tx = CanCodec()
    codec.decode(tx.encode("TargetSetpoint", x=0.0, y=0.0))
    tx.encode("TargetSetpoint", x=0.0, y=0.0)  # never received: 1 lost
    codec.decode(tx.encode("TargetSetpoint", x=0.0, y=0.0))
    with pytest.raises(CanFrameError):
        codec.decode(_frame(0x7FF, bytes(8)))
    assert codec.counters == {"rx.TargetSetpoint": 2, "lost.TargetSetpoint": 1, "rejected.unknown_id": 1}
    codec.reset_counters()
    assert codec.counters == {}


def test_a_dbc_path_overrides_the_shipped_database(tmp_path) -> None:
    dbc = tmp_path / "mini.dbc"
    dbc.write_text(
        'VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n'
        'BO_ 291 Ping: 2 A\n SG_ value : 0|8@1+ (0.5,0) [0|100] "" A\n SG_ counter : 8|8@1+ (1,0) [0|255] "" A\n'
    )
    mini = CanCodec(dbc)
    assert mini.names == ("Ping",)
    assert mini.decode(mini.encode("Ping", value=12.5)) == ("Ping", {"value": 12.5, "counter": 0})


def test_a_dbc_whose_range_exceeds_the_raw_field_is_refused_at_load(tmp_path) -> None:
    dbc = tmp_path / "wrap.dbc"
    dbc.write_text(
        'VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n'
        'BO_ 291 Ping: 1 A\n SG_ value : 0|8@1+ (1,0) [0|300] "" A\n'
    )
    with pytest.raises(ValueError, match="wrap"):
        CanCodec(dbc)
