"""MAVLink 2 signing (PX4 main's semantics; gcs_bridge.mavlink.signing).

First the bytes and rules, in process: signed frames from the hand-built
framing path and from the swarm's batch path equal pymavlink's signed
``pack``; the screen's verdicts (unsigned, wrong key, replayed, PX4's
allow-list, the 60 s new-stream rule) and what a real link on loopback lets
through to its decoder; the key file (0600, atomic) and the timestamp
(monotonic across restarts). Then real vehicles over loopback UDP
with pymavlink clients using ``setup_signing``, MAVProxy's ``signing`` module,
and a swarm with a key. Instances 640-649 belong to this module. Every wait is
bounded in messages and wall time.
"""

from __future__ import annotations

import hashlib
import os
import select
import socket
import stat
import struct
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.framing import Framer
from gcs_bridge.mavlink.intake import DropReason
from gcs_bridge.mavlink.link import LinkPlan, UdpLink
from gcs_bridge.mavlink.node import Peer
from gcs_bridge.mavlink.outbox import StatusTextEncoder
from gcs_bridge.mavlink.setup_signing import SetupSigningService
from gcs_bridge.mavlink.signing import (
    NEW_STREAM_WINDOW,
    UNSIGNED_ALLOWED,
    SetupResult,
    Signing,
    Verdict,
    timestamp_from_unix,
)
from gcs_bridge.mavlink.signing_store import KeyStore, SigningKeyError
from gcs_bridge.zenoh.signing_gate import REFUSED, SignedOnlyCommands
from vehicle.interface import Arm, CommandResult, Result

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
WALL_S = 1.7e9                                    # a fixed wall clock (late 2023)
WALL_TS = timestamp_from_unix(WALL_S)


def client(key: bytes | None, *, sysid: int = 255, compid: int = 190, link_id: int = 0,
           timestamp: int = WALL_TS) -> mavlink2.MAVLink:
    """A pymavlink packer, signing with ``key`` as ``setup_signing`` would."""
    mav = mavlink2.MAVLink(None, sysid, compid)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.link_id = link_id
        mav.signing.timestamp = timestamp
        mav.signing.sign_outgoing = True
    return mav


def arm_frame(mav: mavlink2.MAVLink, arm: bool = True) -> bytes:
    return mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1.0 if arm else 0.0, 0, 0, 0, 0, 0, 0).pack(mav)


def sample_messages() -> list[mavlink2.MAVLink_message]:
    return [
        mavlink2.MAVLink_heartbeat_message(2, 12, 0x81, 0x30000, 3, 3),
        mavlink2.MAVLink_attitude_message(1234, 0.1, -0.2, 3.0, 0.0, 0.0, 0.5),
        mavlink2.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),      # truncated to one byte
        mavlink2.MAVLink_statustext_message(6, b"hello", 0, 0),
        mavlink2.MAVLink_command_ack_message(400, 0, 0, 0, 255, 190),
    ]


# ---- the bytes -----------------------------------------------------------------


def test_hand_framed_signed_frames_equal_pymavlinks_signed_pack():
    signing = Signing(KEY, wall_clock=lambda: WALL_S)
    framer = Framer(1, 1, signing=signing, link_id=3)
    theirs = client(KEY, sysid=1, compid=1, link_id=3, timestamp=WALL_TS + 1)   # our first is wall + 1
    for seq, msg in enumerate(sample_messages() * 2):
        mine = framer.frame(msg)
        theirs.seq = seq                                # pymavlink's send() advances it, pack() does not
        assert mine == msg.pack(theirs)
        assert mine[2] & mavlink2.MAVLINK_IFLAG_SIGNED and mine[4] == seq and mine[-13] == 3


def test_frames_built_unsigned_elsewhere_are_signed_to_the_same_bytes():
    """The swarm's batch encoder builds unsigned frames; sign_frames re-flags, re-CRCs and signs them."""
    unsigned = Framer(7, 1)
    built = b"".join(unsigned.frame(m) for m in sample_messages())
    signing = Signing(KEY, wall_clock=lambda: WALL_S)
    theirs = client(KEY, sysid=7, compid=1, link_id=1, timestamp=WALL_TS + 1)
    expected = []
    for seq, msg in enumerate(sample_messages()):
        theirs.seq = seq
        expected.append(msg.pack(theirs))
    assert signing.sign_frames(built, link_id=1) == b"".join(expected)


def test_the_timestamp_is_wall_clock_at_least_and_always_increases():
    wall = [WALL_S]
    signing = Signing(KEY, timestamp=WALL_TS + 500_000, wall_clock=lambda: wall[0])   # stored 5 s ahead
    stamps = [signing.next_timestamp() for _ in range(3)]
    assert stamps == [WALL_TS + 500_001, WALL_TS + 500_002, WALL_TS + 500_003]
    wall[0] += 10.0                                  # the wall clock passes it: it leads again
    assert signing.next_timestamp() == timestamp_from_unix(wall[0])
    wall[0] -= 100.0                                 # a clock stepped back never moves the timestamp back
    assert signing.next_timestamp() == timestamp_from_unix(WALL_S + 10.0) + 1
    assert timestamp_from_unix(1420070400 + 1.0) == 100_000 and timestamp_from_unix(0) == 0


# ---- the screen ----------------------------------------------------------------


def test_screen_verdicts_unsigned_wrong_key_replayed_and_the_allow_list():
    vehicle = Signing(KEY, wall_clock=lambda: WALL_S)
    good = client(KEY)
    signed_arm = arm_frame(good)
    assert vehicle.check(signed_arm) is Verdict.SIGNED
    assert vehicle.check(signed_arm) is Verdict.REPLAYED                          # the same frame again
    assert vehicle.check(arm_frame(client(None))) is Verdict.UNSIGNED
    assert vehicle.check(arm_frame(client(OTHER_KEY, link_id=9))) is Verdict.BAD_SIGNATURE
    v1_arm = mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(
        client(None), force_mavlink1=True)
    assert vehicle.check(v1_arm) is Verdict.UNSIGNED                              # MAVLink 1 cannot sign
    unsigned = client(None)
    for msg in (mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
                mavlink2.MAVLink_radio_status_message(200, 190, 50, 40, 30, 0, 0)):
        assert vehicle.check(msg.pack(unsigned)) is Verdict.ALLOWED_UNSIGNED
    assert vehicle.check(mavlink2.MAVLink_param_request_list_message(1, 1).pack(unsigned)) is Verdict.UNSIGNED


def test_streams_are_sysid_compid_link_id_and_a_new_stream_may_lag_60_s():
    vehicle = Signing(KEY, wall_clock=lambda: WALL_S)
    assert vehicle.check(arm_frame(client(KEY, link_id=0, timestamp=WALL_TS + 100))) is Verdict.SIGNED
    # an older timestamp on the same stream: replayed; on another link id, sysid or compid: a stream of its own
    assert vehicle.check(arm_frame(client(KEY, link_id=0, timestamp=WALL_TS + 50))) is Verdict.REPLAYED
    assert vehicle.check(arm_frame(client(KEY, link_id=1, timestamp=WALL_TS + 50))) is Verdict.SIGNED
    assert vehicle.check(arm_frame(client(KEY, sysid=254, timestamp=WALL_TS + 50))) is Verdict.SIGNED
    assert vehicle.check(arm_frame(client(KEY, compid=191, timestamp=WALL_TS + 50))) is Verdict.SIGNED
    # a new stream: up to 60 s behind the vehicle's newest timestamp is accepted, more is a replay
    newest = vehicle.timestamp
    assert vehicle.check(arm_frame(client(KEY, link_id=5, timestamp=newest - NEW_STREAM_WINDOW))) is Verdict.SIGNED
    assert vehicle.check(arm_frame(client(KEY, link_id=6, timestamp=newest - NEW_STREAM_WINDOW - 1))) \
        is Verdict.REPLAYED


def test_a_forged_frame_cannot_lock_a_real_stream_out():
    """pymavlink records a stream's timestamp before it compares the signature;
    the wrapper undoes that, so a wrong-key frame far in the future does not make
    the real sender's next frames look replayed."""
    vehicle = Signing(KEY, wall_clock=lambda: WALL_S)
    assert vehicle.check(arm_frame(client(KEY, timestamp=WALL_TS + 10))) is Verdict.SIGNED
    forged = arm_frame(client(OTHER_KEY, timestamp=WALL_TS + 10**9))       # same (link, sysid, compid)
    assert vehicle.check(forged) is Verdict.BAD_SIGNATURE
    assert vehicle.check(arm_frame(client(KEY, timestamp=WALL_TS + 20))) is Verdict.SIGNED
    first_forged = arm_frame(client(OTHER_KEY, link_id=42, timestamp=WALL_TS + 10**9))   # a new stream
    assert vehicle.check(first_forged) is Verdict.BAD_SIGNATURE
    assert vehicle.check(arm_frame(client(KEY, link_id=42, timestamp=WALL_TS + 30))) is Verdict.SIGNED


class LinkUnderTest:
    """A real signing link on loopback and a peer socket that sends it datagrams:
    what arrives goes the product's way in (``UdpLink.read``: the intake's sort
    and its frame filter; ``take``: the signature check, then the decode)."""

    def __init__(self, signing: Signing) -> None:
        self.peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.peer.bind(("127.0.0.1", 0))
        try:
            self.link = UdpLink(LinkPlan("api", ("127.0.0.1", 0), self.peer.getsockname()), sysid=1,
                                signing=signing, link_id=1)
        except OSError:
            self.peer.close()
            raise

    def deliver(self, *datagrams: bytes) -> list[mavlink2.MAVLink_message]:
        """Send ``datagrams``, read them all (bounded) and decode what the link lets through."""
        link = self.link
        expected = link.counters.datagrams_in + len(datagrams)
        for d in datagrams:
            self.peer.sendto(d, link.bound)
        for _ in range(50):
            if link.counters.datagrams_in >= expected:
                break
            select.select([link.fileno()], [], [], 0.1)
            link.read()
        assert link.counters.datagrams_in == expected, "the datagrams did not arrive"
        return [m for _, m in link.take(None)]

    def close(self) -> None:
        self.link.close()
        self.peer.close()


def signed_with(frame: bytes, key: bytes) -> bool:
    """Whether ``frame`` carries a MAVLink 2 signature made with ``key`` (checked
    here by hand, not by the code under test)."""
    return (frame[0] == 0xFD and bool(frame[2] & mavlink2.MAVLINK_IFLAG_SIGNED)
            and hashlib.sha256(key + frame[:-6]).digest()[:6] == frame[-6:])


def test_the_link_decodes_only_accepted_frames_and_counts_each_reject_by_its_reason():
    vehicle = Signing(KEY, wall_clock=lambda: WALL_S)
    good, bad, none = client(KEY), client(OTHER_KEY, link_id=3), client(None)
    hb = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(none)
    signed1, signed2 = arm_frame(good), arm_frame(good, arm=False)
    link = LinkUnderTest(vehicle)
    try:
        c, drops = link.link.counters, link.link.intake.drops
        got = link.deliver(arm_frame(none) + signed1 + arm_frame(bad) + hb + signed2)
        assert [bytes(m.get_msgbuf()) for m in got] == [signed1, hb, signed2]        # in order, byte for byte
        assert (c.unsigned_in, c.badsig_in, c.replayed_in) == (1, 1, 0)
        assert link.deliver(signed1 + signed2) == [] and (c.unsigned_in, c.badsig_in, c.replayed_in) == (1, 1, 2)
        # junk, then an unsigned frame: the sort resyncs onto the frame, and the filter still rejects it
        assert link.deliver(b"\x01\x02junk" + arm_frame(none)) == []
        assert (c.unsigned_in, drops[DropReason.BAD_MAGIC]) == (2, 1)
        fine = arm_frame(good)
        assert [bytes(m.get_msgbuf()) for m in link.deliver(fine)] == [fine]
        assert drops[DropReason.REJECTED] == c.signing_rejected == 5 and c.bad_in == 1
    finally:
        link.close()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(
    st.sampled_from(["signed", "unsigned", "wrong", "heartbeat", "v1", "replay"]),
    st.binary(max_size=40)), max_size=8), st.integers(min_value=0, max_value=300))
def test_whatever_arrives_only_signed_or_allow_listed_frames_reach_the_decoder(pieces, cut):
    """Frames of every kind and junk, in any order, truncated anywhere, into a
    real link: nothing raises, and what it decodes is only frames signed with
    the key (each once) and PX4's unsigned allow-list."""
    vehicle = Signing(KEY, wall_clock=lambda: WALL_S)
    good, wrong, none = client(KEY, timestamp=WALL_TS + 1), client(OTHER_KEY, link_id=7), client(None)
    cmd = mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    sent: list[bytes] = []

    def signed() -> bytes:
        sent.append(cmd.pack(good))
        return sent[-1]

    make = {
        "signed": signed,
        "unsigned": lambda: cmd.pack(none),
        "wrong": lambda: cmd.pack(wrong),
        "heartbeat": lambda: mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(none),
        "v1": lambda: cmd.pack(none, force_mavlink1=True),
        "replay": lambda: sent[-1] if sent else b"",
    }
    data = b"".join(make[p]() if isinstance(p, str) else p for p in pieces)
    data = data[:len(data) - cut] if cut < len(data) else data
    link = LinkUnderTest(vehicle)
    try:
        got = link.deliver(data)
    finally:
        link.close()
    signatures = []
    for m in got:
        buf = bytes(m.get_msgbuf())
        if m.get_msgId() in UNSIGNED_ALLOWED and (buf[0] == 0xFE or not buf[2] & mavlink2.MAVLINK_IFLAG_SIGNED):
            continue
        assert signed_with(buf, KEY) and m.get_signed(), m
        signatures.append(buf[-13:])
    assert len(set(signatures)) == len(signatures)                   # no replay got through


# ---- the key file and SETUP_SIGNING ---------------------------------------------


def test_key_store_writes_0600_atomically_and_refuses_a_malformed_file(tmp_path):
    store = KeyStore(tmp_path / "keys" / "vehicle.key")
    assert store.load() == (None, 0)                                    # no file: signing off
    store.replace(KEY, 1234)
    assert stat.S_IMODE(os.stat(store.key_path).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(store.timestamp_path).st_mode) == 0o600
    assert store.key_path.read_text().strip() == KEY.hex()
    assert store.load() == (KEY, 1234)
    assert sorted(p.name for p in store.key_path.parent.iterdir()) == ["vehicle.key", "vehicle.key.timestamp"]
    store.save_timestamp(1000)                                          # never moves back
    assert store.load_timestamp() == 1234
    store.replace(None, 0)                                              # signing off: zeros, as PX4 writes
    assert store.load() == (None, 1234)
    for text, why in (("abc", "expected 64"), ("zz" * 32, "not hexadecimal")):
        store.key_path.write_text(text)
        with pytest.raises(SigningKeyError, match=why) as err:
            store.load()
        assert text not in str(err.value)                               # the contents are never echoed


def test_restart_keeps_the_key_and_the_timestamp_moves_only_forward(tmp_path):
    store = KeyStore(tmp_path / "k")
    store.replace(KEY, WALL_TS + 10**8)                                 # stored: 1000 s ahead of the clock
    first = Signing.from_store(store, wall_clock=lambda: WALL_S)
    assert first.key == KEY and first.timestamp == WALL_TS + 10**8 + 1   # stored + 1, not the wall clock
    for _ in range(5):
        first.next_timestamp()
    first.checkpoint()
    second = Signing.from_store(store, wall_clock=lambda: WALL_S)
    assert second.key == KEY and second.timestamp == first.timestamp + 1


def setup_message(key: bytes, timestamp: int, target: int = 1, signed_by: bytes | None = None):
    """A decoded SETUP_SIGNING, as the link hands it to the node (signed or not)."""
    mav = client(signed_by)
    frame = mavlink2.MAVLink_setup_signing_message(target, 1, list(key), timestamp).pack(mav)
    (msg,) = mavlink2.MAVLink(None, 0, 0).parse_buffer(frame)
    msg._signed = signed_by is not None
    return msg


def test_setup_signing_rules(tmp_path):
    store = KeyStore(tmp_path / "k")
    signing = Signing(store=store, wall_clock=lambda: WALL_S)
    service = SetupSigningService(signing, sysid=1, compid=1, texts=StatusTextEncoder())
    peer = Peer("gcs", ("127.0.0.1", 14550))

    def text(out) -> str:
        return b"".join(o.message.text if isinstance(o.message.text, bytes) else o.message.text.encode()
                        for o in out).decode()

    assert service.handle(setup_message(KEY, 5, target=2), 0.0, peer, armed=False) == []   # another system's
    assert not signing.active
    assert "refused while armed" in text(service.handle(setup_message(KEY, 5), 0.0, peer, armed=True))
    assert not signing.active and not store.key_path.exists()
    reply = service.handle(setup_message(KEY, 5), 0.0, peer, armed=False)
    assert "key accepted" in text(reply) and KEY.hex() not in text(reply)
    assert signing.key == KEY and signing.timestamp == WALL_TS          # max(requested, wall clock)
    assert store.load()[0] == KEY
    # with a key, an unsigned SETUP_SIGNING is refused (the screen drops it first on a real link)
    assert "must be signed" in text(service.handle(setup_message(OTHER_KEY, 5), 0.0, peer, armed=False))
    assert signing.key == KEY
    # signed with the current key, all zeros: signing off, stored as off
    assert "signing disabled" in text(service.handle(setup_message(bytes(32), 0, signed_by=KEY), 0.0, peer, False))
    assert not signing.active and store.load()[0] is None


def test_a_swarms_key_is_read_only():
    signing = Signing(KEY, store=KeyStore(Path("unused"), read_only=True), wall_clock=lambda: WALL_S)
    assert signing.setup(OTHER_KEY, 1) is SetupResult.REFUSED_READ_ONLY and signing.key == KEY


def test_zenoh_commands_are_refused_while_signing_is_on():
    class Vehicle:
        name = "v"

        def submit(self, command):
            return CommandResult(Result.ACCEPTED)

    signing = Signing(wall_clock=lambda: WALL_S)
    gated = SignedOnlyCommands(Vehicle(), signing)
    assert gated.submit(Arm()).result is Result.ACCEPTED and gated.name == "v"
    signing.setup(KEY, 0)
    refused = gated.submit(Arm())
    assert refused.result is Result.DENIED and refused.reason == REFUSED and gated.refused == 1


# ---- one link over real UDP ----------------------------------------------------


def test_a_signing_link_screens_before_decode_and_tlog_and_flags_what_it_verified(tmp_path):
    """In process, a real socket: what a link hands the node, what it counts,
    what it logs, and that frames built by the swarm's batch path go out signed."""
    import socket

    from gcs_bridge.mavlink.link import LinkPlan, UdpLink
    from gcs_bridge.mavlink.tlog import TlogWriter

    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(5.0)
    signing = Signing(KEY)
    tlog = TlogWriter(tmp_path / "link.tlog")
    link = UdpLink(LinkPlan("api", ("127.0.0.1", 0), peer.getsockname()), sysid=1, tlog=tlog,
                   signing=signing, link_id=1)
    try:
        good, none = client(KEY, timestamp=signing.timestamp), client(None)
        hb_unsigned = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(none)
        hb_signed = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(good)
        setup = mavlink2.MAVLink_setup_signing_message(1, 1, list(OTHER_KEY), 0).pack(good)
        datagram = arm_frame(none) + hb_unsigned + arm_frame(client(OTHER_KEY, link_id=4, timestamp=signing.timestamp)) + hb_signed + setup
        peer.sendto(datagram, link.bound)
        peer.sendto(hb_signed, link.bound)                                   # a replay
        received: list = []
        for _ in range(20):                                                  # bounded; 2 datagrams
            select.select([link.fileno()], [], [], 0.5)
            got, _bad = link.receive()
            received += [m for _, m in got]
            if link.counters.datagrams_in >= 2:
                break
        assert [m.get_type() for m in received] == ["HEARTBEAT", "HEARTBEAT", "SETUP_SIGNING"]
        assert [m.get_signed() for m in received] == [False, True, True]
        assert [signing.vouches_for(m) for m in received] == [False, True, True]   # no GCS from an unsigned HB
        c = link.counters
        assert (c.unsigned_in, c.badsig_in, c.replayed_in, c.bad_in) == (1, 1, 1, 0)

        # out: the link's own frames and frames built unsigned elsewhere, all signed and verifiable
        link.send(mavlink2.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0, 0, 0))
        built = Framer(1, 1, link.framer.seq).frame(mavlink2.MAVLink_attitude_message(6, 0.1, 0.2, 0.3, 0, 0, 0))
        if link.send_built(built, 1):
            link.flush()
        verifier = mavlink2.MAVLink(None, 255, 190)
        verifier.signing.secret_key = KEY
        verified = []
        for _ in range(2):
            data, _ = peer.recvfrom(65535)
            verified += verifier.parse_buffer(data) or []
        assert [(m.time_boot_ms, m.get_signed(), m.get_link_id()) for m in verified] == [(5, True, 1), (6, True, 1)]
    finally:
        link.close()
        tlog.close()
        peer.close()
    log = mavutil.mavlink_connection(str(tmp_path / "link.tlog"), dialect="common")
    kinds = []
    for _ in range(100):
        m = log.recv_match()
        if m is None:
            break
        kinds.append(m.get_type())
    assert kinds == ["HEARTBEAT", "HEARTBEAT", "ATTITUDE", "ATTITUDE"]         # no SETUP_SIGNING, no rejects
    assert OTHER_KEY not in (tmp_path / "link.tlog").read_bytes()


# ---- real vehicles over loopback UDP --------------------------------------------

WALL_LIMIT_S = 30.0
ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED


def write_key(path: Path, key: bytes) -> Path:
    path.write_text(key.hex() + "\n")
    path.chmod(0o600)
    return path


class UdpClient:
    """A pymavlink connection to one of the vehicle's bound ports (MAVLink 2),
    signing with ``key`` through pymavlink's own ``setup_signing``."""

    def __init__(self, port: int, key: bytes | None = None, *, link_id: int = 0, sysid: int = 255,
                 target: int = 1) -> None:
        self.target = target
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid,
                                               source_component=190, dialect="common")
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True, link_id=link_id)
        self.texts: list[str] = []

    def close(self) -> None:
        self.conn.close()

    def frame(self, msg) -> bytes:
        """``msg`` as this client's next frame (signed if it signs), not sent."""
        mav = self.conn.mav
        frame = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        return frame

    def send(self, msg) -> bytes:
        frame = self.frame(msg)
        self.conn.write(frame)
        return frame

    def heartbeat(self) -> bytes:
        return self.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                                            0, 0, 0, 3))

    def arm(self, arm: bool = True) -> bytes:
        return self.send(mavlink2.MAVLink_command_long_message(self.target, 1, 400, 0, 1.0 if arm else 0.0,
                                                               0, 0, 0, 0, 0, 0))

    def wait(self, kinds: list[str], until, limit_s: float = 10.0, max_messages: int = 20_000):
        """Messages of ``kinds`` until ``until(msg)`` is true (returned) or the limits run out (None)."""
        end = time.monotonic() + limit_s
        for _ in range(max_messages):
            left = end - time.monotonic()
            if left <= 0:
                return None
            m = self.conn.recv_match(type=kinds + ["STATUSTEXT"], blocking=True, timeout=min(left, 1.0))
            if m is None:
                continue
            if m.get_type() == "STATUSTEXT":
                self.texts.append(m.text)
                if "STATUSTEXT" not in kinds:
                    continue
            if until(m):
                return m
        return None

    def heartbeat_from_vehicle(self, limit_s: float = 10.0):
        return self.wait(["HEARTBEAT"], lambda m: m.get_srcSystem() != 255 and m.type == mavlink2.MAV_TYPE_QUADROTOR,
                         limit_s)

    def armed(self, sysid: int) -> bool:
        hb = self.wait(["HEARTBEAT"], lambda m: m.get_srcSystem() == sysid, 10.0)
        assert hb is not None, "no HEARTBEAT from the vehicle"
        return bool(hb.base_mode & ARMED)

    def ack(self, command: int = 400, limit_s: float = 5.0):
        return self.wait(["COMMAND_ACK"], lambda m: m.command == command, limit_s)

    def sim_ms(self, limit_s: float = 10.0) -> int:
        m = self.wait(["ATTITUDE"], lambda m: True, limit_s)
        assert m is not None
        return m.time_boot_ms

    def wait_sim(self, until_ms: int) -> None:
        """Until the vehicle's own clock passes ``until_ms`` (simulated time, no sleep)."""
        m = self.wait(["ATTITUDE"], lambda m: m.time_boot_ms >= until_ms, WALL_LIMIT_S)
        assert m is not None, f"the vehicle's clock did not reach {until_ms} ms"


@pytest.fixture
def mavlink2_env(monkeypatch):
    monkeypatch.setenv("MAVLINK20", "1")      # pymavlink's mavutil picks its v2 dialect per connection


def ready_fields(v) -> dict[str, int]:
    """sysid and bound ports from the vehicle's ready line (instances from 40 on use the swarm layout)."""
    fields = dict(item.split("=") for item in v.banner[-1].split()[2:])
    return {name: int(value) for name, value in fields.items()}


def signature_timestamp(frame: bytes) -> int:
    low, high = struct.unpack("<IH", frame[-12:-6])
    return low | high << 32


def test_signed_arm_accepted_unsigned_wrong_key_and_replayed_rejected(mavquad_vehicle, mavlink2_env, tmp_path):
    key_file = write_key(tmp_path / "vehicle.key", KEY)
    v = mavquad_vehicle(640, speed=10, extra=["--signing-key", str(key_file)])
    where = ready_fields(v)
    sysid, api = where["sysid"], where["api"]
    assert any("signing on" in line for line in v.banner) and not any(KEY.hex() in line for line in v.lines)
    good = UdpClient(api, KEY, link_id=1, target=sysid)
    plain = UdpClient(api, target=sysid)
    wrong = UdpClient(api, OTHER_KEY, link_id=2, sysid=254, target=sysid)
    try:
        good.heartbeat()
        hb = good.heartbeat_from_vehicle()
        assert hb is not None and hb.get_signed(), "the vehicle signs what it sends; the client verified it"
        assert good.conn.mav.signing.goodsig_count > 0 and good.conn.mav.signing.badsig_count == 0

        plain.heartbeat()                         # allowed unsigned (PX4's list): no effect, no harm
        plain.arm()
        wrong.arm()
        start = good.sim_ms()
        good.wait_sim(start + 2000)               # 2 s of simulated time for the refused commands to act
        assert good.ack(limit_s=0.5) is None and not good.armed(sysid)

        armed_frame = good.arm()
        ack = good.ack()
        assert ack is not None and ack.result == mavlink2.MAV_RESULT_ACCEPTED and ack.get_msgbuf()[2] & 1
        assert good.wait(["HEARTBEAT"], lambda m: m.get_srcSystem() == sysid and m.base_mode & ARMED, 10)
        good.arm(False)
        assert good.ack().result == mavlink2.MAV_RESULT_ACCEPTED
        assert good.wait(["HEARTBEAT"], lambda m: m.get_srcSystem() == sysid and not m.base_mode & ARMED, 10)

        good.conn.write(armed_frame)              # the captured signed ARM, replayed
        plain.conn.write(armed_frame)             # ... and from another address (one stream table per vehicle)
        start = good.sim_ms()
        good.wait_sim(start + 2000)
        assert good.ack(limit_s=0.5) is None and not good.armed(sysid)

        status = good.wait(["SYS_STATUS"], lambda m: m.errors_comm >= 4, 10)
        assert status is not None, "unsigned, wrong-key and replayed frames count as comm errors"
    finally:
        for c in (good, plain, wrong):
            c.close()
    code, tail = v.stop()
    assert code == 0
    summary = [line for line in tail.splitlines() if "sig_rejected=" in line]
    assert summary and int(summary[-1].split("sig_rejected=")[1].split()[0]) == 4   # unsigned, wrong, 2 replays
    assert KEY.hex() not in tail


def test_setup_signing_round_trip_and_restart_keeps_key_and_timestamp(mavquad_vehicle, mavlink2_env, tmp_path):
    key_file = tmp_path / "keys" / "vehicle.key"                    # does not exist yet: signing off
    tlog = tmp_path / "flight.tlog"
    v = mavquad_vehicle(641, speed=10, extra=["--signing-key", str(key_file), "--log", str(tlog)])
    where = ready_fields(v)
    sysid, api = where["sysid"], where["api"]
    plain = UdpClient(api, target=sysid)
    try:
        plain.heartbeat()
        assert plain.heartbeat_from_vehicle() is not None
        plain.send(mavlink2.MAVLink_setup_signing_message(sysid, 1, list(KEY), timestamp_from_unix(time.time())))
        assert plain.wait(["STATUSTEXT"], lambda m: "key accepted" in m.text, 10), plain.texts
        assert stat.S_IMODE(os.stat(key_file).st_mode) == 0o600
        assert key_file.read_text().strip() == KEY.hex()
        assert plain.texts and all(KEY.hex() not in t for t in plain.texts)
        # from now on only signed traffic: an unsigned arm or a new unsigned key is refused
        plain.arm()
        plain.send(mavlink2.MAVLink_setup_signing_message(sysid, 1, list(OTHER_KEY), 0))
        good = UdpClient(api, KEY, link_id=1, target=sysid)
        try:
            good.heartbeat()
            start = good.sim_ms()
            good.wait_sim(start + 1500)
            assert not good.armed(sysid) and key_file.read_text().strip() == KEY.hex()
            good.arm()
            assert good.ack().result == mavlink2.MAV_RESULT_ACCEPTED
            good.send(mavlink2.MAVLink_setup_signing_message(sysid, 1, list(OTHER_KEY), 0))
            assert good.wait(["STATUSTEXT"], lambda m: "refused while armed" in m.text, 10), good.texts
            good.arm(False)
            assert good.ack().result == mavlink2.MAV_RESULT_ACCEPTED
            last = good.heartbeat_from_vehicle()
            last_ts = signature_timestamp(last.get_msgbuf())
        finally:
            good.close()
    finally:
        plain.close()
    code, tail = v.stop()
    assert code == 0 and KEY.hex() not in tail
    stored = int(key_file.with_name("vehicle.key.timestamp").read_text())
    assert stored >= last_ts, "a clean exit writes the last timestamp beside the key"

    # the key and nothing of it in the tlog; no SETUP_SIGNING frame there at all
    data = tlog.read_bytes()
    assert KEY not in data and KEY.hex().encode() not in data
    log = mavutil.mavlink_connection(str(tlog), dialect="common")
    kinds = set()
    for _ in range(200_000):
        m = log.recv_match()
        if m is None:
            break
        kinds.add(m.get_type())
    assert "COMMAND_LONG" in kinds and "SETUP_SIGNING" not in kinds

    # restart: the same key, and a timestamp that never goes back: stored + 1 wins over a clock that is
    # behind it (50 s here: within the 60 s a client's new stream may lag, so clients still get in)
    ahead = stored + 50 * 100_000
    key_file.with_name("vehicle.key.timestamp").write_text(f"{ahead}\n")
    v2 = mavquad_vehicle(641, speed=10, extra=["--signing-key", str(key_file)])
    good = UdpClient(api, KEY, link_id=3, target=sysid)
    try:
        good.heartbeat()
        first = good.heartbeat_from_vehicle()
        assert first is not None and first.get_msgbuf()[2] & 1
        assert signature_timestamp(first.get_msgbuf()) > ahead
        good.arm()
        assert good.ack().result == mavlink2.MAV_RESULT_ACCEPTED
        good.arm(False)
        assert good.ack().result == mavlink2.MAV_RESULT_ACCEPTED
    finally:
        good.close()
    assert v2.stop()[0] == 0


def test_mavproxy_signing_module_flies_a_signed_vehicle(mavquad_vehicle, tmp_path):
    """MAVProxy 1.8.75's ``signing setup PASSPHRASE``: its key is SHA-256 of the
    passphrase, so the vehicle's key file holds that digest. MAVProxy sends its
    SETUP_SIGNING unsigned (the vehicle has a key: refused, the file stays), then
    signs everything: arm, takeoff, land."""
    from test_mavproxy import MAVPROXY, MavproxySession

    if MAVPROXY is None:
        pytest.skip("MAVProxy is not installed")
    passphrase = "correct-horse-battery"
    digest = hashlib.sha256(passphrase.encode("ascii")).digest()
    key_file = write_key(tmp_path / "vehicle.key", digest)
    v = mavquad_vehicle(642, speed=5, extra=["--signing-key", str(key_file)])
    where = ready_fields(v)
    state = tmp_path / "mavproxy"
    state.mkdir()
    mp = MavproxySession(where["gcs"], where["sysid"], state)
    try:
        mp.expect(f"Detected vehicle {where['sysid']}:1", 15)
        mp.send("module load signing")
        mp.expect("Loaded module signing", 10)
        mp.send(f"signing setup {passphrase}")
        mp.expect("Setup signing key", 10)
        mp.send("arm throttle")
        mp.expect("COMPONENT_ARM_DISARM: ACCEPTED", 10)
        mp.expect("ARMED", 10)
        mp.send("long MAV_CMD_NAV_TAKEOFF 0 0 0 nan nan nan nan")
        mp.expect("NAV_TAKEOFF: ACCEPTED", 10)
        mp.expect("Mode TAKEOFF", 10)
        mp.expect("Mode HOLD", 30)            # climbed to MIS_TAKEOFF_ALT: the vehicle says so in STATUSTEXT
        mp.send("long MAV_CMD_NAV_LAND nan nan nan nan nan nan nan")
        mp.expect("NAV_LAND: ACCEPTED", 10)
        mp.expect("DISARMED", 30)
    finally:
        mp.close()
    assert key_file.read_text().strip() == digest.hex(), "the unsigned SETUP_SIGNING did not replace the key"
    code, tail = v.stop()
    assert code == 0
    assert int(tail.split("sig_rejected=")[1].split()[0]) >= 1     # at least MAVProxy's unsigned SETUP_SIGNING
    assert digest.hex() not in tail


def test_a_swarm_with_one_key_signs_every_vehicle(mavquad_swarm, mavlink2_env, tmp_path):
    key_file = write_key(tmp_path / "swarm.key", KEY)
    swarm = mavquad_swarm(2, instance_base=645, workers=1, speed=5, extra=["--signing-key", str(key_file)])
    first, second = swarm.vehicles
    assert first["signing"] and second["signing"]
    assert KEY.hex() not in swarm.manifest_path.read_text() and KEY.hex() not in "\n".join(swarm.lines)
    signed = UdpClient(second["api_port"], KEY, link_id=1, target=second["sysid"])
    plain = UdpClient(first["api_port"], target=first["sysid"])
    signed_first = UdpClient(first["api_port"], KEY, link_id=2, target=first["sysid"])
    try:
        signed.heartbeat()
        hb = signed.heartbeat_from_vehicle()
        assert hb is not None and hb.get_signed()
        signed.arm()
        assert signed.ack().result == mavlink2.MAV_RESULT_ACCEPTED
        plain.arm()                               # unsigned: refused, the first vehicle stays disarmed
        signed_first.heartbeat()
        start = signed_first.sim_ms()
        signed_first.wait_sim(start + 1500)
        assert not signed_first.armed(first["sysid"])
        # the swarm's key is its key file's: SETUP_SIGNING cannot replace it on one vehicle
        signed_first.send(mavlink2.MAVLink_setup_signing_message(first["sysid"], 1, list(OTHER_KEY), 0))
        assert signed_first.wait(["STATUSTEXT"], lambda m: "swarm" in m.text, 10), signed_first.texts
        signed.arm(False)
        assert signed.ack().result == mavlink2.MAV_RESULT_ACCEPTED
    finally:
        for c in (signed, plain, signed_first):
            c.close()
    assert key_file.read_text().strip() == KEY.hex()
    swarm.stop(timeout_s=30.0)
    assert int(key_file.with_name("swarm.key.timestamp").read_text()) > 0
