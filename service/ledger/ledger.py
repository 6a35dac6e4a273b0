"""SQLite ledger: campaigns, trials, learned states, uploaded table sets and raw samples.

Write-ahead logging and ``synchronous=FULL`` make every committed transaction survive a
crash or ``kill -9``. One trial is one transaction: its row, the learned state it
produced, its compressed raw samples, the campaign's progress and the retention pruning
commit together or not at all, so a restart never sees half a trial.

All methods are synchronous and thread-safe (one lock around one connection), so the
daemon calls them through ``asyncio.to_thread`` and the event loop never waits on disk.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from piezo_ilc.service.api.models import HistoryEntry, TrialMetricsPayload
from piezo_ilc.service.errors import LedgerCorruptError, LedgerError
from piezo_ilc.service.ledger.records import (
    SCHEMA_SQL,
    SCHEMA_VERSION,
    CampaignRecord,
    NewState,
    RawSamples,
    StoredState,
    TrialEntry,
)
from piezo_ilc.service.timeouts import LEDGER_BUSY_TIMEOUT_S


class Ledger:
    """The daemon's persistent record (one SQLite file, shared by all axes)."""

    def __init__(self, path: str | Path, raw_sample_retention_trials: int = 50) -> None:
        if raw_sample_retention_trials < 0:
            raise ValueError("raw_sample_retention_trials must be >= 0")
        self.path = Path(path)
        self.raw_sample_retention_trials = raw_sample_retention_trials
        self._lock = threading.Lock()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._conn: sqlite3.Connection | None = sqlite3.connect(
                self.path,
                timeout=LEDGER_BUSY_TIMEOUT_S,
                check_same_thread=False,
                isolation_level=None,
            )
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA synchronous=FULL")
            self._conn.execute("PRAGMA foreign_keys=ON")
            with self._transaction() as conn:
                # executescript would COMMIT first; run the statements inside the transaction.
                for statement in SCHEMA_SQL.split(";"):
                    if statement.strip():
                        conn.execute(statement)
                row = conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
                if row is None:
                    conn.execute(
                        "INSERT INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
                    )
                elif row[0] != str(SCHEMA_VERSION):
                    raise LedgerError(
                        f"ledger {self.path} has schema version {row[0]}, "
                        f"this program writes {SCHEMA_VERSION}"
                    )
        except sqlite3.Error as exc:
            raise LedgerError(f"cannot open ledger {self.path}: {exc}") from exc

    # -- plumbing ---------------------------------------------------------------------
    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        conn = self._conn
        if conn is None:
            raise LedgerError(f"ledger {self.path} is closed")
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        else:
            conn.execute("COMMIT")

    @contextmanager
    def _locked(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            try:
                with self._transaction() as conn:
                    yield conn
            except sqlite3.Error as exc:
                raise LedgerError(f"ledger {self.path}: {exc}") from exc

    def close(self) -> None:
        """Close the connection (idempotent)."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    # -- campaigns --------------------------------------------------------------------
    def start_campaign(self, actuator: str, trial_count: int, settings_json: str) -> CampaignRecord:
        """Open a new campaign; any unfinished one of the actuator is marked aborted."""
        with self._locked() as conn:
            conn.execute(
                "UPDATE campaigns SET status='aborted', reason='superseded by a new campaign' "
                "WHERE actuator=? AND status IN ('running', 'paused')",
                (actuator,),
            )
            cursor = conn.execute(
                "INSERT INTO campaigns (actuator, created_unix_s, trial_count, settings_json, "
                "status) VALUES (?, ?, ?, ?, 'running')",
                (actuator, time.time(), trial_count, settings_json),
            )
            campaign_id = int(cursor.lastrowid or 0)
        return CampaignRecord(campaign_id, actuator, trial_count, settings_json, "running", None, 0)

    def open_campaign(self, actuator: str) -> CampaignRecord | None:
        """The actuator's unfinished (running or paused) campaign, if any."""
        with self._locked() as conn:
            row = conn.execute(
                "SELECT id, actuator, trial_count, settings_json, status, reason, "
                "next_trial_index FROM campaigns WHERE actuator=? AND status IN "
                "('running', 'paused') ORDER BY id DESC LIMIT 1",
                (actuator,),
            ).fetchone()
        return None if row is None else CampaignRecord(*row)

    def set_campaign_status(self, campaign_id: int, status: str, reason: str | None = None) -> None:
        with self._locked() as conn:
            conn.execute(
                "UPDATE campaigns SET status=?, reason=? WHERE id=?", (status, reason, campaign_id)
            )

    def update_campaign_settings(self, campaign_id: int, settings_json: str) -> None:
        """Store changed campaign settings (``set`` command) so a restart plans the same."""
        with self._locked() as conn:
            conn.execute(
                "UPDATE campaigns SET settings_json=? WHERE id=?", (settings_json, campaign_id)
            )

    # -- learned states and tables ----------------------------------------------------
    def save_state(self, actuator: str, campaign_id: int | None, state: NewState) -> int:
        """Store a learned state on its own (initial or reverted); returns its row id."""
        with self._locked() as conn:
            return self._insert_state(conn, actuator, campaign_id, state)

    @staticmethod
    def _insert_state(
        conn: sqlite3.Connection, actuator: str, campaign_id: int | None, state: NewState
    ) -> int:
        cursor = conn.execute(
            "INSERT INTO learned_states (actuator, campaign_id, iteration, state_json, "
            "config_json, source, created_unix_s) VALUES (?, ?, ?, ?, ?, ?, ?)",
            (
                actuator,
                campaign_id,
                state.iteration,
                state.state_json,
                state.config_json,
                state.source,
                time.time(),
            ),
        )
        return int(cursor.lastrowid or 0)

    def latest_state(self, actuator: str) -> StoredState | None:
        """The actuator's current learned state: the last one committed."""
        return self._state_where("actuator=?", (actuator,))

    def state_for_iteration(self, actuator: str, iteration: int) -> StoredState | None:
        """The newest stored state of the actuator with this iteration number."""
        return self._state_where("actuator=? AND iteration=?", (actuator, iteration))

    def _state_where(self, where: str, args: tuple[Any, ...]) -> StoredState | None:
        with self._locked() as conn:
            row = conn.execute(
                "SELECT id, actuator, campaign_id, iteration, state_json, config_json, source "
                f"FROM learned_states WHERE {where} ORDER BY id DESC LIMIT 1",
                args,
            ).fetchone()
        return None if row is None else StoredState(*row)

    def record_table_set(
        self,
        actuator: str,
        learned_state_id: int | None,
        crc32: int,
        table_length: int,
        bank: int,
        limited: bool,
    ) -> int:
        """Record a table set the board accepted and activated."""
        with self._locked() as conn:
            cursor = conn.execute(
                "INSERT INTO table_sets (actuator, learned_state_id, crc32, table_length, bank, "
                "limited, uploaded_unix_s) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (actuator, learned_state_id, crc32, table_length, bank, int(limited), time.time()),
            )
            return int(cursor.lastrowid or 0)

    def table_sets(self, actuator: str) -> list[tuple[int, int | None, int, int]]:
        """(id, learned_state_id, crc32, bank) of every recorded upload, oldest first."""
        with self._locked() as conn:
            rows = conn.execute(
                "SELECT id, learned_state_id, crc32, bank FROM table_sets WHERE actuator=? "
                "ORDER BY id",
                (actuator,),
            ).fetchall()
        return [(int(a), b, int(c), int(d)) for a, b, c, d in rows]

    # -- trials -----------------------------------------------------------------------
    def record_trial(
        self,
        entry: TrialEntry,
        new_state: NewState | None = None,
        raw: RawSamples | None = None,
        campaign_finished: bool = False,
    ) -> tuple[int, int | None]:
        """Commit one trial, its learned state and raw samples in one transaction.

        Returns the trial's row id and the new state's row id (None when no update).
        """
        blob = raw.encode() if raw is not None and self.raw_sample_retention_trials else None
        metrics_json = None if entry.metrics is None else entry.metrics.model_dump_json()
        with self._locked() as conn:
            state_id = (
                None
                if new_state is None
                else self._insert_state(conn, entry.actuator, entry.campaign_id, new_state)
            )
            cursor = conn.execute(
                "INSERT INTO trials (campaign_id, actuator, trial_index, iteration, "
                "ran_state_id, table_crc32, profile, profile_json, mean_step_frequency_hz, "
                "samples_received, samples_lost, metrics_json, update_applied, reason, "
                "new_state_id, started_unix_s, finished_unix_s) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    entry.campaign_id,
                    entry.actuator,
                    entry.trial_index,
                    entry.iteration,
                    entry.ran_state_id,
                    entry.table_crc32,
                    entry.profile,
                    entry.profile_json,
                    entry.mean_step_frequency_hz,
                    entry.samples_received,
                    entry.samples_lost,
                    metrics_json,
                    int(entry.update_applied),
                    entry.reason,
                    state_id,
                    entry.started_unix_s,
                    entry.finished_unix_s,
                ),
            )
            trial_id = int(cursor.lastrowid or 0)
            if blob is not None and raw is not None:
                conn.execute(
                    "INSERT INTO raw_samples VALUES (?, ?, ?)", (trial_id, raw.alpha.size, blob)
                )
                self._prune_raw(conn, entry.actuator)
            conn.execute(
                "UPDATE campaigns SET next_trial_index=?, status=? WHERE id=?",
                (
                    entry.trial_index + 1,
                    "finished" if campaign_finished else "running",
                    entry.campaign_id,
                ),
            )
        return trial_id, state_id

    def _prune_raw(self, conn: sqlite3.Connection, actuator: str) -> None:
        # Keep only the newest N trials' raw samples of this actuator (the retention).
        conn.execute(
            "DELETE FROM raw_samples WHERE trial_id IN (SELECT r.trial_id FROM raw_samples r "
            "JOIN trials t ON t.id = r.trial_id WHERE t.actuator=? ORDER BY r.trial_id DESC "
            "LIMIT -1 OFFSET ?)",
            (actuator, self.raw_sample_retention_trials),
        )

    def raw_samples(self, trial_id: int) -> RawSamples | None:
        """Decode a trial's raw samples (None when pruned or never stored)."""
        with self._locked() as conn:
            row = conn.execute("SELECT data FROM raw_samples WHERE trial_id=?", (trial_id,))
            found = row.fetchone()
        if found is None:
            return None
        try:
            return RawSamples.decode(bytes(found[0]))
        except (ValueError, OSError, KeyError) as exc:
            raise LedgerCorruptError(f"raw_samples row {trial_id} cannot be decoded") from exc

    def trial_rows(self, actuator: str, limit: int | None = None) -> list[dict[str, Any]]:
        """The actuator's newest trials (all columns), in chronological order."""
        with self._locked() as conn:
            conn.row_factory = sqlite3.Row
            try:
                rows = conn.execute(
                    "SELECT * FROM trials WHERE actuator=? ORDER BY id DESC LIMIT ?",
                    (actuator, -1 if limit is None else limit),
                ).fetchall()
            finally:
                conn.row_factory = None
        return [dict(r) for r in reversed(rows)]

    def history(self, actuator: str, limit: int = 100) -> list[HistoryEntry]:
        """The actuator's newest ``limit`` trials as payloads, oldest first."""
        if limit < 1:
            raise ValueError(f"limit must be >= 1, got {limit}")
        entries = []
        for row in self.trial_rows(actuator, limit):
            try:
                metrics = (
                    None
                    if row["metrics_json"] is None
                    else TrialMetricsPayload.model_validate(json.loads(row["metrics_json"]))
                )
            except ValueError as exc:
                raise LedgerCorruptError(f"trials row {row['id']}: bad metrics_json") from exc
            entries.append(
                HistoryEntry(
                    campaign_id=row["campaign_id"],
                    trial_index=row["trial_index"],
                    iteration=row["iteration"],
                    profile=row["profile"],
                    mean_step_frequency_hz=row["mean_step_frequency_hz"],
                    samples_received=row["samples_received"],
                    samples_lost=row["samples_lost"],
                    metrics=metrics,
                    update_applied=bool(row["update_applied"]),
                    reason=row["reason"],
                    time_unix_s=row["finished_unix_s"],
                )
            )
        return entries
