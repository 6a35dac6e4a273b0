"""Rate-aware tables on the board: three banks with knots, the blended selection, the
switch at a named angle, and what the board refuses; over the virtual bus."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import can
import numpy as np
import numpy.typing as npt
import pytest

from piezo_ilc.drivers.bus import BusConfig, CanTransport
from piezo_ilc.drivers.client import BoardClient
from piezo_ilc.drivers.errors import CommandNacked, UploadRejected
from piezo_ilc.drivers.protocol.constants import (
    ALPHA_SCALE_RAD,
    DAC_CODE_MAX,
    DAC_FULL_SCALE_V,
    SAMPLE_RATE_HZ,
    BoardState,
    CommandResult,
    UploadStatus,
)
from piezo_ilc.drivers.protocol.tables import sample_tables
from piezo_ilc.sim_bus.board import SimulatedBoard
from piezo_ilc.sim_bus.board_plant import PlantOutput, TableFollowingPlant
from tests.bus.conftest import reference_codes, wait_until

TWO_PI = 2.0 * math.pi


@dataclass
class Tick:
    """What the board computed in one tick: α before it, f in use, the output volts."""

    alpha_before: float
    step_frequency_hz: float
    volts: npt.NDArray[np.float64]

    def alpha(self) -> npt.NDArray[np.float64]:
        n = self.volts.shape[1]
        # the board's own arithmetic (sim_bus.board.SimulatedBoard._advance)
        result: npt.NDArray[np.float64] = self.alpha_before + (
            TWO_PI * self.step_frequency_hz / SAMPLE_RATE_HZ) * np.arange(1, n + 1)
        return result


@dataclass
class RecordingPlant:
    """The ideal plant, keeping every tick's output of the board that drives it."""

    board: list[SimulatedBoard] = field(default_factory=list)
    ticks: list[Tick] = field(default_factory=list)
    inner: TableFollowingPlant = field(default_factory=TableFollowingPlant)

    def step(self, volts: npt.NDArray[np.float64]) -> PlantOutput:
        if self.board:
            sim = self.board[0]
            self.ticks.append(Tick(sim.alpha_rad, sim.step_frequency_hz, np.array(volts)))
        return self.inner.step(volts)


@dataclass
class BankRig:
    sim: SimulatedBoard
    plant: RecordingPlant
    transport: CanTransport
    channel: str


@pytest.fixture
def bank_rig() -> Iterator[BankRig]:
    channel = f"banks-{id(object())}"
    plant = RecordingPlant()
    board_bus = can.Bus(interface="virtual", channel=channel)
    sim = SimulatedBoard(board_bus, 2, lambda _seed: plant, fd=True)
    plant.board.append(sim)
    sim.start()
    transport = CanTransport.open(BusConfig(interface="virtual", channel=channel, fd=True))
    try:
        yield BankRig(sim, plant, transport, channel)
    finally:
        transport.close()
        sim.stop()
        board_bus.shutdown()


def _volts(codes: npt.NDArray[np.int16]) -> npt.NDArray[np.float64]:
    result: npt.NDArray[np.float64] = codes.astype(np.float64) * (DAC_FULL_SCALE_V / DAC_CODE_MAX)
    return result


def _variant(seed: int, length: int = 256) -> npt.NDArray[np.int16]:
    """Reference tables plus a seeded ripple: banks that differ everywhere."""
    base = reference_codes(length).astype(np.int64)
    ripple = np.random.default_rng(seed).integers(-2000, 2000, base.shape)
    return np.clip(base + ripple, -32000, 32000).astype(np.int16)


async def _walk_at(board: BoardClient, hz: float) -> None:
    board.set_step_frequency(hz)
    await wait_until(lambda: board.status is not None and board.status.state is BoardState.WALKING
                 and board.status.step_frequency_hz == pytest.approx(hz, abs=1e-3))


def _samples(ticks: list[Tick], hz: float) -> tuple[npt.NDArray[np.float64],
                                                    npt.NDArray[np.float64]]:
    """α and volts of the ticks run at ``hz``."""
    chosen = [t for t in ticks if t.step_frequency_hz == hz]
    assert chosen, f"no tick at {hz} Hz"
    return (np.concatenate([t.alpha() for t in chosen]),
            np.concatenate([t.volts for t in chosen], axis=1))


async def test_board_outputs_the_blend_of_two_banks_by_log_frequency(bank_rig: BankRig) -> None:
    low_codes, high_codes = _variant(1), _variant(2, 512)  # lengths may differ
    async with BoardClient(bank_rig.transport, 2, fd=True) as board:
        low = await board.upload_table(low_codes, bank=0, knot_hz=2.0)
        high = await board.upload_table(high_codes, bank=1, knot_hz=8.0)
        assert (low.knot_hz, high.knot_hz) == (pytest.approx(2.0), pytest.approx(8.0))
        assert board.status is not None
        assert [b.knot_hz for b in board.status.banks] == [
            pytest.approx(2.0), pytest.approx(8.0), None]
        selected = await board.select_banks(0, 1)  # standing still: at once
        assert selected.crc32 == board.status.selection_crc == board.expected_selection_crc
        await board.enable()
        for hz in (1.0, 4.0, 16.0):
            await _walk_at(board, hz)
            await asyncio.sleep(0.05)
        await board.stop()
    for hz, w in ((1.0, 0.0), (4.0, 0.5), (16.0, 1.0)):  # w = ln(f/2) / ln(8/2), clipped
        alpha, volts = _samples(bank_rig.plant.ticks, hz)
        expected = ((1 - w) * sample_tables(_volts(low_codes), alpha)
                    + w * sample_tables(_volts(high_codes), alpha))
        np.testing.assert_allclose(volts, expected, rtol=0, atol=1e-9)


async def test_switch_at_a_named_angle_takes_all_channels_at_one_sample(bank_rig: BankRig) -> None:
    first_codes, second_codes = _variant(3), _variant(4)
    async with BoardClient(bank_rig.transport, 2, fd=True) as board:
        await board.upload_table(first_codes, bank=0)
        await board.select_banks(0, 0)
        await board.enable()
        await _walk_at(board, 5.0)
        await board.upload_table(second_codes, bank=2)  # while walking: a free bank
        assert board.status is not None
        target = board.status.alpha_rad + 2.3  # not a cycle boundary
        selecting = asyncio.create_task(board.select_banks(2, 2, switch_alpha_rad=target))
        await wait_until(lambda: board.status is not None and board.status.selection_pending)
        pending = board.status.selection_status
        assert pending.pending and pending.selection == (2, 2)
        assert pending.alpha_rad == pytest.approx(target, abs=ALPHA_SCALE_RAD)
        result = await selecting
        await board.stop()
    step = TWO_PI * 5.0 / SAMPLE_RATE_HZ
    # the first sample at or beyond the angle, within one sample of it
    assert target - ALPHA_SCALE_RAD <= result.switch_alpha_rad < target + step + ALPHA_SCALE_RAD
    assert result.requested_alpha_rad == target and result.selection == (2, 2)
    alpha, volts = _samples(bank_rig.plant.ticks, 5.0)
    before = np.rint(alpha / ALPHA_SCALE_RAD) < round(target / ALPHA_SCALE_RAD)
    assert before.any() and (~before).any()
    np.testing.assert_allclose(volts[:, before], sample_tables(_volts(first_codes),
                                                               alpha[before]), atol=1e-9)
    np.testing.assert_allclose(volts[:, ~before], sample_tables(_volts(second_codes),
                                                                alpha[~before]), atol=1e-9)


async def test_three_banks_let_the_host_walk_the_knots(bank_rig: BankRig) -> None:
    # (0, 1) runs while bank 2 is written; then (1, 2) runs and bank 0 is free again
    async with BoardClient(bank_rig.transport, 2, fd=True) as board:
        await board.upload_table(_variant(5), bank=0, knot_hz=2.0)
        await board.upload_table(_variant(6), bank=1, knot_hz=4.0)
        await board.select_banks(0, 1)
        await board.enable()
        await _walk_at(board, 3.0)
        assert board.free_banks() == [2]
        for bank in (0, 1):
            with pytest.raises(UploadRejected) as running:
                await board.upload_table(_variant(7), bank=bank)
            assert running.value.status is UploadStatus.BANK_ACTIVE
        await board.upload_table(_variant(7), bank=2, knot_hz=8.0)
        assert board.status is not None
        target = board.status.alpha_rad + 20.0
        selecting = asyncio.create_task(board.select_banks(1, 2, switch_alpha_rad=target))
        await wait_until(lambda: board.status is not None and board.status.selection_pending)
        with pytest.raises(UploadRejected) as pending:
            await board.upload_table(_variant(8), bank=2)  # waits to take over
        assert pending.value.status is UploadStatus.BUSY
        await selecting
        assert board.free_banks() == [0]
        await board.upload_table(_variant(8), bank=0, knot_hz=16.0)
        await board.stop()
    assert [s[0] for s in bank_rig.sim.bank_switches] == [(0, 1), (1, 2)]


async def test_what_the_board_refuses_to_select_or_enable(bank_rig: BankRig) -> None:
    async with BoardClient(bank_rig.transport, 2, fd=True) as board:
        with pytest.raises(CommandNacked) as no_selection:
            await board.enable()
        assert no_selection.value.reason is CommandResult.NO_TABLE
        with pytest.raises(CommandNacked) as empty:
            await board.select_banks(0, 0)
        assert empty.value.reason is CommandResult.NO_TABLE
        await board.upload_table(_variant(1), bank=0, knot_hz=8.0)
        await board.upload_table(_variant(2), bank=1, knot_hz=2.0)
        await board.upload_table(_variant(3), bank=2)
        for low, high in ((0, 1), (0, 2), (2, 0)):  # knots reversed, a bank without one
            with pytest.raises(CommandNacked) as refused:
                await board.select_banks(low, high)
            assert refused.value.reason is CommandResult.BAD_SELECTION
        assert board.status is not None and board.status.selection is None
        await board.select_banks(1, 0)
        await board.enable()
