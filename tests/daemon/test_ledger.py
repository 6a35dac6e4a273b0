"""Ledger: one transaction per trial, retention, resume data, corrupt rows."""

from __future__ import annotations

import dataclasses
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from piezo_ilc.service.api.models import TrialMetricsPayload
from piezo_ilc.service.ledger import (
    SCHEMA_VERSION,
    CampaignStatus,
    Ledger,
    LedgerCorruptError,
    LedgerError,
    LedgerForeign,
    LedgerLocked,
    NewState,
    RawSamples,
    StateSource,
    TrialEntry,
    TrialVerdict,
    WindowKind,
)
from piezo_ilc.service.ledger.schema import V1_TABLES_SQL


def _entry(campaign_id: int, index: int, iteration: int, applied: bool = True) -> TrialEntry:
    return TrialEntry(
        campaign_id=campaign_id,
        actuator="x",
        trial_index=index,
        iteration=iteration,
        ran_state_id=None,
        table_crc32=123,
        profile="10 Hz",
        profile_json="[[1.0,10.0,10.0]]",
        mean_step_frequency_hz=10.0,
        samples_received=1000,
        samples_lost=3,
        metrics=TrialMetricsPayload(
            rms_error_m=1e-8, rms_trend_deviation_m=1e-9 / (index + 1), slope=0.0,
            max_abs_error_m=2e-8, sample_count=1000, alpha_coverage_rad=12.6,
        ),
        verdict=TrialVerdict.LEARNED if applied else TrialVerdict.REFUSED,
        reason=None if applied else "refused: test",
        started_unix_s=1.0,
        finished_unix_s=2.0 + index,
    )


def _raw(n: int = 500) -> RawSamples:
    t = np.arange(n) / 1e4
    return RawSamples(t, 2 * np.pi * 10 * t, np.arange(n, dtype=np.int64) * 3)


def test_trial_state_and_raw_commit_together(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "l.db", raw_sample_retention_trials=2)
    campaign = ledger.start_campaign("x", 3, "{}")
    ledger.save_state("x", None, NewState(0, '{"s":0}', "{}", StateSource.INITIAL))
    for i in range(3):
        state_id = ledger.record_trial(
            _entry(campaign.id, i, i), NewState(i + 1, f'{{"s":{i + 1}}}', "{}"), _raw(),
            campaign_finished=i == 2,
        ).state_id
        assert state_id is not None
    latest = ledger.latest_state("x")
    assert latest is not None and latest.iteration == 3 and latest.state_json == '{"s":3}'
    assert ledger.open_campaign("x") is None  # finished with the last trial
    rows = ledger.trial_rows("x")
    assert [r.trial_index for r in rows] == [0, 1, 2]
    # retention: only the newest two trials keep raw samples
    assert ledger.raw_samples(rows[0].id) is None
    kept = ledger.raw_samples(rows[2].id)
    assert kept is not None
    np.testing.assert_array_equal(kept.counts, _raw().counts)
    np.testing.assert_allclose(kept.alpha, _raw().alpha, rtol=0, atol=0)
    history = ledger.history("x", limit=2)
    assert [h.trial_index for h in history] == [1, 2]
    assert history[0].metrics is not None and history[0].samples_lost == 3
    ledger.close()
    ledger.close()  # idempotent


def test_failed_trial_transaction_leaves_nothing(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "l.db")
    campaign = ledger.start_campaign("x", 5, "{}")
    ledger.record_trial(_entry(campaign.id, 0, 0), NewState(1, "{}", "{}"), _raw())
    with pytest.raises(LedgerError):  # same (campaign, trial_index): UNIQUE violated
        ledger.record_trial(_entry(campaign.id, 0, 1), NewState(2, "{}", "{}"), _raw())
    latest = ledger.latest_state("x")
    assert latest is not None and latest.iteration == 1  # the state of the failed trial rolled back
    assert len(ledger.trial_rows("x")) == 1
    reopened = ledger.open_campaign("x")
    assert reopened is not None and reopened.next_trial_index == 1


def test_resume_after_reopen(tmp_path: Path) -> None:
    path = tmp_path / "l.db"
    ledger = Ledger(path)
    campaign = ledger.start_campaign("x", 5, '{"trials":5}')
    ledger.record_trial(_entry(campaign.id, 0, 0), NewState(1, "s1", "{}"), _raw())
    ledger.close()
    again = Ledger(path)
    reopened = again.open_campaign("x")
    assert reopened is not None
    assert (reopened.id, reopened.next_trial_index, reopened.settings_json) == (
        campaign.id, 1, '{"trials":5}')
    state = again.latest_state("x")
    assert state is not None and state.state_json == "s1"
    assert again.state(state.id) == state
    assert again.state(state.id + 100) is None
    mode = sqlite3.connect(path).execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal"


def test_new_campaign_supersedes_unfinished(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "l.db")
    first = ledger.start_campaign("x", 5, "{}")
    second = ledger.start_campaign("x", 5, "{}")
    open_now = ledger.open_campaign("x")
    assert open_now is not None and open_now.id == second.id != first.id
    ledger.set_campaign_status(second.id, CampaignStatus.ABORTED, "test")
    assert ledger.open_campaign("x") is None


def test_corrupt_raw_samples_raise_named_error(tmp_path: Path) -> None:
    path = tmp_path / "l.db"
    ledger = Ledger(path)
    campaign = ledger.start_campaign("x", 5, "{}")
    trial_id = ledger.record_trial(_entry(campaign.id, 0, 0), None, _raw()).trial_id
    ledger.close()
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE raw_samples SET data=? WHERE trial_id=?", (b"garbage", trial_id))
    with pytest.raises(LedgerCorruptError, match=f"raw_samples row {trial_id}"):
        Ledger(path).raw_samples(trial_id)


def test_not_a_database_is_a_ledger_error(tmp_path: Path) -> None:
    path = tmp_path / "l.db"
    path.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(LedgerError, match=r"cannot be read as SQLite.*left as it was"):
        Ledger(path)
    assert path.read_bytes() == b"this is not sqlite" * 100


def test_zero_retention_stores_no_raw(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "l.db", raw_sample_retention_trials=0)
    campaign = ledger.start_campaign("x", 5, "{}")
    trial_id = ledger.record_trial(_entry(campaign.id, 0, 0), None, _raw()).trial_id
    assert ledger.raw_samples(trial_id) is None


def test_one_daemon_per_ledger(tmp_path: Path) -> None:
    path = tmp_path / "l.db"
    first = Ledger(path)
    with pytest.raises(LedgerLocked, match=r"in use by another daemon \(pid \d+\)"):
        Ledger(path)
    reader = Ledger(path, read_only=True)  # report and history read without the lock
    assert reader.trial_rows("x") == []
    reader.close()
    first.close()
    Ledger(path).close()  # released with close()


def _filled(path: Path) -> None:
    ledger = Ledger(path)
    campaign = ledger.start_campaign("x", 50, "{}")
    for i in range(30):
        ledger.record_trial(_entry(campaign.id, i, i), NewState(i + 1, "s" * 2000, "{}"), _raw())
    ledger.close()


def test_a_damaged_file_is_refused_and_left_as_it_was(tmp_path: Path) -> None:
    path = tmp_path / "l.db"
    _filled(path)
    data = bytearray(path.read_bytes())
    assert len(data) > 64 * 1024
    data[32 * 1024 : 40 * 1024] = np.random.default_rng(1).bytes(8 * 1024)  # 8 KB mid-file
    path.write_bytes(bytes(data))
    with pytest.raises(LedgerCorruptError, match=r"quick_check|cannot be read") as refused:
        Ledger(path)
    assert "left as it was" in str(refused.value)
    assert path.read_bytes() == bytes(data)


def test_a_foreign_sqlite_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.db"
    with sqlite3.connect(path) as conn:
        conn.execute("CREATE TABLE inventory (item TEXT)")
        conn.execute("INSERT INTO inventory VALUES ('mirror')")
    before = path.read_bytes()
    with pytest.raises(LedgerForeign, match="not a piezo-ilc ledger"):
        Ledger(path)
    assert path.read_bytes() == before


def test_a_newer_schema_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "l.db"
    Ledger(path).close()
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE meta SET value='99' WHERE key='schema_version'")
    with pytest.raises(LedgerForeign, match=r"version 99.*newer"):
        Ledger(path)


def test_a_corrupt_stored_value_is_a_named_error(tmp_path: Path) -> None:
    path = tmp_path / "l.db"
    ledger = Ledger(path)
    campaign = ledger.start_campaign("x", 5, "{}")
    trial_id = ledger.record_trial(_entry(campaign.id, 0, 0), None, _raw()).trial_id
    ledger.close()
    with sqlite3.connect(path) as conn:
        conn.execute("UPDATE trials SET metrics_json='{\"rms\": [' WHERE id=?", (trial_id,))
    with pytest.raises(LedgerCorruptError, match=f"trials row {trial_id} does not decode"):
        Ledger(path).trial_rows("x")


def test_a_version_1_ledger_is_migrated_with_nothing_lost(tmp_path: Path) -> None:
    path = tmp_path / "v1.db"
    raw = _raw()
    with sqlite3.connect(path) as conn:
        conn.executescript(V1_TABLES_SQL)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("INSERT INTO meta VALUES ('schema_version', '1')")
        conn.execute("INSERT INTO campaigns VALUES (1, 'x', 1.0, 5, '{}', 'paused', NULL, 3)")
        conn.execute("INSERT INTO learned_states VALUES (1, 'x', NULL, 0, 's0', '{}', "
                     "'initial', 1.0)")
        rows = [(1, 1, "", None), (2, 0, "refused: too little", None),
                (3, 0, "divergence guard: grew; reverted to iteration 0 and paused", 1)]
        for index, (trial_id, applied, reason, new_state) in enumerate(rows):
            conn.execute(
                "INSERT INTO trials VALUES (?, 1, 'x', ?, 0, 1, 7, '10 Hz', '[]', 10.0, 100, 0, "
                "NULL, ?, ?, ?, 1.0, 2.0)", (trial_id, index, applied, reason or None, new_state))
        conn.execute("INSERT INTO raw_samples VALUES (3, ?, ?)", (raw.alpha.size, raw.encode()))
    ledger = Ledger(path)
    assert [r.verdict for r in ledger.trial_rows("x")] == [
        TrialVerdict.LEARNED, TrialVerdict.REFUSED, TrialVerdict.REVERTED]
    kept = ledger.raw_samples(3)
    assert kept is not None
    np.testing.assert_array_equal(kept.counts, raw.counts)
    campaign = ledger.open_campaign("x")
    assert campaign is not None and campaign.next_trial_index == 3
    assert campaign.status is CampaignStatus.PAUSED
    ledger.close()
    with sqlite3.connect(path) as conn:
        version = conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        assert version == (str(SCHEMA_VERSION),)
        assert conn.execute("PRAGMA foreign_key_check").fetchall() == []
        assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)


def test_operation_windows_never_push_a_campaigns_raw_samples_out(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "l.db", raw_sample_retention_trials=3)
    campaign = ledger.start_campaign("x", 4, "{}")
    for i in range(4):
        ledger.record_trial(_entry(campaign.id, i, i), None, _raw(), campaign_finished=i == 3)
    for i in range(10):  # a while of normal use afterwards
        window = dataclasses.replace(_entry(campaign.id, i, 4), campaign_id=None,
                                     kind=WindowKind.OPERATION)
        ledger.record_trial(window, None, _raw(), campaign_finished=False)
    campaign_rows = ledger.trial_rows("x", kind=WindowKind.CAMPAIGN)
    windows = ledger.trial_rows("x", kind=WindowKind.OPERATION)
    kept = [ledger.raw_samples(r.id) is not None for r in campaign_rows]
    assert kept == [False, True, True, True]  # the newest three campaign trials
    assert [ledger.raw_samples(r.id) is not None for r in windows] == [False] * 7 + [True] * 3
    ledger.close()
