"""Pure codec: DBC round trips, numpy telemetry vs cantools, table transfers, garbage."""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from piezo_ilc.drivers.errors import ProtocolError
from piezo_ilc.drivers.protocol import codec, telemetry
from piezo_ilc.drivers.protocol.constants import (
    ALPHA_SCALE_RAD,
    BoardState,
    Command,
    CommandResult,
    FaultFlag,
    UploadStatus,
    frame_id,
    split_id,
)
from piezo_ilc.drivers.protocol.tables import (
    HEADER_SIZE,
    TransferRejected,
    decode_transfer,
    encode_transfer,
    table_crc32,
)


def test_dbc_lists_every_message_with_node_zero_ids() -> None:
    db = codec.database()
    names = {m.name: m.frame_id for m in db.messages}
    assert names == {
        "COMMAND": 0x100, "COMMAND_ACK": 0x110, "SETPOINT": 0x200, "STATUS": 0x300,
        "STATUS_MOTION": 0x310, "STATUS_POSITION": 0x320, "TELEMETRY": 0x400,
        "TELEMETRY_FD": 0x410, "UPLOAD_RESULT": 0x500,
    }
    assert db.get_message_by_name("TELEMETRY_FD").is_fd
    assert db.get_message_by_name("TELEMETRY_FD").length == 64
    assert all(m.length <= 8 for m in db.messages if m.name != "TELEMETRY_FD")


def test_identifiers_address_sixteen_nodes() -> None:
    ids = {frame_id(base, node) for base in (0x100, 0x300, 0x610) for node in range(16)}
    assert len(ids) == 48 and max(ids) <= 0x7FF
    assert split_id(frame_id(0x410, 13)) == (0x410, 13)
    with pytest.raises(ValueError):
        frame_id(0x100, 16)


def test_low_rate_messages_round_trip() -> None:
    frames = [
        (codec.encode_command, codec.decode_command,
         codec.make_command(Command.ACTIVATE_BANK, 200, 1)),
        (codec.encode_command_ack, codec.decode_command_ack,
         codec.CommandAck(Command.ENABLE, 7, CommandResult.NO_TABLE, BoardState.IDLE)),
        (codec.encode_status, codec.decode_status,
         codec.StatusFrame(BoardState.WALKING, 1, True, (True, False),
                           FaultFlag.WATCHDOG | FaultFlag.ESTOP, 0xDEADBEEF, 255, 3)),
        (codec.encode_upload_result, codec.decode_upload_result,
         codec.UploadResultFrame(UploadStatus.CRC_MISMATCH, 1, 4096, 0x12345678)),
    ]
    for encode, decode, frame in frames:
        assert decode(encode(frame)) == frame  # type: ignore[operator]
    setpoint = codec.decode_setpoint(codec.encode_setpoint(codec.make_setpoint(-12.345678, 258)))
    assert setpoint.sequence == 2
    np.testing.assert_allclose(setpoint.step_frequency_hz, -12.345678, atol=1e-6)
    motion = codec.decode_status_motion(codec.encode_status_motion(
        codec.StatusMotionFrame(1e6, 21.0)))
    np.testing.assert_allclose(motion.alpha_rad, 1e6, atol=ALPHA_SCALE_RAD)
    position = codec.decode_status_position(codec.encode_status_position(
        codec.StatusPositionFrame(-123456789, 3600.25)))
    assert position == codec.StatusPositionFrame(-123456789, 3600.25)


def test_decoders_reject_wrong_length_and_unknown_enums() -> None:
    with pytest.raises(ProtocolError):
        codec.decode_status(b"\x00" * 7)
    with pytest.raises(ProtocolError):
        codec.decode_command(bytes([99, 0, 0, 0]))  # no command 99
    with pytest.raises(ProtocolError):
        codec.decode_status(bytes([9, 0, 0, 0, 0, 0, 0, 0]))  # state 9
    with pytest.raises(ProtocolError):
        codec.make_setpoint(float("nan"), 0)
    with pytest.raises(ProtocolError):
        codec.make_setpoint(1e4, 0)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2**16 - 1), st.integers(0, 2**24 - 1),
                          st.integers(-(2**23), 2**23 - 1)), min_size=1, max_size=40))
def test_classic_batch_decoder_matches_cantools(samples: list[tuple[int, int, int]]) -> None:
    seq, alpha, counts = (np.array(col, dtype=np.int64) for col in zip(*samples, strict=True))
    frames = telemetry.encode_classic(seq, alpha, counts)
    message = codec.database().get_message_by_name("TELEMETRY")
    for frame, s, a, c in zip(frames, seq, alpha, counts, strict=True):
        # the numpy encoder writes what cantools would write
        assert frame == message.encode(
            {"sequence": int(s), "alpha": int(a), "position_counts": int(c)}, scaling=False)
    raw = telemetry.decode_classic(frames)
    reference = [message.decode(f, scaling=False) for f in frames]
    assert raw.sequence.tolist() == [r["sequence"] for r in reference]
    assert raw.alpha.tolist() == [r["alpha"] for r in reference]
    assert raw.counts.tolist() == [r["position_counts"] for r in reference]
    assert raw.malformed == 0


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1),
       st.lists(st.tuples(st.integers(0, 2**32 - 1), st.integers(-(2**31), 2**31 - 1)),
                min_size=1, max_size=30))
def test_fd_batch_decoder_matches_cantools(first: int, samples: list[tuple[int, int]]) -> None:
    alpha, counts = (np.array(col, dtype=np.int64) for col in zip(*samples, strict=True))
    frames = telemetry.encode_fd(first, alpha, counts)
    message = codec.database().get_message_by_name("TELEMETRY_FD")
    expected_seq, expected_alpha, expected_counts = [], [], []
    for frame in frames:
        decoded = message.decode(frame, scaling=False)
        for i in range(decoded["sample_count"]):
            expected_seq.append((decoded["sequence"] + i) % 2**32)
            expected_alpha.append(decoded[f"alpha_{i}"])
            expected_counts.append(decoded[f"position_counts_{i}"])
    raw = telemetry.decode_fd(frames)
    assert raw.sequence.tolist() == expected_seq == [(first + i) % 2**32
                                                     for i in range(len(samples))]
    assert raw.alpha.tolist() == expected_alpha == alpha.tolist()
    assert raw.counts.tolist() == expected_counts == counts.tolist()


def test_batch_decoders_count_and_drop_malformed_frames() -> None:
    good = telemetry.encode_fd(5, np.arange(3, dtype=np.int64), np.arange(3, dtype=np.int64))
    bad_count = bytearray(good[0])
    bad_count[4] = 0  # zero samples
    raw = telemetry.decode_fd([good[0], b"\x01\x02", bytes(bad_count)])
    assert raw.malformed == 2 and raw.sequence.tolist() == [5, 6, 7]
    raw = telemetry.decode_classic([b"\x00" * 8, b"\x00" * 3])
    assert raw.malformed == 1 and len(raw) == 1


def test_table_transfer_round_trip_and_crc_definition() -> None:
    rng = np.random.default_rng(1)
    codes = rng.integers(-32768, 32767, size=(4, 256), dtype=np.int16)
    payload = encode_transfer(codes, 1)
    assert len(payload) == HEADER_SIZE + 4 * 256 * 2
    transfer = decode_transfer(payload)
    assert transfer.bank == 1 and np.array_equal(transfer.codes, codes)
    assert transfer.crc32 == table_crc32(codes) == zlib.crc32(codes.astype("<i2").tobytes())


@pytest.mark.parametrize(
    ("mutate", "status"),
    [
        (lambda p: p[:-2], UploadStatus.BAD_LENGTH),
        (lambda p: p[:20] + bytes([p[20] ^ 0xFF]) + p[21:], UploadStatus.CRC_MISMATCH),
        (lambda p: b"XXXX" + p[4:], UploadStatus.BAD_HEADER),
        (lambda p: p[:8] + (300).to_bytes(2, "little") + p[10:], UploadStatus.BAD_LENGTH),
        (lambda p: p[:6], UploadStatus.BAD_HEADER),
    ],
)
def test_table_transfer_validation(mutate: object, status: UploadStatus) -> None:
    payload = encode_transfer(np.zeros((4, 256), dtype=np.int16), 0)
    with pytest.raises(TransferRejected) as info:
        decode_transfer(mutate(payload))  # type: ignore[operator]
    assert info.value.status is status


def test_table_codes_are_validated_before_sending() -> None:
    for bad in (np.zeros((3, 256), np.int16), np.zeros((4, 300), np.int16),
                np.zeros((4, 256), np.float64), [[0] * 256] * 4,
                np.full((4, 256), 40000, np.int32)):
        with pytest.raises(ProtocolError):
            encode_transfer(bad, 0)  # type: ignore[arg-type]
    with pytest.raises(ProtocolError):
        encode_transfer(np.zeros((4, 256), np.int16), 2)


def test_blend_weight_is_linear_in_log_frequency_and_clipped() -> None:
    from piezo_ilc.drivers.protocol.tables import blend_weight

    f = np.array([0.0, 0.5, 1.0, np.sqrt(10.0), 10.0, 20.0, -np.sqrt(10.0)])
    np.testing.assert_allclose(
        blend_weight(f, 1.0, 10.0), [0.0, 0.0, 0.0, 0.5, 1.0, 1.0, 0.5], rtol=0, atol=1e-12
    )
    np.testing.assert_array_equal(blend_weight(f, 4.0, 4.0), np.zeros(f.size))
    with pytest.raises(ValueError, match="low knot"):
        blend_weight(f, 10.0, 1.0)
