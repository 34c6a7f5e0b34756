"""The vehicle's MAVLink endpoint, sans-I/O: every service behind one handle().

``MavlinkNode`` owns no socket and reads no clock. The link layer gives it
each decoded message with the simulated time and the peer it came from, and
delivers whatever comes back according to ``Outgoing.to``:

* a :class:`Peer` -- that peer only (a command's ACK goes to its sender);
* :class:`OnLink` -- every destination of one link (that link's streams);
* ``EVERYONE`` -- every destination of every link (STATUSTEXT, changed parameters).

Each link has its own :class:`StreamScheduler` (PX4's per-instance rates:
"normal" for a ground station link, "onboard" for the API link), so
SET_MESSAGE_INTERVAL on one link leaves the others alone. In a swarm worker a
link may instead follow a :class:`~gcs_bridge.mavlink.telemetry.SharedSchedule`
that many vehicles share: its streams are then sent by the swarm's batch
encoder, not by ``on_timer``, until a client changes one of its rates and the
link continues on a copy of its own.

With MAVLink 2 signing on (:mod:`gcs_bridge.mavlink.signing`) the links hand
``handle`` only frames signed with the vehicle's key, plus PX4's unsigned
allow-list (HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE, COLLISION). A message's
pymavlink ``get_signed()`` says which: True only for a verified signature.
``node.signing.vouches_for(msg)`` is the test a service that must trust its
sender uses (the GCS link-loss failsafe: an unsigned HEARTBEAT never counts as
a ground station while signing is on).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.commands import CommandService
from gcs_bridge.mavlink.component_messages import MAVLINK_MSG_ID_COMPONENT_INFORMATION, MAVLINK_MSG_ID_COMPONENT_METADATA
from gcs_bridge.mavlink.component_metadata import metadata_for
from gcs_bridge.mavlink.events import EventSender, decode_unknown
from gcs_bridge.mavlink.ftp import FtpService
from gcs_bridge.mavlink.health_events import HealthReporter
from gcs_bridge.mavlink.gcs_link import GcsLinkMonitor
from gcs_bridge.mavlink.intake import DropCounts, DropReason, DropTotals
from gcs_bridge.mavlink.mission import HANDLED as _MISSION_MESSAGES, MissionService
from gcs_bridge.mavlink.home_frame import HomeFrame
from gcs_bridge.mavlink.mission_start import MissionStartCommand
from gcs_bridge.mavlink.flyview import FlyViewCommands, OrbitStatusStream
from gcs_bridge.mavlink.manual import ManualControlService
from gcs_bridge.mavlink.offboard import OffboardService
from gcs_bridge.mavlink.outbox import EVERYONE, Outgoing, StatusTextEncoder, VehicleAPI
from gcs_bridge.mavlink.params import ParamService
from gcs_bridge.mavlink.setup_signing import SetupSigningService
from gcs_bridge.mavlink.signing import Signing
from gcs_bridge.mavlink.plan_geometry import PlanGeometry
from gcs_bridge.mavlink.telemetry import CommStats, MessageCache, SharedSchedule, StreamScheduler, TelemetryContext
from vehicle.interface import CommandResult, Event, Result, Snapshot


@dataclass(frozen=True, slots=True)
class Peer:
    """A remote endpoint of one link: where a reply goes."""

    link: str
    address: tuple[str, int]


@dataclass(frozen=True, slots=True)
class OnLink:
    """Every destination of one link (its fixed destination and its peers)."""

    link: str


@dataclass(slots=True)
class NodeCounters:
    received: int = 0          # decoded frames
    bad_frames: int = 0        # bad CRC, bad prefix, truncated, undecodable
    unknown_messages: int = 0  # valid frames of messages this dialect does not know
    unhandled: int = 0         # known messages no service uses (their HEARTBEATs, ...)
    sent: int = 0              # messages handed out (before fan-out to peers)
    signing_rejected: int = 0  # unsigned, wrong-key or replayed frames the links cut out (signing on)

    @property
    def errors(self) -> int:
        return self.bad_frames + self.unknown_messages + self.signing_rejected


class LinkState:
    """Per-link state the services see through commands.LinkStreams: the link's
    own stream scheduler, or (``shared``) a schedule it shares with other vehicles."""

    __slots__ = ("_node", "name", "_own", "shared")

    def __init__(self, node: MavlinkNode, name: str, rates_hz: Mapping[str, float],
                 shared: SharedSchedule | None = None) -> None:
        self._node = node
        self.name = name
        self._own: StreamScheduler | None = StreamScheduler(rates_hz) if shared is None else None
        self.shared = shared

    @property
    def streams(self) -> StreamScheduler:
        """The scheduler this link follows (read it; change rates with set_interval)."""
        own = self._own
        return own if own is not None else self.shared.streams   # type: ignore[union-attr]

    def set_interval(self, name_or_msgid: str | int, hz: float, now_s: float = 0.0) -> bool:
        """StreamScheduler.set_interval for this link alone: a link on a shared
        schedule first leaves it (if the change is valid)."""
        if self._own is not None:
            return self._own.set_interval(name_or_msgid, hz, now_s)
        assert self.shared is not None
        if not self.shared.streams.copy().set_interval(name_or_msgid, hz, now_s):
            return False                     # refused: nothing changes, the link stays shared
        self._own, self.shared = self.shared.leave(), None
        return self._own.set_interval(name_or_msgid, hz, now_s)

    def cap_rates(self, max_hz: float, now_s: float = 0.0) -> None:
        """StreamScheduler.cap_rates for this link alone (a shared schedule already
        under this cap stays shared)."""
        if self._own is None:
            assert self.shared is not None
            if self.shared.streams.max_rate_hz == max_hz:
                return
            self._own, self.shared = self.shared.leave(), None
        self._own.cap_rates(max_hz, now_s)

    def encode_now(self, name: str) -> mavlink2.MAVLink_message:
        node = self._node
        return node.messages.encode(name, node.vehicle.snapshot(), node.comm_stats())


# Messages each service consumes; the rest are counted as unhandled.
_COMMAND_TYPES = {"COMMAND_LONG", "COMMAND_INT", "SET_MODE"}
_PARAM_TYPES = {"PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"}
_OFFBOARD_TYPES = {"SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET"}
_MISSION_TYPES = _MISSION_MESSAGES


class MavlinkNode:
    def __init__(
        self,
        vehicle: VehicleAPI,
        ctx: TelemetryContext,
        links: Mapping[str, Mapping[str, float]],
        *,
        param_burst: int = 5,
        param_period_s: float = 0.002,
        messages: MessageCache | None = None,
        shared: Mapping[str, SharedSchedule] | None = None,
        drops: DropCounts | DropTotals | None = None,
        signing: Signing | None = None,
    ) -> None:
        """``signing``: the vehicle's MAVLink 2 signing state, which its links
        share (SETUP_SIGNING changes it). ``messages``: a cache shared with the vehicle's other senders (the zenoh
        mirror), built on this same ``ctx``; by default the node has its own.
        ``shared``: per link name, a schedule shared with other vehicles (whose
        streams someone else sends; see the module docstring).
        ``drops``: what the vehicle's links dropped before decoding (intake), for SYS_STATUS."""
        if messages is not None and messages.ctx != ctx:
            raise ValueError("the shared MessageCache must be built on the node's TelemetryContext")
        self.vehicle = vehicle
        self.ctx = ctx
        self.messages = MessageCache(ctx) if messages is None else messages
        self.texts = StatusTextEncoder()
        shared = shared or {}
        self.links: dict[str, LinkState] = {name: LinkState(self, name, rates, shared.get(name))
                                            for name, rates in links.items()}
        self.commands = CommandService(vehicle, ctx, self.texts)
        self.params = ParamService(vehicle, ctx, self.texts, burst=param_burst, period_s=param_period_s)
        self.offboard = OffboardService(vehicle, ctx, self.texts)
        self.manual = ManualControlService(vehicle, ctx, self.texts)
        self.flyview = FlyViewCommands(self.commands, ctx, vehicle)
        self.orbit_status = OrbitStatusStream(ctx)
        self.mission = MissionService(ctx, self.texts, getattr(vehicle, "plans", None))   # the vehicle's own plans
        self.plan_geometry = PlanGeometry(vehicle, ctx, getattr(vehicle, "plans", None), self.texts)
        self.plan_geometry.sync()              # plans the vehicle already holds
        self.commands.register(mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT,
                               lambda args, now_s, sender, link: self.mission.set_current_command(args.p(1)))
        self.mission_start = MissionStartCommand(self.commands)
        modes = getattr(vehicle, "modes", None)
        if modes is not None:                   # the executor flies in NED from this home
            modes.mission.set_local_frame(HomeFrame(ctx))
        # component metadata (QGC's parameter descriptions): built once per parameter set, shared by a swarm
        metadata = metadata_for(vehicle.params.definitions())
        self.ftp = FtpService(ctx, metadata.files)
        self.commands.register_message(MAVLINK_MSG_ID_COMPONENT_METADATA,
                                       lambda now_s: metadata.component_metadata(int(now_s * 1000)))
        self.commands.register_message(MAVLINK_MSG_ID_COMPONENT_INFORMATION,
                                       lambda now_s: metadata.component_information(int(now_s * 1000)))
        # PX4's events: the health and arming checks report (QGC's arming panel, MAVSDK's Events plugin)
        self.event_sender = EventSender(ctx.sysid, ctx.compid)
        self.health_report = HealthReporter(self.event_sender)
        self.commands.register(mavlink2.MAV_CMD_RUN_PREARM_CHECKS, self._run_prearm_checks)
        self.signing = Signing() if signing is None else signing
        self.setup_signing = SetupSigningService(self.signing, ctx.sysid, ctx.compid, self.texts)
        self.gcs_link = GcsLinkMonitor(vehicle, vouches_for=self.signing.vouches_for)
        self.counters = NodeCounters()
        self.drops = DropCounts() if drops is None else drops

    def cap_stream_rates(self, max_hz: float, now_s: float = 0.0) -> None:
        """Cap every stream of every link at ``max_hz`` (StreamScheduler.cap_rates)."""
        for link in self.links.values():
            link.cap_rates(max_hz, now_s)

    # ---- link health, as SYS_STATUS reports it ------------------------------

    def note_bad_frames(self, n: int = 1) -> None:
        """The link layer found bytes it could not use (e.g. a truncated frame)."""
        self.counters.bad_frames += n

    def note_rejected_frames(self, n: int) -> None:
        """The links cut out frames that signing rejects (SYS_STATUS counts them as errors)."""
        self.counters.signing_rejected += n

    def comm_stats(self) -> CommStats:
        return CommStats.from_counts(*self.comm_counts())

    def comm_counts(self) -> tuple[int, int, int, tuple[int, int, int, int]]:
        """CommStats.from_counts's arguments: errors (corrupted, unknown or
        rejected by signing, before or after the decode), frames handled,
        everything dropped, and
        errors_count1..4 (bad CRC, shed by the input bound, kernel socket drops,
        rejected by the links' frame filter)."""
        c, d = self.counters, self.drops
        errors = c.errors + d.corrupted + d[DropReason.UNKNOWN_MESSAGE] + d[DropReason.REJECTED]
        return errors, c.received, c.errors + d.dropped, (
            d[DropReason.BAD_CRC], d[DropReason.SHED], d[DropReason.KERNEL], d[DropReason.REJECTED])

    # ---- input ----------------------------------------------------------------

    def handle(self, msg: mavlink2.MAVLink_message, now_s: float, peer: Peer) -> list[Outgoing]:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counters.bad_frames += 1
            return []
        if kind.startswith("UNKNOWN_") and (decoded := decode_unknown(msg)) is not None:
            msg, kind = decoded, decoded.get_type()     # REQUEST_EVENT (not in pymavlink's common)
        if kind.startswith("UNKNOWN_"):
            self.counters.unknown_messages += 1
            return []
        self.counters.received += 1
        if kind in _COMMAND_TYPES:
            out = self.commands.handle(msg, now_s, peer, self.links[peer.link])
        elif kind in _OFFBOARD_TYPES:
            out = self.offboard.handle(msg, now_s, peer)
        elif kind == "MANUAL_CONTROL":
            out = self.manual.handle(msg, now_s, peer)
        elif kind in _PARAM_TYPES:
            out = self.params.handle(msg, now_s, peer)
        elif kind in _MISSION_TYPES:
            out = self.mission.handle(msg, now_s, peer)
            out += self.plan_geometry.sync()   # a fence or rally plan the vehicle must use now
        elif kind == "FILE_TRANSFER_PROTOCOL":
            out = self.ftp.handle(msg, now_s, peer)
        elif kind == "HEARTBEAT":
            out = self.gcs_link.handle(msg, now_s, peer)
        elif kind == "TIMESYNC":
            out = self._timesync(msg, now_s, peer)
        elif kind == "REQUEST_EVENT":
            out = [Outgoing(m, OnLink(peer.link)) for m in self.event_sender.handle(msg, now_s)]
        elif kind == "SETUP_SIGNING":
            out = self.setup_signing.handle(msg, now_s, peer, self.vehicle.snapshot().armed)
        else:
            self.counters.unhandled += 1
            out = []
        self.counters.sent += len(out)
        return out

    def _run_prearm_checks(self, args, now_s: float, sender, link) -> tuple[list[Outgoing], CommandResult]:
        """MAV_CMD_RUN_PREARM_CHECKS: send the health and arming checks report again."""
        self.health_report.request()
        return [], CommandResult(Result.ACCEPTED)

    def _timesync(self, msg, now_s: float, peer: Peer) -> list[Outgoing]:
        """Answer a TIMESYNC request (tc1 == 0) with our (simulated) clock in ns."""
        if msg.tc1 != 0:
            return []
        return [Outgoing(mavlink2.MAVLink_timesync_message(int(round(now_s * 1e9)), msg.ts1), peer)]

    # ---- timers ---------------------------------------------------------------

    def deadline(self) -> float | None:
        """The next instant this node's on_timer has work (streams on a shared
        schedule are not this node's to send)."""
        times = [link.streams.deadline() for link in self.links.values() if link.shared is None]
        times += [self.params.deadline(), self.offboard.deadline(), self.mission.deadline(), self.manual.deadline(),
                  self.orbit_status.deadline(), self.ftp.deadline()]
        times.append(self.gcs_link.deadline())
        times += [self.event_sender.deadline(), self.health_report.deadline()]
        return min((t for t in times if t is not None), default=None)

    def on_timer(self, now_s: float, snapshot: Snapshot) -> list[Outgoing]:
        """Everything due at now_s; all streams from the one snapshot (those of
        links on a shared schedule excepted)."""
        # the events first: with or without a swarm's batch encoder they then precede the streams alike
        out = [Outgoing(m, EVERYONE) for m in self.health_report.update(snapshot.checks, snapshot.health, now_s)]
        out.extend(Outgoing(m, EVERYONE) for m in self.event_sender.on_timer(now_s))
        comm: CommStats | None = None
        for link in self.links.values():
            if link.shared is not None:
                continue
            due = link.streams.due(now_s)
            if due:
                if comm is None:
                    comm = self.comm_stats()
                encode = self.messages.encode
                out.extend(Outgoing(encode(name, snapshot, comm), OnLink(link.name)) for name in due)
        out.extend(self.params.on_timer(now_s))
        out.extend(self.offboard.on_timer(now_s))
        out.extend(self.manual.on_timer(now_s))
        out.extend(self.mission.track(snapshot.mission))
        out.extend(self.mission.on_timer(now_s))
        out.extend(self.orbit_status.on_timer(now_s, snapshot))
        out.extend(self.ftp.on_timer(now_s))
        out.extend(self.gcs_link.on_timer(now_s))
        self.counters.sent += len(out)
        return out

    def events(self, events: list[Event]) -> list[Outgoing]:
        """Vehicle events -> STATUSTEXT for every client."""
        out = [Outgoing(m, EVERYONE) for e in events for m in self.texts.encode(e.severity, e.text)]
        self.counters.sent += len(out)
        return out
