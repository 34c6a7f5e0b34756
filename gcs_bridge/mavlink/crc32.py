"""The CRC32 that PX4's FTP server and component metadata use.

PX4's ``crc32part`` (and its build's ``generate_crc.py``, "MAVLink's CRC32")
runs the reflected polynomial 0xEDB88320 from an initial value of 0 with no
final inversion. zlib's CRC-32 is the same table with the register inverted on
the way in and out, so the PX4 value is zlib's with both inversions undone:
start zlib from 0xFFFFFFFF (its ``~0`` start becomes 0) and invert the result.
QGroundControl and MAVSDK compare these values byte for byte (file cache tags,
CalcFileCRC32), so it is pinned against PX4's own table loop in the tests.
"""

from __future__ import annotations

import zlib

_MASK = 0xFFFFFFFF


def px4_crc32(data: bytes, crc: int = 0) -> int:
    """PX4's ``crc32part(data, len, crc)``: continue ``crc`` over ``data``."""
    return zlib.crc32(data, crc ^ _MASK) ^ _MASK
