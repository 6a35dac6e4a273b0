"""What the operation tests add to the rig: learned tables to start from, plants that
drift or jam (wrapped around the real plant, which stays as it is), window floors."""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from piezo_ilc.drivers.protocol.constants import ALPHA_SCALE_RAD, METRES_PER_COUNT
from piezo_ilc.service.axis.board import BankSwitch
from piezo_ilc.service.experiments.analysis import noise_floor
from piezo_ilc.service.learning import Learner, tracking_error, trend_deviation
from piezo_ilc.service.learning_config import LearningSettings
from piezo_ilc.service.ledger import (
    Ledger,
    NewState,
    RawSamples,
    StateSource,
    TrialRow,
    WindowKind,
)
from piezo_ilc.sim_bus.board import SimulatedBoard
from piezo_ilc.sim_bus.plant import (
    ActuatorParams,
    StepperPlant,
    load_actuator,
    run_trial,
)

SAMPLE_RATE_HZ = 10_000.0
MINUTE_S = 60.0


@functools.lru_cache(maxsize=1)
def learned_state_json(iterations: int = 12) -> str:
    """A state learned offline on the default simulated actuator (1, 10, 21, 17 Hz
    trials, as the default campaign): the tables a lab has after its campaign."""
    params = load_actuator("default")
    learner = Learner(LearningSettings().to_config())
    state = learner.initial_state()
    for index in range(iterations):
        f = (1.0, 10.0, 21.0, 17.0)[index % 4]
        record = run_trial(params, learner.tables(state).volts, f, max(1.0, 2.0 / f),
                           seed=100 + index)
        state = learner.learn(state, record.alpha, record.position_measured).state
    return state.to_json()


def seed_ledger(path: Path, actuator: str = "x") -> None:
    """Store the learned state as the actuator's current one (before the daemon starts)."""
    ledger = Ledger(path)
    try:
        ledger.save_state(actuator, None, NewState(
            12, learned_state_json(), LearningSettings().model_dump_json(),
            StateSource.LEARNED))
    finally:
        ledger.close()


class DriftingPlant:
    """The real plant behind a drifting shear gain: s1 scaled by 1 + r·t, s2 by 1 − r·t.

    A common drift of both shears changes the step, which e_td's trendline removes (an
    offline check: 1 % on both gives +0.01 nm RMS(e_td) at 21 Hz); groups drifting apart
    change the α-periodic shape (1 % apart: 1.1 -> 3.0 nm), which is what learning in
    operation must follow.
    """

    def __init__(self, plant: StepperPlant, rate_per_s: float) -> None:
        self.plant = plant
        self.rate_per_s = rate_per_s
        self.samples = 0

    def step(self, volts: npt.NDArray[np.float64]) -> Any:
        n = volts.shape[1]
        t = (self.samples + np.arange(n)) / SAMPLE_RATE_HZ
        self.samples += n
        drifted = np.array(volts, dtype=np.float64)
        drifted[2] *= 1.0 + self.rate_per_s * t
        drifted[3] *= 1.0 - self.rate_per_s * t
        return self.plant.step(drifted)


def drifting_plants(percent_per_minute: float, params: ActuatorParams | None = None) -> Any:
    """A SimulatedBoard plant factory: seed -> DriftingPlant of the default actuator."""
    actuator = params if params is not None else load_actuator("default")
    rate = percent_per_minute / 100.0 / MINUTE_S
    return lambda seed: DriftingPlant(StepperPlant(actuator, seed), rate)


class JammablePlant:
    """The real plant whose shears freeze once ``jam()`` is called: the clamps keep
    stepping, the mover does not move any more (a blocked stage)."""

    def __init__(self, plant: StepperPlant) -> None:
        self.plant = plant
        self.jammed = False
        self._held: npt.NDArray[np.float64] | None = None

    def jam(self) -> None:
        self.jammed = True

    def step(self, volts: npt.NDArray[np.float64]) -> Any:
        applied = np.array(volts, dtype=np.float64)
        if self.jammed:
            if self._held is None:
                self._held = applied[2:4, :1].copy()
            applied[2:4] = self._held
        return self.plant.step(applied)


def window_floor(raw: RawSamples, metres_per_count: float, seed: int = 0) -> float:
    """The noise floor of RMS(e_td) for a window's own f_α profile (the plant without its
    α-reproducible disturbances, driven exactly as the window walked)."""
    t = raw.time_s - raw.time_s[0]
    marks = np.searchsorted(t, np.arange(0.0, t[-1], 0.005))
    rate = np.abs(np.diff(raw.alpha[marks]) / np.diff(t[marks])) / (2 * math.pi)
    times = 0.5 * (t[marks][1:] + t[marks][:-1])

    def f_alpha(x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        return np.interp(x, times, rate)

    return noise_floor(load_actuator("default"), f_alpha, float(t[-1]), seed=seed)


def window_rms_td(raw: RawSamples, metres_per_count: float, kappa: float = 3e-7) -> float:
    """RMS(e_td) of a window from its raw samples (direction-independent)."""
    position = raw.counts.astype(np.float64) * metres_per_count
    error = tracking_error(raw.alpha, position, kappa)
    return float(np.sqrt(np.mean(trend_deviation(raw.alpha, error) ** 2)))


@dataclass(frozen=True)
class BoardRecords:
    """What a simulated board recorded of a run (kept once the board is gone)."""

    bank_switches: list[tuple[tuple[int, int], float, int]]  # (banks, alpha, token)
    selection_log: list[tuple[int, int]]  # (first sample index, selection CRC)
    truth: tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]]

    @classmethod
    def of(cls, board: SimulatedBoard) -> BoardRecords:
        """Copies of the board's records (``keep_truth`` for the samples)."""
        return cls(list(board.bank_switches), list(board.selection_log), board.truth_arrays())


@dataclass(frozen=True)
class DriftRun:
    """What a drifting operating run left: its windows and how the tables switched."""

    learning: bool
    windows: list[TrialRow]
    raw: dict[int, RawSamples]  # trial id -> raw samples (the newest windows)
    updates_applied: int
    switches: list[BankSwitch]  # where the operation's updates took over
    board: BoardRecords  # what the simulated board itself recorded
    samples_lost: int
    moves: int
    board_seconds: float


async def drifting_run(tmp_path: Path, *, learning: bool, seconds: float = MINUTE_S,
                       percent_per_minute: float = 1.0, seed: int = 0) -> DriftRun:
    """Random moves within ±50 µm at up to 21 Hz for ``seconds`` of board time on a board
    whose shear gains drift apart, starting from learned tables."""
    from piezo_ilc.service.axis.positioning import run_moves
    from tests.rig import actuator, boards, daemon_config, running_daemon

    seed_ledger(tmp_path / "ledger.sqlite3")
    rng = np.random.default_rng(seed)
    with boards(1, plant=drifting_plants(percent_per_minute), keep_truth=True,
                seed=seed) as (channel, (board,)):
        config = daemon_config(tmp_path, [actuator("x", channel, operation={
            "min_position_m": -60e-6, "max_position_m": 60e-6, "learning": learning})],
            learning_worker="thread", ledger={"path": str(tmp_path / "ledger.sqlite3"),
                                              "raw_sample_retention_trials": 400})
        async with running_daemon(config) as (daemon, _):
            axis = daemon.axes["x"]
            moves = 0
            while board.board_time_s < seconds:
                await run_moves(axis, [float(rng.uniform(-50e-6, 50e-6))], hold_s=0.05)
                moves += 1
            updates = axis.operation.updates_applied
            switches = list(axis.operation.switches)
            session = axis.board.session
            lost = session.client.stats.samples_lost if session is not None else -1  # type: ignore[attr-defined]
            elapsed = board.board_time_s
        records = BoardRecords.of(board)
    ledger = Ledger(tmp_path / "ledger.sqlite3", read_only=True)
    try:
        rows = ledger.trial_rows("x", kind=WindowKind.OPERATION)
        raw = {row.id: r for row in rows if (r := ledger.raw_samples(row.id)) is not None}
    finally:
        ledger.close()
    return DriftRun(learning, rows, raw, updates, switches, records, lost, moves,
                    elapsed)


@dataclass(frozen=True)
class WindowFigures:
    """Forward operation windows of one stretch of a run."""

    count: int
    rms_td_m: float  # mean RMS(e_td)
    floor_ratio: float  # mean RMS(e_td) / floor (each floor for the window's own f_α)


def window_figures(run: DriftRun, *, first_s: float | None = None, last_s: float | None = None,
                   steady: bool = False) -> WindowFigures:
    """The forward windows of the first or last seconds (board time) of a run;
    ``steady``: only those walked at a nearly constant speed (max/min <= 1.2)."""
    starts = [float(raw.time_s[0]) for raw in run.raw.values()]
    begin, end = min(starts), max(starts)
    chosen = []
    for row in run.windows:
        raw = run.raw.get(row.id)
        if raw is None:
            continue
        profile = json.loads(row.profile_json)
        if profile["direction"] != 1:
            continue
        if steady and not profile["max_hz"] <= 1.2 * profile["min_hz"]:
            continue
        t0 = float(raw.time_s[0])
        if (first_s is not None and t0 > begin + first_s) or (
                last_s is not None and t0 < end - last_s):
            continue
        chosen.append((row, raw))
    rms = [window_rms_td(raw, METRES_PER_COUNT) for _, raw in chosen]
    ratios = [r / window_floor(raw, METRES_PER_COUNT, seed=row.id)
              for r, (row, raw) in zip(rms, chosen, strict=True)]
    if not chosen:
        return WindowFigures(0, math.nan, math.nan)
    return WindowFigures(len(chosen), float(np.mean(rms)), float(np.mean(ratios)))


def check_switches_while_walking(
    switches: list[BankSwitch], board: BoardRecords
) -> float:
    """Every update switched in at a cycle boundary the board confirms (the first sample
    past it), walking (> 1 Hz over the 20 ms before it), no sample missing across it;
    returns the slowest speed [Hz] seen at a switch."""
    seq, alpha_raw, _ = board.truth
    alpha = alpha_raw * ALPHA_SCALE_RAD
    time_s = seq / SAMPLE_RATE_HZ
    recorded = np.array([a for _, a, _ in board.bank_switches])
    first_samples = [index for index, _ in board.selection_log]
    one_sample = 2 * math.pi * 21.0 / SAMPLE_RATE_HZ + ALPHA_SCALE_RAD  # at the top speed
    slowest = math.inf
    for switch in switches:
        at = switch.alpha_rad
        boundary = 2 * math.pi * round(at / (2 * math.pi))
        assert abs(at - boundary) <= one_sample, switch  # the first sample past a boundary
        j = int(np.argmin(np.abs(recorded - at)))
        assert abs(recorded[j] - at) < 1e-9, switch  # the board switched there
        k = int(np.searchsorted(seq, first_samples[j]))
        before = slice(max(0, k - 200), k)
        speed = abs(float(alpha[before][-1] - alpha[before][0])) / (
            2 * math.pi * float(time_s[before][-1] - time_s[before][0]))
        slowest = min(slowest, speed)
        assert speed > 1.0, (switch, speed)
        assert np.all(np.diff(seq[max(0, k - 1000):k + 1000]) == 1), switch
    return slowest
