"""Random frames fed to both decoders (numpy batch and the per-message cantools codecs):
nothing but ProtocolError may come out, and the batch decoder counts what it drops."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from piezo_ilc.drivers.errors import ProtocolError
from piezo_ilc.drivers.protocol import codec, telemetry
from piezo_ilc.drivers.stream import TelemetryUnwrapper

_DECODERS = (
    codec.decode_command, codec.decode_command_ack, codec.decode_segment, codec.decode_hold,
    codec.decode_motion_config, codec.decode_queue_status, codec.decode_host_alive,
    codec.decode_status, codec.decode_status_motion, codec.decode_status_position,
    codec.decode_upload_result, codec.decode_select, codec.decode_bank_status,
    codec.decode_selection_status,
)

frames = st.binary(min_size=0, max_size=64)


def _feed(batch: list[bytes]) -> None:
    for data in batch:
        for decode in _DECODERS:
            with contextlib.suppress(ProtocolError):  # the only exception allowed out
                decode(data)
    for decode_batch, fd in ((telemetry.decode_classic, False), (telemetry.decode_fd, True)):
        raw = decode_batch(batch)
        expected_len = 8 if not fd else 64
        assert raw.malformed >= sum(len(f) != expected_len for f in batch)
        unwrapper = TelemetryUnwrapper(fd=fd)
        unwrapper.note_status(0.0, 0.0, 0)  # classic samples are unwrapped only once anchored
        result = unwrapper.feed(raw)
        if result is not None:
            assert np.all(np.isfinite(result.alpha_rad))
            assert result.lost >= 0


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames, min_size=1, max_size=20))
def test_random_frames_never_escape_the_decoders(batch: list[bytes]) -> None:
    _feed(batch)


@pytest.mark.slow
@pytest.mark.timeout(900)
@settings(max_examples=5000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames, min_size=20, max_size=20))
def test_1e5_random_frames_never_escape_the_decoders(batch: list[bytes]) -> None:
    # 5000 examples x 20 frames = 1e5 frames through every decoder
    _feed(batch)
