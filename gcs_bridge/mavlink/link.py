"""UDP links and the MAVLink bridge Port: the only module here that owns sockets.

A :class:`UdpLink` is bound to one local port and sends to a fixed destination
(where QGroundControl or MAVSDK listens) plus every peer that has sent us a
valid MAVLink frame -- peers are added beside the destination, never in its
place, so a script that talks to the API port gets its replies while MAVSDK on
14540 keeps its stream. Outgoing frames leave from the bound port, so clients
that reply to the source address reach us.

Outgoing frames are bundled, as PX4's mavlink module does over UDP: what a
link sends to one address at one instant (one timer run, one batch of
replies) is held by ``queue`` and leaves on ``flush`` as one datagram of
whole frames, up to :data:`MAX_BUNDLE_BYTES`, then the next. One ``sendto``
per instant and address instead of one per frame; every receiver we know
(pymavlink, MAVSDK, MAVProxy, QGroundControl) parses every frame of a
datagram. Frames to one address keep their order (and so their sequence
numbers) across datagrams; counters and the tlog still count frames.

Input comes in two stages (:mod:`gcs_bridge.mavlink.intake`), so that no
flood can starve the loop. ``read`` takes every datagram the socket holds into
one preallocated buffer and sorts it from its bytes alone: bad magic, bad
length, unknown message, a frame for another system (its target byte; in a
swarm QGroundControl sends every vehicle's traffic to every vehicle), bad CRC
-- each counted by reason, none decoded. Well-formed frames wait in a queue per
source address. ``take`` then decodes (pymavlink), logs and hands to the
services a bounded share per control period, round-robin over the peers. A
datagram carries whole frames: bytes left over at its end (a truncated frame)
are counted and dropped, never carried into the next datagram. The kernel's
own drops on the socket (SO_RXQ_OVFL) are counted too; all of it reaches
SYS_STATUS and the summary line, and nothing a peer sends raises.

With MAVLink 2 signing on (:mod:`gcs_bridge.mavlink.signing`), unsigned
frames off PX4's allow-list are rejected in the sort (the link's frame
filter), and signed frames whose signature or timestamp fails just before
their decode (a hash, so within the per-peer budget): none reaches a decode
or the tlog, each is counted by reason; what is left is marked with
pymavlink's ``get_signed()``, and every frame sent is signed.

A :class:`VehicleEndpoint` is one vehicle's MAVLink side: its sans-I/O
:class:`~gcs_bridge.mavlink.node.MavlinkNode`, its links and its place in the
vehicle's event log. :class:`MavlinkBridge` is the runtime's Port over one or
many endpoints (``mavquad run`` is the swarm of one): one selector waits on
every socket in ``poll`` and feeds what arrives, with the simulated time, to
the endpoint it belongs to; ``on_timer`` runs the endpoints whose timers are
due (a heap of their deadlines, so a swarm of hundreds costs the same to ask as
one) and sends their streams and events. For the vehicles of one fleet (a
swarm worker) the streams of every link they all keep at its default rates are
sent by a :class:`~gcs_bridge.mavlink.fleet_streams.FleetStreams` instead,
encoded for all of them at once; their endpoints then wake only for their own
timers.
"""

from __future__ import annotations

import errno
import heapq
import os
import selectors
import socket
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink import layout
from gcs_bridge.mavlink.batch import FRAME_OVERHEAD
from gcs_bridge.mavlink.fleet_streams import FleetStreams
from gcs_bridge.mavlink.framing import Framer
from gcs_bridge.mavlink.intake import DropReason, DropTotals, FrameFilter, Intake, sort_frames
from gcs_bridge.mavlink.layout import API_DESTINATION_PORT, GCS_DESTINATION_PORT, addressing
from gcs_bridge.mavlink.node import MavlinkNode, OnLink, Peer
from gcs_bridge.mavlink.outbox import Outgoing
from gcs_bridge.mavlink.routing import INCOMPAT_SIGNED, MAGIC_V2, SIGNATURE_LEN
from gcs_bridge.mavlink.signing import Signing, Verdict, carries_key, checkpoint_all, mark_signed
from gcs_bridge.mavlink.telemetry import (
    DEFAULT_HOME,
    GCS_RATES_HZ,
    ONBOARD_RATES_HZ,
    MessageCache,
    SharedSchedule,
    TelemetryContext,
)
from gcs_bridge.mavlink.tlog import TlogWriter

LOOPBACK = "127.0.0.1"
# The clients' ports (every network's ground station, MAVSDK's default): never bind them.
RESERVED_PORTS = frozenset(
    {GCS_DESTINATION_PORT, API_DESTINATION_PORT}
    | {layout.network_gcs_port(g) for g in range(layout.MAX_NETWORKS)}
)

MAX_DATAGRAM = 65535
# Frames bundled into one outgoing datagram: under Ethernet's 1500-byte MTU with
# IPv4/UDP headers and room for tunnels, so a bundle is never fragmented on the way.
# A MAVLink 2 frame is at most 280 bytes, so any frame fits.
MAX_BUNDLE_BYTES = 1400
MAX_DATAGRAMS_PER_POLL = 2048  # datagrams one poll reads (sorts), all sockets together
# Input work (reading, sorting, decoding, the services) may take this share of the
# wall clock in CPU time, in bursts of at most INPUT_BURST_S: what is left waits in the queues
# or the socket (where, past its buffer, the kernel drops and counts it). So even
# a flood faster than the sort keeps the loop in real time, catching up included.
INPUT_SHARE = 0.5
INPUT_BURST_S = 0.002
TAKE_CHUNK = 4                 # frames decoded between looks at the work clock
MAX_PEERS = 16                 # per link; least recently heard is dropped beyond this
FD_HEADROOM = 64               # file descriptors a swarm process needs besides its sockets (zenoh, logs, epoll)


Address = tuple[str, int]


# Linux: the kernel's count of datagrams dropped on a socket, as ancillary data of recvmsg.
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if os.name == "posix" else -1)
_OVERFLOW_CMSG_SPACE = socket.CMSG_SPACE(4) if hasattr(socket, "CMSG_SPACE") else 0


def _enable_overflow_count(sock: socket.socket) -> bool:
    """Ask for SO_RXQ_OVFL on ``sock``; False where the platform has none."""
    if SO_RXQ_OVFL < 0 or not _OVERFLOW_CMSG_SPACE or not hasattr(sock, "recvmsg_into"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    except OSError:
        return False
    return True


def parse_udp_url(url: str) -> Address:
    """"udp:HOST:PORT" (also "udpout:") -> (host, port); ValueError names the problem."""
    scheme, sep, rest = url.partition(":")
    host, sep2, port = rest.rpartition(":")
    if not sep or not sep2 or scheme not in ("udp", "udpout") or not host:
        raise ValueError(f"expected udp:HOST:PORT, got {url!r}")
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"port must be a number in {url!r}") from None
    if not 0 < number < 65536:
        raise ValueError(f"port {number} out of range in {url!r}")
    return host, number


@dataclass(frozen=True, slots=True)
class LinkPlan:
    """One link to open: where to bind, where to send, which stream rates."""

    name: str
    bind: Address
    destination: Address | None
    rates_hz: Mapping[str, float] = field(default_factory=lambda: dict(GCS_RATES_HZ))


def default_link_plans(instance: int = 0, *, bind_host: str = LOOPBACK, outs: tuple[Address, ...] = ()) -> list[LinkPlan]:
    """The swarm layout's links for an instance (gcs_bridge.mavlink.layout): PX4
    SITL's for 0-39 (GCS 18570+N -> 14550, API 14580+N -> 14540+N). LayoutError
    (a ValueError) for an instance the layout cannot place."""
    a = addressing(instance)
    plans = [
        LinkPlan("gcs", (bind_host, a.gcs_bind), (LOOPBACK, a.gcs_dest), dict(GCS_RATES_HZ)),
        LinkPlan("api", (bind_host, a.api_bind), (LOOPBACK, a.api_dest), dict(ONBOARD_RATES_HZ)),
    ]
    for i, out in enumerate(outs):
        plans.append(LinkPlan(f"out{i}", (bind_host, 0), out, dict(GCS_RATES_HZ)))
    return plans


@dataclass(slots=True)
class LinkCounters:
    datagrams_in: int = 0
    bytes_in: int = 0
    datagrams_decoded: int = 0   # handed to the parser (not those holding only foreign frames)
    frames_in: int = 0
    bad_in: int = 0          # bad frames, truncated tails, unknown messages (intake.DropReason: as of the last read)
    foreign_in: int = 0      # frames for another system, dropped undecoded (routing, not an error)
    frames_out: int = 0
    datagrams_out: int = 0   # sendto calls that succeeded (a bundle of frames each)
    send_errors: int = 0
    receive_errors: int = 0
    # MAVLink 2 signing (gcs_bridge.mavlink.signing): frames cut out before any decode
    unsigned_in: int = 0     # unsigned (or MAVLink 1) and not on the allow-list
    badsig_in: int = 0       # signed with another key, or altered
    replayed_in: int = 0     # timestamp not newer than its stream's

    @property
    def signing_rejected(self) -> int:
        return self.unsigned_in + self.badsig_in + self.replayed_in


class UdpLink:
    def __init__(
        self,
        plan: LinkPlan,
        *,
        sysid: int,
        compid: int = mavlink2.MAV_COMP_ID_AUTOPILOT1,
        tlog: TlogWriter | None = None,
        wall_clock: Callable[[], float] = time.time,
        signing: Signing | None = None,
        link_id: int = 0,
        frame_filter: FrameFilter | None = None,
    ) -> None:
        """``signing``: the vehicle's signing state, shared by its links (each
        with its own ``link_id``); while it has a key, frames out are signed and
        frames in are screened: unsigned ones in the intake's sort (the link's
        frame filter, unless ``frame_filter`` replaces it), signatures and
        replays before the decode (:meth:`_decode`)."""
        host, port = plan.bind
        if port in RESERVED_PORTS:
            raise ValueError(f"link {plan.name}: port {port} belongs to the ground station/API client; bind another")
        self.name = plan.name
        self.destination = plan.destination
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self._sock.bind((host, port))
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self.bound: Address = self._sock.getsockname()
        self.sysid = sysid
        self.signing = signing
        self.link_id = link_id
        # frames, sequence numbers (and signatures) of everything this link sends
        self.framer = Framer(sysid, compid, signing=signing, link_id=link_id)
        self._decoder = mavlink2.MAVLink(None, 0, 0)        # decodes the frames the intake serves
        self._decoder.robust_parsing = True
        if frame_filter is None and signing is not None:
            frame_filter = self._unsigned_filter
        self.intake = Intake(sysid, frame_filter=frame_filter)
        self._buf = bytearray(MAX_DATAGRAM)                 # every datagram is read into this one buffer
        self._overflow_option = _enable_overflow_count(self._sock)
        self._kernel_drops = 0                              # the socket's drop count as last read
        self.peers: OrderedDict[Address, None] = OrderedDict()
        self._tlog = tlog
        self._wall_clock = wall_clock
        self.counters = LinkCounters()
        self._pending: dict[Address, list[bytes]] = {}   # per address, the frames queued since the last flush

    def fileno(self) -> int:
        return self._sock.fileno()

    # ---- receive -------------------------------------------------------------

    def read(self, max_datagrams: int = MAX_DATAGRAMS_PER_POLL, deadline: float | None = None,
             clock: Callable[[], float] = time.thread_time) -> int:
        """The cheap stage (:mod:`gcs_bridge.mavlink.intake`): read what the socket
        holds, at most ``max_datagrams`` and (checked every few datagrams) until
        ``clock()`` passes ``deadline``; sort each datagram into the intake's
        per-peer queues. Returns how many datagrams were read. The first read of
        each call also collects the kernel's count of datagrams it dropped on this
        socket (SO_RXQ_OVFL). The kernel stamps that count on each datagram as it
        queues it, so drops are counted once a datagram queued after them is read:
        late by at most one socket buffer, never lost."""
        sock, buf, intake, c = self._sock, self._buf, self.intake, self.counters
        sort, recv_into = intake.sort, sock.recvfrom_into
        count = got = 0
        if max_datagrams > 0 and self._overflow_option:
            try:
                n, ancillary, _, addr = sock.recvmsg_into([buf], _OVERFLOW_CMSG_SPACE)
            except (BlockingIOError, InterruptedError):
                return 0
            except OSError:
                c.receive_errors += 1
                return 0
            for level, kind, value in ancillary:
                if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(value) >= 4:
                    total = int.from_bytes(value[:4], "little")
                    intake.note_kernel_drops((total - self._kernel_drops) & 0xFFFFFFFF)
                    self._kernel_drops = total
            count = got = 1
            c.bytes_in += n
            if sort(buf, n, addr):
                c.datagrams_decoded += 1
        while count < max_datagrams:
            try:
                n, addr = recv_into(buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                c.receive_errors += 1
                count += 1
                continue
            count += 1
            got += 1
            c.bytes_in += n
            if sort(buf, n, addr):
                c.datagrams_decoded += 1
            if deadline is not None and not count & 31 and clock() > deadline:
                break
        c.datagrams_in += got
        drops = intake.drops
        c.foreign_in = drops[DropReason.FOREIGN]
        c.bad_in = drops.corrupted + drops[DropReason.UNKNOWN_MESSAGE]
        return count

    def take(self, now_s: float | None = None, deadline: float | None = None,
             clock: Callable[[], float] = time.thread_time) -> list[tuple[Address, mavlink2.MAVLink_message]]:
        """The costly stage: decode what the intake serves now (round-robin over
        peers, within this control period's budget, and until ``clock()`` passes
        ``deadline`` if one is given; ``now_s`` None: everything queued), write
        it to the tlog, remember its senders."""
        intake = self.intake
        if not intake.has_waiting():
            return []
        if now_s is None:
            return self._decode(intake.drain())
        if deadline is None:
            return self._decode(intake.serve(now_s))
        out: list[tuple[Address, mavlink2.MAVLink_message]] = []
        while clock() <= deadline:
            frames = intake.serve(now_s, TAKE_CHUNK)
            if not frames:
                break
            out += self._decode(frames)
        return out

    def _decode(self, frames: list[tuple[Address, bytes]]) -> list[tuple[Address, mavlink2.MAVLink_message]]:
        out: list[tuple[Address, mavlink2.MAVLink_message]] = []
        decode, tlog = self._decoder.decode, self._tlog
        drops = self.intake.drops.counts
        signing = self.signing if self.signing is not None and self.signing.key is not None else None
        for addr, frame in frames:
            if signing is not None and not self._signature_holds(frame, signing):
                drops[DropReason.REJECTED] += 1     # wrong key or replayed: before any decode or tlog write
                continue
            try:
                msg = decode(bytearray(frame))
            except Exception:   # passed the sort, yet pymavlink refuses it: counted, never raised
                drops[DropReason.UNDECODABLE] += 1
                continue
            if signing is not None:
                mark_signed(msg)                    # get_signed(): verified with the vehicle's key
            if tlog is not None and not carries_key(msg):
                tlog.write(frame, self._wall_clock())
            self._remember(addr)
            out.append((addr, msg))
        self.counters.frames_in += len(out)
        self.counters.bad_in = self.intake.drops.corrupted + self.intake.drops[DropReason.UNKNOWN_MESSAGE]
        return out

    def _unsigned_filter(self, frame: bytes, addr: Address) -> DropReason | None:
        """The intake's frame filter while signing has a key: an unsigned frame
        (or MAVLink 1) not on PX4's allow-list is rejected here, in the cheap
        stage. A signed frame passes: its signature (a hash) is checked before
        its decode, within the per-peer budget (:meth:`_signature_holds`)."""
        signing = self.signing
        if signing is None or signing.key is None or (frame[0] == MAGIC_V2 and frame[2] & INCOMPAT_SIGNED):
            return None
        if signing.check(frame) is Verdict.ALLOWED_UNSIGNED:
            return None
        self.counters.unsigned_in += 1
        return DropReason.REJECTED

    def _signature_holds(self, frame: bytes, signing: Signing) -> bool:
        """A signed frame's signature and timestamp (an unsigned one was judged
        by :meth:`_unsigned_filter`); a reject is counted by its reason."""
        if frame[0] != MAGIC_V2 or not frame[2] & INCOMPAT_SIGNED:
            return True
        verdict = signing.check(frame)
        if verdict is Verdict.SIGNED:
            return True
        if verdict is Verdict.REPLAYED:
            self.counters.replayed_in += 1
        else:
            self.counters.badsig_in += 1
        return False

    def parse_datagram(self, data: bytes, addr: Address) -> tuple[list[mavlink2.MAVLink_message], int]:
        """Whole frames of one datagram for this system, and how many bad pieces it
        held (the sort's reasons but ``foreign``; nothing is queued or counted)."""
        drops = [0] * len(DropReason)
        spans = sort_frames(data, len(data), self.sysid, drops)
        msgs = []
        for start, end in spans:
            try:
                msgs.append(self._decoder.decode(bytearray(data[start:end])))
            except Exception:
                drops[DropReason.UNDECODABLE] += 1
        return msgs, sum(drops) - drops[DropReason.FOREIGN]

    def receive(self, max_datagrams: int = MAX_DATAGRAMS_PER_POLL) -> tuple[list[tuple[Address, mavlink2.MAVLink_message]], int]:
        """Read (at most max_datagrams) and decode everything queued, without the
        per-period budget: for scripts and tests that drive a link by hand. The
        second value is how many corrupted or unknown pieces this call dropped."""
        drops = self.intake.drops
        before = drops.corrupted + drops[DropReason.UNKNOWN_MESSAGE]
        self.read(max_datagrams)
        out = self.take(None)
        return out, drops.corrupted + drops[DropReason.UNKNOWN_MESSAGE] - before

    def _remember(self, addr: Address) -> None:
        if addr == self.destination:
            return
        if addr in self.peers:
            self.peers.move_to_end(addr)
            return
        self.peers[addr] = None
        while len(self.peers) > MAX_PEERS:
            self.peers.popitem(last=False)

    # ---- send ----------------------------------------------------------------

    def pack(self, msg: mavlink2.MAVLink_message) -> bytes:
        """``msg`` as this link's next frame (framing.Framer; signed while the
        vehicle's signing has a key)."""
        frame = self.framer.frame(msg)
        self.counters.frames_out += 1
        if self._tlog is not None:
            self._tlog.write(frame, self._wall_clock())
        return frame

    def destinations(self) -> list[Address]:
        out = [self.destination] if self.destination is not None else []
        out.extend(self.peers)
        return out

    def queue(self, msg: mavlink2.MAVLink_message, to: Address | None = None) -> None:
        """Frame ``msg`` now (it takes the next sequence number) and hold it for
        :meth:`flush`: for one address, or for every destination of this link.
        With nobody to send to it is not framed (nor counted)."""
        if to is None and self.destination is None and not self.peers:
            return
        self.queue_frames(self.pack(msg), to)

    def queue_frames(self, frames: bytes, to: Address | None = None) -> None:
        """Hold frames already packed on this link (whole frames, at most
        MAX_BUNDLE_BYTES together) for :meth:`flush`; they stay in one datagram."""
        pending = self._pending
        if to is not None:
            held = pending.get(to)
            if held is None:
                pending[to] = [frames]
            else:
                held.append(frames)
            return
        if self.destination is not None:
            held = pending.get(self.destination)
            if held is None:
                pending[self.destination] = [frames]
            else:
                held.append(frames)
        for addr in self.peers:
            held = pending.get(addr)
            if held is None:
                pending[addr] = [frames]
            else:
                held.append(frames)

    def send_built(self, frames: bytes, count: int) -> bool:
        """Send ``count`` unsigned MAVLink 2 frames built elsewhere with this link's
        next sequence numbers and ids (the swarm's batch encoder reads
        ``framer.seq``) to every destination: they take those sequence numbers
        and are counted and logged like the link's own frames. They leave at
        once, unless frames of this instant are queued already: then they join
        them, and the result is True (flush the link)."""
        destination, peers = self.destination, self.peers
        if destination is None and not peers:
            return False                # as queue(): nobody to send to, nothing framed
        framer, counters = self.framer, self.counters
        framer.seq = (framer.seq + count) & 0xFF
        counters.frames_out += count
        signing = self.signing
        if signing is not None and signing.key is not None:
            frames = signing.sign_frames(frames, self.link_id)
        if self._tlog is None and len(frames) <= MAX_BUNDLE_BYTES:
            if self._pending:
                self.queue_frames(frames)
                return True
            sendto = self._sock.sendto
            for addr in (destination, *peers) if peers else (destination,):
                if addr is None:
                    continue
                try:
                    sendto(frames, addr)
                    counters.datagrams_out += 1
                except OSError:         # full buffer, unreachable: a lost datagram, as on a radio link
                    counters.send_errors += 1
            return False
        pieces = split_frames(frames)
        if self._tlog is not None:
            for piece in pieces:
                self._tlog.write(piece, self._wall_clock())
        for piece in pieces:
            self.queue_frames(piece)
        return True

    def flush(self) -> None:
        """Send what was queued: per address, as few datagrams as MAX_BUNDLE_BYTES allows."""
        if not self._pending:
            return
        pending, self._pending = self._pending, {}
        sock, counters = self._sock, self.counters
        for addr, pieces in pending.items():
            for datagram in bundles(pieces):
                try:
                    sock.sendto(datagram, addr)
                    counters.datagrams_out += 1
                except OSError:   # full buffer, unreachable: a lost datagram, as on a radio link
                    counters.send_errors += 1

    def send(self, msg: mavlink2.MAVLink_message, to: list[Address] | None = None) -> None:
        """Send at once to the given addresses, or to every destination of this
        link (with whatever was queued before)."""
        if to is None:
            self.queue(msg)
        elif to:
            frame = self.pack(msg)
            for addr in to:
                self.queue_frames(frame, addr)
        self.flush()

    def close(self) -> None:
        self._sock.close()


def split_frames(data: bytes) -> list[bytes]:
    """Back-to-back MAVLink 2 frames -> each frame (by its length byte and signed flag)."""
    out = []
    i, n = 0, len(data)
    while i < n:
        end = i + FRAME_OVERHEAD + data[i + 1] + (SIGNATURE_LEN if data[i + 2] & INCOMPAT_SIGNED else 0)
        out.append(data[i:end])
        i = end
    return out


def bundles(pieces: list[bytes], limit: int = MAX_BUNDLE_BYTES) -> list[bytes]:
    """Consecutive pieces (each whole frames) joined into datagrams of at most
    ``limit`` bytes; a piece longer than ``limit`` travels alone. Order is kept."""
    if len(pieces) == 1:
        return pieces
    total = 0
    for piece in pieces:
        total += len(piece)
    if total <= limit:
        return [b"".join(pieces)]
    out: list[bytes] = []
    group: list[bytes] = []
    size = 0
    for piece in pieces:
        if group and size + len(piece) > limit:
            out.append(b"".join(group))
            group, size = [], 0
        group.append(piece)
        size += len(piece)
    if group:
        out.append(b"".join(group))
    return out


def ensure_open_file_limit(sockets: int) -> int:
    """Make room for ``sockets`` more file descriptors: raise the soft
    RLIMIT_NOFILE toward the hard limit if needed. Returns the soft limit.
    OSError(EMFILE) saying what to raise when even the hard limit is too low.

    A swarm of N vehicles holds 2N sockets; the usual soft limit of 1024 stops
    it near 500 vehicles.
    """
    try:
        import resource
    except ImportError:   # no rlimits on this platform: nothing to raise
        return -1
    try:
        in_use = len(os.listdir("/proc/self/fd"))
    except OSError:
        in_use = FD_HEADROOM
    needed = in_use + sockets + FD_HEADROOM
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= needed:
        return soft
    target = needed if hard == resource.RLIM_INFINITY else min(hard, needed)
    if target > soft:
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
        soft = target
    if soft < needed:
        raise OSError(errno.EMFILE, f"{sockets} sockets need about {needed} open files, but the hard limit "
                                    f"(RLIMIT_NOFILE) is {hard}: raise it (ulimit -Hn, or LimitNOFILE= for a service)")
    return soft


class VehicleEndpoint:
    """One vehicle's MAVLink side: its node, its links, its place in its event log.

    All the per-vehicle logic of the bridge lives here, the same for one
    vehicle and for a swarm; the :class:`MavlinkBridge` around it owns the
    selector and decides who runs when. ``vehicle`` is the endpoint's own
    vehicle (VehicleAPI plus ``events_since``); ``now_s`` comes from the
    runtime's clock.
    """

    __slots__ = ("vehicle", "node", "links", "_tlog", "_event_cursor")

    def __init__(self, vehicle, node: MavlinkNode, links: list[UdpLink], *, tlog: TlogWriter | None = None) -> None:
        names = [link.name for link in links]
        if len(set(names)) != len(names):
            raise ValueError(f"link names must be unique, got {names}")
        missing = set(node.links) ^ set(names)
        if missing:
            raise ValueError(f"node and links disagree on links: {sorted(missing)}")
        self.vehicle = vehicle
        self.node = node
        self.links = {link.name: link for link in links}
        self._tlog = tlog
        self._event_cursor = 0          # where this endpoint is in the vehicle's event log

    @classmethod
    def open(
        cls,
        vehicle,
        ctx: TelemetryContext,
        plans: Sequence[LinkPlan],
        *,
        tlog: TlogWriter | None = None,
        messages: MessageCache | None = None,
        rate_cap_hz: float | None = None,
        shared: Mapping[str, SharedSchedule] | None = None,
        signing: Signing | None = None,
    ) -> VehicleEndpoint:
        """Bind every planned link (closing those already open if one fails).
        ``messages``: share encoded messages with the zenoh mirror (see
        MessageCache). ``rate_cap_hz``: no stream of any link faster than this.
        ``shared``: link name -> the swarm's schedule that link follows (its
        streams are then the batch encoder's to send; see fleet_streams).
        ``signing``: the vehicle's MAVLink 2 signing (by default none until a
        SETUP_SIGNING, held in memory); link i of ``plans`` has link id i."""
        links: list[UdpLink] = []
        signing = Signing() if signing is None else signing
        try:
            for link_id, plan in enumerate(plans):
                links.append(UdpLink(plan, sysid=ctx.sysid, compid=ctx.compid, tlog=tlog,
                                     signing=signing, link_id=link_id))
            # SYS_STATUS reports what all the vehicle's links dropped before decoding
            node = MavlinkNode(vehicle, ctx, {p.name: p.rates_hz for p in plans}, messages=messages, shared=shared,
                               signing=signing, drops=DropTotals([link.intake.drops for link in links]))
            if rate_cap_hz is not None:
                node.cap_stream_rates(rate_cap_hz)
            return cls(vehicle, node, links, tlog=tlog)
        except (OSError, ValueError):
            for link in links:
                link.close()
            raise

    # ---- what the bridge calls --------------------------------------------

    def deadline(self) -> float | None:
        return self.node.deadline()

    def run_timers(self, now_s: float, *, flush: bool = True) -> None:
        """The vehicle's events, then every stream and service timer due at now_s:
        per link and address, one bundle (``flush`` False: queued only, for the
        bridge to add the swarm's batch and flush)."""
        self.queue_events()
        self._queue(self.node.on_timer(now_s, self.vehicle.snapshot()))
        if flush:
            self.flush()

    def send_events(self) -> None:
        self.queue_events()
        self.flush()

    def queue_events(self) -> bool:
        """The vehicle's new events as STATUSTEXT, queued on every link (flush
        sends them); whether there were any."""
        events, self._event_cursor = self.vehicle.events_since(self._event_cursor)
        if events:
            self._queue(self.node.events(events))
            return True
        return False

    def serve(self, link: UdpLink, now_s: float, deadline: float | None = None,
              clock: Callable[[], float] = time.thread_time) -> bool:
        """The costly stage of one link: decode and handle this control period's
        share of its queued frames (intake.Intake.serve; until ``clock()``
        passes ``deadline``, if given); the replies to all of it leave
        together, after it. Whether anything was handled."""
        messages = link.take(now_s, deadline, clock)
        for addr, msg in messages:
            self._queue(self.node.handle(msg, now_s, Peer(link.name, addr)))
        self.flush()
        return bool(messages)

    def deliver(self, outgoing: list[Outgoing]) -> None:
        """Send ``outgoing`` now (each to whom its ``to`` says)."""
        self._queue(outgoing)
        self.flush()

    def _queue(self, outgoing: list[Outgoing]) -> None:
        for item in outgoing:
            to = item.to
            if isinstance(to, Peer):
                link = self.links.get(to.link)
                if link is not None:
                    link.queue(item.message, to.address)
            elif isinstance(to, OnLink):
                link = self.links.get(to.link)
                if link is not None:
                    link.queue(item.message)
            else:
                for link in self.links.values():
                    link.queue(item.message)

    def flush(self) -> None:
        for link in self.links.values():
            link.flush()

    def close(self) -> None:
        for link in self.links.values():
            link.close()
        if self._tlog is not None:
            self._tlog.close()


@dataclass(frozen=True, slots=True)
class SwarmMember:
    """What :meth:`MavlinkBridge.open_swarm` needs for one vehicle."""

    vehicle: Any                      # VehicleAPI + events_since, e.g. vehicle.sim.Vehicle
    ctx: TelemetryContext
    plans: tuple[LinkPlan, ...]
    messages: MessageCache | None = None
    signing: Signing | None = None    # this vehicle's signing state (its own, even with the swarm's key)

    @classmethod
    def for_instance(
        cls,
        vehicle,
        instance: int,
        *,
        bind_host: str = LOOPBACK,
        home: tuple[float, float, float] = DEFAULT_HOME,
    ) -> SwarmMember:
        """Vehicle ``instance`` of the swarm layout: its sysid, uid, links and a
        MessageCache of its own (hand ``messages`` to its zenoh mirror)."""
        a = addressing(instance)
        lat, lon, alt = home
        ctx = TelemetryContext(sysid=a.sysid, instance=instance, home_lat_deg=lat, home_lon_deg=lon, home_alt_m=alt)
        return cls(vehicle, ctx, tuple(default_link_plans(instance, bind_host=bind_host)), MessageCache(ctx))


# From this many vehicles of one fleet, a swarm's streams are batch-encoded: below
# it, numpy's per-call overhead costs more than per-vehicle encoding saves
# (tools/bench_telemetry.py measures both).
BATCH_MIN_VEHICLES = 16


@dataclass(frozen=True, slots=True)
class _PlannedSchedule:
    schedule: SharedSchedule
    rates: dict[str, float]


def _shared_schedules(members: list[SwarmMember], rate_cap_hz: float | None) -> dict[str, _PlannedSchedule]:
    """Per link name, one schedule for the members of one fleet, at the first
    member's rates on it (members planned otherwise keep their own); {} unless
    the members are one fleet's vehicles."""
    fleets = {id(getattr(m.vehicle, "fleet", None)) for m in members}
    if not members or len(fleets) != 1 or getattr(members[0].vehicle, "fleet", None) is None:
        return {}
    return {p.name: _PlannedSchedule(SharedSchedule(p.name, p.rates_hz, rate_cap_hz=rate_cap_hz), dict(p.rates_hz))
            for p in members[0].plans}


_UNKNOWN = object()   # an endpoint's deadline that must be asked again


class MavlinkBridge:
    """The runtime Port for MAVLink: one vehicle or many. See the module docstring.

    The runtime calls ``deadline()``, ``on_timer(sim)``, ``poll(sim, timeout_s)``
    and ``close()``; ``sim`` only needs ``time_s`` (for one vehicle it is the
    vehicle itself; for a swarm, the batch that steps them all).
    """

    def __init__(self, endpoints: Sequence[VehicleEndpoint], fleet_streams: FleetStreams | None = None,
                 *, work_clock: Callable[[], float] | None = time.thread_time) -> None:
        """``fleet_streams``: the batch encoder of the endpoints' shared schedules
        (open_swarm builds it for the vehicles of one fleet). ``work_clock``:
        what measures the input work against its share of the wall
        (INPUT_SHARE): this thread's CPU time, so that time the scheduler gives
        to other processes is not charged to input; None: no such bound, only
        the per-period frame budget (deterministic tests)."""
        if not endpoints:
            raise ValueError("a bridge needs at least one vehicle endpoint")
        self.endpoints = list(endpoints)
        self.fleet_streams = fleet_streams
        self._selector = selectors.DefaultSelector()
        for i, endpoint in enumerate(self.endpoints):
            for link in endpoint.links.values():
                self._selector.register(link.fileno(), selectors.EVENT_READ, (i, link))
        # Each endpoint's deadline as last asked, and a heap of (deadline, index)
        # entries; an entry is current only while it matches _known (others are
        # dropped when they reach the top). Deadlines are asked again only for
        # endpoints that ran timers or had input.
        self._known: list[object] = [_UNKNOWN] * len(self.endpoints)
        self._heap: list[tuple[float, int]] = []
        self._next_first = 0            # where the next poll starts reading ready sockets
        self._waiting: dict[tuple[int, UdpLink], None] = {}   # links with frames queued, in serving order
        self._backlog_s: float | None = None   # when their next share is due (the next control period)
        self._work = work_clock                # measures the input work (INPUT_SHARE)
        self._tokens_s = INPUT_BURST_S         # CPU time input work may still take now
        self._tokens_at = time.monotonic()     # when the allowance was last refilled (wall)
        for i in range(len(self.endpoints)):
            self._refresh(i)

    @classmethod
    def open(
        cls,
        vehicle,
        ctx: TelemetryContext,
        plans: Sequence[LinkPlan],
        *,
        tlog: TlogWriter | None = None,
        messages: MessageCache | None = None,
        rate_cap_hz: float | None = None,
        signing: Signing | None = None,
        work_clock: Callable[[], float] | None = time.thread_time,
    ) -> MavlinkBridge:
        """The bridge of one vehicle (``mavquad run``); see VehicleEndpoint.open."""
        return cls([VehicleEndpoint.open(vehicle, ctx, plans, tlog=tlog, messages=messages, rate_cap_hz=rate_cap_hz,
                                         signing=signing)], work_clock=work_clock)

    @classmethod
    def open_swarm(cls, members: Iterable[SwarmMember], *, rate_cap_hz: float | None = None,
                   batch: bool | None = None,
                   work_clock: Callable[[], float] | None = time.thread_time) -> MavlinkBridge:
        """One bridge for many vehicles: raises the open-file limit as far as
        needed (and allowed), binds every link, and on any failure closes what
        it opened and re-raises.

        When the vehicles are those of one fleet (``vehicle.fleet``, as
        ``Fleet.vehicle(k)`` gives them), each link name whose rates they all
        share gets one SharedSchedule and their streams are encoded for all of
        them at once (:mod:`gcs_bridge.mavlink.fleet_streams`). ``batch``: force
        that on or off; by default it is on from BATCH_MIN_VEHICLES vehicles."""
        members = list(members)
        ensure_open_file_limit(sum(len(m.plans) for m in members) + 1)   # + the selector's epoll fd
        schedules = _shared_schedules(members, rate_cap_hz) if batch is not False else {}
        if batch is None and len(members) < BATCH_MIN_VEHICLES:
            schedules = {}
        if batch and not schedules:
            raise ValueError("batch encoding needs the vehicles of one fleet with a link of the same rates")
        endpoints: list[VehicleEndpoint] = []
        try:
            for m in members:
                shared = {p.name: schedules[p.name].schedule for p in m.plans
                          if p.name in schedules and dict(p.rates_hz) == schedules[p.name].rates}
                endpoints.append(VehicleEndpoint.open(m.vehicle, m.ctx, m.plans, messages=m.messages,
                                                      rate_cap_hz=rate_cap_hz, shared=shared, signing=m.signing))
            streams = None
            if schedules:
                streams = FleetStreams(members[0].vehicle.fleet, endpoints, {n: s.schedule for n, s in schedules.items()})
            return cls(endpoints, streams, work_clock=work_clock)
        except BaseException:
            for endpoint in endpoints:
                endpoint.close()
            raise

    # ---- one vehicle's view (mavquad run) ------------------------------------

    def _only(self) -> VehicleEndpoint:
        if len(self.endpoints) != 1:
            raise AttributeError(f"this bridge serves {len(self.endpoints)} vehicles; use .endpoints")
        return self.endpoints[0]

    @property
    def node(self) -> MavlinkNode:
        return self._only().node

    @property
    def links(self) -> dict[str, UdpLink]:
        return self._only().links

    # ---- Port ----------------------------------------------------------------

    def _refresh(self, i: int) -> None:
        d = self.endpoints[i].deadline()
        if d != self._known[i]:
            self._known[i] = d
            if d is not None:
                heapq.heappush(self._heap, (d, i))
                if len(self._heap) > 4 * len(self.endpoints) + 64:   # stale entries piled up: rebuild
                    self._heap = [(k, j) for j, k in enumerate(self._known) if k is not None and k is not _UNKNOWN]
                    heapq.heapify(self._heap)

    def deadline(self) -> float | None:
        heap, known = self._heap, self._known
        while heap and known[heap[0][1]] != heap[0][0]:
            heapq.heappop(heap)
        first = heap[0][0] if heap else None
        backlog = self._backlog_s
        if backlog is not None and (first is None or backlog < first):
            first = backlog
        if self.fleet_streams is not None:
            shared = self.fleet_streams.deadline()
            if shared is not None and (first is None or shared < first):
                return shared
        return first

    def on_timer(self, sim) -> None:
        # (while the runtime catches up it polls every control step, so input
        # does not wait for the backlog)
        now = sim.time_s
        limit = now + 1e-12             # the runtime's own tolerance
        heap, known = self._heap, self._known
        due: list[int] = []
        while heap and heap[0][0] <= limit:
            d, i = heapq.heappop(heap)
            if known[i] == d:
                known[i] = _UNKNOWN
                due.append(i)
        endpoints = self.endpoints
        for i in due:                   # queued: the batch's frames of this instant join them
            endpoints[i].run_timers(now, flush=False)
        if self.fleet_streams is not None:
            shared = self.fleet_streams.deadline()
            if shared is not None and shared <= limit:
                for link in self.fleet_streams.on_timer(now):
                    link.flush()
        for i in due:
            endpoints[i].flush()
            self._refresh(i)
        if self._backlog_s is not None and self._backlog_s <= limit:
            if self._input_wait() > 0.0:      # no input work left for now: look again next period
                self._backlog_s = min(link.intake.next_period_s(now) for _, link in self._waiting)
            else:
                work = self._work
                started = None if work is None else work()
                self._serve(now, None if started is None else started + self._tokens_s)
                if started is not None:
                    self._spend(started)

    def poll(self, sim, timeout_s: float) -> bool:
        """Read every ready socket (the cheap stage, at most MAX_DATAGRAMS_PER_POLL
        datagrams), then serve each link's share of the costly work; frames
        beyond a link's share wait for the next control period (``deadline``).
        All of it within the input work's share of the wall (INPUT_SHARE): with
        none left, wait for it (at most ``timeout_s``) instead of reading."""
        wait = self._input_wait()
        if wait > 0.0:
            if timeout_s > 0.0:
                time.sleep(min(timeout_s, wait))
            return False
        try:
            ready = self._selector.select(max(0.0, timeout_s))
        except InterruptedError:
            return False
        if not ready:
            return False
        now = sim.time_s
        work = self._work
        started = None if work is None else work()
        deadline = None if started is None else started + self._tokens_s
        budget = MAX_DATAGRAMS_PER_POLL
        first = self._next_first % len(ready)
        waiting = self._waiting
        served = 0
        for k in range(len(ready)):
            if budget <= 0 or (k and deadline is not None and work() > deadline):
                break
            i, link = ready[(first + k) % len(ready)][0].data
            budget -= link.read(budget, deadline, work)
            if link.intake.has_waiting():
                waiting[(i, link)] = None
            served += 1
        # a flood that used the whole budget: the sockets not read go first next time
        self._next_first = first + served
        self._serve(now, deadline)
        if started is not None:
            self._spend(started)
        return True

    def _input_wait(self) -> float:
        """Refill the input work's allowance; how long (wall) until some is back."""
        if self._work is None:
            return 0.0
        now = time.monotonic()
        self._tokens_s = min(INPUT_BURST_S, self._tokens_s + (now - self._tokens_at) * INPUT_SHARE)
        self._tokens_at = now
        if self._tokens_s > 0.0:
            return 0.0
        # out of it: wait until half a burst is back, not for a sliver (each wake-up costs too)
        return (0.5 * INPUT_BURST_S - self._tokens_s) / INPUT_SHARE

    def _spend(self, started: float) -> None:
        """Input work began at ``started`` (work clock): take its CPU time from the
        allowance (which wall time refills at INPUT_SHARE)."""
        self._tokens_s -= self._work() - started

    def _serve(self, now: float, deadline: float | None = None) -> None:
        """The costly stage of every link with frames waiting (until the work
        clock passes ``deadline``), then their events."""
        waiting = self._waiting
        touched: dict[int, None] = {}
        work = self._work
        for key in list(waiting):
            if deadline is not None and work() > deadline:
                break
            i, link = key
            self.endpoints[i].serve(link, now, deadline, work)
            touched[i] = None
            if not link.intake.has_waiting():
                del waiting[key]
            else:                         # the next serve starts with the link after it
                waiting[key] = waiting.pop(key)
        self._backlog_s = min((link.intake.next_period_s(now) for _, link in waiting), default=None)
        for i in touched:
            self.endpoints[i].send_events()
            self._refresh(i)

    def close(self) -> None:
        self._selector.close()
        for endpoint in self.endpoints:
            endpoint.close()
        checkpoint_all(e.node.signing for e in self.endpoints)   # the last timestamps, beside their keys

    def totals(self) -> dict[str, int]:
        """The counters of every vehicle and link, summed (the summary line's figures)."""
        nodes = [e.node for e in self.endpoints]
        links = [link for e in self.endpoints for link in e.links.values()]
        drops = DropTotals([link.intake.drops for link in links])
        return {
            "in": sum(n.counters.received for n in nodes),
            "bad": sum(n.counters.bad_frames for n in nodes) + drops.corrupted,
            "unknown": sum(n.counters.unknown_messages for n in nodes) + drops[DropReason.UNKNOWN_MESSAGE],
            "foreign": drops[DropReason.FOREIGN],
            "out": sum(link.counters.frames_out for link in links),
            "send_errors": sum(link.counters.send_errors for link in links),
            "sig_rejected": sum(link.counters.signing_rejected for link in links),
            "commands": sum(n.commands.counters.received for n in nodes),
            "setpoints": sum(n.offboard.counters.accepted for n in nodes),
            "setpoints_rejected": sum(n.offboard.counters.rejected for n in nodes),
            # input dropped before decoding, by reason (intake.DropReason)
            "bad_magic": drops[DropReason.BAD_MAGIC],
            "bad_length": drops[DropReason.BAD_LENGTH],
            "bad_crc": drops[DropReason.BAD_CRC],
            "shed": drops[DropReason.SHED],
            "kernel_drops": drops[DropReason.KERNEL],
        }

    def summary(self) -> str:
        count = len(self.endpoints)
        return ("mavlink " if count == 1 else f"mavlink vehicles={count} ") + " ".join(
            f"{name}={value}" for name, value in self.totals().items())
