"""The ledger keeps a configured retention (issue 18: trial and state rows grew without
bound): the newest trial rows per kind and every trial of an unfinished campaign; the
newest states, the current one, the best one and every state a kept trial names; raw
samples and uploads go with their rows; the foreign keys stay whole."""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path

import numpy as np

from piezo_ilc.service.api.models import TrialMetricsPayload
from piezo_ilc.service.ledger import (
    Ledger,
    NewState,
    RawSamples,
    StateSource,
    TrialEntry,
    TrialVerdict,
    WindowKind,
)
from piezo_ilc.service.ledger.ledger import PRUNE_EVERY_COMMITS

TRIALS_KEPT = 20
STATES_KEPT = 10
BEST_RMS_M = 1e-12


def _entry(campaign_id: int | None, index: int, ran_state_id: int, rms: float) -> TrialEntry:
    return TrialEntry(
        campaign_id=campaign_id, actuator="x", trial_index=index, iteration=index,
        ran_state_id=ran_state_id, table_crc32=123, profile="10 Hz",
        profile_json="[[1.0,10.0,10.0]]", mean_step_frequency_hz=10.0,
        samples_received=500, samples_lost=0,
        metrics=TrialMetricsPayload(rms_error_m=1e-8, rms_trend_deviation_m=rms, slope=0.0,
                                    max_abs_error_m=2e-8, sample_count=500,
                                    alpha_coverage_rad=12.6),
        verdict=TrialVerdict.LEARNED, reason=None, started_unix_s=1.0, finished_unix_s=2.0,
        kind=WindowKind.CAMPAIGN if campaign_id is not None else WindowKind.OPERATION,
    )


def _raw() -> RawSamples:
    t = np.arange(500) / 1e4
    return RawSamples(t, 2 * np.pi * 10 * t, np.arange(500, dtype=np.int64))


def _counts(path: Path) -> dict[str, int]:
    with sqlite3.connect(path) as conn:
        return {table: int(conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])
                for table in ("trials", "learned_states", "table_sets", "raw_samples")}


def test_retention_bounds_rows_and_keeps_what_is_needed(tmp_path: Path) -> None:
    path = tmp_path / "l.db"
    ledger = Ledger(path, raw_sample_retention_trials=5, trial_retention=TRIALS_KEPT,
                    state_retention=STATES_KEPT)
    try:
        state = ledger.save_state("x", None, NewState(0, '{"s":0}', "{}", StateSource.INITIAL))
        best_state = None
        sizes = []
        # finished campaigns of 10 trials each, then one left open, and operation windows
        for campaign_number in range(30):
            campaign = ledger.start_campaign("x", 10, "{}")
            for i in range(10):
                rms = 1e-9 * (1.0 + 0.1 * (i % 3))
                if campaign_number == 2 and i == 4:
                    rms, best_state = BEST_RMS_M, state  # the best, early on
                committed = ledger.record_trial(
                    _entry(campaign.id, i, state, rms),
                    NewState(i + 1, f'{{"s":{campaign_number}.{i}}}', "{}"), _raw(),
                    campaign_finished=i == 9)
                assert committed.state_id is not None
                state = committed.state_id
                ledger.record_table_set("x", state, 0xABC0 + i, 1024, i % 3, False, 10.0)
            sizes.append(_counts(path))
        open_campaign = ledger.start_campaign("x", 100, "{}")
        for i in range(3 * TRIALS_KEPT):  # a long unfinished campaign keeps every trial
            committed = ledger.record_trial(_entry(open_campaign.id, i, state, 2e-9),
                                            NewState(i, f'{{"o":{i}}}', "{}"), _raw())
            assert committed.state_id is not None
            state = committed.state_id
        for i in range(3 * TRIALS_KEPT):
            ledger.record_trial(_entry(None, i, state, 3e-9), None, _raw())
        ledger.prune("x")
        counts = _counts(path)
        rows = ledger.trial_rows("x")
        best = ledger.best_state_id("x")
        latest = ledger.latest_state("x")
        kept_states = {r.ran_state_id for r in rows} | {r.new_state_id for r in rows}
        with sqlite3.connect(path) as conn:
            broken = conn.execute("PRAGMA foreign_key_check").fetchall()
            state_ids = {int(r[0]) for r in conn.execute("SELECT id FROM learned_states")}
    finally:
        ledger.close()
    print(f"\nrows after each campaign (first, last): {sizes[0]} {sizes[-1]}; at the end "
          f"{counts} (file {os.path.getsize(path) / 1024:.0f} KiB)")
    # bounded: finished campaigns' trials to the retention, states to theirs + named ones
    assert sizes[-1]["trials"] <= TRIALS_KEPT + min(PRUNE_EVERY_COMMITS, TRIALS_KEPT // 4)
    campaign_rows = [r for r in rows if r.kind is WindowKind.CAMPAIGN]
    open_rows = [r for r in campaign_rows if r.campaign_id == open_campaign.id]
    assert [r.trial_index for r in open_rows] == list(range(3 * TRIALS_KEPT))
    assert len(campaign_rows) - len(open_rows) <= TRIALS_KEPT
    assert len([r for r in rows if r.kind is WindowKind.OPERATION]) <= TRIALS_KEPT
    assert broken == []
    assert best == best_state and best in state_ids  # the best state survives, however old
    assert latest is not None and latest.id == state
    assert {s for s in kept_states if s is not None} <= state_ids
    assert counts["learned_states"] <= STATES_KEPT + len(kept_states) + 2
    assert counts["raw_samples"] <= 2 * 5
    assert counts["table_sets"] <= counts["learned_states"]
