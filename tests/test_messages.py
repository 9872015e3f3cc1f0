"""The schema module: wire = log bytes, typed decode errors, schemas Foxglove can decode."""

from __future__ import annotations

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from rig.core import messages as m


def sample(cls):
    msg = cls(header=m.header(123, 4, "test"))
    if cls is m.CameraFrame:
        msg.width, msg.height, msg.encoding, msg.step, msg.data = 2, 1, "mono8", 2, b"\x01\x02"
    if m.schema_name(cls) in m.BLOCK_SIGNALS:
        msg.dt_ns = 200_000
        for name in m.BLOCK_SIGNALS[m.schema_name(cls)]:
            getattr(msg, name).extend([1.0, 2.0])
    return msg


@pytest.mark.parametrize("cls", m.MESSAGE_TYPES, ids=m.schema_name)
def test_every_message_round_trips_through_its_bytes(cls):
    msg = sample(cls)
    assert m.decode(m.schema_name(cls), m.encode(msg)) == msg


@pytest.mark.parametrize("cls", m.MESSAGE_TYPES, ids=m.schema_name)
def test_registered_schema_alone_decodes_the_bytes(cls):
    """What Foxglove does: build the type from the MCAP schema data, without this package."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(m.file_descriptor_set(cls))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    other = message_factory.GetMessageClass(pool.FindMessageTypeByName(m.schema_name(cls)))
    decoded = other.FromString(m.encode(sample(cls)))
    assert decoded.header.stamp_ns == 123 and decoded.header.source == "test"


def test_camera_frame_uses_foxgloves_raw_image_field_numbers():
    d = m.CameraFrame.DESCRIPTOR
    assert d.full_name == "foxglove.RawImage"
    numbers = {f.name: f.number for f in d.fields}
    assert {k: numbers[k] for k in ("timestamp", "width", "height", "encoding", "step", "data", "frame_id")} == \
        {"timestamp": 1, "width": 2, "height": 3, "encoding": 4, "step": 5, "data": 6, "frame_id": 7}


@pytest.mark.parametrize("payload", [b"\xff\xff\xff", b"", b"\x0a\x02\x08", b"garbage" * 10])
def test_malformed_payloads_raise_one_typed_error(payload):
    with pytest.raises(m.DecodeError):
        m.decode(m.VelocityCommand, payload)


def test_block_with_unequal_signal_lengths_is_rejected():
    msg = sample(m.GyroRateBlock)
    msg.rate_x.append(3.0)
    with pytest.raises(m.DecodeError, match="unequal"):
        m.decode(m.GyroRateBlock, m.encode(msg))


def test_unknown_type_name_is_a_decode_error():
    with pytest.raises(m.DecodeError):
        m.decode("rig.NoSuchThing", b"")


def test_block_builder_emits_full_blocks_and_flushes_the_rest():
    b = m.BlockBuilder(m.TargetSetpointBlock, "t", 1000, 3)
    outs = [b.add(i * 1000, float(i), -float(i)) for i in range(7)]
    full = [o for o in outs if o is not None]
    assert len(full) == 2 and list(full[1].x) == [3.0, 4.0, 5.0] and full[1].t0_ns == 3000
    rest = b.flush()
    assert list(rest.y) == [-6.0] and rest.header.seq == 2


def test_block_builder_closes_a_block_at_a_gap_so_sample_times_stay_true():
    b = m.BlockBuilder(m.TargetSetpointBlock, "t", 1000, 4)
    assert b.add(0, 0.0, 0.0) is None and b.add(1000, 1.0, 1.0) is None
    before_gap = b.add(9000, 9.0, 9.0)             # the producer skipped 7 samples
    assert before_gap.t0_ns == 0 and list(before_gap.x) == [0.0, 1.0]
    assert b.add(10000, 10.0, 10.0) is None
    rest = b.flush()
    assert rest.t0_ns == 9000 and list(rest.x) == [9.0, 10.0]
