"""Red team, walk-through mode (``settle_s = 0``, the default): the forged-verdict and
rogue-selection attacks of test_table_integrity.py, which stop-and-go held and
walk-through broke in 10 of 11 attacked campaigns (issue 18), and the same campaigns
without an attacker (1 of 2 broke: an early switch's upload missing from table_sets).

Judged against the simulated board's own log of what ran from which sample:
- every trial row names the selection that ran for its whole window;
- every table of that selection has its table_sets row;
- no trial index twice, none skipped, no "UNIQUE constraint" fault.
"""

from __future__ import annotations

import asyncio
import contextlib
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import pytest

from piezo_ilc.drivers.protocol import codec
from piezo_ilc.drivers.protocol.constants import SELECT_ID, split_id
from piezo_ilc.service.api.models import AxisState
from piezo_ilc.service.axis import Axis
from piezo_ilc.sim_bus.board import SimulatedBoard
from tests.redteam.test_table_integrity import NODE, Attacker, _windows_ran_what_they_say
from tests.rig import actuator, boards, daemon_config, running_daemon

CAMPAIGNS = 10
TRIALS = 6
CAMPAIGN_TIMEOUT_S = 240.0
SNIPES_PER_CAMPAIGN = 3  # rogue selections right after one of the daemon's


class WalkThroughAttacker(Attacker):
    """The stop-and-go attacker, and: when the daemon selects tables (walking, between
    trials, while it learns and commits), a rogue selection of other banks right after,
    so the daemon's switch fails after its trial was judged (TableMismatch, a timeout)."""

    def __init__(self, channel: str, board: SimulatedBoard, rng: random.Random,
                 snipes: int) -> None:
        super().__init__(channel, fd=True)
        self.board, self.rng, self.snipes_left, self.sniped = board, rng, snipes, 0

    def on_message_received(self, msg: can.Message) -> None:
        super().on_message_received(msg)
        base, node = split_id(msg.arbitration_id)
        if node != NODE or base != SELECT_ID or self.snipes_left <= 0:
            return
        frame = codec.decode_select(msg.data)
        if frame.token >= 200 or self.rng.random() < 0.5:  # ours, or let this one be
            return
        others = [b for b in range(3) if self.board.banks[b] is not None
                  and b not in (frame.low, frame.high)]
        if others:
            self.snipes_left -= 1
            self.sniped += 1
            self.select(others[0], others[0])


@dataclass
class Tally:
    campaigns: int = 0
    trials: int = 0
    wrong_selection: list[str] = field(default_factory=list)
    missing_tables: list[str] = field(default_factory=list)
    index_problems: list[str] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)
    forged: int = 0
    rogue_selects: int = 0
    sniped: int = 0


@dataclass(frozen=True)
class TakeOver:
    """One selection taking over on the board: from which sample, what, by whose SELECT
    (tokens of 200 and more are the attacker's)."""

    sample: int
    crc: int
    banks: tuple[int, int]
    token: int


def _log_tables(board: SimulatedBoard) -> tuple[dict[int, set[int]], list[TakeOver]]:
    """Wrap the board's take-over (a test double's hook) to learn which table CRCs make
    up each selection CRC that ran, and who selected it when."""
    tables: dict[int, set[int]] = {}
    takeovers: list[TakeOver] = []
    original = board._take_over

    def take_over(banks: tuple[int, int], token: int, alpha_raw: int, offset: int = 0) -> None:
        original(banks, token, alpha_raw, offset)
        contents = [board.banks[b] for b in banks]
        tables[board.running_crc()] = {c.content.crc32 for c in contents if c is not None}
        takeovers.append(TakeOver(board.sample_index + offset, board.running_crc(), banks,
                                  token))

    board._take_over = take_over  # type: ignore[method-assign]
    return tables, takeovers


def _around(problem: str, takeovers: list[TakeOver]) -> str:
    """A wrong row's message with the take-overs near its window (what a reader needs to
    tell whose selection ran)."""
    try:
        first, last = (int(n) for n in problem.split("(samples ")[1].split(")")[0].split(".."))
    except (IndexError, ValueError):
        return problem
    span = last - first
    near = [t for t in takeovers if first - span <= t.sample <= last + span]
    return problem + "; take-overs near: " + ", ".join(
        f"{t.sample}:{t.crc:#x} banks {t.banks} token {t.token}" for t in near)


async def _run_campaign(axis: Axis, tally: Tally, attack: Any) -> None:
    """Start a campaign and carry it to its end as an operator would: resume when paused,
    start again after a fault (counted)."""
    await axis.start()
    loop = asyncio.get_running_loop()
    deadline = loop.time() + CAMPAIGN_TIMEOUT_S
    attacks = asyncio.create_task(attack()) if attack is not None else None
    last_fault: str | None = None
    try:
        while loop.time() < deadline:
            await asyncio.sleep(0.05)
            if axis.state is AxisState.IDLE and not axis.task_running:
                return
            if axis.state is AxisState.FAULT and axis.reason != last_fault:
                last_fault = axis.reason
                tally.faults.append(axis.reason or "?")
            if axis.state is AxisState.PAUSED:
                with contextlib.suppress(Exception):
                    await axis.resume()
            elif axis.state is AxisState.FAULT and not axis.task_running:
                with contextlib.suppress(Exception):
                    await axis.start()
        raise AssertionError(f"campaign not finished: {axis.state.value} ({axis.reason})")
    finally:
        if attacks is not None:
            attacks.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await attacks


async def _campaigns(tmp_path: Path, attacked: bool, seed: int) -> Tally:
    rng = random.Random(seed)
    tally = Tally()
    with boards(NODE, seed=seed) as (channel, (board,)):
        ran_tables, takeovers = _log_tables(board)
        config = daemon_config(tmp_path, [actuator(
            "x", channel, node_id=NODE,
            campaign={"trials": TRIALS, "step_frequencies_hz": [10.0, 17.0],
                      "cycles_per_trial": 5, "settle_s": 0.0},
            # ten forward campaigns walk about 6 mm: a travel that has room for them
            operation={"min_position_m": -0.1, "max_position_m": 0.1})],
            learning_worker="thread")
        async with running_daemon(config) as (daemon, _):
            axis = daemon.axes["x"]
            for number in range(CAMPAIGNS):
                attacker = (WalkThroughAttacker(channel, board, rng, SNIPES_PER_CAMPAIGN)
                            if attacked else None)

                async def attack(attacker: Attacker | None = attacker) -> None:
                    assert attacker is not None
                    while True:
                        await asyncio.sleep(rng.uniform(0.3, 0.9))
                        if axis.state is AxisState.RUNNING and board.selection is not None:
                            others = [b for b in range(3) if board.banks[b] is not None
                                      and (b, b) != board.selection]
                            if others:
                                attacker.select(others[0], others[0])

                try:
                    await _run_campaign(axis, tally, attack if attacked else None)
                finally:
                    if attacker is not None:
                        tally.forged += attacker.forged
                        tally.rogue_selects += attacker.selects
                        tally.sniped += attacker.sniped
                        attacker.close()
                tally.campaigns += 1
                print(f"campaign {number}: {len(tally.faults)} faults so far", flush=True)
            rows = daemon.ledger.trial_rows("x")
            raws = [daemon.ledger.raw_samples(r.id) for r in rows]
            recorded = {t.crc32 for t in daemon.ledger.table_sets("x")}
    tally.trials = len(rows)
    tally.wrong_selection = [_around(p, takeovers)
                             for p in _windows_ran_what_they_say(board, rows, raws)]
    for row in rows:
        missing = ran_tables.get(row.table_crc32 or 0, set()) - recorded
        if missing:
            tally.missing_tables.append(
                f"campaign {row.campaign_id} trial {row.trial_index} ran tables "
                f"{sorted(hex(c) for c in missing)} without a table_sets row")
    by_campaign: dict[int | None, list[int]] = {}
    for row in rows:
        by_campaign.setdefault(row.campaign_id, []).append(row.trial_index)
    for campaign_id, indices in by_campaign.items():
        if indices != list(range(TRIALS)):
            tally.index_problems.append(f"campaign {campaign_id}: trial indices {indices}")
    tally.index_problems += [f for f in tally.faults if "UNIQUE" in f]
    return tally


def _report(tally: Tally, what: str) -> None:
    print(f"\n{what}: {tally.campaigns} campaigns, {tally.trials} trials recorded; "
          f"{tally.forged} forged verdicts, {tally.rogue_selects} rogue selections "
          f"({tally.sniped} right after the daemon's own); "
          f"{len(tally.wrong_selection)} rows naming another selection than ran, "
          f"{len(tally.missing_tables)} ran tables missing from table_sets, "
          f"{len(tally.index_problems)} duplicate-index problems, "
          f"{len(tally.faults)} faults ({sorted(set(tally.faults))[:3]})")
    for problem in tally.wrong_selection:
        print("  " + problem)


@pytest.mark.slow
@pytest.mark.timeout(3000)
@pytest.mark.parametrize("attacked", [True, False], ids=["attacked", "no-attacker"])
async def test_walk_through_ledger_states_only_what_the_board_ran(
    tmp_path: Path, attacked: bool,
) -> None:
    tally = await _campaigns(tmp_path, attacked, seed=18 if attacked else 19)
    _report(tally, "attacked" if attacked else "no attacker")
    assert tally.campaigns == CAMPAIGNS
    if attacked:
        assert tally.rogue_selects > 0  # the attack happened
    assert tally.wrong_selection == []
    assert tally.missing_tables == []
    assert tally.index_problems == []
