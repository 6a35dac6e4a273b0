"""Acceptance of issue 19: the paper's campaign learns to the noise floor on classic CAN
(1 kHz dithered telemetry) as on CAN FD, walking forward and backward.

The daemon runs an alternating campaign on the simulated board over the in-process
virtual bus: 40 trials at 1, -1, 10, -10, 21, -21, 17, -17 Hz, so each direction walks the
paper's 20-trial campaign (1, 10, 21, 17 Hz five times) and the mover stays near where it
started; then trials at the unvisited 5 and 14 Hz, both ways. Figures are judged in board
time against floors computed for the bus's telemetry (the same trial on the actuator with
only the measurement left, sampled as the bus samples it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.drivers.protocol.constants import TELEMETRY_CLASSIC_DECIMATION
from piezo_ilc.service.api.models import AxisState, SetParams, TrialPayload
from piezo_ilc.service.axis import Axis
from piezo_ilc.service.experiments.analysis import rms
from piezo_ilc.service.learning import tracking_error, trend_deviation
from piezo_ilc.sim_bus.board import dither_offsets
from piezo_ilc.sim_bus.plant import load_actuator, run_trial
from piezo_ilc.sim_bus.plant.reference import reference_tables
from tests.rig import boards, daemon_config, running_daemon, wait_for, wait_state

ALTERNATING_HZ = [1.0, -1.0, 10.0, -10.0, 21.0, -21.0, 17.0, -17.0]
TRIALS = 40  # 20 per direction: the paper's campaign each way
UNVISITED_HZ = [5.0, -5.0, 14.0, -14.0]
RMS_ERROR_FACTOR = 3.0
RMS_TREND_FACTOR = 1.2
GROWTH_LIMIT = 1.5  # no trial worse than this times the best before it at a comparable f
COMPARABLE = 0.2  # the divergence guard's frequency_match: signed, within 20 %
BOARD_RATE_HZ = 10_000
FLOOR_SEED = 11
WATCHDOG_S = 1.0  # the simulated board's set-point watchdog: generous, see the test
PLAN_TOLERANCE = 0.005  # a window's walked mean |f| within 0.5 % of its plan
MAX_FAULTS = 8  # board faults (host timeouts under load) resumed before giving up


def floors(f_hz: float, samples: int, fd: bool) -> tuple[float, float]:
    """RMS(e) and RMS(e_td) floors [m] of a trial of ``samples`` telemetry samples at
    ``f_hz``: the actuator with only encoder noise and quantisation left, driven exactly,
    its 10 kHz record kept whole (FD) or one dithered sample per block of ten (classic)."""
    clean = load_actuator("default").measurement_only()
    block = 1 if fd else TELEMETRY_CLASSIC_DECIMATION
    record = run_trial(clean, reference_tables(clean), f_hz, samples * block / BOARD_RATE_HZ,
                       seed=FLOOR_SEED)
    alpha, position = np.asarray(record.alpha), np.asarray(record.position_measured)
    if not fd:
        seq = np.arange(alpha.size)
        keep = seq % block == dither_offsets(seq // block, FLOOR_SEED)
        alpha, position = alpha[keep], position[keep]
    error = tracking_error(alpha, position, record.step_size_m_per_rad)
    return rms(error), rms(trend_deviation(alpha, error))


async def run_through_board_faults(axis: Axis, done: Callable[[], bool], faults: list[str],
                                   timeout_s: float) -> None:
    """Wait until ``done()`` or the axis stops for another reason; a board fault (a bank
    switch or probe not answered in time on the loaded machine: host wall-clock, not
    learning) is recorded in ``faults`` and the campaign resumed once the board is back,
    as an operator would. A divergence-guard pause is never resumed."""
    stopped = (AxisState.IDLE, AxisState.FAULT, AxisState.PAUSED)
    while True:
        await wait_for(lambda: done() or axis.state in stopped,
                       f"the campaign (is {axis.state.value}, {axis.reason!r})", timeout_s)
        if done() or axis.state is AxisState.IDLE:
            return
        reason = axis.reason or ""
        if not reason.startswith(("board fault", "board back")) or len(faults) >= MAX_FAULTS:
            return
        faults.append(reason)
        await wait_state(axis, AxisState.PAUSED, timeout_s=120.0)
        if not (axis.reason or "").startswith("board back"):
            return
        await axis.resume()


def worst_growth(trials: list[TrialPayload]) -> tuple[float, str]:
    """The largest RMS(e_td) of a trial over the best one before it at a comparable
    (same-sign, within 20 %) step frequency, and which trial it was."""
    worst, where = 0.0, "none"
    for k, trial in enumerate(trials):
        assert trial.metrics is not None
        f = trial.mean_step_frequency_hz
        before = [t.metrics.rms_trend_deviation_m for t in trials[:k] if t.metrics is not None
                  and abs(t.mean_step_frequency_hz - f)
                  <= COMPARABLE * max(abs(f), abs(t.mean_step_frequency_hz))]
        if before:
            ratio = trial.metrics.rms_trend_deviation_m / min(before)
            if ratio > worst:
                worst, where = ratio, f"trial {trial.trial_index} at {f:g} Hz"
    return worst, where


# Issue 19 is open on classic CAN at ±1 Hz: RMS(e_td) ended 1.21, 1.29 and 1.44 x its floor
# (limit 1.2) in 3 of 11 runs on record (the last in a CI run of 288d3a6: 1.29 at 1 Hz);
# the other runs pass. The run stays, its failure reported (XFAIL) until that is found;
# FD must pass.
CLASSIC_OPEN = pytest.mark.xfail(
    reason="issue 19 open: classic CAN +-1 Hz RMS(e_td) above 1.2x its floor in 3 of 11 runs",
    strict=False)


@pytest.mark.slow  # > 20 s: two campaigns of 40 trials (CI's slow step)
@pytest.mark.timeout(900)
@pytest.mark.parametrize("fd", [pytest.param(False, marks=CLASSIC_OPEN), True],
                         ids=["classic", "fd"])
async def test_alternating_campaign_learns_both_directions_on_either_bus(
    tmp_path: Path, fd: bool, record_property: Callable[[str, object], None]
) -> None:
    # The board's set-point watchdog (100 ms by default) halts it when the host's 50 Hz
    # set-point stream stalls: on a loaded machine that cut into trials (measured: three
    # FD trials of 40 walked 2-8 % slow in part, RMS(e_td) 2.4-2.6x the floor, judged as
    # learning). The learning is judged here, so the watchdog waits a second; every trial
    # must still have walked its plan (checked from its samples, in board time).
    with boards(1, seed=3, fd=fd, watchdog_s=WATCHDOG_S) as (channel, simulated):
        config = daemon_config(tmp_path, [{
            "name": "x", "node_id": 1, "fd": fd, "autostart": True,
            "bus": {"interface": "virtual", "channel": channel, "fd": fd},
            "campaign": {"trials": TRIALS, "step_frequencies_hz": ALTERNATING_HZ},
        }])
        faults: list[str] = []
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await run_through_board_faults(axis, lambda: False, faults, 600.0)
            assert axis.state is AxisState.IDLE, axis.reason  # no divergence-guard pause
            assert axis.reason == "campaign finished"
            knots = sorted(axis.learning.knot_frequencies_hz)
            await axis.set_params(SetParams(step_frequencies_hz=UNVISITED_HZ))
            await axis.start()
            await run_through_board_faults(
                axis, lambda: len(recorder.trials_of("x")) >= TRIALS + len(UNVISITED_HZ),
                faults, 240.0)
            assert len(recorder.trials_of("x")) >= TRIALS + len(UNVISITED_HZ), axis.reason
            await axis.stop()
        watchdog_trips = simulated[0].watchdog_trips

    trials = recorder.trials_of("x")[:TRIALS]
    unvisited = recorder.trials_of("x")[TRIALS:TRIALS + len(UNVISITED_HZ)]
    assert [t.trial_index for t in trials] == list(range(TRIALS))
    assert all(t.update_applied for t in trials), [t.reason for t in trials]
    assert [t.mean_step_frequency_hz for t in trials[:8]] == pytest.approx(ALTERNATING_HZ)
    assert [t.mean_step_frequency_hz for t in unvisited] == pytest.approx(UNVISITED_HZ)
    bus = "CAN FD, 10 kHz telemetry" if fd else "classic CAN, 1 kHz dithered telemetry"
    rate_hz = BOARD_RATE_HZ / (1 if fd else TELEMETRY_CLASSIC_DECIMATION)
    lines = [f"{bus}: knots {', '.join(f'{k:g}' for k in knots)} Hz; board watchdog trips "
             f"{watchdog_trips}; board faults resumed {len(faults)} {faults}",
             "trial  f[Hz]  samples  walked/planned  RMS(e) [nm]  RMS(e_td) [nm]"]
    off_plan = []
    for t in [*trials, *unvisited]:
        assert t.metrics is not None
        # the mean f the window walked, in board time: its cycles over its samples
        walked_hz = (t.metrics.alpha_coverage_rad / (2 * math.pi)) * rate_hz / (
            t.samples_received + t.samples_lost)
        ratio = walked_hz / abs(t.mean_step_frequency_hz)
        if abs(ratio - 1.0) > PLAN_TOLERANCE:
            off_plan.append(t.trial_index)
        lines.append(f"{t.trial_index:5d}  {t.mean_step_frequency_hz:5.1f}  "
                     f"{t.samples_received:7d}  {ratio:14.4f}  "
                     f"{t.metrics.rms_error_m * 1e9:11.3f}  "
                     f"{t.metrics.rms_trend_deviation_m * 1e9:14.4f}")
    growth, where = worst_growth(trials)
    lines.append(f"worst RMS(e_td) over the best before at a comparable f: {growth:.2f} "
                 f"({where}; limit {GROWTH_LIMIT})")
    lines.append("after the campaign (floors for this bus's telemetry)")
    lines.append(" f[Hz]  visited  RMS(e)/floor  RMS(e_td)/floor")
    finals = [*trials[TRIALS - len(ALTERNATING_HZ):], *unvisited]
    figures = []
    for t in finals:
        assert t.metrics is not None
        floor_e, floor_td = floors(t.mean_step_frequency_hz, t.samples_received, fd)
        figures.append((t.metrics.rms_error_m / floor_e,
                        t.metrics.rms_trend_deviation_m / floor_td))
        lines.append(f"{t.mean_step_frequency_hz:6.1f}  {'no' if t in unvisited else 'yes':>7}"
                     f"  {figures[-1][0]:12.2f}  {figures[-1][1]:15.3f}")
    table = "\n".join(lines)
    print("\n" + table)
    record_property("over_floor", [(round(e, 3), round(td, 3)) for e, td in figures])
    record_property("worst_growth", round(growth, 3))

    assert not off_plan, f"trials {off_plan} did not walk their plan (load?)\n{table}"
    assert {math.copysign(1.0, k) for k in knots} == {1.0, -1.0}, table  # both directions
    assert growth <= GROWTH_LIMIT, table
    for error, trend in figures:
        assert error <= RMS_ERROR_FACTOR and trend <= RMS_TREND_FACTOR, table
