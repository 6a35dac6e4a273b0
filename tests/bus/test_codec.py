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
    FAULT_FLAGS_DEFINED,
    UPLOAD_BANK_UNKNOWN,
    BoardState,
    Command,
    CommandResult,
    FaultFlag,
    HoldMode,
    SegmentRefusal,
    UploadStatus,
    frame_id,
    split_id,
)
from piezo_ilc.drivers.protocol.tables import (
    HEADER_SIZE,
    HEADER_V1,
    TransferRejected,
    decode_transfer,
    encode_transfer,
    knot_code,
    table_crc32,
)


def test_dbc_lists_every_message_with_node_zero_ids() -> None:
    db = codec.database()
    names = {m.name: m.frame_id for m in db.messages}
    assert names == {
        "COMMAND": 0x100, "COMMAND_ACK": 0x110, "SELECT": 0x120, "SEGMENT": 0x210,
        "HOLD": 0x220, "MOTION_CONFIG": 0x230, "HOST_ALIVE": 0x240,
        "STATUS": 0x300, "STATUS_MOTION": 0x310, "STATUS_POSITION": 0x320,
        "BANK_STATUS": 0x330, "SELECTION_STATUS": 0x340, "QUEUE_STATUS": 0x350,
        "TELEMETRY": 0x400,
        "TELEMETRY_FD": 0x410, "UPLOAD_RESULT": 0x500, "ISOTP_HOST": 0x600,
        "ISOTP_BOARD": 0x610, "ISOTP_HOST_FD": 0x620, "ISOTP_BOARD_FD": 0x630,
    }
    fd = {"TELEMETRY_FD", "ISOTP_HOST_FD", "ISOTP_BOARD_FD"}
    assert all(db.get_message_by_name(name).is_fd for name in fd)
    assert all(db.get_message_by_name(name).length == 64 for name in fd)
    assert all(m.length <= 8 and not m.is_fd for m in db.messages if m.name not in fd)


def test_dbc_is_complete_for_the_tools() -> None:
    db = codec.database()
    for message in db.messages:
        # every signal has a physical range and a receiver, no Vector__XXX
        for signal in message.signals:
            assert signal.minimum is not None and signal.maximum is not None, signal.name
            assert signal.minimum < signal.maximum, signal.name
            assert signal.receivers and "Vector__XXX" not in signal.receivers, signal.name
        assert message.senders in (["HOST"], ["BOARD"])
    cycle = {m.name: m.cycle_time for m in db.messages}
    assert cycle["HOST_ALIVE"] == 100 and cycle["TELEMETRY"] == 1
    assert cycle["SEGMENT"] is None  # queued ahead, on demand
    assert all(cycle[name] == 50 for name in (
        "STATUS", "STATUS_MOTION", "STATUS_POSITION", "BANK_STATUS", "SELECTION_STATUS",
        "QUEUE_STATUS"))
    assert cycle["COMMAND"] is None  # on demand
    status = db.get_message_by_name("STATUS")
    bits = {s.name: s.start for s in status.signals if s.name.startswith("fault_")}
    assert [bits[name] - 8 for name, _ in codec.FAULT_SIGNALS] == [
        int(flag).bit_length() - 1 for _, flag in codec.FAULT_SIGNALS]


def test_fault_flags_travel_as_bits() -> None:
    for flags in (FaultFlag.NONE, FaultFlag.ESTOP, FaultFlag.POWER_ON | FaultFlag.WATCHDOG,
                  FAULT_FLAGS_DEFINED):
        frame = codec.StatusFrame(BoardState.FAULT, (0, 2), False, flags, 1, 0, 0)
        data = codec.encode_status(frame)
        assert data[1] == int(flags)  # bit i of byte 1 is fault bit i
        decoded = codec.database().decode_message("STATUS", data)
        assert decoded["fault_estop"] == int(FaultFlag.ESTOP in flags)
        assert codec.decode_status(data) == frame
    reserved = bytearray(codec.encode_status(frame))
    reserved[1] |= 0x80
    with pytest.raises(ProtocolError, match="fault bits"):
        codec.decode_status(bytes(reserved))


def test_identifiers_address_sixteen_nodes() -> None:
    ids = {frame_id(base, node) for base in (0x100, 0x300, 0x610) for node in range(16)}
    assert len(ids) == 48 and max(ids) <= 0x7FF
    assert split_id(frame_id(0x410, 13)) == (0x410, 13)
    with pytest.raises(ValueError):
        frame_id(0x100, 16)


def test_low_rate_messages_round_trip() -> None:
    frames = [
        (codec.encode_command, codec.decode_command,
         codec.make_command(Command.ZERO_POSITION, 200, 1)),
        (codec.encode_command_ack, codec.decode_command_ack,
         codec.CommandAck(Command.ENABLE, 7, CommandResult.NO_TABLE, BoardState.IDLE)),
        (codec.encode_command_ack, codec.decode_command_ack,
         codec.CommandAck(Command.SELECT_BANKS, 9, CommandResult.BAD_SELECTION,
                          BoardState.WALKING)),
        (codec.encode_status, codec.decode_status,
         codec.StatusFrame(BoardState.WALKING, (1, 2), True,
                           FaultFlag.WATCHDOG | FaultFlag.ESTOP, 0xDEADBEEF, 255, 3)),
        (codec.encode_status, codec.decode_status,
         codec.StatusFrame(BoardState.IDLE, None, False, FaultFlag.POWER_ON, 0, 0, 0)),
        (codec.encode_upload_result, codec.decode_upload_result,
         codec.UploadResultFrame(UploadStatus.CRC_MISMATCH, 2, 4096, 0x12345678)),
        (codec.encode_upload_result, codec.decode_upload_result,
         codec.UploadResultFrame(UploadStatus.INCOMPLETE, UPLOAD_BANK_UNKNOWN, 0, 0)),
        (codec.encode_select, codec.decode_select, codec.make_select(0, 2, 17, -1234.5)),
        (codec.encode_select, codec.decode_select, codec.make_select(1, 1, 255)),
        (codec.encode_bank_status, codec.decode_bank_status,
         codec.BankStatusFrame(2, True, 4096, knot_code(21.0), 0xCAFEF00D)),
        (codec.encode_bank_status, codec.decode_bank_status,
         codec.BankStatusFrame(0, False, 0, 0, 0)),
        (codec.encode_selection_status, codec.decode_selection_status,
         codec.SelectionStatusFrame(True, (0, 1), 42, -(2**39), 300 % 256)),
        (codec.encode_selection_status, codec.decode_selection_status,
         codec.SelectionStatusFrame(False, None, 0, 0, 0)),
    ]
    for encode, decode, frame in frames:
        assert decode(encode(frame)) == frame  # type: ignore[operator]
    segment = codec.decode_segment(codec.encode_segment(
        codec.make_segment(2**24 + 5, 65535, -12.345678)))
    assert (segment.start_tick, segment.duration_ticks) == (5, 65535)  # start modulo 2^24
    np.testing.assert_allclose(segment.end_hz, -12.3457, atol=1e-9)  # on the 1e-4 Hz grid
    hold = codec.make_hold(-123456, 15442, 40, HoldMode.TRACK, 3.3)
    assert hold.max_correction_hz == 3.25  # rounded down to the 0.25 Hz grid
    assert codec.decode_hold(codec.encode_hold(hold)) == hold
    config = codec.make_motion_config(123.4, 0.25)
    assert codec.decode_motion_config(codec.encode_motion_config(config)) == config
    assert codec.decode_host_alive(codec.encode_host_alive(300)) == 300 % 256
    queue = codec.QueueStatusFrame(3, 32, HoldMode.AT_END, SegmentRefusal.LATE, 1.234,
                                   255, 1, 2, 3)
    assert codec.decode_queue_status(codec.encode_queue_status(queue)) == queue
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
        codec.decode_command(bytes([6, 0, 1, 0]))  # ACTIVATE_BANK of version 1 is retired
    with pytest.raises(ProtocolError):
        codec.decode_status(bytes([5, 0, 0, 0, 0, 0, 0, 0]))  # state 5
    with pytest.raises(ProtocolError):
        codec.decode_status(bytes([0x30, 0, 0, 0, 0, 0, 0, 0]))  # low bank NONE, high 0
    with pytest.raises(ProtocolError):
        codec.decode_command(bytes([8, 0, 0, 0]))  # SELECT_BANKS travels in SELECT
    # bank 3 decodes: the board answers BAD_BANK (a documented refusal, not a malformed frame)
    assert codec.decode_select(bytes([0x03, 0, 0, 0, 0, 0, 0, 0])).low == 3
    with pytest.raises(ProtocolError):
        codec.decode_segment(bytes(8))  # duration 0
    with pytest.raises(ProtocolError):
        codec.decode_hold(bytes([0, 0, 0, 0, 0, 0, 0, 2]))  # TRACK without counts per cycle
    with pytest.raises(ProtocolError):
        codec.decode_bank_status(bytes([0x04, 0, 0, 0, 0, 0, 0, 0]))  # valid, no length
    with pytest.raises(ProtocolError):
        codec.make_command(Command.SELECT_BANKS, 1)  # has its own frame
    with pytest.raises(ProtocolError):
        codec.make_select(0, 3, 1)
    with pytest.raises(ProtocolError):
        codec.make_select(0, 1, 1, float("nan"))
    for bad in (float("nan"), float("inf"), 1e4, -200.01):
        with pytest.raises(ProtocolError):
            codec.make_segment(0, 1, bad)
    with pytest.raises(ProtocolError):
        codec.make_segment(0, 0, 1.0)
    with pytest.raises(ProtocolError):
        codec.make_hold(0, 0, 10, HoldMode.AT_END, 1.0)
    with pytest.raises(ProtocolError):
        codec.make_motion_config(float("nan"), 1.0)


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
    bad_slots = bytearray(good[0])
    bad_slots[5] = 0b1111  # four slots marked valid, three samples counted
    raw = telemetry.decode_fd([good[0], b"\x01\x02", bytes(bad_count), bytes(bad_slots)])
    assert raw.malformed == 3 and raw.sequence.tolist() == [5, 6, 7]
    raw = telemetry.decode_classic([b"\x00" * 8, b"\x00" * 3])
    assert raw.malformed == 1 and len(raw) == 1


def test_table_transfer_round_trip_and_crc_definition() -> None:
    rng = np.random.default_rng(1)
    codes = rng.integers(-32768, 32767, size=(4, 256), dtype=np.int16)
    payload = encode_transfer(codes, 2, knot_hz=10.5)
    assert len(payload) == HEADER_SIZE + 4 * 256 * 2 and payload[4] == 2  # version 2
    transfer = decode_transfer(payload)
    assert transfer.bank == 2 and np.array_equal(transfer.codes, codes)
    assert transfer.crc32 == table_crc32(codes) == zlib.crc32(codes.astype("<i2").tobytes())
    assert transfer.knot_code == 105_000 and transfer.knot_hz == pytest.approx(10.5)
    assert decode_transfer(encode_transfer(codes, 0)).knot_hz is None  # no knot: any f


def test_version_1_transfers_are_tables_without_a_knot() -> None:
    codes = np.arange(4 * 256, dtype=np.int16).reshape(4, 256)
    data = codes.astype("<i2").tobytes()
    v1 = HEADER_V1.pack(b"PZTB", 1, 4, 1, 0, 256, 0, zlib.crc32(data)) + data
    transfer = decode_transfer(v1)
    assert (transfer.bank, transfer.knot_code) == (1, 0)
    assert np.array_equal(transfer.codes, codes)


def test_rejections_carry_the_crc_the_board_computed() -> None:
    payload = bytearray(encode_transfer(np.ones((4, 256), dtype=np.int16), 1, knot_hz=3.0))
    payload[HEADER_SIZE + 7] ^= 0x01
    with pytest.raises(TransferRejected) as info:
        decode_transfer(bytes(payload))
    assert info.value.status is UploadStatus.CRC_MISMATCH
    assert info.value.crc32 == zlib.crc32(bytes(payload[HEADER_SIZE:]))
    assert (info.value.bank, info.value.table_length) == (1, 256)


def test_knots_are_validated() -> None:
    assert knot_code(None) == 0 and knot_code(1.0) == 10_000
    for bad in (0.0, -1.0, float("nan"), float("inf"), 201.0, 1e-5):
        with pytest.raises(ProtocolError):
            knot_code(bad)
    payload = bytearray(encode_transfer(np.zeros((4, 256), dtype=np.int16), 0))
    payload[16:20] = (10**8).to_bytes(4, "little")  # a knot of 10 kHz
    with pytest.raises(TransferRejected) as info:
        decode_transfer(bytes(payload))
    assert info.value.status is UploadStatus.BAD_HEADER


@pytest.mark.parametrize(
    ("mutate", "status"),
    [
        (lambda p: p[:-2], UploadStatus.BAD_LENGTH),
        (lambda p: p[:24] + bytes([p[24] ^ 0xFF]) + p[25:], UploadStatus.CRC_MISMATCH),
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
        encode_transfer(np.zeros((4, 256), np.int16), 3)


def test_blend_weight_is_linear_in_log_frequency_and_clipped() -> None:
    from piezo_ilc.drivers.protocol.tables import blend_weight

    f = np.array([0.0, 0.5, 1.0, np.sqrt(10.0), 10.0, 20.0, -np.sqrt(10.0)])
    np.testing.assert_allclose(
        blend_weight(f, 1.0, 10.0), [0.0, 0.0, 0.0, 0.5, 1.0, 1.0, 0.5], rtol=0, atol=1e-12
    )
    np.testing.assert_array_equal(blend_weight(f, 4.0, 4.0), np.zeros(f.size))
    with pytest.raises(ValueError, match="low knot"):
        blend_weight(f, 10.0, 1.0)
