"""The MAVLink FTP server without sockets: every opcode, PX4's NAK codes, bursts
across the end of a file, re-sent requests, the idle timeout, and the node's
service around it (per-link sessions, addressing, pacing in wall time)."""

from __future__ import annotations

import errno
import os
import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.crc32 import px4_crc32
from gcs_bridge.mavlink.ftp import (
    BURST_CHUNK_BYTES,
    MAX_DATA_LEN,
    SESSION_IDLE_S,
    STREAM_MAX_PACKETS_PER_CALL,
    FtpError,
    FtpPayload,
    FtpServer,
    FtpService,
    Opcode,
)
from gcs_bridge.mavlink.ftp_files import FileTree, split_path
from gcs_bridge.mavlink.node import Peer
from gcs_bridge.mavlink.telemetry import TelemetryContext

SMALL = bytes(range(256)) * 2 + b"tail"          # 516 bytes: 3 packets, the last one short
BIG = os.urandom(BURST_CHUNK_BYTES + 10 * MAX_DATA_LEN)
TREE = FileTree({"etc/extras/small.bin": SMALL, "etc/extras/big.bin": BIG, "etc/readme.txt": b"hello"})


def px4_reference_crc32(data: bytes, crc: int = 0) -> int:
    """PX4's generate_crc.py / crc32part, transcribed: table from 0x1db710640, start 0, no final xor."""
    table = []
    for i in range(256):
        k = i
        for _ in range(8):
            if k & 1:
                k ^= 0x1DB710640
            k >>= 1
        table.append(k)
    for byte in data:
        crc = (crc >> 8) ^ table[(crc & 0xFF) ^ byte]
    return crc


def req(opcode: int, data: bytes = b"", *, seq: int = 0, session: int = 0, offset: int = 0, size: int | None = None):
    return FtpPayload(seq, session, opcode, len(data) if size is None else size, 0, False, offset, data)


def one(server: FtpServer, request: FtpPayload, wall: float = 0.0) -> FtpPayload:
    (reply, _to), = server.handle(request, wall)
    assert reply.seq == (request.seq + 1) & 0xFFFF and reply.req_opcode == request.opcode
    return reply


def nak(reply: FtpPayload) -> tuple:
    assert reply.opcode == Opcode.NAK, reply
    return tuple(reply.data[:reply.size])


def opened(server: FtpServer, path: bytes = b"etc/extras/small.bin", seq: int = 0) -> FtpPayload:
    reply = one(server, req(Opcode.OPEN_FILE_RO, path, seq=seq))
    assert reply.opcode == Opcode.ACK and reply.session == 0
    return reply


# ---- CRC32 and the file tree ---------------------------------------------------


def test_crc32_is_px4s_variant_not_zlibs():
    import zlib
    for data in (b"", b"1", b"123456789", os.urandom(1000)):
        assert px4_crc32(data) == px4_reference_crc32(data)
    assert px4_crc32(b"123456789") == 0x2DFD2D88 != zlib.crc32(b"123456789")
    data = os.urandom(777)
    assert px4_crc32(data[300:], px4_crc32(data[:300])) == px4_reference_crc32(data)     # crc32part chaining


@pytest.mark.parametrize("raw, parts", [
    (b"/etc/extras/x.json", ("etc", "extras", "x.json")),
    (b"etc//extras/./x.json", ("etc", "extras", "x.json")),
    (b"/", ()), (b"", ()),
    (b"etc/../etc/x", None), (b"..", None), (b"etc/\xff", None), (b"a\x00b", None),
])
def test_paths_are_read_as_px4_reads_them_and_never_traverse(raw, parts):
    assert split_path(raw) == parts


def test_the_tree_lists_directories_and_refuses_odd_layouts():
    assert [e.encode() for e in TREE.listing("/")] == [b"Detc"]
    assert [e.encode() for e in TREE.listing("etc")] == [b"Dextras", b"Freadme.txt\t5"]
    assert TREE.listing("etc/readme.txt") is None and TREE.file("etc") is None
    assert TREE.file("/etc/../etc/readme.txt") is None
    with pytest.raises(ValueError):
        FileTree({"a": b"1", "a/b": b"2"})
    with pytest.raises(ValueError):
        FileTree({"../x": b"1"})


# ---- payload ---------------------------------------------------------------------


def test_payload_round_trip_and_short_payloads():
    p = FtpPayload(65535, 0, Opcode.READ_FILE, 3, 0, True, 0xDEADBEEF, b"abc")
    assert FtpPayload.decode(p.encode()) == p and len(p.encode()) == 251
    assert FtpPayload.decode(b"\x07\x00") == FtpPayload(7, 0, 0, 0)          # a truncated MAVLink 2 payload
    claimed = FtpPayload.decode(struct.pack("<HBBBBBBI", 1, 0, 5, 250, 0, 0, 0, 0))
    assert claimed.size == 250 and len(claimed.data) == MAX_DATA_LEN
    with pytest.raises(ValueError):
        FtpPayload(0, 0, 0, 0, data=bytes(240))


# ---- every opcode ------------------------------------------------------------------


def test_none_terminate_and_reset():
    s = FtpServer(TREE)
    assert one(s, req(Opcode.NONE, seq=1)).opcode == Opcode.ACK
    assert nak(one(s, req(Opcode.TERMINATE_SESSION, seq=2))) == (FtpError.INVALID_SESSION,)
    opened(s, seq=3)
    assert nak(one(s, req(Opcode.TERMINATE_SESSION, seq=4, session=1))) == (FtpError.INVALID_SESSION,)
    assert one(s, req(Opcode.TERMINATE_SESSION, seq=5)).opcode == Opcode.ACK
    opened(s, seq=6)
    assert one(s, req(Opcode.RESET_SESSIONS, seq=7)).opcode == Opcode.ACK
    assert nak(one(s, req(Opcode.READ_FILE, seq=8))) == (FtpError.INVALID_SESSION,)
    assert one(s, req(Opcode.RESET_SESSIONS, seq=9)).opcode == Opcode.ACK     # nothing open: still ACK


def test_list_directory_entries_offsets_and_errors():
    s = FtpServer(TREE)
    r = one(s, req(Opcode.LIST_DIRECTORY, b"/etc"))
    assert r.opcode == Opcode.ACK and r.data == b"Dextras\x00Freadme.txt\t5\x00"
    r = one(s, req(Opcode.LIST_DIRECTORY, b"etc/extras", seq=1))
    assert r.data == f"Fbig.bin\t{len(BIG)}\x00Fsmall.bin\t{len(SMALL)}\x00".encode()
    r = one(s, req(Opcode.LIST_DIRECTORY, b"etc/extras", seq=2, offset=1))
    assert r.data == f"Fsmall.bin\t{len(SMALL)}\x00".encode()
    assert nak(one(s, req(Opcode.LIST_DIRECTORY, b"etc/extras", seq=3, offset=2))) == (FtpError.EOF,)
    assert nak(one(s, req(Opcode.LIST_DIRECTORY, b"nope", seq=4))) == (FtpError.FILE_NOT_FOUND,)
    assert nak(one(s, req(Opcode.LIST_DIRECTORY, b"etc/readme.txt", seq=5))) == (FtpError.FILE_NOT_FOUND,)
    assert nak(one(s, req(Opcode.LIST_DIRECTORY, b"etc/..", seq=6))) == (FtpError.FILE_NOT_FOUND,)


def test_a_listing_stops_at_what_fits_and_goes_on_from_the_offset():
    names = [f"d/file_with_a_long_name_{i:03d}.json" for i in range(30)]
    tree = FileTree({n: b"x" * i for i, n in enumerate(names)})
    s, seen, seq = FtpServer(tree), [], 0
    while True:
        r = one(s, req(Opcode.LIST_DIRECTORY, b"d", seq=seq, offset=len(seen)))
        seq += 1
        if r.opcode == Opcode.NAK:
            assert nak(r) == (FtpError.EOF,)
            break
        assert 0 < r.size <= MAX_DATA_LEN
        seen += [e for e in r.data.split(b"\x00") if e]
        assert seq < 40
    assert seen == [f"F{n[2:]}\t{i}".encode() for i, n in enumerate(names)]


def test_open_read_and_their_errors():
    s = FtpServer(TREE)
    r = opened(s)
    assert r.size == 4 and struct.unpack("<I", r.data)[0] == len(SMALL)
    assert nak(one(s, req(Opcode.OPEN_FILE_RO, b"etc/readme.txt", seq=1))) == (FtpError.NO_SESSIONS_AVAILABLE,)
    got, seq = b"", 2
    while True:
        r = one(s, req(Opcode.READ_FILE, seq=seq, offset=len(got)))
        seq += 1
        if r.opcode == Opcode.NAK:
            assert nak(r) == (FtpError.EOF,)
            break
        assert r.offset == len(got) and r.size == len(r.data) <= MAX_DATA_LEN
        got += r.data
    assert got == SMALL and seq == 2 + 4
    assert nak(one(s, req(Opcode.READ_FILE, seq=seq, session=3))) == (FtpError.INVALID_SESSION,)
    one(s, req(Opcode.TERMINATE_SESSION, seq=seq + 1))
    assert nak(one(s, req(Opcode.OPEN_FILE_RO, b"etc/missing", seq=seq + 2))) == (FtpError.FILE_NOT_FOUND,)
    assert nak(one(s, req(Opcode.OPEN_FILE_RO, b"etc", seq=seq + 3))) == (FtpError.FAIL_ERRNO, errno.EISDIR)


def burst(s: FtpServer, seq: int, offset: int = 0, limit: int = 1000) -> list[FtpPayload]:
    return burst_in(s, seq, offset=offset, limit=limit)


def burst_in(s: FtpServer, seq: int, *, session: int = 0, offset: int = 0, limit: int = 1000) -> list[FtpPayload]:
    assert s.handle(req(Opcode.BURST_READ_FILE, seq=seq, session=session, offset=offset, size=MAX_DATA_LEN), 0.0) == []
    packets = []
    while s.streaming:
        packets += [p for p, _to in s.stream(3)]
        assert len(packets) < limit
    return packets


def test_a_burst_streams_to_the_end_of_the_file_then_naks_eof():
    s = FtpServer(TREE)
    opened(s)
    packets = burst(s, seq=10, offset=100)
    assert [p.seq for p in packets] == list(range(11, 11 + len(packets)))
    data = [p for p in packets if p.opcode == Opcode.ACK]
    assert all(p.req_opcode == Opcode.BURST_READ_FILE and not p.burst_complete for p in data)
    assert [p.offset for p in data] == [100, 339, 578][:len(data)]
    assert b"".join(p.data for p in data) == SMALL[100:]
    assert nak(packets[-1]) == (FtpError.EOF,) and packets[-1].offset == len(SMALL)
    assert len(packets) == len(data) + 1 == 3
    again = burst(s, seq=20, offset=len(SMALL))            # at the very end: only the EOF
    assert len(again) == 1 and nak(again[0]) == (FtpError.EOF,)


def test_a_long_burst_stops_after_35_kB_with_burst_complete_then_goes_on():
    s = FtpServer(TREE)
    opened(s, b"etc/extras/big.bin")
    first = burst(s, seq=1)
    assert first[-1].burst_complete and not any(p.burst_complete for p in first[:-1])
    got = b"".join(p.data for p in first)
    assert BURST_CHUNK_BYTES < len(got) <= BURST_CHUNK_BYTES + MAX_DATA_LEN
    rest = burst(s, seq=first[-1].seq + 1, offset=len(got))
    assert nak(rest[-1]) == (FtpError.EOF,)
    assert got + b"".join(p.data for p in rest[:-1]) == BIG


def test_burst_without_a_session_is_invalid():
    s = FtpServer(TREE)
    assert nak(one(s, req(Opcode.BURST_READ_FILE, seq=1))) == (FtpError.INVALID_SESSION,)
    assert not s.streaming


def test_terminate_stops_a_burst():
    s = FtpServer(TREE)
    opened(s, b"etc/extras/big.bin")
    s.handle(req(Opcode.BURST_READ_FILE, seq=1), 0.0)
    assert s.streaming and len(s.stream(2)) == 2
    assert one(s, req(Opcode.TERMINATE_SESSION, seq=9)).opcode == Opcode.ACK
    assert not s.streaming and s.stream(5) == []


def test_crc32_of_a_file_matches_the_reference():
    s = FtpServer(TREE)
    r = one(s, req(Opcode.CALC_FILE_CRC32, b"/etc/extras/big.bin"))
    assert r.opcode == Opcode.ACK and struct.unpack("<I", r.data)[0] == px4_reference_crc32(BIG)
    assert nak(one(s, req(Opcode.CALC_FILE_CRC32, b"etc/nope", seq=1))) == (FtpError.FILE_NOT_FOUND,)
    assert nak(one(s, req(Opcode.CALC_FILE_CRC32, b"etc", seq=2))) == (FtpError.FAIL_ERRNO, errno.EISDIR)


@pytest.mark.parametrize("opcode, path, expected", [
    (Opcode.CREATE_FILE, b"etc/new", (FtpError.FAIL_ERRNO, errno.EROFS)),
    (Opcode.OPEN_FILE_WO, b"etc/readme.txt", (FtpError.FAIL_ERRNO, errno.EROFS)),
    (Opcode.REMOVE_FILE, b"etc/readme.txt", (FtpError.FAIL_ERRNO, errno.EROFS)),
    (Opcode.REMOVE_FILE, b"etc/nope", (FtpError.FILE_NOT_FOUND,)),
    (Opcode.REMOVE_DIRECTORY, b"etc/extras", (FtpError.FAIL_ERRNO, errno.EROFS)),
    (Opcode.REMOVE_DIRECTORY, b"nope", (FtpError.FILE_NOT_FOUND,)),
    (Opcode.CREATE_DIRECTORY, b"etc", (FtpError.FILE_EXISTS,)),
    (Opcode.CREATE_DIRECTORY, b"var", (FtpError.FAIL_ERRNO, errno.EROFS)),
    (Opcode.TRUNCATE_FILE, b"etc/readme.txt", (FtpError.FAIL_ERRNO, errno.EROFS)),
    (Opcode.TRUNCATE_FILE, b"etc/nope", (FtpError.FILE_NOT_FOUND,)),
    (Opcode.RENAME, b"etc/readme.txt\x00etc/other.txt", (FtpError.FAIL_ERRNO, errno.EROFS)),
    (Opcode.RENAME, b"etc/nope\x00etc/other.txt", (FtpError.FILE_NOT_FOUND,)),
    (Opcode.RENAME, b"etc/readme.txt", (FtpError.FAIL_ERRNO, errno.EINVAL)),
    (Opcode.WRITE_FILE, b"data", (FtpError.INVALID_SESSION,)),
    (99, b"", (FtpError.UNKNOWN_COMMAND,)),
])
def test_the_file_system_is_read_only(opcode, path, expected):
    s = FtpServer(TREE)
    assert nak(one(s, req(opcode, path))) == expected
    assert TREE.file("etc/readme.txt") == b"hello" and TREE.file("etc/new") is None


def test_writes_with_a_session_open():
    s = FtpServer(TREE)
    opened(s)
    assert nak(one(s, req(Opcode.WRITE_FILE, b"data", seq=1))) == (FtpError.FAIL_ERRNO, errno.EBADF)
    assert nak(one(s, req(Opcode.CREATE_FILE, b"etc/new", seq=2))) == (FtpError.NO_SESSIONS_AVAILABLE,)


def test_a_size_over_239_is_invalid_data_size():
    s = FtpServer(TREE)
    bad = FtpPayload.decode(struct.pack("<HBBBBBBI", 4, 0, Opcode.OPEN_FILE_RO, 240, 0, 0, 0, 0) + b"etc/readme.txt")
    assert nak(one(s, bad)) == (FtpError.INVALID_DATA_SIZE,)


# ---- re-sent requests and the idle session ---------------------------------------------


def test_a_re_sent_open_gets_the_same_ack_without_reopening():
    s = FtpServer(TREE)
    first = opened(s, seq=41)
    again = one(s, req(Opcode.OPEN_FILE_RO, b"etc/extras/small.bin", seq=41))     # the ACK was lost
    assert again == first and s.counters.resent_replies == 1
    assert nak(one(s, req(Opcode.OPEN_FILE_RO, b"etc/extras/small.bin", seq=42))) == (FtpError.NO_SESSIONS_AVAILABLE,)


def test_a_re_sent_read_is_read_again_and_a_re_sent_terminate_is_not_done_twice():
    s = FtpServer(TREE)
    opened(s, seq=1)
    r1 = one(s, req(Opcode.READ_FILE, seq=2))
    r2 = one(s, req(Opcode.READ_FILE, seq=2))            # big replies are not kept: executed again
    assert r1 == r2 and s.counters.resent_replies == 0
    t1 = one(s, req(Opcode.TERMINATE_SESSION, seq=3))
    t2 = one(s, req(Opcode.TERMINATE_SESSION, seq=3))    # not InvalidSession: the kept ACK again
    assert t1 == t2 and t1.opcode == Opcode.ACK and s.counters.resent_replies == 1


def test_the_open_session_has_the_id_the_client_asked_for():
    s = FtpServer(TREE)
    r = one(s, req(Opcode.OPEN_FILE_RO, b"etc/extras/small.bin", session=111))
    assert r.opcode == Opcode.ACK and r.session == 111          # QGC and MAVSDK ask for 0 and get 0, as from PX4
    assert one(s, req(Opcode.READ_FILE, seq=1, session=111)).data == SMALL[:MAX_DATA_LEN]
    assert nak(one(s, req(Opcode.READ_FILE, seq=2, session=0))) == (FtpError.INVALID_SESSION,)
    packets = burst_in(s, seq=3, session=111)
    assert {p.session for p in packets} == {111} and nak(packets[-1]) == (FtpError.EOF,)
    assert nak(one(s, req(Opcode.TERMINATE_SESSION, seq=20, session=0))) == (FtpError.INVALID_SESSION,)
    assert one(s, req(Opcode.TERMINATE_SESSION, seq=21, session=111)).opcode == Opcode.ACK


def test_a_new_operation_that_starts_again_at_seq_0_is_not_taken_for_a_re_send():
    s = FtpServer(TREE)                                   # MAVProxy: a new session id, seq from 0 again
    assert nak(one(s, req(Opcode.OPEN_FILE_RO, b"@PARAM/param.pck", seq=0, session=110))) == (FtpError.FILE_NOT_FOUND,)
    r = one(s, req(Opcode.OPEN_FILE_RO, b"etc/readme.txt", seq=0, session=111))
    assert r.opcode == Opcode.ACK and r.session == 111 and s.counters.resent_replies == 0


def test_sequence_numbers_wrap():
    s = FtpServer(TREE)
    r = one(s, req(Opcode.NONE, seq=0xFFFF))
    assert r.seq == 0


def test_an_idle_session_is_closed_after_10_s_of_wall_time():
    s = FtpServer(TREE)
    s.handle(req(Opcode.OPEN_FILE_RO, b"etc/readme.txt", seq=1), 100.0)
    s.handle(req(Opcode.READ_FILE, seq=2), 100.0 + SESSION_IDLE_S - 1)
    (r, _), = s.handle(req(Opcode.READ_FILE, seq=3), 100.0 + 2 * SESSION_IDLE_S - 2)
    assert r.opcode == Opcode.ACK                           # activity kept it open
    (r, _), = s.handle(req(Opcode.READ_FILE, seq=4), 100.0 + 3 * SESSION_IDLE_S)
    assert nak(r) == (FtpError.INVALID_SESSION,) and s.counters.idle_closed == 1


# ---- the service: messages, links, pacing -----------------------------------------------------

CTX = TelemetryContext(sysid=7)
GCS = Peer("gcs", ("127.0.0.1", 14550))
API = Peer("api", ("127.0.0.1", 40000))


class FakeWall:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def ftp_message(p: FtpPayload, target_system: int = 7, target_component: int = 1, src=(255, 190)):
    msg = mavlink2.MAVLink_file_transfer_protocol_message(0, target_system, target_component, list(p.encode()))
    mav = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    wire = msg.pack(mav)
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    return parser.parse_char(wire)


def test_replies_go_to_the_sender_addressed_to_its_ids_and_wrong_targets_are_counted():
    svc = FtpService(CTX, TREE, wall_clock=FakeWall())
    (out,) = svc.handle(ftp_message(req(Opcode.OPEN_FILE_RO, b"etc/readme.txt", seq=5), src=(245, 158)), 0.0, GCS)
    m = out.message
    assert out.to == GCS and (m.target_system, m.target_component, m.target_network) == (245, 158, 0)
    assert FtpPayload.decode(m.payload).opcode == Opcode.ACK
    assert svc.handle(ftp_message(req(Opcode.NONE), target_system=8), 0.0, GCS) == []
    assert svc.handle(ftp_message(req(Opcode.NONE), target_component=154), 0.0, GCS) == []
    assert svc.counters.wrong_target == 2
    assert len(svc.handle(ftp_message(req(Opcode.NONE), target_system=0, target_component=0), 0.0, GCS)) == 1


def test_each_link_has_its_own_session():
    svc = FtpService(CTX, TREE, wall_clock=FakeWall())
    for peer in (GCS, API):
        (out,) = svc.handle(ftp_message(req(Opcode.OPEN_FILE_RO, b"etc/readme.txt")), 0.0, peer)
        assert FtpPayload.decode(out.message.payload).opcode == Opcode.ACK
    other_gcs = Peer("gcs", ("127.0.0.1", 14551))
    (out,) = svc.handle(ftp_message(req(Opcode.OPEN_FILE_RO, b"etc/readme.txt", seq=3)), 0.0, other_gcs)
    assert FtpPayload.decode(out.message.payload).error == FtpError.NO_SESSIONS_AVAILABLE


def test_a_burst_is_paced_in_wall_time_whatever_the_simulated_rate():
    wall = FakeWall()
    svc = FtpService(CTX, TREE, wall_clock=wall)
    svc.handle(ftp_message(req(Opcode.OPEN_FILE_RO, b"etc/extras/big.bin", seq=0)), 0.0, API)
    first = svc.handle(ftp_message(req(Opcode.BURST_READ_FILE, seq=1)), 0.0, API)
    assert len(first) == STREAM_MAX_PACKETS_PER_CALL and all(o.to == API for o in first)
    now_s, sent = 0.0, len(first)
    for _ in range(200):            # 200 calls of simulated time, no wall time passing: nothing more
        now_s = svc.deadline()
        sent += len(svc.on_timer(now_s))
    assert sent == STREAM_MAX_PACKETS_PER_CALL and svc.deadline() is not None
    total = 0
    for _ in range(1000):           # 1 ms of wall per call: two packets each (2000 per second)
        wall.t += 0.001
        now_s = svc.deadline()
        out = svc.on_timer(now_s)
        total += len(out)
        if svc.deadline() is None:
            break
    payloads = [FtpPayload.decode(o.message.payload) for o in first]
    assert payloads[0].seq == 2 and payloads[0].offset == 0
    assert 140 < sent + total < 160 and svc.deadline() is None     # one 35 kB burst, then burst_complete


def test_any_payload_gets_an_answer_or_nothing_and_never_raises():
    svc = FtpService(CTX, TREE, wall_clock=FakeWall())
    rng = __import__("random").Random(5)
    for i in range(3000):
        payload = bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 252)))
        if i % 3 == 0 and len(payload) > 4:         # a plausible opcode, to reach every branch
            payload = payload[:3] + bytes([rng.randrange(0, 20)]) + payload[4:]
        out = svc.handle(ftp_message(FtpPayload.decode(payload)), float(i), GCS)
        assert len(out) <= STREAM_MAX_PACKETS_PER_CALL
        svc.on_timer(float(i))
    assert svc.counters.requests == 3000
