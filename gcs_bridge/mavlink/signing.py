"""MAVLink 2 message signing, as PX4 main does it (``mavlink_sign_control``,
``MavlinkSigningStorage`` and docs/en/mavlink/message_signing.md).

What it means for the vehicle:

* **A key turns signing on.** With a key, every frame the vehicle sends is
  signed (one link id per link) and every frame it receives must be signed with
  the same key, except PX4's unsigned allow-list (:data:`UNSIGNED_ALLOWED`:
  HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE, COLLISION). Without a key nothing is
  signed and everything is accepted. An all-zero key is no key (PX4's
  ``is_enabled``).
* **Rejected frames** -- unsigned, signed with another key, or replayed -- are
  dropped before any decode and before the tlog sees them, and counted per
  reason: unsigned ones in the intake's sort (the link's frame filter,
  :mod:`gcs_bridge.mavlink.intake`), signatures and replays just before the
  decode (``UdpLink`` in :mod:`gcs_bridge.mavlink.link`, both through
  :meth:`Signing.check`). A frame is replayed when
  its timestamp is not strictly newer than the last accepted one of its
  (link id, sysid, compid) stream, or when it opens a new stream more than
  60 s (:data:`NEW_STREAM_WINDOW`) behind the vehicle's timestamp.
* **The timestamp** (10 us units since 2015-01-01) of a signed frame is
  max(wall clock, last + 1, the newest accepted): monotonic, never simulated
  time. It is kept beside the key (``<key file>.timestamp``,
  :mod:`gcs_bridge.mavlink.signing_store`), written at start, on SETUP_SIGNING
  and at a clean exit, and read back as a floor.
* **SETUP_SIGNING** (:mod:`gcs_bridge.mavlink.setup_signing`) is accepted on any link,
  only for this vehicle (or broadcast), never while armed; once a key exists it
  must itself be signed with it (the link's frame filter enforces that: it is
  not on the allow-list). An all-zero key and timestamp turn signing off. The key file is
  replaced atomically with mode 0600.
* **The key stays secret**: nothing here logs, prints or reports it;
  SETUP_SIGNING frames are not written to the tlog (the link asks
  :func:`carries_key`).

Verification is pymavlink's (``MAVLink.check_signature``: the same stream key,
60 s rule and SHA-256 signature), wrapped where it differs from the spec:
pymavlink records a stream's timestamp *before* comparing the signature, so a
frame with a wrong key and a far-future timestamp would lock the real sender's
stream out; :meth:`Signing.check` puts the old value back when the signature
fails. One verifier serves every link and peer of a vehicle, so a frame
replayed to another port or from another address is still a replay.

Outgoing frames are framed by :mod:`gcs_bridge.mavlink.framing` (and the
swarm's batch encoder) without pymavlink objects; :meth:`Signing.signature`
gives the 13 bytes a signed frame ends with (link id, 48-bit timestamp, the
first 6 bytes of SHA-256(key + frame + link id + timestamp)), and
:meth:`Signing.sign_frames` signs frames built unsigned elsewhere (sets the
incompat flag, so their CRC is computed again). Tests pin the bytes to
pymavlink's signed ``pack``.
"""

from __future__ import annotations

import enum
import hashlib
import math
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from fastcrc.crc16 import mcrf4xx
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink import component_messages
from gcs_bridge.mavlink.routing import MAGIC_V1, MAGIC_V2, SIGNATURE_LEN
from gcs_bridge.mavlink.signing_store import KEY_LEN, KeyStore

MAVLINK_EPOCH_UNIX_S = 1420070400          # 2015-01-01T00:00:00Z
TICKS_PER_S = 100_000                      # the signing timestamp counts 10 us
NEW_STREAM_WINDOW = 60 * TICKS_PER_S       # a new stream may start at most 60 s behind us
INCOMPAT_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED

# PX4 main's allow-list (message_signing.md, "Unsigned Message Allowlist"):
# accepted unsigned whatever the signing state.
UNSIGNED_ALLOWED = frozenset({
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink2.MAVLINK_MSG_ID_RADIO_STATUS,
    mavlink2.MAVLINK_MSG_ID_ADSB_VEHICLE,
    mavlink2.MAVLINK_MSG_ID_COLLISION,
})

_LINK_AND_TIME = struct.Struct("<BQ")      # link id + timestamp; the timestamp's low 6 bytes go on the wire
_CRC = struct.Struct("<H")


def timestamp_from_unix(unix_s: float) -> int:
    """Signing timestamp (10 us since 2015-01-01) of a Unix time; 0 before 2015."""
    if not math.isfinite(unix_s) or unix_s <= MAVLINK_EPOCH_UNIX_S:
        return 0
    return int((unix_s - MAVLINK_EPOCH_UNIX_S) * TICKS_PER_S)


class Verdict(enum.Enum):
    """What :meth:`Signing.check` decided about one incoming frame."""

    SIGNED = "signed"                # signature good, timestamp new
    ALLOWED_UNSIGNED = "allowed"     # unsigned, but on the allow-list
    UNSIGNED = "unsigned"            # unsigned (or MAVLink 1) and not allowed
    BAD_SIGNATURE = "bad_signature"  # signed with another key, or altered
    REPLAYED = "replayed"            # timestamp not newer than its stream's, or a new stream too old


class SetupResult(enum.Enum):
    KEY_ACCEPTED = "key accepted"
    SIGNING_DISABLED = "signing disabled"
    REFUSED_ARMED = "refused while armed"
    REFUSED_READ_ONLY = "refused: the key is the swarm's key file"
    STORAGE_ERROR = "key not stored"


@dataclass(slots=True)
class SigningCounters:
    signed_in: int = 0
    allowed_unsigned_in: int = 0
    setups: int = 0


class Signing:
    """One vehicle's signing state: key, timestamp, the streams it has seen.

    Shared by every link of the vehicle (one link id each). Holds no socket;
    the wall clock is given (``wall_clock``, Unix seconds) and only read to
    date outgoing frames. ``store`` None: a key set by SETUP_SIGNING lives in
    memory only.
    """

    def __init__(self, key: bytes | None = None, timestamp: int = 0, *, store: KeyStore | None = None,
                 wall_clock: Callable[[], float] | None = None) -> None:
        if key is not None and len(key) != KEY_LEN:
            raise ValueError(f"a signing key is {KEY_LEN} bytes, got {len(key)}")
        self.store = store
        self._wall_clock = wall_clock or time.time
        self.counters = SigningCounters()
        self._verifier = mavlink2.MAVLink(None, 0, 0)   # pymavlink's check_signature and its stream table
        self.key: bytes | None = None
        self._set_key(key, max(timestamp, timestamp_from_unix(self._wall_clock())))

    @classmethod
    def from_store(cls, store: KeyStore, *, wall_clock: Callable[[], float] | None = None) -> Signing:
        """The state kept in ``store``; its timestamp starts at max(wall clock,
        stored + 1) and is written back at once (a crash right after start
        still moves the floor)."""
        key, stored = store.load()
        signing = cls(key, stored + 1 if stored else 0, store=store, wall_clock=wall_clock)
        if key is not None:
            signing.checkpoint()
        return signing

    @property
    def active(self) -> bool:
        return self.key is not None

    @property
    def timestamp(self) -> int:
        """The last timestamp used or accepted (the next one is larger)."""
        return self._verifier.signing.timestamp

    def _set_key(self, key: bytes | None, timestamp: int) -> None:
        """A new key starts with no streams; the same key keeps them (its replays stay replays)."""
        s = self._verifier.signing
        key = key if key and any(key) else None
        if key != self.key:
            s.stream_timestamps = {}
        self.key = key
        s.secret_key = key
        s.timestamp = timestamp

    # ---- incoming -------------------------------------------------------------

    def check(self, frame: bytes | bytearray, start: int = 0, end: int | None = None) -> Verdict:
        """The verdict on one whole frame ``frame[start:end]`` (signing active)."""
        end = len(frame) if end is None else end
        magic = frame[start]
        if magic == MAGIC_V1 or not frame[start + 2] & INCOMPAT_SIGNED:
            msgid = frame[start + 5] if magic == MAGIC_V1 else (
                frame[start + 7] | frame[start + 8] << 8 | frame[start + 9] << 16)
            if msgid in UNSIGNED_ALLOWED:
                self.counters.allowed_unsigned_in += 1
                return Verdict.ALLOWED_UNSIGNED
            return Verdict.UNSIGNED
        msgbuf = bytearray(frame[start:end])
        sysid, compid = msgbuf[5], msgbuf[6]
        streams = self._verifier.signing.stream_timestamps
        stream = (msgbuf[-SIGNATURE_LEN], sysid, compid)
        before = streams.get(stream)
        if self._verifier.check_signature(msgbuf, sysid, compid):
            self.counters.signed_in += 1
            return Verdict.SIGNED
        if streams.get(stream) == before:
            return Verdict.REPLAYED          # rejected on its timestamp, before the hash
        # pymavlink took the timestamp before the hash failed: undo, so a forged
        # frame cannot move a real stream forward
        if before is None:
            del streams[stream]
        else:
            streams[stream] = before
        return Verdict.BAD_SIGNATURE

    def vouches_for(self, msg: mavlink2.MAVLink_message) -> bool:
        """Whether a received message may be trusted as coming from a key holder:
        always with signing off; with it on, only a verified signed message (an
        allow-listed unsigned HEARTBEAT is delivered, but is no ground station)."""
        return self.key is None or msg.get_signed()

    # ---- outgoing -------------------------------------------------------------

    def next_timestamp(self) -> int:
        s = self._verifier.signing
        s.timestamp = max(s.timestamp + 1, timestamp_from_unix(self._wall_clock()))
        return s.timestamp

    def signature(self, frame: bytes, link_id: int) -> bytes:
        """The 13 bytes that follow ``frame`` (a whole MAVLink 2 frame with the
        signed flag set, CRC included) on link ``link_id``; takes a timestamp."""
        block = _LINK_AND_TIME.pack(link_id, self.next_timestamp())[:7]
        return block + hashlib.sha256(self.key + frame + block).digest()[:6]   # type: ignore[operator]

    def sign_frames(self, frames: bytes, link_id: int) -> bytes:
        """Unsigned MAVLink 2 frames, back to back, signed: each gets the signed
        flag, a new CRC (the flag is in the header) and its signature."""
        out = bytearray()
        pos, n = 0, len(frames)
        crc_extra_of = _crc_extra
        while pos < n:
            end = pos + 12 + frames[pos + 1]
            body = bytearray(frames[pos:end - 2])
            body[2] |= INCOMPAT_SIGNED
            msgid = body[7] | body[8] << 8 | body[9] << 16
            frame = bytes(body) + _CRC.pack(mcrf4xx(bytes(body[1:]) + crc_extra_of(msgid)))
            out += frame
            out += self.signature(frame, link_id)
            pos = end
        return bytes(out)

    # ---- the key ----------------------------------------------------------------

    def setup(self, key: bytes, initial_timestamp: int) -> SetupResult:
        """Apply SETUP_SIGNING's key and timestamp (armed state is the caller's
        to check): an all-zero key and timestamp turn signing off; otherwise
        the timestamp is max(requested, wall clock, ours if the key is the same).
        Stored first: a key that cannot be stored is not applied (PX4)."""
        if self.store is not None and self.store.read_only:
            return SetupResult.REFUSED_READ_ONLY
        key = bytes(key)
        if not any(key) and initial_timestamp == 0:
            new_key, timestamp = None, 0
        else:
            new_key = key
            timestamp = max(initial_timestamp, timestamp_from_unix(self._wall_clock()))
            if self.key == key:
                timestamp = max(timestamp, self.timestamp)
        if self.store is not None:
            try:
                self.store.replace(new_key, timestamp)
            except OSError:
                return SetupResult.STORAGE_ERROR
        self._set_key(new_key, timestamp)
        self.counters.setups += 1
        return SetupResult.KEY_ACCEPTED if new_key is not None else SetupResult.SIGNING_DISABLED

    def checkpoint(self) -> None:
        """Write the timestamp beside the key (at start and at a clean exit)."""
        if self.store is not None and self.key is not None:
            try:
                self.store.save_timestamp(self.timestamp)
            except OSError:
                pass    # the wall clock still keeps the timestamp moving on the next start


def checkpoint_all(signings: Iterable[Signing]) -> None:
    """Checkpoint many vehicles at once: per key store, one write of the
    highest timestamp (a swarm's vehicles share the swarm's store)."""
    latest: dict[KeyStore, int] = {}
    for signing in signings:
        if signing.store is not None and signing.key is not None:
            latest[signing.store] = max(latest.get(signing.store, 0), signing.timestamp)
    for store, timestamp in latest.items():
        try:
            store.save_timestamp(timestamp)
        except OSError:
            pass


def swarm_signings(key_file: str | None, count: int) -> list[Signing]:
    """The signing states of ``count`` vehicles of a swarm: each its own (its
    streams, its timestamp), all with the swarm's key from ``key_file``, which
    SETUP_SIGNING cannot replace (one key per swarm; None: no signing)."""
    if key_file is None:
        return [Signing() for _ in range(count)]
    store = KeyStore(Path(key_file), read_only=True)
    key, stored = store.load()
    return [Signing(key, stored + 1 if stored else 0, store=store) for _ in range(count)]


def _crc_extra(msgid: int) -> bytes:
    """The CRC extra of a message we send: pymavlink's common, or our generated dialect (events, metadata)."""
    cls = mavlink2.mavlink_map.get(msgid) or component_messages.mavlink_map.get(msgid)
    return bytes([cls.crc_extra]) if cls is not None else b"\x00"


def mark_signed(msg: mavlink2.MAVLink_message) -> None:
    """Record on a decoded message whether its frame carried a signature that the
    screen verified (pymavlink's own ``get_signed()`` / ``get_link_id()``).
    Only call it for messages that passed the screen while signing was on."""
    buf = msg.get_msgbuf()
    if buf and buf[0] == MAGIC_V2 and buf[2] & INCOMPAT_SIGNED:
        msg._signed = True
        msg._link_id = buf[-SIGNATURE_LEN]


def carries_key(msg: mavlink2.MAVLink_message) -> bool:
    """Whether a message holds a signing key (it must never reach the tlog)."""
    return msg.get_msgId() == mavlink2.MAVLINK_MSG_ID_SETUP_SIGNING
