"""The SQLite ledger: campaigns, trials, learned states, table sets and raw samples."""

from piezo_ilc.service.errors import LedgerCorruptError, LedgerError
from piezo_ilc.service.ledger.ledger import Ledger
from piezo_ilc.service.ledger.records import (
    SCHEMA_VERSION,
    CampaignRecord,
    NewState,
    RawSamples,
    StoredState,
    TrialEntry,
)

__all__ = [
    "SCHEMA_VERSION",
    "CampaignRecord",
    "Ledger",
    "LedgerCorruptError",
    "LedgerError",
    "NewState",
    "RawSamples",
    "StoredState",
    "TrialEntry",
]
