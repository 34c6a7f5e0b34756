"""Which system a MAVLink frame is for, read from its bytes before any decode.

QGroundControl's UDP link sends every message to every endpoint it has heard
from, so in a swarm each vehicle receives the commands, parameter and mission
traffic of every other vehicle of its network. Decoding those (CRC, struct
unpack, a message object) only to throw them away costs more than the whole
useful input of a vehicle. MAVLink's header carries the sender, not the target:
the target is a payload field, ``target_system`` (``target`` in
MANUAL_CONTROL), at an offset that depends on
the message. That is what the C library's message-entry table
(``target_system_ofs``) records; :data:`TARGET_SYSTEM_OFFSET` is the same table,
built once from pymavlink's generated dialect.

The intake's sort (:mod:`gcs_bridge.mavlink.intake`) reads each frame's
target through this table (MAVLink 1 and 2, signed or not) and drops the
frames of a datagram addressed to another system before any decode. Target 0 is the
broadcast and stays; so do messages without a target. MAVLink 2 drops trailing
zero bytes from a payload, so a target beyond the payload's length is 0 (a
broadcast).
"""

from __future__ import annotations

import re
import struct

from pymavlink.dialects.v20 import common as mavlink2

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_V1 = 6          # magic, len, seq, sysid, compid, msgid
HEADER_V2 = 10         # magic, len, incompat, compat, seq, sysid, compid, msgid (3 bytes)
CRC_LEN = 2
SIGNATURE_LEN = 13     # link id, 6-byte timestamp, 6-byte signature
INCOMPAT_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED

_FIELD = re.compile(r"(\d*)([a-zA-Z?])")


def _wire_offsets(cls) -> dict[str, int]:
    """Field name -> byte offset in the payload, in wire order (pymavlink's
    ordered_fieldnames and its struct format, one code per field)."""
    fmt = cls.unpacker.format
    fmt = fmt.decode() if isinstance(fmt, (bytes, bytearray)) else fmt
    codes = ["".join(m) for m in _FIELD.findall(fmt.lstrip("<"))]
    if len(codes) != len(cls.ordered_fieldnames):
        raise AssertionError(f"{cls.msgname}: {len(codes)} struct codes for {len(cls.ordered_fieldnames)} fields")
    offsets, offset = {}, 0
    for name, code in zip(cls.ordered_fieldnames, codes):
        offsets[name] = offset
        offset += struct.calcsize("<" + code)
    if offset != cls.unpacker.size:
        raise AssertionError(f"{cls.msgname}: fields add up to {offset} bytes, the payload is {cls.unpacker.size}")
    return offsets


# The one message whose target system field has another name (mavgen's
# is_target_system_field makes the same exception).
_TARGET_FIELD_BY_MESSAGE = {"MANUAL_CONTROL": "target"}


def target_system_offsets(dialect=mavlink2) -> dict[int, int]:
    """msgid -> offset of the target system in the payload, for every message of
    ``dialect`` that has one: the messages mavgen flags HAVE_TARGET_SYSTEM, at
    its ``target_system_ofs``."""
    table = {}
    for msgid, cls in dialect.mavlink_map.items():
        field = _TARGET_FIELD_BY_MESSAGE.get(cls.msgname, "target_system")
        if field in cls.fieldnames:
            table[msgid] = _wire_offsets(cls)[field]
    return table


TARGET_SYSTEM_OFFSET: dict[int, int] = target_system_offsets()
