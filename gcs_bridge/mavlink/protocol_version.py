"""PROTOCOL_VERSION (message 300), which the pinned pymavlink no longer generates.

MAVLink deprecated MAV_CMD_REQUEST_PROTOCOL_VERSION (replaced by
REQUEST_MESSAGE) and pymavlink 2.4.50's dialects carry no PROTOCOL_VERSION
message, but PX4 still answers both requests with one (mavlink_main.cpp
``Mavlink::send_protocol_version``: version 200 on a MAVLink 2 link, min 100,
max 200, the spec hash zero, the library hash of its MAVLink headers) and
QGroundControl and MAVSDK still decode it. This class is the message as
MAVLink's XML defines it, in the shape of pymavlink's generated classes, so the
links frame it like any other; its CRC extra (217) is the one mavgen derives
from the definition (a test recomputes it with pymavlink's generator).
"""

from __future__ import annotations

import struct

from pymavlink.dialects.v20 import common as mavlink2

MAVLINK_MSG_ID_PROTOCOL_VERSION = 300
# PX4 fills library_version_hash from its MAVLink headers' git hash; ours is the
# pymavlink dialect's, which has none: zeros, like PX4's spec_version_hash.
_NO_HASH = [0] * 8


class MAVLink_protocol_version_message(mavlink2.MAVLink_message):  # noqa: N801 - pymavlink's naming
    """Version and capability of protocol version (MAVLink common.xml, id 300)."""

    id = MAVLINK_MSG_ID_PROTOCOL_VERSION
    msgname = "PROTOCOL_VERSION"
    fieldnames = ["version", "min_version", "max_version", "spec_version_hash", "library_version_hash"]
    ordered_fieldnames = ["version", "min_version", "max_version", "spec_version_hash", "library_version_hash"]
    fieldtypes = ["uint16_t", "uint16_t", "uint16_t", "uint8_t", "uint8_t"]
    native_format = bytearray(b"<HHHBB")
    orders = [0, 1, 2, 3, 4]
    lengths = [1, 1, 1, 8, 8]
    array_lengths = [0, 0, 0, 8, 8]
    crc_extra = 217
    unpacker = struct.Struct("<HHH8B8B")
    instance_field = None
    instance_offset = -1

    def __init__(self, version: int, min_version: int, max_version: int, spec_version_hash, library_version_hash):
        mavlink2.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = self.instance_field
        self._instance_offset = self.instance_offset
        self.version = version
        self.min_version = min_version
        self.max_version = max_version
        self.spec_version_hash = list(spec_version_hash)
        self.library_version_hash = list(library_version_hash)

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.version, self.min_version, self.max_version, *self.spec_version_hash[:8],
            *self.library_version_hash[:8]), force_mavlink1=force_mavlink1)


def protocol_version() -> MAVLink_protocol_version_message:
    """PX4's answer on a MAVLink 2 link (every link here is MAVLink 2)."""
    return MAVLink_protocol_version_message(200, 100, 200, _NO_HASH, _NO_HASH)


def decode_protocol_version(payload: bytes) -> MAVLink_protocol_version_message:
    """The message from a received frame's payload (MAVLink 2 truncates trailing zeros)."""
    fields = MAVLink_protocol_version_message.unpacker.unpack(
        payload.ljust(MAVLink_protocol_version_message.unpacker.size, b"\0"))
    return MAVLink_protocol_version_message(fields[0], fields[1], fields[2], fields[3:11], fields[11:19])
