"""Bus time of CAN frames (11-bit identifiers), for bus-load figures and the benchmark.

Classic frame: 47 + 8·n bits; CAN FD with bit-rate switch: the arbitration and end of
frame at the nominal rate, control, data and CRC at the data rate. ``worst_case=True``
adds the maximum dynamic stuff bits (one per four bits of the stuffed region).
"""

from __future__ import annotations

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def fd_length(payload_bytes: int) -> int:
    """Smallest CAN FD data length holding ``payload_bytes``."""
    for length in FD_LENGTHS:
        if length >= payload_bytes:
            return length
    raise ValueError(f"{payload_bytes} bytes do not fit one CAN FD frame")


def frame_time_s(payload_bytes: int, *, fd: bool, bitrate: float = 1e6,
                 data_bitrate: float = 5e6, worst_case: bool = False) -> float:
    """Seconds one data frame occupies the bus (including the 3-bit interframe space).

    Parameters
    ----------
    payload_bytes : int
        Data bytes (classic 0..8; FD rounded up to the next valid FD length).
    fd : bool
        CAN FD frame with bit-rate switch.
    bitrate, data_bitrate : float
        Nominal (arbitration) and data-phase bit rates [bit/s].
    worst_case : bool
        Include the maximum number of stuff bits.
    """
    if not fd:
        if not 0 <= payload_bytes <= 8:
            raise ValueError(f"classic frames carry 0..8 bytes, not {payload_bytes}")
        stuffed = 34 + 8 * payload_bytes  # SOF .. end of CRC
        bits = 47 + 8 * payload_bytes + ((stuffed - 1) // 4 if worst_case else 0)
        return bits / bitrate
    n = fd_length(payload_bytes)
    crc_bits = 17 if n <= 16 else 21
    arbitration = 17 + (4 if worst_case else 0)  # SOF, id, RRS, IDE, FDF, res, BRS
    tail = 12  # ACK slot + delimiter, EOF 7, IFS 3
    fixed_stuff = (crc_bits + 4 + 3) // 4  # stuff count + CRC carry fixed stuff bits
    data = 1 + 4 + 8 * n + 4 + crc_bits + fixed_stuff + 1  # ESI .. CRC delimiter
    if worst_case:
        data += (5 + 8 * n) // 4
    return (arbitration + tail) / bitrate + data / data_bitrate
