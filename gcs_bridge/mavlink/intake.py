"""Input that cannot starve the loop: a cheap sort of every datagram, per-peer
queues, and a bounded, fair share of the costly work (sans-I/O).

A flood is cheap to send and, before this module, costly to receive: every
datagram went through pymavlink's parser (a message object, a CRC object,
signing checks) and the service behind it, so 50 000 junk datagrams a second
took more than a core and simulated time fell behind. Input is now handled in
two stages, and only the second one is bounded:

1. **Sort** (:meth:`Intake.sort`, every datagram that arrives). Walk the frames
   of the datagram by their header bytes, without building anything: bytes that
   start no frame (bad magic), a frame cut short or longer than its message
   (bad length), a message this dialect does not know, a frame for another
   system (its target byte; :mod:`gcs_bridge.mavlink.routing` has the table),
   and a CRC that does not match with the message's CRC_EXTRA (fastcrc, as
   :mod:`gcs_bridge.mavlink.framing` uses it) are each counted under their own
   :class:`DropReason` and dropped. Then the link's :data:`FrameFilter`, if
   any, sees each well-formed frame, whole and with its signature: the one
   place to drop frames before any decode or tlog write, e.g. unsigned ones
   while signing is on (set ``Intake.frame_filter``, or pass ``frame_filter``
   to the link; return ``DropReason.REJECTED`` to drop and count a frame).
   About two microseconds a datagram:
   reading everything keeps the kernel's buffer empty, so the kernel never
   drops a good client's datagram because of someone else's junk.
2. **Queue** per peer (source address). Each peer's well-formed frames wait in
   its own queue of at most ``per_peer`` frames; beyond that a peer's newest
   frames are shed (counted). At most ``max_peers`` peers have frames waiting.
3. **Serve** (:meth:`Intake.serve`): the costly work (decode, tlog, the
   services) takes frames round-robin over the peers, one frame per peer per
   turn, at most ``frames_per_period`` per control period of simulated time,
   and no peer more than ``per_peer_share`` of them (half), so there is room
   left for a peer whose frame arrives late in the period. A peer that sends a
   thousand frames in a period gets no more turns than one that sends one, so
   a well-behaved client's setpoint is served in the period it arrives however
   hard someone else floods the same port.

Nothing here reads a clock or owns a socket: the link gives datagrams and
simulated time, and takes frames to decode. Frames are never corrupted by
being queued: what :meth:`serve` hands out are the exact bytes that passed the
sort (with their signature, for the signing check's use downstream).

SYS_STATUS carries the counts (``telemetry.CommStats``): corrupted frames in
``errors_comm``, every drop as a share of what arrived in ``drop_rate_comm``,
and per reason in ``errors_count1..4`` (PX4 leaves those four at zero; MAVLink
calls them autopilot-specific).
"""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

from fastcrc.crc16 import mcrf4xx
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.routing import (
    CRC_LEN,
    HEADER_V1,
    HEADER_V2,
    INCOMPAT_SIGNED,
    MAGIC_V1,
    MAGIC_V2,
    SIGNATURE_LEN,
    TARGET_SYSTEM_OFFSET,
)

Address = tuple[str, int]

# The default control period (vehicle.sim: 250 Hz): the costly stage's budget renews this often.
PERIOD_S = 1.0 / 250.0
FRAMES_PER_PERIOD = 32     # decoded and handled per link and control period: 8 000 frames/s at 1x, 4 000 a peer
PER_PEER_FRAMES = 64       # frames one peer may have waiting
MAX_WAITING_PEERS = 64     # peers with frames waiting, per link
MAX_BAD_PER_DATAGRAM = 4   # resyncs inside one datagram; the rest of it is one more bad piece


class DropReason(IntEnum):
    """Why a frame (or a piece of a datagram) was not handled."""

    BAD_MAGIC = 0          # bytes that start no frame
    BAD_LENGTH = 1         # a frame cut short by the datagram's end, or longer than its message
    BAD_CRC = 2            # checksum (with the message's CRC_EXTRA) does not match
    UNKNOWN_MESSAGE = 3    # a message id this dialect does not define (its CRC cannot be checked)
    FOREIGN = 4            # addressed to another system: routing, not an error
    REJECTED = 5           # refused by the link's frame filter (e.g. unsigned while signing is on)
    SHED = 6               # the peer's queue was full, or too many peers had frames waiting
    KERNEL = 7             # lost in the socket's receive buffer before we read it (SO_RXQ_OVFL)
    UNDECODABLE = 8        # passed the sort but pymavlink's decode refused it


CORRUPTED = (DropReason.BAD_MAGIC, DropReason.BAD_LENGTH, DropReason.BAD_CRC, DropReason.UNDECODABLE)


class DropCounts:
    """One count per :class:`DropReason`; ``counts[reason]`` reads and adds."""

    __slots__ = ("counts",)

    def __init__(self) -> None:
        self.counts = [0] * len(DropReason)

    def __getitem__(self, reason: DropReason) -> int:
        return self.counts[reason]

    @property
    def corrupted(self) -> int:
        c = self.counts
        return sum(c[r] for r in CORRUPTED)

    @property
    def dropped(self) -> int:
        """Everything not handled, except frames for another system (not ours to handle)."""
        return sum(self.counts) - self.counts[DropReason.FOREIGN]


class DropTotals:
    """The sum of several links' DropCounts (one vehicle's), read like one."""

    __slots__ = ("parts",)

    def __init__(self, parts: list[DropCounts]) -> None:
        self.parts = list(parts)

    def __getitem__(self, reason: DropReason) -> int:
        return sum(p.counts[reason] for p in self.parts)

    @property
    def corrupted(self) -> int:
        return sum(p.corrupted for p in self.parts)

    @property
    def dropped(self) -> int:
        return sum(p.dropped for p in self.parts)


# A link's check of each well-formed frame before it is queued: None to keep the
# frame, or the reason to drop it. The frame is the whole frame, signature included.
FrameFilter = Callable[[bytes, Address], "DropReason | None"]


@dataclass(frozen=True, slots=True)
class WireRule:
    """What the sort checks of one message id."""

    max_length: int        # the whole payload, extensions included
    crc_extra: bytes       # one byte
    target_offset: int     # payload offset of the target system; -1 without one


def wire_rules(dialect=mavlink2) -> dict[int, WireRule]:
    """msgid -> WireRule, from the generated dialect's classes."""
    return {msgid: WireRule(cls.unpacker.size, bytes([cls.crc_extra]), TARGET_SYSTEM_OFFSET.get(msgid, -1))
            for msgid, cls in dialect.mavlink_map.items()}


WIRE_RULES = wire_rules()


def sort_frames(data, n: int, sysid: int, drops: list[int]) -> list[tuple[int, int]]:
    """(start, end) of each well-formed frame for ``sysid`` (or broadcast) in
    ``data[:n]``; every other piece is counted in ``drops`` (indexed by
    DropReason). Never raises for any bytes. ``data``: bytes or a bytearray
    (a link's receive buffer, of which only the first ``n`` bytes count)."""
    return _sort(data, n, sysid, drops)[0]


def _sort(data, n: int, sysid: int, drops: list[int]) -> tuple[list[tuple[int, int]], int]:
    """sort_frames, and how many of the pieces it counted were lost (all but foreign)."""
    out: list[tuple[int, int]] = []
    rules = WIRE_RULES
    pos = 0
    bad = 0
    lost = 0
    resyncing = False            # skipping the rest of a bad frame: its bytes are not counted again
    while pos < n:
        magic = data[pos]
        if magic != MAGIC_V2 and magic != MAGIC_V1:
            if not resyncing:
                drops[DropReason.BAD_MAGIC] += 1
                lost += 1
                bad += 1
            nxt = _next_magic(data, pos + 1, n)
            if nxt < 0 or bad > MAX_BAD_PER_DATAGRAM:
                break
            pos = nxt
            resyncing = False
            continue
        resyncing = False
        if magic == MAGIC_V2:
            header = HEADER_V2
            if pos + header > n:
                drops[DropReason.BAD_LENGTH] += 1
                lost += 1
                break
            length = data[pos + 1]
            msgid = data[pos + 7] | data[pos + 8] << 8 | data[pos + 9] << 16
            end = pos + header + length + CRC_LEN
            if data[pos + 2] & INCOMPAT_SIGNED:
                end += SIGNATURE_LEN
        else:
            header = HEADER_V1
            if pos + header > n:
                drops[DropReason.BAD_LENGTH] += 1
                lost += 1
                break
            length = data[pos + 1]
            msgid = data[pos + 5]
            end = pos + header + length + CRC_LEN
        if end > n:                                  # cut short: the datagram's tail, never carried over
            drops[DropReason.BAD_LENGTH] += 1
            lost += 1
            break
        rule = rules.get(msgid)
        if rule is None:
            drops[DropReason.UNKNOWN_MESSAGE] += 1
            lost += 1
            pos = end
            continue
        if length > rule.max_length:
            drops[DropReason.BAD_LENGTH] += 1
            lost += 1
        else:
            ofs = rule.target_offset
            # MAVLink 2 truncates trailing zeros: a target past the payload is 0 (broadcast)
            target = data[pos + header + ofs] if 0 <= ofs < length else 0
            if target and target != sysid:
                drops[DropReason.FOREIGN] += 1
                pos = end
                continue
            crc_at = pos + header + length
            crc = mcrf4xx(rule.crc_extra, mcrf4xx(data[pos + 1:crc_at]))
            if crc == data[crc_at] | data[crc_at + 1] << 8:
                out.append((pos, end))
                pos = end
                continue
            drops[DropReason.BAD_CRC] += 1
            lost += 1
        # a bad frame: its length byte cannot be trusted; look for the next magic after its start
        bad += 1
        if bad > MAX_BAD_PER_DATAGRAM:
            break
        pos += 1
        resyncing = True
    return out, lost


def _next_magic(data, start: int, n: int) -> int:
    """Index of the next MAVLink 1 or 2 magic byte in data[start:n], or -1."""
    a = data.find(b"\xfd", start, n)
    b = data.find(b"\xfe", start, n)
    if a < 0:
        return b
    if b < 0:
        return a
    return min(a, b)


@dataclass(slots=True)
class PeerStats:
    """What one source address sent, for the per-peer accounting."""

    datagrams: int = 0
    queued: int = 0        # well-formed frames it got queued
    dropped: int = 0       # pieces of its datagrams that were dropped (any reason but foreign)


class Intake:
    """One link's input: sorts datagrams, queues frames per peer, serves them
    fairly within a per-period budget. See the module docstring."""

    def __init__(self, sysid: int, *, drops: DropCounts | None = None, frames_per_period: int = FRAMES_PER_PERIOD,
                 per_peer: int = PER_PEER_FRAMES, max_peers: int = MAX_WAITING_PEERS, period_s: float = PERIOD_S,
                 frame_filter: FrameFilter | None = None, tracked_peers: int = 64,
                 per_peer_share: int | None = None) -> None:
        if frames_per_period < 1 or per_peer < 1 or max_peers < 1 or not period_s > 0.0:
            raise ValueError("intake budget, queue bound, peer bound and period must be positive")
        self.sysid = sysid
        self.drops = DropCounts() if drops is None else drops
        self.frames_per_period = frames_per_period
        self.per_peer = per_peer
        self.max_peers = max_peers
        self.period_s = period_s
        self.frame_filter = frame_filter
        self._queues: dict[Address, deque[bytes]] = {}
        self._turns: deque[Address] = deque()     # peers with frames waiting, in serving order
        self._period = -1
        self._left = frames_per_period
        self._used: dict[Address, int] = {}      # frames each peer was served in this period
        # no peer takes more than this of a period: the rest stays for peers whose
        # frames arrive later in the same period
        self.per_peer_share = max(1, frames_per_period // 2) if per_peer_share is None else per_peer_share
        self.peers: OrderedDict[Address, PeerStats] = OrderedDict()   # the most recently heard peers
        self._tracked = tracked_peers
        self.frames_served = 0

    # ---- stage 1 and 2: every datagram -------------------------------------

    def sort(self, data, n: int, addr: Address) -> int:
        """Sort one datagram (``data[:n]``) from ``addr``; queue its frames for us.
        Returns how many frames were queued."""
        spans, lost = _sort(data, n, self.sysid, self.drops.counts)
        stats = self.peers.get(addr)
        if stats is None:
            stats = self.peers[addr] = PeerStats()
            if len(self.peers) > self._tracked:
                self.peers.popitem(last=False)
        else:
            self.peers.move_to_end(addr)
        stats.datagrams += 1
        stats.dropped += lost
        if not spans:
            return 0
        queued = self._enqueue(data, spans, addr)
        stats.queued += queued
        stats.dropped += len(spans) - queued      # shed or refused by the filter
        return queued

    def _enqueue(self, data, spans: list[tuple[int, int]], addr: Address) -> int:
        q = self._queues.get(addr)
        counts = self.drops.counts
        keep = self.frame_filter
        queued = 0
        for start, end in spans:
            frame = bytes(data[start:end])
            if keep is not None:
                reason = keep(frame, addr)             # the one call site of the link's frame check
                if reason is not None:
                    counts[reason] += 1
                    continue
            if q is None:
                if len(self._queues) >= self.max_peers:
                    counts[DropReason.SHED] += 1
                    continue
                q = self._queues[addr] = deque()
                self._turns.append(addr)
            if len(q) >= self.per_peer:
                counts[DropReason.SHED] += 1
                continue
            q.append(frame)
            queued += 1
        return queued

    def note_kernel_drops(self, n: int) -> None:
        """Datagrams the kernel dropped on this link's socket (its buffer was full)."""
        if n > 0:
            self.drops.counts[DropReason.KERNEL] += n

    # ---- stage 3: the budgeted, fair share of the costly work ---------------

    @property
    def waiting(self) -> int:
        """Frames queued, all peers together."""
        return sum(len(q) for q in self._queues.values())

    def has_waiting(self) -> bool:
        return bool(self._turns)

    def allowance(self, now_s: float) -> int:
        """Frames that may still be served in the control period holding now_s."""
        period = int(now_s / self.period_s + 1e-9)
        if period != self._period:
            self._period, self._left = period, self.frames_per_period
            self._used.clear()
        return self._left

    def next_period_s(self, now_s: float) -> float:
        """Where the control period after the one holding now_s begins."""
        return (int(now_s / self.period_s + 1e-9) + 1) * self.period_s

    def serve(self, now_s: float, limit: int | None = None, *, budget: bool = True) -> list[tuple[Address, bytes]]:
        """Frames to decode now, round-robin over peers (one per peer per turn),
        within this period's allowance and each peer's share of it (and
        ``limit``, if given; ``budget`` False: only within ``limit``, or
        everything)."""
        left = self.allowance(now_s) if budget else self.waiting
        if limit is not None:
            left = min(left, limit)
        out: list[tuple[Address, bytes]] = []
        turns, queues, used = self._turns, self._queues, self._used
        share = self.per_peer_share
        skipped = 0                       # peers passed over in a row: their share of this period is used
        while left > 0 and turns and skipped < len(turns):
            addr = turns.popleft()
            if budget:
                n = used.get(addr, 0)
                if n >= share:
                    turns.append(addr)
                    skipped += 1
                    continue
                used[addr] = n + 1
            skipped = 0
            q = queues[addr]
            out.append((addr, q.popleft()))
            left -= 1
            if q:
                turns.append(addr)
            else:
                del queues[addr]
        if budget:
            self._left -= len(out)
        self.frames_served += len(out)
        return out

    def drain(self) -> list[tuple[Address, bytes]]:
        """Every frame queued, round-robin, without the budget (a link driven by hand)."""
        out: list[tuple[Address, bytes]] = []
        while self._turns:
            out.extend(self.serve(0.0, limit=None, budget=False))
        return out
