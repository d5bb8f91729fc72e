"""Telemetry logs in the QGroundControl / MAVProxy .tlog format.

Each record is an 8-byte big-endian unsigned timestamp in microseconds since the Unix epoch,
then one raw MAVLink v1 or v2 frame. ``pymavlink.mavutil.mavlink_connection("x.tlog")`` reads
them back (each message gets ``_timestamp`` in seconds).

The writer takes simulated time: a record at simulation time ``t`` gets the timestamp
``base_us + round(t * 1e6)``. The real-time bridge passes the wall clock at its start as
``base_us``; lockstep recordings pass a fixed epoch so that their files are reproducible.
The first record of a log written by the endpoint is at simulation time 0 (the first
HEARTBEAT), which is how ``replay`` recovers the simulation time of each record.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO

FIXED_EPOCH_US = 1_767_225_600_000_000
"""2026-01-01T00:00:00Z in microseconds: the base of reproducible (lockstep) recordings."""

_HEADER = struct.Struct(">Q")


class TlogWriter:
    """Appends timestamped raw frames to a binary stream (a file by ``create``)."""

    def __init__(self, stream: BinaryIO, base_us: int = FIXED_EPOCH_US) -> None:
        self.stream = stream
        self.base_us = base_us
        self.records = 0
        self.closed = False

    @classmethod
    def create(cls, path: Path | str, base_us: int = FIXED_EPOCH_US) -> TlogWriter:
        """Open ``path`` for writing (parent folders created)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        return cls(p.open("wb"), base_us)

    def record(self, sim_time_s: float, frame: bytes | bytearray) -> None:
        """Write one frame stamped with simulation time ``sim_time_s``."""
        if self.closed:
            return
        self.stream.write(_HEADER.pack(self.base_us + int(round(sim_time_s * 1e6))))
        self.stream.write(frame)
        self.records += 1

    def flush(self) -> None:
        if not self.closed:
            self.stream.flush()

    def close(self) -> None:
        if not self.closed:
            self.stream.flush()
            self.stream.close()
            self.closed = True


def read_records(path: Path | str) -> list[tuple[int, bytes]]:
    """(timestamp_us, raw frame) of every record of a tlog, in order, timestamps exact.

    Framing only (the length from each frame's header); decoding is the caller's (pymavlink).
    A truncated last record (a log cut off mid-write) is dropped.
    """
    data = Path(path).read_bytes()
    out: list[tuple[int, bytes]] = []
    i, n = 0, len(data)
    while i + 8 + 3 <= n:
        (t_us,) = _HEADER.unpack_from(data, i)
        j = i + 8
        magic = data[j]
        if magic == 0xFD:
            length = 12 + data[j + 1] + (13 if data[j + 2] & 0x01 else 0)
        elif magic == 0xFE:
            length = 8 + data[j + 1]
        else:
            raise ValueError(f"{path}: no MAVLink frame at byte {j} (0x{magic:02x})")
        if j + length > n:
            break
        out.append((t_us, data[j:j + length]))
        i = j + length
    return out
