"""The MAVLink mission protocol for mission, geofence and rally plans. Sans-I/O.

What a ground station sees is PX4's mission manager (mavlink_mission.cpp):

* Upload: MISSION_COUNT -> MISSION_REQUEST_INT 0..n-1 -> MISSION_ITEM_INT ->
  MISSION_ACK. Download: MISSION_REQUEST_LIST -> MISSION_COUNT -> the GCS's
  MISSION_REQUEST_INT -> MISSION_ITEM_INT ... -> its MISSION_ACK.
  MISSION_CLEAR_ALL (MAV_MISSION_TYPE_ALL clears all three), MISSION_SET_CURRENT
  and MAV_CMD_DO_SET_MISSION_CURRENT (via :meth:`MissionService.set_current_command`).
* Legacy float messages as PX4 takes them: a MISSION_REQUEST or MISSION_ITEM
  switches the transfer to MISSION_ITEM/MISSION_REQUEST (float lat/lon); an
  ACK UNSUPPORTED to our request flips between the two.
* One transfer at a time per vehicle. The vehicle re-requests the item it waits
  for every RETRY_S; a repeated COUNT before item 0 is a retry; an out-of-order
  item is ignored and the expected one re-requested; a COUNT from another GCS
  (another address, system or component) gets MISSION_ACK ERROR and PX4's
  "WPM: IGN MISSION_COUNT: Busy" while the transfer goes on. TIMEOUT_S after
  the partner's last message the transfer is abandoned with PX4's "Operation
  timeout" (and, for an upload, MISSION_ACK OPERATION_CANCELLED, so the GCS
  does not wait for its own timeout).
* Errors, each with its MAV_MISSION_RESULT: NO_SPACE above MAX_ITEMS (500
  mission items, 64 fence items, 32 rally points: vehicle.plan), UNSUPPORTED_FRAME
  (frames other than GLOBAL, GLOBAL_RELATIVE_ALT, their _INT forms, and
  MISSION for items without a position), INVALID_PARAM1/5/6/7 (NaN or out of
  range where a number is needed, e.g. latitude beyond +-90), UNSUPPORTED for
  a command PX4 refuses to store, ERROR for a fence or rally item in a mission
  (PX4) and a polygon of fewer than 3 vertices. Beyond PX4, a fence plan
  takes only fence items and a rally plan only rally points (UNSUPPORTED).
  Any error ends the upload and the previous plan stays as it was: items are
  collected here and the vehicle's PlanStore is replaced only when all are in.
* Items PX4 stores without flying them here (camera, gimbal, ROI, ...) are
  stored and download back unchanged. The frame downloads in the variant of
  the request (GLOBAL_RELATIVE_ALT_INT for MISSION_REQUEST_INT, as PX4 does).

Clocks. The transfer timers wait on a peer, so they count wall time: a vehicle
at --speed 20 must not give up on a GCS that answers at its own pace. The
service is given that clock (``wall_clock``, seconds, monotonic; the link layer
or a test provides it) and reads it in handle/on_timer; RETRY_S and TIMEOUT_S
are wall seconds. ``now_s`` is simulated time, as for every service:
MISSION_CURRENT goes to every client on each change of the mission or its
current item, and streams at CURRENT_RATE_HZ of simulated time while there is
a mission (this service sends it itself, as PX4's mission manager does, since
the swarm's batch encoders have no plan columns). The mission state and the
items reached are the executor's (``Snapshot.mission``, handed to
:meth:`MissionService.track`): a MISSION_ITEM_REACHED per item reached, the
last one repeated on the next REACHED_REPEATS ticks as PX4 does. ``deadline()``
is in simulated time too (the runtime's timers are); for a wall timer it is the
wall time left scaled by the simulated-per-wall rate observed across calls, and
``on_timer`` checks the wall clock, so an early wake-up only re-arms.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.outbox import EVERYONE, Outgoing, StatusTextEncoder, addressed_to_us
from gcs_bridge.mavlink.telemetry import TelemetryContext
from gcs_bridge.mavlink.wallclock import WallTimers
from vehicle.interface import CommandResult, MissionProgress, Result, Severity
from vehicle.geofence import FenceError, fence_from_items
from vehicle.plan import MAX_ITEMS, AltitudeReference, GeoPoint, Plan, PlanItem, PlanKind, PlanStore

M = mavlink2

RETRY_S = 0.25          # wall: PX4's MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT
TIMEOUT_S = 5.0         # wall: PX4's MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT
CURRENT_RATE_HZ = 1.0   # simulated: MISSION_CURRENT stream
REACHED_REPEATS = 2     # the last MISSION_ITEM_REACHED again on this many MISSION_CURRENT ticks (PX4)

HANDLED = frozenset({
    "MISSION_REQUEST_LIST", "MISSION_CLEAR_ALL", "MISSION_COUNT", "MISSION_REQUEST", "MISSION_REQUEST_INT",
    "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_ACK", "MISSION_SET_CURRENT",
})

_GLOBAL_FRAMES = {
    M.MAV_FRAME_GLOBAL: AltitudeReference.AMSL,
    M.MAV_FRAME_GLOBAL_INT: AltitudeReference.AMSL,
    M.MAV_FRAME_GLOBAL_RELATIVE_ALT: AltitudeReference.ABOVE_HOME,
    M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: AltitudeReference.ABOVE_HOME,
}
# (reference, int mode) -> the frame a download reports
_FRAME_OUT = {
    (AltitudeReference.AMSL, True): M.MAV_FRAME_GLOBAL_INT,
    (AltitudeReference.AMSL, False): M.MAV_FRAME_GLOBAL,
    (AltitudeReference.ABOVE_HOME, True): M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    (AltitudeReference.ABOVE_HOME, False): M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
}

_FENCE_VERTEX = {M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION}
_FENCE_CIRCLE = {M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION}
_FENCE_COMMANDS = _FENCE_VERTEX | _FENCE_CIRCLE | {M.MAV_CMD_NAV_FENCE_RETURN_POINT}
_ROI = {M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI}

# Commands PX4's parse_mavlink_mission_item stores with a position ...
_POSITIONAL_COMMANDS = frozenset({
    M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_LAND,
    M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LOITER_TO_ALT, M.MAV_CMD_DO_SET_ROI_LOCATION,
    M.MAV_CMD_NAV_VTOL_TAKEOFF, M.MAV_CMD_NAV_VTOL_LAND, M.MAV_CMD_CONDITION_GATE, M.MAV_CMD_NAV_RALLY_POINT,
}) | _FENCE_COMMANDS | _ROI
# ... and without one (frame MISSION).
_NON_POSITIONAL_COMMANDS = frozenset({
    M.MAV_CMD_DO_JUMP, M.MAV_CMD_DO_WINCH, M.MAV_CMD_DO_GRIPPER, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_DO_SET_HOME,
    M.MAV_CMD_DO_LAND_START, M.MAV_CMD_DO_TRIGGER_CONTROL, M.MAV_CMD_DO_DIGICAM_CONTROL,
    M.MAV_CMD_DO_MOUNT_CONFIGURE, M.MAV_CMD_DO_MOUNT_CONTROL, M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
    M.MAV_CMD_SET_CAMERA_FOCUS, M.MAV_CMD_SET_CAMERA_ZOOM, M.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
    M.MAV_CMD_IMAGE_START_CAPTURE, M.MAV_CMD_IMAGE_STOP_CAPTURE, M.MAV_CMD_VIDEO_START_CAPTURE,
    M.MAV_CMD_VIDEO_STOP_CAPTURE, M.MAV_CMD_DO_CONTROL_VIDEO, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
    M.MAV_CMD_OBLIQUE_SURVEY, M.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, M.MAV_CMD_SET_CAMERA_MODE,
    M.MAV_CMD_SET_CAMERA_SOURCE, M.MAV_CMD_DO_VTOL_TRANSITION, M.MAV_CMD_NAV_DELAY,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET, M.MAV_CMD_DO_SET_ROI_NONE,
    M.MAV_CMD_CONDITION_DELAY, M.MAV_CMD_CONDITION_DISTANCE, M.MAV_CMD_DO_SET_ACTUATOR,
}) | _ROI


class ItemRejected(Exception):
    """A MISSION_ITEM the vehicle will not store: its MAV_MISSION_RESULT and why."""

    def __init__(self, result: int, reason: str) -> None:
        super().__init__(reason)
        self.result = result
        self.reason = reason


def item_from_message(msg: mavlink2.MAVLink_message, kind: PlanKind) -> PlanItem:
    """MISSION_ITEM_INT / MISSION_ITEM -> a PlanItem, or ItemRejected (PX4's checks first)."""
    is_int = msg.get_type() == "MISSION_ITEM_INT"
    command, frame = msg.command, msg.frame
    params = (msg.param1, msg.param2, msg.param3, msg.param4)
    if frame in _GLOBAL_FRAMES:
        if command not in _POSITIONAL_COMMANDS:
            raise ItemRejected(M.MAV_MISSION_UNSUPPORTED, f"command {command} not supported")
        if command in _ROI and int(_finite_or(msg.param1, -1)) not in (M.MAV_ROI_LOCATION, M.MAV_ROI_NONE):
            raise ItemRejected(M.MAV_MISSION_INVALID_PARAM1, f"ROI mode {msg.param1} not supported here")
        lat = msg.x * 1e-7 if is_int else float(msg.x)
        lon = msg.y * 1e-7 if is_int else float(msg.y)
        if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
            raise ItemRejected(M.MAV_MISSION_INVALID_PARAM5_X, f"latitude {lat} is not within -90..90")
        if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
            raise ItemRejected(M.MAV_MISSION_INVALID_PARAM6_Y, f"longitude {lon} is not within -180..180")
        if not math.isfinite(msg.z):
            raise ItemRejected(M.MAV_MISSION_INVALID_PARAM7, f"altitude {msg.z} is not a number")
        position = GeoPoint(lat, lon, float(msg.z), _GLOBAL_FRAMES[frame])
        item = PlanItem(command, params, position, autocontinue=bool(msg.autocontinue))
    elif frame == M.MAV_FRAME_MISSION:
        if command not in _NON_POSITIONAL_COMMANDS:
            raise ItemRejected(M.MAV_MISSION_UNSUPPORTED, f"command {command} not supported")
        if command in _ROI and int(_finite_or(msg.param1, -1)) not in (
                M.MAV_ROI_NONE, M.MAV_ROI_WPNEXT, M.MAV_ROI_WPINDEX):
            raise ItemRejected(M.MAV_MISSION_INVALID_PARAM1, f"ROI mode {msg.param1} not supported here")
        extra = (float(msg.x), float(msg.y), float(msg.z))
        item = PlanItem(command, params, None, extra, bool(msg.autocontinue))
    else:
        raise ItemRejected(M.MAV_MISSION_UNSUPPORTED_FRAME, f"frame {frame} not supported")
    _check_kind(item, kind)
    return item


def _finite_or(x: float, default: float) -> float:
    return x if math.isfinite(x) else default


def _check_kind(item: PlanItem, kind: PlanKind) -> None:
    command = item.command
    if kind == PlanKind.MISSION:
        if command in _FENCE_COMMANDS or command == M.MAV_CMD_NAV_RALLY_POINT:
            raise ItemRejected(M.MAV_MISSION_ERROR, f"command {command} belongs in a fence or rally plan")
    elif kind == PlanKind.FENCE:
        if command not in _FENCE_COMMANDS:
            raise ItemRejected(M.MAV_MISSION_UNSUPPORTED, f"command {command} is not a fence item")
        p1 = item.params[0]
        if command in _FENCE_VERTEX and not (math.isfinite(p1) and int(p1 + 0.5) >= 3):
            raise ItemRejected(M.MAV_MISSION_ERROR, "Fence: too few vertices")
        if command in _FENCE_CIRCLE and not (math.isfinite(p1) and p1 > 0.0):
            raise ItemRejected(M.MAV_MISSION_INVALID_PARAM1, f"fence circle radius {p1} must be positive")
    elif command != M.MAV_CMD_NAV_RALLY_POINT:
        raise ItemRejected(M.MAV_MISSION_UNSUPPORTED, f"command {command} is not a rally point")


def item_message(item: PlanItem, seq: int, kind: PlanKind, int_mode: bool, current: bool,
                 target: tuple[int, int]) -> mavlink2.MAVLink_message:
    """A stored item as MISSION_ITEM_INT (int_mode) or MISSION_ITEM."""
    p = item.position
    if p is None:
        frame = M.MAV_FRAME_MISSION
        x, y, z = item.extra
        if int_mode:
            x, y = int(round(x)), int(round(y))
    else:
        frame = _FRAME_OUT[(p.alt_ref, int_mode)]
        if int_mode:
            x, y = int(round(p.lat_deg * 1e7)), int(round(p.lon_deg * 1e7))
        else:
            x, y = p.lat_deg, p.lon_deg
        z = p.alt_m
    cls = M.MAVLink_mission_item_int_message if int_mode else M.MAVLink_mission_item_message
    return cls(target[0], target[1], seq, frame, item.command, int(current), int(item.autocontinue),
               *item.params, x, y, z, int(kind))


@dataclass(frozen=True, slots=True)
class Partner:
    """Who a transfer is with: the address it came from and its MAVLink ids."""

    peer: Hashable
    sysid: int
    compid: int


@dataclass(slots=True)
class _Transfer:
    upload: bool
    partner: Partner
    kind: PlanKind
    count: int
    int_mode: bool
    last_recv_wall: float
    last_sent_wall: float
    seq: int = 0                          # upload: next item expected; download: next item to send
    items: list[PlanItem] = field(default_factory=list)
    current_seq: int = 0
    plan: Plan | None = None              # download: the plan as it was when the list was asked for


@dataclass(slots=True)
class MissionCounters:
    requests: int = 0
    wrong_target: int = 0
    uploads: int = 0          # completed
    downloads: int = 0        # completed
    rejected: int = 0         # uploads ended by an error
    retries: int = 0          # re-requests the vehicle sent
    timeouts: int = 0
    busy: int = 0             # messages refused because another transfer was running


class MissionService:
    """One vehicle's mission manager. ``plans``: the vehicle's PlanStore (its own
    memory); ``wall_clock``: the clock the transfer timers count (see module doc)."""

    def __init__(self, ctx: TelemetryContext, texts: StatusTextEncoder, plans: PlanStore | None = None, *,
                 wall_clock: Callable[[], float] = time.monotonic) -> None:
        self._ctx = ctx
        self._texts = texts
        self.plans = plans if plans is not None else PlanStore()
        self._clock = WallTimers(wall_clock)    # the transfer timers' wall time, as simulated deadlines
        self._transfer: _Transfer | None = None
        self._last_upload: tuple[Partner, int, PlanKind] | None = None   # for a repeated last item
        self._next_current_s = 0.0
        self.counters = MissionCounters()
        self._progress: MissionProgress | None = None    # the executor's, from the latest snapshot
        self._reached_repeats = 0     # PX4 repeats the last MISSION_ITEM_REACHED on its slow ticks (lossy links)

    # ---- helpers -----------------------------------------------------------

    def _observe(self, now_s: float) -> float:
        return self._clock.observe(now_s)

    def _say(self, text: str, severity: Severity = Severity.CRITICAL) -> list[Outgoing]:
        return [Outgoing(m, EVERYONE) for m in self._texts.encode(severity, text)]

    def _ack(self, to: Partner, result: int, kind: int) -> Outgoing:
        return Outgoing(M.MAVLink_mission_ack_message(to.sysid, to.compid, result, kind), to.peer)

    def _request(self, t: _Transfer, wall: float) -> Outgoing:
        t.last_sent_wall = wall
        cls = M.MAVLink_mission_request_int_message if t.int_mode else M.MAVLink_mission_request_message
        return Outgoing(cls(t.partner.sysid, t.partner.compid, t.seq, int(t.kind)), t.partner.peer)

    def mission_current(self) -> mavlink2.MAVLink_mission_current_message:
        mission = self.plans.get(PlanKind.MISSION)
        total = len(mission.items) if mission.items else 0xFFFF     # PX4: UINT16_MAX for "no mission"
        p = self._progress
        if p is None or p.total != len(mission.items):      # no snapshot since the plan changed
            state = M.MISSION_STATE_NOT_STARTED if mission.items else M.MISSION_STATE_NO_MISSION
            mode = 0                                        # unknown
        else:
            state = int(p.state)
            mode = 1 if p.in_mission_mode else 2            # MISSION_CURRENT.mission_mode: in / suspended
        return M.MAVLink_mission_current_message(mission.current_seq, total, state, mode)

    def track(self, progress: MissionProgress) -> list[Outgoing]:
        """The executor's progress from a snapshot: MISSION_ITEM_REACHED for each item
        reached since the last look, MISSION_CURRENT when the item or the state changed
        (PX4's mission manager sends both on every mission_result update)."""
        before = self._progress
        self._progress = progress
        if before is None:
            return []
        out: list[Outgoing] = []
        new = progress.reached_count - before.reached_count
        if new > 0:
            out += [Outgoing(M.MAVLink_mission_item_reached_message(seq), EVERYONE)
                    for seq in progress.reached[-new:]]
            self._reached_repeats = REACHED_REPEATS
        if (before.current_seq, before.state, before.in_mission_mode) != (
                progress.current_seq, progress.state, progress.in_mission_mode) or new > 0:
            out.append(Outgoing(self.mission_current(), EVERYONE))
        return out

    # ---- sans-I/O interface -------------------------------------------------

    def handle(self, msg: mavlink2.MAVLink_message, now_s: float, sender: Hashable) -> list[Outgoing]:
        kind = msg.get_type()
        if kind not in HANDLED:
            return []
        if not addressed_to_us(msg, self._ctx.sysid, self._ctx.compid) and not (
                msg.target_system == self._ctx.sysid and msg.target_component == M.MAV_COMP_ID_MISSIONPLANNER):
            self.counters.wrong_target += 1
            return []
        self.counters.requests += 1
        wall = self._observe(now_s)
        partner = Partner(sender, msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "MISSION_SET_CURRENT":
            return self._set_current_message(msg)
        mission_type = getattr(msg, "mission_type", M.MAV_MISSION_TYPE_MISSION)
        if kind == "MISSION_CLEAR_ALL":
            return self._clear_all(partner, mission_type)
        if mission_type not in (0, 1, 2):
            return [self._ack(partner, M.MAV_MISSION_INVALID, mission_type)]
        plan_kind = PlanKind(mission_type)
        if kind == "MISSION_COUNT":
            return self._count(partner, plan_kind, msg.count, wall)
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            return self._item(partner, plan_kind, msg, wall)
        if kind == "MISSION_REQUEST_LIST":
            return self._request_list(partner, plan_kind, wall)
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            return self._item_request(partner, plan_kind, msg.seq, kind == "MISSION_REQUEST_INT", wall)
        return self._mission_ack(partner, plan_kind, msg.type, wall)

    # upload ------------------------------------------------------------------

    def _count(self, partner: Partner, kind: PlanKind, count: int, wall: float) -> list[Outgoing]:
        t = self._transfer
        if t is not None:
            if not t.upload or t.partner != partner:
                self.counters.busy += 1
                return [self._ack(partner, M.MAV_MISSION_ERROR, int(kind))] + self._say("WPM: IGN MISSION_COUNT: Busy")
            t.last_recv_wall = wall
            if t.seq == 0:      # our first request was lost: this is the GCS's retry
                if (t.kind, t.count) != (kind, count):
                    self._transfer = None
                    return self._count(partner, kind, count, wall)
                return [self._request(t, wall)]
            self.counters.busy += 1
            return [self._ack(partner, M.MAV_MISSION_ERROR, int(kind))] + self._say("WPM: REJ. CMD: Busy")
        limit = MAX_ITEMS[kind]
        if count > limit:
            self.counters.rejected += 1
            return [self._ack(partner, M.MAV_MISSION_NO_SPACE, int(kind))] + self._say(
                f"Mission upload rejected: {count} {kind.name.lower()} items, at most {limit} fit", Severity.WARNING)
        if count == 0:
            self.plans.clear(kind)
            self.counters.uploads += 1
            return [self._ack(partner, M.MAV_MISSION_ACCEPTED, int(kind))]
        self._transfer = _Transfer(True, partner, kind, count, True, wall, wall)
        return [self._request(self._transfer, wall)]

    def _item(self, partner: Partner, kind: PlanKind, msg, wall: float) -> list[Outgoing]:
        t = self._transfer
        if t is None:
            last = self._last_upload
            if last is not None and last[0] == partner and last[2] == kind and msg.seq == last[1] - 1:
                # the GCS missed our final ACK and sent its last item again
                return [self._ack(partner, M.MAV_MISSION_ACCEPTED, int(kind))]
            return [self._ack(partner, M.MAV_MISSION_ERROR, int(kind))] + self._say("IGN MISSION_ITEM: No transfer")
        if t.partner != partner:
            self.counters.busy += 1
            return self._say("REJ. MIS ITEM: partner id mismatch")
        if not t.upload:
            self.counters.busy += 1
            return [self._ack(partner, M.MAV_MISSION_ERROR, int(kind))] + self._say("IGN MISSION_ITEM: Busy")
        if kind != t.kind:
            return [self._ack(partner, M.MAV_MISSION_ERROR, int(kind))]
        t.last_recv_wall = wall
        t.int_mode = msg.get_type() == "MISSION_ITEM_INT"
        if msg.seq != t.seq:
            # out of order (or a duplicate): ignore it, ask again for the one we need
            self.counters.retries += 1
            return [self._request(t, wall)]
        try:
            item = item_from_message(msg, kind)
        except ItemRejected as exc:
            self._transfer = None
            self.counters.rejected += 1
            return [self._ack(partner, exc.result, int(kind))] + self._say(
                f"Mission item {msg.seq} rejected: {exc.reason}", Severity.WARNING)
        t.items.append(item)
        if msg.current and kind == PlanKind.MISSION:
            t.current_seq = msg.seq
        t.seq += 1
        if t.seq < t.count:
            return [self._request(t, wall)]
        self._transfer = None
        if kind == PlanKind.FENCE:                  # the areas as a whole: vertex counts that add up
            try:
                fence_from_items(t.items, lambda lat, lon: (0.0, 0.0))
            except FenceError as exc:
                self.counters.rejected += 1
                return [self._ack(partner, M.MAV_MISSION_INVALID_PARAM1, int(kind))] + self._say(
                    f"Fence rejected: {exc}", Severity.WARNING)
        self.plans.replace(Plan(kind, tuple(t.items), t.current_seq))
        self._last_upload = (partner, t.count, kind)
        self.counters.uploads += 1
        out = [self._ack(partner, M.MAV_MISSION_ACCEPTED, int(kind))]
        if kind == PlanKind.MISSION:
            out.append(Outgoing(self.mission_current(), EVERYONE))
        return out

    # download ----------------------------------------------------------------

    def _request_list(self, partner: Partner, kind: PlanKind, wall: float) -> list[Outgoing]:
        t = self._transfer
        if t is not None and not t.upload and (t.seq >= t.count or (t.partner == partner and t.kind == kind)):
            self._transfer = None       # all sent (ACK lost) or the same GCS starting again
            t = None
        if t is not None:
            self.counters.busy += 1
            return self._say("Mission download request ignored, already active", Severity.INFO)
        plan = self.plans.get(kind)
        out = [Outgoing(M.MAVLink_mission_count_message(partner.sysid, partner.compid, len(plan.items), int(kind)),
                        partner.peer)]
        if plan.items:
            self._transfer = _Transfer(False, partner, kind, len(plan.items), True, wall, wall, plan=plan)
        else:
            self.counters.downloads += 1
        return out

    def _item_request(self, partner: Partner, kind: PlanKind, seq: int, int_mode: bool, wall: float) -> list[Outgoing]:
        t = self._transfer
        if t is None:
            return []           # PX4: silently ignored (some OSDs ask without a transfer)
        if t.partner != partner:
            return self._say("WPM: REJ. CMD: partner id mismatch")
        if t.upload:
            self.counters.busy += 1
            return self._say("WPM: REJ. CMD: Busy")
        if kind != t.kind:
            return []
        t.last_recv_wall = wall
        t.int_mode = int_mode
        if seq == t.seq and seq < t.count:
            t.seq += 1
        elif seq != t.seq - 1:
            self._transfer = None
            return [self._ack(partner, M.MAV_MISSION_ERROR, int(kind))] + self._say(
                "WPM: REJ. CMD: Req. WP was unexpected")
        plan = t.plan
        assert plan is not None
        current = kind == PlanKind.MISSION and seq == plan.current_seq
        t.last_sent_wall = wall
        return [Outgoing(item_message(plan.items[seq], seq, kind, int_mode, current, (partner.sysid, partner.compid)),
                         partner.peer)]

    def _mission_ack(self, partner: Partner, kind: PlanKind, result: int, wall: float) -> list[Outgoing]:
        t = self._transfer
        if t is None or t.partner != partner:
            return []
        t.last_recv_wall = wall
        if not t.upload:
            if kind == t.kind:
                self._transfer = None
                if result == M.MAV_MISSION_ACCEPTED and t.seq >= t.count:
                    self.counters.downloads += 1
            return []
        if result == M.MAV_MISSION_UNSUPPORTED:     # the GCS does not speak this variant: try the other
            t.int_mode = not t.int_mode
            return [self._request(t, wall)]
        if result == M.MAV_MISSION_OPERATION_CANCELLED:
            self._transfer = None
        return []

    # clear, current ------------------------------------------------------------

    def _clear_all(self, partner: Partner, mission_type: int) -> list[Outgoing]:
        if self._transfer is not None:
            self.counters.busy += 1
            return self._say("WPM: IGN CLEAR CMD: Busy")
        if mission_type == M.MAV_MISSION_TYPE_ALL:
            kinds = list(PlanKind)
        elif mission_type in (0, 1, 2):
            kinds = [PlanKind(mission_type)]
        else:
            return [self._ack(partner, M.MAV_MISSION_INVALID, mission_type)]
        for k in kinds:
            self.plans.clear(k)
        out = [self._ack(partner, M.MAV_MISSION_ACCEPTED, mission_type)]
        if PlanKind.MISSION in kinds:
            out.append(Outgoing(self.mission_current(), EVERYONE))
        return out

    def _set_current_message(self, msg) -> list[Outgoing]:
        if self._transfer is not None:
            return self._say("WPM: IGN WP CURR CMD: Busy")
        if not self.plans.set_current(msg.seq):
            return self._say("WPM: WP CURR CMD: Not in list")
        return [Outgoing(self.mission_current(), EVERYONE)]

    def set_current_command(self, seq_param: float) -> tuple[list[Outgoing], CommandResult]:
        """MAV_CMD_DO_SET_MISSION_CURRENT: param1 the item (-1: keep the current
        one). Denied for an item that is not in the mission, as PX4 does."""
        mission = self.plans.get(PlanKind.MISSION)
        if not math.isfinite(seq_param) or seq_param != math.floor(seq_param):
            return [], CommandResult(Result.DENIED, "mission item must be an integer")
        seq = mission.current_seq if seq_param == -1 else int(seq_param)
        if not self.plans.set_current(seq):
            return self._say("WPM: WP CURR CMD: Not in list"), CommandResult(Result.DENIED, "not in list")
        return [Outgoing(self.mission_current(), EVERYONE)], CommandResult(Result.ACCEPTED)

    # timers ----------------------------------------------------------------------

    def deadline(self) -> float | None:
        """Simulated time of the next MISSION_CURRENT or transfer check (see module doc)."""
        # MISSION_CURRENT streams while there is a mission (and goes out at once on every change)
        d = self._next_current_s if self.plans.get(PlanKind.MISSION).items else None
        t = self._transfer
        if t is not None and self._clock.seen:
            due_wall = t.last_recv_wall + TIMEOUT_S
            if t.upload:
                due_wall = min(due_wall, t.last_sent_wall + RETRY_S)
            wall_d = self._clock.deadline_s(due_wall)
            d = wall_d if d is None else min(d, wall_d)
        return d

    def on_timer(self, now_s: float) -> list[Outgoing]:
        out: list[Outgoing] = []
        if now_s + 1e-12 >= self._next_current_s and self.plans.get(PlanKind.MISSION).items:
            out.append(Outgoing(self.mission_current(), EVERYONE))
            p = self._progress
            if self._reached_repeats > 0 and p is not None and p.reached:
                self._reached_repeats -= 1
                out.append(Outgoing(M.MAVLink_mission_item_reached_message(p.reached[-1]), EVERYONE))
            step = 1.0 / CURRENT_RATE_HZ
            self._next_current_s += step * max(1, math.floor((now_s - self._next_current_s) / step) + 1)
        t = self._transfer
        if t is None:
            self._clock.advance(now_s)
            return out
        wall = self._observe(now_s)
        if wall - t.last_recv_wall > TIMEOUT_S:
            self._transfer = None
            self.counters.timeouts += 1
            out += self._say("Operation timeout")
            if t.upload:
                out.append(self._ack(t.partner, M.MAV_MISSION_OPERATION_CANCELLED, int(t.kind)))
        elif t.upload and wall - t.last_sent_wall >= RETRY_S:
            self.counters.retries += 1
            out.append(self._request(t, wall))
        return out
