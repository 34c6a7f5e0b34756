"""MAVLink FTP, refused quickly. Sans-I/O.

The vehicle has no file system to offer. Clients that try FTP anyway (QGC and
MAVSDK probe "@PARAM/param.pck" and component metadata) should learn that at
once rather than time out, so every request gets a NAK (opcode 129) carrying an
error code from the FTP spec:

* path operations (list, open, create, remove, rename, CRC) -> FileNotFound (10)
* operations on a session (read, write, burst, truncate, terminate) ->
  InvalidSession (4) since no session was ever opened
* reset sessions and anything unknown -> Fail (1) / UnknownCommand (7)

Payload layout (FILE_TRANSFER_PROTOCOL.payload, 251 bytes): seq u16, session
u8, opcode u8, size u8, req_opcode u8, burst_complete u8, padding u8,
offset u32, data[239]. The reply's seq is the request's + 1.
"""

from __future__ import annotations

import struct
from collections.abc import Hashable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.outbox import Outgoing
from gcs_bridge.mavlink.telemetry import TelemetryContext

PAYLOAD_LEN = 251
HEADER = struct.Struct("<HBBBBBBI")   # 12 bytes

OP_NAK = 129

ERR_FAIL = 1
ERR_INVALID_SESSION = 4
ERR_UNKNOWN_COMMAND = 7
ERR_FILE_NOT_FOUND = 10

_PATH_OPS = {3, 4, 6, 8, 9, 10, 11, 13, 14}    # list, open RO, create, remove, mkdir, rmdir, open WO, rename, crc32
_SESSION_OPS = {1, 5, 7, 12, 15}               # terminate, read, write, truncate, burst read
_RESET = 2                                     # reset sessions


@dataclass(slots=True)
class FtpCounters:
    requests: int = 0
    wrong_target: int = 0


def nak_for(opcode: int) -> int:
    if opcode in _PATH_OPS:
        return ERR_FILE_NOT_FOUND
    if opcode in _SESSION_OPS:
        return ERR_INVALID_SESSION
    if opcode == _RESET:
        return ERR_FAIL
    return ERR_UNKNOWN_COMMAND


class FtpService:
    def __init__(self, ctx: TelemetryContext) -> None:
        self._ctx = ctx
        self.counters = FtpCounters()

    def handle(self, msg: mavlink2.MAVLink_message, now_s: float, sender: Hashable) -> list[Outgoing]:
        if msg.get_type() != "FILE_TRANSFER_PROTOCOL":
            return []
        if msg.target_system not in (0, self._ctx.sysid) or msg.target_component not in (0, self._ctx.compid):
            self.counters.wrong_target += 1
            return []
        self.counters.requests += 1
        payload = bytes(msg.payload).ljust(PAYLOAD_LEN, b"\x00")
        seq, session, opcode, _size, _req, _burst, _pad, _offset = HEADER.unpack_from(payload)
        header = HEADER.pack((seq + 1) & 0xFFFF, session, OP_NAK, 1, opcode, 0, 0, 0)
        reply_payload = (header + bytes([nak_for(opcode)])).ljust(PAYLOAD_LEN, b"\x00")
        reply = mavlink2.MAVLink_file_transfer_protocol_message(
            target_network=0,
            target_system=msg.get_srcSystem(),
            target_component=msg.get_srcComponent(),
            payload=list(reply_payload),
        )
        return [Outgoing(reply, sender)]
