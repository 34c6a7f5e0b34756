"""Telemetry logs in MAVProxy's .tlog format: for each frame, an 8-byte
big-endian timestamp (microseconds since the Unix epoch) and the raw frame.

pymavlink reads this back (``mavlogdump.py FILE.tlog``, or
``mavutil.mavlink_connection("FILE.tlog")``). The timestamp is wall-clock time,
as in every tlog, so MAVExplorer and mavlogdump show real dates; simulated time
is inside the frames (time_boot_ms / time_usec).
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Append frames to a .tlog. Pure apart from the file: the caller gives the time."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._file: BinaryIO | None = open(self.path, "wb")
        self.frames = 0

    def write(self, frame: bytes, unix_time_s: float) -> None:
        if self._file is None:
            return
        self._file.write(_STAMP.pack(int(unix_time_s * 1e6)) + bytes(frame))
        self.frames += 1

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
