"""The SQLite ledger: campaigns, trials, learned states, table sets and raw samples."""

from piezo_ilc.service.errors import LedgerCorruptError, LedgerError
from piezo_ilc.service.ledger.ledger import CommittedTrial, Ledger, LedgerForeign, LedgerLocked
from piezo_ilc.service.ledger.records import (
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
from piezo_ilc.service.ledger.schema import SCHEMA_VERSION

__all__ = [
    "SCHEMA_VERSION",
    "CampaignRecord",
    "CampaignStatus",
    "CommittedTrial",
    "Ledger",
    "LedgerCorruptError",
    "LedgerError",
    "LedgerForeign",
    "LedgerLocked",
    "NewState",
    "RawSamples",
    "StateSource",
    "StoredState",
    "TableSetRow",
    "TrialEntry",
    "TrialRow",
    "TrialVerdict",
    "WindowKind",
]
