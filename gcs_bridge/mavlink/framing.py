"""MAVLink 2 frames for what a link sends, without pymavlink's per-frame machinery.

pymavlink's ``msg.pack(mav)`` builds a header object, several bytearrays and a
CRC object per frame (about 3-4 us here). A link sends a few hundred frames a
second per vehicle, so :class:`Framer` builds the same bytes directly:

* the payload with the message class's own ``unpacker`` (its struct, in wire
  order), from the same attributes pymavlink's generated ``pack`` reads (one
  small accessor per class, generated once from the class's field tables);
* MAVLink 2 truncation of trailing zero bytes (at least one byte stays);
* the header in one struct, the link's own sequence number (mod 256);
* the CRC-16/MCRF4XX over header and payload plus the message's CRC extra,
  with fastcrc's ``mcrf4xx``, the function pymavlink itself uses.

pymavlink's generated dialect stays the only source of message definitions
(ids, field order, formats, CRC extras); tests pin the bytes to ``pack()``'s
for every message class. On a link that signs (``signing`` set and active:
:mod:`gcs_bridge.mavlink.signing`) each frame gets the signed flag and its
13-byte signature, with the link's ``link_id``. ``frame_payload`` frames a payload that was packed elsewhere
(the swarm's batch encoder packs payloads for many vehicles at once).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass

from fastcrc.crc16 import mcrf4xx
from pymavlink.dialects.v20 import common as mavlink2

MAGIC_V2 = 0xFD
INCOMPAT_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
HEADER = struct.Struct("<BBBBBBBHB")     # magic, len, incompat, compat, seq, sysid, compid, msgid (24 bits)
HEADER_LEN = HEADER.size                 # 10
CHECKSUM = struct.Struct("<H")
CHECKSUM_LEN = CHECKSUM.size


@dataclass(frozen=True, slots=True)
class WireFormat:
    """What framing needs of one message class: its id, CRC extra and payload packer."""

    msgid: int
    crc_extra: bytes                          # one byte, appended to the CRC's input
    payload: Callable[[mavlink2.MAVLink_message], bytes]   # the untruncated payload, in wire order
    size: int                                 # untruncated payload length

    @classmethod
    def of(cls, message_class: type[mavlink2.MAVLink_message]) -> WireFormat:
        """From the generated class's tables (ordered_fieldnames, native_format,
        array_lengths, unpacker): the arguments its own ``pack`` passes to
        ``unpacker.pack``, in the same order."""
        kinds = bytes(message_class.native_format)[1:].decode()     # one struct code per field, after "<"
        args = []
        for name, kind, length in zip(message_class.ordered_fieldnames, kinds, message_class.array_lengths):
            if kind == "c" and length:          # char[N]: pymavlink keeps the bytes as _<name>_raw
                args.append(f"m._{name}_raw")
            elif length:                         # numeric array: its first N items
                args.append(f"*m.{name}[:{length}]")
            else:
                args.append(f"m.{name}")
        # One lambda per class, built from the dialect's own field tables: the same
        # attribute reads as the generated pack(), without the per-call indexing.
        source = f"lambda m: pack({', '.join(args)})"
        payload = eval(source, {"pack": message_class.unpacker.pack})   # noqa: S307 - text built above from identifiers
        return cls(message_class.id, bytes([message_class.crc_extra]), payload, message_class.unpacker.size)


_FORMATS: dict[type, WireFormat] = {}


def wire_format(message_class: type[mavlink2.MAVLink_message]) -> WireFormat:
    """The class's :class:`WireFormat`, built on first use."""
    fmt = _FORMATS.get(message_class)
    if fmt is None:
        fmt = _FORMATS[message_class] = WireFormat.of(message_class)
    return fmt


def truncate(payload: bytes) -> bytes:
    """MAVLink 2's payload truncation: no trailing zero bytes, but at least one byte."""
    if payload[-1:] != b"\x00":
        return payload
    return payload.rstrip(b"\x00") or b"\x00"


class Framer:
    """One link's outgoing MAVLink 2 frames: its system and component ids and
    its sequence number (``seq``, the next frame's; the batch encoder reads and
    advances it for the frames it builds for this link). ``signing``: the
    vehicle's signing state (frames are signed while it has a key), with this
    link's ``link_id``."""

    __slots__ = ("sysid", "compid", "seq", "signing", "link_id")

    def __init__(self, sysid: int, compid: int, seq: int = 0, *, signing=None, link_id: int = 0) -> None:
        if not (0 <= sysid <= 255 and 0 <= compid <= 255):
            raise ValueError(f"sysid and compid are bytes, got {sysid}, {compid}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"a link id is a byte, got {link_id}")
        self.sysid = sysid
        self.compid = compid
        self.seq = seq & 0xFF
        self.signing = signing
        self.link_id = link_id

    def frame(self, msg: mavlink2.MAVLink_message) -> bytes:
        """The frame pymavlink's ``msg.pack`` would give with this link's ids and
        sequence number; takes the sequence number. (The message is not changed.)"""
        cls = msg.__class__
        fmt = _FORMATS.get(cls)
        if fmt is None:
            fmt = wire_format(cls)
        return self.frame_payload(fmt.msgid, fmt.crc_extra, fmt.payload(msg))

    def frame_payload(self, msgid: int, crc_extra: bytes, payload: bytes) -> bytes:
        """Frame an untruncated payload of message ``msgid``; takes the sequence number."""
        if payload[-1:] == b"\x00":
            payload = payload.rstrip(b"\x00") or b"\x00"
        seq = self.seq
        self.seq = (seq + 1) & 0xFF
        signing = self.signing
        signed = signing is not None and signing.key is not None
        head = HEADER.pack(MAGIC_V2, len(payload), INCOMPAT_SIGNED if signed else 0, 0, seq, self.sysid, self.compid,
                           msgid & 0xFFFF, msgid >> 16)
        body = head + payload
        frame = body + CHECKSUM.pack(mcrf4xx(body[1:] + crc_extra))
        if signed:
            return frame + signing.signature(frame, self.link_id)
        return frame
