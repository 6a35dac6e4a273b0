"""The all-nodes companion DBC: committed = generated, and it decodes every node's frames."""

from __future__ import annotations

from importlib import resources
from typing import Any

import cantools
import cantools.database
import numpy as np
import pytest

from piezo_ilc.drivers.protocol import codec, telemetry
from piezo_ilc.drivers.protocol.constants import (
    BANK_STATUS_ID,
    COMMAND_ACK_ID,
    COMMAND_ID,
    NODE_COUNT,
    QUEUE_STATUS_ID,
    SEGMENT_ID,
    SELECT_ID,
    SELECTION_STATUS_ID,
    STATUS_ID,
    STATUS_MOTION_ID,
    STATUS_POSITION_ID,
    TELEMETRY_FD_ID,
    TELEMETRY_ID,
    UPLOAD_RESULT_ID,
    BoardState,
    Command,
    CommandResult,
    FaultFlag,
    HoldMode,
    SegmentRefusal,
    UploadStatus,
    frame_id,
)
from piezo_ilc.drivers.protocol.dbc_nodes import (
    NODES_DBC_NAME,
    all_nodes_dbc_text,
    board_node_name,
    node_message_name,
)


def _nodes_database() -> Any:
    text = resources.files("piezo_ilc.drivers.protocol").joinpath(NODES_DBC_NAME).read_text()
    return cantools.database.load_string(text, database_format="dbc", strict=True)


def _frames() -> list[tuple[int, bytes]]:
    """(base id, payload) of every message, encoded by the codec."""
    return [
        (COMMAND_ID, codec.encode_command(codec.make_command(Command.ZERO_POSITION, 200, 1))),
        (COMMAND_ACK_ID, codec.encode_command_ack(
            codec.CommandAck(Command.ENABLE, 7, CommandResult.NO_TABLE, BoardState.IDLE))),
        (SELECT_ID, codec.encode_select(codec.make_select(0, 2, 9, 1e5))),
        (SEGMENT_ID, codec.encode_segment(codec.make_segment(123_456, 2500, -12.345678))),
        (QUEUE_STATUS_ID, codec.encode_queue_status(codec.QueueStatusFrame(
            3, 4, HoldMode.TRACK, SegmentRefusal.QUEUE_FULL, 0.25, 10, 1, 0, 0))),
        (STATUS_ID, codec.encode_status(codec.StatusFrame(
            BoardState.WALKING, (1, 2), True, FaultFlag.WATCHDOG | FaultFlag.ESTOP,
            0xDEADBEEF, 255, 3))),
        (BANK_STATUS_ID, codec.encode_bank_status(
            codec.BankStatusFrame(1, True, 1024, 12_345, 0xABCDEF01))),
        (SELECTION_STATUS_ID, codec.encode_selection_status(
            codec.SelectionStatusFrame(True, (0, 1), 3, -5, 7))),
        (STATUS_MOTION_ID, codec.encode_status_motion(codec.StatusMotionFrame(-1234.5, 21.0))),
        (STATUS_POSITION_ID, codec.encode_status_position(
            codec.StatusPositionFrame(-123456789, 3600.25))),
        (TELEMETRY_ID, telemetry.encode_classic(
            np.array([60_001]), np.array([9_000_000]), np.array([-77_777]))[0]),
        (TELEMETRY_FD_ID, telemetry.encode_fd(
            4_000_000_000, np.arange(5, dtype=np.int64) * 1000 + 3,
            np.array([-5, 0, 7, 2**31 - 1, -(2**31)], dtype=np.int64))[0]),
        (UPLOAD_RESULT_ID, codec.encode_upload_result(
            codec.UploadResultFrame(UploadStatus.CRC_MISMATCH, 1, 4096, 0x12345678))),
    ]


def test_committed_file_is_the_generated_text() -> None:
    committed = resources.files("piezo_ilc.drivers.protocol").joinpath(NODES_DBC_NAME).read_text()
    assert committed == all_nodes_dbc_text(), (
        f"{NODES_DBC_NAME} is stale: run python -m piezo_ilc.drivers.protocol.dbc_nodes"
    )


def test_every_message_of_every_node_with_the_base_signals() -> None:
    base = codec.database()
    nodes = _nodes_database()
    assert len(nodes.messages) == NODE_COUNT * len(base.messages)
    for message in base.messages:
        for node_id in range(NODE_COUNT):
            copy = nodes.get_message_by_frame_id(frame_id(message.frame_id, node_id))
            assert copy.name == node_message_name(message.name, node_id)
            board = board_node_name(node_id)
            senders = [board if s == "BOARD" else s for s in message.senders]
            assert (copy.length, copy.is_fd, copy.senders, copy.comments, copy.cycle_time) == (
                message.length, message.is_fd, senders, message.comments, message.cycle_time)
            for signal in copy.signals:
                assert signal.receivers == ([board] if senders == ["HOST"] else ["HOST"])
            assert sorted(
                (s.name, s.start, s.length, s.byte_order, s.is_signed, s.scale, s.offset,
                 s.minimum, s.maximum, s.unit, str(s.choices), s.comments, s.multiplexer_ids)
                for s in copy.signals
            ) == sorted(
                (s.name, s.start, s.length, s.byte_order, s.is_signed, s.scale, s.offset,
                 s.minimum, s.maximum, s.unit, str(s.choices), s.comments, s.multiplexer_ids)
                for s in message.signals
            )


@pytest.mark.parametrize("node_id", [0, 1, 9, 15])
def test_codec_frames_of_node_n_decode_from_the_all_nodes_dbc(node_id: int) -> None:
    base = codec.database()
    nodes = _nodes_database()
    for base_id, data in _frames():
        arbitration_id = frame_id(base_id, node_id)
        message = nodes.get_message_by_frame_id(arbitration_id)
        assert message.name == node_message_name(
            base.get_message_by_frame_id(base_id).name, node_id)
        for scaling in (False, True):
            assert nodes.decode_message(arbitration_id, data, scaling=scaling) == (
                base.decode_message(base_id, data, scaling=scaling))
    # spot checks against the codec's own reading of the values
    data = codec.encode_command(codec.make_command(Command.ZERO_POSITION, 200, 1))
    decoded = nodes.decode_message(frame_id(COMMAND_ID, node_id), data, decode_choices=False)
    assert (decoded["command"], decoded["token"], decoded["argument"]) == (
        int(Command.ZERO_POSITION), 200, 1)
    data = codec.encode_status_position(codec.StatusPositionFrame(-123456789, 3600.25))
    decoded = nodes.decode_message(frame_id(STATUS_POSITION_ID, node_id), data)
    assert decoded["position_counts"] == -123456789
    assert decoded["board_time"] == pytest.approx(3600.25)


def test_isotp_frames_decode_with_their_protocol_control_information() -> None:
    nodes = _nodes_database()
    # a first frame with the 32-bit length escape, a consecutive frame, a flow control
    first = bytes([0x10, 0x00, 0x00, 0x00, 0x80, 0x14]) + b"PZ"
    decoded = nodes.decode_message(0x605, first)
    assert (decoded["frame_type"], decoded["ff_length"], decoded["ff_length_escaped"]) == (
        "FIRST", 0, 0x8014)
    assert nodes.decode_message(0x605, bytes([0x2A]) + b"\xcc" * 7)["cf_sequence"] == 10
    flow = nodes.decode_message(0x615, bytes([0x30, 32, 0]) + b"\xcc" * 5)
    assert (flow["fc_flow_status"], flow["fc_block_size"], flow["fc_st_min"]) == (
        "CONTINUE", 32, 0)
    fd_first = bytes([0x17, 0xF4]) + bytes(62)
    assert nodes.decode_message(0x62F, fd_first)["ff_length"] == 0x7F4
    assert nodes.get_message_by_frame_id(0x63F).is_fd


def test_node_message_name_refuses_a_node_outside_the_bus() -> None:
    with pytest.raises(ValueError):
        node_message_name("STATUS", NODE_COUNT)
