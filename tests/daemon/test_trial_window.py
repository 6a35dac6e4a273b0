"""TrialRecorder: the trial starts at a cycle boundary and ends at the last whole cycle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_ilc.service.axis.window import FIRST_SAMPLE, TWO_PI, TrialRecorder
from piezo_ilc.service.errors import TrialDataError


def _stream(alpha0: float, f_hz: float, n: int, rate: float = 10_000.0):
    t = np.arange(n) / rate
    alpha = alpha0 + TWO_PI * f_hz * t
    counts = np.round(alpha * 1000).astype(np.int64)
    return t, alpha, counts, np.arange(n, dtype=np.int64)


def test_window_from_boundary_to_last_whole_cycle() -> None:
    t, a, c, q = _stream(1.0, 10.0, 5000)
    recorder = TrialRecorder(cycles=3)
    done = False
    for start in range(0, a.size, 100):
        done = recorder.feed(t[start:start + 100], a[start:start + 100], c[start:start + 100],
                             q[start:start + 100])
        if done:
            break
    assert done
    data = recorder.result()
    assert data.start_alpha == pytest.approx(TWO_PI)
    assert data.alpha[0] >= TWO_PI
    assert data.alpha[0] - TWO_PI < TWO_PI * 10.0 / 10_000 + 1e-12
    assert data.alpha[-1] <= TWO_PI * 4
    assert TWO_PI * 4 - data.alpha[-1] < TWO_PI * 10.0 / 10_000 + 1e-12
    assert data.samples_lost == 0
    assert data.samples_received == data.alpha.size == data.counts.size == data.time_s.size


def test_lost_samples_counted_inside_window_only() -> None:
    t, a, c, q = _stream(0.5, 20.0, 6000)
    keep = np.ones(a.size, dtype=bool)
    keep[10:60] = False  # before the first boundary: not the trial's
    keep[2000:2100] = False  # inside the window
    keep[3000::7] = False
    recorder = TrialRecorder(cycles=4)
    for start in range(0, a.size, 64):
        s = slice(start, start + 64)
        m = keep[s]
        if recorder.feed(t[s][m], a[s][m], c[s][m], q[s][m]):
            break
    data = recorder.result()
    inside = (a >= TWO_PI) & (a <= TWO_PI * 5)
    expected_lost = int(np.sum(inside & ~keep))
    assert data.samples_lost == expected_lost
    assert data.samples_received == int(np.sum(inside & keep))


def test_progress_and_incomplete_result() -> None:
    t, a, c, q = _stream(0.0, 10.0, 1000)
    recorder = TrialRecorder(cycles=2)
    assert not recorder.feed(t, a, c, q)
    assert 0.4 < recorder.progress() < 0.6
    with pytest.raises(TrialDataError):
        recorder.result()


def test_alpha_running_backwards_is_refused() -> None:
    recorder = TrialRecorder(cycles=2)
    recorder.feed([0.0, 0.1], [7.0, 7.1], [0, 1])
    with pytest.raises(TrialDataError, match="backwards"):
        recorder.feed([0.2], [0.5], [2])


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_batch_refused(bad: float) -> None:
    recorder = TrialRecorder(cycles=1)
    with pytest.raises(TrialDataError, match="non-finite"):
        recorder.feed([0.0, 0.1], [7.0, bad], [0, 1])


def test_shape_mismatch_refused() -> None:
    with pytest.raises(TrialDataError, match="shape"):
        TrialRecorder(cycles=1).feed([0.0], [7.0, 7.1], [0, 1])


def test_classic_decimated_sequence_counts_missing_samples() -> None:
    t, a, c, q = _stream(0.0, 10.0, 3000, rate=1000.0)
    q = q * 10  # classic CAN: every 10th board sample, board sequence numbers
    keep = np.ones(a.size, dtype=bool)
    keep[50:70] = False
    recorder = TrialRecorder(cycles=2, block_size=10)
    assert recorder.feed(t[keep], a[keep], c[keep], q[keep])
    assert recorder.result().samples_lost == 20


def test_classic_dithered_sequence_counts_missing_blocks() -> None:
    # one sample per block of ten at a dithered offset: gaps of 1..19 board samples
    # between kept samples; only the skipped block numbers are losses
    rng = np.random.default_rng(7)
    blocks = np.arange(3000, dtype=np.int64)
    q = blocks * 10 + rng.integers(0, 10, blocks.size)
    t = q / 10_000.0
    a = TWO_PI * 10.0 * t
    c = np.round(a * 1000).astype(np.int64)
    keep = rng.random(blocks.size) > 0.1
    recorder = TrialRecorder(cycles=2, block_size=10)
    assert recorder.feed(t[keep], a[keep], c[keep], q[keep])
    data = recorder.result()
    inside = keep & (a >= TWO_PI) & (a <= 3 * TWO_PI)
    first, last = np.flatnonzero(inside)[[0, -1]]
    assert data.samples_received == int(np.count_nonzero(inside))
    assert data.samples_lost == int(np.count_nonzero(~keep[first:last + 1]))


def test_boundary_crossed_between_batches_starts_the_trial() -> None:
    # 100 samples per cycle in batches of 10: every crossing of 2π falls between batches.
    t, a, c, q = _stream(0.05, 10.0, 2000, rate=1000.0)
    recorder = TrialRecorder(cycles=2, block_size=1)
    done = False
    for start in range(0, a.size, 10):
        s = slice(start, start + 10)
        done = recorder.feed(t[s], a[s], c[s], q[s])
        if done:
            break
    assert done
    data = recorder.result()
    assert data.start_alpha == pytest.approx(TWO_PI)
    assert data.alpha[0] - TWO_PI < TWO_PI * 10.0 / 1000.0


@pytest.mark.parametrize("direction", [1, -1])
def test_lead_in_starts_the_window_a_cycle_after_the_mover_stood(direction: int) -> None:
    rest = 2.0
    standing = np.full(300, rest)
    _, walking, _, _ = _stream(0.0, 10.0, 6000)
    alpha = np.concatenate((standing, rest + direction * walking))
    t = np.arange(alpha.size) / 10_000.0
    c = np.round(alpha * 1000).astype(np.int64)
    q = np.arange(alpha.size, dtype=np.int64)
    recorder = TrialRecorder(cycles=2, start_alpha=FIRST_SAMPLE, direction=direction,
                             lead_in_rad=TWO_PI)
    for start in range(0, alpha.size, 128):
        s = slice(start, start + 128)
        if recorder.feed(t[s], alpha[s], c[s], q[s]):
            break
    data = recorder.result()
    assert data.start_alpha == pytest.approx(rest + direction * TWO_PI, abs=1e-12)
    first_step = TWO_PI * 10.0 / 10_000
    assert 0.0 <= direction * (data.alpha[0] - data.start_alpha) < first_step + 1e-12
    assert direction * (data.alpha[-1] - data.start_alpha) == pytest.approx(
        2 * TWO_PI, abs=first_step)


@pytest.mark.parametrize("bad", [-1.0, math.inf, math.nan])
def test_lead_in_must_be_finite_and_non_negative(bad: float) -> None:
    with pytest.raises(ValueError, match="lead_in_rad"):
        TrialRecorder(cycles=1, start_alpha=FIRST_SAMPLE, lead_in_rad=bad)
