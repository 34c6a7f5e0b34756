"""A read-only MAVLink FTP server, as PX4's ``mavlink_ftp.cpp`` answers. Sans-I/O.

It serves a :class:`~gcs_bridge.mavlink.ftp_files.FileTree` from memory (the
component metadata QGroundControl and MAVSDK download), never the host's
files. Two layers:

* :class:`FtpServer` -- one PX4 ``MavlinkFTP`` instance: payloads in, payloads
  out, the wall time as an argument. PX4 runs one per MAVLink instance (link),
  with one session.
* :class:`FtpService` -- the node's microservice: FILE_TRANSFER_PROTOCOL
  messages in, messages out, one server per link (so sessions are bounded by
  the links), and the burst stream paced through ``deadline``/``on_timer``.

Payload (FILE_TRANSFER_PROTOCOL.payload, 251 bytes): seq u16, session u8,
opcode u8, size u8, req_opcode u8, burst_complete u8, padding u8, offset u32,
data[239]. A reply carries the request's seq + 1, opcode ACK (128) or NAK
(129), req_opcode the request's opcode; a NAK's data[0] is the error code
(and data[1] the errno for FailErrno).

What PX4 does, and so this server:

* ListDirectory: ``F<name>\\t<size>`` / ``D<name>`` entries, NUL-separated,
  from entry ``offset`` on, as many as fit; EOF for an offset past the last
  entry; FileNotFound for a path that is not a directory.
* OpenFileRO: one session per server; a second open is NoSessionsAvailable
  (TerminateSession or ResetSessions first). The ACK carries the file size.
* ReadFile: up to 239 bytes at ``offset``; EOF at or past the end.
* BurstReadFile: the replies stream with seq counting on from the request's
  + 1, data from ``offset`` on; the packet that brings the burst past
  35 000 bytes has burst_complete set and the stream stops (the client asks for
  the next burst); at the end of the file a NAK EOF ends it.
* CalcFileCRC32: PX4's CRC32 (:mod:`gcs_bridge.mavlink.crc32`) of the file.
* A request whose seq + 1 is the seq of the last reply is a re-sent request
  whose reply was lost: the last reply goes again, unchanged, and nothing is
  re-executed. As PX4, only replies of at most 4 data bytes are kept for that
  (the rest are reads without side effects, fine to redo).
* The file system is read-only: CreateFile and OpenFileWO get FailErrno EROFS
  (NoSessionsAvailable while a session is open, as PX4 checks that first);
  RemoveFile, RemoveDirectory, TruncateFile, Rename get FileNotFound for a path
  that does not exist, else FailErrno EROFS; CreateDirectory FailFileExists for
  an existing path, else EROFS; WriteFile FailErrno EBADF (the only session is
  read-only), InvalidSession without one.
* A session with no request for SESSION_IDLE_S (wall) is closed (PX4: "Session
  was closed without activity").
* An unknown opcode is UnknownCommand; a size over 239 is InvalidDataSize.

Where this differs from PX4 on purpose, each for a real client:

* Session ids. PX4 answers every open with session 0 and refuses any other id.
  Here the open's ACK carries the id the client asked for (ArduPilot does that
  too), and later requests must use it. QGC and MAVSDK ask for 0 and adopt
  whatever the ACK says, so they see PX4's behaviour; pymavlink's MAVFTP adopts
  it too; MAVProxy 1.8.75 picks a random id and routes replies by it, so with
  PX4's 0 its ``ftp get`` times out.
* A re-sent request is recognised by its seq, session and opcode, not by its
  seq alone: MAVProxy starts every operation at seq 0, and PX4's test would
  answer a new open with the NAK of the previous operation's open.
* PX4 starts a burst (and tries a write) with session 0 even when no file is
  open, and then streams from a stale file size; here both are InvalidSession.
  Opening a directory read-only is FailErrno EISDIR here (PX4 opens it and
  fails on the first read).

Clocks: the idle timeout and the burst pacing wait on a peer or protect it, so
they count wall time (``wall_clock``, seconds, monotonic): a vehicle at
--speed 20 neither closes a GCS's session early nor streams 20 times faster at
it. ``deadline()`` is in simulated time like every service's; while a burst
runs it asks to be called every STREAM_PERIOD_S, and each call sends what the
wall-time budget (STREAM_PACKETS_PER_S) allows.
"""

from __future__ import annotations

import errno
import struct
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from enum import IntEnum

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.ftp_files import EMPTY_TREE, FileTree
from gcs_bridge.mavlink.outbox import Outgoing
from gcs_bridge.mavlink.telemetry import TelemetryContext

PAYLOAD_LEN = 251
HEADER = struct.Struct("<HBBBBBBI")   # 12 bytes
MAX_DATA_LEN = PAYLOAD_LEN - HEADER.size   # 239: PX4's kMaxDataLength

BURST_CHUNK_BYTES = 35_000      # PX4: "perform transfers in 35K chunks"
LAST_REPLY_MAX_DATA = 4         # PX4 keeps replies this small for re-sent requests
SESSION_IDLE_S = 10.0           # wall: PX4 closes a session without activity after 10 s
STREAM_PERIOD_S = 0.001         # simulated: how often a running burst asks to be called
STREAM_PACKETS_PER_S = 2000.0   # wall: burst pacing (about 480 kB/s of file data)
STREAM_MAX_PACKETS_PER_CALL = 8


class Opcode(IntEnum):
    NONE = 0
    TERMINATE_SESSION = 1
    RESET_SESSIONS = 2
    LIST_DIRECTORY = 3
    OPEN_FILE_RO = 4
    READ_FILE = 5
    CREATE_FILE = 6
    WRITE_FILE = 7
    REMOVE_FILE = 8
    CREATE_DIRECTORY = 9
    REMOVE_DIRECTORY = 10
    OPEN_FILE_WO = 11
    TRUNCATE_FILE = 12
    RENAME = 13
    CALC_FILE_CRC32 = 14
    BURST_READ_FILE = 15
    ACK = 128
    NAK = 129


class FtpError(IntEnum):
    """NAK codes (PX4's ErrorCode, the MAVLink FTP spec's)."""

    NONE = 0
    FAIL = 1
    FAIL_ERRNO = 2
    INVALID_DATA_SIZE = 3
    INVALID_SESSION = 4
    NO_SESSIONS_AVAILABLE = 5
    EOF = 6
    UNKNOWN_COMMAND = 7
    FILE_EXISTS = 8
    FILE_PROTECTED = 9
    FILE_NOT_FOUND = 10


@dataclass(frozen=True, slots=True)
class FtpPayload:
    """One FILE_TRANSFER_PROTOCOL payload, decoded. ``data`` holds ``size`` bytes
    (a request's size field may claim more than its data; ``size`` is kept as sent)."""

    seq: int
    session: int
    opcode: int
    size: int
    req_opcode: int = 0
    burst_complete: bool = False
    offset: int = 0
    data: bytes = b""

    def __post_init__(self) -> None:
        if not (0 <= self.seq <= 0xFFFF and 0 <= self.session <= 0xFF and 0 <= self.opcode <= 0xFF
                and 0 <= self.size <= 0xFF and 0 <= self.req_opcode <= 0xFF and 0 <= self.offset <= 0xFFFFFFFF):
            raise ValueError(f"FTP header field out of range: {self!r}")
        if len(self.data) > MAX_DATA_LEN:
            raise ValueError(f"FTP data is {len(self.data)} bytes, at most {MAX_DATA_LEN}")

    @classmethod
    def decode(cls, payload: bytes | bytearray | list[int]) -> FtpPayload:
        raw = bytes(payload)[:PAYLOAD_LEN].ljust(PAYLOAD_LEN, b"\x00")
        seq, session, opcode, size, req_opcode, burst, _pad, offset = HEADER.unpack_from(raw)
        data = raw[HEADER.size:HEADER.size + min(size, MAX_DATA_LEN)]
        return cls(seq, session, opcode, size, req_opcode, bool(burst), offset, data)

    def encode(self) -> bytes:
        head = HEADER.pack(self.seq, self.session, self.opcode, self.size, self.req_opcode,
                           int(self.burst_complete), 0, self.offset)
        return (head + self.data).ljust(PAYLOAD_LEN, b"\x00")

    @property
    def path(self) -> bytes:
        """The data as PX4's _data_as_cstring reads it: up to the first NUL."""
        return self.data.split(b"\x00", 1)[0]

    @property
    def error(self) -> FtpError | None:
        """A NAK's error code (None for anything else)."""
        if self.opcode != Opcode.NAK or not self.data:
            return None
        try:
            return FtpError(self.data[0])
        except ValueError:
            return FtpError.FAIL


def _ack(request: FtpPayload, data: bytes = b"") -> FtpPayload:
    return FtpPayload((request.seq + 1) & 0xFFFF, request.session, Opcode.ACK, len(data), request.opcode, False,
                      request.offset, data)


def _nak(request: FtpPayload, error: FtpError, errno_value: int | None = None) -> FtpPayload:
    data = bytes([error]) if error != FtpError.FAIL_ERRNO else bytes([error, errno_value or 0])
    return FtpPayload((request.seq + 1) & 0xFFFF, request.session, Opcode.NAK, len(data), request.opcode,
                      False, request.offset, data)


@dataclass(slots=True)
class _Session:
    """The one open file (PX4's _session_info)."""

    session_id: int
    content: bytes
    last_request_wall: float
    streaming: bool = False
    stream_offset: int = 0
    stream_seq: int = 0
    stream_sent_bytes: int = 0
    stream_to: Hashable = None


@dataclass(slots=True)
class FtpCounters:
    requests: int = 0
    wrong_target: int = 0
    naks: int = 0
    resent_replies: int = 0      # re-sent requests answered with the last reply
    bursts: int = 0
    burst_packets: int = 0
    idle_closed: int = 0


class FtpServer:
    """One PX4 MavlinkFTP: a single session over a read-only FileTree."""

    def __init__(self, files: FileTree, counters: FtpCounters | None = None) -> None:
        self.files = files
        self.counters = counters if counters is not None else FtpCounters()
        self._session: _Session | None = None
        self._last_reply: FtpPayload | None = None
        self._last_request: tuple[int, int, int] | None = None    # (seq, session, opcode) it answered

    # ---- requests ------------------------------------------------------------

    def handle(self, request: FtpPayload, now_wall: float, sender: Hashable = None) -> list[tuple[FtpPayload, Hashable]]:
        """Answer one request; returns (payload, to) pairs (``to`` is ``sender``)."""
        self.counters.requests += 1
        self._close_if_idle(now_wall)
        last = self._last_reply
        if last is not None and (request.seq, request.session, request.opcode) == self._last_request \
                and (request.seq + 1) & 0xFFFF == last.seq:
            self.counters.resent_replies += 1
            return [(last, sender)]
        if self._session is not None:
            self._session.last_request_wall = now_wall
        if request.size > MAX_DATA_LEN:
            reply = _nak(request, FtpError.INVALID_DATA_SIZE)
        else:
            reply = self._dispatch(request, now_wall, sender)
        self._last_reply = None
        self._last_request = (request.seq, request.session, request.opcode)
        if reply is None:           # a burst started: its packets are the replies
            return []
        return [(self._reply(reply), sender)]

    def _reply(self, reply: FtpPayload) -> FtpPayload:
        if reply.opcode == Opcode.NAK:
            self.counters.naks += 1
        if reply.size <= LAST_REPLY_MAX_DATA:
            self._last_reply = reply
        return reply

    def _open(self, req: FtpPayload) -> _Session | None:
        """The open session if ``req`` names it."""
        s = self._session
        return s if s is not None and req.session == s.session_id else None

    def _close_if_idle(self, now_wall: float) -> None:
        s = self._session
        if s is not None and now_wall - s.last_request_wall > SESSION_IDLE_S:
            self._session = None
            self._last_reply = None
            self.counters.idle_closed += 1

    def _dispatch(self, req: FtpPayload, now_wall: float, sender: Hashable) -> FtpPayload | None:
        op = req.opcode
        files = self.files
        if op == Opcode.NONE:
            return _ack(req, req.data)
        if op == Opcode.TERMINATE_SESSION:
            if self._open(req) is None:
                return _nak(req, FtpError.INVALID_SESSION)
            self._session = None
            return _ack(req)
        if op == Opcode.RESET_SESSIONS:
            self._session = None
            return _ack(req)
        if op == Opcode.LIST_DIRECTORY:
            return self._list(req)
        if op == Opcode.OPEN_FILE_RO:
            if self._session is not None:
                return _nak(req, FtpError.NO_SESSIONS_AVAILABLE)
            content = files.file(req.path)
            if content is None:
                if files.is_directory(req.path):
                    return _nak(req, FtpError.FAIL_ERRNO, errno.EISDIR)
                return _nak(req, FtpError.FILE_NOT_FOUND)
            self._session = _Session(req.session, content, now_wall)
            return _ack(req, struct.pack("<I", len(content)))
        if op == Opcode.READ_FILE:
            s = self._open(req)
            if s is None:
                return _nak(req, FtpError.INVALID_SESSION)
            if req.offset >= len(s.content):
                return _nak(req, FtpError.EOF)
            return _ack(req, s.content[req.offset:req.offset + MAX_DATA_LEN])
        if op == Opcode.BURST_READ_FILE:
            s = self._open(req)
            if s is None:
                return _nak(req, FtpError.INVALID_SESSION)
            s.streaming, s.stream_offset, s.stream_sent_bytes = True, req.offset, 0
            s.stream_seq, s.stream_to = (req.seq + 1) & 0xFFFF, sender
            self.counters.bursts += 1
            return None
        if op == Opcode.CALC_FILE_CRC32:
            crc = files.crc32(req.path)
            if crc is None:
                if files.is_directory(req.path):
                    return _nak(req, FtpError.FAIL_ERRNO, errno.EISDIR)
                return _nak(req, FtpError.FILE_NOT_FOUND)
            return _ack(req, struct.pack("<I", crc))
        if op in (Opcode.CREATE_FILE, Opcode.OPEN_FILE_WO):
            if self._session is not None:
                return _nak(req, FtpError.NO_SESSIONS_AVAILABLE)
            return _nak(req, FtpError.FAIL_ERRNO, errno.EROFS)
        if op == Opcode.WRITE_FILE:
            if self._open(req) is None:
                return _nak(req, FtpError.INVALID_SESSION)
            return _nak(req, FtpError.FAIL_ERRNO, errno.EBADF)
        if op in (Opcode.REMOVE_FILE, Opcode.REMOVE_DIRECTORY, Opcode.TRUNCATE_FILE):
            if not files.exists(req.path):
                return _nak(req, FtpError.FILE_NOT_FOUND)
            return _nak(req, FtpError.FAIL_ERRNO, errno.EROFS)
        if op == Opcode.CREATE_DIRECTORY:
            if files.exists(req.path):
                return _nak(req, FtpError.FILE_EXISTS)
            return _nak(req, FtpError.FAIL_ERRNO, errno.EROFS)
        if op == Opcode.RENAME:
            old = req.path
            if len(old) >= req.size:            # no new path after the old one's NUL
                return _nak(req, FtpError.FAIL_ERRNO, errno.EINVAL)
            if not files.exists(old):
                return _nak(req, FtpError.FILE_NOT_FOUND)
            return _nak(req, FtpError.FAIL_ERRNO, errno.EROFS)
        return _nak(req, FtpError.UNKNOWN_COMMAND)

    def _list(self, req: FtpPayload) -> FtpPayload:
        entries = self.files.listing(req.path)
        if entries is None:
            return _nak(req, FtpError.FILE_NOT_FOUND)
        out = bytearray()
        for entry in entries[req.offset:]:
            text = entry.encode()
            if len(out) + len(text) + 1 > MAX_DATA_LEN:
                break
            out += text + b"\x00"
        if not out and req.offset != 0:
            return _nak(req, FtpError.EOF)
        return _ack(req, bytes(out))

    # ---- the burst stream ------------------------------------------------------

    @property
    def streaming(self) -> bool:
        return self._session is not None and self._session.streaming

    def stream(self, max_packets: int) -> list[tuple[FtpPayload, Hashable]]:
        """Up to ``max_packets`` packets of the running burst (PX4's send())."""
        s = self._session
        out: list[tuple[FtpPayload, Hashable]] = []
        while s is not None and s.streaming and len(out) < max_packets:
            seq = s.stream_seq
            s.stream_seq = (seq + 1) & 0xFFFF
            offset = s.stream_offset
            if offset >= len(s.content):
                packet = FtpPayload(seq, s.session_id, Opcode.NAK, 1, Opcode.BURST_READ_FILE, False, offset,
                                    bytes([FtpError.EOF]))
                s.streaming = False
            else:
                data = s.content[offset:offset + MAX_DATA_LEN]
                s.stream_offset += len(data)
                s.stream_sent_bytes += len(data)
                done = s.stream_sent_bytes > BURST_CHUNK_BYTES
                packet = FtpPayload(seq, s.session_id, Opcode.ACK, len(data), Opcode.BURST_READ_FILE, done, offset,
                                    data)
                if done:
                    s.streaming = False
            self.counters.burst_packets += 1
            out.append((self._reply(packet), s.stream_to))
        return out


@dataclass(slots=True)
class _Pacing:
    """Wall-time token bucket for burst packets."""

    tokens: float = float(STREAM_MAX_PACKETS_PER_CALL)
    last_wall: float | None = None

    def take(self, now_wall: float) -> int:
        if self.last_wall is not None:
            self.tokens = min(float(STREAM_MAX_PACKETS_PER_CALL),
                              self.tokens + max(0.0, now_wall - self.last_wall) * STREAM_PACKETS_PER_S)
        self.last_wall = now_wall
        n = int(self.tokens)
        self.tokens -= n
        return n


@dataclass(frozen=True, slots=True)
class _Requester:
    """Where a reply goes: the peer and the MAVLink ids that asked."""

    peer: Hashable
    sysid: int
    compid: int


class FtpService:
    """FILE_TRANSFER_PROTOCOL for one vehicle: a :class:`FtpServer` per link.

    ``files`` is shared, read-only (one tree for a whole swarm); the sessions are
    this vehicle's, one per link as PX4 has one per MAVLink instance (the link is
    the sender's ``.link``, as the node's Peer has; a sender without one is on a
    link of its own name ""). Replies go to the sender, addressed to the
    sysid/compid that asked (MAVFTP clients drop replies meant for others)."""

    def __init__(self, ctx: TelemetryContext, files: FileTree = EMPTY_TREE, *,
                 wall_clock: Callable[[], float] = time.monotonic) -> None:
        self._ctx = ctx
        self.files = files
        self._wall = wall_clock
        self.counters = FtpCounters()
        self._servers: dict[str, FtpServer] = {}
        self._pacing: dict[str, _Pacing] = {}
        self._now_s = 0.0

    def server(self, link: str) -> FtpServer:
        srv = self._servers.get(link)
        if srv is None:
            srv = self._servers[link] = FtpServer(self.files, self.counters)
        return srv

    def handle(self, msg: mavlink2.MAVLink_message, now_s: float, sender: Hashable) -> list[Outgoing]:
        if msg.get_type() != "FILE_TRANSFER_PROTOCOL":
            return []
        self._now_s = now_s
        if msg.target_system not in (0, self._ctx.sysid) or msg.target_component not in (0, self._ctx.compid):
            self.counters.wrong_target += 1
            return []
        requester = _Requester(sender, msg.get_srcSystem(), msg.get_srcComponent())
        link = getattr(sender, "link", "")
        srv = self.server(link)
        replies = srv.handle(FtpPayload.decode(msg.payload), self._wall(), requester)
        if srv.streaming:       # a burst's first packets go at once
            replies += srv.stream(self._pacing.setdefault(link, _Pacing()).take(self._wall()))
        return [self._message(p, to) for p, to in replies]

    @staticmethod
    def _message(payload: FtpPayload, to: _Requester) -> Outgoing:
        return Outgoing(mavlink2.MAVLink_file_transfer_protocol_message(
            target_network=0, target_system=to.sysid, target_component=to.compid,
            payload=list(payload.encode())), to.peer)

    def deadline(self) -> float | None:
        if any(srv.streaming for srv in self._servers.values()):
            return self._now_s + STREAM_PERIOD_S
        return None

    def on_timer(self, now_s: float) -> list[Outgoing]:
        self._now_s = now_s
        out: list[Outgoing] = []
        for link, srv in self._servers.items():
            if not srv.streaming:
                continue
            pacing = self._pacing.setdefault(link, _Pacing())
            out.extend(self._message(p, to) for p, to in srv.stream(pacing.take(self._wall())))
        return out

