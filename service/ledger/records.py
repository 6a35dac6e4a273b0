"""The ledger's schema and the records that go in and come out (no I/O but SQL text)."""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.api.models import TrialMetricsPayload

SCHEMA_VERSION = 1

SCHEMA_SQL = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS campaigns (
    id INTEGER PRIMARY KEY,
    actuator TEXT NOT NULL,
    created_unix_s REAL NOT NULL,
    trial_count INTEGER NOT NULL,
    settings_json TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('running', 'paused', 'finished', 'aborted')),
    reason TEXT,
    next_trial_index INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS learned_states (
    id INTEGER PRIMARY KEY,
    actuator TEXT NOT NULL,
    campaign_id INTEGER REFERENCES campaigns(id),
    iteration INTEGER NOT NULL,
    state_json TEXT NOT NULL,
    config_json TEXT NOT NULL,
    source TEXT NOT NULL CHECK (source IN ('initial', 'learned', 'revert')),
    created_unix_s REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS table_sets (
    id INTEGER PRIMARY KEY,
    actuator TEXT NOT NULL,
    learned_state_id INTEGER REFERENCES learned_states(id),
    crc32 INTEGER NOT NULL,
    table_length INTEGER NOT NULL,
    bank INTEGER NOT NULL,
    limited INTEGER NOT NULL,
    uploaded_unix_s REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS trials (
    id INTEGER PRIMARY KEY,
    campaign_id INTEGER NOT NULL REFERENCES campaigns(id),
    actuator TEXT NOT NULL,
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
    update_applied INTEGER NOT NULL,
    reason TEXT,
    new_state_id INTEGER REFERENCES learned_states(id),
    started_unix_s REAL NOT NULL,
    finished_unix_s REAL NOT NULL,
    UNIQUE (campaign_id, trial_index)
);
CREATE TABLE IF NOT EXISTS raw_samples (
    trial_id INTEGER PRIMARY KEY REFERENCES trials(id) ON DELETE CASCADE,
    sample_count INTEGER NOT NULL,
    data BLOB NOT NULL
);
CREATE INDEX IF NOT EXISTS trials_by_actuator ON trials(actuator, id);
CREATE INDEX IF NOT EXISTS states_by_actuator ON learned_states(actuator, id);
"""


@dataclass(frozen=True)
class CampaignRecord:
    id: int
    actuator: str
    trial_count: int
    settings_json: str
    status: str
    reason: str | None
    next_trial_index: int


@dataclass(frozen=True)
class StoredState:
    id: int
    actuator: str
    campaign_id: int | None
    iteration: int
    state_json: str
    config_json: str
    source: str


@dataclass(frozen=True)
class NewState:
    """A learned state to store with a trial."""

    iteration: int
    state_json: str
    config_json: str
    source: str = "learned"


@dataclass(frozen=True)
class RawSamples:
    """One trial's telemetry: board time [s], unwrapped alpha [rad], encoder counts."""

    time_s: npt.NDArray[np.float64]
    alpha: npt.NDArray[np.float64]
    counts: npt.NDArray[np.int64]

    def encode(self) -> bytes:
        buffer = io.BytesIO()
        np.savez_compressed(buffer, time_s=self.time_s, alpha=self.alpha, counts=self.counts)
        return buffer.getvalue()

    @classmethod
    def decode(cls, blob: bytes) -> RawSamples:
        with np.load(io.BytesIO(blob), allow_pickle=False) as data:
            return cls(
                time_s=np.asarray(data["time_s"], dtype=np.float64),
                alpha=np.asarray(data["alpha"], dtype=np.float64),
                counts=np.asarray(data["counts"], dtype=np.int64),
            )


@dataclass(frozen=True)
class TrialEntry:
    """A finished trial, as the axis hands it to ``record_trial``."""

    campaign_id: int
    actuator: str
    trial_index: int
    iteration: int
    ran_state_id: int | None
    table_crc32: int | None
    profile: str
    profile_json: str
    mean_step_frequency_hz: float
    samples_received: int
    samples_lost: int
    metrics: TrialMetricsPayload | None
    update_applied: bool
    reason: str | None
    started_unix_s: float
    finished_unix_s: float
