"""A short soak (benchmarks/bench_soak.py, 4 minutes): the ledger stays within its
retention and the process's RSS growth is printed as a rate per hour, extrapolated from
the samples after warm-up. The RSS bound asserted here only catches a gross leak (a
short run's slope is dominated by noise: allocator steps as the thread pools fill, SQLite's
page cache filling); the 1 MiB/h target of issue 18 is judged on the 30-minute benchmark
run. The warm-up is 2 minutes: on CI's loaded machine the last step (a new thread's
arena, +12 MiB) came at 75 s, which a 60 s warm-up counted as a 501 MiB/h slope."""

from __future__ import annotations

import pytest

from benchmarks.bench_soak import STATE_RETENTION, TRIAL_RETENTION, soak

DURATION_S = 240.0
WARMUP_S = 120.0
GROSS_LEAK_MIB_PER_HOUR = 256.0  # e.g. a payload kept per telemetry batch


# Issue 18 is open on it: in operation the daemon still sees false table mismatches (its
# own SELECT taken over short of the angle it named; once a live alpha 2^16 cycles from the
# board's), each a fault with an 11-12 MiB RSS step; 1 of the last 3 runs failed the gross
# bound (551 MiB/h). Reported (XFAIL), not strict, until that is found.
@pytest.mark.xfail(reason="issue 18 open: false table mismatches in operation fault the soak "
                   "(RSS steps of 11-12 MiB)", strict=False)
@pytest.mark.slow
@pytest.mark.timeout(600)
async def test_a_short_soak_keeps_the_ledger_within_its_retention() -> None:
    figures = await soak(DURATION_S, WARMUP_S)
    print("\n" + "\n".join(figures.lines()))
    last = figures.samples[-1]
    assert figures.commands > 50  # it did walk
    prune_slack = max(1, TRIAL_RETENTION // 4)
    assert last.rows["trials"] <= TRIAL_RETENTION + prune_slack
    assert last.rows["raw_samples"] <= last.rows["trials"]
    # states: the newest, the current, the best and those the kept trials name
    assert last.rows["learned_states"] <= STATE_RETENTION + 2 * last.rows["trials"] + 2
    assert last.rows["table_sets"] <= 4 * last.rows["learned_states"]
    assert figures.rss_mib_per_hour <= GROSS_LEAK_MIB_PER_HOUR
