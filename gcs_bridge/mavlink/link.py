"""UDP links and the MAVLink bridge Port: the only module here that owns sockets.

A :class:`UdpLink` is bound to one local port and sends to a fixed destination
(where QGroundControl or MAVSDK listens) plus every peer that has sent us a
valid MAVLink frame -- peers are added beside the destination, never in its
place, so a script that talks to the API port gets its replies while MAVSDK on
14540 keeps its stream. Outgoing frames leave from the bound port, so clients
that reply to the source address reach us.

Incoming datagrams are parsed by a robust pymavlink parser kept per peer. A
datagram carries whole frames: bytes left over at its end (a truncated frame)
are counted and dropped, never carried into the next datagram. Bad CRCs, bad
prefixes and unknown message ids are counted too (SYS_STATUS errors_comm /
drop_rate_comm); nothing a peer sends raises.

Before any decode, frames addressed to another system are cut out of each
datagram by reading their target byte (:mod:`gcs_bridge.mavlink.routing`): in
a swarm, QGroundControl sends every vehicle's traffic to every vehicle. They
are counted (``foreign_in``), not decoded, and are no errors in SYS_STATUS.

:class:`MavlinkBridge` is the runtime's Port: it waits on the links' sockets in
``poll``, feeds what arrives to the sans-I/O :class:`~gcs_bridge.mavlink.node.MavlinkNode`
with the simulated time, and delivers the answers; ``on_timer`` sends the due
streams and the vehicle's events.
"""

from __future__ import annotations

import selectors
import socket
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink import layout
from gcs_bridge.mavlink.layout import API_DESTINATION_PORT, GCS_DESTINATION_PORT, addressing
from gcs_bridge.mavlink.node import MavlinkNode, OnLink, Peer
from gcs_bridge.mavlink.outbox import Outgoing
from gcs_bridge.mavlink.routing import drop_foreign_frames
from gcs_bridge.mavlink.telemetry import GCS_RATES_HZ, ONBOARD_RATES_HZ, MessageCache
from gcs_bridge.mavlink.tlog import TlogWriter

LOOPBACK = "127.0.0.1"
# The clients' ports (every network's ground station, MAVSDK's default): never bind them.
RESERVED_PORTS = frozenset(
    {GCS_DESTINATION_PORT, API_DESTINATION_PORT}
    | {layout.network_gcs_port(g) for g in range(layout.MAX_NETWORKS)}
)

MAX_DATAGRAM = 65535
MAX_DATAGRAMS_PER_POLL = 256   # bound the work of one poll under a flood
MAX_PEERS = 16                 # per link; least recently heard is dropped beyond this


Address = tuple[str, int]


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
    bad_in: int = 0          # bad frames, truncated tails, unknown messages
    foreign_in: int = 0      # frames for another system, dropped undecoded (routing, not an error)
    frames_out: int = 0
    datagrams_out: int = 0
    send_errors: int = 0
    receive_errors: int = 0


class UdpLink:
    def __init__(
        self,
        plan: LinkPlan,
        *,
        sysid: int,
        compid: int = mavlink2.MAV_COMP_ID_AUTOPILOT1,
        tlog: TlogWriter | None = None,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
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
        self._mav = mavlink2.MAVLink(None, sysid, compid)
        self._parsers: dict[Address, mavlink2.MAVLink] = {}
        self.peers: OrderedDict[Address, None] = OrderedDict()
        self._tlog = tlog
        self._wall_clock = wall_clock
        self.counters = LinkCounters()

    def fileno(self) -> int:
        return self._sock.fileno()

    # ---- receive -------------------------------------------------------------

    def _parser(self, addr: Address) -> mavlink2.MAVLink:
        parser = self._parsers.get(addr)
        if parser is None:
            if len(self._parsers) >= 4 * MAX_PEERS:   # random sources must not grow memory
                self._parsers.clear()
            parser = mavlink2.MAVLink(None, 0, 0)
            parser.robust_parsing = True
            self._parsers[addr] = parser
        return parser

    def parse_datagram(self, data: bytes, addr: Address) -> tuple[list[mavlink2.MAVLink_message], int]:
        """Whole frames of one datagram, and how many bad pieces it held."""
        parser = self._parser(addr)
        bad = 0
        good: list[mavlink2.MAVLink_message] = []
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:   # robust parsing should not raise; if it does, the datagram is bad
            msgs, bad = [], 1
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA" or kind.startswith("UNKNOWN_"):
                bad += 1
            else:
                good.append(m)
        if parser.buf_len() > 0:   # a truncated frame at the end: drop it, do not carry it over
            bad += 1
        parser.buf = bytearray()
        parser.buf_index = 0
        parser.expected_length = mavlink2.HEADER_LEN_V1 + 2
        return good, bad

    def receive(self, max_datagrams: int = MAX_DATAGRAMS_PER_POLL) -> tuple[list[tuple[Address, mavlink2.MAVLink_message]], int]:
        out: list[tuple[Address, mavlink2.MAVLink_message]] = []
        bad_total = 0
        for _ in range(max_datagrams):
            try:
                data, addr = self._sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.counters.receive_errors += 1
                continue
            self.counters.datagrams_in += 1
            self.counters.bytes_in += len(data)
            data, foreign = drop_foreign_frames(data, self.sysid)
            if foreign:
                self.counters.foreign_in += foreign
                if not data:
                    continue
            self.counters.datagrams_decoded += 1
            msgs, bad = self.parse_datagram(data, addr)
            bad_total += bad
            if msgs:
                self._remember(addr)
                for m in msgs:
                    if self._tlog is not None:
                        self._tlog.write(m.get_msgbuf(), self._wall_clock())
                    out.append((addr, m))
        self.counters.frames_in += len(out)
        self.counters.bad_in += bad_total
        return out, bad_total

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
        frame = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self.counters.frames_out += 1
        if self._tlog is not None:
            self._tlog.write(frame, self._wall_clock())
        return frame

    def destinations(self) -> list[Address]:
        out = [self.destination] if self.destination is not None else []
        out.extend(self.peers)
        return out

    def send(self, msg: mavlink2.MAVLink_message, to: list[Address] | None = None) -> None:
        """Send to the given addresses, or to every destination of this link."""
        targets = self.destinations() if to is None else to
        if not targets:
            return
        frame = self.pack(msg)
        for addr in targets:
            try:
                self._sock.sendto(frame, addr)
                self.counters.datagrams_out += 1
            except OSError:   # full buffer, unreachable: a lost datagram, as on a radio link
                self.counters.send_errors += 1

    def close(self) -> None:
        self._sock.close()


class MavlinkBridge:
    """The runtime Port for MAVLink: links + node. See the module docstring."""

    def __init__(
        self,
        node: MavlinkNode,
        links: list[UdpLink],
        *,
        tlog: TlogWriter | None = None,
    ) -> None:
        names = [link.name for link in links]
        if len(set(names)) != len(names):
            raise ValueError(f"link names must be unique, got {names}")
        missing = set(node.links) ^ set(names)
        if missing:
            raise ValueError(f"node and links disagree on links: {sorted(missing)}")
        self.node = node
        self.links = {link.name: link for link in links}
        self._tlog = tlog
        self._event_cursor = 0          # where this bridge is in the vehicle's event log
        self._selector = selectors.DefaultSelector()
        for link in links:
            self._selector.register(link.fileno(), selectors.EVENT_READ, link)

    @classmethod
    def open(
        cls,
        vehicle,
        ctx,
        plans: list[LinkPlan],
        *,
        tlog: TlogWriter | None = None,
        messages: MessageCache | None = None,
    ) -> MavlinkBridge:
        """Bind every planned link (closing those already open if one fails).
        ``messages``: share encoded messages with the zenoh mirror (see MessageCache)."""
        links: list[UdpLink] = []
        try:
            for plan in plans:
                links.append(UdpLink(plan, sysid=ctx.sysid, compid=ctx.compid, tlog=tlog))
        except OSError:
            for link in links:
                link.close()
            raise
        node = MavlinkNode(vehicle, ctx, {p.name: p.rates_hz for p in plans}, messages=messages)
        return cls(node, links, tlog=tlog)

    # ---- Port ----------------------------------------------------------------

    def deadline(self) -> float | None:
        return self.node.deadline()

    def on_timer(self, vehicle) -> None:
        # (while the runtime catches up it polls every control step, so input
        # does not wait for the backlog)
        now = vehicle.time_s
        self._send_events(vehicle)
        self._deliver(self.node.on_timer(now, vehicle.snapshot()))

    def poll(self, vehicle, timeout_s: float) -> bool:
        if not self._receive(vehicle, timeout_s):
            return False
        self._send_events(vehicle)
        return True

    def _send_events(self, vehicle) -> None:
        events, self._event_cursor = vehicle.events_since(self._event_cursor)
        if events:
            self._deliver(self.node.events(events))

    def _receive(self, vehicle, timeout_s: float) -> bool:
        try:
            ready = self._selector.select(max(0.0, timeout_s))
        except InterruptedError:
            return False
        for key, _ in ready:
            link: UdpLink = key.data
            messages, bad = link.receive()
            if bad:
                self.node.note_bad_frames(bad)
            for addr, msg in messages:
                self._deliver(self.node.handle(msg, vehicle.time_s, Peer(link.name, addr)))
        return bool(ready)

    def close(self) -> None:
        self._selector.close()
        for link in self.links.values():
            link.close()
        if self._tlog is not None:
            self._tlog.close()

    # ---- delivery ------------------------------------------------------------

    def _deliver(self, outgoing: list[Outgoing]) -> None:
        for item in outgoing:
            to = item.to
            if isinstance(to, Peer):
                link = self.links.get(to.link)
                if link is not None:
                    link.send(item.message, [to.address])
            elif isinstance(to, OnLink):
                link = self.links.get(to.link)
                if link is not None:
                    link.send(item.message)
            else:
                for link in self.links.values():
                    link.send(item.message)

    def summary(self) -> str:
        c = self.node.counters
        out = sum(link.counters.frames_out for link in self.links.values())
        dropped = sum(link.counters.send_errors for link in self.links.values())
        foreign = sum(link.counters.foreign_in for link in self.links.values())
        return (
            f"mavlink in={c.received} bad={c.bad_frames} unknown={c.unknown_messages} foreign={foreign} "
            f"out={out} send_errors={dropped} "
            f"commands={self.node.commands.counters.received} setpoints={self.node.offboard.counters.accepted} "
            f"setpoints_rejected={self.node.offboard.counters.rejected}"
        )
