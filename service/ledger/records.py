"""What goes into the ledger and what comes out: typed records, enums for every status.

No I/O here. Rows come out of the ledger decoded (``TrialRow.metrics`` is a payload, not
JSON text); a row that does not decode is a ``LedgerCorruptError`` naming the table and
row, raised by the ledger, never a traceback further up.
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
import numpy.typing as npt

from piezo_ilc.service.api.models import TrialMetricsPayload

# Largest raw-sample blob the ledger decodes: a 10 kHz trial of an hour is ~100 MB of
# arrays; a blob that inflates beyond this is corrupt (or hostile), not data.
MAX_RAW_SAMPLES_BYTES = 512 * 1024 * 1024


class CampaignStatus(StrEnum):
    RUNNING = "running"
    PAUSED = "paused"
    FINISHED = "finished"
    ABORTED = "aborted"


UNFINISHED = (CampaignStatus.RUNNING, CampaignStatus.PAUSED)


class StateSource(StrEnum):
    """Where a stored learned state came from."""

    INITIAL = "initial"  # the nominal tables of a new actuator
    LEARNED = "learned"  # the update of a trial
    REVERT = "revert"  # a copy of an earlier state, restored by the divergence guard


class TrialVerdict(StrEnum):
    """What the daemon decided about a finished trial."""

    LEARNED = "learned"  # the update was applied
    REFUSED = "refused"  # recorded, not learned from (the reason says why)
    REVERTED = "reverted"  # the divergence guard discarded the update, restored the best


class WindowKind(StrEnum):
    """What kind of motion a trial row records."""

    CAMPAIGN = "campaign"  # a planned trial of a learning campaign
    OPERATION = "operation"  # a whole-cycle window of normal operation, learned from


@dataclass(frozen=True)
class CampaignRecord:
    id: int
    actuator: str
    trial_count: int
    settings_json: str
    status: CampaignStatus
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
    source: StateSource


@dataclass(frozen=True)
class NewState:
    """A learned state to store with a trial."""

    iteration: int
    state_json: str
    config_json: str
    source: StateSource = StateSource.LEARNED


@dataclass(frozen=True)
class TableSetRow:
    """One table upload the board confirmed."""

    id: int
    learned_state_id: int | None
    crc32: int
    bank: int
    knot_step_frequency_hz: float | None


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
        """The arrays of a blob (ValueError when it is not what ``encode`` wrote)."""
        try:
            with zipfile.ZipFile(io.BytesIO(blob)) as archive:
                inflated = sum(info.file_size for info in archive.infolist())
        except zipfile.BadZipFile as exc:
            raise ValueError(f"not an npz archive: {exc}") from exc
        if inflated > MAX_RAW_SAMPLES_BYTES:
            raise ValueError(f"inflates to {inflated} bytes (> {MAX_RAW_SAMPLES_BYTES})")
        with np.load(io.BytesIO(blob), allow_pickle=False) as data:
            arrays = {name: np.asarray(data[name]) for name in ("time_s", "alpha", "counts")}
        if not all(a.ndim == 1 and a.size == arrays["alpha"].size for a in arrays.values()):
            raise ValueError("arrays are not 1-D of one length")
        return cls(
            time_s=arrays["time_s"].astype(np.float64),
            alpha=arrays["alpha"].astype(np.float64),
            counts=arrays["counts"].astype(np.int64),
        )


@dataclass(frozen=True)
class TrialEntry:
    """A finished trial (or operation window), as the axis hands it to ``record_trial``."""

    campaign_id: int | None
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
    verdict: TrialVerdict
    reason: str | None
    started_unix_s: float
    finished_unix_s: float
    kind: WindowKind = WindowKind.CAMPAIGN

    @property
    def update_applied(self) -> bool:
        return self.verdict is TrialVerdict.LEARNED

    def finished_fields(self) -> dict[str, Any]:
        """The fields of a finished trial as the payloads state them (``TrialPayload`` live,
        ``HistoryEntry`` from the ledger): one mapping for both."""
        return {
            "campaign_id": self.campaign_id,
            "kind": self.kind.value,
            "trial_index": self.trial_index,
            "iteration": self.iteration,
            "profile": self.profile,
            "mean_step_frequency_hz": self.mean_step_frequency_hz,
            "samples_received": self.samples_received,
            "samples_lost": self.samples_lost,
            "metrics": self.metrics,
            "update_applied": self.update_applied,
            "reason": self.reason,
            "time_unix_s": self.finished_unix_s,
        }


@dataclass(frozen=True, kw_only=True)
class TrialRow(TrialEntry):
    """A committed trial as stored, decoded: the entry plus its row ids."""

    id: int
    new_state_id: int | None
