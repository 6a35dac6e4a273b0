"""Host-side unwrapping of the wrapped telemetry fields and loss accounting."""

from __future__ import annotations

import numpy as np

from piezo_ilc.drivers.protocol import telemetry
from piezo_ilc.drivers.protocol.constants import ALPHA_SCALE_RAD
from piezo_ilc.drivers.stream import TelemetryUnwrapper


def _truth(n: int, start: int = 0, rate: int = 400, count_rate: int = -30_000):
    seq = start + np.arange(n, dtype=np.int64)
    return seq, seq * rate, seq * count_rate


def test_fd_unwraps_alpha_and_counts_across_wraps() -> None:
    seq, alpha, counts = _truth(30_000, start=2**32 - 1000, rate=200_000)
    unwrapper = TelemetryUnwrapper(fd=True)
    unwrapper.note_status(seq[0] / 10_000, alpha[0] * ALPHA_SCALE_RAD, int(counts[0]))
    frames = telemetry.encode_fd(int(seq[0]), alpha, counts)
    batches = [unwrapper.feed(telemetry.decode_fd(frames[i : i + 100]))
               for i in range(0, len(frames), 100)]
    got_seq = np.concatenate([b.seq for b in batches if b is not None])
    got_alpha = np.concatenate([b.alpha_rad for b in batches if b is not None])
    got_counts = np.concatenate([b.counts for b in batches if b is not None])
    assert np.array_equal(got_seq, seq)  # sequence passed 2^32 and kept counting
    np.testing.assert_allclose(got_alpha, alpha * ALPHA_SCALE_RAD, rtol=0, atol=1e-9)
    assert np.array_equal(got_counts, counts)
    assert sum(b.lost for b in batches if b is not None) == 0


def test_classic_counts_lost_frames_and_keeps_samples_in_place() -> None:
    seq, alpha, counts = _truth(20_000, rate=300)
    keep = seq % 10 == 0
    seq, alpha, counts = seq[keep], alpha[keep], counts[keep]
    rng = np.random.default_rng(3)
    delivered = rng.random(seq.size) > 0.1
    delivered[0] = True
    frames = telemetry.encode_classic(seq, alpha, counts)
    sent = [f for f, d in zip(frames, delivered, strict=True) if d]
    unwrapper = TelemetryUnwrapper(fd=False)
    unwrapper.note_status(0.0, 0.0, 0)
    batch = unwrapper.feed(telemetry.decode_classic(sent))
    assert batch is not None
    assert batch.lost == int(np.count_nonzero(~delivered))
    # every delivered sample sits at its own sequence number with its own values
    assert np.array_equal(batch.seq, seq[delivered])
    assert np.array_equal(batch.counts, counts[delivered])
    np.testing.assert_allclose(batch.alpha_rad, alpha[delivered] * ALPHA_SCALE_RAD, atol=1e-9)
    np.testing.assert_allclose(batch.time_s, seq[delivered] / 10_000)


def test_classic_dithered_blocks_count_lost_frames_exactly() -> None:
    # one sample per block of ten at a pseudo-random offset: consecutive samples are 1..19
    # board samples apart, so only block numbers (index // 10) count the lost frames
    rng = np.random.default_rng(5)
    blocks = np.arange(1_000_000 // 10, 1_000_000 // 10 + 20_000, dtype=np.int64)
    seq = blocks * 10 + rng.integers(0, 10, blocks.size)
    alpha, counts = seq * 300, seq * -30_000
    delivered = rng.random(seq.size) > 0.1
    delivered[0] = True
    frames = telemetry.encode_classic(seq, alpha, counts)
    sent = [f for f, d in zip(frames, delivered, strict=True) if d]
    unwrapper = TelemetryUnwrapper(fd=False)
    unwrapper.note_status(seq[0] / 10_000, alpha[0] * ALPHA_SCALE_RAD, int(counts[0]))
    batches = [unwrapper.feed(telemetry.decode_classic(sent[i : i + 97]))
               for i in range(0, len(sent), 97)]
    got = [b for b in batches if b is not None]
    assert sum(b.lost for b in got) == int(np.count_nonzero(~delivered))
    assert np.array_equal(np.concatenate([b.seq for b in got]), seq[delivered])
    assert np.array_equal(np.concatenate([b.counts for b in got]), counts[delivered])
    np.testing.assert_allclose(np.concatenate([b.time_s for b in got]),
                               seq[delivered] / 10_000)


def test_classic_samples_before_the_first_heartbeat_are_not_used() -> None:
    # 2^16 is not a multiple of 10: the u16 sequence of a board up for 100 s fixes neither
    # the time nor the block of a sample, so the unwrapper waits for the heartbeat
    seq = 1_000_000 + np.arange(0, 500, 10, dtype=np.int64)
    alpha, counts = seq * 30, seq * 2
    frames = telemetry.encode_classic(seq, alpha, counts)
    unwrapper = TelemetryUnwrapper(fd=False)
    assert unwrapper.feed(telemetry.decode_classic(frames[:20])) is None
    assert unwrapper.unanchored == 20
    unwrapper.note_status(seq[20] / 10_000, alpha[20] * ALPHA_SCALE_RAD, int(counts[20]))
    batch = unwrapper.feed(telemetry.decode_classic(frames[20:]))
    assert batch is not None
    assert np.array_equal(batch.seq, seq[20:]) and batch.lost == 0


def test_heartbeat_anchors_the_first_classic_sample() -> None:
    # board has run 100 s: the 16-bit sequence and 24-bit fields have wrapped many times
    seq, alpha, counts = _truth(50, start=1_000_000, rate=3000, count_rate=20_000)
    unwrapper = TelemetryUnwrapper(fd=False)
    unwrapper.note_status((seq[0] - 200) / 10_000, (alpha[0] - 600_000) * ALPHA_SCALE_RAD,
                          int(counts[0] - 4_000_000))
    batch = unwrapper.feed(telemetry.decode_classic(
        telemetry.encode_classic(seq, alpha, counts)))
    assert batch is not None
    assert np.array_equal(batch.seq, seq)
    assert np.array_equal(batch.counts, counts)
    np.testing.assert_allclose(batch.alpha_rad, alpha * ALPHA_SCALE_RAD, atol=1e-9)


def test_sequence_going_backwards_resynchronises() -> None:
    unwrapper = TelemetryUnwrapper(fd=True)
    first = telemetry.encode_fd(5000, np.arange(14, dtype=np.int64), np.arange(14, dtype=np.int64))
    unwrapper.feed(telemetry.decode_fd(first))
    restarted = telemetry.encode_fd(0, np.arange(7, dtype=np.int64), np.zeros(7, np.int64))
    batch = unwrapper.feed(telemetry.decode_fd(restarted))
    assert batch is not None and unwrapper.resyncs == 1
    assert batch.seq.tolist() == list(range(7)) and batch.lost == 0


def test_gap_longer_than_the_reanchor_limit_is_still_counted() -> None:
    seq = np.arange(0, 40_000, 10, dtype=np.int64)  # classic, 4 s of board time
    alpha, counts = seq * 50, seq * 3
    frames = telemetry.encode_classic(seq, alpha, counts)
    unwrapper = TelemetryUnwrapper(fd=False)
    unwrapper.note_status(0.0, 0.0, 0)
    unwrapper.feed(telemetry.decode_classic(frames[:100]))  # up to seq 990
    # 1.5 s without telemetry, the heartbeat keeps coming
    unwrapper.note_status(2.5, float(alpha[2500] * ALPHA_SCALE_RAD), int(counts[2500]))
    batch = unwrapper.feed(telemetry.decode_classic(frames[2500:2600]))
    assert batch is not None
    assert batch.lost == 2400
    assert np.array_equal(batch.seq, seq[2500:2600])
    assert np.array_equal(batch.counts, counts[2500:2600])
