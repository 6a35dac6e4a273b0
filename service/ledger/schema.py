"""The ledger's SQL schema, its version, the migration from version 1, and the checks
that tell a piezo-ilc ledger from a foreign or damaged file (no I/O but SQL text)."""

from __future__ import annotations

import sqlite3

SCHEMA_VERSION = 2
# SQLite's header field for the application (PRAGMA application_id): "PILC".
APPLICATION_ID = 0x50494C43

# The columns of the trials table (version 2), shared by the schema and the migration.
TRIALS_COLUMNS_SQL = """    id INTEGER PRIMARY KEY,
    campaign_id INTEGER REFERENCES campaigns(id),
    actuator TEXT NOT NULL,
    kind TEXT NOT NULL DEFAULT 'campaign' CHECK (kind IN ('campaign', 'operation')),
    trial_index INTEGER NOT NULL,
    iteration INTEGER NOT NULL,
    ran_state_id INTEGER REFERENCES learned_states(id),
    table_crc32 INTEGER,
    profile TEXT NOT NULL,
    profile_json TEXT NOT NULL,
    mean_step_frequency_hz REAL NOT NULL,
    samples_received INTEGER NOT NULL,
    samples_lost INTEGER NOT NULL,
    metrics_json TEXT,
    verdict TEXT NOT NULL CHECK (verdict IN ('learned', 'refused', 'reverted')),
    reason TEXT,
    new_state_id INTEGER REFERENCES learned_states(id),
    started_unix_s REAL NOT NULL,
    finished_unix_s REAL NOT NULL,
    UNIQUE (campaign_id, trial_index),
    CHECK ((kind = 'campaign') = (campaign_id IS NOT NULL))
"""

TABLES_SQL = f"""
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE campaigns (
    id INTEGER PRIMARY KEY,
    actuator TEXT NOT NULL,
    created_unix_s REAL NOT NULL,
    trial_count INTEGER NOT NULL,
    settings_json TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('running', 'paused', 'finished', 'aborted')),
    reason TEXT,
    next_trial_index INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE learned_states (
    id INTEGER PRIMARY KEY,
    actuator TEXT NOT NULL,
    campaign_id INTEGER REFERENCES campaigns(id),
    iteration INTEGER NOT NULL,
    state_json TEXT NOT NULL,
    config_json TEXT NOT NULL,
    source TEXT NOT NULL CHECK (source IN ('initial', 'learned', 'revert')),
    created_unix_s REAL NOT NULL
);
CREATE TABLE table_sets (
    id INTEGER PRIMARY KEY,
    actuator TEXT NOT NULL,
    learned_state_id INTEGER REFERENCES learned_states(id),
    crc32 INTEGER NOT NULL,
    table_length INTEGER NOT NULL,
    bank INTEGER NOT NULL,
    limited INTEGER NOT NULL,
    uploaded_unix_s REAL NOT NULL,
    knot_step_frequency_hz REAL
);
CREATE TABLE trials (
{TRIALS_COLUMNS_SQL});
CREATE TABLE raw_samples (
    trial_id INTEGER PRIMARY KEY REFERENCES trials(id) ON DELETE CASCADE,
    sample_count INTEGER NOT NULL,
    data BLOB NOT NULL
);
CREATE INDEX trials_by_actuator ON trials(actuator, id);
CREATE INDEX states_by_actuator ON learned_states(actuator, id);
"""

# Version 1 (the first release). Kept to migrate from, and for the migration test.
V1_TABLES_SQL = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE campaigns (
    id INTEGER PRIMARY KEY, actuator TEXT NOT NULL, created_unix_s REAL NOT NULL,
    trial_count INTEGER NOT NULL, settings_json TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('running', 'paused', 'finished', 'aborted')),
    reason TEXT, next_trial_index INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE learned_states (
    id INTEGER PRIMARY KEY, actuator TEXT NOT NULL,
    campaign_id INTEGER REFERENCES campaigns(id), iteration INTEGER NOT NULL,
    state_json TEXT NOT NULL, config_json TEXT NOT NULL,
    source TEXT NOT NULL CHECK (source IN ('initial', 'learned', 'revert')),
    created_unix_s REAL NOT NULL
);
CREATE TABLE table_sets (
    id INTEGER PRIMARY KEY, actuator TEXT NOT NULL,
    learned_state_id INTEGER REFERENCES learned_states(id), crc32 INTEGER NOT NULL,
    table_length INTEGER NOT NULL, bank INTEGER NOT NULL, limited INTEGER NOT NULL,
    uploaded_unix_s REAL NOT NULL
);
CREATE TABLE trials (
    id INTEGER PRIMARY KEY, campaign_id INTEGER NOT NULL REFERENCES campaigns(id),
    actuator TEXT NOT NULL, trial_index INTEGER NOT NULL, iteration INTEGER NOT NULL,
    ran_state_id INTEGER REFERENCES learned_states(id), table_crc32 INTEGER,
    profile TEXT NOT NULL, profile_json TEXT NOT NULL, mean_step_frequency_hz REAL NOT NULL,
    samples_received INTEGER NOT NULL, samples_lost INTEGER NOT NULL, metrics_json TEXT,
    update_applied INTEGER NOT NULL, reason TEXT,
    new_state_id INTEGER REFERENCES learned_states(id),
    started_unix_s REAL NOT NULL, finished_unix_s REAL NOT NULL,
    UNIQUE (campaign_id, trial_index)
);
CREATE TABLE raw_samples (
    trial_id INTEGER PRIMARY KEY REFERENCES trials(id) ON DELETE CASCADE,
    sample_count INTEGER NOT NULL, data BLOB NOT NULL
);
CREATE INDEX trials_by_actuator ON trials(actuator, id);
CREATE INDEX states_by_actuator ON learned_states(actuator, id);
"""

# Version 1 wrote the divergence guard's verdict only into the free-text reason.
V1_DIVERGENCE_PREFIX = "divergence guard: "

MIGRATE_V1_SQL = f"""
ALTER TABLE table_sets ADD COLUMN knot_step_frequency_hz REAL;
CREATE TABLE trials_v2 (
{TRIALS_COLUMNS_SQL});
INSERT INTO trials_v2 (id, campaign_id, actuator, kind, trial_index, iteration,
    ran_state_id, table_crc32, profile, profile_json, mean_step_frequency_hz,
    samples_received, samples_lost, metrics_json, verdict, reason, new_state_id,
    started_unix_s, finished_unix_s)
SELECT id, campaign_id, actuator, 'campaign', trial_index, iteration, ran_state_id,
    table_crc32, profile, profile_json, mean_step_frequency_hz, samples_received,
    samples_lost, metrics_json,
    CASE WHEN update_applied THEN 'learned'
         WHEN substr(coalesce(reason, ''), 1, {len(V1_DIVERGENCE_PREFIX)})
              = '{V1_DIVERGENCE_PREFIX}' THEN 'reverted'
         ELSE 'refused' END,
    reason, new_state_id, started_unix_s, finished_unix_s
FROM trials;
DROP TABLE trials;
ALTER TABLE trials_v2 RENAME TO trials;
CREATE INDEX trials_by_actuator ON trials(actuator, id);
"""

# What a piezo-ilc ledger of this version holds: table -> columns.
EXPECTED_COLUMNS: dict[str, tuple[str, ...]] = {
    "meta": ("key", "value"),
    "campaigns": ("id", "actuator", "created_unix_s", "trial_count", "settings_json",
                  "status", "reason", "next_trial_index"),
    "learned_states": ("id", "actuator", "campaign_id", "iteration", "state_json",
                       "config_json", "source", "created_unix_s"),
    "table_sets": ("id", "actuator", "learned_state_id", "crc32", "table_length", "bank",
                   "limited", "uploaded_unix_s", "knot_step_frequency_hz"),
    "trials": ("id", "campaign_id", "actuator", "kind", "trial_index", "iteration",
               "ran_state_id", "table_crc32", "profile", "profile_json",
               "mean_step_frequency_hz", "samples_received", "samples_lost", "metrics_json",
               "verdict", "reason", "new_state_id", "started_unix_s", "finished_unix_s"),
    "raw_samples": ("trial_id", "sample_count", "data"),
}


def statements(script: str) -> list[str]:
    """The statements of a script, to run one by one inside a transaction
    (``executescript`` would commit first)."""
    return [s for s in script.split(";") if s.strip()]


def table_names(conn: sqlite3.Connection) -> set[str]:
    rows = conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'").fetchall()
    return {str(name) for (name,) in rows if not str(name).startswith("sqlite_")}


def schema_problems(conn: sqlite3.Connection) -> list[str]:
    """What differs from the tables and columns of this schema version (empty: none)."""
    problems = []
    present = table_names(conn)
    for table, columns in EXPECTED_COLUMNS.items():
        if table not in present:
            problems.append(f"table {table} is missing")
            continue
        found = tuple(str(row[1]) for row in conn.execute(f"PRAGMA table_info({table})"))
        if found != columns:
            problems.append(f"table {table} has columns {list(found)}, expected {list(columns)}")
    extra = present - set(EXPECTED_COLUMNS)
    if extra:
        problems.append(f"unexpected tables {sorted(extra)}")
    return problems
