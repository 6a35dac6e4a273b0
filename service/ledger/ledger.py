"""SQLite ledger: campaigns, trials, learned states, uploaded table sets and raw samples.

Write-ahead logging and ``synchronous=FULL`` make every committed transaction survive a
crash or ``kill -9``. One trial is one transaction: its row, the learned state it
produced (or the restored copy of a better one), its compressed raw samples, the
campaign's progress and the retention pruning commit together or not at all, so a
restart never sees half a trial.

Opening checks before it writes anything: one daemon per ledger (an exclusive lock on
``<ledger>.lock``), SQLite's ``quick_check``, that the file is a piezo-ilc ledger of a
version this program knows (a foreign SQLite file or a damaged one is refused and left
as it was). A version-1 ledger is migrated in one transaction.

All methods are synchronous and thread-safe (one lock around one connection), so the
daemon calls them through ``asyncio.to_thread`` and the event loop never waits on disk.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from pydantic import ValidationError

from piezo_ilc.service.api.models import HistoryEntry, TrialMetricsPayload
from piezo_ilc.service.errors import LedgerCorruptError, LedgerError
from piezo_ilc.service.ledger.records import (
    UNFINISHED,
    CampaignRecord,
    CampaignStatus,
    NewState,
    RawSamples,
    StateSource,
    StoredState,
    TableSetRow,
    TrialEntry,
    TrialRow,
    TrialVerdict,
    WindowKind,
)
from piezo_ilc.service.ledger.schema import (
    APPLICATION_ID,
    MIGRATE_V1_SQL,
    SCHEMA_VERSION,
    TABLES_SQL,
    schema_problems,
    statements,
    table_names,
)
from piezo_ilc.service.timeouts import LEDGER_BUSY_TIMEOUT_S

_STATE_COLUMNS = "id, actuator, campaign_id, iteration, state_json, config_json, source"
_TRIAL_COLUMNS = (
    "id, campaign_id, actuator, kind, trial_index, iteration, ran_state_id, table_crc32, "
    "profile, profile_json, mean_step_frequency_hz, samples_received, samples_lost, "
    "metrics_json, verdict, reason, new_state_id, started_unix_s, finished_unix_s"
)


class LedgerLocked(LedgerError):
    """Another daemon holds the ledger (one daemon per ledger)."""


class LedgerForeign(LedgerError):
    """The file is not a piezo-ilc ledger (or one of a version this program cannot read)."""


@dataclass(frozen=True)
class CommittedTrial:
    """Row ids of a committed trial and of the learned state it stored (None: none)."""

    trial_id: int
    state_id: int | None


def _instance_lock(path: Path) -> IO[str]:
    """Hold ``<ledger>.lock`` exclusively; LedgerLocked names the holder when taken."""
    lock_path = path.with_name(path.name + ".lock")
    handle = open(lock_path, "a+", encoding="utf-8")  # noqa: SIM115 - held until close()
    try:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "unknown"
        handle.close()
        raise LedgerLocked(
            f"ledger {path} is in use by another daemon (pid {holder}); one daemon per "
            "ledger — stop the other one or configure another [ledger] path"
        ) from None
    except OSError:
        handle.close()
        raise
    handle.seek(0)
    handle.truncate()
    handle.write(f"{os.getpid()}\n")
    handle.flush()
    return handle


# Retention defaults: a trial row is ~1 KiB, a learned state ~10 KiB (its knots' θ as JSON).
DEFAULT_TRIAL_RETENTION = 20_000  # per actuator and kind: months of campaigns
DEFAULT_STATE_RETENTION = 2_000
# The retention is applied every this many commits of an actuator (amortised: a prune
# scans the actuator's trial rows once), or every quarter of a smaller trial retention.
PRUNE_EVERY_COMMITS = 64
WAL_SIZE_LIMIT_BYTES = 4 * 2**20
PAGE_CACHE_KIB = 2000
USER_ZERO_KEY = "user_zero:"  # meta key prefix: "<machine counts> <board time [s]>"
BEST_STATE_KEY = "best_state:"  # meta key prefix: "<state id> <RMS(e_td) [m]>"


class Ledger:
    """The daemon's persistent record (one SQLite file, shared by all axes).

    Parameters
    ----------
    path : path
        The SQLite file; created (with its folder) when missing.
    raw_sample_retention_trials : int
        Raw samples are kept for the newest N campaign trials of each actuator, and apart
        for its newest N operation windows (0: none).
    trial_retention : int
        Trial rows kept per actuator and kind (campaign trials, operation windows): the
        newest N, and every trial of an unfinished campaign (its continuation needs them).
    state_retention : int
        Learned states kept per actuator: the newest N, the current one, the best one (the
        lowest RMS(e_td) a trial measured with it) and every state a kept trial names;
        the table_sets rows of a state go with it.
    read_only : bool
        Open for reading only (report, history): no instance lock, nothing written, and a
        ledger of an older version is refused instead of migrated.
    """

    def __init__(
        self,
        path: str | Path,
        raw_sample_retention_trials: int = 50,
        *,
        trial_retention: int = DEFAULT_TRIAL_RETENTION,
        state_retention: int = DEFAULT_STATE_RETENTION,
        read_only: bool = False,
    ) -> None:
        if raw_sample_retention_trials < 0:
            raise ValueError("raw_sample_retention_trials must be >= 0")
        if trial_retention < 1 or state_retention < 1:
            raise ValueError("trial_retention and state_retention must be >= 1")
        self.path = Path(path)
        self.raw_sample_retention_trials = raw_sample_retention_trials
        self.trial_retention = trial_retention
        self.state_retention = state_retention
        self._commits_since_prune: dict[str, int] = {}
        # a small retention is held closely, a large one pruned in batches
        self._prune_every = max(1, min(PRUNE_EVERY_COMMITS, trial_retention // 4))
        self.prunes = 0  # retention passes so far: a reader's cache of rows is stale after one
        self.read_only = read_only
        self._lock = threading.Lock()
        self._conn: sqlite3.Connection | None = None
        self._instance: IO[str] | None = None
        try:
            if read_only:
                if not self.path.is_file():
                    raise LedgerError(f"no ledger at {self.path}")
                self._conn = sqlite3.connect(
                    f"file:{self.path}?mode=ro", uri=True, timeout=LEDGER_BUSY_TIMEOUT_S,
                    check_same_thread=False, isolation_level=None,
                )
                self._check(self._conn, migrate=False)
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._instance = _instance_lock(self.path)
                self._conn = sqlite3.connect(
                    self.path, timeout=LEDGER_BUSY_TIMEOUT_S, check_same_thread=False,
                    isolation_level=None,
                )
                self._check(self._conn, migrate=True)
                self._conn.execute("PRAGMA journal_mode=WAL")
                self._conn.execute("PRAGMA synchronous=FULL")
                # bounded on disk and in memory for a daemon that runs for months: the WAL
                # is truncated to this after each checkpoint (else it keeps its largest
                # size), and the page cache is held at SQLite's default, explicitly
                self._conn.execute(f"PRAGMA journal_size_limit={WAL_SIZE_LIMIT_BYTES}")
                self._conn.execute(f"PRAGMA cache_size=-{PAGE_CACHE_KIB}")
            self._conn.execute("PRAGMA foreign_keys=ON")
        except sqlite3.Error as exc:
            self.close()
            raise LedgerCorruptError(
                f"ledger {self.path} cannot be read as SQLite ({exc}); it was left as it was"
            ) from exc
        except BaseException:
            self.close()
            raise

    # -- opening ------------------------------------------------------------------------
    def _check(self, conn: sqlite3.Connection, migrate: bool) -> None:
        """Refuse a damaged, foreign or unknown-version file; create or migrate ours."""
        tables = table_names(conn)  # raises sqlite3.DatabaseError for a non-database
        if not tables:
            if not migrate:
                raise LedgerForeign(f"{self.path} is an empty database, not a ledger")
            self._create(conn)
            return
        verdict = [str(row[0]) for row in conn.execute("PRAGMA quick_check(10)").fetchall()]
        if verdict != ["ok"]:
            raise LedgerCorruptError(
                f"ledger {self.path} fails SQLite's quick_check ({'; '.join(verdict)[:300]}); "
                "it was left as it was: restore it from a backup or start a new ledger"
            )
        version = self._version(conn, tables)
        if version == SCHEMA_VERSION:
            problems = schema_problems(conn)
            if problems:
                raise LedgerForeign(
                    f"ledger {self.path} does not have the schema of version {SCHEMA_VERSION}: "
                    f"{'; '.join(problems)}"
                )
        elif version == 1 and migrate:
            self._migrate_v1(conn)
        else:
            raise LedgerForeign(
                f"ledger {self.path} has schema version {version}; this program reads "
                f"version {SCHEMA_VERSION}"
                + (" (open it once with the daemon to migrate it)" if version < SCHEMA_VERSION
                   else " (it was written by a newer piezo-ilc)")
            )

    def _version(self, conn: sqlite3.Connection, tables: set[str]) -> int:
        application = int(conn.execute("PRAGMA application_id").fetchone()[0])
        row = (
            conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if "meta" in tables
            else None
        )
        # Version-1 ledgers did not set the application id; they have the meta row.
        if application not in (0, APPLICATION_ID) or row is None:
            raise LedgerForeign(
                f"{self.path} is an SQLite file but not a piezo-ilc ledger (tables: "
                f"{', '.join(sorted(tables))[:200]}); it was left as it was"
            )
        try:
            return int(row[0])
        except (TypeError, ValueError):
            raise LedgerForeign(f"{self.path}: schema_version {row[0]!r} is not a number") from None

    def _create(self, conn: sqlite3.Connection) -> None:
        conn.execute("BEGIN IMMEDIATE")
        try:
            for statement in statements(TABLES_SQL):
                conn.execute(statement)
            conn.execute("INSERT INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            conn.execute(f"PRAGMA application_id={APPLICATION_ID}")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    def _migrate_v1(self, conn: sqlite3.Connection) -> None:
        # SQLite's table-rebuild procedure: foreign keys off around the transaction (the
        # rebuilt trials table is referenced by raw_samples), checked before commit.
        conn.execute("PRAGMA foreign_keys=OFF")
        conn.execute("BEGIN IMMEDIATE")
        try:
            for statement in statements(MIGRATE_V1_SQL):
                conn.execute(statement)
            conn.execute(
                "UPDATE meta SET value=? WHERE key='schema_version'", (str(SCHEMA_VERSION),)
            )
            conn.execute(f"PRAGMA application_id={APPLICATION_ID}")
            broken = conn.execute("PRAGMA foreign_key_check").fetchall()
            if broken:
                raise LedgerCorruptError(f"migration of {self.path} broke references: {broken[:3]}")
            problems = schema_problems(conn)
            if problems:
                raise LedgerCorruptError(f"migration of {self.path} failed: {problems}")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    # -- plumbing -----------------------------------------------------------------------
    @contextmanager
    def _locked(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            conn = self._conn
            if conn is None:
                raise LedgerError(f"ledger {self.path} is closed")
            try:
                if self.read_only:
                    yield conn
                    return
                conn.execute("BEGIN IMMEDIATE")
                try:
                    yield conn
                except BaseException:
                    conn.execute("ROLLBACK")
                    raise
                conn.execute("COMMIT")
            except sqlite3.Error as exc:
                raise LedgerError(f"ledger {self.path}: {exc}") from exc

    def close(self) -> None:
        """Close the connection and release the instance lock (idempotent)."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None
            if self._instance is not None:
                with contextlib.suppress(OSError):
                    fcntl.flock(self._instance.fileno(), fcntl.LOCK_UN)
                self._instance.close()
                self._instance = None

    # -- campaigns ----------------------------------------------------------------------
    def start_campaign(self, actuator: str, trial_count: int, settings_json: str) -> CampaignRecord:
        """Open a new campaign; any unfinished one of the actuator is marked aborted."""
        with self._locked() as conn:
            conn.execute(
                "UPDATE campaigns SET status=?, reason='superseded by a new campaign' "
                "WHERE actuator=? AND status IN (?, ?)",
                (CampaignStatus.ABORTED, actuator, *UNFINISHED),
            )
            cursor = conn.execute(
                "INSERT INTO campaigns (actuator, created_unix_s, trial_count, settings_json, "
                "status) VALUES (?, ?, ?, ?, ?)",
                (actuator, time.time(), trial_count, settings_json, CampaignStatus.RUNNING),
            )
            campaign_id = int(cursor.lastrowid or 0)
        return CampaignRecord(
            campaign_id, actuator, trial_count, settings_json, CampaignStatus.RUNNING, None, 0
        )

    def open_campaign(self, actuator: str) -> CampaignRecord | None:
        """The actuator's unfinished (running or paused) campaign, if any."""
        with self._locked() as conn:
            row = conn.execute(
                "SELECT id, actuator, trial_count, settings_json, status, reason, "
                "next_trial_index FROM campaigns WHERE actuator=? AND status IN (?, ?) "
                "ORDER BY id DESC LIMIT 1",
                (actuator, *UNFINISHED),
            ).fetchone()
        if row is None:
            return None
        try:
            return CampaignRecord(
                int(row[0]), str(row[1]), int(row[2]), str(row[3]), CampaignStatus(row[4]),
                row[5], int(row[6]),
            )
        except (TypeError, ValueError) as exc:
            raise LedgerCorruptError(f"campaigns row {row[0]} does not decode: {exc}") from exc

    def set_campaign_status(
        self, campaign_id: int, status: CampaignStatus, reason: str | None = None
    ) -> None:
        with self._locked() as conn:
            conn.execute(
                "UPDATE campaigns SET status=?, reason=? WHERE id=?",
                (CampaignStatus(status), reason, campaign_id),
            )

    def update_campaign_settings(self, campaign_id: int, settings_json: str) -> None:
        """Store changed campaign settings (``set`` command) so a restart plans the same."""
        with self._locked() as conn:
            conn.execute(
                "UPDATE campaigns SET settings_json=? WHERE id=?", (settings_json, campaign_id)
            )

    # -- learned states and tables ------------------------------------------------------
    def save_state(self, actuator: str, campaign_id: int | None, state: NewState) -> int:
        """Store a learned state on its own (the initial one); returns its row id."""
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
                StateSource(state.source),
                time.time(),
            ),
        )
        return int(cursor.lastrowid or 0)

    @staticmethod
    def _copy_state(conn: sqlite3.Connection, state_id: int, campaign_id: int | None) -> int:
        """A revert: a new row with the content of ``state_id`` (source revert)."""
        cursor = conn.execute(
            "INSERT INTO learned_states (actuator, campaign_id, iteration, state_json, "
            "config_json, source, created_unix_s) SELECT actuator, ?, iteration, state_json, "
            "config_json, ?, ? FROM learned_states WHERE id=?",
            (campaign_id, StateSource.REVERT, time.time(), state_id),
        )
        if cursor.rowcount != 1:
            raise LedgerCorruptError(f"learned_states row {state_id} to revert to is missing")
        return int(cursor.lastrowid or 0)

    def latest_state(self, actuator: str) -> StoredState | None:
        """The actuator's current learned state: the last one committed."""
        return self._state_where("actuator=? ORDER BY id DESC LIMIT 1", (actuator,))

    def state(self, state_id: int) -> StoredState | None:
        """The learned-state row ``state_id``."""
        return self._state_where("id=?", (state_id,))

    def _state_where(self, where: str, args: tuple[Any, ...]) -> StoredState | None:
        with self._locked() as conn:
            row = conn.execute(
                f"SELECT {_STATE_COLUMNS} FROM learned_states WHERE {where}", args
            ).fetchone()
        if row is None:
            return None
        try:
            return StoredState(
                int(row[0]), str(row[1]), row[2], int(row[3]), str(row[4]), str(row[5]),
                StateSource(row[6]),
            )
        except (TypeError, ValueError) as exc:
            raise LedgerCorruptError(f"learned_states row {row[0]} does not decode: {exc}") from exc

    def record_table_set(
        self,
        actuator: str,
        learned_state_id: int | None,
        crc32: int,
        table_length: int,
        bank: int,
        limited: bool,
        knot_step_frequency_hz: float | None = None,
    ) -> int:
        """Record a table set the board confirmed holding (and running)."""
        with self._locked() as conn:
            cursor = conn.execute(
                "INSERT INTO table_sets (actuator, learned_state_id, crc32, table_length, bank, "
                "limited, uploaded_unix_s, knot_step_frequency_hz) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (actuator, learned_state_id, crc32, table_length, bank, int(limited), time.time(),
                 knot_step_frequency_hz),
            )
            return int(cursor.lastrowid or 0)

    def table_sets(self, actuator: str) -> list[TableSetRow]:
        """Every recorded upload of the actuator, oldest first."""
        with self._locked() as conn:
            rows = conn.execute(
                "SELECT id, learned_state_id, crc32, bank, knot_step_frequency_hz FROM table_sets "
                "WHERE actuator=? ORDER BY id",
                (actuator,),
            ).fetchall()
        return [TableSetRow(int(a), b, int(c), int(d), e) for a, b, c, d, e in rows]

    # -- trials -------------------------------------------------------------------------
    def learned_trials(self, campaign_id: int) -> int:
        """How many trials of the campaign were learned from (an update was computed)."""
        with self._locked() as conn:
            row = conn.execute(
                "SELECT COUNT(*) FROM trials WHERE campaign_id=? AND verdict=?",
                (campaign_id, TrialVerdict.LEARNED.value),
            ).fetchone()
        return int(row[0])

    def record_trial(
        self,
        entry: TrialEntry,
        new_state: NewState | None = None,
        raw: RawSamples | None = None,
        campaign_finished: bool = False,
        revert_to_state_id: int | None = None,
    ) -> CommittedTrial:
        """Commit one trial, the state it leads to and its raw samples in one transaction.

        ``new_state`` is a learned update; ``revert_to_state_id`` instead stores a copy of
        that earlier state (a divergence revert). The returned ``state_id`` is the row the
        axis must adopt (None: it keeps the state it ran).
        """
        if new_state is not None and revert_to_state_id is not None:
            raise ValueError("a trial stores a learned state or a revert, not both")
        blob = raw.encode() if raw is not None and self.raw_sample_retention_trials else None
        metrics_json = None if entry.metrics is None else entry.metrics.model_dump_json()
        with self._locked() as conn:
            state_id: int | None = None
            if new_state is not None:
                state_id = self._insert_state(conn, entry.actuator, entry.campaign_id, new_state)
            elif revert_to_state_id is not None:
                state_id = self._copy_state(conn, revert_to_state_id, entry.campaign_id)
            cursor = conn.execute(
                f"INSERT INTO trials ({_TRIAL_COLUMNS.removeprefix('id, ')}) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    entry.campaign_id,
                    entry.actuator,
                    WindowKind(entry.kind),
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
                    TrialVerdict(entry.verdict),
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
            self._note_best(conn, entry)
            if entry.campaign_id is not None:
                conn.execute(
                    "UPDATE campaigns SET next_trial_index=?, status=? WHERE id=?",
                    (
                        entry.trial_index + 1,
                        CampaignStatus.FINISHED if campaign_finished else CampaignStatus.RUNNING,
                        entry.campaign_id,
                    ),
                )
            count = self._commits_since_prune.get(entry.actuator, 0) + 1
            self._commits_since_prune[entry.actuator] = count
            if count >= self._prune_every:
                self._prune(conn, entry.actuator)
                self._commits_since_prune[entry.actuator] = 0
        return CommittedTrial(trial_id, state_id)

    @staticmethod
    def _note_best(conn: sqlite3.Connection, entry: TrialEntry) -> None:
        """Remember the state with the lowest RMS(e_td) any trial measured (kept by the
        retention whatever its age: the state a revert goes back to)."""
        metrics = entry.metrics
        if metrics is None or entry.ran_state_id is None:
            return
        rms = metrics.rms_trend_deviation_m
        if not (math.isfinite(rms) and rms >= 0.0):
            return
        key = f"{BEST_STATE_KEY}{entry.actuator}"
        row = conn.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
        if row is not None:
            try:
                best_rms = float(str(row[0]).split()[1])
            except (IndexError, ValueError):
                best_rms = math.inf  # unreadable: replaced by this one
            if not rms < best_rms:
                return
        conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
                     (key, f"{entry.ran_state_id} {rms!r}"))

    def user_zero(self, actuator: str) -> str | None:
        """The stored user zero of ``actuator`` (``service.axis.frames.UserZero`` text)."""
        with self._locked() as conn:
            row = conn.execute("SELECT value FROM meta WHERE key=?",
                               (f"{USER_ZERO_KEY}{actuator}",)).fetchone()
        return None if row is None else str(row[0])

    def set_user_zero(self, actuator: str, text: str) -> None:
        """Store ``actuator``'s user zero (one meta row, replaced in one transaction)."""
        if self.read_only:
            raise LedgerError(f"ledger {self.path} is read-only: the zero is not stored")
        with self._locked() as conn:
            conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
                         (f"{USER_ZERO_KEY}{actuator}", text))

    def best_state_id(self, actuator: str) -> int | None:
        """The state with the lowest RMS(e_td) a trial of ``actuator`` measured."""
        with self._locked() as conn:
            row = conn.execute("SELECT value FROM meta WHERE key=?",
                               (f"{BEST_STATE_KEY}{actuator}",)).fetchone()
        try:
            return None if row is None else int(str(row[0]).split()[0])
        except (IndexError, ValueError):
            return None

    def prune(self, actuator: str) -> None:
        """Apply the trial and state retention to ``actuator`` now (it runs on its own
        every PRUNE_EVERY_COMMITS trials)."""
        with self._locked() as conn:
            self._prune(conn, actuator)

    def _prune(self, conn: sqlite3.Connection, actuator: str) -> None:
        for kind in WindowKind:
            # raw samples go with their trial (ON DELETE CASCADE)
            conn.execute(
                "DELETE FROM trials WHERE id IN (SELECT id FROM trials WHERE actuator=? AND "
                "kind=? AND (campaign_id IS NULL OR campaign_id NOT IN (SELECT id FROM "
                "campaigns WHERE status IN ('running', 'paused'))) ORDER BY id DESC "
                "LIMIT -1 OFFSET ?)",
                (actuator, kind.value, self.trial_retention),
            )
        best = conn.execute("SELECT value FROM meta WHERE key=?",
                            (f"{BEST_STATE_KEY}{actuator}",)).fetchone()
        best_id = -1
        if best is not None:
            with contextlib.suppress(IndexError, ValueError):
                best_id = int(str(best[0]).split()[0])
        doomed = (
            "SELECT id FROM learned_states WHERE actuator=:a AND id NOT IN (SELECT id FROM "
            "learned_states WHERE actuator=:a ORDER BY id DESC LIMIT :keep) AND id != :best "
            "AND id NOT IN (SELECT ran_state_id FROM trials WHERE actuator=:a AND ran_state_id "
            "IS NOT NULL) AND id NOT IN (SELECT new_state_id FROM trials WHERE actuator=:a AND "
            "new_state_id IS NOT NULL)"
        )
        args = {"a": actuator, "keep": self.state_retention, "best": best_id}
        conn.execute(f"DELETE FROM table_sets WHERE learned_state_id IN ({doomed})", args)
        conn.execute(f"DELETE FROM learned_states WHERE id IN ({doomed})", args)
        self.prunes += 1

    def _prune_raw(self, conn: sqlite3.Connection, actuator: str) -> None:
        # Keep only the newest N trials' raw samples of this actuator (the retention), per
        # kind: a day of operation windows must not push a campaign's data out
        for kind in WindowKind:
            conn.execute(
                "DELETE FROM raw_samples WHERE trial_id IN (SELECT r.trial_id FROM raw_samples "
                "r JOIN trials t ON t.id = r.trial_id WHERE t.actuator=? AND t.kind=? "
                "ORDER BY r.trial_id DESC LIMIT -1 OFFSET ?)",
                (actuator, kind.value, self.raw_sample_retention_trials),
            )

    def raw_samples(self, trial_id: int) -> RawSamples | None:
        """Decode a trial's raw samples (None when pruned or never stored)."""
        with self._locked() as conn:
            found = conn.execute(
                "SELECT data FROM raw_samples WHERE trial_id=?", (trial_id,)
            ).fetchone()
        if found is None:
            return None
        try:
            return RawSamples.decode(bytes(found[0]))
        except (ValueError, OSError, KeyError, TypeError) as exc:
            raise LedgerCorruptError(f"raw_samples row {trial_id} does not decode: {exc}") from exc

    def trial_rows(
        self, actuator: str, limit: int | None = None, kind: WindowKind | None = None
    ) -> list[TrialRow]:
        """The actuator's newest trials (of ``kind``, default all), oldest first."""
        where, args = "actuator=?", [actuator]
        if kind is not None:
            where += " AND kind=?"
            args.append(WindowKind(kind))
        with self._locked() as conn:
            rows = conn.execute(
                f"SELECT {_TRIAL_COLUMNS} FROM trials WHERE {where} ORDER BY id DESC LIMIT ?",
                (*args, -1 if limit is None else limit),
            ).fetchall()
        return [self._trial_row(row) for row in reversed(rows)]

    @staticmethod
    def _trial_row(row: tuple[Any, ...]) -> TrialRow:
        try:
            metrics = (
                None if row[13] is None else TrialMetricsPayload.model_validate_json(row[13])
            )
            return TrialRow(
                id=int(row[0]), campaign_id=row[1], actuator=str(row[2]), kind=WindowKind(row[3]),
                trial_index=int(row[4]), iteration=int(row[5]), ran_state_id=row[6],
                table_crc32=row[7], profile=str(row[8]), profile_json=str(row[9]),
                mean_step_frequency_hz=float(row[10]), samples_received=int(row[11]),
                samples_lost=int(row[12]), metrics=metrics, verdict=TrialVerdict(row[14]),
                reason=row[15], new_state_id=row[16], started_unix_s=float(row[17]),
                finished_unix_s=float(row[18]),
            )
        except (TypeError, ValueError, ValidationError) as exc:
            raise LedgerCorruptError(f"trials row {row[0]} does not decode: {exc}") from exc

    def history(self, actuator: str, limit: int = 100) -> list[HistoryEntry]:
        """The actuator's newest ``limit`` trials as payloads, oldest first."""
        if limit < 1:
            raise ValueError(f"limit must be >= 1, got {limit}")
        return [
            HistoryEntry(**row.finished_fields()) for row in self.trial_rows(actuator, limit)
        ]
