"""Red team, over the bus: a daemon runs a campaign while another node forges upload
verdicts, switches the board's tables behind its back, and a rogue host uploads a valid
table of its own (inverted shears) and selects it. Afterwards the ledger may state only
what the board really ran: every recorded trial's table CRC is the one the board ran for
the whole window, as the board itself logged it (issue 13 item 1)."""

from __future__ import annotations

import asyncio
import contextlib
import random
from pathlib import Path

import can
import numpy as np
import pytest

from piezo_ilc.drivers.bus import BusConfig, CanTransport
from piezo_ilc.drivers.client import BoardClient
from piezo_ilc.drivers.errors import BoardError
from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import (
    SAMPLE_RATE_HZ,
    SELECT_ID,
    UPLOAD_RESULT_ID,
    UploadStatus,
    frame_id,
    isotp_ids,
    split_id,
)
from piezo_ilc.service.api.models import AxisState
from piezo_ilc.service.learning import nominal_tables
from piezo_ilc.sim_bus.board import SimulatedBoard
from tests.rig import actuator, boards, daemon_config, running_daemon

NODE = 1
TRIALS = 8
FORGED_VERDICTS = 2


class Attacker(can.Listener):
    """Another node: forges an ACCEPTED verdict the moment the daemon starts a transfer,
    and switches the board to other banks when told."""

    def __init__(self, channel: str, fd: bool) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.fd = fd
        self.forged = 0
        self.selects = 0
        self._transfer_seen = False
        self.notifier = can.Notifier(self.bus, [self], timeout=0.05)

    def on_message_received(self, msg: can.Message) -> None:
        base, node = split_id(msg.arbitration_id)
        if node != NODE or base != isotp_ids(fd=self.fd)[0]:
            return
        first_frame = (msg.data[0] >> 4) == 1
        # A node that forged every verdict would stop every upload (a denial of service
        # any node can mount on a shared bus); integrity, not availability, is tested.
        if first_frame and not self._transfer_seen and self.forged < FORGED_VERDICTS:
            self._transfer_seen = True
            self.forged += 1  # a verdict for a table the board has not got yet
            verdict = codec.UploadResultFrame(UploadStatus.ACCEPTED, 2, 1024, 0x44DCC7BA)
            self._send(UPLOAD_RESULT_ID, codec.encode_upload_result(verdict))
        elif not first_frame:
            self._transfer_seen = False

    def select(self, low: int, high: int) -> None:
        self.selects += 1
        self._send(SELECT_ID, codec.encode_select(codec.make_select(low, high, 200 + low)))

    def _send(self, base: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=frame_id(base, NODE), data=data,
                                  is_extended_id=False))

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()


async def _rogue_host_upload(channel: str, board: SimulatedBoard) -> int | None:
    """Another host: a valid table (shears inverted) into a bank the daemon does not run,
    then selected. Returns its CRC (None when the board was busy: try again later)."""
    transport = CanTransport.open(BusConfig("virtual", channel, fd=True))
    client = BoardClient(transport, NODE, fd=True)
    try:
        await client.connect()
        codes = nominal_tables(table_length=1024).to_dac_codes()
        codes[2:] = -codes[2:]
        free = client.free_banks()
        if not free:
            return None
        result = await client.upload_table(codes, bank=free[0])
        await client.select_banks(free[0], free[0])
        return int(result.crc32)
    except BoardError:
        return None  # the board refused (busy, e-stopped): nothing was selected
    finally:
        with contextlib.suppress(BoardError):
            await client.close()
        transport.close()


def _windows_ran_what_they_say(board: SimulatedBoard, rows: list, raws: list) -> list[str]:
    """Every trial row's CRC against the board's own log of what ran from which sample."""
    log: list[tuple[int, int]] = []
    for start, crc in sorted(board.selection_log):
        if not log or log[-1][1] != crc:  # a switch to identical tables changes nothing
            log.append((start, crc))
    starts = np.array([s for s, _ in log])
    problems = []
    held = {crc for _, crc in log}
    for row, raw in zip(rows, raws, strict=True):
        if row.table_crc32 not in held:
            problems.append(f"trial {row.trial_index}: CRC {row.table_crc32:#x} never ran")
            continue
        if raw is None or raw.time_s.size == 0:
            continue
        first, last = (round(t * SAMPLE_RATE_HZ) for t in (raw.time_s[0], raw.time_s[-1]))
        k = int(np.searchsorted(starts, first, side="right")) - 1
        running, until = log[k][1], (log[k + 1][0] if k + 1 < len(log) else None)
        if running != row.table_crc32 or (until is not None and last >= until):
            problems.append(
                f"trial {row.trial_index} (samples {first}..{last}) recorded CRC "
                f"{row.table_crc32:#x}; the board ran {running:#x} from {log[k][0]}"
                + ("" if until is None else f" until {until}"))
    return problems


@pytest.mark.slow
@pytest.mark.timeout(600)
async def test_under_attack_the_ledger_states_only_what_the_board_ran(tmp_path: Path) -> None:
    rng = random.Random(13)
    with boards(NODE) as (channel, (board,)):
        config = daemon_config(tmp_path, [actuator(
            "x", channel, autostart=True,
            campaign={"trials": TRIALS, "step_frequencies_hz": [10.0], "cycles_per_trial": 5,
                      "settle_s": 0.05})])
        attacker = Attacker(channel, fd=True)
        rogue_crcs: list[int] = []
        try:
            async with running_daemon(config) as (daemon, _):
                axis = daemon.axes["x"]

                async def attack() -> None:
                    while True:
                        await asyncio.sleep(rng.uniform(0.3, 0.9))
                        if axis.state is AxisState.RUNNING and board.selection is not None:
                            if rng.random() < 0.3 and not rogue_crcs:
                                crc = await _rogue_host_upload(channel, board)
                                if crc is not None:
                                    rogue_crcs.append(crc)
                            else:  # switch to a bank the daemon did not select
                                others = [b for b in range(3) if board.banks[b] is not None
                                          and (b, b) != board.selection]
                                if others:
                                    attacker.select(others[0], others[0])

                attacks = asyncio.create_task(attack())
                try:
                    async def finished() -> bool:
                        if axis.state is AxisState.PAUSED:  # the operator carries on
                            with contextlib.suppress(Exception):
                                await axis.resume()
                        return axis.state is AxisState.IDLE

                    for _ in range(2400):
                        if await finished():
                            break
                        await asyncio.sleep(0.1)
                finally:
                    attacks.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await attacks
                assert axis.state is AxisState.IDLE, axis.reason
                rows = daemon.ledger.trial_rows("x")
                raws = [daemon.ledger.raw_samples(r.id) for r in rows]
                stats = axis.board.session.client.stats  # type: ignore[union-attr]
        finally:
            attacker.close()
    problems = _windows_ran_what_they_say(board, rows, raws)
    print(f"\n{attacker.forged} forged verdicts, {attacker.selects} rogue selections, "
          f"{len(rogue_crcs)} rogue uploads; daemon saw {stats.table_mismatches} table "
          f"mismatches, {stats.uploads_unconfirmed} unconfirmed uploads; "
          f"{len(rows)} trials recorded, {len(board.selection_log)} selections ran")
    assert attacker.forged > 0 and attacker.selects > 0  # the attacks happened
    assert stats.table_mismatches > 0  # ... and were seen
    assert [r.trial_index for r in rows] == list(range(TRIALS))
    assert not problems, problems
    assert not any(r.table_crc32 in rogue_crcs for r in rows)
