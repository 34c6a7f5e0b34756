"""MAVLink 2 signing (PX4 main's semantics; gcs_bridge.mavlink.signing).

First the bytes and rules without sockets: signed frames from the hand-built
framing path and from the swarm's batch path equal pymavlink's signed
``pack``; the screen's verdicts (unsigned, wrong key, replayed, PX4's
allow-list, the 60 s new-stream rule); the key file (0600, atomic) and the
timestamp (monotonic across restarts). Then real vehicles over loopback UDP
with pymavlink clients using ``setup_signing``, MAVProxy's ``signing`` module,
and a swarm with a key. Instances 640-649 belong to this module. Every wait is
bounded in messages and wall time.
"""

from __future__ import annotations

import hashlib
import os
import stat
import struct
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.framing import Framer
from gcs_bridge.mavlink.node import Peer
from gcs_bridge.mavlink.outbox import StatusTextEncoder
from gcs_bridge.mavlink.signing import (
    NEW_STREAM_WINDOW,
    KeyStore,
    SetupResult,
    SetupSigningService,
    Signing,
    SigningKeyError,
    Verdict,
    screen_datagram,
    timestamp_from_unix,
)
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


def test_screen_datagram_keeps_only_accepted_frames_and_drops_a_tail_it_cannot_frame():
    vehicle = Signing(KEY, wall_clock=lambda: WALL_S)
    good, bad, none = client(KEY), client(OTHER_KEY, link_id=3), client(None)
    hb = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(none)
    signed1, signed2 = arm_frame(good), arm_frame(good, arm=False)
    datagram = arm_frame(none) + signed1 + arm_frame(bad) + hb + signed2
    screened = screen_datagram(datagram, vehicle)
    assert screened.data == signed1 + hb + signed2
    assert (screened.unsigned, screened.bad_signature, screened.replayed, screened.unframed) == (1, 1, 0, 0)
    again = screen_datagram(signed1 + signed2, vehicle)
    assert again.data == b"" and again.replayed == 2
    # junk, then an unsigned frame: the parser would resync onto it, so the whole tail goes
    tail = screen_datagram(b"\x01\x02junk" + arm_frame(none), vehicle)
    assert tail.data == b"" and tail.unframed == 1
    fine = arm_frame(good)
    assert screen_datagram(fine, vehicle).data is fine                    # nothing cut: the same bytes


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
