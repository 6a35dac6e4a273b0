"""Trial numbers as people read them: from 1 within a campaign, on every surface.

The ledger, the axis and the payloads' ``trial_index`` count from 0 (a list position);
the console, ``status``, ``history``, ``watch``, the report, the demo and the
``trial_number`` field of the payloads count from 1. Every conversion goes through here.
"""

from __future__ import annotations


def trial_number(trial_index: int) -> int:
    """The trial's number for people (1 = the first trial of its campaign)."""
    return trial_index + 1


def trial_index_of(number: int) -> int:
    """The stored 0-based index of the trial people call ``number``."""
    if number < 1:
        raise ValueError(f"trial numbers count from 1, got {number}")
    return number - 1
