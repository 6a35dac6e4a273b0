"""Integrity hooks against a hostile bus: forged upload verdicts, rogue selections and
e-stops from another node, transfers cut off, and the e-stop that goes out first."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator

import can
import pytest

from piezo_ilc.drivers.bus import BusConfig, CanTransport
from piezo_ilc.drivers.client import BoardClient, ClientTimeouts
from piezo_ilc.drivers.errors import (
    BoardEStopped,
    TableMismatch,
    UploadNotConfirmed,
    UploadRejected,
)
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import (
    COMMAND_ID,
    ISOTP_BOARD_TO_HOST_ID,
    ISOTP_HOST_TO_BOARD_ID,
    UPLOAD_RESULT_ID,
    BoardState,
    Command,
    CommandResult,
    FaultFlag,
    UploadStatus,
    frame_id,
    split_id,
)
from piezo_ilc.drivers.protocol.tables import encode_transfer
from piezo_ilc.sim_bus.board import SimulatedBoard
from piezo_ilc.sim_bus.board_plant import TableFollowingPlant
from tests.bus.conftest import (
    SETTLE_TIMEOUT_S,
    Rig,
    open_virtual_rig,
    reference_codes,
    start_walking,
    wait_until,
)

NODE = 1


def IDEAL(_seed: int) -> TableFollowingPlant:
    return TableFollowingPlant()


class Injector(can.Listener):
    """Another node on the bus: sends what it is told, sees every frame."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.frames: list[can.Message] = []
        self.on_frame = lambda _msg: None
        self.notifier = can.Notifier(self.bus, [self], timeout=0.05)

    def on_message_received(self, msg: can.Message) -> None:
        self.frames.append(msg)
        self.on_frame(msg)

    def send(self, base: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=frame_id(base, NODE), data=data,
                                  is_extended_id=False))

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()


@pytest.fixture
def rig() -> Iterator[Rig]:
    with open_virtual_rig(False, plant=IDEAL, node_id=NODE) as rig:
        yield rig


@pytest.fixture
def injector(rig: Rig) -> Iterator[Injector]:
    channel: str = rig.transport.bus.channel_id  # virtual bus: the channel name
    attacker = Injector(channel)
    yield attacker
    attacker.close()


async def test_a_forged_accepted_verdict_is_not_believed(rig: Rig, injector: Injector) -> None:
    sim = rig.board
    assert sim is not None
    sim.reject_uploads = UploadStatus.CRC_MISMATCH  # the board will refuse this upload
    codes = reference_codes(1024)
    payload = encode_transfer(codes, 1)
    forged = codec.encode_upload_result(codec.UploadResultFrame(
        UploadStatus.ACCEPTED, 1, 1024, int.from_bytes(payload[12:16], "little")))

    forged_once = False

    def forge(msg: can.Message) -> None:  # answer ACCEPTED at the board's first flow control
        nonlocal forged_once
        if (msg.arbitration_id == frame_id(ISOTP_BOARD_TO_HOST_ID, NODE)
                and msg.data[0] >> 4 == 3 and not forged_once):
            forged_once = True
            injector.send(UPLOAD_RESULT_ID, forged)

    injector.on_frame = forge
    async with BoardClient(rig.transport, NODE) as board:
        with pytest.raises(UploadNotConfirmed) as info:
            await board.upload_table(codes, bank=1)
        assert info.value.bank == 1 and "empty" in str(info.value)
        assert board.stats.uploads_unconfirmed == 1
        assert board.status is not None and not board.status.banks[1].valid
        # the host's record of the bank was not taken from the forged verdict
        sim.reject_uploads = None
        result = await board.upload_table(codes, bank=1)
        assert result.confirm_s >= 0 and board.status.banks[1].crc32 == result.crc32


async def test_a_selection_whose_wait_was_given_up_is_still_ours_when_it_takes_over(
    rig: Rig,
) -> None:
    # A trial's table follower is cancelled at the trial's end while its switch is pending
    # on the board: the board takes it over later, and that is not a rogue selection.
    async with BoardClient(rig.transport, NODE) as board:
        await start_walking(board)
        before = board.expected_selection_crc
        other = (await board.upload_tables(reference_codes(256) // 2)).bank
        assert board.status is not None
        target = board.status.alpha_rad + 3.0  # about 50 ms away at 10 Hz
        selecting = asyncio.create_task(board.select_banks(other, other, switch_alpha_rad=target))
        await wait_until(lambda: board.status is not None and board.status.selection_pending)
        selecting.cancel()
        with pytest.raises(asyncio.CancelledError):
            await selecting
        assert board.expected_selection_crc == before  # not confirmed (yet)
        await wait_until(lambda: board.status is not None
                         and board.status.selection_status.selection == (other, other)
                         and not board.status.selection_pending)
        telemetry = board.telemetry()
        assert len(await telemetry.__anext__()) > 0  # no TableMismatch
        telemetry.close()
        assert board.stats.table_mismatches == 0 and board.table_mismatch is None
        assert board.expected_selection_crc not in (None, before)
        assert board.status.selection_crc == board.expected_selection_crc


@pytest.mark.parametrize("given_up", [False, True], ids=["waiting", "given-up"])
async def test_our_tables_taken_over_by_another_nodes_select_are_a_mismatch(
    rig: Rig, injector: Injector, given_up: bool
) -> None:
    # A campaign selects the next trial's tables for the α where the running window ends;
    # another node's SELECT of the same banks (a replayed frame, or a forged one without
    # the angle) would make the board run them inside the window: the heartbeat shows the
    # CRC being selected, but not this request taking over at its angle. The same when
    # the wait was given up first (its trial failed): the selection is adopted only when
    # the board took over this request (issue 18: a walk-through row named the tables it
    # expected while the board ran the same CRC from a rogue SELECT).
    async with BoardClient(rig.transport, NODE) as board:
        await start_walking(board)
        expected = board.expected_selection_crc
        other = (await board.upload_tables(reference_codes(256) // 2)).bank
        assert board.status is not None
        target = board.status.alpha_rad + 60.0  # about a second away at 10 Hz
        selecting = asyncio.create_task(board.select_banks(other, other, switch_alpha_rad=target))
        await wait_until(lambda: board.status is not None and board.status.selection_pending)
        if given_up:
            selecting.cancel()
            with pytest.raises(asyncio.CancelledError):
                await selecting
        telemetry = board.telemetry()
        await telemetry.__anext__()
        injector.send(0x120, codec.encode_select(codec.make_select(other, other, 201)))
        with pytest.raises(TableMismatch) as info:
            async with asyncio.timeout(SETTLE_TIMEOUT_S):
                async for _ in telemetry:
                    pass
        assert info.value.expected == expected and info.value.selection == (other, other)
        if not given_up:
            with pytest.raises(TableMismatch):
                await selecting  # the wait for our own take-over ends with it
        assert board.expected_selection_crc == expected
        assert board.stats.table_mismatches == 1


async def test_our_selection_taken_over_early_by_a_board_that_stopped_is_ours(
    rig: Rig,
) -> None:
    # In operation a SELECT named for an angle ahead while walking forward; the move then
    # ends (or reverses) before the board gets there: a board at rest switches at once,
    # short of the angle, and that is still this client's selection (the soak had faulted
    # on it: "board runs a selection the host did not activate").
    async with BoardClient(rig.transport, NODE) as board:
        await start_walking(board)
        other = (await board.upload_tables(reference_codes(256) // 2)).bank
        assert board.status is not None
        target = board.status.alpha_rad + 60.0  # about a second away at 10 Hz
        selecting = asyncio.create_task(board.select_banks(other, other, switch_alpha_rad=target))
        await wait_until(lambda: board.status is not None and board.status.selection_pending)
        board.set_step_frequency(0.0)
        async with asyncio.timeout(SETTLE_TIMEOUT_S):
            result = await selecting
        assert result.switch_alpha_rad < target - 1.0  # taken over well short of the angle
        assert board.stats.table_mismatches == 0 and board.table_mismatch is None
        assert board.expected_selection_crc == result.crc32


async def test_a_rogue_selection_is_reported_as_a_table_mismatch(
    rig: Rig, injector: Injector
) -> None:
    async with BoardClient(rig.transport, NODE) as board:
        bank = await start_walking(board)
        expected = board.expected_selection_crc
        other = (await board.upload_tables(reference_codes(256) // 2)).bank
        telemetry = board.telemetry()
        await telemetry.__anext__()
        injector.send(0x120, codec.encode_select(codec.make_select(other, other, 200)))
        with pytest.raises(TableMismatch) as info:
            async with asyncio.timeout(SETTLE_TIMEOUT_S):
                async for _ in telemetry:
                    pass
        assert info.value.expected == expected and info.value.selection == (other, other)
        assert board.stats.table_mismatches == 1
        assert board.table_mismatch is not None
        with pytest.raises(TableMismatch):  # a trial started now would not count either
            await board.telemetry().__anext__()
        # the daemon's answer: select its own tables again
        await board.activate_bank(bank)
        assert board.table_mismatch is None and board.expected_selection_crc == expected
        again = board.telemetry()
        assert len(await again.__anext__()) > 0
        again.close()


async def test_a_rogue_estop_is_seen_within_a_heartbeat_and_never_cleared(
    rig: Rig, injector: Injector
) -> None:
    sim = rig.board
    assert sim is not None
    async with BoardClient(rig.transport, NODE) as board:
        await start_walking(board)
        telemetry = board.telemetry()
        await telemetry.__anext__()
        upload = asyncio.create_task(board.upload_tables(reference_codes(4096)))
        await wait_until(lambda: board.isotp_frames_sent > 100)
        sent = time.monotonic()
        injector.send(COMMAND_ID, codec.encode_command(codec.make_command(Command.ESTOP, 77)))
        with pytest.raises(BoardEStopped):
            async with asyncio.timeout(SETTLE_TIMEOUT_S):
                async for _ in telemetry:
                    pass
        seen_after = time.monotonic() - sent
        with pytest.raises(BoardEStopped):
            await upload  # the pending call too, not a later timeout
        assert board.estopped and board.stats.estops_seen == 1
        await asyncio.sleep(0.3)  # several heartbeats
        clears = [m for m in injector.frames
                  if split_id(m.arbitration_id) == (COMMAND_ID, NODE)
                  and codec.decode_command(m.data).command is Command.CLEAR_FAULT]
        assert clears == []  # the client never clears the latch on its own
        assert sim.state is BoardState.FAULT and FaultFlag.ESTOP in sim.fault_flags
        await board.clear_fault()  # an explicit call does
        await wait_until(lambda: not board.estopped)
    print(f"rogue e-stop seen by the client after {seen_after * 1e3:.0f} ms")
    assert seen_after < 1.0  # one heartbeat is 50 ms; far from the 7 s of a timeout


async def test_estop_now_goes_out_at_once_while_uploading_and_streaming(
    rig: Rig, injector: Injector
) -> None:
    async with BoardClient(rig.transport, NODE) as board:
        await start_walking(board)
        upload = asyncio.create_task(board.upload_tables(reference_codes(4096)))
        await wait_until(lambda: board.isotp_frames_sent > 200)
        called = time.time()
        acknowledged = board.estop_now()  # synchronous: the frame is on the bus on return
        returned = time.time()
        ack = await acknowledged
        assert ack.result is CommandResult.OK and ack.state is BoardState.FAULT
        with pytest.raises((BoardEStopped, UploadRejected)):
            await upload
    estops = [m for m in injector.frames if split_id(m.arbitration_id) == (COMMAND_ID, NODE)
              and codec.decode_command(m.data).command is Command.ESTOP]
    assert len(estops) == 1
    latency = estops[0].timestamp - called
    print(f"estop_now: frame on the bus {latency * 1e6:.0f} µs after the call "
          f"(call returned after {(returned - called) * 1e6:.0f} µs)")
    assert estops[0].timestamp <= returned  # sent before estop_now returned


async def test_a_transfer_cut_off_is_answered_incomplete(injector: Injector) -> None:
    channel: str = injector.bus.channel_id
    board_bus = can.Bus(interface="virtual", channel=channel)
    sim = SimulatedBoard(board_bus, NODE, IDEAL, isotp_timeout_s=0.2)
    sim.start()
    transport = CanTransport.open(BusConfig(interface="virtual", channel=channel))
    try:
        async with BoardClient(transport, NODE,
                               timeouts=ClientTimeouts(isotp_s=0.2)) as board:
            # 1. the host stalls after two frames (as a host process that hangs)
            payload = encode_transfer(reference_codes(256), 2, knot_hz=5.0)
            first = bytes([0x10 | (len(payload) >> 8), len(payload) & 0xFF]) + payload[:6]
            injector.send(ISOTP_HOST_TO_BOARD_ID, first)
            await asyncio.sleep(0.05)  # the board's flow control
            injector.send(ISOTP_HOST_TO_BOARD_ID, bytes([0x21]) + payload[6:13])
            await wait_until(lambda: sim.uploads_cut_off == 1)
            await asyncio.sleep(0.05)
            results = [codec.decode_upload_result(m.data) for m in injector.frames
                       if split_id(m.arbitration_id) == (UPLOAD_RESULT_ID, NODE)]
            assert results == [codec.UploadResultFrame(UploadStatus.INCOMPLETE, 2, 256, 0)]
            # 2. a frame of the client's own transfer is lost: the board says so at once
            assert board._uploader is not None
            stack = board._uploader.link.stack
            send = stack.txfn
            count = 0

            def lose_tenth(msg: object) -> None:
                nonlocal count
                count += 1
                if count != 10:
                    send(msg)

            stack.txfn = lose_tenth
            try:
                with pytest.raises(UploadRejected) as info:
                    await board.upload_table(reference_codes(1024), bank=1)
            finally:
                stack.txfn = send
            assert info.value.status is UploadStatus.INCOMPLETE
            # the board thread counts it on its own tick: it may follow the verdict
            await wait_until(lambda: sim.uploads_cut_off == 2)
            assert sim.banks[1] is None
            await board.upload_table(reference_codes(1024), bank=1)  # and a retry succeeds
    finally:
        transport.close()
        sim.stop()
        board_bus.shutdown()
