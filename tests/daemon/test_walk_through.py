"""A campaign walks through: no stop between trials, each trial from where its tables took
over, the next tables learned and switched in while the board walks."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.drivers.protocol.constants import ALPHA_SCALE_RAD
from piezo_ilc.service.api.models import AxisState
from piezo_ilc.service.axis.runner import SWITCH_LEAD_IN_CYCLES
from piezo_ilc.service.ledger import Ledger
from tests.rig import actuator, boards, daemon_config, running_daemon, wait_for

TWO_PI = 2.0 * math.pi


@pytest.mark.timeout(120)
async def test_a_campaign_walks_through_its_trials(tmp_path: Path) -> None:
    with boards(1, keep_truth=True) as (channel, (board,)):
        config = daemon_config(tmp_path, [actuator("x", channel, campaign={
            "trials": 6, "step_frequencies_hz": [10.0, 21.0], "cycles_per_trial": None,
            "min_duration_s": 0.5, "settle_s": 0.0})], learning_worker="thread")
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await axis.start()
            await wait_for(lambda: axis.state is AxisState.IDLE and not axis.task_running,
                           "campaign finished", 60.0)
            timing = axis.campaign_timing
        _, alpha_raw, _ = board.truth_arrays()
        switches = list(board.bank_switches)
    assert [t.update_applied for t in recorder.trials] == [True] * 6
    ledger = Ledger(tmp_path / "ledger.sqlite3", read_only=True)
    try:
        raws = [ledger.raw_samples(row.id) for row in ledger.trial_rows("x")]
    finally:
        ledger.close()
    assert all(raw is not None for raw in raws)
    starts = [float(raw.alpha[0]) for raw in raws if raw is not None]
    ends = [float(raw.alpha[-1]) for raw in raws if raw is not None]
    # trials 2..6 start a lead-in after the tables learned from the trial before took
    # over (the board switches at the angle the host names, at once)
    # (rate-aware tables: a 21 Hz trial's update leaves the 10 Hz knot bit for bit, so
    # the 10 Hz trial after it runs the tables already selected, and starts at once)
    walking_switches = [alpha for _, alpha, _ in switches[1:]]
    # at least one per trial whose tables changed; the next trial's tables of the model
    # before an update go in while it is learned, and again when the update changed them
    assert len(walking_switches) >= 4
    one_sample = 21.0 * TWO_PI / 1e4 + ALPHA_SCALE_RAD  # telemetry α is rounded
    lead_in = SWITCH_LEAD_IN_CYCLES * TWO_PI
    for start, end in zip(starts[1:], ends[:-1], strict=True):
        after_switch = any(-ALPHA_SCALE_RAD <= start - s - lead_in < one_sample
                           for s in walking_switches)
        # the next trial's stream is opened as the last one closes: a few ms may pass
        at_once = 0.0 < start - end < 0.02 * 21.0 * TWO_PI
        assert after_switch or at_once, (start, end)
    # the board never stood still from the first trial's start to the last one's end
    alpha = alpha_raw * ALPHA_SCALE_RAD
    inside = (alpha >= starts[0]) & (alpha <= ends[-1])
    span = np.flatnonzero(inside)
    steps = np.diff(alpha[span[0]:span[-1] + 1])
    window = 100  # 10 ms of board samples
    walked = np.convolve(steps, np.ones(window), mode="valid")
    slowest_hz = float(walked.min()) / TWO_PI / (window / 1e4)
    assert slowest_hz > 5.0, slowest_hz
    print(f"\nslowest f_alpha between the first and last sample of the campaign: "
          f"{slowest_hz:.1f} Hz; recorded {timing.recorded_s:.2f} s of {timing.wall_s:.2f} s "
          f"({timing.recorded_s / timing.wall_s:.1%})")


@pytest.mark.timeout(120)
async def test_the_next_trials_tables_are_uploaded_while_a_trial_runs(tmp_path: Path) -> None:
    """Walking through, the next trial's tables (the model's before the update) go into
    free banks during the trial and are selected for the α where its window ends: the
    switch after a window is the board's, judged from its own upload and selection
    records."""
    with boards(1) as (channel, (board,)):
        config = daemon_config(tmp_path, [actuator("x", channel, campaign={
            "trials": 8, "step_frequencies_hz": [1.0, 10.0, 21.0, 17.0],
            "cycles_per_trial": None, "min_duration_s": 0.5, "settle_s": 0.0})],
            learning_worker="thread")
        async with running_daemon(config) as (daemon, recorder):
            axis = daemon.axes["x"]
            await axis.start()
            await wait_for(lambda: axis.state is AxisState.IDLE and not axis.task_running,
                           "campaign finished", 90.0)
            timing = axis.campaign_timing
        uploads = list(board.upload_log)
        took_over = [(first, banks) for (first, _), (banks, _, _) in
                     zip(board.selection_log, board.bank_switches, strict=True)]
    assert [t.update_applied for t in recorder.trials] == [True] * 8
    ledger = Ledger(tmp_path / "ledger.sqlite3", read_only=True)
    try:
        raws = [ledger.raw_samples(row.id) for row in ledger.trial_rows("x")]
    finally:
        ledger.close()
    windows = [(round(r.time_s[0] * 1e4), round(r.time_s[-1] * 1e4)) for r in raws if r]
    assert len(windows) == 8
    # no selection (a bridge included) takes over inside a window: each ran one selection
    inside = [(first, banks) for first, banks in took_over
              for start, end in windows if start < first <= end]
    assert not inside, (inside, windows)
    ahead, on_the_way = 0, 0
    lags: list[int] = []
    for (_, end), (next_start, _) in itertools.pairwise(windows):
        between = [(first, banks) for first, banks in took_over if end < first <= next_start]
        if not between:
            continue  # the next trial ran the tables already selected
        first, banks = between[0]
        written = [at for at, bank, _ in uploads if bank in banks and at <= first]
        if written and max(written) <= end:
            ahead += 1
            lags.append(first - end)  # board samples from the window's last to the switch
        else:
            on_the_way += 1
    print(f"\nswitches after a window: {ahead} uploaded during the trial, {on_the_way} on "
          f"the way; uploads ahead {len(timing.uploads_ahead_s)}, switched again after the "
          f"update {len(timing.updated_switches_s)}; recorded {timing.recorded_s:.2f} s of "
          f"{timing.wall_s:.2f} s ({timing.recorded_s / timing.wall_s:.1%})")
    print(f"board samples from a window's last to the first under the tables switched "
          f"ahead: {sorted(lags)}")
    assert ahead >= 2
    assert ahead == len(timing.uploads_ahead_s)
    # selected for the window's end α, they take over on the board's clock: the next
    # sample (or the one after, α rounded on the wire), whatever the host was doing then
    assert sum(lag <= 2 for lag in lags) >= ahead - 1, lags
